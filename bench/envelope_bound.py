"""Benchmark (evidence): the 27-grid's ratio R = 5 against the envelope, for any set-point path (an LP bound).

Issue 19 asks the recommended robust design for the envelope's steps on the K ±20 %, T ±20 %,
L ±30 % box and for the paper's 0 → 200 RPM step settled by 5 × its held-input limit on the
27-model grid. ``bench/envelope_level.py`` shows that the 2-DOF PID family stops near R = 6.5.
This script asks a much larger family, through ``servotune.design.prefilter_bound``: a PID
feedback on the measurement with *any* causal linear set-point path. For each feedback an LP gives
ε*, the smallest common violation (fraction of the step) of

- the envelope's smallest step (10 RPM) on the nominal model (≤ 2 %, settled by 0.3 s) and on the 8
  corners (≤ 5 %, settled by 0.6 s), and
- the paper step settled by R × its held-input limit on each of the 27 models, its command within
  ±10 V (the controllers that do not saturate there, as the search's best points do not);

ε* > 0: no set-point path meets them with that feedback. The feedbacks searched: a grid over Kp,
Ki, Kd, kept where the design's own sensitivity bounds hold (Ms ≤ 2 nominal, ≤ 4 on each corner,
``servotune.design.problem``), then Nelder–Mead from the best points with those bounds as
constraints. The best feedback's LP is re-solved on every sample of the horizon (the search's LPs
judge fewer: a relaxation), and the smallest R at which the LP is feasible there is found by
bisection. A negative ε* means R is *not* excluded in the linear regime; a path found by the LP is
not a design (only the horizon is judged, and the envelope's large steps saturate).

    python3 bench/envelope_bound.py [--level 5] [--grid 60] [--refine 3] [--iterations 40]
    python3 bench/envelope_bound.py --gains 8.26,16.7,0.0822 [--gains ...]   # given feedbacks, no search
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

import numpy as np

from servotune.design.margins import pid_ms
from servotune.design.prefilter_bound import PrefilterBound, grid_and_corners, prefilter_lp, requirements_for
from servotune.design.problem import MS_MAX_CORNER, MS_MAX_NOMINAL
from servotune.sysid.identify import identify
from servotune.sysid.records import read_step_record

DATA = Path(__file__).resolve().parents[1] / "data" / "ce110_step.csv"
TS = 0.01
# The search's LPs judge every sample to 0.8 s and every 20th after (a relaxation: still a bound); the
# best feedback's answer is then re-solved on every sample. The command is held within ±10 V on the
# paper step: the LP covers the controllers that do not saturate there (with no limit it "meets"
# the targets with kicks of 30 kV, which no actuator gives).
LP = {"horizon_s": 2.0, "thin_after_s": 0.8, "thin_every": 20, "command_limit_v": 10.0}
FULL = {**LP, "thin_after_s": 10.0}


def _setup():
    rec = read_step_record(str(DATA))
    nominal = identify(rec.t_s, rec.u_v, rec.y_v).model
    return (nominal, *grid_and_corners(nominal))


def _ms(gains: np.ndarray, models, ni: int, corner_idx) -> tuple[np.ndarray, np.ndarray]:
    nominal = pid_ms(gains, [models[ni]], TS)
    worst_corner = np.max([pid_ms(gains, [models[i]], TS) for i in corner_idx], axis=0)
    return nominal, worst_corner


def _ms_excess(g, models, ni, corner_idx) -> float:
    n, c = _ms(np.array([g]), models, ni, corner_idx)
    return max(0.0, float(n[0]) - MS_MAX_NOMINAL) + max(0.0, float(c[0]) - MS_MAX_CORNER)


def _grid(n_points: int, models, ni, corner_idx, rng) -> np.ndarray:
    kp = np.geomspace(0.5, 40.0, 24)
    ki = np.geomspace(2.0, 300.0, 24)
    kd = np.concatenate([[0.0], np.geomspace(0.005, 0.5, 14)])
    g = np.array(np.meshgrid(kp, ki, kd, indexing="ij")).reshape(3, -1).T
    n, c = _ms(g, models, ni, corner_idx)
    g = g[(n <= MS_MAX_NOMINAL) & (c <= MS_MAX_CORNER)]
    pick = rng.choice(len(g), size=min(n_points, len(g)), replace=False)
    return g[pick]


def _search(models, ni, corner_idx, reqs, args) -> tuple[PrefilterBound, int]:
    from scipy.optimize import minimize

    rng = np.random.default_rng(0)
    evaluated: list[PrefilterBound] = []

    def lp(g) -> PrefilterBound:
        b = prefilter_lp(tuple(g), models, reqs, sample_time_s=TS, **LP)
        evaluated.append(b)
        return b

    grid = [lp(g) for g in _grid(args.grid, models, ni, corner_idx, rng)]

    def objective(x: np.ndarray) -> float:
        g = np.exp(x)
        excess = _ms_excess(g, models, ni, corner_idx)
        if excess > 0.0:
            return 1.0 + excess  # outside the bounds: worse than any LP answer (ε* ≤ 1 always)
        v = lp(g).violation
        return v if math.isfinite(v) else 1.0

    finite = sorted((b for b in grid if math.isfinite(b.violation)), key=lambda b: b.violation)
    for start in finite[:args.refine]:
        x0 = np.log(np.maximum(np.array(start.gains), 1e-3))
        simplex = x0 + np.vstack([np.zeros(3), 0.25 * np.eye(3)])
        minimize(objective, x0, method="Nelder-Mead", options={"maxfev": args.iterations, "initial_simplex": simplex})
    ok = [b for b in evaluated if math.isfinite(b.violation)
          and _ms_excess(b.gains, models, ni, corner_idx) <= 1e-9]
    return min(ok, key=lambda b: b.violation), len(evaluated)


def _smallest_level(gains, models, ni, corner_idx, lo: float, hi: float, steps: int) -> float:
    """Bisection on R: the smallest level at which some set-point path meets everything (ε* ≤ 0)."""
    for _ in range(steps):
        mid = 0.5 * (lo + hi)
        v = prefilter_lp(gains, models, requirements_for(models, ni, corner_idx, mid, TS), sample_time_s=TS,
                         **FULL).violation
        lo, hi = (lo, mid) if v <= 0.0 else (mid, hi)
    return hi


def _line(label: str, b: PrefilterBound, models, ni, corner_idx, count: int, seconds: float) -> None:
    n, c = _ms(np.array([b.gains]), models, ni, corner_idx)
    kinds = sorted({"paper step" if x.startswith("paper") else "10 RPM nominal" if "nominal" in x
                    else "10 RPM corner" for x in b.binding})
    verdict = "some path meets every target" if b.violation <= 0 else "NO path meets them"
    print(f"{label}: best ε* {b.violation:+.4f} ({verdict}) "
          f"at Kp {b.gains[0]:.3g}, Ki {b.gains[1]:.3g} 1/s, Kd {b.gains[2]:.3g} s; Ms nominal {n[0]:.2f}, worst "
          f"corner {c[0]:.2f}; {count} LPs, {seconds:.0f} s; binding: {', '.join(kinds)}", flush=True)


def _judge_given(gains, models, ni, corner_idx, reqs, args) -> None:
    t0 = time.perf_counter()
    full = prefilter_lp(gains, models, reqs, sample_time_s=TS, **FULL)
    _line("given feedback, every sample of the horizon judged", full, models, ni, corner_idx, 1,
          time.perf_counter() - t0)
    t0 = time.perf_counter()
    level = _smallest_level(gains, models, ni, corner_idx, 1.0, 12.0, args.bisect)
    print(f"  the smallest R any set-point path reaches with that feedback: {level:.2f} "
          f"({args.bisect} bisection steps on every sample, {time.perf_counter() - t0:.0f} s)", flush=True)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--level", type=float, default=5.0, help="R of the paper step on the 27-grid (default 5)")
    ap.add_argument("--grid", type=int, default=60, help="feedbacks of the grid given an LP (default 60)")
    ap.add_argument("--refine", type=int, default=3, help="Nelder-Mead starts from the best grid points")
    ap.add_argument("--iterations", type=int, default=40, help="LPs per Nelder-Mead start")
    ap.add_argument("--bisect", type=int, default=6, help="bisection steps of the smallest level")
    ap.add_argument("--gains", action="append", default=None, metavar="KP,KI,KD",
                    help="judge this feedback instead of searching (repeatable)")
    args = ap.parse_args(argv)
    nominal, models, ni, corner_idx = _setup()
    reqs = requirements_for(models, ni, corner_idx, args.level, TS)
    print(f"model K {nominal.gain:.4g}, T {nominal.time_constant_s:.4g} s, L {nominal.dead_time_s:.4g} s; R = "
          f"{args.level:g}; {len(reqs)} requirements; LP horizon {LP['horizon_s']:g} s, the command within "
          f"±{LP['command_limit_v']:g} V on the paper step; the search's LPs judge every sample to "
          f"{LP['thin_after_s']:g} s, then every {LP['thin_every']}th; the answers printed, every sample\n", flush=True)
    if args.gains:
        for text in args.gains:
            _judge_given(tuple(float(v) for v in text.split(",")), models, ni, corner_idx, reqs, args)
        return 0
    t0 = time.perf_counter()
    best, count = _search(models, ni, corner_idx, reqs, args)
    label = f"search LPs, the design's Ms bounds (≤ {MS_MAX_NOMINAL:g} nominal, ≤ {MS_MAX_CORNER:g} corners)"
    _line(label, best, models, ni, corner_idx, count, time.perf_counter() - t0)
    t0 = time.perf_counter()
    full = prefilter_lp(best.gains, models, reqs, sample_time_s=TS, **FULL)
    _line("  the same feedback, every sample of the horizon judged", full, models, ni, corner_idx, 1,
          time.perf_counter() - t0)
    t0 = time.perf_counter()
    level = _smallest_level(best.gains, models, ni, corner_idx, 1.0, 12.0, args.bisect)
    print(f"  the smallest R any set-point path reaches with that feedback: {level:.2f} "
          f"({args.bisect} bisection steps on every sample, {time.perf_counter() - t0:.0f} s)", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
