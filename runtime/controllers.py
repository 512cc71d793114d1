"""Controllers for the runtime: loading controller files, bumpless start, PIDNN online learning.

Everything here is on the step contract of ``servotune.kernel.contract`` (``initial_state``,
``step(state, r, y) -> (u, state)``) and numpy only. The learning wrapper is written in plain
float arithmetic because it runs once per sample on the rig (the target is <= 30 µs per step);
``tests/runtime/test_controllers.py`` checks it against ``servotune.kernel.pidnn.PidnnController.forward``
and ``servotune.kernel.pidnn.shu_update`` sample by sample.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from typing import Any, NamedTuple, cast

import numpy as np

from servotune.kernel.contract import Controller, RangedController
from servotune.kernel.controller_file import load_controller_file
from servotune.kernel.errors import InputError
from servotune.kernel.kinds import is_learnable
from servotune.kernel.pidnn import PidnnController, PidnnState, pidnn_forward
from servotune.kernel.saturation import FLOATS, clip


def load_controller(path: str | os.PathLike) -> tuple[RangedController, dict]:
    """The controller of a controller file and the file's whole object (``model``, ``method`` …)."""
    return load_controller_file(path)


def bumpless_state(controller: Any, y0_v: float, u0_v: float = 0.0) -> Any:
    """State for taking over a plant that reads ``y0_v`` while ``u0_v`` is applied.

    The set-point is taken equal to the measurement at the switch-over, so the first output is
    ``u0_v`` whatever the controller's gains (no kick from a set-point the plant has not seen);
    from rest (``y0_v = u0_v = 0``) this is the ``initial_state()`` the design simulator uses.
    """
    return controller.initial_state(float(y0_v), float(y0_v), float(u0_v))


# ---------------------------------------------------------------------------------------------
# PIDNN online learning with guard rails


LEARNING_RULES = ("shu", "model")
# The model-based rule's steps (servotune.runtime.learning.STEP_RULES; that module imports this one).
MODEL_STEP_RULES = ("nlms", "gauss-newton")


@dataclass(frozen=True)
class LearningSettings:
    """How a PIDNN learns online, and the guard rails around it.

    Parameters
    ----------
    rate : float
        Gradient step of Shu's rule (normalised units).
    batch_samples : int
        m: the weights are updated once every m learning samples with the mean gradient of
        J = (1/m)·Σ e² over them (``servotune.kernel.pidnn.shu_update`` on the batch).
    bound_fraction : float
        Every weight stays inside w0 ± bound_fraction·max(|w0|, bound_floor) of its initial value
        (a box, so a sign never flips and the loop stays near the designed one).
    bound_floor : float
        Smallest half-width of the box, so that a zero initial weight may still move a little.
    error_band_v : float
        Learning pauses while |r − y| < error_band_v [tacho V]: around the set-point the error is
        mostly sensor noise, and learning from it only makes the weights drift.
    loss_window_samples : int
        Length of the window of the loss used by the fall-back.
    loss_limit_v2 : float
        Absolute fall-back limit on the windowed mean of (r − y)² [V²].
    loss_growth : float or None
        Relative fall-back limit: the windowed loss may not exceed loss_growth times the largest
        windowed loss of the first ``baseline_samples`` samples (the designed weights have barely
        moved then, so that is what the frozen network achieves on this plant). None disables it.
        It assumes the first seconds of the run excite the loop as much as later ones (true of
        the paper's scenarios and of repeated steps); if not, it falls back early, which is safe.
    baseline_samples : int
        Length of that baseline period (>= loss_window_samples).

    Once the learned weights have moved and either limit is exceeded, the initial weights are
    restored, learning stays off for the rest of the run and an event is logged.
    tie_integral_weights : bool
        Keep the I neuron's weights opposite (w_r = −w_y) by projecting its update on (1, −1).
        The I neuron integrates w_r·r + w_y·y, which vanishes at y = r only if w_r = −w_y: left
        free, Shu's rule breaks the symmetry and leaves a steady-state error (10 RPM on the
        paper's plant in the load scenario). False gives Shu's rule exactly.
    rule : {"shu", "model"}
        Which learning rule :func:`with_learning` builds: Shu's sign-Jacobian rule
        (:class:`LearningPidnn`) or the gradient through the identified plant model
        (:class:`servotune.runtime.learning.ModelLearningPidnn`, which needs the model).
    model_step_rule : {"nlms", "gauss-newton"}
        The model-based rule's step (``ModelLearningPidnn.step_rule``): a normalised step per
        batch, or a Gauss–Newton step per set-point change (then ``rate`` is its fraction, 1
        for the full step). Ignored by Shu's rule.
    """

    rate: float = 0.02
    batch_samples: int = 10
    bound_fraction: float = 0.5
    bound_floor: float = 1e-3
    error_band_v: float = 0.02
    loss_window_samples: int = 100
    loss_limit_v2: float = 0.25
    loss_growth: float | None = 1.25
    baseline_samples: int = 300
    tie_integral_weights: bool = True
    rule: str = "shu"
    model_step_rule: str = "nlms"

    def __post_init__(self) -> None:
        if self.rule not in LEARNING_RULES:
            raise ValueError(f"rule must be one of {LEARNING_RULES}, got {self.rule!r}")
        if self.model_step_rule not in MODEL_STEP_RULES:
            raise ValueError(f"model_step_rule must be one of {MODEL_STEP_RULES}, got {self.model_step_rule!r}")
        for name in ("rate", "bound_fraction", "bound_floor", "error_band_v", "loss_limit_v2"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value) and value >= 0.0):
                raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
        for name in ("batch_samples", "loss_window_samples", "baseline_samples"):
            value = getattr(self, name)
            if not (isinstance(value, int) and value >= 1):
                raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
        if self.baseline_samples < self.loss_window_samples:
            raise ValueError("baseline_samples must be >= loss_window_samples")
        if self.loss_growth is not None and not (math.isfinite(self.loss_growth) and self.loss_growth >= 1.0):
            raise ValueError(f"loss_growth must be >= 1 or None, got {self.loss_growth!r}")


