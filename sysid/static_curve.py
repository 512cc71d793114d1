"""The static curve of a servo from a staircase record: dead band per direction, offset and gain.

A DC servo is a Hammerstein plant: a static nonlinearity (the dead band that Coulomb friction
makes, shifted by the drive's offset) followed by the linear dynamics an FOPDT or P2D describes.
On the moving branches the settled speed is

    y = K·(u − u₊)  for y > 0,        y = K·(u − u₋)  for y < 0,

with u₊ > u₋ the commands where each branch crosses zero speed. The dead band's half-width is
(u₊ − u₋)/2 (the Coulomb friction in command volts) and the command offset is −(u₊ + u₋)/2 (the
drive's offset: adding it to the command centres the band on zero).

The fit reads the end of every held level (``SETTLED_FRACTION`` of it), checks that the level had
settled (what drift is left across that window), and fits the three parameters (K, K·u₊, K·u₋) by
linear least squares on the moving levels. The 95 % intervals come from the residual scatter about
the lines (so a curve that is not straight widens them) or from the levels' own standard errors,
whichever is larger, by the delta method. Levels a stuck motor held at zero speed do not enter the
lines; those approached from rest bracket the breakaway (static friction) command.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from servotune.kernel.errors import InputError
from servotune.kernel.model import RPM_PER_VOLT

# The last third of each level is read as its settled value (a 3 s hold on the CE110, 6.8 T,
# leaves about 1 % of the step at its start).
SETTLED_FRACTION = 1.0 / 3.0
SETTLED_DRIFT = 0.02
MIN_LEVEL_SAMPLES = 20
# A level counts as moving when its mean speed is clearly off zero: above 2 RPM and 6 standard errors.
MOVING_MIN_V = 2.0 / RPM_PER_VOLT
MOVING_SE = 6.0
BATCHES = 5  # batch means: the standard error of a mean whose samples carry ripple and filtered noise


@dataclass(frozen=True)
class Level:
    """One held level of the record.

    Attributes
    ----------
    u_v : float
        The command [V].
    y_v : float
        Mean settled output [V].
    se_v : float
        Its standard error [V] (batch means).
    start_s : float
        When the level began [s].
    moving : bool
        The output is clearly off zero.
    settled : bool
        The two halves of the settled window agree.
    from_rest : bool
        The level before it (or the start) held the motor at zero speed.
    """

    u_v: float
    y_v: float
    se_v: float
    start_s: float
    moving: bool
    settled: bool
    from_rest: bool

    def to_dict(self) -> dict:
        return {"u_v": self.u_v, "y_v": self.y_v, "se_v": self.se_v, "start_s": self.start_s,
                "moving": self.moving, "settled": self.settled, "from_rest": self.from_rest}


@dataclass(frozen=True)
class StaticCurve:
    """The fitted static curve (``None`` for a direction the record never moved in).

    Attributes
    ----------
    gain : float
        K, the common slope of the moving branches [V/V].
    zero_up_v, zero_down_v : float or None
        u₊ and u₋: the commands where the branches cross zero speed [V].
    dead_band_v : float or None
        (u₊ − u₋)/2, the half-width of the dead band [V].
    offset_v : float or None
        −(u₊ + u₋)/2, the command offset [V] (add it to the command to centre the band).
    ci95 : dict
        95 % intervals ``[low, high]`` of ``gain``, ``zero_up_v``, ``zero_down_v``,
        ``dead_band_v``, ``offset_v``.
    gain_up, gain_down : float or None
        The slope of each branch fitted on its own (an asymmetric drive shows here).
    breakaway_up_v, breakaway_down_v : tuple or None
        (highest |u| that stayed stuck from rest, lowest |u| that broke away from rest) [V]:
        a bracket of the static friction in command volts, each end None if not seen.
    residual_std_v : float
        Scatter of the moving levels about the lines [V].
    levels : tuple of Level
    warnings : tuple of str
    """

    gain: float
    zero_up_v: float | None
    zero_down_v: float | None
    dead_band_v: float | None
    offset_v: float | None
    ci95: dict
    gain_up: float | None
    gain_down: float | None
    breakaway_up_v: tuple | None
    breakaway_down_v: tuple | None
    residual_std_v: float
    levels: tuple = field(default=(), repr=False)
    warnings: tuple = ()

    def speed_v(self, u_v) -> np.ndarray:
        """The fitted curve at ``u_v``: the moving branches, 0 inside the band [V]."""
        u = np.asarray(u_v, dtype=float)
        up = self.gain * (u - self.zero_up_v) if self.zero_up_v is not None else np.zeros_like(u)
        down = self.gain * (u - self.zero_down_v) if self.zero_down_v is not None else np.zeros_like(u)
        return np.where(up > 0.0, up, np.where(down < 0.0, down, 0.0))

    def to_dict(self) -> dict:
        """The JSON object of ``servotune experiment fit-staircase --json``."""
        return {"gain": self.gain, "zero_up_v": self.zero_up_v, "zero_down_v": self.zero_down_v,
                "dead_band_v": self.dead_band_v, "offset_v": self.offset_v,
                "ci95": {k: list(v) for k, v in self.ci95.items()},
                "gain_up": self.gain_up, "gain_down": self.gain_down,
                "breakaway_up_v": None if self.breakaway_up_v is None else list(self.breakaway_up_v),
                "breakaway_down_v": None if self.breakaway_down_v is None else list(self.breakaway_down_v),
                "residual_std_v": self.residual_std_v, "warnings": list(self.warnings),
                "levels": [lv.to_dict() for lv in self.levels],
                "units": {"gain": "V/V", "zero_up_v": "V", "zero_down_v": "V", "dead_band_v": "V", "offset_v": "V"}}


def held_levels(t_s, u_v, y_v, min_samples: int = MIN_LEVEL_SAMPLES) -> list[Level]:
    """The held levels of a record and their settled outputs.

    Parameters
    ----------
    t_s, u_v, y_v : array_like, shape (n,)
        Time [s], command [V] and output [V].
    min_samples : int
        Shorter runs of a constant command are skipped.

    Returns
    -------
    list of Level
        In the order of the record.
    """
    t = np.asarray(t_s, dtype=float)
    u = np.asarray(u_v, dtype=float)
    y = np.asarray(y_v, dtype=float)
    levels: list[Level] = []
    at_rest = True  # a staircase starts from rest unless its first level shows motion
    previous = None
    for a, b, n_win in _level_windows(u, min_samples):
        window = y[b - n_win:b]
        tw = t[b - n_win:b]
        mean = float(window.mean())
        slope, intercept = np.polyfit(tw - tw.mean(), window, 1)
        detrended = window - (intercept + slope * (tw - tw.mean()))
        batches = np.array([part.mean() for part in np.array_split(detrended, BATCHES)])
        se = float(batches.std(ddof=1) / math.sqrt(BATCHES))
        # Settled: what is left of the transient drifts across the window by less than its noise
        # allows plus 2 % of the step into the level (a 5 T hold leaves under 1 %) and 2 mV.
        drift = abs(float(slope)) * float(tw[-1] - tw[0])
        jump = abs(mean - previous) if previous is not None else abs(mean)
        settled = drift <= 8.0 * se + SETTLED_DRIFT * jump + 0.002
        moving = abs(mean) > max(MOVING_MIN_V, MOVING_SE * se)
        levels.append(Level(float(u[a]), mean, se, float(t[a]), bool(moving), bool(settled), at_rest))
        at_rest = not moving
        previous = mean
    return levels


def _level_windows(u: np.ndarray, min_samples: int):
    """(start, end, window length) of each run of a constant command of at least ``min_samples``."""
    edges = np.flatnonzero(np.abs(np.diff(u)) > 1e-9) + 1
    for a, b in zip(np.concatenate([[0], edges]), np.concatenate([edges, [u.size]])):
        if b - a >= min_samples:
            yield int(a), int(b), max(10, int(SETTLED_FRACTION * (b - a)))


def settled_windows(t_s, u_v, y_v, min_window: int) -> list[tuple[float, np.ndarray]]:
    """The settled end of every held level (the windows :func:`held_levels` reads) of ``min_window`` or more.

    Parameters
    ----------
    t_s, u_v, y_v : array_like, shape (n,)
        The record.
    min_window : int
        Shorter windows are skipped.

    Returns
    -------
    list of (float, ndarray)
        The level's command [V] and its window of output [V].
    """
    u = np.asarray(u_v, dtype=float)
    y = np.asarray(y_v, dtype=float)
    return [(float(u[a]), y[b - n:b]) for a, b, n in _level_windows(u, MIN_LEVEL_SAMPLES) if n >= min_window]


def _line_fit(levels: list[Level]) -> tuple[np.ndarray, np.ndarray, float, int]:
    """(θ, cov, residual std, dof) of y = K·u + c₊·[y>0] + c₋·[y<0] over moving levels."""
    u = np.array([lv.u_v for lv in levels])
    y = np.array([lv.y_v for lv in levels])
    se = np.array([lv.se_v for lv in levels])
    up = y > 0.0
    cols = [u]
    if up.any():
        cols.append(up.astype(float))
    if (~up).any():
        cols.append((~up).astype(float))
    x = np.column_stack(cols)
    theta, *_ = np.linalg.lstsq(x, y, rcond=None)
    resid = y - x @ theta
    dof = y.size - x.shape[1]
    s2 = float(resid @ resid / dof) if dof > 0 else float("inf")
    s2 = max(s2, float(np.mean(se ** 2)))  # never tighter than the levels' own noise
    cov = s2 * np.linalg.inv(x.T @ x)
    return theta, cov, math.sqrt(s2), dof


def _t95(dof: int) -> float:
    from scipy.stats import t as student

    return float(student.ppf(0.975, max(dof, 1)))


def _interval(value: float, grad: np.ndarray, cov: np.ndarray, q: float) -> tuple[float, float]:
    half = q * math.sqrt(max(float(grad @ cov @ grad), 0.0))
    return (value - half, value + half)


def _breakaway(levels: list[Level], sign: int) -> tuple | None:
    stuck = [abs(lv.u_v) for lv in levels if lv.from_rest and not lv.moving and lv.u_v * sign > 0]
    broke = [abs(lv.u_v) for lv in levels if lv.from_rest and lv.moving and lv.y_v * sign > 0]
    if not stuck and not broke:
        return None
    return (max(stuck) if stuck else None, min(broke) if broke else None)


def fit_static_curve(t_s, u_v, y_v) -> StaticCurve:
    """Fit the static curve (dead band per direction, offset, gain) to a staircase record.

    Parameters
    ----------
    t_s, u_v, y_v : array_like, shape (n,)
        Time [s], command [V], output [tacho V] of a record of held levels
        (``servotune experiment staircase``).

    Returns
    -------
    StaticCurve

    Raises
    ------
    InputError
        Fewer than two settled moving levels in any direction, or no two of them at different
        commands.
    """
    levels = held_levels(t_s, u_v, y_v)
    warnings = []
    unsettled = [lv for lv in levels if not lv.settled]
    if unsettled:
        warnings.append(f"{len(unsettled)} level(s) had not settled (at {', '.join(f'{lv.u_v:g}' for lv in unsettled)}"
                        " V) and were left out: hold each level longer (5 T or more)")
    moving = [lv for lv in levels if lv.moving and lv.settled]
    n_up = sum(lv.y_v > 0 for lv in moving)
    n_down = sum(lv.y_v < 0 for lv in moving)
    if max(n_up, n_down) < 2 or len(moving) <= 1 + (n_up > 0) + (n_down > 0):
        raise InputError(f"{len(levels)} held level(s), {n_up} moving forward and {n_down} backward: the static "
                         "curve needs three or more settled moving levels, two of them in one direction "
                         "(record one with 'servotune experiment staircase')")
    for name, n in (("forward", n_up), ("backward", n_down)):
        if n < 2:
            warnings.append(f"fewer than two moving levels {name}: that branch of the dead band is not measured")
    theta, cov, resid_std, dof = _line_fit(moving)
    q = _t95(dof)
    k = float(theta[0])
    ci: dict = {"gain": _interval(k, np.eye(theta.size)[0], cov, q)}
    zero: dict = {1: None, -1: None}
    grads: dict = {}
    col = 1
    for sign, n in ((1, n_up), (-1, n_down)):
        if n == 0:
            continue
        c = float(theta[col])
        if n >= 2:
            g = np.zeros(theta.size)
            g[0], g[col] = c / k ** 2, -1.0 / k  # u0 = −c/K
            zero[sign] = -c / k
            grads[sign] = g
        col += 1
    out: dict = {"zero_up_v": zero[1], "zero_down_v": zero[-1], "dead_band_v": None, "offset_v": None}
    if zero[1] is not None:
        ci["zero_up_v"] = _interval(zero[1], grads[1], cov, q)
    if zero[-1] is not None:
        ci["zero_down_v"] = _interval(zero[-1], grads[-1], cov, q)
    if zero[1] is not None and zero[-1] is not None:
        out["dead_band_v"] = 0.5 * (zero[1] - zero[-1])
        out["offset_v"] = -0.5 * (zero[1] + zero[-1])
        ci["dead_band_v"] = _interval(out["dead_band_v"], 0.5 * (grads[1] - grads[-1]), cov, q)
        ci["offset_v"] = _interval(out["offset_v"], -0.5 * (grads[1] + grads[-1]), cov, q)
        if out["dead_band_v"] < 0.0:
            warnings.append("the branches overlap (negative dead band): check the sign of the output")
    per_direction = {}
    for sign in (1, -1):
        branch = [lv for lv in moving if lv.y_v * sign > 0]
        if len({lv.u_v for lv in branch}) >= 2:
            per_direction[sign] = float(np.polyfit([lv.u_v for lv in branch], [lv.y_v for lv in branch], 1)[0])
    if 1 in per_direction and -1 in per_direction:
        lo, hi = ci["gain"]
        if abs(per_direction[1] - per_direction[-1]) > 2.0 * (hi - lo):
            warnings.append(f"the branches' slopes differ ({per_direction[1]:.4g} forward, {per_direction[-1]:.4g} "
                            "backward): the drive or the friction is asymmetric")
    return StaticCurve(gain=k, ci95=ci, gain_up=per_direction.get(1), gain_down=per_direction.get(-1),
                       breakaway_up_v=_breakaway(levels, 1), breakaway_down_v=_breakaway(levels, -1),
                       residual_std_v=resid_std, levels=tuple(levels), warnings=tuple(warnings), **out)


def dead_band_start(t_s, u_v, y_v, settled_samples: int = 20) -> str | None:
    """A warning when a step record starts (or ends) with the motor at rest under a nonzero command.

    A step from inside the dead band mixes the band into K and the offset (0 → 1 V on a motor
    with 0.2 V of Coulomb friction gives K·0.8); a step between two moving levels does not.

    Parameters
    ----------
    t_s, u_v, y_v : array_like
        The record; the first and last ``settled_samples`` are read as its settled ends.
    settled_samples : int
        Samples at each end taken as settled.

    Returns
    -------
    str or None
    """
    u = np.asarray(u_v, dtype=float)
    y = np.asarray(y_v, dtype=float)
    if u.size < 3 * settled_samples:
        return None
    spread = float(np.max(np.abs(y - y[0]))) or 1.0
    for where, sl in (("starts", slice(0, settled_samples)), ("ends", slice(-settled_samples, None))):
        y_end = float(np.mean(y[sl]))
        noise = float(np.std(y[sl]))
        if abs(y_end) <= max(MOVING_MIN_V, 3.0 * noise) and spread > 10.0 * max(MOVING_MIN_V, noise):
            u_end = float(np.mean(u[sl]))
            state = "at rest" if abs(u_end) < 1e-9 else "stuck"
            return (f"the record {where} with the output at zero (u = {u_end:.3g} V, y = {y_end:.3g} V): a motor "
                    f"{state} there is in its dead band (friction, drive offset), which K and the offset then mix "
                    "in; step between two moving levels (e.g. 'servotune experiment step --from 1 --to 2') and "
                    "fit the dead band with 'servotune experiment staircase'")
    return None
