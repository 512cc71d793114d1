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

With ``--autotune M`` motors ``--first`` .. ``--first`` + M − 1 are also tuned by ``autotune`` as
``servotune autotune --backend sim`` does (the motor as the sim backend's plant, envelope designs,
set-point ``--setpoint``, 0.5 RPM noise), and judged on the truth (the noise- and ripple-free
tacho). The final controller is loaded as ``servotune run`` loads its file, with its
compensation (the ripple canceller, ``servotune.runtime.ripple_canceller``, when the autotune
named the ripple's pulses per revolution); it is re-simulated over the profile and over every
step of its design's envelope, each from the steady state before it reached from rest
(``servotune.autotune.held_steps``: 6 s at the step's start, then 4 s at its end; a start settled
at the first speed with a fresh canceller would be no steady state of a plant with ripple).
Against that: the autotune's predicted overshoot (the profile: the structure model's when a
second lag was found, else the box centre's; the envelope: on the identified plant with the
identified ripple when it named one, else the structure model's or the centre's); the run the
autotune judged, on the true output the backend kept, against its measured overshoot; the worst
steady-state error excess over 1 % of the set-point. The same envelope is also run with the
design alone, without the canceller (the baseline), with the frequency to which the 100 Hz
sampling folds the ripple at the worst step's end speed and the true speed's oscillation there
(half its peak-to-peak, before or after the step). The issue's targets: true overshoot <= 3 %,
|predicted − true| <= 1.5 points, steady-state error <= 1 % + 2 RPM. ``--save DIR`` writes each
final controller file.
"""

from __future__ import annotations

import argparse
import math
import tempfile
import time
from pathlib import Path

import numpy as np

from servotune.autotune import AutotuneSettings, autotune, held_steps
from servotune.design.envelope import Envelope, default_envelope, envelope_steps
from servotune.design.metrics import response_metrics, segment_metrics
from servotune.kernel.controller_file import controller_from_dict, write_controller_file
from servotune.kernel.motor import MotorPlant, random_motor, small_signal_fopdt
from servotune.kernel.simulate import simulate_closed_loop, simulate_open_loop
from servotune.runtime.backends import SimBackend
from servotune.runtime.compensation import compensated_from_file
from servotune.runtime.experiment import StaircaseExperiment
from servotune.runtime.ripple_canceller import at_fold
from servotune.sysid.identify import identify
from servotune.sysid.ripple import apparent_frequency_hz, record_ripple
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
    parser.add_argument("--setpoint", type=float, default=200.0, metavar="RPM", help="the autotune's set-point")
    parser.add_argument("--first", type=int, default=1, metavar="SEED", help="the first motor --autotune tunes")
    parser.add_argument("--save", metavar="DIR", help="write each final controller file to DIR/motorN.json")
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
    if args.autotune:
        print(f"\nautotune on motors {args.first}..{args.first + args.autotune - 1} (sim backend, {NOISE_RPM} RPM "
              f"noise, set-point "
              f"{args.setpoint:g} RPM, envelope designs as 'servotune autotune'); targets: true overshoot <= 3 % on "
              "the profile and on every envelope step, |predicted - true| <= 1.5 points, sse <= 1 % + 2 RPM")
    rows = []
    for seed in range(args.first, args.first + args.autotune):
        rows.append(autotune_motor(seed, args.setpoint, args.save))
        print_autotune(rows[-1])
    if rows:
        print(f"controllers written: {sum(r['written'] for r in rows)} of {len(rows)}; every target met: "
              f"{sum(r.get('ok', False) for r in rows)} of {len(rows)}")
    return 0


class TruthBackend(SimBackend):
    """The sim backend that also keeps the true output (noise- and ripple-free tacho) at every read."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.true_v: list[float] = []

    def read_y(self) -> float:
        self.true_v.append(self.true_y())
        return super().read_y()


def folded_ripple_rpm(motor, speed_rpm: float) -> float:
    """The ripple's amplitude in the tacho's output at ``speed_rpm`` [RPM]: a·|H(p·ω)|·n."""
    w = abs(speed_rpm) * 2.0 * math.pi / 60.0
    return motor.ripple_fraction * abs(speed_rpm) / math.hypot(1.0, motor.ripple_pulses_per_rev * w
                                                                 * motor.tacho_filter_s)