class LearningState(NamedTuple):
    """Everything the learning PIDNN carries from one sample to the next (immutable).

    ``weights`` is the current 9-vector (layout of ``PidnnController.weights``) as a tuple;
    ``prev`` holds the signals of the previous forward pass (None before the first); ``acc_in``
    and ``acc_out`` the gradient sums of the current batch, ``n_acc`` its size; ``losses`` the
    recent squared errors [V²]; ``k`` the samples so far; ``baseline`` the largest windowed loss
    of the baseline period; ``active`` whether learning is still allowed; ``learned`` whether
    this sample contributed to learning; ``updates`` / ``fallbacks`` counters; ``event`` a
    non-empty message on the one sample where something happened (the loop logs it).
    """

    net_state: PidnnState
    weights: tuple
    prev: tuple | None
    acc_in: tuple
    acc_out: tuple
    n_acc: int
    losses: tuple
    k: int
    baseline: float
    active: bool
    learned: bool
    updates: int
    fallbacks: int
    event: str


def _sgn(x: float) -> float:
    return 1.0 if x > 0.0 else (-1.0 if x < 0.0 else 0.0)


_ZERO6 = (0.0,) * 6
_ZERO3 = (0.0,) * 3


def fall_back_check(s: LearningSettings, k: int, baseline: float, losses) -> tuple[float, str | None]:
    """The guard rail shared by every learning rule, on a full window of squared errors.

    Returns the baseline (the largest windowed loss of the first ``baseline_samples`` samples)
    and, when the windowed loss exceeds its limit, the event text of a fall-back (else None).
    """
    loss = sum(losses) / s.loss_window_samples
    if k <= s.baseline_samples:
        baseline = max(baseline, loss)
    limit = s.loss_limit_v2
    if s.loss_growth is not None and k > s.baseline_samples and baseline > 0.0:
        limit = min(limit, s.loss_growth * baseline)
    if loss > limit:
        return baseline, (f"learning fall-back: windowed loss {loss:.4g} V^2 > limit {limit:.4g} V^2; "
                          "initial weights restored, learning off")
    return baseline, None


class LearningWrapper:
    """What every learning PIDNN shows the loop and the safety clamp, whatever its rule.

    A subclass holds ``network`` (the PIDNN it wraps) and sets ``_w0``, ``_lower`` and ``_upper``
    (initial weights and the weight box) in ``__post_init__``.
    """

    # Declared for static tools; the subclasses (frozen dataclasses) set them (Shu's rule as
    # tuples of floats, the model-based rule as arrays).
    network: PidnnController
    _w0: Any
    _lower: Any
    _upper: Any

    @property
    def sample_time_s(self) -> float:
        return self.network.sample_time_s

    @property
    def u_min_v(self) -> float:
        return self.network.u_min_v

    @property
    def u_max_v(self) -> float:
        return self.network.u_max_v

    @property
    def initial_weights(self) -> np.ndarray:
        return np.array(self._w0)  # a copy: the caller may change it

    @property
    def weight_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """(lower, upper) of the weight box, layout of ``PidnnController.weights``."""
        return np.array(self._lower), np.array(self._upper)


