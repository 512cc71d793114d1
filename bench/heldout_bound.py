"""Are the held-out plants' nominal targets reachable by the paper's 2-3-1 network? The binding
cases of the margin NLP, solved to convergence from many starts at each plant's own targets.

For each of the 12 held-out plants (seed 2026, the draw of tests/design/test_heldout.py and
``bench/design_opt.py --sections heldout``) the nominal :class:`~servotune.design.problem.TuningProblem`
is built as the design builds it (targets max(⌊1.3·k*⌋, k* + 2) on the set-point steps, the load
target of its scope). The margin NLP of :class:`servotune.design._casadi.MarginNlp`

    minimise s   subject to   |e_k| ≤ s·band from each window's target sample on,
                              overshoot ≤ s·0.5 %,  every rest state inside the I neuron's range

is then solved from ``--starts`` distinct starts (the best of a 40 000-candidate random
pre-search, the design's own pre-search) with the ε continuation 1e-3 → 1e-6 and re-centred
solves until the solution lies strictly inside the ±30 % trust box (a KKT point of the problem
without the box) with IPOPT's ``Solve_Succeeded``/``Solved_To_Acceptable_Level``. Every target is
met exactly when s ≤ 1 (checked again on the exact hard-saturation loop). Printed per plant: the
minimum converged s* over the starts, how many starts converged, and the windows that bind at
the best solution (the set-point windows' settling and overshoot rows, the load window).

A minimum s* > 1 over every start, each a converged interior KKT point with no weight at its
box, is the evidence that the targets are out of the network's reach on that plant (local
optimality from many starts, not a global certificate).

    python3 bench/heldout_bound.py [--plants 0,1,...] [--starts N] [--load-target K] [--json OUT]
    python3 bench/heldout_bound.py --plant K,T,L [--plant ...] --ratio 1.5 --overshoot 0.01 [--no-load]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from servotune.design import search as S  # noqa: E402
from servotune.design.problem import build_problem, load_recovery_required  # noqa: E402
from servotune.design.search import PIDNN_SPACE, SearchSettings  # noqa: E402
from servotune.kernel.model import FopdtModel  # noqa: E402
from servotune.kernel.scenarios import DEFAULT_LOAD_V  # noqa: E402

HELDOUT_SEED = 2026
LIMITS = (10.0, 10.0, -10.0, 10.0)  # y scale, u scale [V], actuator range [V]
TS = 0.01
TRUST = 0.3
INTERIOR = 0.25  # a solve whose step stays below this (relative, < TRUST) ended inside the box
MAX_SOLVES = 40
CONVERGED = ("Solve_Succeeded", "Solved_To_Acceptable_Level")


def heldout_plants(n: int = 12, seed: int = HELDOUT_SEED) -> list[FopdtModel]:
    rng = np.random.default_rng(seed)
    return [FopdtModel(float(rng.uniform(0.5, 2.0)), float(rng.uniform(0.1, 1.0)), float(rng.uniform(0.005, 0.1)))
            for _ in range(n)]


def converge(nlp, problem, masks, start: np.ndarray, margin0: float, overshoot: float | None = None) -> dict:
    """Re-centred warm solves from ``start`` until a converged solve ends inside the trust box."""
    w, s0 = np.asarray(start, dtype=float), max(margin0, 1e-3)
    over = S._over_ab(problem) if overshoot is None else (overshoot, 0.0)
    for i in range(MAX_SOLVES):
        eps = S.EPS_SCHEDULE[min(i, len(S.EPS_SCHEDULE) - 1)]
        sol = nlp.solve(w, masks, over, eps, s0, trust=TRUST, weight_bounds=(S.WEIGHT_LO, S.WEIGHT_HI))
        step = float(np.max(np.abs(sol.weights - w) / np.maximum(np.abs(w), 0.05)))
        w, s0 = sol.weights, sol.margin
        if i >= len(S.EPS_SCHEDULE) - 1 and step < INTERIOR and sol.status in CONVERGED:
            return {"weights": w, "s": sol.margin, "status": sol.status, "interior": True, "solves": i + 1}
    return {"weights": w, "s": s0, "status": sol.status, "interior": False, "solves": MAX_SOLVES}


def setpoint_only(problem):
    """The problem without its load windows: set-point steps only (the autotune's profile has no
    load step). The rest states stay those of the scenarios (the I neuron's range is kept)."""
    keep = [j for j, w in enumerate(problem.windows) if w.event.name != "load"]
    return replace(problem, **{name: tuple(getattr(problem, name)[j] for j in keep)
                               for name in ("windows", "limit_k", "bound_k", "own_k")})


def plant_bound(model: FopdtModel, starts: int, seed: int = 0, load_k: int | None = None,
                ratio: float | None = None, overshoot: float | None = None, load_everywhere: bool = False,
                no_load: bool = False) -> dict:
    problem = build_problem([model], 0, TS, LIMITS, DEFAULT_LOAD_V, False)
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
        # Outside the load target's scope: ask the load window only to recover by sample load_k
        # (at most its last sample), to see whether the load target is what binds. A target past
        # the window's end lengthens the window (to at most 200 samples, the design's longest).
        problem = replace(problem, windows=tuple(
            replace(w, n_samples=min(200, max(w.n_samples, load_k + 10))) if w.event.name == "load" else w
            for w in problem.windows))
        problem = problem.with_targets([min(load_k, w.n_samples - 1) if w.event.name == "load" else t
                                        for w, t in zip(problem.windows, problem.target_k, strict=True)])
    ctx = S._Context(problem, PIDNN_SPACE, SearchSettings(starts=starts, candidates=40000, seed=seed),
                     np.random.default_rng(seed), None)
    ctx.active_stages = ("presearch", "ipopt")
    t0 = time.perf_counter()
    cands = S.stage_presearch(ctx, [])
    nlp = S._nlp(ctx)
    masks = nlp.masks_from(problem.target_k)
    runs = []
    for c in cands:
        r = converge(nlp, problem, masks, c.params, c.margin, overshoot)
        judged, _ = S._judge(ctx, r["weights"])
        r["exact_margin"] = float(judged.margin[0])
        r["per_window"] = judged.per_window[0].tolist()
        r["overshoot_over_target"] = judged.other[0].tolist()
        w = r["weights"]
        r["weights_at_box"] = [i for i in range(9) if min(abs(w[i] - S.WEIGHT_LO[i]), abs(w[i] - S.WEIGHT_HI[i]))
                               <= 1e-6 * max(1.0, abs(w[i]))]
        runs.append(r)
    good = [r for r in runs if r["interior"] and r["status"] in CONVERGED and not r["weights_at_box"]]
    best = min(good or runs, key=lambda r: r["s"])
    names = [w.event.name for w in problem.windows]
    binding = [f"{names[j]} {best['per_window'][j]:.3f}"
               + (f" (overshoot {best['overshoot_over_target'][j]:.2f}× target)"
                  if best["overshoot_over_target"][j] > 0.98 * best["s"] else "")
               for j in range(len(names)) if best["per_window"][j] >= 0.98 * best["exact_margin"]]
    return {"model": model.to_dict(), "targets": list(problem.target_k), "k_star": list(problem.limit_k),
            "load_target_required": load_recovery_required(model), "starts": len(runs),
            "converged_interior": len(good), "min_s": best["s"], "exact_margin": best["exact_margin"],
            "binding": binding, "all_s": sorted(round(r["s"], 4) for r in runs),
            "time_s": time.perf_counter() - t0}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--plants", default=None, help="comma-separated indices of the held-out draw (default: all 12)")
    ap.add_argument("--starts", type=int, default=8)
    ap.add_argument("--load-target", type=int, default=None, metavar="K",
                    help="on plants outside the 0.3 s load target's scope, let the load window recover by "
                         "sample K instead (e.g. 69: by the end of its 0.7 s window; a later K lengthens the "
                         "window, to at most 200 samples)")
    ap.add_argument("--load-target-everywhere", action="store_true",
                    help="apply --load-target on every plant (targets without a load recovery, e.g. the autotune's)")
    ap.add_argument("--plant", action="append", default=[], metavar="K,T,L",
                    help="a plant (gain, time constant [s], dead time [s]) instead of the held-out draw; repeatable")
    ap.add_argument("--ratio", type=float, default=None,
                    help="set-point targets at ⌊R × the sampled continuous bound⌋ instead of max(⌊1.3·k*⌋, k* + 2)")
    ap.add_argument("--overshoot", type=float, default=None, metavar="FRACTION",
                    help="overshoot target (default: the nominal 0.005)")
    ap.add_argument("--no-load", action="store_true",
                    help="drop the load windows: set-point steps only (the autotune's profile)")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    if args.plant:
        plants = [FopdtModel(*(float(v) for v in text.split(","))) for text in args.plant]
        indices = list(range(len(plants)))
    else:
        plants = heldout_plants()
        indices = [int(i) for i in args.plants.split(",")] if args.plants else list(range(len(plants)))
    rows = []
    print(f"{'#':>2} {'K':>5} {'T s':>5} {'L ms':>5} {'k*':>10} {'targets':>13} {'conv':>5} {'min s*':>7} "
          f"{'exact':>7}  reachable  binding at the best")
    for i in indices:
        r = plant_bound(plants[i], args.starts, load_k=args.load_target, ratio=args.ratio, overshoot=args.overshoot,
                        load_everywhere=args.load_target_everywhere, no_load=args.no_load)
        r["index"] = i
        rows.append(r)
        m = plants[i]
        reach = "yes" if r["exact_margin"] <= 1.0 else "no"
        print(f"{i:>2} {m.gain:5.2f} {m.time_constant_s:5.2f} {1e3 * m.dead_time_s:5.1f} "
              f"{'/'.join(str(k) for k in r['k_star'] if k):>10} {'/'.join(str(k) for k in r['targets']):>13} "
              f"{r['converged_interior']:>2}/{r['starts']:<2} {r['min_s']:7.3f} {r['exact_margin']:7.3f}  {reach:>9}  "
              + "; ".join(r["binding"]), flush=True)
    blocked = [r["index"] for r in rows if r["exact_margin"] > 1.0 and r["converged_interior"] == r["starts"]]
    print(f"\nout of reach (every start converged inside the box, min s* > 1): {blocked or 'none'}")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1) + "\n", encoding="utf-8")


if __name__ == "__main__":
    main()
