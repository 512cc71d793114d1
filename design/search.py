"""The staged search: stages that pass :class:`Candidate`\\ s on, held to one judgement.

Every stage takes the candidates so far and returns new ones, each carrying where it came from
(``origin``). One judgement decides everywhere: the exact hard-saturation loop of
:mod:`servotune.design.exact_loop` against the problem's targets, ranked by :meth:`Candidate.key` —
first the margin beyond 1 (≤ 1: every target met), then, as the one tie-break, the worst
settling ratio over the set-point windows (ITAE only separates exact ties). No stage's answer is
taken if that judgement says it is worse than the stage's start.

Stages (``SearchSettings.stages``):

``presearch``
    Random candidates of the space (log-uniform around the Kuhn mapping, which is candidate 0),
    judged in one vectorised batch; the best distinct ones go on.
``cma``
    CMA-ES (:mod:`servotune.design.cmaes`) on the margin from the best two.
``ipopt``
    The margin NLP of :class:`servotune.design._casadi.MarginNlp` (built once per problem, start and
    targets as parameters) from every candidate: a continuation over the smoothing ε down to
    1e-6, then a few re-centred solves of the ±30 % trust box while the exact margin improves.
``tighten``
    The outer loop. Nominal: the window with the worst ratio gets a target one sample earlier
    (the others keep what they reached), re-solved warm; kept while the exact margin stays ≤ 1.
    The improving step is IPOPT for the PIDNN, the exact-loop polish for a space without an NLP.
    Robust: the same outer loop on the ratio level R (every set-point target at R × its sampled
    bound): R is lowered (0.95 × the reached level, else one sample below it) while the exact
    margin stays ≤ 1. The first IPOPT solves run at R = 6 at most.

The ``ipopt`` stage also runs the nominal level descent: a start far from its targets is first
solved at a level (targets = level × k*) a little above where it is, then the level is lowered
(0.85 × the reached level, else one sample below it) while the exact margin stays ≤ 1, down to
the problem's own targets. Where that descent ends one sample short of them, the margin NLP
is also solved at the own targets directly from every start, with the full ε continuation; its
answer is taken only if it meets them.
``polish``
    Random multiplicative perturbations judged on the exact loop; never worse than its input.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from servotune.design.exact_loop import FUSED_MAX_CANDIDATES, judge
from servotune.design.margins import pid_ms, pidnn_ms
from servotune.design.problem import ROBUST_OVERSHOOT_HARD, ROBUST_OVERSHOOT_TARGET, TuningProblem
from servotune.design.spaces import _distinct_best

Progress = Callable[[str], None] | None
# Default stage lists, chosen by the ablation of bench/design_opt.py: nominal, the tighten and
# polish stages and the CMA-ES did not change the worst ratio and cost time; robust, the tighten
# stage is the level descent. A space without an NLP (the 2-DOF PID) gets the derivative-free stages.
STAGES_NOMINAL = ("presearch", "ipopt")
STAGES_ROBUST = ("presearch", "ipopt", "tighten")
STAGES_NO_NLP = ("presearch", "cma", "tighten", "polish")
STAGE_NAMES = ("presearch", "cma", "ipopt", "tighten", "polish")
EPS_SCHEDULE = (1e-3, 1e-4, 1e-6)
DESCENT_STEP = 0.85  # the level outer loop tries this × the reached level before one sample less
ROBUST_DESCENT_STEP = 0.95  # robust: the goal (~4.6) is a few steps below the start level
ROBUST_START_LEVEL = 6.0  # robust: the first IPOPT solves' level (ratio to the sampled bound)
ROBUST_RAISES = 2  # robust: re-solves at a higher level if the start level is not met
DIRECT_SAMPLES = 1  # nominal: the direct solve at the own targets where the descent ends this close


@dataclass(frozen=True)
class SearchSettings:
    """Budgets and switches of a search; counts, never seconds, so results do not depend on the machine.

    Attributes
    ----------
    stages : tuple of str
        Stage names in order (see the module docstring); None: the mode's default.
    candidates : int or None
        Pre-search size (None: 20 000).
    starts : int or None
        Pre-search candidates passed on (None: 2 nominal, 1 robust).
    seed : int
        Seed of every random stream of the search.
    recentre : int
        Extra final-ε IPOPT solves (re-centred trust box) per start while the margin improves.
    trust : float
        Half-width of IPOPT's trust box around each start, relative to each weight.
    tighten_steps : int
        Most outer-loop levels (solves) of the ``tighten`` stage.
    polish_rounds : int
        Rounds of the exact-loop polish.
    cma_generations : int
        Generations of each CMA-ES run of the ``cma`` stage.
    """

    stages: tuple | None = None
    candidates: int | None = None
    starts: int | None = None
    seed: int = 0
    recentre: int = 2
    tighten_steps: int = 6
    trust: float = 0.3
    polish_rounds: int = 8
    cma_generations: int = 100

    def __post_init__(self) -> None:
        if self.stages is not None:
            unknown = [s for s in self.stages if s not in STAGE_NAMES]
            if unknown or "presearch" not in self.stages:
                raise ValueError(f"stages must include 'presearch' and come from {STAGE_NAMES}, got {self.stages}")
        for name in ("recentre", "tighten_steps", "polish_rounds", "cma_generations"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0")


@dataclass(frozen=True)
class Candidate:
    """One set of parameters, its exact-loop judgement, and where it came from.

    ``ipopt`` is (status, objective, iterations) of the IPOPT solve that produced these very
    parameters, or None if no IPOPT solve did.
    """

    params: np.ndarray
    margin: float
    worst_ratio: float
    itae: float
    origin: tuple
    ipopt: tuple | None = None
    miss: float = math.nan

    def key(self) -> tuple:
        """The one ranking: the miss beyond 1, then the worst settling ratio, then the margin.

        ``miss`` is per window the settled sample / target sample where a window settles late
        (inf if it never settles), else its margin (overshoot or sse beyond 1); the worst over
        windows. It is ≤ 1 exactly when the margin is, but ranks misses by how late they settle,
        where the margin would rank a loop that never settles above one that settles late."""
        return (max(self.miss, 1.0), self.worst_ratio, self.margin)


@dataclass
class _Context:
    """What the stages share in one search (mutable bookkeeping, not a result)."""

    problem: TuningProblem
    space: SearchSpace
    settings: SearchSettings
    rng: np.random.Generator
    progress: Progress
    nlp: object = None
    evaluations: int = 0
    times_s: dict = field(default_factory=dict)
    ipopt_statuses: list = field(default_factory=list)
    nlp_build_s: float = 0.0
    active_stages: tuple = ()

    def report(self, text: str) -> None:
        if self.progress is not None:
            self.progress(text)


# ---------------------------------------------------------------------------------------------
# The judgement


def _judge(ctx: _Context, params: np.ndarray, problem: TuningProblem | None = None):
    problem = problem or ctx.problem
    params = np.atleast_2d(params)
    ctx.evaluations += params.shape[0]
    # The network's I neuron must be able to hold every rest state; the PID's batch loop checks its own.
    holds = problem.holds if ctx.space.has_nlp else ()
    many = ctx.space.many
    j = judge(lambda c, w: ctx.space.batch(c, w, problem), params, problem.windows, holds,
              problem.limits, problem.sample_time_s,
              many=None if many is None else (lambda c, ws: many(c, ws, problem)))
    if problem.ms_bounds and ctx.space.ms is not None:
        j = _with_ms(j, params, problem, ctx.space.ms)
    bounds = np.array([b if (b and problem.is_setpoint(i)) else np.nan for i, b in enumerate(problem.bound_k)])
    sp = np.isfinite(bounds)
    ratio = np.max(j.settle_k[:, sp] / bounds[sp], axis=1) if sp.any() else np.zeros(params.shape[0])
    return j, ratio


def _with_ms(j, params: np.ndarray, problem: TuningProblem, ms_of: Callable):
    """The judgement with each candidate's sensitivity peaks over their bounds folded into its
    margin (and, for the miss, into every window's non-settling part); only candidates still in
    the running (margin < 1.5) are computed, the rest keep their margin."""
    alive = np.flatnonzero(j.margin < 1.5)
    ratio = np.zeros(params.shape[0])
    for i, ms_max in problem.ms_bounds:
        if alive.size:
            ms = ms_of(params[alive], problem.models[i], problem)
            ratio[alive] = np.maximum(ratio[alive], ms / ms_max)
    ratio = np.where(np.isfinite(ratio), ratio, 1e3)
    return dataclasses.replace(j, margin=np.maximum(j.margin, ratio), other=np.maximum(j.other, ratio[:, None]))


def _miss(j, problem: TuningProblem) -> np.ndarray:
    targets = np.array([t if t else np.inf for t in problem.target_k], dtype=float)
    late = j.settle_k / targets[None, :]
    # A window that settles by its target is judged by its margin (≤ 1 from the band on), one that
    # settles late by how late; overshoot and sse count either way.
    return np.max(np.maximum(np.where(late > 1.0, late, j.per_window), j.other), axis=1)


def _candidates(ctx: _Context, params: np.ndarray, origin: tuple, ipopt: tuple | None = None,
                problem: TuningProblem | None = None) -> list[Candidate]:
    j, ratio = _judge(ctx, params, problem)
    miss = _miss(j, problem or ctx.problem)
    return [Candidate(np.asarray(p, dtype=float).copy(), float(m), float(r), float(i), origin, ipopt, float(x))
            for p, m, r, i, x in zip(np.atleast_2d(params), j.margin, ratio, j.itae, miss)]


def _scores(ctx: _Context, params: np.ndarray, problem: TuningProblem | None = None) -> np.ndarray:
    """:meth:`Candidate.key` as one number, for the polish."""
    j, ratio = _judge(ctx, params, problem)
    miss = _miss(j, problem or ctx.problem)
    return (1e3 * np.minimum(np.maximum(miss - 1.0, 0.0), 1e6) + np.minimum(ratio, 1e3)
            + 1e-3 * np.minimum(j.margin, 1.0))


def best(cands: list[Candidate]) -> Candidate:
    return min(cands, key=Candidate.key)


# ---------------------------------------------------------------------------------------------
# Stages


def stage_presearch(ctx: _Context, _cands: list[Candidate]) -> list[Candidate]:
    s = ctx.settings
    n = s.candidates if s.candidates is not None else 20000
    # Robust: one start; its outer loop is the expensive part, and in traced runs a second
    # start cost a second outer loop and ended in a slower basin than the first.
    k = s.starts if s.starts is not None else (1 if ctx.problem.robust else 2)
    params = ctx.space.random(ctx.problem, n, ctx.rng)
    j, ratio = _judge(ctx, params)
    # Candidate.key as one number: the miss beyond 1, then the worst ratio.
    rank = np.maximum(_miss(j, ctx.problem), 1.0) + 1e-3 * np.minimum(ratio, 1e3)
    picked = _distinct_best(np.where(np.isfinite(rank), rank, 1e9 + j.margin), params, k)
    out = _candidates(ctx, params[picked], ("presearch",))
    ctx.report(f"presearch: {n} candidates; best misses " + ", ".join(f"{c.miss:.3g}" for c in out)
               + " (<= 1: every target met)")
    return out


def stage_cma(ctx: _Context, cands: list[Candidate]) -> list[Candidate]:
    from servotune.design import cmaes

    sp = ctx.space
    starts = sorted(cands, key=Candidate.key)[:max(2, ctx.settings.starts or 0)]
    objective = lambda x: _judge(ctx, sp.from_free(x))[0].margin  # noqa: E731
    res = cmaes.minimise(objective, [sp.to_free(c.params) for c in starts], 0.5, ctx.settings.cma_generations,
                         ctx.rng, popsize=32, f_stop=0.95, stop_all=True)
    out = []
    for c, r in zip(starts, res):
        new = _candidates(ctx, sp.from_free(r.x), c.origin + ("cma",))[0]
        out.append(new if new.key() < c.key() else c)
        ctx.report(f"cma from {'+'.join(c.origin)}: margin {c.margin:.3g} -> {new.margin:.3g}")
    return out + [c for c in cands if not any(c is s for s in starts)]


def _nlp(ctx: _Context):
    if ctx.nlp is None:
        from servotune.design import _casadi

        t0 = time.perf_counter()
        p = ctx.problem
        base = ROBUST_OVERSHOOT_TARGET if p.robust else p.overshoot_target
        wins = [_casadi.MarginWindow(w.event.r0_v, w.event.r1_v, w.event.load0_v, w.event.load1_v, w.n_samples,
                                     w.plant, w.gain, w.scale_v, w.band, w.overshoot_target is not None,
                                     w.model_index, base / w.overshoot_target if w.overshoot_target else 1.0,
                                     w.tail_band, w.tail_k)
                for w in p.windows]
        ms = tuple((p.models[i], m) for i, m in p.ms_bounds)
        ctx.nlp = _casadi.MarginNlp(wins, p.limits, p.sample_time_s, p.holds, ms)
        ctx.nlp_build_s = time.perf_counter() - t0
        ctx.report(f"margin NLP built once in {ctx.nlp_build_s:.2f} s ({len(wins)} windows)")
    return ctx.nlp


WEIGHT_LO = np.array([-1e3] * 6 + [0.0, 0.02, 0.0])
WEIGHT_HI = np.array([1e3] * 6 + [4.0, 4.0, 4.0])


def _over_ab(problem: TuningProblem) -> tuple:
    # Nominal: the margin also covers overshoot (≤ s·target); robust: a hard bound under 5 %.
    return (0.0, ROBUST_OVERSHOOT_HARD) if problem.robust else (problem.overshoot_target, 0.0)


def _ipopt_from(ctx: _Context, start: Candidate, problem: TuningProblem, schedule: tuple,
                recentre: int) -> Candidate:
    """IPOPT solves from ``start`` on ``problem``'s targets; the best by the exact judgement on
    ``problem``, never worse than ``start`` (then ``start`` itself is returned)."""
    nlp = _nlp(ctx)
    masks = nlp.masks_from(problem.target_k)
    start_judged = _candidates(ctx, start.params, start.origin, start.ipopt, problem)[0]
    w, s0 = start.params, start_judged.margin
    best_c = start_judged
    steps = list(schedule) + [schedule[-1]] * recentre
    for i, eps in enumerate(steps):
        sol = nlp.solve(w, masks, _over_ab(problem), eps, s0, trust=ctx.settings.trust,
                        weight_bounds=(WEIGHT_LO, WEIGHT_HI))
        ctx.ipopt_statuses.append(sol.status)
        origin = start.origin if start.origin[-1:] == ("ipopt",) else start.origin + ("ipopt",)
        cand = _candidates(ctx, sol.weights, origin,
                           (sol.status, sol.objective, sol.iterations), problem)[0]
        improved = cand.key() < best_c.key()
        ctx.report(f"  ipopt eps {eps:g}: s {sol.margin:.4g}, exact margin {cand.margin:.4g}, worst ratio "
                   f"{cand.worst_ratio:.4g}, {sol.status}, {sol.iterations} it, {sol.solve_time_s:.2f} s")
        if improved:
            best_c = cand
        w, s0 = sol.weights, sol.margin
        if i >= len(schedule) and not improved:
            break  # the re-centred solves stopped gaining
    return best_c


def _level_max(problem: TuningProblem) -> float:
    """The highest level every set-point window can still show (a few samples before its end)."""
    out = math.inf
    for j, w in enumerate(problem.windows):
        base = problem.level_base(j)
        if base:
            out = min(out, (w.n_samples - 5) / base)
    return out


def _settles(ctx: _Context, params: np.ndarray, problem: TuningProblem) -> np.ndarray:
    return _judge(ctx, params, problem)[0].settle_k[0]


def _descend(ctx: _Context, cand: Candidate, problem: TuningProblem, steps: int,
             to_own: bool) -> tuple[Candidate, TuningProblem]:
    """The level outer loop: from a candidate that meets ``problem``'s targets, solve again with
    every set-point target just below the level it reached, while the exact margin stays ≤ 1.
    ``to_own``: stop once the problem's own targets are reached (nominal)."""
    p = ctx.problem
    for _ in range(steps):
        if to_own and problem.at_own_targets():
            break
        level = p.level_of(_settles(ctx, cand.params, problem))
        # A long step down first (DESCENT_STEP × the level), then one sample below where it is.
        step = ROBUST_DESCENT_STEP if p.robust else DESCENT_STEP
        for trial_level, strict in ((step * level, False), (level, True)):
            trial = p.at_level(trial_level, strict=strict)
            if trial.target_k == problem.target_k:
                continue
            new = _improve(ctx, cand, trial)
            met = new.margin <= 1.0
            ctx.report(f"  level {'<' if strict else '<='} {trial_level:.4g}: "
                       + ("met" if met else f"not met (margin {new.margin:.3g})"))
            if met:
                break
        else:
            break
        cand, problem = new, trial
    return cand, problem


def _samples_short(ctx: _Context, cand: Candidate, problem: TuningProblem) -> float:
    """How many samples the latest set-point window of ``cand`` settles after its target."""
    settles = _settles(ctx, cand.params, problem)
    return max((settles[j] - problem.target_k[j] for j in range(len(problem.windows)) if problem.is_setpoint(j)),
               default=0.0)


def stage_ipopt(ctx: _Context, cands: list[Candidate]) -> list[Candidate]:
    out = []
    p = ctx.problem
    firsts = []
    for c in cands:
        # The first level: a little above where the start is (so that its margin can reach 1), at
        # most what the windows can show.
        level = p.level_of(_settles(ctx, c.params, p))
        top = min(1.05 * level, _level_max(p))
        if p.robust:
            # Robust: minimising the margin at a level far above the goal only flattens the tail
            # and drifts to a slow basin; from a moderate level the margin pulls settling in.
            top = min(top, ROBUST_START_LEVEL)
        problem = p if (c.margin <= 1.0 and not p.robust) else p.at_level(top)
        new = _ipopt_from(ctx, c, problem, EPS_SCHEDULE, ctx.settings.recentre)
        for _ in range(ROBUST_RAISES if p.robust else 0):
            if new.margin <= 1.0:
                break
            # Not met at the start level: a little above where the answer settles, so that the
            # outer loop has a met level to descend from.
            problem = p.at_level(min(1.05 * p.level_of(_settles(ctx, new.params, problem)), _level_max(p)))
            new = _ipopt_from(ctx, new, problem, EPS_SCHEDULE[-1:], 0)
        firsts.append((new, problem, c))
    # Nominal: only the best first answer descends to the problem's own targets (the descent is
    # the expensive part; the robust descent is the tighten stage).
    order = sorted(range(len(firsts)), key=lambda i: (firsts[i][0].margin > 1.0, p.level_of(
        _settles(ctx, firsts[i][0].params, firsts[i][1]))))
    direct_from_every_start = False
    for rank, i in enumerate(order):
        new, problem, c = firsts[i]
        if rank == 0 and new.margin <= 1.0 and not p.robust:
            new, problem = _descend(ctx, new, problem, ctx.settings.tighten_steps, to_own=True)
        new = _candidates(ctx, new.params, new.origin, new.ipopt)[0]  # judged on the problem's own targets
        if rank == 0:
            # The descent's warm solves at the final ε can stall in the start's basin one sample
            # above the own targets; the full ε continuation at the own targets from each start
            # reaches them where they are reachable (bench/heldout_bound.py solves them this way).
            # Tried only that close: the held-out draw's misses two samples or more short are out
            # of the network's reach (bench/heldout_bound.py), and the solves there only cost time.
            direct_from_every_start = (not p.robust and new.margin > 1.0
                                       and _samples_short(ctx, new, p) <= DIRECT_SAMPLES)
        if direct_from_every_start and new.margin > 1.0:
            direct = _ipopt_from(ctx, c, p, EPS_SCHEDULE, ctx.settings.recentre)
            ctx.report(f"ipopt at the own targets from {'+'.join(c.origin)}: margin {direct.margin:.3g}, "
                       f"worst ratio {direct.worst_ratio:.4g}")
            # Taken only if it meets them: between two misses the margin at the own targets can
            # prefer an answer that settles later than the descent's.
            if direct.margin <= 1.0 and direct.key() < new.key():
                new = direct
        keep = new if new.key() < c.key() else c
        ctx.report(f"ipopt from {'+'.join(c.origin)}: miss {c.miss:.3g} -> {new.miss:.3g}, worst ratio "
                   f"{c.worst_ratio:.4g} -> {new.worst_ratio:.4g} ({new.ipopt[0] if new.ipopt else 'start kept'})"
                   + ("" if keep is new else "; start kept"))
        out.append(keep)
    return out


def _improve(ctx: _Context, cand: Candidate, problem: TuningProblem) -> Candidate:
    """One outer-loop step's improver on ``problem``: IPOPT if the space has an NLP, else the polish."""
    if ctx.space.has_nlp and "ipopt" in ctx.active_stages:
        return _ipopt_from(ctx, cand, problem, EPS_SCHEDULE[-1:], 1)
    return _polish_on(ctx, cand, problem, ctx.settings.polish_rounds)


def _window_settles(ctx: _Context, cand: Candidate, problem: TuningProblem) -> np.ndarray:
    j, _ = _judge(ctx, cand.params, problem)
    return j.settle_k[0]


def stage_tighten(ctx: _Context, cands: list[Candidate]) -> list[Candidate]:
    p = ctx.problem
    cur = best(cands)
    if cur.margin > 1.0 or not math.isfinite(cur.worst_ratio):
        ctx.report("tighten: the best candidate misses a target; nothing to tighten")
        return cands
    if p.robust:
        # The level outer loop, one level at a time: IPOPT's margin NLP at fixed targets (the
        # polish for a space without an NLP) as the improving step. A level variable with smooth
        # masks in the NLP was tried and stalled a level above this loop's result.
        cur, _ = _descend(ctx, cur, p, ctx.settings.tighten_steps, to_own=False)
        cur = _candidates(ctx, cur.params, cur.origin + ("tighten",), cur.ipopt)[0]
        return [cur] + [c for c in cands if c is not cur]
    refused: set = set()
    for _ in range(ctx.settings.tighten_steps):
        settles = _window_settles(ctx, cur, p)
        ratios = [(settles[j] / p.bound_k[j], j) for j in range(len(p.windows))
                  if p.is_setpoint(j) and p.bound_k[j] and j not in refused]
        if not ratios:
            break
        _, jw = max(ratios)
        targets = [min(t, int(s)) if (p.is_setpoint(j) and math.isfinite(s)) else t
                   for j, (t, s) in enumerate(zip(p.target_k, settles))]
        targets[jw] = int(settles[jw]) - 1
        trial_p = p.with_targets(targets)
        label = f"{p.windows[jw].event.name} by sample {targets[jw]}"
        new = _improve(ctx, cur, trial_p)
        new_judged = _candidates(ctx, new.params, cur.origin + ("tighten",), new.ipopt, trial_p)[0]
        if new_judged.margin <= 1.0:
            cur = _candidates(ctx, new.params, cur.origin + ("tighten",), new.ipopt)[0]
            ctx.report(f"tighten {label}: met; worst ratio {cur.worst_ratio:.4g}")
        else:
            ctx.report(f"tighten {label}: not met (margin {new_judged.margin:.3g})")
            refused.add(jw)
    return [cur] + [c for c in cands if c is not cur]


def _polish_on(ctx: _Context, cand: Candidate, problem: TuningProblem, rounds: int,
               batch_size: int = 1000, sigma0: float = 0.15) -> Candidate:
    best_p = cand.params.copy()
    best_s = float(_scores(ctx, best_p, problem)[0])
    for k in range(rounds):
        sigma = sigma0 * 0.6 ** (k % 8)
        trial = ctx.space.fix(best_p[None, :] * np.exp(sigma * ctx.rng.standard_normal((batch_size, best_p.size))))
        s = _scores(ctx, trial, problem)
        i = int(np.argmin(s))
        if s[i] < best_s:
            best_p, best_s = trial[i], float(s[i])
    if np.array_equal(best_p, cand.params):
        return cand
    # The IPOPT solve in its history stays on record: the polish only perturbs its answer.
    return _candidates(ctx, best_p, cand.origin + ("polish",), cand.ipopt, problem)[0]


def stage_polish(ctx: _Context, cands: list[Candidate]) -> list[Candidate]:
    cur = best(cands)
    # A family with the fused loop polishes in batches it runs fastest (exact_loop.FUSED_MAX_CANDIDATES).
    size = FUSED_MAX_CANDIDATES if ctx.space.many is not None else 1000
    new = _polish_on(ctx, cur, ctx.problem, ctx.settings.polish_rounds, batch_size=size)
    new = _candidates(ctx, new.params, new.origin, new.ipopt)[0]
    ctx.report(f"polish: margin {cur.margin:.3g} -> {new.margin:.3g}, worst ratio {cur.worst_ratio:.4g} -> "
               f"{new.worst_ratio:.4g}")
    return [new if new.key() < cur.key() else cur] + [c for c in cands if c is not cur]


STAGES = {"presearch": stage_presearch, "cma": stage_cma, "ipopt": stage_ipopt, "tighten": stage_tighten,
          "polish": stage_polish}


@dataclass(frozen=True)
class SearchResult:
    """The returned candidate and how the search went.

    ``ipopt_statuses`` lists the status of every IPOPT solve in order; ``times_s`` the wall time
    of each stage; ``evaluations`` how many loop sets the exact judgement simulated.
    """

    best: Candidate
    candidates: tuple
    evaluations: int
    times_s: dict
    ipopt_statuses: tuple
    nlp_build_s: float
    problem: TuningProblem


def run_search(problem: TuningProblem, space: SearchSpace, settings: SearchSettings | None = None,
               progress: Progress = None, extra: tuple = ()) -> SearchResult:
    """Run the stages of ``settings`` (default: the mode's) on ``problem`` over ``space``.

    ``extra`` are (label, params) starts added to the pre-search's. Raises KeyboardInterrupt
    between stages and from inside IPOPT when interrupted.
    """
    settings = settings or SearchSettings()
    if settings.stages:
        stages = settings.stages
    elif not space.has_nlp:
        stages = STAGES_NO_NLP
    else:
        stages = STAGES_ROBUST if problem.robust else STAGES_NOMINAL
    if not space.has_nlp:
        stages = tuple(s for s in stages if s != "ipopt")
    ctx = _Context(problem, space, settings, np.random.default_rng(settings.seed), progress)
    ctx.active_stages = stages
    cands: list[Candidate] = []
    for name in stages:
        t0 = time.perf_counter()
        cands = STAGES[name](ctx, cands)
        if name == "presearch":
            for label, params in extra:
                cands += _candidates(ctx, np.asarray(params, dtype=float), (label,))
        ctx.times_s[name] = ctx.times_s.get(name, 0.0) + time.perf_counter() - t0
    return SearchResult(best(cands), tuple(cands), ctx.evaluations, dict(ctx.times_s),
                        tuple(ctx.ipopt_statuses), ctx.nlp_build_s, problem)


# ---------------------------------------------------------------------------------------------
# Spaces as the search sees them


@dataclass(frozen=True)
class SearchSpace:
    """A controller family: random candidates, its exact batch loop, CMA-ES maps, and whether it
    has a margin NLP."""

    name: str
    random: Callable
    batch: Callable
    to_free: Callable
    from_free: Callable
    fix: Callable
    has_nlp: bool
    # (candidates, model, problem) -> each candidate's sensitivity peak on the model; None: unbounded.
    ms: Callable | None = None
    # (candidates, windows, problem) -> every window's batch in one loop; None: window by window.
    many: Callable | None = None


def _pidnn_space() -> SearchSpace:
    from servotune.design import spaces
    from servotune.design.exact_loop import pidnn_batch

    def fix(trial):
        trial[:, 3] = -trial[:, 2]
        return trial

    def random(problem, n, rng):
        m = problem.models[problem.nominal_index]
        w = spaces._random_pidnn(m, n, problem.sample_time_s, problem.limits, rng, wide=problem.envelope is not None)
        return fix(w)

    return SearchSpace("pidnn", random, lambda c, w, p: pidnn_batch(c, w, p.limits), spaces.pidnn_to_free,
                       spaces.pidnn_from_free, fix, True,
                       lambda c, m, p: pidnn_ms(c, [m], p.sample_time_s, p.limits[1], p.limits[0]))


def _pid_space() -> SearchSpace:
    from servotune.design import spaces
    from servotune.design.exact_loop import pid_batch

    def fix(trial):
        trial[:, :3] = np.abs(trial[:, :3])
        return trial

    return SearchSpace("pid", lambda p, n, rng: spaces._random_pid(p.models[p.nominal_index], n, rng),
                       lambda c, w, p: pid_batch(c, w, p.limits, p.sample_time_s), spaces._pid_to_free,
                       lambda x: spaces._pid_from_free(x), fix, False)


def _pid_bc_space() -> SearchSpace:
    from servotune.design import spaces
    from servotune.design.exact_loop import pid_batch, pid_batch_many

    def fix(trial):
        trial[:, :3] = np.abs(trial[:, :3])
        trial[:, 5:7] = np.abs(trial[:, 5:7])
        return trial

    def random(problem, n, rng):
        return spaces.random_pid_bc(problem.models[problem.nominal_index], n, problem.sample_time_s, rng)

    return SearchSpace("pid-bc", random, lambda c, w, p: pid_batch(c, w, p.limits, p.sample_time_s),
                       spaces.pid_bc_to_free, spaces.pid_bc_from_free, fix, False,
                       lambda c, m, p: pid_ms(c, [m], p.sample_time_s),
                       lambda c, ws, p: pid_batch_many(c, ws, p.limits, p.sample_time_s))


PIDNN_SPACE = _pidnn_space()
PID_SPACE = _pid_space()
# The envelope's 2-DOF PID: set-point weights b and c, back-calculation at a searched Kt, and a
# lead-lag set-point filter (bench/envelope.py: without it the nominal steps miss by a sample).
PID_BC_SPACE = _pid_bc_space()