@dataclass(frozen=True)
class LearningPidnn(LearningWrapper):
    """A PIDNN that learns online with Shu's rule, on the step contract.

    Parameters
    ----------
    network : PidnnController
        The designed network; its weights are the initial weights and the fall-back.
    settings : LearningSettings
        Rate, batch, bounds, error band and fall-back limit.

    Notes
    -----
    At sample k+1 the measurement y[k+1] completes the learning sample of step k (``e_next``,
    Δy, Δv and the signals of step k, as in ``servotune.kernel.pidnn.LearningSample``). Samples with
    |e_next| inside the error band are skipped. Because Shu's gradient for the input weights is
    the output weight times a sum over the batch, the batch is kept as two running sums and the
    update at the m-th sample equals ``shu_update(W, w_out, batch, rate)`` exactly (with
    ``tie_integral_weights=False``; by default the I row's step is then projected on (1, −1));
    the result is clipped into the weight box. The forward pass uses the updated weights.
    """

    network: PidnnController
    settings: LearningSettings = LearningSettings()

    def __post_init__(self) -> None:
        if not is_learnable(self.network):  # the capability, not the class (servotune.kernel.kinds)
            raise TypeError("LearningPidnn needs a PidnnController")
        w0 = self.network.weights
        half = self.settings.bound_fraction * np.maximum(np.abs(w0), self.settings.bound_floor)
        object.__setattr__(self, "_lower", tuple(float(v) for v in w0 - half))
        object.__setattr__(self, "_upper", tuple(float(v) for v in w0 + half))
        object.__setattr__(self, "_w0", tuple(float(v) for v in w0))


    def network_of(self, state: LearningState) -> PidnnController:
        """The plain network with the weights ``state`` has learned (e.g. to save it)."""
        return self.network.with_weights(np.array(state.weights))

    def initial_state(self, r: Any = 0.0, y: Any = 0.0, u: Any = 0.0) -> LearningState:
        """Bumpless start as ``PidnnController.initial_state``, with learning on and nothing learned.

        Parameters
        ----------
        r, y : float
            Set-point and measurement of the first sample [V].
        u : float
            The command the first sample should output [V].

        Returns
        -------
        LearningState

        Raises
        ------
        ValueError
            If any of r, y, u is an array: the learning PIDNN runs one plant.
        """
        if np.ndim(r) or np.ndim(y) or np.ndim(u):
            raise ValueError("the learning PIDNN runs one plant: r, y and u must be scalars")
        return LearningState(self.network.initial_state(r, y, u), self._w0, None, _ZERO6, _ZERO3, 0,
                             (), 0, 0.0, True, False, 0, 0, "")

    def step(self, state: LearningState, r: float, y: float) -> tuple[float, LearningState]:
        """One sample: learn from the previous step if allowed, then the forward pass.

        The forward pass is :func:`servotune.kernel.pidnn.pidnn_forward` on floats, and the
        command :func:`servotune.kernel.saturation.clip`: with the rate at 0 this is the designed
        network's ``step`` exactly (tests/kernel/test_loop_definitions.py).

        Parameters
        ----------
        state : LearningState
            What the previous sample left.
        r, y : float
            Set-point and measurement [V].

        Returns
        -------
        (u, state)
            The clipped command [V] and the state after this sample.
        """
        net = self.network
        s = self.settings
        ys = net.y_scale_v
        r_n = r / ys
        y_n = y / ys
        weights = state.weights
        acc_in, acc_out, n_acc = state.acc_in, state.acc_out, state.n_acc
        active, updates, fallbacks = state.active, state.updates, state.fallbacks
        event = ""
        learned = False

        e_v = r - y
        losses = state.losses + (e_v * e_v,)
        if len(losses) > s.loss_window_samples:
            losses = losses[1:]

        prev = state.prev
        if active and prev is not None and abs(e_v) >= s.error_band_v:
            # Complete the learning sample of the previous step (see LearningSample).
            p_in_r, p_in_y, _, p_dv, hidden, dhidden, dnet, _ = prev
            p_y_n = p_in_y
            e_next = r_n - y_n
            delta = e_next * _sgn(y_n - p_y_n) * _sgn(p_dv)
            if delta != 0.0:
                a = list(acc_in)
                for j in range(3):
                    g = delta * _sgn(dhidden[j]) * _sgn(dnet[j])
                    a[2 * j] += g * p_in_r
                    a[2 * j + 1] += g * p_in_y
                acc_in = tuple(a)
                acc_out = (acc_out[0] + delta * hidden[0], acc_out[1] + delta * hidden[1],
                           acc_out[2] + delta * hidden[2])
            n_acc += 1
            learned = True
            if n_acc >= s.batch_samples:
                # shu_update: W -= rate·dJ/dW with dJ/dW[j,i] = −2·w_out[j]·acc_in[j,i]/m,
                # w_out -= rate·dJ/dw_out with dJ/dw_out = −2·acc_out/m (old w_out in both).
                gain = 2.0 * s.rate / n_acc
                w = list(weights)
                w_out = weights[6:]
                for j in range(3):
                    w[2 * j] += gain * w_out[j] * acc_in[2 * j]
                    w[2 * j + 1] += gain * w_out[j] * acc_in[2 * j + 1]
                    w[6 + j] += gain * acc_out[j]
                if s.tie_integral_weights:
                    half = 0.5 * ((w[2] - weights[2]) - (w[3] - weights[3]))
                    w[2], w[3] = weights[2] + half, weights[3] - half
                lo, hi = self._lower, self._upper
                weights = tuple(lo[i] if w[i] < lo[i] else (hi[i] if w[i] > hi[i] else w[i]) for i in range(9))
                acc_in, acc_out, n_acc = _ZERO6, _ZERO3, 0
                updates += 1

        k = state.k + 1
        baseline = state.baseline
        if active and len(losses) == s.loss_window_samples:
            baseline, fell_back = fall_back_check(s, k, baseline, losses)
            if fell_back is not None and weights != self._w0:
                weights = self._w0
                acc_in, acc_out, n_acc = _ZERO6, _ZERO3, 0
                active = False
                fallbacks += 1
                event = fell_back

        # The forward pass of PidnnController, in floats.
        ns = state.net_state
        (net_p, net_i, net_d), (x_p, x_i, x_d), v = pidnn_forward(weights, r_n, y_n, ns.x_i, ns.net_d_prev,
                                                                  ops=FLOATS)
        u = clip(net.u_scale_v * v, net.u_min_v, net.u_max_v, ops=FLOATS)

        if prev is None:
            dv, dhidden, dnet = 0.0, _ZERO3, _ZERO3
        else:
            p_hidden, p_net = prev[4], prev[7]
            dv = v - prev[2]
            dhidden = (x_p - p_hidden[0], x_i - p_hidden[1], x_d - p_hidden[2])
            dnet = (net_p - p_net[0], net_i - p_net[1], net_d - p_net[2])
        # (inputs r_n, y_n; v; Δv; hidden; Δhidden; Δnet; net) of this step, for the next one.
        new_prev = (r_n, y_n, v, dv, (x_p, x_i, x_d), dhidden, dnet, (net_p, net_i, net_d))
        return float(u), LearningState(PidnnState(x_i, net_d), weights, new_prev, acc_in, acc_out, n_acc,
                                       losses, k, baseline, active, learned, updates, fallbacks, event)


