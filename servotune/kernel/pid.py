"""Discrete PID controller on the step contract (numpy only; runs in the simulator and on the rig).

Parallel form at sample time Ts, rectangular (forward-inclusive) integral and backward-difference
derivative:

    u[k] = Kp·(b·r − y) + Ki·Ts·Σ_{i<=k} e[i] + Kd·(e_d[k] − e_d[k−1])/Ts,
    e = r − y,  e_d = c·r − y,

with set-point weights b (proportional) and c (derivative; c = 0 is derivative on measurement),
an optional first-order derivative filter, output clamped to [u_min, u_max], and anti-windup by
conditional integration (the integral is frozen while the output is saturated in the direction the
error pushes) with the integral itself kept inside the actuator range (the default), by that clamp
alone, by back-calculation (the integral is driven back by Kt·Ts·(sat(v) − v), Åström & Hägglund's
tracking with Tt = √(Ti·Td) for a PID, Ti for a PI; the integral is not clamped then, see
``CLAMPED``), or not at all ("none").
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from servotune.kernel.contract import FloatOrArray
from servotune.kernel.saturation import clip

ANTI_WINDUP = ("conditional", "clamp", "back-calculation", "none")
# The schemes whose integral is also kept inside the actuator range. Not back-calculation: its
# tracking already bounds the integral, and with a set-point weight b < 1 the steady state needs
# integral = u + Kp·(1 − b)·r, beyond the actuator's range at high speed (about 25 V at 1200 RPM
# for Kp 8.4, b 0.5 on the CE110), so a clamp there would leave a steady-state error.
CLAMPED = ("conditional", "clamp")
FORMS = ("parallel", "ideal")


class PidState(NamedTuple):
    """Integral term [V], previous derivative error [V], previous derivative term [V], and the
    set-point filter's lag state [V] (None without a set-point filter)."""

    integral_v: FloatOrArray
    e_d_prev_v: FloatOrArray
    d_prev_v: FloatOrArray
    setpoint_lag_v: FloatOrArray | None = None


