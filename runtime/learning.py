"""Model-based online learning for the PIDNN: the gradient of the tracking loss through the plant model.

Numpy only, on the step contract. Shu's rule (:class:`servotune.runtime.controllers.LearningPidnn`)
replaces the plant's Jacobian ∂y/∂u by its sign and the neurons' derivatives by signs of
differences; it knows nothing of the plant's dynamics (its delay and lag), so its steps point
the right way only on average. This rule uses the identified FOPDT model instead: real-time
recurrent learning (Williams & Zipser, 1989) of the sensitivities s = ∂y/∂w of the output with
respect to the nine weights, propagated through the network's own recursions (the I neuron's
sum, the D neuron's difference, the saturations) and through the exact ZOH discretisation of the
model (:func:`servotune.kernel.plant.discretise`, fractional delay included):

    s_u[k]   = ∂u[k]/∂w  (the network's forward pass, differentiated, with ∂y[k]/∂w = s_y[k])
    s_y[k+1] = a·s_y[k] + b_new·s_u[k−d] + b_old·s_u[k−d−1],

so ∂(e[k+1]²)/∂w = −2·e[k+1]·s_y[k+1]. The sensitivities are those of the *model's* loop fed
with the measured signals; where the model is right they are the true gradient of the loss.

The step is normalised (NLMS): over a batch of m samples, in coordinates relative to the
initial weights (θ_i = w_i / max(|w0_i|, floor), so that a D weight of 10 and an I weight of
1e-3 move by the same fraction),

    Δθ = rate · Σ e·s_θ / (Σ |s_θ|² + ε),

which is a Gauss–Newton step for a rank-one curvature: it cannot overshoot the batch's
least-squares fit for rate < 2, whatever the plant's gain. The guard rails are those of Shu's
rule and read from the same :class:`servotune.runtime.controllers.LearningSettings`: the weight box, the
error dead band, the I row tied to (1, −1), and the fall-back to the initial weights on a
windowed loss above its limits.

``step_rule="gauss-newton"`` replaces the per-batch NLMS step by one step per set-point change,
in the manner of iterative learning control: every segment between two set-point changes
accumulates its IRLS-weighted normal matrix H_j = Σ c·s_θ s_θᵀ and gradient g_j = Σ c·e·s_θ at
its (fixed) weights θ_j; at a set-point change the rule solves the Gauss–Newton problem of the
last ``segments_per_step`` segments (for the repeated profile: one whole repetition),

    min_θ Σ_j Σ_k c_k·(e_k − s_kᵀ(θ − θ_j))²   ⇒   (Σ H_j)·θ* = Σ (g_j + H_j·θ_j),

damped à la Marquardt (H + λ·diag H), scaled by the rate (1: the full step), cut to a trust
radius in θ and solved inside the weight box (:func:`gauss_newton_step`). Each segment's
linearisation is taken about the weights it ran with, so a step stays consistent when the
segments of one repetition ran with different weights. The weights change only at set-point
changes; with the rate at 0 they never change.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import NamedTuple

import numpy as np

from servotune.kernel.kinds import is_learnable
from servotune.kernel.model import FopdtModel
from servotune.kernel.pidnn import PidnnController, PidnnState, pidnn_forward
from servotune.kernel.plant import DiscreteFopdt, delayed_inputs, discretise, fopdt_next
from servotune.kernel.saturation import FLOATS, clip
from servotune.runtime.guard_rails import MODEL_STEP_RULES, LearningSettings, LearningWrapper, fall_back_check

# Added to the NLMS denominator, relative to the sensitivities' scale, so that a batch with no
# excitation (every s ≈ 0) does not divide by zero.
_EPS = 1e-12
LOSSES = ("iae", "ise", "itse")
STEP_RULES = MODEL_STEP_RULES
# ``iae``: errors below this [V] (1 RPM, the tacho's noise) weigh as this, so that the weights
# 1/|e| stay bounded at the set-point.
_IAE_FLOOR_V = 0.005
# The segment guard rejects the learned weights when a segment's IAE exceeds the last one of the
# same step by more than this factor (the noise moves a 5 s segment's IAE by well under 1 %).
_SEGMENT_TOLERANCE = 1.005


class ModelLearningState(NamedTuple):
    """What the model-based learning PIDNN carries from one sample to the next (immutable arrays
    are copied on every step, never changed in place).

    ``weights`` the current 9-vector; ``s_y`` ∂y/∂w at this sample [V per weight unit];
    ``s_u_hist`` ∂u/∂w of the last d + 2 samples, oldest first; ``s_xi``, ``s_netd`` the
    sensitivities of the I neuron's output and of the D neuron's previous net input; ``acc_g`` Σ
    e·s_θ and ``acc_n`` Σ|s_θ|² of the batch, ``n_acc`` its size; ``acc_h`` Σ s_θ s_θᵀ of the
    segment and ``gn_memory`` the (H_j, g_j + H_j·θ_j) of the last segments (``gauss-newton``); the rest as in
    :class:`servotune.runtime.controllers.LearningState`.
    """

    net_state: PidnnState
    weights: np.ndarray
    s_y: np.ndarray
    s_u_hist: np.ndarray
    s_xi: np.ndarray
    s_netd: np.ndarray
    acc_g: np.ndarray
    acc_n: float
    n_acc: int
    losses: tuple
    k: int
    baseline: float
    active: bool
    learned: bool
    updates: int
    fallbacks: int
    event: str
    r_prev: float = 0.0
    since_change_s: float = 0.0
    seg_from: float = 0.0
    seg_iae: float = 0.0
    seg_weights: np.ndarray | None = None
    memory: tuple = ()
    rate_scale: float = 1.0
    rejections: int = 0
    acc_h: np.ndarray | None = None
    gn_memory: tuple = ()


@dataclass(slots=True)
class _Work:
    """The fields of a ``ModelLearningState`` while one sample is worked on: mutable, so that the
    step's named parts pass one value between them and the state is built once (``frozen``)."""

    net_state: PidnnState
    weights: np.ndarray
    s_y: np.ndarray
    s_u_hist: np.ndarray
    s_xi: np.ndarray
    s_netd: np.ndarray
    acc_g: np.ndarray
    acc_n: float
    n_acc: int
    losses: tuple
    k: int
    baseline: float
    active: bool
    learned: bool
    updates: int
    fallbacks: int
    event: str
    r_prev: float
    since_change_s: float
    seg_from: float
    seg_iae: float
    seg_weights: np.ndarray | None
    memory: tuple
    rate_scale: float
    rejections: int
    acc_h: np.ndarray | None
    gn_memory: tuple

    def frozen(self) -> ModelLearningState:
        return ModelLearningState(self.net_state, self.weights, self.s_y, self.s_u_hist, self.s_xi, self.s_netd,
                                  self.acc_g, self.acc_n, self.n_acc, self.losses, self.k, self.baseline, self.active,
                                  self.learned, self.updates, self.fallbacks, self.event, self.r_prev,
                                  self.since_change_s, self.seg_from, self.seg_iae, self.seg_weights, self.memory,
                                  self.rate_scale, self.rejections, self.acc_h, self.gn_memory)


