"""What the learning tests share: a Kuhn-PID network, a seeded random plant, and the closed loop run
sample by sample on the step contract (so that the learning wrappers' states can be read)."""

import numpy as np

from servotune.design.kuhn import kuhn_pid
from servotune.kernel.model import FopdtModel
from servotune.kernel.pidnn import PidnnController
from servotune.kernel.plant import discretise, initial_state, step

TS = 0.01


def network(model: FopdtModel) -> PidnnController:
    """The Kuhn PID of ``model`` mapped onto the PIDNN."""
    g = kuhn_pid(model)
    return PidnnController.from_pid(g.kp, g.ki, g.kd)


def random_plant(seed: int) -> FopdtModel:
    """K 0.5–2, T 0.1–1 s, L 5–100 ms, uniform, seeded."""
    rng = np.random.default_rng(seed)
    return FopdtModel(float(rng.uniform(0.5, 2.0)), float(rng.uniform(0.1, 1.0)), float(rng.uniform(0.005, 0.1)))


def run_loop(controller, plant: FopdtModel, r: np.ndarray, noise_v: float = 0.0, seed: int = 0):
    """The closed loop on ``plant`` with white measurement noise [V]; returns (e = r − y, u, the
    controller's state after each step)."""
    p = discretise(plant, TS)
    ps = initial_state(p)
    cs = controller.initial_state()
    rng = np.random.default_rng(seed)
    e, u_out, states = np.empty(r.size), np.empty(r.size), []
    for k in range(r.size):
        e[k] = r[k] - ps.y
        u, cs = controller.step(cs, float(r[k]), ps.y + noise_v * rng.standard_normal())
        u_out[k] = u
        states.append(cs)
        ps = step(p, ps, u)
    return e, u_out, states