def true_envelope(controller, data: dict, motor) -> dict:
    """The controller on the motor over every step of its design's envelope, each from the steady
    state before it reached from rest (``servotune.autotune.held_steps``): the worst true
    overshoot and its step, the worst steady-state error excess."""
    env = Envelope.from_dict(data["envelope"]) if "envelope" in data else default_envelope(
        [small_signal_fopdt(motor)], -controller.u_min_v)
    rows = held_steps(controller, motor, [(s.from_rpm, s.to_rpm) for s in envelope_steps(env)])
    worst = max(rows, key=lambda r: r["os"])
    large = [r for r in rows if abs(r["to"] - r["from"]) >= 50.0]
    # Steps to or from a speed where the ripple folds to 0 Hz (at_fold): no canceller can tell the
    # ripple's phase there, and the true speed may move by the folded ripple's amplitude A (the
    # truth's: a·|H(p·ω)|·n). Such a step is judged against 3 % + A/|step|; the others against 3 %.
    p = motor.ripple_pulses_per_rev
    fold = [r for r in rows if motor.ripple_fraction and (at_fold(r["from"], p, TS) or at_fold(r["to"], p, TS))]
    off = [r for r in rows if r not in fold]
    worst_off = max(off, key=lambda r: r["os"])
    fold_excess = max((r["os"] - 3.0 - 100.0 * max(folded_ripple_rpm(motor, n) for n in (r["from"], r["to"])
                                                    if at_fold(n, p, TS)) / abs(r["to"] - r["from"])
                       for r in fold), default=-math.inf)
    return {"os": worst["os"], "step": (worst["from"], worst["to"]), "steps": len(rows),
            "os_off": worst_off["os"], "step_off": (worst_off["from"], worst_off["to"]), "fold_steps": len(fold),
            "fold_excess": fold_excess,
            "os_50": max(r["os"] for r in large),
            # Where the ripple (p per revolution) folds to a low frequency, the loop follows it.
            "alias_hz": (apparent_frequency_hz(worst["to"], motor.ripple_pulses_per_rev, TS)
                         if motor.ripple_fraction else None),
            "osc": max(worst["osc_before"], worst["osc_after"]),
            "sse": max(r["sse"] - 0.01 * abs(r["to"]) for r in rows)}


def autotune_motor(seed: int, setpoint_rpm: float = 200.0, save: str | None = None) -> dict:
    """Autotune random motor ``seed`` as ``servotune autotune`` does (envelope designs); judge it on the truth."""
    motor = random_motor(seed)
    settings = AutotuneSettings(setpoint_rpm=setpoint_rpm, envelope=True)
    backends: dict[int, TruthBackend] = {}

    def factory(i: int) -> TruthBackend:
        backends[i] = TruthBackend(motor, TS, noise_rpm=NOISE_RPM, seed=100 * seed + i)
        return backends[i]

    start = time.perf_counter()
    with tempfile.TemporaryDirectory() as out:
        result = autotune(factory, settings, out)
    row = {"seed": seed, "written": result.final_index is not None, "stopped": result.stopped,
           "took_s": time.perf_counter() - start, "runs": len(result.iterations)}
    if result.final_index is None:
        return row
    final = result.iterations[result.final_index - 1]
    if save:
        Path(save).mkdir(parents=True, exist_ok=True)
        write_controller_file(Path(save) / f"motor{seed}.json", result.final_data)
    # As `servotune run` loads the file: with its compensation (the ripple canceller, if any).
    controller = compensated_from_file(controller_from_dict(result.final_data), result.final_data)
    cancelled = "ripple" in (result.final_data.get("compensation") or {})
    predicted = final.design.predicted
    # The run the autotune judged, on the true output it had (the backend kept it).
    t, r, _, u = final.signals
    y_true = np.asarray(backends[1 + final.index].true_v[:t.size])
    profile = settings.profile()
    run_steps = [m for m in segment_metrics(t, r, y_true, u, profile, small_signal_fopdt(motor))
                 if m.kind == "setpoint"]
    # The profile re-simulated noise-free (what the prediction is a prediction of).
    sim = simulate_closed_loop(controller, motor, profile, u_min_v=-10.0, u_max_v=10.0)
    sim_steps = [m for m in response_metrics(sim, profile, small_signal_fopdt(motor), -10.0, 10.0)
                 if m.kind == "setpoint"]
    env = true_envelope(controller, result.final_data, motor)
    # The same design without the canceller: what the folded ripple does to it (the baseline).
    plain = true_envelope(controller.inner, result.final_data, motor) if cancelled else env
    # The autotune's envelope prediction: on the identified plant with its ripple when it named one,
    # else on the structure model, else on the box's centre.
    env_predicted = predicted.get("ripple_envelope", predicted.get("structure_envelope", predicted.get(
        "envelope", {}))).get("overshoot_percent")
    # ... of the steps off the 0 Hz fold, which the prediction and the truth can be compared on
    # (at the fold the outcome turns on the ripple's phase, which nothing identifies).
    env_predicted_off = predicted.get("ripple_envelope", {}).get("overshoot_percent_off_fold", env_predicted)
    row.update(final=final.index, true_os=max(m.overshoot_percent or 0.0 for m in sim_steps),
               predicted_os=predicted["predicted_overshoot_percent"],
               run_true_os=max(m.overshoot_percent or 0.0 for m in run_steps), measured_os=final.overshoot_percent,
               env_os=env["os"], env_step=env["step"], env_steps=env["steps"], env_predicted=env_predicted,
               env_os_50=env["os_50"], alias_hz=env["alias_hz"], osc=env["osc"], cancelled=cancelled,
               env_os_off=env["os_off"], env_step_off=env["step_off"], fold_steps=env["fold_steps"],
               fold_excess=env["fold_excess"], env_predicted_off=env_predicted_off,
               plain_os=plain["os"], plain_step=plain["step"], plain_osc=plain["osc"], plain_alias_hz=plain["alias_hz"],
               sse=max(env["sse"], max(abs(m.steady_state_error_rpm or 0.0) - 0.01 * abs(m.to_rpm) for m in sim_steps)),
               structure=result.step_identification.get("structure") is not None, k=final.fit_model.gain,
               k_true=motor.moving_gain)
    row["ok"] = bool(row["env_os_off"] <= 3.0 and row["fold_excess"] <= 0.0 and row["true_os"] <= 3.0
                     and abs(row["predicted_os"] - row["true_os"]) <= 1.5 and env_predicted_off is not None
                     and abs(env_predicted_off - row["env_os_off"]) <= 1.5 and row["sse"] <= 2.0)
    return row