_EYE = np.eye(9)
# The I row tied: θ_yI = −θ_rI, so the Gauss–Newton step lives on the 8 columns of this map.
_TIE = np.delete(_EYE, 3, axis=1)
_TIE[3, 2] = -1.0


def gauss_newton_step(h_sum: np.ndarray, b_sum: np.ndarray, theta: np.ndarray, lower: np.ndarray,
                      upper: np.ndarray, rate: float = 1.0, damping: float = 0.3, trust_radius: float = 0.1,
                      tie_integral: bool = True) -> np.ndarray:
    """The damped Gauss–Newton step Δθ of the segments' linearised loss, inside a box.

    The linearised loss has its minimiser θ* at H·θ* = b (H = ``h_sum``, b = ``b_sum``). The
    step solves (H + λ·diag H)·Δ = rate·(b − H·θ), then keeps θ + Δ inside the box and |Δ_i| <=
    ``trust_radius``: a coordinate that would leave is held at the face it crosses and the
    others are solved again with it held (an active set, one pass per coordinate at most), so
    a step along a face is not lost.

    Parameters
    ----------
    h_sum : ndarray, shape (9, 9)
        Σ_j H_j of the segments, in relative weight coordinates θ.
    b_sum : ndarray, shape (9,)
        Σ_j (g_j + H_j·θ_j).
    theta, lower, upper : ndarray, shape (9,)
        The current θ and the box.
    rate : float
        Fraction of the step taken (0: none).
    damping : float
        λ, relative to each coordinate's curvature (Marquardt); it also keeps H invertible.
    trust_radius : float
        Largest |Δθ_i| of one step.
    tie_integral : bool
        Keep Δθ_yI = −Δθ_rI (the I row tied): the step is solved on the 8 tied coordinates.

    Returns
    -------
    ndarray, shape (9,)
        Δθ (exactly zero at rate 0).
    """
    p = _TIE if tie_integral else _EYE
    h = p.T @ h_sum @ p
    rhs = rate * (p.T @ (b_sum - h_sum @ theta))
    diag = np.diag(h)
    a = h + np.diag(damping * np.maximum(diag, 1e-12 * max(float(diag.max(initial=0.0)), 1e-300)))
    # The step's own box: the weight box (both θ_rI and −θ_rI inside theirs when tied) and the trust radius.
    lo, hi = lower - theta, upper - theta
    if tie_integral:
        lo[2], hi[2] = max(lo[2], -hi[3]), min(hi[2], -lo[3])
        lo, hi = np.delete(lo, 3), np.delete(hi, 3)
    lo, hi = np.maximum(lo, -trust_radius), np.minimum(hi, trust_radius)
    step = np.zeros(p.shape[1])
    free = np.ones(p.shape[1], dtype=bool)
    for _ in range(p.shape[1]):
        if not free.any() or rate == 0.0:
            break
        held = ~free
        step[free] = np.linalg.solve(a[np.ix_(free, free)], rhs[free] - a[np.ix_(free, held)] @ step[held])
        leaving = free & ((step < lo) | (step > hi))
        if not leaving.any():
            break
        step[leaving] = np.clip(step[leaving], lo[leaving], hi[leaving])
        free &= ~leaving
    return p @ np.clip(step, lo, hi)


