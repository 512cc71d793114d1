"""Records from stated plants for the other-rig and validate tests, simulated independently of the
library's samplers: sub-steps of Ts/20 with the exact first-order update on each, a delay rounded
to a sub-step, a dead band and an offset on the input, white noise on the output.

``step_record`` is an open-loop step test; ``closed_loop_log`` runs a controller file's controller
on the plant, started settled at the first set-point (or from rest), as a rig would log it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

SUBSTEPS = 20


@dataclass(frozen=True)
class Plant:
    """offset + K·e^(−Ls)/((1 + T·s)(1 + T2·s)) driven by dz_b(u + input_offset); the sensor adds
    ``ripple_amp``·sin(2π·``ripple_hz``·t)."""

    gain: float
    lag_s: float
    dead_time_s: float
    offset: float = 0.0
    lag2_s: float = 0.0
    dead_band: float = 0.0
    input_offset: float = 0.0
    ripple_amp: float = 0.0
    ripple_hz: float = 0.0

    def ripple(self, t_s: np.ndarray) -> np.ndarray:
        return self.ripple_amp * np.sin(2 * np.pi * self.ripple_hz * np.asarray(t_s))

    def static(self, u: float) -> float:
        v = u + self.input_offset
        return float(np.sign(v) * max(abs(v) - self.dead_band, 0.0))

    def holding_input(self, y: float) -> float:
        """The command that holds y in steady state (outside the dead band)."""
        v = (y - self.offset) / self.gain
        v = v + np.sign(v) * self.dead_band if v != 0 else 0.0
        return float(v - self.input_offset)


class _Sim:
    def __init__(self, plant: Plant, ts: float, u0: float):
        self.p, self.h = plant, ts / SUBSTEPS
        self.delay = int(round(plant.dead_time_s / self.h))
        v0 = plant.static(u0)
        self.buf = [v0] * (self.delay + 1)
        self.x1 = self.x2 = plant.gain * v0
        self.a1 = np.exp(-self.h / plant.lag_s)
        self.a2 = np.exp(-self.h / plant.lag2_s) if plant.lag2_s > 0 else 0.0

    def output(self) -> float:
        return self.p.offset + (self.x2 if self.p.lag2_s > 0 else self.x1)

    def advance(self, u: float) -> None:
        v = self.p.static(u)
        for _ in range(SUBSTEPS):
            self.buf.append(v)
            vd = self.buf.pop(0)
            self.x1 = self.a1 * self.x1 + (1 - self.a1) * self.p.gain * vd
            if self.p.lag2_s > 0:
                self.x2 = self.a2 * self.x2 + (1 - self.a2) * self.x1


def step_record(plant: Plant, ts: float, u_levels: tuple, hold_s: float, noise: float = 0.0, seed: int = 0):
    """(t, u, y) of a step test: u held at each level for ``hold_s``, settled on the first."""
    rng = np.random.default_rng(seed)
    u = np.concatenate([np.full(int(round(hold_s / ts)), float(level)) for level in u_levels])
    sim = _Sim(plant, ts, float(u[0]))
    y = np.empty(u.size)
    for k, uk in enumerate(u):
        y[k] = sim.output()
        sim.advance(float(uk))
    t = np.arange(u.size) * ts
    return t, u, y + noise * rng.standard_normal(u.size) + plant.ripple(t)


def closed_loop_log(controller, plant: Plant, ts: float, setpoints: tuple, hold_s: float, noise: float = 0.0,
                    seed: int = 0, from_rest: bool = False):
    """(t, r, u, y) of the controller on the plant over the set-point levels, each held ``hold_s``.

    Settled at the first level before the log starts (the controller bumpless there), unless
    ``from_rest``: then plant and command start at 0 and the first level is a step.
    """
    rng = np.random.default_rng(seed)
    r = np.concatenate([np.full(int(round(hold_s / ts)), float(level)) for level in setpoints])
    if from_rest:
        u0, y0 = 0.0, plant.offset if plant.dead_band == 0 and plant.input_offset == 0 else 0.0
        sim = _Sim(plant, ts, 0.0)
        state = controller.initial_state(y0, sim.output(), 0.0)
    else:
        u0 = plant.holding_input(float(r[0]))
        sim = _Sim(plant, ts, u0)
        state = controller.initial_state(float(r[0]), sim.output(), u0)
    n = r.size
    y, u = np.empty(n), np.empty(n)
    noise_seq = noise * rng.standard_normal(n) + plant.ripple(np.arange(n) * ts)
    for k in range(n):
        y[k] = sim.output() + noise_seq[k]
        uk, state = controller.step(state, float(r[k]), float(y[k]))
        uk = float(np.clip(uk, controller.u_min_v, controller.u_max_v))
        u[k] = uk
        sim.advance(uk)
    return np.arange(n) * ts, r, u, y
