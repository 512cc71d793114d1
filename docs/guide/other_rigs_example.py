"""Records for the worked example of docs/guide/other-rigs.md: a DC motor on a 0–24 V drive, speed in RPM.

The stated plant: speed = −161 RPM + 150 RPM/V · e^(−0.02 s·s)/(1 + 0.30 s·s) · u, 2 RPM of noise,
simulated in sub-steps of Ts/20 (independently of servotune's own samplers).

    python docs/guide/other_rigs_example.py step drive_step.csv
    python docs/guide/other_rigs_example.py run CTRL.json drive_run.csv [--gain-factor F] [--input-offset V]

``step`` writes an open-loop step 12 → 16 V (German column names, RPM in the name, as the lab's
files have); ``run`` runs the controller file's controller on the plant (optionally with its gain
scaled or an offset at its input), settled at 2000 RPM, then 2500 and back to 2000 RPM.
"""

from __future__ import annotations

import argparse

import numpy as np

TS_S = 0.01
GAIN, LAG_S, DELAY_S, OFFSET_RPM, NOISE_RPM = 150.0, 0.30, 0.02, -161.0, 2.0
SUB = 20


class Motor:
    def __init__(self, gain: float, input_offset_v: float, u0_v: float):
        self.gain, self.c = gain, input_offset_v
        self.h = TS_S / SUB
        self.buf = [u0_v + self.c] * int(round(DELAY_S / self.h))
        self.x = gain * (u0_v + self.c)
        self.a = np.exp(-self.h / LAG_S)

    def speed_rpm(self) -> float:
        return OFFSET_RPM + self.x

    def advance(self, u_v: float) -> None:
        for _ in range(SUB):
            self.buf.append(u_v + self.c)
            self.x = self.a * self.x + (1 - self.a) * self.gain * self.buf.pop(0)


def step(path: str) -> None:
    rng = np.random.default_rng(1)
    u = np.r_[np.full(300, 12.0), np.full(300, 16.0)]
    motor = Motor(GAIN, 0.0, u[0])
    rows = []
    for k, uk in enumerate(u):
        rows.append(f"{k * TS_S:.2f},{uk:.3f},{motor.speed_rpm() + NOISE_RPM * rng.standard_normal():.2f}")
        motor.advance(uk)
    with open(path, "w", encoding="utf-8") as fh:
        fh.write("Zeit,Spannung,Geschwindigkeit_rpm\n" + "\n".join(rows) + "\n")


def run(controller_path: str, path: str, gain_factor: float, input_offset_v: float) -> None:
    from servotune.kernel.controller_file import load_controller_file

    controller, _ = load_controller_file(controller_path)
    rng = np.random.default_rng(2)
    r = np.r_[np.full(300, 2000.0), np.full(300, 2500.0), np.full(300, 2000.0)]
    gain = GAIN * gain_factor
    u0 = (r[0] - OFFSET_RPM) / gain - input_offset_v  # the command that holds 2000 RPM
    motor = Motor(gain, input_offset_v, u0)
    state = controller.initial_state(r[0], motor.speed_rpm(), u0)
    rows = []
    for k, rk in enumerate(r):
        y = motor.speed_rpm() + NOISE_RPM * rng.standard_normal()
        u, state = controller.step(state, rk, y)
        u = float(np.clip(u, controller.u_min_v, controller.u_max_v))
        rows.append(f"{k * TS_S:.2f},{rk:.1f},{u:.5f},{y:.3f}")
        motor.advance(u)
    with open(path, "w", encoding="utf-8") as fh:
        fh.write("t,Sollwert_rpm,Motorspannung,Drehzahl_rpm\n" + "\n".join(rows) + "\n")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="what", required=True)
    s = sub.add_parser("step")
    s.add_argument("out")
    r = sub.add_parser("run")
    r.add_argument("controller")
    r.add_argument("out")
    r.add_argument("--gain-factor", type=float, default=1.0)
    r.add_argument("--input-offset", type=float, default=0.0)
    args = p.parse_args()
    if args.what == "step":
        step(args.out)
    else:
        run(args.controller, args.out, args.gain_factor, args.input_offset)


if __name__ == "__main__":
    main()