def print_autotune(row: dict) -> None:
    """One line per motor: controller written, true vs predicted overshoot, worst envelope step, sse."""
    if not row["written"]:
        print(f"motor {row['seed']:2d}: controller written n ({row['stopped']}); {row['took_s']:.0f} s", flush=True)
        return
    a, b = row["env_step"]
    pa, pb = row["plain_step"]

    def hz(x: float | None) -> str:
        return "-" if x is None else format(x, ".1f")

    print(f"motor {row['seed']:2d}: controller written y (run {row['final']} of {row['runs']}); ripple cancelled "
          f"{'y' if row['cancelled'] else 'n'}; profile true "
          f"{row['true_os']:.2f} % predicted {row['predicted_os']:.2f} % | envelope ({row['env_steps']} steps) true "
          f"{row['env_os']:.2f} % predicted {row['env_predicted']:.2f} %, worst step {a:g} -> {b:g} RPM (ripple "
          f"folded to {hz(row['alias_hz'])} Hz there, true speed oscillating +-{row['osc']:.2f} RPM; worst of the "
          f"steps >= 50 RPM {row['env_os_50']:.2f} %) | off the 0 Hz fold: true {row['env_os_off']:.2f} % predicted "
          f"{row['env_predicted_off']:.2f} % ({row['env_step_off'][0]:g} -> {row['env_step_off'][1]:g}); "
          f"{row['fold_steps']} steps at the fold, worst excess over 3 % + ripple/step "
          f"{'-' if not row['fold_steps'] else format(row['fold_excess'], '+.2f')} points | "
          f"without the canceller: {row['plain_os']:.2f} %, "
          f"{pa:g} -> {pb:g} RPM ({hz(row['plain_alias_hz'])} Hz, +-{row['plain_osc']:.2f} RPM) | "
          f"the judged run: true {row['run_true_os']:.2f} % measured {row['measured_os']:.2f} % | sse excess "
          f"{row['sse']:+.2f} RPM | P2D {'y' if row['structure'] else 'n'} | K {row['k']:.4f} ({row['k_true']:.4f}) | "
          f"{'pass' if row['ok'] else 'FAIL'} | {row['took_s']:.0f} s", flush=True)


if __name__ == "__main__":
    raise SystemExit(main())