@dataclass(frozen=True)
class ModelLearningPidnn(LearningWrapper[np.ndarray]):
    """A PIDNN that learns online by the gradient of the squared error through an FOPDT model.

    Parameters
    ----------
    network : PidnnController
        The designed network; its weights are the initial weights and the fall-back.
    model : FopdtModel
        The plant model the sensitivities run through (the identified model).
    settings : LearningSettings
        Rate (the NLMS step, 0 … 2), batch, weight box, dead band, fall-back limits.
    loss : {"iae", "ise", "itse"}
        What the step descends: Σ|e| (by reweighting e² with 1/|e|), Σe², or Σ(t − t0)·e² with t0
        the last set-point change.
    segment_guard : bool
        Reject the weights learned since the last segment of the same set-point step when this
        segment's IAE is worse by more than 0.5 %, and halve the rate (a trust region on the
        measured loss). Off by default: ``bench/learning.py --segment-guard`` shows it does not
        prevent the harm it is meant for (the loss is already worse when the first comparison
        can be made) and can reject useful steps.
    step_rule : {"nlms", "gauss-newton"}
        ``nlms``: a normalised step every ``settings.batch_samples`` learning samples;
        ``gauss-newton``: a damped Gauss–Newton step at each set-point change over the last
        ``segments_per_step`` segments (module docstring), the rate its fraction (1: full).
        It learns from set-point changes only.
    segments_per_step : int
        Segments (between set-point changes) one Gauss–Newton step fits: 2 for a profile that
        steps up and back down.
    damping : float
        The Gauss–Newton step's Marquardt λ (relative to the curvature).
    trust_radius : float
        Largest change of one relative weight θ in one Gauss–Newton step.
    """

    network: PidnnController
    model: FopdtModel
    settings: LearningSettings = LearningSettings(rate=0.1)
    loss: str = "iae"
    segment_guard: bool = False
    step_rule: str = "nlms"
    segments_per_step: int = 2
    damping: float = 0.3
    trust_radius: float = 0.1

    def __post_init__(self) -> None:
        if not is_learnable(self.network):  # the capability, not the class (servotune.kernel.kinds)
            raise TypeError("ModelLearningPidnn needs a PidnnController")
        if not isinstance(self.model, FopdtModel):
            raise TypeError("ModelLearningPidnn needs an FopdtModel")
        if self.loss not in LOSSES:
            raise ValueError(f"loss must be one of {LOSSES}, got {self.loss!r}")
        if self.step_rule not in STEP_RULES:
            raise ValueError(f"step_rule must be one of {STEP_RULES}, got {self.step_rule!r}")
        if not (isinstance(self.segments_per_step, int) and self.segments_per_step >= 1):
            raise ValueError(f"segments_per_step must be an integer >= 1, got {self.segments_per_step!r}")
        for name in ("damping", "trust_radius"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and np.isfinite(value) and value >= 0.0):
                raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")
        if self.step_rule == "gauss-newton" and self.segment_guard:
            raise ValueError("segment_guard belongs to the nlms step rule")
        w0 = self.network.weights
        half = self.settings.bound_fraction * self._scale
        object.__setattr__(self, "_w0", w0.copy())
        object.__setattr__(self, "_lower", w0 - half)
        object.__setattr__(self, "_upper", w0 + half)
        _ = self._plant  # discretised now, so a model that cannot be is refused here, not mid-run

    # Derived, so not fields: cached in the instance's __dict__ on first use (a frozen dataclass allows it).
    @cached_property
    def _scale(self) -> np.ndarray:
        # Each weight's scale: its size, but at least the settings' floor (the box and the step use it).
        return np.maximum(np.abs(self.network.weights), self.settings.bound_floor)

    @cached_property
    def _plant(self) -> DiscreteFopdt:
        return discretise(self.model, self.network.sample_time_s)

    def network_of(self, state: ModelLearningState) -> PidnnController:
        """The plain network with the weights ``state`` has learned."""
        return self.network.with_weights(state.weights)

    def initial_state(self, r: float = 0.0, y: float = 0.0, u: float = 0.0) -> ModelLearningState:
        """Bumpless start as ``PidnnController.initial_state``; sensitivities zero (the loop at rest).

        Parameters
        ----------
        r, y : float
            Set-point and measurement of the first sample [V].
        u : float
            The command the first sample should output [V].

        Returns
        -------
        ModelLearningState

        Raises
        ------
        ValueError
            If any of r, y, u is an array: the learning PIDNN runs one plant.
        """
        if np.ndim(r) or np.ndim(y) or np.ndim(u):
            raise ValueError("the learning PIDNN runs one plant: r, y and u must be scalars")
        z = np.zeros(9)
        return ModelLearningState(self.network.initial_state(r, y, u), self._w0.copy(), z,
                                  np.zeros((self._plant.buffer_length, 9)), z, z, z, 0.0, 0, (), 0, 0.0,
                                  True, False, 0, 0, "")

    def step(self, state: ModelLearningState, r: float, y: float) -> tuple[float, ModelLearningState]:
        """One sample: learn from e = r − y with the sensitivity of y, then the forward pass.

        The forward pass is :func:`servotune.kernel.pidnn.pidnn_forward` on floats, and the
        command :func:`servotune.kernel.saturation.clip`: with the rate at 0 this is the designed
        network's ``step`` exactly (tests/kernel/test_loop_definitions.py). The steps, on one
        working copy of the state (built into the new state once: the step runs once per sample on
        the rig): a set-point change closes a segment (:meth:`_close_segment`), a sample outside
        the error band is learned from (:meth:`_learn_from`), the windowed loss may fall back to
        the designed weights (:meth:`_fall_back`), and the forward pass carries the sensitivities
        on (:meth:`_forward`).

        Parameters
        ----------
        state : ModelLearningState
            What the previous sample left.
        r, y : float
            Set-point and measurement [V].

        Returns
        -------
        (u, state)
            The clipped command [V] and the state after this sample.
        """
        s, ts = self.settings, self.network.sample_time_s
        e_v = r - y
        losses = state.losses + (e_v * e_v,)
        if len(losses) > s.loss_window_samples:
            losses = losses[1:]
        since = 0.0 if r != state.r_prev else state.since_change_s + ts
        work = _Work(*state)
        work.losses, work.since_change_s, work.event, work.learned = losses, since, "", False
        if work.seg_weights is None:
            work.seg_weights = state.weights
        if state.k > 0 and r != state.r_prev:
            self._close_segment(work)
        work.seg_iae += abs(e_v) * ts
        if work.active and state.k > 0 and abs(e_v) >= s.error_band_v:
            self._learn_from(work, e_v)
        work.k = state.k + 1
        self._fall_back(work)
        u = self._forward(work, r, y)
        return u, work.frozen()

    def _close_segment(self, work: _Work) -> None:
        """A set-point change (from ``work.r_prev``) closes a segment: the Gauss–Newton step, the segment guard.

        Its IAE is compared with that of the last segment of the same step (same from → to): if
        the weights learned since made it worse, they are rejected (back to the weights that
        started that better segment) and the rate is halved — a trust region on the measured
        loss, so that learning cannot leave the loop worse than it found it for long.
        """
        if self.step_rule == "gauss-newton":
            self._gauss_newton_at_change(work)
        key = (work.seg_from, float(work.r_prev))
        last = next((m for m in work.memory if m[0] == key), None)
        if self.segment_guard and work.active and last is not None and work.seg_iae > _SEGMENT_TOLERANCE * last[1]:
            work.weights, work.acc_g, work.acc_n, work.n_acc = last[2], np.zeros(9), 0.0, 0
            work.rate_scale *= 0.5
            work.rejections += 1
        else:
            work.memory = tuple(m for m in work.memory if m[0] != key) + ((key, work.seg_iae, work.seg_weights),)
        work.seg_from, work.seg_iae, work.seg_weights = float(work.r_prev), 0.0, work.weights

    def _gauss_newton_at_change(self, work: _Work) -> None:
        """Keep the closed segment's linearisation about the weights it ran with, then step on the last
        ``segments_per_step`` of them."""
        s = self.settings
        if work.active and work.n_acc > 0 and work.acc_h is not None:
            theta_j = work.weights / self._scale
            closed = (work.acc_h, work.acc_g + work.acc_h @ theta_j)
            work.gn_memory = (work.gn_memory + (closed,))[-self.segments_per_step:]
        work.acc_g, work.acc_n, work.n_acc, work.acc_h = np.zeros(9), 0.0, 0, None
        gn_memory = work.gn_memory
        if work.active and len(gn_memory) == self.segments_per_step:
            # An array start (not 0) keeps the sums typed as arrays; 0-array + a is a exactly.
            h_sum = sum((m[0] for m in gn_memory), np.zeros_like(gn_memory[0][0]))
            b_sum = sum((m[1] for m in gn_memory), np.zeros_like(gn_memory[0][1]))
            d_theta = gauss_newton_step(h_sum, b_sum, work.weights / self._scale, self._lower / self._scale,
                                        self._upper / self._scale, s.rate, self.damping,
                                        self.trust_radius, s.tie_integral_weights)
            work.weights = np.clip(work.weights + d_theta * self._scale, self._lower, self._upper)
            work.updates += 1

    def _learn_from(self, work: _Work, e_v: float) -> None:
        """Accumulate one sample's gradient; an NLMS step when the batch is full (``gauss-newton``: its curvature).

        J = c·e², ∂J/∂w = −2·c·e·s_y; in relative coordinates s_θ = s_y·scale. ``itse`` weighs each
        error by the time since the set-point last changed (c = t − t0): the error of the first
        samples after a step no controller can avoid, the tail and overshoot it can. ``iae``
        reweights e² by 1/|e| (iteratively reweighted least squares): the step then follows the
        gradient of Σ|e|, the figure the loop is judged by.
        """
        s = self.settings
        since = work.since_change_s
        c = 1.0 if self.loss == "ise" else (since if self.loss == "itse" else 1.0 / max(abs(e_v), _IAE_FLOOR_V))
        s_theta = work.s_y * self._scale
        work.acc_g = work.acc_g + c * e_v * s_theta
        work.acc_n = work.acc_n + c * float(s_theta @ s_theta)
        work.n_acc += 1
        work.learned = True
        if self.step_rule == "gauss-newton":
            work.acc_h = c * np.outer(s_theta, s_theta) + (0.0 if work.acc_h is None else work.acc_h)
            return
        if work.n_acc < s.batch_samples:
            return
        dw = (work.rate_scale * s.rate * work.acc_g / (work.acc_n + _EPS)) * self._scale
        if s.tie_integral_weights:
            half = 0.5 * (dw[2] - dw[3])
            dw[2], dw[3] = half, -half
        work.weights = np.clip(work.weights + dw, self._lower, self._upper)
        work.acc_g, work.acc_n, work.n_acc = np.zeros(9), 0.0, 0
        work.updates += 1

    def _fall_back(self, work: _Work) -> None:
        """The windowed loss's check (``fall_back_check``): back to the designed weights, learning off."""
        s = self.settings
        if not (work.active and len(work.losses) == s.loss_window_samples):
            return
        work.baseline, fell_back = fall_back_check(s, work.k, work.baseline, work.losses)
        if fell_back is None or np.array_equal(work.weights, self._w0):
            return
        work.weights, work.acc_g, work.acc_n, work.n_acc = self._w0.copy(), np.zeros(9), 0.0, 0
        work.acc_h, work.gn_memory, work.active, work.event = None, (), False, fell_back
        work.fallbacks += 1

    def _forward(self, work: _Work, r: float, y: float) -> float:
        """The forward pass (as ``PidnnController.forward``) with the weights learned, its derivative with
        respect to them, and the model plant's sensitivity one sample on; the command [V]."""
        net = self.network
        ys = net.y_scale_v
        r_n, y_n = r / ys, y / ys
        w = work.weights.tolist()  # plain floats for the scalar pass
        w_py, w_iy, w_dy, o_p, o_i, o_d = w[1], w[3], w[5], w[6], w[7], w[8]
        ns = work.net_state
        s_yn = work.s_y / ys
        (net_p, net_i, net_d), (x_p, x_i, x_d), v = pidnn_forward(w, r_n, y_n, ns.x_i, ns.net_d_prev, ops=FLOATS)
        pre_i = ns.x_i + net_i  # the saturations' inputs, for their derivatives
        pre_d = net_d - ns.net_d_prev
        u_raw = net.u_scale_v * v
        u = clip(u_raw, net.u_min_v, net.u_max_v, ops=FLOATS)

        d_net_p = r_n * _EYE[0] + y_n * _EYE[1] + w_py * s_yn
        d_net_i = r_n * _EYE[2] + y_n * _EYE[3] + w_iy * s_yn
        d_net_d = r_n * _EYE[4] + y_n * _EYE[5] + w_dy * s_yn
        d_x_p = d_net_p if abs(net_p) < 1.0 else np.zeros(9)
        d_x_i = work.s_xi + d_net_i if abs(pre_i) < 1.0 else np.zeros(9)
        d_x_d = d_net_d - work.s_netd if abs(pre_d) < 1.0 else np.zeros(9)
        d_v = o_p * d_x_p + o_i * d_x_i + o_d * d_x_d + x_p * _EYE[6] + x_i * _EYE[7] + x_d * _EYE[8]
        clipped = u_raw < net.u_min_v or u_raw > net.u_max_v
        s_u = np.zeros(9) if clipped else net.u_scale_v * d_v

        # The model plant's sensitivity one sample on (servotune.kernel.plant.step, differentiated).
        p = self._plant
        hist = np.vstack([work.s_u_hist[1:], s_u])
        s_y_next = fopdt_next(p.a, p.b_new, p.b_old, work.s_y, *delayed_inputs(hist, p.delay_samples))
        work.net_state, work.s_y, work.s_u_hist = PidnnState(x_i, net_d), s_y_next, hist
        work.s_xi, work.s_netd, work.r_prev = d_x_i, d_net_d, float(r)
        return float(u)
