"""Benchmark (exploration): an LP-designed set-point path on the whole envelope, in the exact loop.

``bench/envelope_bound.py`` shows that the 27-grid's R = 5 is not out of reach in the linear
regime: with a PID feedback of Ms 1.73 / 3.87, some set-point path meets the envelope's small-step
targets and the paper step at 5 × its limit. This script makes one such path a controller and
checks it where the LP cannot look: every step of the envelope, saturating ones included.

The path is designed by ``servotune.design.prefilter_bound.prefilter_lp`` with
``path_length_s`` (its taps non-zero for that long, its step response constant after), judged over
the envelope check's whole 4 s window, the command within ±10 V on the paper step. The
controller (``FirPathPid`` below, on the step contract) is the PID feedback on the measurement,
the integral on r − y with back-calculation at Kt, plus the path's FIR on the set-point. It is
checked by ``servotune.design.envelope.check_envelope`` on the nominal model (nominal targets)
and on the 8 corners (robust targets), and on the paper step of the 27-grid. What it shows is
where the envelope still binds for such a path (the saturating steps near the top), not a design.

    python3 bench/envelope_path.py [--level 5] [--path-s 1.0] [--kt 5,20]
"""

from __future__ import annotations

import argparse
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from servotune.design.envelope import (
    EnvelopeTargets,
    box_corners,
    build_envelope,
    check_envelope,
    held_input_limit_s,
    simulate_steps,
)
from servotune.design.prefilter_bound import grid_and_corners, prefilter_lp, requirements_for
from servotune.sysid.identify import identify
from servotune.sysid.records import read_step_record

DATA = Path(__file__).resolve().parents[1] / "data" / "ce110_step.csv"
TS = 0.01
GAINS = (8.26, 16.7, 0.0822)  # the feedback of bench/envelope_bound.py's table (Ms 1.73 / 3.87)


@dataclass(frozen=True)
class FirPathPid:
    """u = I − Kp·y − Kd·Δy/Ts + Σ h_j·r[k−j], I += Ki·Ts·(r − y) + Kt·Ts·(u − raw) (elementwise)."""

    kp: float
    ki_per_s: float
    kd_s: float
    tracking_gain_per_s: float
    taps: tuple[float, ...]
    sample_time_s: float = TS
    u_min_v: float = -10.0
    u_max_v: float = 10.0

    def initial_state(self, r=0.0, y=0.0, u=0.0):
        r_a = np.broadcast_to(np.asarray(r, dtype=float), np.shape(y))
        y_a = np.asarray(y, dtype=float)
        # Bumpless: the first sample outputs u with the path's history at r.
        integral = u + self.kp * y_a - float(np.sum(self.taps)) * r_a - self.ki_per_s * TS * (r_a - y_a)
        return integral, y_a, np.repeat(r_a[None, ...], len(self.taps), axis=0), 0.0 * y_a

    def step(self, state, r, y):
        integral, y_prev, history, correction = state
        r_a = np.broadcast_to(np.asarray(r, dtype=float), np.shape(y))
        history = np.concatenate([r_a[None, ...], history[:-1]], axis=0)
        integral = integral + self.ki_per_s * TS * (r_a - y) + correction
        raw = integral - self.kp * y - self.kd_s * (y - y_prev) / TS + np.tensordot(np.asarray(self.taps), history, 1)
        u = np.clip(raw, self.u_min_v, self.u_max_v)
        return u, (integral, np.asarray(y, dtype=float), history, self.tracking_gain_per_s * TS * (u - raw))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--level", type=float, default=5.0, help="R of the paper step on the 27-grid (default 5)")
    ap.add_argument("--path-s", type=float, default=1.0, help="how long the path's taps may be non-zero [s]")
    ap.add_argument("--kt", default="5,20", help="back-calculation gains Kt [1/s] to check")
    args = ap.parse_args(argv)
    rec = read_step_record(str(DATA))
    nominal = identify(rec.t_s, rec.u_v, rec.y_v).model
    models, nominal_index, corner_idx = grid_and_corners(nominal)
    corners = box_corners(nominal)
    reqs = requirements_for(models, nominal_index, corner_idx, args.level, TS)
    t0 = time.perf_counter()
    lp = prefilter_lp(GAINS, models, reqs, horizon_s=4.0, sample_time_s=TS, thin_after_s=10.0, command_limit_v=10.0,
                      path_length_s=args.path_s)
    print(f"feedback Kp {GAINS[0]:g}, Ki {GAINS[1]:g} 1/s, Kd {GAINS[2]:g} s; a path of {args.path_s:g} s judged over "
          f"4 s: ε* {lp.violation:+.4f} at R = {args.level:g} ({time.perf_counter() - t0:.0f} s)", flush=True)
    if lp.taps is None:
        return 0
    taps = tuple(float(v) for v in lp.taps[: int(round(args.path_s / TS)) + 1])
    print(f"  the path's step response: {np.cumsum(taps)[0]:.2f} V/V at once, {np.cumsum(taps)[-1]:.2f} V/V held\n")
    env = build_envelope(None, [nominal, *corners], 10.0)
    for kt in (float(v) for v in args.kt.split(",")):
        ctrl = FirPathPid(*GAINS, kt, taps)
        nom_check = check_envelope(ctrl, nominal, env).worst()
        corner_check = check_envelope(ctrl, corners, env, targets=EnvelopeTargets.robust()).worst()
        ratios = []
        for m in models:
            s = simulate_steps(ctrl, m, [(0.0, 200.0)])[0]
            limit = held_input_limit_s(m, 0.0, 200.0, TS, -10.0, 10.0)
            ratios.append(math.inf if s.settling_time_s is None or not limit else s.settling_time_s / limit)
        print(f"Kt {kt:g}: 27-grid paper step worst ratio {max(ratios):.2f}; envelope nominal model "
              f"{nom_check['steps'] - nom_check['misses']} of {nom_check['steps']} steps met (overshoot "
              f"{nom_check['overshoot_percent']:.2f} %, settling/allowed {nom_check['settle_over_allowed']:.2f}); "
              f"8 corners {corner_check['steps'] - corner_check['misses']} of {corner_check['steps']} (overshoot "
              f"{corner_check['overshoot_percent']:.2f} %, settling/allowed {corner_check['settle_over_allowed']:.2f})",
              flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
