"""Reachability bounds: can the paper's 2-3-1 network meet a plant's targets at all?

The evidence behind the strict xfails and the blocked targets (``bench/heldout_bound.py``, the
held-out plants and the autotune's K+T−L+ corner): at a plant's own targets the margin NLP of
:class:`servotune.design._casadi.MarginNlp`

    minimise s   subject to   |e_k| ≤ s·band from each window's target sample on,
                              overshoot ≤ s·overshoot target,  every rest state inside the I neuron's range

is solved to convergence from many starts (the best of a random pre-search, as the design's own
pre-search picks them), each with the ε continuation and re-centred solves until the solution
lies strictly inside the ±30 % trust box with IPOPT's ``Solve_Succeeded`` or
``Solved_To_Acceptable_Level``: a KKT point of the problem without the box. Every target is met
exactly when s ≤ 1, and each answer is judged again on the exact hard-saturation loop. A minimum
s* > 1 over every start, each converged inside the box with no weight at its bound, is the
evidence that the targets are out of the network's reach on that plant: local optimality from
many starts, not a global certificate.

Also here: the held-out draw of plants that the tests and the benches share
(:func:`heldout_plants`), and the affine map from held inputs to sampled outputs that the IAE
floor of ``bench/learning.py`` is a linear program over (:func:`affine_outputs`).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np

from servotune.design import search as _search
from servotune.design.problem import TuningProblem, build_problem, load_recovery_required
from servotune.design.zoh_limit import _affine_outputs
from servotune.kernel.model import FopdtModel
from servotune.kernel.scenarios import DEFAULT_LOAD_V

__all__ = ["CONVERGED", "HELDOUT_SEED", "N_WEIGHTS", "MarginBound", "affine_outputs", "closed_loop_step",
           "heldout_plants", "margin_bound", "setpoint_only"]

HELDOUT_SEED = 2026
# IPOPT's statuses that count as a converged solve (those of servotune.design._casadi).
CONVERGED = ("Solve_Succeeded", "Solved_To_Acceptable_Level")
N_WEIGHTS = 9  # the 2-3-1 network's weights
_LIMITS = (10.0, 10.0, -10.0, 10.0)  # y scale, u scale [V], actuator range [V]
_TS = 0.01
_TRUST = 0.3
_INTERIOR = 0.25  # a solve whose step stays below this (relative, < _TRUST) ended inside the box
_MAX_SOLVES = 40


def heldout_plants(n: int = 12, seed: int = HELDOUT_SEED) -> list[FopdtModel]:
    """The held-out draw: K 0.5–2, T 0.1–1 s, L 5–100 ms, uniform, seeded.

    Parameters
    ----------
    n : int
        How many plants (the tests and benches use 12).
    seed : int
        The random stream's seed (2026: tests/design/test_heldout.py, ``bench/design_opt.py``).

    Returns
    -------
    list of FopdtModel
    """
    rng = np.random.default_rng(seed)
    return [FopdtModel(float(rng.uniform(0.5, 2.0)), float(rng.uniform(0.1, 1.0)), float(rng.uniform(0.005, 0.1)))
            for _ in range(n)]


def affine_outputs(model: FopdtModel, sample_time_s: float, from_v: float, n: int) -> tuple[np.ndarray, np.ndarray]:
    """(A, c) with y[j] = A[j] @ u + c[j], j = 0..n, for held inputs u[0..n−1] [V] from rest at ``from_v``.

    Parameters
    ----------
    model : FopdtModel
        The plant (exact ZOH discretisation, fractional delay included).
    sample_time_s : float
        Ts [s].
    from_v : float
        The output the plant rests at before the first input [V].
    n : int
        Number of inputs.

    Returns
    -------
    A : numpy.ndarray
        (n + 1, n) matrix.
    c : numpy.ndarray
        (n + 1,) the free response: every input at 0 V from rest at ``from_v``.
    """
    a_mat, c = _affine_outputs(model, sample_time_s, from_v, n)
    return np.asarray(a_mat), np.asarray(c)


def closed_loop_step(delay_samples: int):
    """The design NLP's one closed-loop sample as a ``casadi.Function``, for bounds built on it.

    ``(x, r, load, w, plant, limits, eps) -> (x_next, y, u)``: the kernel's PIDNN forward pass,
    the actuator clip and the exact ZOH plant recursion, with the saturations smoothed by ``eps``
    (``bench/learning_bound.py`` unrolls it with ``mapaccum`` over a repeated profile).

    Parameters
    ----------
    delay_samples : int
        d, the whole samples of the plant's dead time: the state holds its d + 2 last inputs.

    Returns
    -------
    casadi.Function
        ``x`` = [y, h (d + 2), x_I, net_D(k−1)]; ``plant`` = [a, b_new, b_old];
        ``limits`` = [y_scale, u_scale, u_min, u_max].
    """
    from servotune.design import _casadi  # CasADi only for the NLP bounds

    return _casadi._step_function(delay_samples)


@dataclass(frozen=True)
class MarginBound:
    """The least converged margin s* at one plant's targets, over the starts.

    ``min_s`` is the NLP's margin at the best converged interior start (of all starts if none
    converged inside the box), ``exact_margin`` the same weights judged on the exact
    hard-saturation loop (≤ 1: every target met). ``binding`` names the windows within 2 % of the
    exact margin at the best answer.
    """

    model: FopdtModel
    targets_k: tuple[int | None, ...]
    k_star: tuple[int | None, ...]
    load_target_required: bool
    starts: int
    converged_interior: int
    min_s: float
    exact_margin: float
    binding: tuple[str, ...]
    all_s: tuple[float, ...]
    time_s: float
    best_weights: tuple[float, ...] = field(repr=False, default=())

    def __post_init__(self) -> None:
        if self.starts < 1 or not 0 <= self.converged_interior <= self.starts:
            raise ValueError(f"need 1 start or more and 0..starts converged, got {self.converged_interior}/"
                             f"{self.starts}")

    @property
    def reachable(self) -> bool:
        """Whether the best answer meets every target on the exact loop."""
        return self.exact_margin <= 1.0

    @property
    def out_of_reach(self) -> bool:
        """Every start converged inside its box, and the least margin is still above 1."""
        return self.exact_margin > 1.0 and self.converged_interior == self.starts

    def to_dict(self) -> dict:
        """JSON-ready: what ``bench/heldout_bound.py --json`` writes per plant."""
        return {"model": self.model.to_dict(), "targets": list(self.targets_k), "k_star": list(self.k_star),
                "load_target_required": self.load_target_required, "starts": self.starts,
                "converged_interior": self.converged_interior, "min_s": self.min_s,
                "exact_margin": self.exact_margin, "binding": list(self.binding), "all_s": list(self.all_s),
                "time_s": self.time_s}


def _converge(nlp, problem: TuningProblem, masks, start: np.ndarray, margin0: float,
              overshoot: float | None = None) -> dict:
    """Re-centred warm solves from ``start`` until a converged solve ends inside the trust box."""
    w, s0 = np.asarray(start, dtype=float), max(margin0, 1e-3)
    over = _search._over_ab(problem) if overshoot is None else (overshoot, 0.0)
    schedule = _search.EPS_SCHEDULE
    for i in range(_MAX_SOLVES):
        eps = schedule[min(i, len(schedule) - 1)]
        sol = nlp.solve(w, masks, over, eps, s0, trust=_TRUST, weight_bounds=(_search.WEIGHT_LO, _search.WEIGHT_HI))
        step = float(np.max(np.abs(sol.weights - w) / np.maximum(np.abs(w), 0.05)))
        w, s0 = sol.weights, sol.margin
        if i >= len(schedule) - 1 and step < _INTERIOR and sol.status in CONVERGED:
            return {"weights": w, "s": sol.margin, "status": sol.status, "interior": True}
    return {"weights": w, "s": s0, "status": sol.status, "interior": False}


def setpoint_only(problem: TuningProblem) -> TuningProblem:
    """The problem without its load windows: set-point steps only (the autotune's profile has no
    load step). The rest states stay those of the scenarios (the I neuron's range is kept).

    Parameters
    ----------
    problem : TuningProblem
        A nominal problem of :func:`servotune.design.problem.build_problem`.

    Returns
    -------
    TuningProblem
    """
    keep = [j for j, w in enumerate(problem.windows) if w.event.name != "load"]
    return replace(problem, windows=tuple(problem.windows[j] for j in keep),
                   limit_k=tuple(problem.limit_k[j] for j in keep), bound_k=tuple(problem.bound_k[j] for j in keep),
                   own_k=tuple(problem.own_k[j] for j in keep))


def _targeted_problem(model: FopdtModel, load_k: int | None, ratio: float | None, overshoot: float | None,
                      load_everywhere: bool, no_load: bool) -> TuningProblem:
    problem = build_problem([model], 0, _TS, _LIMITS, DEFAULT_LOAD_V, False)
    if no_load:
        problem = setpoint_only(problem)
    if ratio is not None:
        # Other targets: every set-point step settled by ⌊ratio × its sampled continuous bound⌋
        # (the settling ratio's own denominator), e.g. the autotune issue's 1.5.
        problem = problem.with_targets([int(np.floor(ratio * b + 1e-9)) if problem.is_setpoint(j) else t
                                        for j, (t, b) in enumerate(zip(problem.target_k, problem.bound_k,
                                                                       strict=True))])
    if overshoot is not None:
        problem = replace(problem, windows=tuple(
            replace(w, overshoot_target=overshoot) if w.overshoot_target is not None else w for w in problem.windows))
    if load_k is not None and (load_everywhere or not load_recovery_required(model)):
        # Ask the load window only to recover by sample load_k (at most its last sample), to see
        # whether the load target is what binds. A target past the window's end lengthens the
        # window (to at most 200 samples, the design's longest).
        problem = replace(problem, windows=tuple(
            replace(w, n_samples=min(200, max(w.n_samples, load_k + 10))) if w.event.name == "load" else w
            for w in problem.windows))
        problem = problem.with_targets([min(load_k, w.n_samples - 1) if w.event.name == "load" else t
                                        for w, t in zip(problem.windows, problem.target_k, strict=True)])
    return problem


def margin_bound(model: FopdtModel, starts: int = 8, seed: int = 0, candidates: int = 40000,
                 load_k: int | None = None, ratio: float | None = None, overshoot: float | None = None,
                 load_everywhere: bool = False, no_load: bool = False) -> MarginBound:
    """The least converged margin s* of the nominal problem at ``model``'s targets, over many starts.

    Parameters
    ----------
    model : FopdtModel
        The plant (Ts 10 ms, ±10 V, the nominal scenarios and targets of the design).
    starts : int
        How many distinct starts (the best of the pre-search's ``candidates``).
    seed : int
        The pre-search's random stream.
    candidates : int
        The pre-search's random candidates.
    load_k : int, optional
        Let the load window recover by this sample instead, on plants outside the load target's
        scope (all plants with ``load_everywhere``).
    ratio : float, optional
        Set-point targets at ⌊ratio × the sampled continuous bound⌋ instead of max(⌊1.3·k*⌋, k* + 2).
    overshoot : float, optional
        The overshoot target (a fraction; default the nominal 0.005).
    load_everywhere : bool
        Apply ``load_k`` on every plant.
    no_load : bool
        Drop the load windows: set-point steps only (:func:`setpoint_only`).

    Returns
    -------
    MarginBound
    """
    if starts < 1 or candidates < starts:
        raise ValueError(f"need 1 ≤ starts ≤ candidates, got starts {starts}, candidates {candidates}")
    problem = _targeted_problem(model, load_k, ratio, overshoot, load_everywhere, no_load)
    ctx = _search._Context(problem, _search.PIDNN_SPACE,
                           _search.SearchSettings(starts=starts, candidates=candidates, seed=seed),
                           np.random.default_rng(seed), None)
    ctx.active_stages = ("presearch", "ipopt")
    t0 = time.perf_counter()
    cands = _search.stage_presearch(ctx, [])
    nlp = _search._nlp(ctx)
    masks = nlp.masks_from(problem.target_k)
    runs = []
    for c in cands:
        r = _converge(nlp, problem, masks, c.params, c.margin, overshoot)
        judged, _ = _search._judge(ctx, r["weights"])
        r["exact_margin"] = float(judged.margin[0])
        r["per_window"] = judged.per_window[0].tolist()
        r["overshoot_over_target"] = judged.other[0].tolist()
        w = r["weights"]
        r["at_box"] = [i for i in range(9) if min(abs(w[i] - _search.WEIGHT_LO[i]), abs(w[i] - _search.WEIGHT_HI[i]))
                       <= 1e-6 * max(1.0, abs(w[i]))]
        runs.append(r)
    good = [r for r in runs if r["interior"] and r["status"] in CONVERGED and not r["at_box"]]
    best = min(good or runs, key=lambda r: r["s"])
    names = [w.event.name for w in problem.windows]
    binding = tuple(f"{names[j]} {best['per_window'][j]:.3f}"
                    + (f" (overshoot {best['overshoot_over_target'][j]:.2f}× target)"
                       if best["overshoot_over_target"][j] > 0.98 * best["s"] else "")
                    for j in range(len(names)) if best["per_window"][j] >= 0.98 * best["exact_margin"])
    return MarginBound(model=model, targets_k=tuple(problem.target_k), k_star=tuple(problem.limit_k),
                       load_target_required=load_recovery_required(model), starts=len(runs),
                       converged_interior=len(good), min_s=float(best["s"]), exact_margin=best["exact_margin"],
                       binding=binding, all_s=tuple(sorted(round(float(r["s"]), 4) for r in runs)),
                       time_s=time.perf_counter() - t0, best_weights=tuple(float(v) for v in best["weights"]))
