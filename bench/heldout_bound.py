"""Are the held-out plants' nominal targets reachable by the paper's 2-3-1 network? The binding
cases of the margin NLP, solved to convergence from many starts at each plant's own targets.

For each of the 12 held-out plants (seed 2026, the draw of tests/design/test_heldout.py and
``bench/design_opt.py --sections heldout``) the nominal :class:`~servotune.design.problem.TuningProblem`
is built as the design builds it (targets max(⌊1.3·k*⌋, k* + 2) on the set-point steps, the load
target of its scope). The margin NLP (``servotune.design.reachability.margin_bound``)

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
from pathlib import Path

from servotune.design.reachability import heldout_plants, margin_bound
from servotune.kernel.model import FopdtModel


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--plants", default=None, help="comma-separated indices of the held-out draw (default: all 12)")
    ap.add_argument("--starts", type=int, default=8)
    ap.add_argument("--candidates", type=int, default=40000,
                    help="the random pre-search's candidates, the best --starts of which are solved (default 40000)")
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
        bound = margin_bound(plants[i], args.starts, candidates=args.candidates, load_k=args.load_target,
                             ratio=args.ratio, overshoot=args.overshoot, load_everywhere=args.load_target_everywhere,
                             no_load=args.no_load)
        r = {**bound.to_dict(), "index": i, "out_of_reach": bound.out_of_reach}
        rows.append(r)
        m = plants[i]
        reach = "yes" if r["exact_margin"] <= 1.0 else "no"
        print(f"{i:>2} {m.gain:5.2f} {m.time_constant_s:5.2f} {1e3 * m.dead_time_s:5.1f} "
              f"{'/'.join(str(k) for k in r['k_star'] if k):>10} {'/'.join(str(k) for k in r['targets']):>13} "
              f"{r['converged_interior']:>2}/{r['starts']:<2} {r['min_s']:7.3f} {r['exact_margin']:7.3f}  {reach:>9}  "
              + "; ".join(r["binding"]), flush=True)
    blocked = [r["index"] for r in rows if r["out_of_reach"]]
    print(f"\nout of reach (every start converged inside the box, min s* > 1): {blocked or 'none'}")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1) + "\n", encoding="utf-8")


if __name__ == "__main__":
    main()
