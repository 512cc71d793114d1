"""Benchmark: identification of seeded random physical CE110 motors (``servotune.kernel.motor``).

    python3 bench/motor.py [--seeds N] [--autotune M]

Motors: ``random_motor(seed)`` for seeds 1..N (default 20): Coulomb friction U(0, 0.4) V, static
friction 1–1.3 times it, drive offset U(±50 mV), tacho filter U(0, 30 ms), ripple U(0, 2 %) at
8–16 pulses per revolution, K 0.946 and T 0.4425 s while moving; 0.5 RPM of white sensor noise.

For each motor, in the same run:

- **K from a step**: ``identify`` on a 0 → 1 V step from rest (the baseline: what a new user
  records first) and on a 1 → 2 V step between moving levels (the operating point); the error of
  K against the motor's moving gain. The ratio is baseline error / operating-point error.
- **Dead band and offset**: ``fit_static_curve`` on the default staircase
  (``servotune experiment staircase``): largest error over the seeds [mV], and how many of the
  95 % intervals hold the truth.
- **Noise σ**: the white-noise reading of the settled levels (their standard deviation, ripple
  included: the baseline) and ``record_ripple``'s σ with the ripple removed, against the true
  0.5 RPM. The ratio is baseline error / ripple-removed error.

With ``--autotune M`` the first M motors are also tuned by ``autotune`` (the sim backend with the
motor as its plant, set-point 200 RPM, 0.5 RPM noise), and the final controller is run on the
motor without noise: its true overshoot and steady-state error on each step of the profile
(200, 400, 200 RPM), against the autotune's predicted overshoot (its design's, on the centre of
its model box) and its measured one. The issue's targets: true overshoot <= 3 %, |predicted −
true| <= 1.5 points, steady-state error <= 1 % + 2 RPM.
"""

from __future__ import annotations

import argparse
import tempfile
import time

import numpy as np

from servotune.kernel.motor import MotorPlant, random_motor
from servotune.kernel.simulate import simulate_open_loop
from servotune.runtime.experiment import StaircaseExperiment
from servotune.sysid.identify import identify
from servotune.sysid.ripple import record_ripple
from servotune.sysid.static_curve import fit_static_curve

TS = 0.01
NOISE_RPM = 0.5


