"""The follow check against the noise-band check alone: floating tacho inputs and fault-free runs.

Run from the repository root::

    python3 bench/follow_check.py           # 100 floating cases, 100 fault-free runs
    python3 bench/follow_check.py --quick   # 20 and 20

Both checks run on the same seeded cases in the same run: ``model`` is the run with the plant's
design model (``servotune.runtime.loop.run(..., model=PAPER_MODEL)``: the follow check of
``servotune.runtime.follow`` first, the noise band second), ``band`` the run without it (the
noise-band checks alone, as before issue 21). The controller is Kuhn's PID on the PIDNN; the plants
are drawn over the robust box (K ±20 %, T ±20 %, L ±30 % around the paper's).

- *floating*: the tacho comes off 1.5–4 s into a run at a set-point of 100–800 RPM and the
  input floats: an offset of ±0–100 mV, 0–10 mV of noise, a drift of ±0.05–0.2 V/s (in 3 of 4
  cases), 0–50 mV of 50 or 60 Hz hum. Printed: how many runs each check stops, how many it
  names as a wiring polarity fault, and the time from the first command at the clamp after the
  wire came off to the stop (a stop before the clamp counts as 0 s).
- *fault-free*: random set-points of 50–800 RPM held 1.5–4 s, two load steps of up to ±0.6 V,
  0–3 RPM of noise, 12 s. Printed: runs that ended other than "completed".
"""

from __future__ import annotations

import argparse
import math

import numpy as np

from servotune.kernel.model import PAPER_MODEL, FopdtModel
from servotune.kernel.pidnn import PidnnController
from servotune.runtime import LoopSettings, SimBackend, run

TS = 0.01
KUHN = (1.0571, 3.3719, 0.083853)  # Kuhn's PID "normal" for the paper's plant (PAPER.md)


class FloatingTacho:
    """The simulated plant whose tacho input floats from ``off_s`` on."""

    name = "sim"

    def __init__(self, plant: SimBackend, off_s: float, floating: dict, seed: int) -> None:
        self.plant, self.off_k, self.f = plant, int(round(off_s / TS)), floating
        self.rng = np.random.default_rng(seed)
        self.phase = float(self.rng.uniform(0.0, 2.0 * math.pi))
        self.k = 0

    def open(self) -> None:
        self.plant.open()

    def read_y(self) -> float:
        y = self.plant.read_y()
        if self.k >= self.off_k:
            f, since = self.f, (self.k - self.off_k) * TS
            y = (f["offset_v"] + f["drift_v_per_s"] * since + f["noise_v"] * float(self.rng.standard_normal())
                 + f["hum_v"] * math.sin(2.0 * math.pi * f["hum_hz"] * self.k * TS + self.phase))
        return y

    def write_u(self, u: float) -> None:
        self.k += 1
        self.plant.write_u(u)

    def close(self) -> None:
        self.plant.close()


def box_plant(rng) -> FopdtModel:
    return FopdtModel(PAPER_MODEL.gain * rng.uniform(0.8, 1.2), PAPER_MODEL.time_constant_s * rng.uniform(0.8, 1.2),
                      PAPER_MODEL.dead_time_s * rng.uniform(0.7, 1.3))


def floating_case(seed: int, model):
    rng = np.random.default_rng(seed)
    plant = SimBackend(box_plant(rng), TS, noise_rpm=float(rng.uniform(0.0, 2.0)), seed=seed)
    off_s = float(rng.uniform(1.5, 4.0))
    drift = float(rng.choice([-1.0, 1.0]) * rng.uniform(0.05, 0.2)) if rng.random() < 0.75 else 0.0
    floating = {"offset_v": float(rng.choice([-1.0, 1.0]) * rng.uniform(0.0, 0.1)),
                "noise_v": float(rng.uniform(0.0, 0.01)), "drift_v_per_s": drift,
                "hum_v": float(rng.uniform(0.0, 0.05)), "hum_hz": float(rng.choice([50.0, 60.0]))}
    setpoint_v = float(rng.uniform(100.0, 800.0)) / 200.0
    result = run(PidnnController.from_pid(*KUHN), FloatingTacho(plant, off_s, floating, seed),
                 np.full(1000, setpoint_v), LoopSettings(TS), model=model)
    rows = result.control_rows()
    t, u = result.t_s[rows], result.u_v[rows]
    clamp = t[(t >= off_s) & (np.abs(u) >= 10.0 - 1e-9)]
    stopped = result.ended != "completed"
    delay = None if not stopped else max(0.0, t[-1] - clamp[0]) if clamp.size else 0.0
    return stopped, "polarity" in result.reason, delay


def fault_free(seed: int, model) -> str:
    rng = np.random.default_rng(seed)
    n = 1200
    reference = np.zeros(n)
    k = 0
    while k < n:
        hold = int(rng.uniform(1.5, 4.0) / TS)
        reference[k:k + hold] = rng.uniform(50.0, 800.0) / 200.0
        k += hold
    load = np.zeros(n)
    for _ in range(2):
        load[int(rng.integers(100, n)):] += rng.uniform(-0.6, 0.6)
    backend = SimBackend(box_plant(rng), TS, load_v=load, noise_rpm=float(rng.uniform(0.0, 3.0)), seed=seed)
    return run(PidnnController.from_pid(*KUHN), backend, reference, LoopSettings(TS), model=model).ended


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args()
    n = 20 if args.quick else 100
    print(f"floating tacho, {n} seeded cases (seeds 100..{100 + n - 1})")
    print(f"{'check':8s} {'stopped':>8s} {'polarity':>9s} {'stop after clamp: median':>25s} {'max [s]':>8s}")
    for label, model in (("model", PAPER_MODEL), ("band", None)):
        cases = [floating_case(seed, model) for seed in range(100, 100 + n)]
        delays = [d for s, _, d in cases if s]
        med = f"{np.median(delays):.3f}" if delays else "-"
        top = f"{max(delays):.3f}" if delays else "-"
        print(f"{label:8s} {sum(s for s, _, _ in cases):5d}/{n:<3d} {sum(p for _, p, _ in cases):9d} {med:>25s} "
              f"{top:>8s}")
    print(f"\nfault-free runs, {n} seeded (seeds 1000..{1000 + n - 1})")
    for label, model in (("model", PAPER_MODEL), ("band", None)):
        endings = [fault_free(seed, model) for seed in range(1000, 1000 + n)]
        bad = {e: endings.count(e) for e in set(endings) if e != "completed"}
        print(f"{label:8s} completed {endings.count('completed')}/{n}; other endings: {bad or 'none'}")


if __name__ == "__main__":
    main()
