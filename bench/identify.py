"""Benchmark: the default identification against what a Python user writes today.

    python3 bench/identify.py

Baseline: ``scipy.optimize.curve_fit`` of the single-step formula
y = y0 + K·Δu·(1 − e^(−(t − t0 − L)/T)) for t > t0 + L (t0 and Δu of the largest step known,
bounds T > 0, L >= 0, a reasonable start), on the same data. Two cases, each at 10^3, 10^4 and
10^5 samples, all synthetic from the paper's plant (``data/generate.py``: fine-step simulation,
ripple, noise 1 % of the step, jitter, 16-bit):

* ``step``: one 1 V step from an operating point in a 6 s record (10^5 samples = 60 µs sampling);
* ``staircase``: 10 ms sampling, a new random level every 3 s (10^5 samples = 1000 s, 333 steps),
  which the single-step formula cannot represent.

Times are the best of three runs, measured in the same process; the ratio is baseline/ours.
Target: the default fit on 10^5 samples in under 1 s.
"""

from __future__ import annotations

import argparse
import functools
import time
import warnings

import numpy as np
from repo_files import load

from servotune.sysid.identify import identify

gen = load("data/generate.py")
K, T, L = gen.TRUTH["K"], gen.TRUTH["T"], gen.TRUTH["L"]


def make(case: str, n: int, seed: int = 0):
    if case == "step":
        dt = 6.0 / (n - 1)
        return gen.synthesize(K, T, L, gen.staircase([0.5, 1.5], [1.0]), 6.0, sample_time_s=dt,
                              jitter_s=0.02 * dt, noise_v=0.01 * K, seed=seed, fine_step_s=min(5e-5, dt / 5))
    rng = np.random.default_rng(seed)
    duration = (n - 1) * 0.01
    times = np.arange(1.0, duration, 3.0)
    levels = rng.uniform(0.2, 3.0, times.size + 1)
    return gen.synthesize(K, T, L, gen.staircase(levels, times), duration, noise_v=0.01 * K, seed=seed,
                          fine_step_s=1e-4)


def baseline(t, u, y):
    from scipy.optimize import curve_fit

    changes = np.flatnonzero(np.diff(u)) + 1
    k = changes[np.argmax(np.abs(u[changes] - u[changes - 1]))]
    t0, du = t[k], u[k] - u[k - 1]

    def formula(tt, y0, gain, tau, delay):
        s = tt - t0 - delay
        return y0 + gain * du * np.where(s > 0, 1.0 - np.exp(-np.maximum(s, 0.0) / tau), 0.0)

    y0 = float(np.mean(y[max(k - 20, 0):k]))
    p0 = [y0, (float(np.mean(y[-20:])) - y0) / du, 0.5, 0.01]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        p, _ = curve_fit(formula, t, y, p0=p0, bounds=([-np.inf, -np.inf, 1e-6, 0.0], [np.inf, np.inf, 100.0, 10.0]),
                         maxfev=2000)
    return p[1], p[2], p[3]


def best_of(fn, repeats=3):
    best, out = np.inf, None
    for _ in range(repeats):
        start = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - start)
    return best, out


def errors(k, tc, lc):
    return f"K {100 * (k / K - 1):+6.2f} %  T {100 * (tc / T - 1):+6.2f} %  L {1000 * (lc - L):+6.2f} ms"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="10^3 samples only, one run each (a smoke test)")
    args = ap.parse_args()
    sizes = (1_000,) if args.quick else (1_000, 10_000, 100_000)
    identify(*make("step", 1000))  # import scipy and warm caches outside the timings
    print(f"truth K = {K}, T = {T} s, L = {L} s; times: best of 3 in this process\n")
    print(f"{'case':<10} {'N':>7} | {'ours [s]':>9} {'accuracy (ours)':<40}| {'curve_fit [s]':>13} "
          f"{'accuracy (baseline)':<40}| {'time ratio':>10}")
    worst_1e5 = 0.0
    for case in ("step", "staircase"):
        for n in sizes:
            t, u, y = make(case, n)
            t_ours, r = best_of(functools.partial(identify, t, u, y))
            t_base, b = best_of(functools.partial(baseline, t, u, y))
            ours = errors(r.model.gain, r.model.time_constant_s, r.model.dead_time_s)
            base = errors(*b)
            ok = (abs(r.model.gain / K - 1) <= 0.01 and abs(r.model.time_constant_s / T - 1) <= 0.03
                  and abs(r.model.dead_time_s - L) <= 0.003)
            print(f"{case:<10} {t.size:>7} | {t_ours:>9.3f} {ours + ('  ok' if ok else '  MISS'):<40}| "
                  f"{t_base:>13.3f} {base:<40}| {t_base / t_ours:>9.2f}x")
            if n == 100_000:
                worst_1e5 = max(worst_1e5, t_ours)
    if args.quick:
        return
    print(f"\ntarget: 10^5 samples in < 1 s — measured worst {worst_1e5:.3f} s: "
          f"{'met' if worst_1e5 < 1.0 else 'NOT met'}")


if __name__ == "__main__":
    main()
