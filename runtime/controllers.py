"""Controllers for the runtime: loading controller files, bumpless start, PIDNN online learning.

Everything here is on the step contract of ``servotune.kernel.contract`` (``initial_state``,
``step(state, r, y) -> (u, state)``) and numpy only. The learning wrapper is written in plain
float arithmetic because it runs once per sample on the rig (the target is <= 30 µs per step);
``tests/runtime/test_controllers.py`` checks it against ``servotune.kernel.pidnn.PidnnController.forward``
and ``servotune.kernel.pidnn.shu_update`` sample by sample.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import NamedTuple, cast

import numpy as np

from servotune.kernel.contract import Controller, RangedController, State
from servotune.kernel.controller_file import load_controller_file
from servotune.kernel.errors import InputError
from servotune.kernel.kinds import is_learnable
from servotune.kernel.model import FopdtModel
from servotune.kernel.pidnn import PidnnController, PidnnState, pidnn_forward
from servotune.kernel.saturation import FLOATS, clip

# The learning settings and guard rails lived here before servotune.runtime.guard_rails: still importable from here.
from servotune.runtime.guard_rails import (  # noqa: F401 - re-exported
    LEARNING_RULES,
    MODEL_STEP_RULES,
    LearningSettings,
    LearningWrapper,
    fall_back_check,
)
from servotune.runtime.learning import ModelLearningPidnn

# What this module defines (the re-exported names are documented where they are defined).
__all__ = ["LearningPidnn", "LearningState", "bumpless_state", "load_controller", "with_learning"]


def load_controller(path: str | os.PathLike) -> tuple[RangedController, dict]:
    """The controller of a controller file and the file's whole object (``model``, ``method`` …)."""
    return load_controller_file(path)


def bumpless_state(controller: Controller[State], y0_v: float, u0_v: float = 0.0) -> State:
    """State for taking over a plant that reads ``y0_v`` while ``u0_v`` is applied.

    The set-point is taken equal to the measurement at the switch-over, so the first output is
    ``u0_v`` whatever the controller's gains (no kick from a set-point the plant has not seen);
    from rest (``y0_v = u0_v = 0``) this is the ``initial_state()`` the design simulator uses.
    """
    return controller.initial_state(float(y0_v), float(y0_v), float(u0_v))


# ---------------------------------------------------------------------------------------------
# PIDNN online learning with guard rails (the settings and the fall-back: servotune.runtime.guard_rails)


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


@dataclass(frozen=True)
class LearningPidnn(LearningWrapper[tuple[float, ...]]):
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

    def initial_state(self, r: float = 0.0, y: float = 0.0, u: float = 0.0) -> LearningState:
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
        network's ``step`` exactly (tests/kernel/test_loop_definitions.py). The steps: the previous
        step's learning sample is completed (:meth:`_accumulate`) and, when the batch is full,
        Shu's update applied (:meth:`_shu_update`); the windowed loss's fall-back
        (``fall_back_check``); the forward pass (:meth:`_forward`). Plain values pass between them
        and one state is built at the end: the step runs once per sample on the rig.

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
        s = self.settings
        ys = self.network.y_scale_v
        r_n, y_n = r / ys, y / ys
        e_v = r - y
        losses = state.losses + (e_v * e_v,)
        if len(losses) > s.loss_window_samples:
            losses = losses[1:]
        weights, acc_in, acc_out, n_acc = state.weights, state.acc_in, state.acc_out, state.n_acc
        active, updates, fallbacks, learned, event = state.active, state.updates, state.fallbacks, False, ""
        if active and state.prev is not None and abs(e_v) >= s.error_band_v:
            acc_in, acc_out = _accumulate(state.prev, acc_in, acc_out, r_n, y_n)
            n_acc += 1
            learned = True
            if n_acc >= s.batch_samples:
                weights = self._shu_update(weights, acc_in, acc_out, n_acc)
                acc_in, acc_out, n_acc = _ZERO6, _ZERO3, 0
                updates += 1
        k = state.k + 1
        baseline = state.baseline
        if active and len(losses) == s.loss_window_samples:
            baseline, fell_back = fall_back_check(s, k, baseline, losses)
            if fell_back is not None and weights != self._w0:
                weights, acc_in, acc_out, n_acc = self._w0, _ZERO6, _ZERO3, 0
                active, fallbacks, event = False, fallbacks + 1, fell_back
        u, net_state, new_prev = self._forward(weights, state, r_n, y_n)
        return u, LearningState(net_state, weights, new_prev, acc_in, acc_out, n_acc, losses, k, baseline, active,
                                learned, updates, fallbacks, event)

    def _shu_update(self, weights: tuple, acc_in: tuple, acc_out: tuple, n_acc: int) -> tuple:
        """The batch's update, clipped into the weight box.

        shu_update: W -= rate·dJ/dW with dJ/dW[j,i] = −2·w_out[j]·acc_in[j,i]/m, w_out -=
        rate·dJ/dw_out with dJ/dw_out = −2·acc_out/m (old w_out in both).
        """
        s = self.settings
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
        return tuple(lo[i] if w[i] < lo[i] else (hi[i] if w[i] > hi[i] else w[i]) for i in range(9))

    def _forward(self, weights: tuple, state: LearningState, r_n: float, y_n: float) -> tuple[float, PidnnState, tuple]:
        """The forward pass of ``PidnnController`` in floats: (u, the network's state, the signals the next step
        learns from)."""
        net, prev, ns = self.network, state.prev, state.net_state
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
        return float(u), PidnnState(x_i, net_d), new_prev


def _accumulate(prev: tuple, acc_in: tuple, acc_out: tuple, r_n: float, y_n: float) -> tuple[tuple, tuple]:
    """Complete the learning sample of the previous step (see ``LearningSample``): the batch's sums with it."""
    p_in_r, p_in_y, _, p_dv, hidden, dhidden, dnet, _ = prev
    delta = (r_n - y_n) * _sgn(y_n - p_in_y) * _sgn(p_dv)
    if delta == 0.0:
        return acc_in, acc_out
    a = list(acc_in)
    for j in range(3):
        g = delta * _sgn(dhidden[j]) * _sgn(dnet[j])
        a[2 * j] += g * p_in_r
        a[2 * j + 1] += g * p_in_y
    return tuple(a), (acc_out[0] + delta * hidden[0], acc_out[1] + delta * hidden[1], acc_out[2] + delta * hidden[2])


def with_learning(controller: Controller, settings: LearningSettings | None = None,
                  model: FopdtModel | None = None) -> LearningPidnn | ModelLearningPidnn:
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
        if model is None:
            raise InputError("the model-based learning rule needs the plant model (the controller file's)")
        return ModelLearningPidnn(network, model, settings, step_rule=settings.model_step_rule)
    return LearningPidnn(network, settings)
