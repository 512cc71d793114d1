"""The per-sample closed loop on plain floats against the same loop on numpy scalars.

The rig's loop, the single-plant simulator (``servotune.kernel.simulate.run_single_loop``) and
sysid's closed-loop fit step a controller one sample at a time on Python floats. On a float the
saturation (``servotune.kernel.saturation``) and the control laws take a fast path (min/max, no
numpy ufunc); on anything else, numpy's. Baseline, in the same run: the same loop with the
controller fed ``numpy.float64`` set-points and measurements, so every call takes the numpy path
(what every sample cost before the fast path). The two loops must give the same samples, bit for bit.

    python3 bench/float_paths.py [--samples 2000] [--repeats 7]
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from servotune.design.kuhn import kuhn_pid
from servotune.kernel.model import PAPER_MODEL
from servotune.kernel.pidnn import PidnnController
from servotune.kernel.plant import discretise
from servotune.kernel.simulate import run_single_loop

TS = 0.01


class NumpyScalars:
    """The controller fed numpy scalars: the numpy path of every saturation and law."""

    def __init__(self, inner):
        self.inner = inner

    def initial_state(self, r, y, u):
        return self.inner.initial_state(r, y, u)

    def step(self, state, r, y):
        return self.inner.step(state, np.float64(r), np.float64(y))


def _loop(controller, r, load, n):
    y, u = np.empty(n), np.empty(n)
    run_single_loop(controller, discretise(PAPER_MODEL, TS), r, load, None, -10.0, 10.0, 0.0, 0.0, y, u)
    return y, u


def _best(controller, r, load, n, repeats):
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = _loop(controller, r, load, n)
        best = min(best, time.perf_counter() - t0)
    return best, out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=2000)
    ap.add_argument("--repeats", type=int, default=7)
    args = ap.parse_args(argv)
    n = args.samples
    # Steps up and down to the actuator limit, and a load step: the saturation and anti-windup act.
    r = np.repeat(np.array([0.0, 1.0, 3.0, -2.0, 0.5]), -(-n // 5))[:n]
    load = np.where(np.arange(n) > n // 2, -1.0, 0.0)
    k = kuhn_pid(PAPER_MODEL)
    pid = k.controller(TS, -10.0, 10.0)
    pidnn = PidnnController.from_pid(pid.kp, pid.ki_per_s, pid.kd_s, TS)
    print(f"one plant (paper model), {n} samples, best of {args.repeats} runs per loop")
    failed = False
    for name, ctrl in (("Kuhn PID", pid), ("PIDNN (from Kuhn)", pidnn)):
        t_fast, (y_f, u_f) = _best(ctrl, r, load, n, args.repeats)
        t_np, (y_n, u_n) = _best(NumpyScalars(ctrl), r, load, n, args.repeats)
        same = y_f.tobytes() == y_n.tobytes() and u_f.tobytes() == u_n.tobytes()
        failed |= not same
        print(f"{name:18s}: floats {1e6 * t_fast / n:5.2f} us/sample, numpy scalars {1e6 * t_np / n:5.2f} us/sample, "
              f"ratio {t_np / t_fast:.1f}x; samples identical: {same}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
