"""Monte-Carlo benchmark: the vectorised closed-loop simulator against python-control.

10^4 closed loops (Kuhn PID on random FOPDT plants around the paper's model: K ±20 %, T ±20 %,
L ±30 %, so the whole-sample delays differ) × 1500 samples (the 15 s profile at 10 ms), linear
case (no actuator limit, no anti-windup), simulated

- by ``servotune.kernel.simulate.simulate_closed_loop`` on all plants at once (exact fractional delay), and
- by python-control: per plant, the ZOH-sampled plant with a Padé delay closed with the
  discrete PID (``sample_system`` + ``feedback``) and one ``forced_response`` call.

Both run in this process, one after the other. The python-control count is timed on a subset
and extrapolated unless ``--full`` is given (the output says which). The ratio is reported for
``forced_response`` alone and with the per-plant loop building; the target is >= 50x.

    python3 bench/simulate.py [--plants 10000] [--subset 200] [--full] [--seed 0]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from servotune.design.kuhn import kuhn_pid
from servotune.kernel.model import PAPER_MODEL, FopdtModel
from servotune.kernel.pid import PidController
from servotune.kernel.scenarios import make_scenario
from servotune.kernel.simulate import simulate_closed_loop

TS = 0.01
PADE_ORDER = 3  # the cheapest common choice: the baseline is timed at its fastest
TARGET_RATIO = 50.0


def random_plants(n: int, seed: int) -> list[FopdtModel]:
    rng = np.random.default_rng(seed)
    k = PAPER_MODEL.gain * rng.uniform(0.8, 1.2, n)
    t = PAPER_MODEL.time_constant_s * rng.uniform(0.8, 1.2, n)
    lag = PAPER_MODEL.dead_time_s * rng.uniform(0.7, 1.3, n)
    return [FopdtModel(float(a), float(b), float(c)) for a, b, c in zip(k, t, lag)]


def python_control_loop(model: FopdtModel, kp: float, ki: float, kd: float):
    import control

    plant = control.sample_system(model.to_control(PADE_ORDER), TS, "zoh")
    pid = (control.tf([kp], [1], TS) + control.tf([ki * TS, 0], [1, -1], TS)
           + control.tf([kd / TS, -kd / TS], [1, 0], TS))
    return control.feedback(pid * plant, 1)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--plants", type=int, default=10_000)
    ap.add_argument("--subset", type=int, default=200, help="python-control calls actually timed")
    ap.add_argument("--full", action="store_true", help="time all python-control calls (slow: minutes)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    import control

    models = random_plants(args.plants, args.seed)
    scenario = make_scenario("profile")
    g = kuhn_pid(PAPER_MODEL)
    ctrl = PidController(g.kp, g.ki, g.kd, TS, -1e12, 1e12, anti_windup="none")
    n_steps = scenario.n_samples(TS)
    delays = sorted({int(m.dead_time_s / TS) for m in models})
    print(f"{args.plants} closed loops x {n_steps} samples (Ts {TS * 1000:g} ms), whole-sample delays {delays}")

    t0 = time.perf_counter()
    ours = simulate_closed_loop(ctrl, models, scenario, u_min_v=-1e12, u_max_v=1e12)
    t_ours = time.perf_counter() - t0
    print(f"servotune.kernel.simulate (vectorised, exact fractional delay): {t_ours:.2f} s "
          f"({t_ours / (args.plants * n_steps) * 1e9:.1f} ns per plant-sample)")

    count = args.plants if args.full else min(args.subset, args.plants)
    idx = np.linspace(0, args.plants - 1, count).astype(int)
    t_build = t_forced = 0.0
    worst = worst_calm = 0.0
    t_s = ours.t_s
    # Away from the set-point changes (0, 5, 10 s) the Padé transient has died out.
    calm = ~((t_s % 5.0) < 0.3)
    for i in idx:
        t1 = time.perf_counter()
        loop = python_control_loop(models[i], g.kp, g.ki, g.kd)
        t2 = time.perf_counter()
        resp = control.forced_response(loop, T=ours.t_s, U=ours.r_v)
        t3 = time.perf_counter()
        t_build += t2 - t1
        t_forced += t3 - t2
        err = np.abs(np.asarray(resp.outputs) - ours.y_v[i])
        worst = max(worst, float(np.max(err)))
        worst_calm = max(worst_calm, float(np.max(err[calm])))
    scale = args.plants / count
    forced_total = t_forced * scale
    both_total = (t_forced + t_build) * scale
    how = "all calls timed" if count == args.plants else f"{count} calls timed, extrapolated x{scale:.0f}"
    print(f"python-control forced_response x {args.plants}: {forced_total:.1f} s ({how}; "
          f"{t_forced / count * 1e3:.2f} ms per call)")
    print(f"python-control sample_system + feedback + forced_response x {args.plants}: {both_total:.1f} s")
    print(f"agreement on the timed plants: max |y_ours - y_control| = {worst:.2e} V in the 0.3 s after "
          f"a set-point step (python-control's Pade order-{PADE_ORDER} delay rings there), "
          f"{worst_calm:.2e} V elsewhere")
    ratio = forced_total / t_ours
    print(f"ratio (forced_response only): {ratio:.0f}x; with loop building: {both_total / t_ours:.0f}x; "
          f"target >= {TARGET_RATIO:.0f}x: {'met' if ratio >= TARGET_RATIO else 'NOT met'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