@dataclass(frozen=True)
class PidController:
    """PID in parallel form: u = Kp·e + Ki·∫e + Kd·de/dt (Ki in 1/s, Kd in s).

    Parameters
    ----------
    kp, ki_per_s, kd_s : float
        Parallel-form gains.
    sample_time_s : float
        Ts [s].
    u_min_v, u_max_v : float
        Actuator range [V].
    setpoint_weight_p, setpoint_weight_d : float
        b and c above (1 and 1: the textbook PID on the error).
    derivative_filter_n : float or None
        N of the filter Kd·s/(1 + Kd/(Kp·N)·s); None for the pure backward difference.
    anti_windup : {"conditional", "clamp", "back-calculation", "none"}
        "clamp" only keeps the integral inside the actuator range; "back-calculation" instead tracks
        the saturated output with ``tracking_gain_per_s`` (no clamp); "none" is the linear PID.
    tracking_gain_per_s : float or None
        Kt [1/s] of back-calculation; None: 1/Tt with Tt = √(Ti·Td) (PID) or Ti (PI), Ti = Kp/Ki.
    setpoint_filter_s : float
        Tf [s] of the lead-lag set-point filter (1 + a·Tf·s)/(1 + Tf·s) the law sees instead of r
        (backward Euler); 0: no filter. It shapes the set-point response beyond b and c and
        leaves the feedback loop (and its margins) as they are.
    setpoint_lead : float
        a of that filter (1: no filter; below 1 a lag, above a lead).
    """

    kp: float
    ki_per_s: float
    kd_s: float
    sample_time_s: float = 0.01
    u_min_v: float = -10.0
    u_max_v: float = 10.0
    setpoint_weight_p: float = 1.0
    setpoint_weight_d: float = 1.0
    derivative_filter_n: float | None = None
    anti_windup: str = "conditional"
    tracking_gain_per_s: float | None = None
    setpoint_filter_s: float = 0.0
    setpoint_lead: float = 1.0

    def __post_init__(self) -> None:
        for name in ("kp", "ki_per_s", "kd_s", "sample_time_s", "u_min_v", "u_max_v",
                     "setpoint_weight_p", "setpoint_weight_d"):
            value = getattr(self, name)
            if not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ValueError(f"{name} must be a finite number, got {value!r}")
        if self.sample_time_s <= 0.0:
            raise ValueError("sample_time_s must be > 0")
        if not self.u_min_v < self.u_max_v:
            raise ValueError(f"u_min_v ({self.u_min_v}) must be < u_max_v ({self.u_max_v})")
        if self.anti_windup not in ANTI_WINDUP:
            raise ValueError(f"anti_windup must be one of {ANTI_WINDUP}, got {self.anti_windup!r}")
        n = self.derivative_filter_n
        if n is not None and (not math.isfinite(n) or n <= 0.0):
            raise ValueError(f"derivative_filter_n must be > 0 or None, got {n!r}")
        kt = self.tracking_gain_per_s
        if kt is not None and (isinstance(kt, bool) or not isinstance(kt, (int, float)) or not math.isfinite(kt)
                               or kt < 0.0):
            raise ValueError(f"tracking_gain_per_s must be >= 0 or None, got {kt!r}")
        for name in ("setpoint_filter_s", "setpoint_lead"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ValueError(f"{name} must be a finite number, got {value!r}")
        if self.setpoint_filter_s < 0.0:
            raise ValueError(f"setpoint_filter_s must be >= 0, got {self.setpoint_filter_s!r}")

    def tracking_gain(self) -> float:
        """Kt [1/s] of back-calculation: the given one, else 1/√(Ti·Td) (PID) or 1/Ti (PI); 0 for a P or PD.

        Returns
        -------
        float
        """
        if self.tracking_gain_per_s is not None:
            return float(self.tracking_gain_per_s)
        if self.ki_per_s == 0.0 or self.kp == 0.0:
            return 0.0
        ti = abs(self.kp / self.ki_per_s)
        td = abs(self.kd_s / self.kp)
        tt = math.sqrt(ti * td) if td > 0.0 else ti
        # Tt no shorter than one sample: a faster tracking loop would ring at the Nyquist rate.
        return 1.0 / max(tt, self.sample_time_s)

    @classmethod
    def from_ideal(cls, kp: float, ki_ideal_per_s: float, kd_ideal_s: float, **kwargs) -> PidController:
        """From the ideal form u = Kp·(e + Ki·∫e + Kd·de/dt), Ki = 1/T_N, Kd = T_V.

        Parameters
        ----------
        kp : float
            Proportional gain.
        ki_ideal_per_s : float
            1/T_N [1/s].
        kd_ideal_s : float
            T_V [s].
        **kwargs
            The other ``PidController`` arguments (sample time, limits, weights...).

        Returns
        -------
        PidController
            The same law in parallel form.
        """
        return cls(kp=kp, ki_per_s=kp * ki_ideal_per_s, kd_s=kp * kd_ideal_s, **kwargs)

    def ideal_gains(self) -> tuple[float, float, float]:
        """(Kp, 1/T_N, T_V) of the ideal form; requires Kp != 0."""
        if self.kp == 0.0:
            raise ValueError("the ideal form needs Kp != 0")
        return self.kp, self.ki_per_s / self.kp, self.kd_s / self.kp

    def _filter_time_s(self) -> float:
        if self.derivative_filter_n is None or self.kd_s == 0.0 or self.kp == 0.0:
            return 0.0
        return abs(self.kd_s / (self.kp * self.derivative_filter_n))

    def initial_state(self, r: FloatOrArray = 0.0, y: FloatOrArray = 0.0, u: FloatOrArray = 0.0) -> PidState:
        """State whose first step at (r, y) outputs ``u``: a bumpless start (:func:`pid_start`).

        Parameters
        ----------
        r, y : float or ndarray
            Set-point and measurement of the first sample [V].
        u : float or ndarray
            The command the first sample should output [V].

        Returns
        -------
        PidState
            Floats for scalar inputs, arrays (elementwise) otherwise.
        """
        r = np.asarray(r, dtype=float)
        y = np.asarray(y, dtype=float)
        integral, e_d, zero, _ = pid_start(self.kp, self.ki_per_s, self.setpoint_weight_p, self.setpoint_weight_d,
                                           self.sample_time_s, self.u_min_v, self.u_max_v, self.anti_windup,
                                           r, y, np.asarray(u, dtype=float))
        # The filter starts at rest at r: the first sample's filtered set-point is r itself.
        return PidState(_scalar(integral), _scalar(e_d), _scalar(zero), _scalar(r))

    def step(self, state: PidState, r: FloatOrArray, y: FloatOrArray) -> tuple[FloatOrArray, PidState]:
        """One sample of the control law (:func:`pid_law`); see the module docstring.

        Parameters
        ----------
        state : PidState
            The controller's state before this sample.
        r, y : float or ndarray
            Set-point and measurement [V] (arrays: many plants at once).

        Returns
        -------
        (u, PidState)
            The clipped command [V] and the state after this sample.
        """
        lag = state.setpoint_lag_v
        if self.setpoint_filter_s > 0.0:
            lag, r = setpoint_filter(self.setpoint_filter_s, self.setpoint_lead, self.sample_time_s,
                                     r if lag is None else lag, r)
            lag = _scalar(lag)
        u, integral, e_d, d = pid_law(self.kp, self.ki_per_s, self.kd_s, self.setpoint_weight_p,
                                      self.setpoint_weight_d, self.sample_time_s, self._filter_time_s(),
                                      self.u_min_v, self.u_max_v, self.anti_windup, state, r, y,
                                      tracking_gain_per_s=(self.tracking_gain()
                                                           if self.anti_windup == "back-calculation" else 0.0))
        return _scalar(u), PidState(_scalar(integral), e_d, d, lag)


def setpoint_filter(filter_time_s: FloatOrArray, lead: FloatOrArray, sample_time_s: float, lag_v: FloatOrArray,
                    r: FloatOrArray) -> tuple:
    """One sample of the lead-lag set-point filter (1 + a·Tf·s)/(1 + Tf·s), backward Euler.

    Written as a + (1 − a)/(1 + Tf·s): the lag state moves towards r by Ts/(Tf + Ts) of the
    gap, and the filtered set-point is a·r + (1 − a)·lag (elementwise: arrays over candidates).

    Parameters
    ----------
    filter_time_s, lead : float or ndarray
        Tf [s] (> 0) and a.
    sample_time_s : float
        Ts [s].
    lag_v, r : float or ndarray
        The lag's previous state and this sample's set-point [V].

    Returns
    -------
    (lag, r_filtered) : tuple
        The lag's new state and the set-point the law sees [V].
    """
    lag = lag_v + sample_time_s / (filter_time_s + sample_time_s) * (r - lag_v)
    return lag, lead * r + (1.0 - lead) * lag


def pid_start(kp: FloatOrArray, ki_per_s: FloatOrArray, weight_p: FloatOrArray, weight_d: FloatOrArray,
              sample_time_s: float, u_min_v: float, u_max_v: float, anti_windup: str, r: FloatOrArray,
              y: FloatOrArray, u: FloatOrArray) -> PidState:
    """The state whose first :func:`pid_law` sample at (r, y) outputs ``u`` (bumpless start).

    The derivative starts at rest (its previous error is this sample's, its filter at zero), so
    u = Kp·(b·r − y) + integral + Ki·Ts·e: the integral is set to make up the rest, kept inside
    the actuator range when ``anti_windup`` is one of ``CLAMPED``.

    Parameters
    ----------
    kp, ki_per_s : float or ndarray
        Proportional and integral gains (Ki in 1/s).
    weight_p, weight_d : float or ndarray
        Set-point weights b and c.
    sample_time_s : float
        Ts [s].
    u_min_v, u_max_v : float
        Actuator range [V].
    anti_windup : {"conditional", "clamp", "back-calculation", "none"}
        As :class:`PidController`.
    r, y, u : float or ndarray
        Set-point, measurement and command of the first sample [V].

    Returns
    -------
    PidState
        Integral, previous derivative error and derivative term (zero).
    """
    e = r - y
    e_d = weight_d * r - y
    integral = u - kp * (weight_p * r - y) - ki_per_s * sample_time_s * e
    if anti_windup in CLAMPED:
        integral = clip(integral, u_min_v, u_max_v)
    return PidState(integral, e_d, np.zeros_like(e))


def pid_law(kp: FloatOrArray, ki_per_s: FloatOrArray, kd_s: FloatOrArray, weight_p: FloatOrArray,
            weight_d: FloatOrArray, sample_time_s: float, filter_time_s: float, u_min_v: float, u_max_v: float,
            anti_windup: str, state: PidState, r: FloatOrArray, y: FloatOrArray,
            tracking_gain_per_s: FloatOrArray = 0.0) -> tuple[FloatOrArray, FloatOrArray, FloatOrArray, FloatOrArray]:
    """One sample of the discrete PID, the one definition :class:`PidController` and the design's
    vectorised PID loop both run (elementwise: gains, state and signals may be arrays).

    Parameters
    ----------
    kp, ki_per_s, kd_s : float or ndarray
        Parallel-form gains (Ki in 1/s, Kd in s).
    weight_p, weight_d : float or ndarray
        Set-point weights b and c.
    sample_time_s : float
        Ts [s].
    filter_time_s : float
        Time constant of the derivative filter [s]; 0 for the pure backward difference.
    u_min_v, u_max_v : float
        Actuator range [V].
    anti_windup : {"conditional", "clamp", "back-calculation", "none"}
        As :class:`PidController`.
    state : PidState
        Integral, previous derivative error and previous derivative term.
    r, y : float or ndarray
        Set-point and measurement [V].
    tracking_gain_per_s : float or ndarray
        Kt [1/s] of back-calculation (read only when ``anti_windup`` is "back-calculation").

    Returns
    -------
    (u, integral, e_d, d) : tuple
        The clipped command [V] and the next state's three parts.
    """
    ts = sample_time_s
    e = r - y
    e_d = weight_d * r - y
    d_raw = kd_s * (e_d - state.e_d_prev_v)
    d = d_raw / ts if filter_time_s == 0.0 else (filter_time_s * state.d_prev_v + d_raw) / (filter_time_s + ts)
    p = kp * (weight_p * r - y)
    integral = state.integral_v + ki_per_s * ts * e
    v = p + integral + d
    if anti_windup == "conditional":
        # Freeze the integral while saturated and the error would wind it further (the sign of
        # Ki says which way the error winds it: negative gains drive a reverse-acting plant).
        wind = ki_per_s * e
        winding = ((v > u_max_v) & (wind > 0)) | ((v < u_min_v) & (wind < 0))
        # (a plain bool on floats, the rig's path: np.where would make it a 0-d array)
        integral = ((state.integral_v if winding else integral) if type(winding) is bool
                    else np.where(winding, state.integral_v, integral))
        v = p + integral + d
    u = clip(v, u_min_v, u_max_v)
    if anti_windup == "back-calculation":
        # This sample's output is v clipped; the next sample's integral is pulled back by how far
        # v went beyond the actuator, at the tracking rate.
        integral = integral + tracking_gain_per_s * ts * (u - v)
    if anti_windup in CLAMPED:
        integral = clip(integral, u_min_v, u_max_v)
    return u, integral, e_d, d


def _scalar(x: FloatOrArray) -> FloatOrArray:
    # Keep floats as floats on the rig path (a 0-d array would leak into logs and JSON).
    if type(x) is float:
        return x
    return float(x) if np.ndim(x) == 0 else x
