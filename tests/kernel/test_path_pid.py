"""The path PID's step law: bumpless start, its governor, scalar and array runs, files, scaling."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from servotune.kernel.controller_file import controller_from_dict, controller_to_dict
from servotune.kernel.errors import InputError
from servotune.kernel.model import FopdtModel
from servotune.kernel.path_pid import PathPidController
from servotune.kernel.plant import discretise
from servotune.kernel.rig import controller_scaled

TS = 0.01
MODEL = FopdtModel(0.946, 0.4425, 0.0325)


def _linear_command_response(ctrl: PathPidController, model: FopdtModel, n: int) -> np.ndarray:
    """The command per volt of set-point step of the loop with no governor and no actuator limit,
    by hand (the discretised FOPDT, the law of the module docstring): the governor's prediction."""
    free = dataclasses.replace(ctrl, governor_response_v=(), u_min_v=-1e9, u_max_v=1e9)
    return _run(free, model, np.concatenate([[0.0], np.ones(n)]))[1][1:]  # the step after a sample at rest


def _run(ctrl, model: FopdtModel, r: np.ndarray, y0: float = 0.0, u0: float = 0.0):
    """Closed loop on the exact sampled FOPDT from the steady state at (y0, u0); (y, u, governed)."""
    p = discretise(model, TS)
    x, inputs = y0, [u0] * (p.delay_samples + 2)  # u[k], u[k−1], …, u[k−d−1]
    state = ctrl.initial_state(float(r[0]), y0, u0)
    ys, us, gs = [], [], []
    for rk in r:
        u, state = ctrl.step(state, float(rk), x)
        ys.append(x), us.append(u), gs.append(state.governed_v)
        inputs = [u] + inputs[:-1]
        x = p.a * x + p.b_new * inputs[p.delay_samples] + p.b_old * inputs[p.delay_samples + 1]
    return np.array(ys), np.array(us), np.array(gs)


def _controller(rng: np.random.Generator, with_governor: bool = True, limit_v: float = 10.0) -> PathPidController:
    kp, ki, kd = rng.uniform(2.0, 6.0), rng.uniform(5.0, 20.0), rng.uniform(0.0, 0.05)
    taps = rng.normal(0.0, 0.5, 30)
    taps[0] += rng.uniform(1.0, 4.0)
    ctrl = PathPidController(kp, ki, kd, rng.uniform(1.0, 10.0), tuple(taps), (), limit_v, TS)
    if with_governor:
        ctrl = dataclasses.replace(ctrl, governor_response_v=tuple(_linear_command_response(ctrl, MODEL, 400)))
    return ctrl


@pytest.mark.parametrize("seed", range(3))
def test_the_first_step_outputs_the_start_command(seed):
    rng = np.random.default_rng(seed)
    ctrl = _controller(rng)
    r, y, u = rng.uniform(0, 5), rng.uniform(0, 5), rng.uniform(-5, 5)
    assert ctrl.step(ctrl.initial_state(r, y, u), r, y)[0] == pytest.approx(u, abs=1e-9)
    rs, ys, us = (rng.uniform(-5, 5, 4) for _ in range(3))
    out = ctrl.step(ctrl.initial_state(rs, ys, us), rs, ys)[0]
    np.testing.assert_allclose(out, us, atol=1e-9)


@pytest.mark.parametrize("seed", range(3))
def test_array_runs_are_the_scalar_runs(seed):
    rng = np.random.default_rng(10 + seed)
    ctrl = _controller(rng)
    r = np.repeat(rng.uniform(-3, 3, 6), 20)
    ys = rng.normal(0.0, 1.0, (r.size, 3))
    states = [ctrl.initial_state(0.0, 0.0, 0.0) for _ in range(3)]
    vec = ctrl.initial_state(0.0, np.zeros(3), 0.0)
    for k in range(r.size):
        u_vec, vec = ctrl.step(vec, r[k], ys[k])
        for j in range(3):
            u_j, states[j] = ctrl.step(states[j], r[k], float(ys[k, j]))
            assert type(u_j) is float
            assert u_vec[j] == pytest.approx(u_j, abs=1e-12)