def step(plant: MotorPlant, lo: float, hi: float, seed: int):
    t = np.arange(600) * TS
    u = np.where(t >= 1.0, hi, lo)
    _, y = simulate_open_loop(plant, u, noise_rpm=NOISE_RPM, seed=seed)
    return t, u, y


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=20)
    parser.add_argument("--autotune", type=int, default=0, metavar="M", help="also autotune the first M motors")
    args = parser.parse_args()
    stairs = StaircaseExperiment()
    u_s = stairs.input_v()
    t_s = np.arange(u_s.size) * TS
    rows = []
    start = time.perf_counter()
    for seed in range(1, args.seeds + 1):
        motor = random_motor(seed)
        plant = MotorPlant(motor, TS)
        k_true = motor.moving_gain
        k_rest = identify(*step(plant, 0.0, 1.0, seed)).model.gain
        k_op = identify(*step(plant, 1.0, 2.0, seed)).model.gain
        _, y_s = simulate_open_loop(plant, u_s, noise_rpm=NOISE_RPM, seed=seed)
        curve = fit_static_curve(t_s, u_s, y_s)
        ripple = record_ripple(t_s, u_s, y_s)
        down, up = motor.dead_band_v()
        band, offset = 0.5 * (up - down), -0.5 * (up + down)
        covered = sum(curve.ci95[k][0] <= v <= curve.ci95[k][1] for k, v in (("dead_band_v", band),
                                                                               ("offset_v", offset)))
        rows.append(dict(seed=seed, k_rest=abs(k_rest / k_true - 1), k_op=abs(k_op / k_true - 1),
                         band_mv=1e3 * abs(curve.dead_band_v - band), offset_mv=1e3 * abs(curve.offset_v - offset),
                         covered=covered, raw_rpm=ripple.raw_std_v * 200, clean_rpm=ripple.noise_std_rpm,
                         pulses_ok=ripple.pulses_per_rev in (None, motor.ripple_pulses_per_rev),
                         pulses_named=ripple.pulses_per_rev is not None))
    took = time.perf_counter() - start
    n = len(rows)

    def worst(key: str) -> float:
        return max(r[key] for r in rows)

    print(f"{n} random motors, {took:.1f} s")
    print(f"K error, step 0->1 V from rest:        worst {100 * worst('k_rest'):6.2f} %  (baseline)")
    print(f"K error, step 1->2 V between moving:   worst {100 * worst('k_op'):6.2f} %  "
          f"ratio {worst('k_rest') / worst('k_op'):.0f}")
    print(f"dead band error (staircase fit):       worst {worst('band_mv'):6.2f} mV (target 20)")
    print(f"offset error (staircase fit):          worst {worst('offset_mv'):6.2f} mV (target 20)")
    print(f"95 % intervals holding the truth:      {sum(r['covered'] for r in rows)} of {2 * n}")
    raw_err = max(abs(r["raw_rpm"] - NOISE_RPM) for r in rows)
    clean_err = max(abs(r["clean_rpm"] - NOISE_RPM) for r in rows)
    print(f"noise sigma as white noise (ripple in): worst {max(r['raw_rpm'] for r in rows):.3f} RPM "
          f"(true {NOISE_RPM}; baseline)")
    print(f"noise sigma with the ripple removed:   worst error {clean_err:.3f} RPM  ratio {raw_err / clean_err:.0f}")
    print(f"pulses per revolution named:           {sum(r['pulses_named'] for r in rows)} of {n}, "
          f"{sum(not r['pulses_ok'] for r in rows)} wrong")
    for seed in range(1, args.autotune + 1):
        autotune_motor(seed)
    return 0


def autotune_motor(seed: int) -> None:
    """Autotune on random motor ``seed``; print its true, predicted and measured figures."""
    from servotune.autotune import AutotuneSettings, autotune
    from servotune.design.metrics import response_metrics
    from servotune.kernel.controller_file import controller_from_dict
    from servotune.kernel.motor import small_signal_fopdt
    from servotune.kernel.simulate import simulate_closed_loop
    from servotune.runtime.backends import SimBackend

    motor = random_motor(seed)
    settings = AutotuneSettings(setpoint_rpm=200.0)
    start = time.perf_counter()
    with tempfile.TemporaryDirectory() as out:
        result = autotune(lambda i: SimBackend(motor, TS, noise_rpm=NOISE_RPM, seed=100 * seed + i), settings, out)
    if result.final_index is None:
        print(f"motor {seed}: no final controller ({result.stopped})")
        return
    final = result.iterations[result.final_index - 1]
    controller = controller_from_dict(result.final_data)
    profile = settings.profile()
    truth = simulate_closed_loop(controller, motor, profile, u_min_v=-10.0, u_max_v=10.0)
    steps = [m for m in response_metrics(truth, profile, small_signal_fopdt(motor), -10.0, 10.0)
             if m.kind == "setpoint"]
    true_os = max(m.overshoot_percent or 0.0 for m in steps)
    ss = max(abs(m.steady_state_error_rpm or 0.0) - 0.01 * abs(m.to_rpm) for m in steps)
    predicted = final.design.predicted["centre_overshoot_percent"]
    print(f"motor {seed}: true overshoot {true_os:.2f} % (<= 3), predicted {predicted:.2f} % "
          f"(|diff| {abs(predicted - true_os):.2f} <= 1.5), measured {final.overshoot_percent:.2f} %, "
          f"max(|e| - 1 % of r) {ss:+.2f} RPM (<= 2); final K {final.fit_model.gain:.4f} vs "
          f"{motor.moving_gain:.4f}; {time.perf_counter() - start:.0f} s")


if __name__ == "__main__":
    raise SystemExit(main())
