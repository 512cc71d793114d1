"""What a design must achieve: the model set, the windows the loop is judged on, and their targets.

A :class:`TuningProblem` holds, for every model of the set and every distinct event of the
paper's scenarios (:mod:`servotune.kernel.scenarios`), a short *window* that starts from the steady state
before the event, together with the sample by which the window must be settled:

* nominal set-point steps: ``max(⌊1.3·k*⌋, k* + 2)`` samples, k* the held-input limit of
  :func:`servotune.design.zoh_limit.zoh_settling_limit` (the earliest sample *any* input in the actuator
  range settles at, so the target always leaves room for a feedback loop);
* robust set-point steps: ``⌊R·b⌋`` samples, b the sampled continuous bound of
  :mod:`servotune.design.bounds` in samples, R the ratio level the robust search lowers;
* load steps: 0.3 s where L ≤ 50 ms and T ≤ 0.5 s, else (and robust) 0.5 s; or 1.3 (robust: 4) ×
  the feedback-only bound if that is later.

The settling ratio reported everywhere stays against the sampled continuous bound b (the
paper comparison uses it); the windows also carry k* so that reports can show both.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace

from servotune.design.bounds import load_step_bound_s, sampled_bound_s, setpoint_step_bound_s
from servotune.design.envelope import Envelope, EnvelopeTargets
from servotune.design.windows import BAND_FRACTION, ScenarioEvent, WindowSpec, _events, rest_points
from servotune.design.zoh_limit import zoh_settling_limit
from servotune.kernel.model import RPM_PER_VOLT, FopdtModel
from servotune.kernel.plant import discretise

NOMINAL_OVERSHOOT_TARGET = 0.005
ROBUST_OVERSHOOT_TARGET = 0.05
ROBUST_OVERSHOOT_HARD = 0.0495  # the NLP's hard bound, a hair under the target
NOMINAL_LIMIT_RATIO = 1.3  # settle by max(⌊1.3·k*⌋, k* + 2)
NOMINAL_LIMIT_SLACK = 2
LOAD_RECOVERY_S = 0.3
LOAD_SCOPE_DEAD_TIME_S = 0.05  # the 0.3 s load recovery is a target where L <= 50 ms and T <= 0.5 s
LOAD_SCOPE_TIME_CONSTANT_S = 0.5
# Robust: the nominal model's load recovery is held to a looser time. At 0.3 s it binds before
# the set-point steps do: the margin NLP then stalls a level or more above the steps' floor.
ROBUST_LOAD_RECOVERY_S = 0.5
NOMINAL_LOAD_RATIO = 1.3
ROBUST_LOAD_RATIO = 4.0
# Robust windows are sized to show settling up to ROBUST_TOP_RATIO × the bound; the problem's own
# targets sit there, so that its margin measures overshoot first and the search's outer loop
# lowers the level from where a start is.
ROBUST_TOP_RATIO = 11.0
ROBUST_EVENTS = ("step",)
# An envelope design bounds the small-signal loop's sensitivity peak: on the nominal model (the
# usual 2.0: GM >= 2, PM >= 29°) and, robustly, on every corner of the box (4.0: GM >= 1.33, PM >= 14°,
# a guard against a loop that only the saturations keep tame; the corners' steps set the rest).
MS_MAX_NOMINAL = 2.0
MS_MAX_CORNER = 4.0  # other models: the 200 RPM step only (the rest is verified, not optimised)


def load_recovery_required(model: FopdtModel) -> bool:
    """Whether a nominal design is held to the 0.3 s load recovery: on plants with L ≤ 50 ms and
    T ≤ 0.5 s (the design targets' scope). Slower or longer-delayed plants get the robust design's
    0.5 s instead: at 0.3 s their load window binds the set-point steps (the margin NLP's binding
    windows, ``bench/heldout_bound.py``), and their load recovery is reported, not targeted."""
    return model.dead_time_s <= LOAD_SCOPE_DEAD_TIME_S and model.time_constant_s <= LOAD_SCOPE_TIME_CONSTANT_S


def nominal_target_samples(limit_samples: int) -> int:
    """The nominal settling target for a held-input limit of ``limit_samples``: max(⌊1.3·k*⌋, k* + 2)."""
    return max(int(math.floor(NOMINAL_LIMIT_RATIO * limit_samples + 1e-9)), limit_samples + NOMINAL_LIMIT_SLACK)


@dataclass(frozen=True)
class TuningProblem:
    """The model set, the windows and their targets, for one design.

    Attributes
    ----------
    models : tuple of FopdtModel
        The model set (one model for a nominal design); ``models[nominal_index]`` is the nominal.
    windows : tuple of WindowSpec
        Short windows (what the NLP and the exact judgement simulate), ``target_k`` set.
    limit_k : tuple of int or None
        Per window: the held-input limit k* (set-point windows of a nominal problem; None else).
    bound_k : tuple of int or None
        Per window: the sampled continuous bound in samples (the settling ratio's denominator).
    holds : tuple of (float, float)
        Every (r [V], u [V]) rest state the scenarios visit, for every model.
    limits : tuple
        (y_scale_v, u_scale_v, u_min_v, u_max_v).
    robust : bool
    ratio_level : float or None
        The level the set-point targets stand for (see :meth:`at_level`).
    own_k : tuple of int
        The targets the problem was built with.
    """

    models: tuple
    nominal_index: int
    sample_time_s: float
    limits: tuple
    load_v: float
    robust: bool
    windows: tuple
    limit_k: tuple
    bound_k: tuple
    holds: tuple
    ratio_level: float | None = None
    own_k: tuple = ()  # the targets the problem was built with (with_targets leaves them)
    envelope: Envelope | None = None
    # (model index, largest sensitivity peak Ms) of the small-signal loop: a hard constraint of
    # an envelope design (servotune.design.margins), empty otherwise.
    ms_bounds: tuple = ()

    @property
    def overshoot_target(self) -> float:
        return ROBUST_OVERSHOOT_TARGET if self.robust else NOMINAL_OVERSHOOT_TARGET

    @property
    def target_k(self) -> tuple:
        return tuple(w.target_k for w in self.windows)

    def is_setpoint(self, j: int) -> bool:
        ev = self.windows[j].event
        return ev.r0_v != ev.r1_v

    def with_targets(self, target_k: Sequence[int | None], ratio_level: float | None = None) -> TuningProblem:
        """The same problem with other target samples (the NLP is not rebuilt: targets are parameters)."""
        wins = tuple(replace(w, target_k=None if k is None else int(k)) for w, k in zip(self.windows, target_k))
        return replace(self, windows=wins, ratio_level=ratio_level if ratio_level is not None else self.ratio_level)

    def level_base(self, j: int) -> int | None:
        """What window ``j``'s level multiplies: k* (nominal) or the sampled bound (robust);
        None for a load window (its target does not move with the level)."""
        if not self.is_setpoint(j) or self.windows[j].event.role == "envelope":
            return None  # load and envelope windows keep their targets
        return self.bound_k[j] if self.robust else self.limit_k[j]

    def level_of(self, settle_k) -> float:
        """The level a candidate reached: the worst settled sample / base over the set-point windows."""
        out = 0.0
        for j, s in enumerate(settle_k):
            base = self.level_base(j)
            if base:
                out = max(out, s / base)
        return out

    def at_level(self, level: float, strict: bool = False) -> TuningProblem:
        """Every set-point window's target at ``level`` × its base (``strict``: strictly below it),
        never earlier than the problem's own target in a nominal problem (robust: the level is the
        target). Load windows keep their targets."""
        out = []
        for j, (w, own) in enumerate(zip(self.windows, self.own_k)):
            base = self.level_base(j)
            if not base:
                out.append(w.target_k)
                continue
            k = int(math.ceil(level * base - 1e-9)) - 1 if strict else int(math.floor(level * base + 1e-9))
            k = max(1, min(k, w.n_samples - 1))
            out.append(k if self.robust else max(own, k))
        return self.with_targets(out, level)

    def at_own_targets(self) -> bool:
        return self.target_k == self.own_k


def _bound_samples(model: FopdtModel, ev: ScenarioEvent, sample_time_s: float, u_min_v: float,
                   u_max_v: float) -> int | None:
    """The sampled continuous bound [samples] of a window's event; None if there is no finite one."""
    try:
        if ev.r0_v != ev.r1_v:
            bound = setpoint_step_bound_s(model, ev.r0_v, ev.r1_v, BAND_FRACTION * abs(ev.r1_v - ev.r0_v),
                                          u_min_v, u_max_v)
        else:
            bound = load_step_bound_s(model, ev.r1_v, ev.load1_v - ev.load0_v, BAND_FRACTION * abs(ev.r1_v),
                                      u_min_v, u_max_v)
    except ValueError:
        return None
    if not math.isfinite(bound):
        return None
    return int(round(sampled_bound_s(bound, sample_time_s) / sample_time_s))


def _is_corner(m: FopdtModel, models: Sequence[FopdtModel]) -> bool:
    """Whether ``m`` sits at an extreme of K, T and L at once among ``models`` (a corner of the box)."""
    for attr in ("gain", "time_constant_s", "dead_time_s"):
        values = [getattr(x, attr) for x in models]
        if getattr(m, attr) not in (min(values), max(values)) or min(values) == max(values):
            return False
    return True


def envelope_windows(models: Sequence[FopdtModel], nominal_index: int, sample_time_s: float, limits: tuple,
                     envelope: Envelope, robust: bool, dense: bool = False,
                     nominal_targets: EnvelopeTargets | None = None) -> list[WindowSpec]:
    """The envelope's steps as fixed-target windows (:mod:`servotune.design.envelope`'s targets).

    The nominal model sees the smallest step from the bottom and at the top, the largest step up
    and down, and a middle step in motion, at the nominal targets (2 % overshoot, settled by
    max(2 × the held-input limit, 0.3 s)). A robust design also sees, on each corner of the model
    box, the largest step up and the smallest at the top, at the robust targets (5 %, 5 ×, 0.6 s).
    ``dense`` (a family without an NLP, whose windows cost only simulation): the corners also see
    200, 400 and 800 RPM steps up from the bottom and down to it, where a partly saturated step
    overshoots most on the slow, long-delay corner, and the nominal model steps of 100 to 800 RPM
    up and down, where the actuator starts to saturate. ``nominal_targets`` replaces the nominal
    model's targets (a design to a margin: the autotune's, tighter than the targets it checks).
    """
    u_min_v, u_max_v = limits[2], limits[3]
    lo, hi = envelope.setpoint_min_rpm / RPM_PER_VOLT, envelope.top_v
    small, large = envelope.step_min_rpm / RPM_PER_VOLT, envelope.largest_step_rpm / RPM_PER_VOLT
    mid, mid_step = 0.5 * (lo + hi), min(large, 200.0 / RPM_PER_VOLT)
    sizes = sorted({small, min(large, 50.0 / RPM_PER_VOLT), min(large, 400.0 / RPM_PER_VOLT)})
    nominal_steps = [(lo, lo + s) for s in sizes] + [(hi - small, hi), (lo, lo + large), (lo + large, lo),
                                                     (mid - 0.5 * mid_step, mid + 0.5 * mid_step)]
    corner_steps = [(lo, lo + large), (hi - small, hi)]
    if dense:
        medium = sorted({min(large, v / RPM_PER_VOLT) for v in (200.0, 400.0, 800.0)})
        corner_steps += [(lo, lo + s) for s in medium] + [(lo + s, lo) for s in medium]
        # Where the step starts to saturate the actuator, the nominal settling binds at its 0.3 s
        # floor, one sample either side: every 50 RPM there, from rest, to rest, and at the top.
        between = sorted({min(large, v / RPM_PER_VOLT) for v in range(100, 1001, 50)})
        nominal_steps += [(lo, lo + s) for s in between] + [(lo + s, lo) for s in between]
        nominal_steps += [(hi - s, hi) for s in between if s <= 300.0 / RPM_PER_VOLT]
        nominal_steps += [(hi, hi - s) for s in between if s >= 500.0 / RPM_PER_VOLT]
    out = []
    for i, m in enumerate(models):
        if i == nominal_index:
            steps, targets = nominal_steps, nominal_targets or EnvelopeTargets()
        elif robust and _is_corner(m, models):
            steps, targets = corner_steps, EnvelopeTargets.robust()
        else:
            continue
        for r0, r1 in steps:
            band_v = BAND_FRACTION * abs(r1 - r0)
            try:
                k_star = zoh_settling_limit(m, r0, r1, band_v, sample_time_s, u_min_v, u_max_v).samples
            except ValueError:
                continue  # the step cannot be held: the envelope's check reports it
            target = int(math.floor(targets.settle_by_s(k_star * sample_time_s) / sample_time_s + 1e-9))
            # Long enough to see the band held a while past the target and the steady state; the
            # envelope check (servotune.design.envelope) verifies the rest of each step.
            n = int(min(200 if i != nominal_index else 240, max(60, target + 40)))
            # The steady-state error allowed at the new set-point, held over the window's last 20 %.
            tail_band = (targets.sse_allowed_rpm(r1 * RPM_PER_VOLT) / RPM_PER_VOLT) / abs(r1 - r0)
            ev = ScenarioEvent(f"envelope {r0 * RPM_PER_VOLT:g}->{r1 * RPM_PER_VOLT:g} RPM", r0, r1, 0.0, 0.0,
                               0.0, "envelope")
            over = targets.overshoot_percent / 100.0
            out.append(WindowSpec(ev, i, discretise(m, sample_time_s), m.gain, n, target, band_v / abs(r1 - r0),
                                  abs(r1 - r0), over, 1.0, target, over, 0,
                                  tail_band if tail_band < BAND_FRACTION else 0.0, n - n // 5))
    return out


def envelope_holds(models: Sequence[FopdtModel], envelope: Envelope) -> tuple:
    """The (r [V], u [V]) steady states at the envelope's bottom and top, under its smallest and
    largest load, for every model: the I neuron must be able to hold each (a hard constraint)."""
    points = set()
    for m in models:
        for r_v in (envelope.setpoint_min_rpm / RPM_PER_VOLT, envelope.top_v):
            for load in (envelope.load_min_v, envelope.load_max_v):
                points.add((r_v, r_v / m.gain + load))
    return tuple(sorted(points))


def build_problem(models: Sequence[FopdtModel], nominal_index: int, sample_time_s: float, limits: tuple,
                  load_v: float, robust: bool, envelope: Envelope | None = None,
                  dense: bool = False, envelope_targets: EnvelopeTargets | None = None) -> TuningProblem:
    """The windows and targets of a design over ``models`` (see the module docstring); with an
    ``envelope``, also its steps (:func:`envelope_windows`, the nominal model's at ``envelope_targets``)
    and its steady states (:func:`envelope_holds`)."""
    u_min_v, u_max_v = limits[2], limits[3]
    over = ROBUST_OVERSHOOT_TARGET if robust else NOMINAL_OVERSHOOT_TARGET
    windows, limit_k, bound_k = [], [], []
    for i, m in enumerate(models):
        if envelope is not None and robust and i != nominal_index and not _is_corner(m, models):
            # An envelope design optimises the paper's step on the corners only (the grid's other
            # models lie between them, and the verification still judges all 27): the envelope's
            # windows nearly double the NLP, and these 18 windows cost as much and bind least.
            continue
        for ev in _events(load_v):
            if robust and i != nominal_index and ev.name not in ROBUST_EVENTS:
                continue
            is_load = ev.r0_v == ev.r1_v
            if is_load and ev.load1_v == ev.load0_v:
                continue
            b = _bound_samples(m, ev, sample_time_s, u_min_v, u_max_v)
            k_star = None
            if is_load:
                ratio = ROBUST_LOAD_RATIO if robust else NOMINAL_LOAD_RATIO
                recovery_s = ROBUST_LOAD_RECOVERY_S if robust or not load_recovery_required(m) else LOAD_RECOVERY_S
                target = max(int(math.floor(recovery_s / sample_time_s + 1e-9)),
                             int(math.floor(ratio * (b or 0) + 1e-9)))
            elif b is None:
                continue  # no input in range settles this step: nothing to optimise on it
            elif robust:
                target = int(math.floor(ROBUST_TOP_RATIO * b + 1e-9))
            else:
                k_star = zoh_settling_limit(m, ev.r0_v, ev.r1_v, BAND_FRACTION * abs(ev.r1_v - ev.r0_v),
                                            sample_time_s, u_min_v, u_max_v).samples
                target = nominal_target_samples(k_star)
            # Long enough to see the tail after the target, short enough to stay cheap.
            n = int(min(200, max(60, (target + (b or 0) + 10) if robust and not is_load else 2 * target + 10,
                                 math.ceil(1.5 * m.t_sum_s / sample_time_s))))
            scale = abs(m.gain * (ev.load1_v - ev.load0_v)) if is_load else abs(ev.r1_v - ev.r0_v)
            band = BAND_FRACTION * (abs(ev.r1_v) if is_load else abs(ev.r1_v - ev.r0_v)) / scale
            # Nominal: every window is also run to the end of its segment and its sse judged there
            # (a slow plant's integral tail can sit inside the band for seconds).
            sse = max(n, round(ev.duration_s / sample_time_s)) if ev.duration_s and not robust else 0
            windows.append(WindowSpec(ev, i, discretise(m, sample_time_s), m.gain, n, target, band, scale,
                                       None if is_load else over, 0.3 if is_load else 1.0, target,
                                       None if is_load else over, sse))
            limit_k.append(k_star)
            bound_k.append(b)
    holds = rest_points(models, load_v)
    if envelope is not None:
        extra = envelope_windows(models, nominal_index, sample_time_s, limits, envelope, robust, dense,
                                 envelope_targets)
        windows += extra
        limit_k += [None] * len(extra)
        bound_k += [None] * len(extra)
        holds = tuple(sorted(set(holds) | set(envelope_holds(models, envelope))))
    ms_bounds: tuple = ()
    if envelope is not None:
        ms_bounds = ((nominal_index, MS_MAX_NOMINAL),) + tuple(
            (i, MS_MAX_CORNER) for i, m in enumerate(models) if robust and i != nominal_index and _is_corner(m, models))
    problem = TuningProblem(tuple(models), nominal_index, float(sample_time_s), tuple(float(v) for v in limits),
                            float(load_v), bool(robust), tuple(windows), tuple(limit_k), tuple(bound_k),
                            holds, ROBUST_TOP_RATIO if robust else None,
                            tuple(w.target_k for w in windows), envelope, ms_bounds)
    return problem