def with_learning(controller: Controller, settings: LearningSettings | None = None, model: Any = None) -> Controller:
    """Wrap a PIDNN for online learning by ``settings.rule``; a PID cannot learn (``InputError``).

    Parameters
    ----------
    controller : Controller
        A PIDNN (``PidnnController``).
    settings : LearningSettings, optional
        The learning rule and its rates (default: ``LearningSettings()``).
    model : FopdtModel, optional
        The plant model (e.g. the controller file's); needed for ``rule="model"``.

    Returns
    -------
    Controller
        A ``LearningPidnn`` or, for ``rule="model"``, a ``ModelLearningPidnn``.
    """
    if not is_learnable(controller):
        raise InputError(f"--learn needs a PIDNN controller file; this one is a {type(controller).__name__}")
    # The registry's one learnable kind is the PIDNN (servotune.kernel.kinds), which the wrappers run.
    network = cast(PidnnController, controller)
    settings = settings or LearningSettings()
    if settings.rule == "model":
        from servotune.runtime.learning import ModelLearningPidnn  # it imports this module

        if model is None:
            raise InputError("the model-based learning rule needs the plant model (the controller file's)")
        return ModelLearningPidnn(network, model, settings, step_rule=settings.model_step_rule)
    return LearningPidnn(network, settings)
