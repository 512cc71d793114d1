"""Optimised PIDNN weights (CasADi + IPOPT) and, for comparison, globally searched 2-DOF PID gains.

Numpy in, numpy out; CasADi lives in :mod:`design._casadi`.

The problem
-----------
The paper's scenarios are set-point steps from steady state (0 → 200 RPM, 200 → 400 RPM,
400 → 200 RPM) and an input-referred (braking) load step at 200 RPM, all read from
:mod:`design.scenarios`. Each becomes a short *window* (≥ 0.6 s, longer for slow plants) that
starts from the steady state before the event: that is where each segment of the 15 s scenario
starts, and the loop only does something in the first fraction of a second after each event.
The windows are simulated by the compiled closed-loop Function of :mod:`design._casadi`
(PIDNN + exact fractional-delay FOPDT, unrolled with ``mapaccum``) and the nine weights minimise,
summed over the windows,

    ITAE of e/|Δ| + 1e-4 · Σ(Δu/u_scale)²·Ts + ρ · Σ_{k ≥ k_aim} max(0, |e/Δ| − 0.75·band)²,

where k_aim is the sample by which the segment should be settled — a little stricter than the
target: 1.2 × the sampled limit of :mod:`design.bounds` (target 1.3), 0.28 s after a load step
(target 0.3 s). The settling target enters as a soft penalty because a settling *time* has no
gradient. Constraints: y never passes the new set-point by more than 0.45 % of the step (target
0.5 %); w_I,r = −w_I,y (integral action on e, so every rest point has zero error for any plant);
and the I neuron can hold every rest point the scenarios visit, for every model.

``robust``: the 200 RPM step window for every model of the set (3×3×3 grid of K ±20 %, T ±20 %,
L ±30 %, or the identified 95 % intervals) plus the nominal model's other windows, overshoot
≤ 4 % (target 5 %), aim 3.5 × each model's limit (target 4), and the worst model's cost
minimised in epigraph form (min τ s.t. J_i ≤ τ).

Search, CMA-ES, IPOPT, polish
-----------------------------
This problem has many poor local optima (a saturated neuron has no gradient; many weight sets
give nearly the same trajectory), so each round goes:

1. *Pre-search.* 20 000 (robust: 3 000) random weight sets drawn log-uniformly around the Kuhn
   mapping (which is candidate 0), each simulated on the exact hard-saturation loop in numpy,
   vectorised over candidates and models.
2. *CMA-ES* (:mod:`design.cmaes`, nominal designs only), from the two best distinct sets, on
   :func:`_violations`: per window the largest |e| / band from the target sample on, overshoot /
   its target, and the load segment's |sse| / 0.45 RPM; the worst over windows, ≤ 1 exactly
   when every target is met (a test checks this against the exact judgement). Unlike the
   settling time it is continuous in the weights, so the search can follow it; the two runs
   stop together once one is ≤ 0.95, or after 150 generations of 32. If neither got there, a
   second CMA-ES searches the *clamped 2-DOF PID* family (:func:`_clamped_pid_weights`: a
   linear 2-DOF PID whose I neuron saturates just above what it must hold at the most
   demanding rest point, six parameters) from its 16 best of 4 000 random sets; the best two
   answers of both searches go on. Measured: slow-lag decelerate ratio 1.39 without this
   stage, 1.28 with it; integer-delay 1.43 → 1.29, found by the clamped family only (every
   target met on both). It is off for ``robust``: there, with 300 generations, the worst
   ratio after IPOPT and the polish is the same 4.875 as without it, and the design takes 212 s
   against the 60 s target (``bench/design_opt.py --robust-cma 300``; its runs end at an excess
   of about 1.09, where ≤ 1 is needed).
3. *IPOPT* (see :mod:`design._casadi`) from each CMA-ES answer (robust: from the pre-search's
   best). It stops at its iteration limit on this problem, so the answer of each continuation
   stage is scored on the exact loop by its worst settling time relative to the target (≤ 1:
   every window met its target) plus overshoot penalties; nominal designs also simulate the
   load window to the end of its 5 s segment and count a steady-state error there above
   0.45 RPM (target 0.5) as a miss of the same kind (|sse| / 0.45 RPM), because a slow plant's
   integral tail can sit inside the ±2 % band for seconds.
4. *Polish.* The best of those — or the start, if IPOPT made it worse there, which on this
   problem is common — is polished by a few rounds of random multiplicative perturbations
   scored the same way.

Up to three such rounds run with fresh candidates, stopping once a result meets every target
(by :func:`_violations` ≤ 1, which has no margins). The pick is the result with the fewest
windows that miss their target, and among those the best exact-loop score.
If every nominal round misses, the three best results are polished 16 rounds longer on a
separate random stream (so the rounds are unchanged), and only a gain over the best of a whole
sample or of overshoot, not of ITAE alone, changes the pick.

Whatever the optimiser believes, the result is re-simulated with the hard saturations on the
full scenarios by :func:`design.simulate.simulate_closed_loop` and scored by
:func:`design.metrics.segment_metrics`; those are the numbers :meth:`Optimisation.to_dict`
reports under ``verification``.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field, replace
from typing import Any, Callable, Sequence

import numpy as np

from design import cmaes
from design.bounds import load_step_bound_s, sampled_bound_s, setpoint_step_bound_s
from design.pid import PidController
from design.pidnn import PidnnController
from design.scenarios import DEFAULT_LOAD_V, make_scenario
from sysid.errors import InputError
from sysid.model import RPM_PER_VOLT, FopdtModel
from sysid.plant import discretise

Progress = Callable[[str], None] | None

BAND_FRACTION = 0.02  # the ±2 % settling band of design.metrics
NOMINAL_OVERSHOOT_MAX = 0.0045  # optimiser's limit (fraction of the step) ...
NOMINAL_OVERSHOOT_TARGET = 0.005  # ... under the target
ROBUST_OVERSHOOT_MAX = 0.04
ROBUST_OVERSHOOT_TARGET = 0.05
# Settling targets (ratio to the sampled limit; load recovery in s) and the optimiser's aims,
# a little stricter so that the smoothed optimum lands inside the target on the hard loop.
NOMINAL_SETTLE_RATIO = 1.3
NOMINAL_SETTLE_AIM = 1.2
ROBUST_SETTLE_RATIO = 4.0
ROBUST_SETTLE_AIM = 3.5
LOAD_RECOVERY_S = 0.3
LOAD_RECOVERY_AIM_S = 0.28
# The score's aim for the steady-state error of a load segment (design.metrics: mean of r − y
# over the last 10 % of the segment), a little under the 0.5 RPM target.
SSE_AIM_V = 0.45 / RPM_PER_VOLT
SSE_SKIP_SCORE = 3.0  # see _scores
EXTRA_POLISH_STARTS = 3  # nominal, after rounds that all missed: this many best results ...
EXTRA_POLISH_ROUNDS = 16  # ... polished this many more rounds
SCENARIOS = ("step", "profile", "load")
CMA_POPSIZE = 32  # a batch of 32 costs the vectorised loop little more than the textbook 10
CMA_GENERATIONS_NOMINAL = 150
CMA_GENERATIONS_ROBUST = 0
CMA_STOP = 0.95  # the CMA-ES stops once every window is inside 95 % of its band from its target on
# The robust targets are on the 200 RPM step; optimising every segment for 27 models would
# cost ~4x the time. The other segments are still verified and reported for every model.
ROBUST_EVENTS = ("step",)


# ---------------------------------------------------------------------------------------------
# Model sets


def robust_model_set(model: FopdtModel, ci95: dict | None = None) -> list[FopdtModel]:
    """The 3×3×3 grid of models a robust design must hold for.

    Parameters
    ----------
    model : FopdtModel
        The nominal model (the grid's centre).
    ci95 : dict, optional
        The ``ci95`` of a model file: ``{"K": [lo, hi], "T": [lo, hi], "L": [lo, hi]}`` (any
        subset). Each given interval replaces the default spread of that parameter by
        {lo, nominal, hi}. Default spreads: K ±20 %, T ±20 %, L ±30 %.

    Returns
    -------
    list of FopdtModel
        27 models (fewer if an interval collapses to a point), the nominal one among them.
    """
    spreads = {"K": 0.2, "T": 0.2, "L": 0.3}
    nominal = {"K": model.gain, "T": model.time_constant_s, "L": model.dead_time_s}
    levels = {}
    for key, spread in spreads.items():
        centre = nominal[key]
        if ci95 is not None and key in ci95:
            interval = ci95[key]
            if not (isinstance(interval, (list, tuple)) and len(interval) == 2
                    and all(isinstance(v, (int, float)) and math.isfinite(v) for v in interval)
                    and interval[0] <= interval[1]):
                raise InputError(f"ci95['{key}'] must be [low, high] with low <= high, got {interval!r}")
            values = [float(interval[0]), centre, float(interval[1])]
        else:
            values = [centre * (1.0 - spread), centre, centre * (1.0 + spread)]
        levels[key] = sorted(set(values))
    if any(v <= 0.0 for v in levels["T"]):
        raise InputError(f"the model set needs T > 0 everywhere, got T levels {levels['T']}")
    if any(v * model.gain <= 0.0 for v in levels["K"]):
        raise InputError(f"the model set's K levels {levels['K']} change sign: no fixed controller "
                         "can be robust to that")
    levels["L"] = [max(0.0, v) for v in levels["L"]]
    return [FopdtModel(k, t, dt) for k in levels["K"] for t in levels["T"] for dt in levels["L"]]


# ---------------------------------------------------------------------------------------------
# Windows


@dataclass(frozen=True)
class _Event:
    """One scenario event as the optimiser sees it (volts)."""

    name: str
    r0_v: float
    r1_v: float
    load0_v: float
    load1_v: float
    duration_s: float = 0.0  # of the scenario segment that starts with this event


def _events(load_v: float) -> list[_Event]:
    """The distinct segments of the paper's scenarios, from :mod:`design.scenarios`."""
    out, seen = [], set()
    for name in SCENARIOS:
        scenario = make_scenario(name, load_v) if name == "load" else make_scenario(name)
        load = 0.0
        for seg in scenario.segments():
            if seg.kind == "load":
                ev = _Event("load", seg.to_rpm / RPM_PER_VOLT, seg.to_rpm / RPM_PER_VOLT, load, load + seg.load_step_v,
                            seg.end_s - seg.start_s)
                load += seg.load_step_v
            else:
                ev = _Event(seg.name, seg.from_rpm / RPM_PER_VOLT, seg.to_rpm / RPM_PER_VOLT, load, load,
                            seg.end_s - seg.start_s)
            key = (ev.r0_v, ev.r1_v, ev.load0_v, ev.load1_v)
            if key not in seen:
                seen.add(key)
                out.append(ev)
    return out


def _rest_points(models: Sequence[FopdtModel], load_v: float) -> tuple:
    """Every (r [V], u [V]) steady state the scenarios visit, for every model."""
    points = set()
    for m in models:
        for ev in _events(load_v):
            points.add((ev.r0_v, ev.r0_v / m.gain - ev.load0_v))
            points.add((ev.r1_v, ev.r1_v / m.gain - ev.load1_v))
    return tuple(sorted(points))


def _can_rest(weights: np.ndarray, holds: tuple, limits: tuple) -> np.ndarray:
    """Which candidates' I neuron can hold every rest point (|z| <= 1)."""
    w = np.asarray(weights, dtype=float)
    ok = np.ones(w.shape[0], dtype=bool)
    with np.errstate(divide="ignore", invalid="ignore"):
        for r_v, u_v in holds:
            z = (u_v / limits[1] - w[:, 6] * _sat((w[:, 0] + w[:, 1]) * r_v / limits[0])) / w[:, 7]
            ok &= np.abs(z) <= 1.0
    return ok


def _plant_row(model: FopdtModel, sample_time_s: float, n_hist: int) -> tuple:
    """(a, c…) with y[k+1] = a·y[k] + c·h[k], h the last n_hist plant inputs, newest last."""
    p = discretise(model, sample_time_s)
    c = np.zeros(n_hist)
    c[n_hist - 1 - p.delay_samples] = p.b_new
    c[n_hist - 2 - p.delay_samples] = p.b_old
    return (p.a, *c)


def _target_s(model: FopdtModel, ev: _Event, sample_time_s: float, u_min_v: float, u_max_v: float,
              ratio: float, load_s: float) -> float | None:
    """By when the window should be settled [s from the event]; None if no finite limit."""
    try:
        if ev.r0_v != ev.r1_v:
            bound = setpoint_step_bound_s(model, ev.r0_v, ev.r1_v, BAND_FRACTION * abs(ev.r1_v - ev.r0_v),
                                          u_min_v, u_max_v)
            bound = sampled_bound_s(bound, sample_time_s)
            return ratio * bound if math.isfinite(bound) and bound > 0.0 else None
        bound = load_step_bound_s(model, ev.r1_v, ev.load1_v - ev.load0_v, BAND_FRACTION * abs(ev.r1_v),
                                  u_min_v, u_max_v)
        return max(load_s, ratio * sampled_bound_s(bound, sample_time_s))
    except ValueError:
        return None


@dataclass(frozen=True)
class _WindowSpec:
    """A window with everything both the numpy and the CasADi loop need."""

    event: _Event
    model_index: int
    plant: tuple
    gain: float
    n_samples: int
    settle_k: int | None  # the optimiser's aim: settled from this sample on
    band: float  # half-width of the band in units of the window's scale
    scale_v: float  # |Δr|, or K·|Δload| for a load window
    overshoot_max: float | None
    weight: float
    target_k: int | None = None  # the target the exact-loop score measures against
    overshoot_target: float | None = None
    sse_samples: int = 0  # > 0: also simulate this many samples (the whole segment) and score its sse


def _windows(models: Sequence[FopdtModel], sample_time_s: float, u_min_v: float, u_max_v: float,
             load_v: float, robust: bool, nominal_index: int = 0) -> list[_WindowSpec]:
    n_hist = max(discretise(m, sample_time_s).delay_samples for m in models) + 2
    ratio = ROBUST_SETTLE_RATIO if robust else NOMINAL_SETTLE_RATIO
    aim = ROBUST_SETTLE_AIM if robust else NOMINAL_SETTLE_AIM
    over = ROBUST_OVERSHOOT_MAX if robust else NOMINAL_OVERSHOOT_MAX
    over_target = ROBUST_OVERSHOOT_TARGET if robust else NOMINAL_OVERSHOOT_TARGET
    out = []
    for i, m in enumerate(models):
        for ev in _events(load_v):
            if robust and i != nominal_index and ev.name not in ROBUST_EVENTS:
                continue
            is_load = ev.r0_v == ev.r1_v
            if is_load and ev.load1_v == ev.load0_v:
                continue
            target = _target_s(m, ev, sample_time_s, u_min_v, u_max_v, ratio, LOAD_RECOVERY_S)
            target_k = None if target is None else int(math.floor(target / sample_time_s + 1e-9))
            aim_s = _target_s(m, ev, sample_time_s, u_min_v, u_max_v, aim, LOAD_RECOVERY_AIM_S)
            settle_k = None if aim_s is None else int(math.floor(aim_s / sample_time_s + 1e-9))
            # Long enough to see the tail after the target, short enough to stay cheap.
            n = int(min(200, max(60, 3 * (settle_k or 20), math.ceil(1.5 * m.t_sum_s / sample_time_s))))
            scale = abs(m.gain * (ev.load1_v - ev.load0_v)) if is_load else abs(ev.r1_v - ev.r0_v)
            band = BAND_FRACTION * (abs(ev.r1_v) if is_load else abs(ev.r1_v - ev.r0_v)) / scale
            out.append(_WindowSpec(ev, i, _plant_row(m, sample_time_s, n_hist), m.gain, n,
                                   settle_k, band, scale, None if is_load else over,
                                   0.3 if is_load else 1.0, target_k, None if is_load else over_target))
    return out


# ---------------------------------------------------------------------------------------------
# Exact (hard-saturation) loops in numpy, vectorised over candidate controllers and models


def _sat(x: np.ndarray) -> np.ndarray:
    return np.minimum(np.maximum(x, -1.0), 1.0)


def _pidnn_batch(weights: np.ndarray, win: _WindowSpec, limits: tuple, n_samples: int | None = None):
    """y, u (n_cand, N) of the PIDNN loop over one window, and which candidates can rest at its start.

    The same arithmetic as ``PidnnController.step`` + ``sysid.plant.step`` (the tests check it).
    """
    y_scale, u_scale, u_min, u_max = limits
    w = np.asarray(weights, dtype=float)
    n_cand = w.shape[0]
    ev = win.event
    n = win.n_samples if n_samples is None else n_samples
    a, c = win.plant[0], np.asarray(win.plant[1:])
    u_in0 = ev.r0_v / win.gain
    r0_n, r1_n = ev.r0_v / y_scale, ev.r1_v / y_scale
    with np.errstate(divide="ignore", invalid="ignore"):
        z = (u_in0 - ev.load0_v) / u_scale - w[:, 6] * _sat((w[:, 0] + w[:, 1]) * r0_n)
        z = z / w[:, 7]
    feasible = np.abs(z) <= 1.0
    x_i = np.where(feasible, z, 0.0) - (w[:, 2] + w[:, 3]) * r0_n
    net_d_prev = (w[:, 4] + w[:, 5]) * r0_n
    y = np.full(n_cand, ev.r0_v)
    hist = [np.full(n_cand, u_in0) for _ in range(c.size)]
    y_out = np.empty((n_cand, n))
    u_out = np.empty((n_cand, n))
    for k in range(n):
        y_out[:, k] = y
        y_n = y / y_scale
        net_d = w[:, 4] * r1_n + w[:, 5] * y_n
        x_i = _sat(x_i + w[:, 2] * r1_n + w[:, 3] * y_n)
        v = w[:, 6] * _sat(w[:, 0] * r1_n + w[:, 1] * y_n) + w[:, 7] * x_i + w[:, 8] * _sat(net_d - net_d_prev)
        net_d_prev = net_d
        u = np.minimum(np.maximum(u_scale * v, u_min), u_max)
        u_out[:, k] = u
        hist = hist[1:] + [u + ev.load1_v]
        y = a * y + sum(cj * hj for cj, hj in zip(c, hist) if cj != 0.0)
    return y_out, u_out, feasible


def _pid_batch(gains: np.ndarray, win: _WindowSpec, limits: tuple, sample_time_s: float,
               n_samples: int | None = None):
    """y, u of the 2-DOF PID (b, c = 0, conditional integration) — ``PidController.step`` vectorised."""
    _, _, u_min, u_max = limits
    g = np.asarray(gains, dtype=float)
    kp, ki, kd, b = g[:, 0], g[:, 1], g[:, 2], g[:, 3]
    ev = win.event
    n = win.n_samples if n_samples is None else n_samples
    a, c = win.plant[0], np.asarray(win.plant[1:])
    n_cand = g.shape[0]
    u_in0 = ev.r0_v / win.gain
    u0 = u_in0 - ev.load0_v
    # PidController.initial_state(r0, r0, u0) with c = 0.
    integral = np.clip(u0 - kp * (b * ev.r0_v - ev.r0_v), u_min, u_max)
    feasible = np.abs(u0 - kp * (b - 1.0) * ev.r0_v - integral) < 1e-9
    e_d_prev = np.full(n_cand, -ev.r0_v)
    y = np.full(n_cand, ev.r0_v)
    hist = [np.full(n_cand, u_in0) for _ in range(c.size)]
    y_out = np.empty((n_cand, n))
    u_out = np.empty((n_cand, n))
    r = ev.r1_v
    for k in range(n):
        y_out[:, k] = y
        e = r - y
        e_d = -y
        d = kd * (e_d - e_d_prev) / sample_time_s
        p = kp * (b * r - y)
        new_integral = integral + ki * sample_time_s * e
        v = p + new_integral + d
        winding = ((v > u_max) & (e > 0)) | ((v < u_min) & (e < 0))
        new_integral = np.where(winding, integral, new_integral)
        v = p + new_integral + d
        integral = np.clip(new_integral, u_min, u_max)
        e_d_prev = e_d
        u = np.clip(v, u_min, u_max)
        u_out[:, k] = u
        hist = hist[1:] + [u + ev.load1_v]
        y = a * y + sum(cj * hj for cj, hj in zip(c, hist) if cj != 0.0)
    return y_out, u_out, feasible


def _window_score(y: np.ndarray, feasible: np.ndarray, win: _WindowSpec,
                  sample_time_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Settling time [samples] into the 2 % band (inf if not settled by the end), overshoot, ITAE."""
    ev = win.event
    e = (ev.r1_v - y) / win.scale_v
    outside = np.abs(e) > win.band * (1.0 + 1e-12)
    n = y.shape[1]
    last_out = np.where(outside.any(axis=1), n - np.argmax(outside[:, ::-1], axis=1), 0)
    # Not settled by the window's end: past the end by how far the last samples still are from
    # the band (finite, so that the polish can climb out of it); cannot rest at the start: inf.
    tail = np.max(np.abs(e[:, -max(1, n // 10):]), axis=1) / win.band
    settle = np.where(outside[:, -1], n * (1.0 + tail), last_out.astype(float))
    settle = np.where(feasible, settle, np.inf)
    if ev.r0_v != ev.r1_v:
        direction = 1.0 if ev.r1_v > ev.r0_v else -1.0
        over = np.maximum(0.0, np.max(direction * (y - ev.r1_v), axis=1)) / win.scale_v
    else:
        over = np.zeros(y.shape[0])
    itae = np.sum(np.arange(n) * sample_time_s * np.abs(e), axis=1) * sample_time_s
    return settle, over, itae


def _full_segment_load_windows(windows: list[_WindowSpec], sample_time_s: float) -> list[_WindowSpec]:
    """The exact-loop score's windows: load windows are also simulated to the end of their
    scenario segment and their sse checked there (the slow integral tail of a slow plant shows
    only seconds later). Settling, overshoot and ITAE stay on the short window; only the numpy
    score sees the long run, the CasADi windows stay short."""
    out = []
    for w in windows:
        if w.event.r0_v == w.event.r1_v and w.event.duration_s > 0.0:
            w = replace(w, sse_samples=max(w.n_samples, round(w.event.duration_s / sample_time_s)))
        out.append(w)
    return out


def _tail_error_v(y: np.ndarray, win: _WindowSpec) -> np.ndarray:
    """|mean of r − y| over the last 10 % of ``y`` [V], as design.metrics measures sse
    (``y`` must span the whole segment for this to be the segment's sse)."""
    n_tail = max(1, int(math.ceil(0.1 * y.shape[1])))
    return np.abs(np.mean(win.event.r1_v - y[:, -n_tail:], axis=1))


def _scores(batch: Callable, candidates: np.ndarray, windows: list[_WindowSpec], sample_time_s: float,
            robust: bool, holds: tuple = (), limits: tuple = (10.0, 10.0, -10.0, 10.0)) -> np.ndarray:
    """One number per candidate, lower is better: the worst settling time over the windows
    relative to each window's target, plus penalties for overshoot beyond the limit; ITAE breaks ties."""
    worst = np.zeros(candidates.shape[0])
    itae_total = np.zeros(candidates.shape[0])
    for win in windows:
        y, _, feasible = batch(candidates, win)
        settle, over, itae = _window_score(y, feasible, win, sample_time_s)
        target = win.target_k if win.target_k else win.n_samples
        rel = settle / target
        if win.overshoot_max is not None:
            # Past the optimiser's limit: a graded penalty; past the target: out of the running.
            rel = rel + 100.0 * np.maximum(0.0, over - win.overshoot_max)
            rel = rel + 10.0 * (over > win.overshoot_target)
        worst = np.maximum(worst, rel)
        itae_total = np.maximum(itae_total, itae) if robust else itae_total + itae
    for win in windows:
        if win.sse_samples:
            # A load segment can stay inside its ±2 % band and still miss the 0.5 RPM sse target
            # (slow integral tail on a slow plant): that counts as a miss as well. The run to the
            # segment's end is long, so candidates already SSE_SKIP_SCORE times over a target
            # (out of the running) skip it and this penalty.
            alive = np.flatnonzero(worst < SSE_SKIP_SCORE)
            if alive.size:
                y_long, _, _ = batch(candidates[alive], replace(win, n_samples=win.sse_samples))
                worst[alive] = np.maximum(worst[alive], _tail_error_v(y_long, win) / SSE_AIM_V)
    # The ITAE term is < 1e-3: it only orders candidates that settle equally well.
    score = worst + 1e-3 * itae_total / (1.0 + itae_total)
    return np.where(_can_rest(candidates, holds, limits), score, np.inf)


def _violations(batch: Callable, candidates: np.ndarray, windows: list[_WindowSpec], holds: tuple = (),
                limits: tuple = (10.0, 10.0, -10.0, 10.0), per_window: bool = False) -> np.ndarray:
    """The CMA-ES objective, one number per candidate: ≤ 1 exactly when every window meets its
    target on the exact loop.

    Per window the worst of: max |e| / band over the samples from the target on (a settling
    *time* moves in whole samples; this excess moves continuously, so the search can follow
    it), overshoot / its target, and for windows with ``sse_samples`` |sse| / 0.45 RPM at the
    segment's end (run only for candidates already near their targets: it is a long run).
    The worst over windows is returned (``per_window``: the (candidates, windows) array, the
    sse run then for every candidate); a candidate that cannot rest at a start counts 1e3.
    """
    per = np.zeros((candidates.shape[0], len(windows)))
    for j, win in enumerate(windows):
        y, _, feasible = batch(candidates, win)
        excess = np.abs(win.event.r1_v - y) / (win.scale_v * win.band)
        start = win.target_k if win.target_k is not None else y.shape[1] - 1
        v = np.max(excess[:, min(start, y.shape[1] - 1):], axis=1)
        if win.overshoot_target is not None:
            direction = 1.0 if win.event.r1_v > win.event.r0_v else -1.0
            over = np.maximum(0.0, np.max(direction * (y - win.event.r1_v), axis=1)) / win.scale_v
            v = np.maximum(v, over / win.overshoot_target)
        per[:, j] = np.where(feasible, v, 1e3)
    alive = np.arange(candidates.shape[0]) if per_window else np.flatnonzero(np.max(per, axis=1) < 1.5)
    for j, win in enumerate(windows):
        if win.sse_samples and alive.size:
            y_long, _, _ = batch(candidates[alive], replace(win, n_samples=win.sse_samples))
            per[alive, j] = np.maximum(per[alive, j], _tail_error_v(y_long, win) / SSE_AIM_V)
    per = np.where(np.isfinite(per), per, 1e3)
    per = np.where(_can_rest(candidates, holds, limits)[:, None], per, 1e3)
    return per if per_window else np.max(per, axis=1)


# The CMA-ES works on the eight free weights (w_I,y = −w_I,r) through asinh(w / 0.01): sign-free,
# about linear below 0.01 and logarithmic above, so one step size suits weights from 1e-3 to 1e3.
_PIDNN_FREE = (0, 1, 2, 4, 5, 6, 7, 8)
_PIDNN_FREE_SCALE = 0.01


def _pidnn_from_free(x: np.ndarray) -> np.ndarray:
    x = np.atleast_2d(x)
    w = np.empty((x.shape[0], 9))
    w[:, _PIDNN_FREE] = _PIDNN_FREE_SCALE * np.sinh(x)
    w[:, 3] = -w[:, 2]
    return w


def _pidnn_to_free(weights: np.ndarray) -> np.ndarray:
    return np.arcsinh(np.asarray(weights, dtype=float)[list(_PIDNN_FREE)] / _PIDNN_FREE_SCALE)


def _cma_search(objective: Callable[[np.ndarray], np.ndarray], to_params: Callable, from_params: Callable,
                starts: Sequence[np.ndarray], generations: int, rng: np.random.Generator,
                sigma0: float = 0.5, popsize: int = CMA_POPSIZE) -> list[tuple[np.ndarray, float, int]]:
    """CMA-ES from each start (in lockstep) on ``objective`` of the parameters; (weights, value,
    evaluations) of each run. All runs stop once one of them is ≤ CMA_STOP (every target met
    with a margin; IPOPT and the polish, which also rank by ITAE, take it from there)."""
    results = cmaes.minimise(lambda x: objective(from_params(x)), [to_params(p) for p in starts], sigma0,
                             generations, rng, popsize=popsize, f_stop=CMA_STOP, stop_all=True)
    return [(from_params(r.x)[0], r.f, r.evaluations) for r in results]


# The clamped 2-DOF PID family: a network that is a linear 2-DOF PID (P and D neurons saturating
# only at the full input span) whose I neuron saturates at (1 + 0.05·|x5|) × what it must hold at
# the most demanding rest point, i.e. the integral clamped just above the largest steady state.
# In 8 weights the CMA-ES rarely finds this corner on the integer-delay plant (one of four batches
# of 32-64 starts); in these 6 parameters 4 and 7 of 16 starts found it with the two seeds tried.
# Parameters, relative to the plant:
# (log Kp·K, b, log(Kp/(Ki·TΣ)), log(Kd/(Kp·TΣ)), c, x5).
_CLAMPED_PID_STARTS = 16
_CLAMPED_PID_PRESEARCH = 4000


def _clamped_pid_weights(x: np.ndarray, model: FopdtModel, holds: tuple, limits: tuple,
                         sample_time_s: float) -> np.ndarray:
    x = np.atleast_2d(x)
    span = limits[3] - limits[2]
    kp = np.exp(x[:, 0]) / model.gain
    ki = kp / (model.t_sum_s * np.exp(x[:, 2]))
    kd = kp * model.t_sum_s * np.exp(x[:, 3])
    full = np.full(x.shape[0], span)
    w = _interpretable_to_weights(kp, x[:, 1], full, ki, full, kd, x[:, 4], full, limits, sample_time_s)
    need = np.zeros(x.shape[0])
    for r_v, u_v in holds:
        need = np.maximum(need, np.abs(u_v / limits[1] - w[:, 6] * _sat((w[:, 0] + w[:, 1]) * r_v / limits[0])))
    o_i = np.maximum(need, 1e-3) * (1.0 + 0.05 * np.abs(x[:, 5]))
    w[:, 2:4] *= (w[:, 7] / o_i)[:, None]  # the same integral gain in the linear region
    w[:, 7] = o_i
    return w


def _clamped_pid_search(viol_fn: Callable, model: FopdtModel, holds: tuple, limits: tuple,
                        sample_time_s: float, generations: int, rng: np.random.Generator):
    """Pre-search and CMA-ES over the clamped 2-DOF PID family: [(weights, value, start value)]
    of the best two distinct runs, and how many loop sets were simulated in all."""
    n = _CLAMPED_PID_PRESEARCH
    x = np.column_stack([np.log(rng.uniform(0.5, 30.0, n)), rng.uniform(0.5, 1.3, n),
                         np.log(rng.uniform(0.02, 4.0, n)), np.log(rng.uniform(0.002, 0.4, n)),
                         rng.uniform(-1.0, 3.0, n), rng.uniform(-1.0, 1.0, n)])
    to_w = lambda p: _clamped_pid_weights(p, model, holds, limits, sample_time_s)  # noqa: E731
    v0 = viol_fn(to_w(x))
    order = np.argsort(v0)[:_CLAMPED_PID_STARTS]
    res = cmaes.minimise(lambda p: viol_fn(to_w(p)), [x[i] for i in order], 0.3, generations, rng,
                         popsize=CMA_POPSIZE, f_stop=CMA_STOP, stop_all=True)
    weights = to_w(np.array([r.x for r in res]))
    best = _distinct_best(np.array([r.f for r in res]), weights, 2)
    return ([(weights[j], res[j].f, float(v0[order[j]])) for j in best],
            n + sum(r.evaluations for r in res))


# ---------------------------------------------------------------------------------------------
# Candidate generation around the Kuhn mapping


def kuhn_gains(model: FopdtModel) -> tuple[float, float, float]:
    """Kuhn's T-sum PID "normal" in parallel form: Kp = 1/K, Ki = Kp/(0.66·TΣ), Kd = Kp·0.167·TΣ."""
    kp = 1.0 / model.gain
    return kp, kp / (0.66 * model.t_sum_s), kp * 0.167 * model.t_sum_s


def _interpretable_to_weights(kp, b, sat_p, ki, sat_i, kd, c, sat_d, limits, sample_time_s):
    """Nine weights from PID-like gains and each term's saturation level [V] (see module doc of pidnn)."""
    y_scale, u_scale = limits[0], limits[1]
    g = y_scale / u_scale
    o_p, o_i, o_d = sat_p / u_scale, sat_i / u_scale, sat_d / u_scale
    return np.column_stack([
        kp * b * g / o_p, -kp * g / o_p,
        ki * sample_time_s * g / o_i, -ki * sample_time_s * g / o_i,
        kd / sample_time_s * c * g / o_d, -kd / sample_time_s * g / o_d,
        o_p, o_i, o_d,
    ])


def _random_pidnn(model: FopdtModel, n: int, sample_time_s: float, limits: tuple,
                  rng: np.random.Generator) -> np.ndarray:
    """``n`` random weight sets (row 0: the Kuhn mapping), log-uniform around PID-like gains.

    Ranges are relative to the plant (K, TΣ) so that the same search serves any model.
    """
    span = limits[3] - limits[2]

    def lu(lo, hi, size):
        return np.exp(rng.uniform(math.log(lo), math.log(hi), size))

    m = n - 1
    kp = lu(0.5, 40.0, m) / abs(model.gain) * np.sign(model.gain)
    feedforward = rng.uniform(0.0, 1.5, m)  # 1: P term alone holds the nominal set-point
    b = 1.0 + feedforward / (model.gain * kp)
    sat_p = lu(0.05, 1.5, m) * span
    ki = kp / (model.t_sum_s * lu(0.02, 4.0, m))
    sat_i = lu(0.025, 0.75, m) * span
    kd = kp * model.t_sum_s * lu(0.002, 0.4, m)
    c = np.where(rng.uniform(size=m) < 0.8, lu(0.1, 300.0, m), rng.uniform(-1.0, 1.0, m))
    sat_d = lu(0.015, 1.5, m) * span
    w = _interpretable_to_weights(kp, b, sat_p, ki, sat_i, kd, c, sat_d, limits, sample_time_s)
    kuhn = PidnnController.from_pid(*kuhn_gains(model), sample_time_s=sample_time_s, y_scale_v=limits[0],
                                    u_scale_v=limits[1], u_min_v=limits[2], u_max_v=limits[3]).weights
    return np.vstack([kuhn, w])


# ---------------------------------------------------------------------------------------------
# Results


@dataclass(frozen=True)
class Verification:
    """Metrics of the hard-saturation full-scenario simulation for every model of the set.

    ``segments[i][scenario]`` is the list of ``SegmentMetrics.to_dict()`` of model i.
    """

    models: tuple
    nominal_index: int
    segments: tuple

    def worst(self) -> dict:
        """Per segment name: worst overshoot %, worst settling ratio, worst |sse| RPM, worst recovery."""
        out: dict[str, dict] = {}
        for per_model in self.segments:
            for scen, segs in per_model.items():
                for s in segs:
                    key = s["name"]
                    slot = out.setdefault(key, {"overshoot_percent": 0.0, "settling_ratio": 0.0,
                                                "abs_steady_state_error_rpm": 0.0, "recovery_time_s": 0.0,
                                                "unsettled_models": 0})
                    if s["overshoot_percent"] is not None:
                        slot["overshoot_percent"] = max(slot["overshoot_percent"], s["overshoot_percent"])
                    if s["settling_ratio"] is None:
                        slot["unsettled_models"] += 1
                    else:
                        slot["settling_ratio"] = max(slot["settling_ratio"], s["settling_ratio"])
                    slot["abs_steady_state_error_rpm"] = max(slot["abs_steady_state_error_rpm"],
                                                             abs(s["steady_state_error_rpm"]))
                    if s.get("recovery_time_s") is not None:
                        slot["recovery_time_s"] = max(slot["recovery_time_s"], s["recovery_time_s"])
        return out

    def nominal(self) -> dict:
        """Per segment name of the nominal model: its metrics dict."""
        out = {}
        for scen, segs in self.segments[self.nominal_index].items():
            for s in segs:
                out.setdefault(s["name"], s)
        return out

    def to_dict(self) -> dict:
        return {"models": [m.to_dict() for m in self.models], "nominal_index": self.nominal_index,
                "nominal": self.nominal(), "worst": self.worst()}


@dataclass(frozen=True)
class Optimisation:
    """An optimised controller (PIDNN or PID) and how it was found, verified on the exact loop.

    Attributes
    ----------
    controller : PidnnController or PidController
        The chosen weights (or gains).
    objective : float
        The CasADi objective at the solution (smoothed saturations; not a performance figure).
    solve_time_s, presearch_time_s, total_time_s : float
        IPOPT time over all starts and homotopy stages; the numpy pre-search; everything
        including verification [s].
    cma_time_s : float
        The CMA-ES global stage, all rounds [s] (0 when it is off).
    iterations : int
        IPOPT iterations of the chosen start, all stages.
    status : str
        IPOPT's return status of the chosen start's last stage.
    start : str
        Which start the chosen solution came from ("kuhn" or "pre-search #i").
    start_weights : tuple
        The nine weights of that start.
    robust : bool
    model_set : tuple of FopdtModel
        The models optimised over (one for nominal).
    candidates : int
        Weight sets scored in the pre-search.
    verification : Verification
        Hard-saturation full-scenario metrics of the result for every model of the set.
    """

    controller: Any
    objective: float
    solve_time_s: float
    presearch_time_s: float
    total_time_s: float
    iterations: int
    status: str
    start: str
    start_weights: tuple
    robust: bool
    model_set: tuple
    candidates: int
    verification: Verification
    starts: tuple = field(default=())
    polish: tuple = (math.nan, math.nan)
    cma_time_s: float = 0.0

    def to_dict(self) -> dict:
        """JSON-ready summary (the controller's weights, timings, the model set, verified metrics)."""
        out = {
            "objective": self.objective, "solve_time_s": self.solve_time_s,
            "presearch_time_s": self.presearch_time_s, "cma_time_s": self.cma_time_s,
            "total_time_s": self.total_time_s,
            "iterations": self.iterations, "status": self.status, "start": self.start,
            "start_weights": list(self.start_weights), "robust": self.robust,
            "model_set": [m.to_dict() for m in self.model_set], "candidates": self.candidates,
            "starts": list(self.starts), "verification": self.verification.to_dict(),
            "exact_score": {"after_ipopt": self.polish[0], "after_polish": self.polish[1],
                            "meaning": "worst settling time / target over the windows, plus overshoot "
                                       "penalties, plus < 0.001 of ITAE; < 1.001 means every window "
                                       "met its target"},
        }
        ctrl = self.controller
        if isinstance(ctrl, PidnnController):
            out["weights"] = {"input_weights": [list(r) for r in ctrl.input_weights],
                              "output_weights": list(ctrl.output_weights)}
        else:
            out["gains"] = {"Kp": ctrl.kp, "Ki": ctrl.ki_per_s, "Kd": ctrl.kd_s,
                            "setpoint_weight_p": ctrl.setpoint_weight_p,
                            "setpoint_weight_d": ctrl.setpoint_weight_d, "anti_windup": ctrl.anti_windup}
        return out


# The brief's names: one result type for both controller families.
PidnnOptimisation = Optimisation
PidOptimisation = Optimisation


# ---------------------------------------------------------------------------------------------
# Public entry points


def _check_inputs(model: Any, sample_time_s: float, u_min_v: float, u_max_v: float) -> None:
    if not isinstance(model, FopdtModel):
        raise InputError(f"expected an FopdtModel, got {type(model).__name__}")
    for name, value in (("sample_time_s", sample_time_s), ("u_min_v", u_min_v), ("u_max_v", u_max_v)):
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise InputError(f"{name} must be a finite number, got {value!r}")
    if sample_time_s <= 0.0:
        raise InputError(f"sample_time_s must be > 0, got {sample_time_s}")
    if not u_min_v < u_max_v:
        raise InputError(f"u_min_v ({u_min_v}) must be < u_max_v ({u_max_v})")


def _model_set(model: FopdtModel, robust: bool, model_set: Sequence[FopdtModel] | None,
               ci95: dict | None) -> tuple[list[FopdtModel], int]:
    if model_set is not None:
        models = list(model_set)
        if not models or not all(isinstance(m, FopdtModel) for m in models):
            raise InputError("model_set must be a non-empty list of FopdtModel")
    elif robust:
        models = robust_model_set(model, ci95)
    else:
        models = [model]
    if model not in models:
        models = [model] + models
    if any(np.sign(m.gain) != np.sign(model.gain) for m in models):
        raise InputError("every model of the set must have the gain sign of the nominal model")
    return models, models.index(model)


def verify(controller: Any, models: Sequence[FopdtModel], nominal_index: int = 0,
           u_min_v: float = -10.0, u_max_v: float = 10.0, load_v: float = DEFAULT_LOAD_V) -> Verification:
    """Simulate ``controller`` on the full scenarios (hard saturation) for every model; score them.

    Uses :func:`design.simulate.simulate_closed_loop` (all models at once) and
    :func:`design.metrics.segment_metrics`.
    """
    from design.metrics import segment_metrics
    from design.simulate import simulate_closed_loop

    models = list(models)
    per_model: list[dict] = [dict() for _ in models]
    for name in SCENARIOS:
        scenario = make_scenario(name, load_v) if name == "load" else make_scenario(name)
        resp = simulate_closed_loop(controller, models if len(models) > 1 else models[0], scenario,
                                    u_min_v=u_min_v, u_max_v=u_max_v)
        y = np.atleast_2d(resp.y_v)
        u = np.atleast_2d(resp.u_v)
        for i, m in enumerate(models):
            segs = segment_metrics(resp.t_s, resp.r_v, y[i], u[i], scenario, m, u_min_v, u_max_v)
            per_model[i][name] = [s.to_dict() for s in segs]
    return Verification(tuple(models), nominal_index, tuple(per_model))


def _report(progress: Progress, text: str) -> None:
    if progress is not None:
        progress(text)


def _distinct_best(scores: np.ndarray, candidates: np.ndarray, k: int) -> list[int]:
    """Indices of the ``k`` best candidates, skipping near-duplicates of ones already taken."""
    order = np.argsort(scores)
    picked: list[int] = []
    for i in order:
        if not np.isfinite(scores[i]):
            break
        if all(np.max(np.abs(candidates[i] - candidates[j]) / (np.abs(candidates[j]) + 1e-3)) > 0.2 for j in picked):
            picked.append(int(i))
        if len(picked) == k:
            break
    return picked


def _keep_integral_on_e(trial: np.ndarray) -> np.ndarray:
    trial[:, 3] = -trial[:, 2]
    return trial


def _polish(score_fn: Callable[[np.ndarray], np.ndarray], weights: np.ndarray, score: float,
            rng: np.random.Generator, rounds: int, batch_size: int = 1500, sigma0: float = 0.15,
            fix: Callable[[np.ndarray], np.ndarray] = _keep_integral_on_e) -> tuple[np.ndarray, float]:
    """Random multiplicative perturbations of ``weights`` scored on the exact loop; keep the best.

    IPOPT works on the smoothed loop and stops where the smoothed objective is flat; settling
    *time* on the hard loop moves in whole samples, so a last derivative-free look around the
    solution, scored exactly like the pre-search, often gains a sample. Never worse than the input.
    """
    best_w, best = np.asarray(weights, dtype=float).copy(), float(score)
    for k in range(rounds):
        sigma = sigma0 * 0.6 ** (k % 8)  # restart the schedule every 8 rounds
        trial = best_w[None, :] * np.exp(sigma * rng.standard_normal((batch_size, best_w.size)))
        s = score_fn(fix(trial))
        i = int(np.argmin(s))
        if s[i] < best:
            best_w, best = trial[i], float(s[i])
    return best_w, best


def optimise_pidnn(model: FopdtModel, sample_time_s: float = 0.01, u_min_v: float = -10.0,
                   u_max_v: float = 10.0, robust: bool = False, model_set: Sequence[FopdtModel] | None = None,
                   progress: Progress = None, initial: np.ndarray | PidnnController | None = None,
                   ci95: dict | None = None, load_v: float = DEFAULT_LOAD_V, candidates: int | None = None,
                   starts: int | None = None, seed: int = 0, y_scale_v: float = 10.0,
                   u_scale_v: float = 10.0, polish_rounds: int = 8,
                   kuhn_start: bool = False, pid_start: bool = False,
                   rounds: int | None = None, cma_generations: int | None = None) -> "PidnnOptimisation":
    """Optimise the nine PIDNN weights for ``model`` (or the worst model of a set); see module doc.

    Parameters
    ----------
    model : FopdtModel
        The identified (nominal) model.
    sample_time_s : float
        Ts [s] of the controller.
    u_min_v, u_max_v : float
        Actuator range [V].
    robust : bool
        Optimise the worst case over ``model_set`` (default: :func:`robust_model_set`).
    model_set : list of FopdtModel, optional
        The models for ``robust`` (the nominal model is added if missing). Given without
        ``robust``, it is used for the worst case too.
    progress : callable, optional
        Receives one-line progress messages while it runs.
    initial : PidnnController or 9 weights, optional
        An extra start for IPOPT (besides Kuhn and the pre-search's best).
    ci95 : dict, optional
        The model file's 95 % intervals, for the default robust set.
    load_v : float
        The load step of the ``load`` scenario [V].
    candidates, starts : int, optional
        Pre-search size and how many of its best start IPOPT per round (defaults: 20 000 and
        2 nominal, 3 000 and 1 robust).
    rounds : int, optional
        Up to this many rounds of pre-search + IPOPT + polish, each with fresh candidates,
        stopping after the first round whose best result meets every window's target on the
        exact loop (default 3). A fixed count, not a time budget, so that the result does not
        depend on the machine's speed.
    seed : int
        Seed of the pre-search and the polish (the result is reproducible).
    polish_rounds : int
        Rounds of the exact-loop polish after IPOPT (0: none).
    cma_generations : int, optional
        Generations of each CMA-ES run of the global stage (defaults: 150 nominal, 0 robust;
        0 skips the stage and starts IPOPT from the pre-search's best).
    pid_start : bool
        Also start IPOPT from the network equal to the best 2-DOF PID of a quick
        :func:`optimise_pid` on the same windows. Off by default: measured on the paper's model,
        IPOPT does not improve on it (robust: 6.2 → 6.3 worst ratio) and it costs a solve.
    kuhn_start : bool
        Also run IPOPT from the Kuhn mapping itself. It is always candidate 0 of the
        pre-search, so it is started from whenever it scores among the best; on the paper's
        model it does not (it overshoots and settles in ~2 s), and forcing it costs a solve.

    Returns
    -------
    PidnnOptimisation
        With ``verification`` from the exact simulation.
    """
    from design import _casadi  # casadi is heavy: only when optimising

    t_start = time.perf_counter()
    _check_inputs(model, sample_time_s, u_min_v, u_max_v)
    robust = robust or model_set is not None
    models, nominal_index = _model_set(model, robust, model_set, ci95)
    limits = (float(y_scale_v), float(u_scale_v), float(u_min_v), float(u_max_v))
    windows = _windows(models, sample_time_s, u_min_v, u_max_v, load_v, robust, nominal_index)
    holds = _rest_points(models, load_v)
    if not any(w.settle_k for w in windows):
        raise InputError("no scenario step can be settled with this input range: nothing to optimise")
    n_cand = candidates if candidates is not None else (3000 if robust else 20000)
    pid_start = bool(pid_start)
    # Robust: one start per round and three rounds measured better than more starts in fewer
    # rounds (the 27-model problem is very multi-modal; a fresh pre-search helps most).
    n_starts = starts if starts is not None else (1 if robust else 2)
    n_rounds = rounds if rounds is not None else 3
    rng = np.random.default_rng(seed)

    extra, labels = [], {}
    if initial is not None:
        w_init = initial.weights if isinstance(initial, PidnnController) else np.asarray(initial, dtype=float)
        if w_init.shape != (9,) or not np.all(np.isfinite(w_init)):
            raise InputError("initial must be a PidnnController or 9 finite weights")
        extra.append(("initial", w_init))
    if pid_start:
        # A structured start: the best 2-DOF PID of the same windows, as the network equal to it.
        pid = optimise_pid(model, sample_time_s, u_min_v, u_max_v, robust, models, None, ci95=ci95,
                           load_v=load_v, candidates=2000 if robust else 5000, seed=seed, polish_rounds=8,
                           verify_result=False)
        c = pid.controller
        mapped = PidnnController.from_pid(c.kp, c.ki_per_s, c.kd_s, sample_time_s, y_scale_v, u_scale_v,
                                          u_min_v, u_max_v, setpoint_weight_p=c.setpoint_weight_p,
                                          setpoint_weight_d=c.setpoint_weight_d)
        extra.append(("pid", mapped.weights))
        _report(progress, f"pid start: 2-DOF PID search score {pid.objective:.3g} in {pid.solve_time_s:.2f} s")
    batch = lambda c, win: _pidnn_batch(c, win, limits)  # noqa: E731
    score_windows = windows if robust else _full_segment_load_windows(windows, sample_time_s)
    score_fn = lambda c: _scores(batch, c, score_windows, sample_time_s, robust, holds, limits)  # noqa: E731
    viol_fn = lambda c: _violations(batch, c, score_windows, holds, limits)  # noqa: E731

    def misses_fn(w: np.ndarray) -> int:
        return int(np.sum(_violations(batch, w[None, :], score_windows, holds, limits, per_window=True) > 1.0))
    n_cma_generations = (cma_generations if cma_generations is not None
                         else (CMA_GENERATIONS_ROBUST if robust else CMA_GENERATIONS_NOMINAL))
    cas_windows = [_casadi.Window(w.event.r0_v, w.event.r1_v, w.event.load0_v, w.event.load1_v, w.n_samples,
                                  w.plant, w.gain, w.weight, w.overshoot_max, w.model_index, w.settle_k,
                                  0.75 * w.band) for w in windows]
    solve_s, presearch_s, cma_s, n_scored = 0.0, 0.0, 0.0, 0
    polished_all, started_from = [], []
    for round_no in range(max(1, n_rounds)):
        t_round = time.perf_counter()
        cand = _random_pidnn(model, n_cand, sample_time_s, limits, rng)
        if round_no > 0:
            cand = cand[1:]  # the Kuhn mapping was scored in round 1
        first_extra = cand.shape[0]
        if round_no == 0 and extra:
            cand = np.vstack([cand] + [w for _, w in extra])
        scores = score_fn(cand)
        n_scored += cand.shape[0]
        presearch_s += time.perf_counter() - t_round
        # The CMA-ES answers (or, with it off, the best random sets) start IPOPT; the structured
        # starts (initial, pid) come on top.
        _report(progress, f"round {round_no + 1}: pre-search of {cand.shape[0]} weight sets in "
                          f"{time.perf_counter() - t_round:.2f} s; best score {np.min(scores):.3g} "
                          f"(<= 1: every window met its target)"
                          + (f", Kuhn {scores[0]:.3g}" if round_no == 0 else ""))
        cma_labels = {}
        if n_cma_generations > 0:
            # The global stage: CMA-ES on the continuous excess over the band (see _violations)
            # from the pre-search's best distinct sets by that measure; its answers start IPOPT.
            t_cma = time.perf_counter()
            viol = viol_fn(cand[:first_extra])
            cma_from = _distinct_best(viol, cand[:first_extra], n_starts)
            found = []
            for j, ((w, v, n_eval), i0) in enumerate(zip(_cma_search(
                    viol_fn, _pidnn_to_free, _pidnn_from_free, [cand[i] for i in cma_from], n_cma_generations,
                    rng), cma_from)):
                found.append((w, v, f"CMA-ES #{j + 1}"))
                n_scored += n_eval
                _report(progress, f"  CMA-ES #{j + 1}: excess over the band {viol[i0]:.3g} -> {v:.3g} "
                                  f"(<= 1: every target met) in {n_eval} loop sets")
            if min(f[1] for f in found) > CMA_STOP:
                # Not met yet: the same search over the clamped 2-DOF PID family (see
                # _clamped_pid_weights), whose best join the IPOPT starts.
                fam, n_eval = _clamped_pid_search(viol_fn, model, holds, limits, sample_time_s,
                                                  n_cma_generations, rng)
                n_scored += n_eval
                for j, (w, v, v_start) in enumerate(fam):
                    found.append((w, v, f"clamped-PID CMA-ES #{j + 1}"))
                    _report(progress, f"  clamped-PID CMA-ES #{j + 1}: excess over the band {v_start:.3g} -> "
                                      f"{v:.3g}")
                _report(progress, f"  clamped-PID family: {n_eval} loop sets")
            cma_s += time.perf_counter() - t_cma
            order = sorted(range(len(found)), key=lambda i: found[i][1])[:max(1, n_starts)]
            new_rows = np.array([found[i][0] for i in order])
            new_scores = score_fn(new_rows)
            picked = []
            for j, i in enumerate(order):
                picked.append(cand.shape[0] + j)
                cma_labels[cand.shape[0] + j] = f"round {round_no + 1} {found[i][2]}"
            cand = np.vstack([cand, new_rows])
            scores = np.concatenate([scores, new_scores])
        else:
            picked = _distinct_best(scores[:first_extra], cand[:first_extra], n_starts)
        if round_no == 0:
            picked += [first_extra + i for i in range(len(extra)) if first_extra + i not in picked]
            if kuhn_start and 0 not in picked:
                picked.append(0)  # also from the Kuhn mapping itself, however it scored
        for j, idx in enumerate(picked):
            if idx in cma_labels:
                label = cma_labels[idx]
            elif round_no == 0 and first_extra <= idx < first_extra + len(extra):
                label = extra[idx - first_extra][0]
            elif round_no == 0 and idx == 0:
                label = "kuhn"
            else:
                label = f"round {round_no + 1} pre-search #{j + 1}"
            w0 = cand[idx].copy()
            w0[3] = -w0[2]  # the symmetry the NLP enforces
            _report(progress, f"ipopt from {label} (score {scores[idx]:.3g}) over {len(models)} model(s), "
                              f"{len(windows)} windows")
            sol = _casadi.solve_pidnn(cas_windows, w0, np.asarray(limits), sample_time_s, robust,
                                      weight_scale=np.maximum(np.abs(w0), 0.05), progress=progress,
                                      holds=holds)
            solve_s += sol.solve_time_s
            # Every continuation stage's answer is scored on the exact loop: the last one (the
            # smallest ε) is usually best, but IPOPT stops at its iteration limit and a late
            # iterate can violate a constraint that an earlier stage met.
            stage_w = np.array(sol.stage_weights) if sol.stage_weights else sol.weights[None, :]
            stage_scores = score_fn(stage_w)
            best_stage = int(np.argmin(stage_scores))
            score = float(stage_scores[best_stage])
            ipopt_w = stage_w[best_stage]
            _report(progress, f"  {label}: exact-loop score {score:.3g} (stage {best_stage + 1}) after "
                              f"{sol.solve_time_s:.2f} s ({sol.status})")
            # IPOPT stops at its iteration limit on this problem, and its last iterate can be
            # worse on the hard loop than where it started; then the start itself is polished,
            # and the result says so. Every answer is polished: they often differ from the
            # target by one sample on one window only.
            start_score = float(score_fn(w0[None, :])[0])
            base, base_score, base_label = ipopt_w, score, label
            if start_score < score:
                base, base_score, base_label = w0, start_score, f"{label} (IPOPT no better)"
            weights, polished = _polish(score_fn, base, base_score, rng, polish_rounds)
            _report(progress, f"  polish on the exact loop: score {base_score:.3g} -> {polished:.3g}")
            polished_all.append((polished, score, base_label, sol, w0, weights, misses_fn(weights)))
            started_from.append(base_label)
        if any(r[6] == 0 for r in polished_all):
            break  # every window met its target
    if not robust and not any(r[6] == 0 for r in polished_all) and EXTRA_POLISH_ROUNDS:
        # Still a miss after every round: polish the best few results much longer, on its own
        # random stream so that the rounds above are the same with or without it; only a real
        # gain over the best changes the pick, so its exact score can only improve. Measured on
        # the paper's model with seed 1: decelerate ratio 1.375 -> 1.25 (every target met).
        rng_extra = np.random.default_rng([seed, 1])
        best_so_far = min(r[0] for r in polished_all)
        for entry in sorted(polished_all, key=lambda r: r[0])[:EXTRA_POLISH_STARTS]:
            w_more, s_more = _polish(score_fn, entry[5], entry[0], rng_extra, EXTRA_POLISH_ROUNDS)
            _report(progress, f"  longer polish of {entry[2]}: score {entry[0]:.3g} -> {s_more:.3g}")
            # Only a real gain over the best (settling or overshoot, not ITAE alone) changes the pick.
            if s_more < best_so_far - 1e-3:
                polished_all.append((s_more, entry[1], entry[2] + " + longer polish", entry[3], entry[4], w_more,
                                     misses_fn(w_more)))
    # Fewest windows that miss their target (by the exact excess over the band, which has no
    # margins) first; then the exact-loop score, whose overshoot margin and ITAE order the rest.
    polished, score, label, sol, w0, weights, _ = min(polished_all, key=lambda r: (r[6], r[0]))
    controller = PidnnController(weights[:6].reshape(3, 2), weights[6:], sample_time_s, y_scale_v,
                                 u_scale_v, u_min_v, u_max_v)
    _report(progress, f"verifying on the full scenarios for {len(models)} model(s)")
    verification = verify(controller, models, nominal_index, u_min_v, u_max_v, load_v)
    total = time.perf_counter() - t_start
    _report(progress, f"done in {total:.1f} s (CMA-ES {cma_s:.1f} s, IPOPT {solve_s:.1f} s)")
    return Optimisation(controller, sol.objective, solve_s, presearch_s, total, sol.iterations,
                        sol.status, label, tuple(w0), robust, tuple(models), n_scored,
                        verification, tuple(started_from), (score, polished), cma_s)


def _random_pid(model: FopdtModel, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` random (Kp, Ki, Kd, b) of the 2-DOF PID, row 0 the Kuhn gains with b = 1."""
    def lu(lo, hi, size):
        return np.exp(rng.uniform(math.log(lo), math.log(hi), size))

    m = n - 1
    kp = lu(0.3, 40.0, m) / model.gain
    ki = kp / (model.t_sum_s * lu(0.02, 4.0, m))
    kd = kp * model.t_sum_s * lu(1e-3, 0.4, m)
    b = 1.0 + rng.uniform(-0.5, 1.5, m) / (model.gain * kp)
    kuhn = np.array([[*kuhn_gains(model), 1.0]])
    return np.vstack([kuhn, np.column_stack([kp, ki, kd, b])])


def _pid_from_free(x: np.ndarray) -> np.ndarray:
    """(log Kp, log Ki, log Kd, b) -> (Kp, Ki, Kd, b): the gains stay positive."""
    x = np.atleast_2d(x)
    return np.column_stack([np.exp(x[:, :3]), x[:, 3]])


def _pid_to_free(gains: np.ndarray) -> np.ndarray:
    g = np.asarray(gains, dtype=float)
    return np.concatenate([np.log(np.abs(g[:3]) + 1e-12), g[3:4]])


def optimise_pid(model: FopdtModel, sample_time_s: float = 0.01, u_min_v: float = -10.0,
                 u_max_v: float = 10.0, robust: bool = False, model_set: Sequence[FopdtModel] | None = None,
                 progress: Progress = None, initial: PidController | None = None, ci95: dict | None = None,
                 load_v: float = DEFAULT_LOAD_V, candidates: int | None = None, seed: int = 0,
                 polish_rounds: int = 15, verify_result: bool = True,
                 cma_generations: int | None = None) -> Optimisation:
    """The comparison: 2-DOF PID gains on the same windows, targets and scores as the PIDNN.

    The PID of :mod:`design.pid` with set-point weight b on P, derivative on measurement
    (c = 0) and conditional integration. Conditional integration is a logical switch, so this
    family is tuned by the global search alone (no IPOPT stage): the random pre-search, the
    same CMA-ES stage as the PIDNN's (nominal only, as there) on (log Kp, log Ki, log Kd, b), and
    the exact-loop polish; every candidate is scored on the exact loop, which is what the
    comparison is about.

    Returns
    -------
    Optimisation
        ``controller`` is a :class:`design.pid.PidController`; ``objective`` is the exact-loop
        score (see ``exact_score``), ``solve_time_s`` the search time.
    """
    t_start = time.perf_counter()
    _check_inputs(model, sample_time_s, u_min_v, u_max_v)
    robust = robust or model_set is not None
    models, nominal_index = _model_set(model, robust, model_set, ci95)
    limits = (10.0, 10.0, float(u_min_v), float(u_max_v))
    windows = _windows(models, sample_time_s, u_min_v, u_max_v, load_v, robust, nominal_index)
    rng = np.random.default_rng(seed)
    n_cand = candidates if candidates is not None else (4000 if robust else 20000)
    cand = _random_pid(model, n_cand, rng)
    if initial is not None:
        cand = np.vstack([cand, [initial.kp, initial.ki_per_s, initial.kd_s, initial.setpoint_weight_p]])
    batch = lambda c, win: _pid_batch(c, win, limits, sample_time_s)  # noqa: E731
    score_fn = lambda c: _scores(batch, c, windows, sample_time_s, robust)  # noqa: E731
    scores = score_fn(cand)
    best = int(np.argmin(scores))
    presearch_s = time.perf_counter() - t_start
    _report(progress, f"pid search: {cand.shape[0]} gain sets in {presearch_s:.2f} s; best score {scores[best]:.3g}, "
                      f"Kuhn {scores[0]:.3g}")

    def fix(trial: np.ndarray) -> np.ndarray:
        trial[:, :3] = np.abs(trial[:, :3])
        return trial

    start, start_score, label = cand[best], float(scores[best]), "kuhn" if best == 0 else "search"
    n_gen = (cma_generations if cma_generations is not None
             else (CMA_GENERATIONS_ROBUST if robust else CMA_GENERATIONS_NOMINAL))
    cma_s = 0.0
    if n_gen > 0:
        t_cma = time.perf_counter()
        # The same global stage as the PIDNN's, so that the comparison is between the structures,
        # not between the searches.
        viol_fn = lambda c: _violations(batch, c, windows)  # noqa: E731
        viol = viol_fn(cand)
        cma_from = _distinct_best(viol, cand, 2)
        found = _cma_search(viol_fn, _pid_to_free, _pid_from_free, [cand[i] for i in cma_from], n_gen, rng)
        rows = np.array([w for w, _, _ in found])
        cma_scores = score_fn(rows)
        j = int(np.argmin(cma_scores))
        cand_count = int(cand.shape[0]) + sum(n for _, _, n in found)
        cma_s = time.perf_counter() - t_cma
        _report(progress, f"pid CMA-ES: excess over the band {viol[cma_from[j]]:.3g} -> {found[j][1]:.3g}, "
                          f"exact-loop score {cma_scores[j]:.3g}")
        if cma_scores[j] < start_score:
            start, start_score, label = rows[j], float(cma_scores[j]), "CMA-ES"
    else:
        cand_count = int(cand.shape[0])
    gains, polished = _polish(score_fn, start, start_score, rng, polish_rounds, fix=fix)
    search_s = time.perf_counter() - t_start
    _report(progress, f"polish on the exact loop: score {start_score:.3g} -> {polished:.3g}")
    controller = PidController(float(gains[0]), float(gains[1]), float(gains[2]), sample_time_s, u_min_v, u_max_v,
                               setpoint_weight_p=float(gains[3]), setpoint_weight_d=0.0, anti_windup="conditional")
    verification = (verify(controller, models, nominal_index, u_min_v, u_max_v, load_v) if verify_result
                    else Verification(tuple(models), nominal_index, ()))
    total = time.perf_counter() - t_start
    return Optimisation(controller, polished, search_s, presearch_s, total, 0, "global search + polish",
                        label, tuple(start), robust, tuple(models), cand_count, verification, (label,),
                        (start_score, polished), cma_s)
