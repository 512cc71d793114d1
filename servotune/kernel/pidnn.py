"""Shu's PID-neuron network (PIDNN), 2-3-1, on the step contract, and its online learning rule.

Numpy only. Signals are normalised so that every neuron works in [−1, 1]:

    r_n = r / y_scale,  y_n = y / y_scale            (y_scale = 10 V, the tacho's full scale)
    net_j = W[j, 0]·r_n + W[j, 1]·y_n                (j = 0 P, 1 I, 2 D)
    x_P[k] = sat(net_P[k])
    x_I[k] = sat(x_I[k−1] + net_I[k])                (the neuron accumulates its own output)
    x_D[k] = sat(net_D[k] − net_D[k−1])
    v[k]   = Σ_j w_out[j]·x_j[k],   u[k] = clip(u_scale·v[k], u_min, u_max)   (u_scale = 10 V)

``from_pid`` puts the PID gains into the input weights and sets every output weight to 1:

    W[P] = (Kp·b, −Kp)·g,  W[I] = (Ki·Ts, −Ki·Ts)·g,  W[D] = (Kd/Ts·c, −Kd/Ts)·g,  g = y_scale/u_scale,

so that while no neuron saturates u equals the discrete PID of ``servotune.kernel.pid`` (rectangular
integral, backward-difference derivative) exactly, and a neuron saturates exactly when its term
alone would reach the actuator limit u_scale: the I neuron's saturation is the integrator clamp.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property
from typing import NamedTuple

import numpy as np

from servotune.kernel.contract import FloatOrArray, Symbolic
from servotune.kernel.saturation import FLOATS, NUMPY, Ops, clip, sat

# The I neuron's anti-windup: "clamp", the paper's network (the neuron's own saturation is its
# only anti-windup), or "back-calculation" (:func:`pidnn_forward`'s ``tracking``).
ANTI_WINDUP = ("clamp", "back-calculation")

# The nine weights w_rP, w_yP, w_rI, w_yI, w_rD, w_yD, w_P, w_I, w_D: floats, CasADi symbols or an array.
Weights = Sequence[Symbolic] | np.ndarray

NEURONS = ("P", "I", "D")


class PidnnState(NamedTuple):
    """I-neuron output and D-neuron net input of the previous sample (normalised)."""

    x_i: Symbolic  # CasADi symbols too: the NLP's rest state (:func:`state_before`)
    net_d_prev: Symbolic


class PidnnSignals(NamedTuple):
    """Everything one forward pass computes; the learning rule needs it."""

    inputs: np.ndarray  # (r_n, y_n)
    net: np.ndarray  # net inputs of P, I, D
    hidden: np.ndarray  # outputs x_P, x_I, x_D
    v: float  # network output (normalised)
    u: float  # actuator command [V]


def pidnn_nets(w: Weights, r_n: Symbolic, y_n: Symbolic) -> tuple:
    """The net inputs (net_P, net_I, net_D) of the hidden neurons: net_j = W[j, 0]·r_n + W[j, 1]·y_n.

    Parameters
    ----------
    w : sequence of 9
        The weights in the layout of :attr:`PidnnController.weights` (each entry a float, an
        array over candidates, or a symbol).
    r_n, y_n : float, ndarray or symbol
        Normalised set-point and measurement.

    Returns
    -------
    tuple of 3
        net_P, net_I, net_D.
    """
    return w[0] * r_n + w[1] * y_n, w[2] * r_n + w[3] * y_n, w[4] * r_n + w[5] * y_n


def pidnn_forward(w: Weights, r_n: Symbolic, y_n: Symbolic, x_i_prev: Symbolic, net_d_prev: Symbolic,
                  eps: Symbolic = None, ops: Ops = NUMPY, tracking: tuple | None = None) -> tuple:
    """The PIDNN forward pass, the one definition every evaluator of the network uses.

    x_P = sat(net_P), x_I = sat(x_I[k−1] + net_I), x_D = sat(net_D − net_D[k−1]),
    v = w_P·x_P + w_I·x_I + w_D·x_D (the module docstring).

    Parameters
    ----------
    w : sequence of 9
        Weights as for :func:`pidnn_nets`.
    r_n, y_n : float, ndarray or symbol
        Normalised set-point and measurement of this sample.
    x_i_prev, net_d_prev : float, ndarray or symbol
        The state: the I neuron's previous output and the D neuron's previous net input.
    eps : float or symbol, optional
        Smoothing of the saturations (:func:`servotune.kernel.saturation.sat`); None: hard.
    ops : Ops
        The elementwise functions for the kind of number (floats, numpy, CasADi).
    tracking : (beta, v_lo, v_hi), optional
        Back-calculation anti-windup of the I neuron (:data:`ANTI_WINDUP`): where the output v
        lies beyond the actuator's normalised range [v_lo, v_hi], the I neuron's output is moved
        by beta·(clip(v) − v)/w_I and v formed again. With beta in (0, 1] the command this sample
        is unchanged (v moves towards the limit, never past it); what changes is the state the
        neuron keeps, so it does not wind up while the actuator is saturated. None: the paper's
        network, whose only anti-windup is the I neuron's own saturation.

    Returns
    -------
    (net, hidden, v) : tuple
        ``net`` = (net_P, net_I, net_D), ``hidden`` = (x_P, x_I, x_D), ``v`` the normalised
        output before the actuator (u = clip(u_scale·v, u_min, u_max)).
    """
    net_p, net_i, net_d = pidnn_nets(w, r_n, y_n)
    x_p = sat(net_p, eps, ops)
    x_i = sat(x_i_prev + net_i, eps, ops)
    x_d = sat(net_d - net_d_prev, eps, ops)
    v = w[6] * x_p + w[7] * x_i + w[8] * x_d
    if tracking is not None:
        beta, v_lo, v_hi = tracking
        excess = clip(v, v_lo, v_hi, eps, ops) - v
        x_i = sat(x_i + beta * excess / w[7], eps, ops)
        v = w[6] * x_p + w[7] * x_i + w[8] * x_d
    return (net_p, net_i, net_d), (x_p, x_i, x_d), v


def rest_nets(w: Weights, r_v: Symbolic, y_scale_v: float) -> tuple:
    """The net inputs at a rest point r = y = ``r_v``: net_j = (W[j, 0] + W[j, 1])·r_n.

    The P neuron's is formed as (W[0, 0] + W[0, 1])·r_v / y_scale (scaled after the sum, as the
    design's NLP has always been built, so its expression graph is unchanged); the I and D
    neurons' as (W[j, 0] + W[j, 1])·(r_v / y_scale). They equal :func:`pidnn_nets` at r = y to
    the last bit or two.

    Parameters
    ----------
    w : sequence of 9
        Weights as for :func:`pidnn_nets`.
    r_v : float, ndarray or symbol
        The rest set-point and output [V].
    y_scale_v : float
        The measurement's normalisation [V].

    Returns
    -------
    tuple of 3
        net_P, net_I, net_D at rest.
    """
    r_n = r_v / y_scale_v
    return (w[0] + w[1]) * r_v / y_scale_v, (w[2] + w[3]) * r_n, (w[4] + w[5]) * r_n


def integral_need(w: Weights, net_p: Symbolic, v: Symbolic, eps: Symbolic = None, ops: Ops = NUMPY) -> Symbolic:
    """The rest-state formula: what w_I·x_I must supply for the network to output ``v``.

    v − w_P·sat(net_P) (at a steady state the D neuron contributes nothing), so the I neuron
    must output z = need / w_I; a network can hold that state only if |z| <= 1.

    Parameters
    ----------
    w : sequence of 9
        Weights as for :func:`pidnn_nets`.
    net_p : float, ndarray or symbol
        The P neuron's net input (:func:`pidnn_nets` or, at rest, :func:`rest_nets`).
    v : float, ndarray or symbol
        The normalised output to hold (u / u_scale).
    eps : float or symbol, optional
        Smoothing of the P neuron's saturation; None: hard.
    ops : Ops
        The elementwise functions for the kind of number.

    Returns
    -------
    same kind as ``v``
        v − w_P·sat(net_P).
    """
    return v - w[6] * sat(net_p, eps, ops)


def state_before(nets: Sequence, x_i: Symbolic) -> PidnnState:
    """The state whose forward pass with net inputs ``nets`` gives the I output ``x_i`` and no D step.

    Parameters
    ----------
    nets : sequence of 3
        (net_P, net_I, net_D) of the first sample (:func:`pidnn_nets` or :func:`rest_nets`).
    x_i : float, ndarray or symbol
        The I neuron's output wanted at that sample (inside [−1, 1]).

    Returns
    -------
    PidnnState
        (x_i − net_I, net_D): x_I[−1] + net_I[0] = x_i, and net_D[0] − net_D[−1] = 0.
    """
    return PidnnState(x_i - nets[1], nets[2])


@dataclass(frozen=True)
class PidnnController:
    """The 2-3-1 PID-neuron network.

    Parameters
    ----------
    input_weights : tuple of 3 (w_r, w_y) pairs
        Rows P, I, D; columns set-point and measurement.
    output_weights : tuple of 3 floats
        w_P, w_I, w_D of the output neuron.
    sample_time_s : float
        Ts [s].
    y_scale_v, u_scale_v : float
        Normalisation of the measurement and of the output [V].
    u_min_v, u_max_v : float
        Actuator range [V].
    anti_windup : {"clamp", "back-calculation"}
        The I neuron's anti-windup: "clamp" is the paper's network (its saturation alone);
        "back-calculation" moves its output back by ``tracking_gain`` of the excess over the
        actuator range every sample the output is saturated (:func:`pidnn_forward`).
    tracking_gain : float
        beta in (0, 1] of back-calculation (ignored, and 0, for "clamp").
    """

    input_weights: tuple
    output_weights: tuple
    sample_time_s: float = 0.01
    y_scale_v: float = 10.0
    u_scale_v: float = 10.0
    u_min_v: float = -10.0
    u_max_v: float = 10.0
    anti_windup: str = "clamp"
    tracking_gain: float = 0.0

    def __post_init__(self) -> None:
        w_in = np.asarray(self.input_weights, dtype=float)
        w_out = np.asarray(self.output_weights, dtype=float)
        if w_in.shape != (3, 2):
            raise ValueError(f"input_weights must be 3 rows of (w_r, w_y), got shape {w_in.shape}")
        if w_out.shape != (3,):
            raise ValueError(f"output_weights must hold 3 numbers, got shape {w_out.shape}")
        if not (np.all(np.isfinite(w_in)) and np.all(np.isfinite(w_out))):
            raise ValueError("weights must be finite")
        for name in ("sample_time_s", "y_scale_v", "u_scale_v"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0.0):
                raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
        if not self.u_min_v < self.u_max_v:
            raise ValueError(f"u_min_v ({self.u_min_v}) must be < u_max_v ({self.u_max_v})")
        if self.anti_windup not in ANTI_WINDUP:
            raise ValueError(f"anti_windup must be one of {ANTI_WINDUP}, got {self.anti_windup!r}")
        beta = self.tracking_gain
        if not (isinstance(beta, (int, float)) and math.isfinite(beta)):
            raise ValueError(f"tracking_gain must be a finite number, got {beta!r}")
        if self.anti_windup == "back-calculation":
            if not 0.0 < beta <= 1.0:
                raise ValueError(f"back-calculation needs a tracking_gain in (0, 1], got {beta!r}")
            if w_out[1] == 0.0:
                raise ValueError("back-calculation needs a non-zero I output weight")
        elif beta != 0.0:
            raise ValueError(f"tracking_gain applies to back-calculation only, got {beta!r} with 'clamp'")
        # Store as nested tuples so the object stays immutable and hashable.
        object.__setattr__(self, "input_weights", tuple(tuple(float(v) for v in row) for row in w_in))
        object.__setattr__(self, "output_weights", tuple(float(v) for v in w_out))

    @cached_property
    def _flat(self) -> tuple[float, ...]:
        # The nine weights flat, as the forward pass takes them: derived, so not a field (cached in
        # the instance's __dict__ on first use, which a frozen dataclass allows).
        return tuple(v for row in self.input_weights for v in row) + tuple(self.output_weights)

    @classmethod
    def from_pid(cls, kp: float, ki_per_s: float, kd_s: float, sample_time_s: float = 0.01,
                 y_scale_v: float = 10.0, u_scale_v: float = 10.0, u_min_v: float = -10.0,
                 u_max_v: float = 10.0, setpoint_weight_p: float = 1.0,
                 setpoint_weight_d: float = 1.0) -> PidnnController:
        """The network equal to the discrete parallel-form PID (Kp, Ki [1/s], Kd [s]); see module doc.

        Parameters
        ----------
        kp : float
            Proportional gain.
        ki_per_s : float
            Integral gain [1/s].
        kd_s : float
            Derivative gain [s].
        sample_time_s : float
            Ts [s] of the controller.
        y_scale_v, u_scale_v : float
            The network's input and output scales [V].
        u_min_v, u_max_v : float
            Actuator range [V].
        setpoint_weight_p, setpoint_weight_d : float
            Set-point weights b (on P) and c (on D).

        Returns
        -------
        PidnnController
        """
        g = y_scale_v / u_scale_v
        gp, gi, gd = kp, ki_per_s * sample_time_s, kd_s / sample_time_s
        w_in = (
            (gp * setpoint_weight_p * g, -gp * g),
            (gi * g, -gi * g),
            (gd * setpoint_weight_d * g, -gd * g),
        )
        return cls(w_in, (1.0, 1.0, 1.0), sample_time_s, y_scale_v, u_scale_v, u_min_v, u_max_v)

    @cached_property
    def tracking(self) -> tuple | None:
        """The ``tracking`` argument of :func:`pidnn_forward`: (beta, v_lo, v_hi), or None."""
        if self.anti_windup != "back-calculation":
            return None
        return (float(self.tracking_gain), self.u_min_v / self.u_scale_v, self.u_max_v / self.u_scale_v)

    @property
    def weights(self) -> np.ndarray:
        """All nine weights as one vector: W row-major (6), then w_out (3)."""
        return np.concatenate([np.ravel(self.input_weights), self.output_weights])

    def with_weights(self, weights: np.ndarray) -> PidnnController:
        """A copy with the nine weights of ``weights`` (the layout of ``weights``)."""
        w = np.asarray(weights, dtype=float)
        if w.shape != (9,):
            raise ValueError(f"expected 9 weights, got shape {w.shape}")
        return PidnnController(tuple(map(tuple, w[:6].reshape(3, 2))), tuple(w[6:]), self.sample_time_s, self.y_scale_v,
                               self.u_scale_v, self.u_min_v, self.u_max_v, self.anti_windup, self.tracking_gain)

    def initial_state(self, r: FloatOrArray = 0.0, y: FloatOrArray = 0.0, u: FloatOrArray = 0.0) -> PidnnState:
        """State whose first step at (r, y) outputs ``u`` where the network can (bumpless start).

        The I neuron is preloaded (:func:`integral_need`, :func:`state_before`); if its output
        weight is zero or the needed value lies beyond its saturation, the start is as close as
        the network allows.

        Parameters
        ----------
        r, y : float or ndarray
            Set-point and measurement of the first sample [V].
        u : float or ndarray
            The command the first sample should output [V].

        Returns
        -------
        PidnnState
            Floats for scalar inputs, arrays (elementwise) otherwise.
        """
        w = self._flat
        r_n = np.asarray(r, dtype=float) / self.y_scale_v
        y_n = np.asarray(y, dtype=float) / self.y_scale_v
        nets = pidnn_nets(w, r_n, y_n)
        need = integral_need(w, nets[0], np.asarray(u, dtype=float) / self.u_scale_v)
        x_i_now = sat(need / w[7]) if w[7] != 0.0 else np.zeros_like(need)
        start = state_before(nets, x_i_now)
        return PidnnState(_scalar(start.x_i), _scalar(start.net_d_prev))

    def forward(self, state: PidnnState, r: float, y: float) -> tuple[PidnnSignals, PidnnState]:
        """One forward pass (:func:`pidnn_forward`), returning every intermediate signal.

        Parameters
        ----------
        state : PidnnState
            The network's state before this sample.
        r, y : float
            Set-point and measurement [V].

        Returns
        -------
        (PidnnSignals, PidnnState)
            Every signal of the pass, and the state after it.
        """
        r_n = r / self.y_scale_v
        y_n = y / self.y_scale_v
        net, hidden, v = pidnn_forward(self._flat, r_n, y_n, state.x_i, state.net_d_prev, ops=FLOATS,
                                       tracking=self.tracking)
        u = clip(self.u_scale_v * v, self.u_min_v, self.u_max_v, ops=FLOATS)
        signals = PidnnSignals(np.array([r_n, y_n]), np.array(net), np.array(hidden), float(v), float(u))
        return signals, PidnnState(float(hidden[1]), float(net[2]))

    def step(self, state: PidnnState, r: FloatOrArray, y: FloatOrArray) -> tuple[FloatOrArray, PidnnState]:
        """One sample of the network (:func:`pidnn_forward`, elementwise over arrays).

        Parameters
        ----------
        state : PidnnState
            The network's state before this sample.
        r, y : float or ndarray
            Set-point and measurement [V] (arrays: many plants at once).

        Returns
        -------
        (u, PidnnState)
            The clipped command [V] and the state after this sample.
        """
        r_n = r / self.y_scale_v
        y_n = y / self.y_scale_v
        net, hidden, v = pidnn_forward(self._flat, r_n, y_n, state.x_i, state.net_d_prev, tracking=self.tracking)
        u = clip(self.u_scale_v * v, self.u_min_v, self.u_max_v)
        return _scalar(u), PidnnState(_scalar(hidden[1]), _scalar(net[2]))


def _scalar(x: FloatOrArray) -> FloatOrArray:
    if type(x) is float:  # the per-sample path; np.ndim costs more than the step's arithmetic
        return x
    return float(x) if np.ndim(x) == 0 else x


# ---------------------------------------------------------------------------------------------
# Shu's online learning rule


class LearningSample(NamedTuple):
    """One sample of what the learning rule needs, normalised.

    ``e_next`` = r_n[k+1] − y_n[k+1], ``dy`` = y_n[k+1] − y_n[k], ``dv`` = v[k] − v[k−1],
    ``inputs``/``net``/``hidden`` of step k, and ``dnet``/``dhidden`` their change from k−1.
    """

    e_next: float
    dy: float
    dv: float
    inputs: np.ndarray
    dnet: np.ndarray
    hidden: np.ndarray
    dhidden: np.ndarray


def _sign_ratio(num: np.ndarray, den: np.ndarray) -> np.ndarray:
    # sgn(num/den) without dividing; a zero change gives 0 (no information, no update).
    return np.sign(num) * np.sign(den)


def shu_gradient(output_weights: np.ndarray, batch: list[LearningSample]) -> tuple[np.ndarray, np.ndarray]:
    """Gradient of J = (1/m)·Σ e_next² with the plant Jacobian replaced by sgn(Δy/Δv).

    Returns ``(dJ/dW, dJ/dw_out)`` with shapes (3, 2) and (3,). The hidden neurons' own
    derivative is likewise replaced by sgn(Δx/Δnet), Shu's choice for the saturating neurons.
    """
    m = len(batch)
    if m == 0:
        return np.zeros((3, 2)), np.zeros(3)
    w_out = np.asarray(output_weights, dtype=float)
    g_in = np.zeros((3, 2))
    g_out = np.zeros(3)
    for s in batch:
        delta = s.e_next * _sign_ratio(np.asarray(s.dy), np.asarray(s.dv))
        g_out -= 2.0 * delta * np.asarray(s.hidden)
        local = delta * w_out * _sign_ratio(np.asarray(s.dhidden), np.asarray(s.dnet))
        g_in -= 2.0 * np.outer(local, np.asarray(s.inputs))
    return g_in / m, g_out / m


def shu_update(input_weights: np.ndarray, output_weights: np.ndarray, batch: list[LearningSample],
               rate: float) -> tuple[np.ndarray, np.ndarray]:
    """One gradient-descent step of rate ``rate`` on both layers; returns new (W, w_out)."""
    g_in, g_out = shu_gradient(output_weights, batch)
    return (np.asarray(input_weights, dtype=float) - rate * g_in,
            np.asarray(output_weights, dtype=float) - rate * g_out)