@pytest.mark.parametrize("seed", range(4))
def test_the_governor_keeps_the_nominal_loop_inside_its_limit_and_reaches_the_setpoint(seed):
    """Steps of random sizes, from rest and in motion, on the model the governor predicts with: the
    command stays within its limit (so the loop stays linear), the governed set-point moves only
    towards r and never past it, and the output settles at r."""
    rng = np.random.default_rng(20 + seed)
    ctrl = _controller(rng, limit_v=rng.uniform(6.0, 10.0))
    levels = [0.0, *rng.uniform(-7.0, 7.0, 3)]
    r = np.repeat(levels, 500)
    y, u, g = _run(ctrl, MODEL, r)
    # (to 1 µV: beyond its 4 s the prediction holds the response's last value, where a slow
    # integral still creeps by less than that)
    assert np.max(np.abs(u)) <= ctrl.governor_limit_v + 1e-6
    for k in range(1, r.size):
        lo, hi = sorted((g[k - 1], r[k]))
        assert lo - 1e-12 <= g[k] <= hi + 1e-12
    for i, level in enumerate(levels):
        assert y[(i + 1) * 500 - 1] == pytest.approx(level, abs=0.01 * abs(level) + 0.01)
    # and the steps were large enough to need it: the ungoverned path would have left the range
    free = dataclasses.replace(ctrl, governor_response_v=(), u_min_v=-1e9, u_max_v=1e9)
    assert np.max(np.abs(_run(free, MODEL, r)[1])) > ctrl.governor_limit_v


def test_without_a_limit_reached_the_governor_changes_nothing():
    rng = np.random.default_rng(3)
    ctrl = _controller(rng)
    r = np.repeat([0.0, 0.05, -0.02], 300)  # small steps: far inside the range
    free = dataclasses.replace(ctrl, governor_response_v=())
    np.testing.assert_allclose(_run(ctrl, MODEL, r)[1], _run(free, MODEL, r)[1], atol=1e-12)


def test_the_file_round_trip_and_its_errors():
    ctrl = _controller(np.random.default_rng(5))
    data = json.loads(json.dumps(controller_to_dict(ctrl, "pid-path")))
    assert controller_from_dict(data) == ctrl
    for key, bad, message in (("path_taps", [], "path_taps"), ("path_taps", [1.0, "x"], "path_taps"),
                              ("governor_response_v", [float("nan")], "governor_response_v"),
                              ("governor_limit_v", -1.0, "governor_limit_v"),
                              ("tracking_gain_per_s", -2.0, "tracking_gain_per_s")):
        with pytest.raises(InputError, match=message):
            controller_from_dict({**data, key: bad}, "c.json")


def test_scaling_and_inversion_are_the_same_law():
    from servotune.design.reverse_acting import inverted

    rng = np.random.default_rng(6)
    ctrl = _controller(rng)
    r, y = np.repeat([0.0, 2.0, 5.0], 50), rng.normal(0.0, 0.3, 150)
    # The output measured in units 4 times smaller: r and y are 4 times larger, the command is the same.
    scaled = controller_scaled(ctrl, 0.25)
    inv = inverted(ctrl, -10.0, 10.0)
    s1, s2, s3 = ctrl.initial_state(), scaled.initial_state(), inv.initial_state()
    for k in range(r.size):
        u1, s1 = ctrl.step(s1, r[k], y[k])
        u2, s2 = scaled.step(s2, 4.0 * r[k], 4.0 * y[k])
        u3, s3 = inv.step(s3, r[k], y[k])
        assert u2 == pytest.approx(u1, abs=1e-9) and u3 == pytest.approx(-u1, abs=1e-9)
