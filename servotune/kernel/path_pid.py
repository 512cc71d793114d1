"""A PID feedback with a designed set-point path and a reference governor (numpy only; simulator and rig).

The 2-DOF PID shapes its set-point response with three numbers (b, c and a lead-lag filter). Issue
19's linear-programming bound (``servotune.design.prefilter_bound``) shows that this shape, not the
loop, is what keeps the paper step on the 27-model grid above 5 × its limit: with the same kind of
feedback, a set-point path of free shape meets the envelope's small steps and the paper step
together. This controller runs such a path:

    u = I − Kp·y − Kd·(y − y₋₁)/Ts + Σⱼ hⱼ·g[k − j],
    I ← I + Ki·Ts·(g − y) + Kt·Ts·(u − v)        (back-calculation; v the unclipped u),

where h is the path's FIR (its taps, one per sample) and g the *governed* set-point.

A linear path answers a 1000 RPM step with 100 times the command of a 10 RPM one, so large steps
would saturate and lose the shape the path was designed for. The governor keeps the loop linear:
it moves g towards the set-point r by the largest increment for which the command the nominal
linear loop will give (the stored step response of the command, ``governor_response_v``, over the
increments already made, corrected by how far the last command was from its prediction) stays
within ±``governor_limit_v`` over the response's horizon. While no increment is held back, g = r and
the loop is the designed linear one; a large step becomes a staircase of steps the loop answers
without saturating (every step of the staircase an answer of the designed shape, so the overshoot
of the whole stays that of the shape). This is a scalar reference governor (Gilbert and
Kolmanovsky); the integral's back-calculation still holds the plants the prediction misses.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from servotune.kernel.contract import FloatOrArray

__all__ = ["PATH_TAPS_MAX", "PathPidController", "PathPidState"]

PATH_TAPS_MAX = 2000  # a path or a governor horizon longer than this is a corrupt file (20 s at 10 ms)
_TINY = 1e-12  # a response sample this small cannot be moved by any increment: not a constraint


class PathPidState(NamedTuple):
    """Integral [V], previous measurement [V], the governed set-point's history (newest first) [V],
    the back-calculation correction for the next sample [V], the governed set-point [V], the
    predicted commands from this sample on [V], and the last command [V]."""

    integral_v: FloatOrArray
    y_prev_v: FloatOrArray
    history_v: np.ndarray
    correction_v: FloatOrArray
    governed_v: FloatOrArray
    predicted_v: np.ndarray
    u_prev_v: FloatOrArray


@dataclass(frozen=True)
class PathPidController:
    """PID feedback on the measurement, an FIR set-point path and a reference governor (module docstring).

    Parameters
    ----------
    kp, ki_per_s, kd_s : float
        The feedback's gains on −y (Ki on r − y too: the integral is the only set-point action
        besides the path).
    tracking_gain_per_s : float
        Kt [1/s] of the integral's back-calculation (>= 0).
    path_taps : tuple of float
        The path's impulse response hⱼ [V per V of set-point], one per sample from j = 0.
    governor_response_v : tuple of float
        The command of the nominal linear loop per volt of a set-point step [V/V], one per sample
        from the step on; its last value is taken as held beyond. Empty: no governor (the path
        answers every step linearly, saturating on large ones).
    governor_limit_v : float
        The governor keeps the predicted command within ±this [V] (> 0).
    sample_time_s : float
        Ts [s].
    u_min_v, u_max_v : float
        Actuator range [V].
    """

    kp: float
    ki_per_s: float
    kd_s: float
    tracking_gain_per_s: float
    path_taps: tuple[float, ...]
    governor_response_v: tuple[float, ...] = ()
    governor_limit_v: float = 10.0
    sample_time_s: float = 0.01
    u_min_v: float = -10.0
    u_max_v: float = 10.0
    # The taps and the response as arrays, made once: the rig's loop steps every 10 ms.
    _taps_a: np.ndarray = field(init=False, repr=False, compare=False)
    _resp_a: np.ndarray = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        for name in ("kp", "ki_per_s", "kd_s", "tracking_gain_per_s", "governor_limit_v", "sample_time_s",
                     "u_min_v", "u_max_v"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ValueError(f"{name} must be a finite number, got {value!r}")
        if self.sample_time_s <= 0.0 or self.tracking_gain_per_s < 0.0 or self.governor_limit_v <= 0.0:
            raise ValueError("sample_time_s and governor_limit_v must be > 0 and tracking_gain_per_s >= 0")
        if not self.u_min_v < self.u_max_v:
            raise ValueError(f"u_min_v ({self.u_min_v}) must be < u_max_v ({self.u_max_v})")
        for name, lo in (("path_taps", 1), ("governor_response_v", 0)):
            values = tuple(float(v) for v in getattr(self, name))
            if not lo <= len(values) <= PATH_TAPS_MAX or not all(math.isfinite(v) for v in values):
                raise ValueError(f"{name} must hold {lo}..{PATH_TAPS_MAX} finite numbers")
            object.__setattr__(self, name, values)
        object.__setattr__(self, "_taps_a", np.asarray(self.path_taps, dtype=float))
        object.__setattr__(self, "_resp_a", np.asarray(self.governor_response_v, dtype=float))

    def initial_state(self, r: FloatOrArray = 0.0, y: FloatOrArray = 0.0, u: FloatOrArray = 0.0) -> PathPidState:
        """The state whose first step at (r, y) outputs ``u``: the path's history at r, the
        governor settled at r with ``u`` as its predicted command.

        Parameters
        ----------
        r, y, u : float or ndarray
            Set-point, measurement and command of the first sample [V].

        Returns
        -------
        PathPidState
        """
        shape = np.broadcast_shapes(np.shape(r), np.shape(y), np.shape(u))
        r_a, y_a, u_a = (np.broadcast_to(np.asarray(v, dtype=float), shape).copy() for v in (r, y, u))
        ts = self.sample_time_s
        integral = u_a + self.kp * y_a - float(np.sum(self._taps_a)) * r_a - self.ki_per_s * ts * (r_a - y_a)
        history = np.repeat(r_a[None, ...], len(self.path_taps), axis=0)
        predicted = np.repeat(u_a[None, ...], max(len(self.governor_response_v), 1), axis=0)
        return PathPidState(_scalar(integral), _scalar(y_a), history, _scalar(0.0 * y_a), _scalar(r_a), predicted,
                            _scalar(u_a))

    def governed_increment(self, want: np.ndarray, base: np.ndarray) -> np.ndarray:
        """The increment of the governed set-point: ``want`` (r − g) cut to what keeps
        ``base + d·response`` within ±limit at every sample of the horizon (elementwise over plants).

        Parameters
        ----------
        want : ndarray
            r − g [V].
        base : ndarray
            The predicted commands without a new increment, shape (horizon, ...) [V].

        Returns
        -------
        ndarray
            d, between 0 and ``want``: 0 when no part of it is admissible.
        """
        resp = self._resp_a.reshape((-1,) + (1,) * (base.ndim - 1))
        lim = self.governor_limit_v
        moves = np.abs(resp) > _TINY
        safe = np.where(moves, resp, 1.0)
        a, b = (lim - base) / safe, (-lim - base) / safe  # where base + d·resp = ±lim
        hi = np.where(moves, np.maximum(a, b), np.inf).min(axis=0)
        lo = np.where(moves, np.minimum(a, b), -np.inf).max(axis=0)
        d = np.clip(want, np.minimum(lo, hi), hi)
        # Only towards r, never past it; an empty interval (the prediction is out of range already) holds g.
        d = np.where(want >= 0.0, np.clip(d, 0.0, np.maximum(want, 0.0)), np.clip(d, np.minimum(want, 0.0), 0.0))
        return np.where(lo <= hi, d, 0.0)

    def step(self, state: PathPidState, r: FloatOrArray, y: FloatOrArray) -> tuple[FloatOrArray, PathPidState]:
        """One sample of the law (module docstring).

        Parameters
        ----------
        state : PathPidState
        r, y : float or ndarray
            Set-point and measurement [V].

        Returns
        -------
        (u, PathPidState)
        """
        ts = self.sample_time_s
        y_a = np.asarray(y, dtype=float)
        governed = np.asarray(state.governed_v, dtype=float)
        want = np.asarray(r, dtype=float) - governed
        predicted = state.predicted_v
        if self.governor_response_v:
            # The commands predicted from here on, corrected by the last one's miss (load, model error).
            bias = np.asarray(state.u_prev_v, dtype=float) - predicted[0]
            predicted = np.concatenate([predicted[1:], predicted[-1:]], axis=0)
            d = self.governed_increment(want, predicted + bias)
            resp = self._resp_a.reshape((-1,) + (1,) * (predicted.ndim - 1))
            predicted = predicted + d * resp
        else:
            d = want
        governed = governed + d
        history = np.concatenate([np.broadcast_to(governed, state.history_v.shape[1:])[None, ...],
                                  state.history_v[:-1]], axis=0)
        integral = state.integral_v + self.ki_per_s * ts * (governed - y_a) + state.correction_v
        path = np.tensordot(self._taps_a, history, 1)
        raw = integral - self.kp * y_a - self.kd_s * (y_a - state.y_prev_v) / ts + path
        u = np.clip(raw, self.u_min_v, self.u_max_v)
        correction = self.tracking_gain_per_s * ts * (u - raw)
        return _scalar(u), PathPidState(_scalar(integral), _scalar(y_a), history, _scalar(correction),
                                        _scalar(governed), predicted, _scalar(u))

    def scaled(self, factor: float) -> PathPidController:
        """The same law for an output measured in units ``factor`` times smaller (gains, taps and
        the governor's response per volt of set-point times ``factor``; ``servotune.kernel.rig``).

        Parameters
        ----------
        factor : float

        Returns
        -------
        PathPidController
        """
        return dataclasses.replace(self, kp=self.kp * factor, ki_per_s=self.ki_per_s * factor,
                                   kd_s=self.kd_s * factor, path_taps=tuple(v * factor for v in self.path_taps),
                                   governor_response_v=tuple(v * factor for v in self.governor_response_v))


def _scalar(x: FloatOrArray) -> FloatOrArray:
    # Floats stay floats on the rig path (a 0-d array would leak into logs and JSON).
    if type(x) is float:
        return x
    return float(x) if np.ndim(x) == 0 else x
