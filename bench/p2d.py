"""Benchmark: P2D identification (``identify --structure p2d``) against a direct P2D curve fit.

    python3 bench/p2d.py

Records: the issue's P2D plant K 0.946, T1 = T2 = 0.15 s, L 35 ms, and a distinct-lag one
(K 2, T1 0.3 s, T2 0.1 s, L 50 ms): a four-level staircase, 10 ms sampling, white noise 1 % of
the largest step's response, simulated by scipy ``lsim`` on a 0.5 ms grid (``tests/sysid/
p2d_records.py``, independent of ``sysid``), 20 seeds each.

Baseline, in the same run: ``scipy.optimize.least_squares`` on all five parameters (K, T1, T2,
L, offset) of the same exact response, from the FOPDT fit's K and offset and a generic start
T1 = 0.7·T, T2 = 0.3·T, L = L_FOPDT — what a user writes without the equal-lag test or the
TΣ-keeping starts. Reported: the largest error over the seeds (lags relative, L in ms) and the
median time per record; the ratio is baseline/ours.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from repo_files import load

from servotune.sysid.fit import fit_fopdt
from servotune.sysid.identify_p2d import identify_p2d
from servotune.sysid.p2d import P2dModel, p2d_response

CASES = {"equal lags 0.15/0.15 s, L 35 ms": (0.946, 0.15, 0.15, 0.035),
         "distinct lags 0.3/0.1 s, L 50 ms": (2.0, 0.3, 0.1, 0.05)}
SEEDS = range(20)


def baseline(t, u, y):
    from scipy.optimize import least_squares

    f = fit_fopdt(t, u, y)
    p0 = [f.gain, 0.7 * f.time_constant_s, 0.3 * f.time_constant_s, f.dead_time_s, f.offset_v]

    def res(p):
        t1, t2 = max(p[1], p[2]), min(p[1], p[2])
        return p2d_response(t, u, P2dModel(p[0], t1, max(t2, 1e-6), p[3]), p[4]) - y

    sol = least_squares(res, p0, bounds=([-np.inf, 1e-4, 1e-4, 0.0, -np.inf], [np.inf, 50, 50, 5, np.inf]))
    k, a, b, lag, _ = sol.x
    return max(a, b), min(a, b), lag


def ours(t, u, y):
    p = identify_p2d(t, u, y)[0]["p2d"]
    return p["T1"], p["T2"], p["L"]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    ap.add_argument("--seeds", type=int, default=len(SEEDS), help=f"seeds per record (default {len(SEEDS)})")
    seeds = range(ap.parse_args().seeds)
    print(f"{'case':34} {'method':9} {'max |T1 err| %':>14} {'max |T2 err| %':>14} {'max |L err| ms':>14} "
          f"{'median s':>9}")
    for name, (k, t1, t2, lag) in CASES.items():
        times = {}
        for label, fn in (("ours", ours), ("baseline", baseline)):
            errs, dur = [], []
            for seed in seeds:
                t, u, y = load("tests/sysid/p2d_records.py").p2d_record(k, t1, t2, lag, noise_fraction=0.01,
                                                                        seed=seed)
                start = time.perf_counter()
                e1, e2, el = fn(t, u, y)
                dur.append(time.perf_counter() - start)
                errs.append((abs(e1 / t1 - 1), abs(e2 / t2 - 1), abs(el - lag)))
            e = np.max(np.array(errs), axis=0)
            times[label] = float(np.median(dur))
            print(f"{name:34} {label:9} {100 * e[0]:14.2f} {100 * e[1]:14.2f} {1000 * e[2]:14.2f} {times[label]:9.3f}")
        print(f"{'':34} time ratio baseline/ours: {times['baseline'] / times['ours']:.2f}")


if __name__ == "__main__":
    main()
