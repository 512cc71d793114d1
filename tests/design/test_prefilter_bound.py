"""The LP bound of any set-point path (servotune.design.prefilter_bound) against the loop it models."""

from __future__ import annotations

import math

import numpy as np
import pytest

from servotune.design.prefilter_bound import (
    BAND,
    StepRequirement,
    feedback_responses,
    path_response,
    prefilter_lp,
)
from servotune.kernel.model import RPM_PER_VOLT, FopdtModel
from servotune.kernel.pid import PidController
from servotune.kernel.scenarios import Scenario
from servotune.kernel.simulate import simulate_closed_loop

TS = 0.01


def _plants(seed: int, n: int = 3) -> list[FopdtModel]:
    rng = np.random.default_rng(seed)
    return [FopdtModel(float(rng.uniform(0.6, 1.4)), float(rng.uniform(0.25, 0.7)), float(rng.uniform(0.01, 0.05)))
            for _ in range(n)]


def _path_taps(ctrl: PidController, n: int) -> np.ndarray:
    """The controller's set-point path beyond the integral, one tap per sample: its command with the
    measurement held at 0, less the integral-only law's, differenced (a step in, an impulse out)."""
    integral_only = PidController(ctrl.kp, ctrl.ki_per_s, ctrl.kd_s, TS, -1e9, 1e9, setpoint_weight_p=0.0,
                                  setpoint_weight_d=0.0, anti_windup="none")
    out = []
    for c in (ctrl, integral_only):
        state, us = c.initial_state(0.0, 0.0, 0.0), []
        for _ in range(n):
            u, state = c.step(state, 1.0, 0.0)
            us.append(float(u))
        out.append(np.array(us))
    return np.diff(out[0] - out[1], prepend=0.0)


@pytest.mark.parametrize("seed", [3, 4, 5])
def test_a_2dof_pid_is_the_feedback_plus_its_path_on_random_plants(seed):
    # The LP's premise: with the feedback fixed, the step response is affine in the set-point path.
    rng = np.random.default_rng(seed)
    ctrl = PidController(float(rng.uniform(3, 9)), float(rng.uniform(10, 40)), float(rng.uniform(0.02, 0.12)), TS,
                         -1e9, 1e9, setpoint_weight_p=float(rng.uniform(0.3, 1.0)),
                         setpoint_weight_d=float(rng.uniform(0.0, 0.3)), anti_windup="none",
                         setpoint_filter_s=float(rng.uniform(0.02, 0.2)), setpoint_lead=float(rng.uniform(0.5, 2.0)))
    n = 150
    taps = _path_taps(ctrl, n)
    for model in _plants(seed):
        y, u = path_response(taps, (ctrl.kp, ctrl.ki_per_s, ctrl.kd_s), model, TS)
        sim = simulate_closed_loop(ctrl, model, Scenario("1 V step", n * TS, ((0.0, RPM_PER_VOLT),)),
                                   u_min_v=-1e9, u_max_v=1e9)
        assert np.asarray(sim.y_v)[n - 1] == pytest.approx(1.0, abs=0.3)  # per volt: the step is 1 V
        np.testing.assert_allclose(y, np.asarray(sim.y_v)[:n], atol=1e-9)
        np.testing.assert_allclose(u, np.asarray(sim.u_v)[:n], atol=1e-8)


def _violation(y: np.ndarray, req: StepRequirement) -> float:
    k = np.arange(y.size)
    band = k >= int(math.floor(req.settle_by_s / TS + 1e-9))
    v = float(np.max(np.abs(y[band] - 1.0)) - BAND)
    if req.overshoot_fraction is not None:
        v = max(v, float(np.max(y) - 1.0 - req.overshoot_fraction))
    return v


def test_the_lp_optimum_is_what_its_path_does_and_no_worse_than_a_real_controller():
    models = _plants(7)
    reqs = [StepRequirement(0, 0.35, 0.02, "a"), StepRequirement(1, 0.5, 0.05, "b"), StepRequirement(2, 0.3, None, "c")]
    ctrl = PidController(6.0, 25.0, 0.05, TS, -1e9, 1e9, setpoint_weight_p=0.6, setpoint_weight_d=0.0,
                         anti_windup="none", setpoint_filter_s=0.08, setpoint_lead=0.7)
    gains = (ctrl.kp, ctrl.ki_per_s, ctrl.kd_s)
    bound = prefilter_lp(gains, models, reqs, horizon_s=1.2, sample_time_s=TS, thin_after_s=10.0)
    assert bound.taps is not None and bound.binding
    # Its own path, simulated on each plant, violates the requirements by exactly ε*.
    worst = max(_violation(path_response(bound.taps, gains, models[r.model_index], TS)[0], r) for r in reqs)
    assert worst == pytest.approx(bound.violation, abs=1e-7)
    # The real 2-DOF PID is one of the paths: the LP can only do as well or better.
    taps = _path_taps(ctrl, bound.taps.size)
    real = max(_violation(path_response(taps, gains, models[r.model_index], TS)[0], r) for r in reqs)
    assert bound.violation <= real + 1e-9


def test_a_command_limit_only_removes_paths():
    models = _plants(8, 2)
    reqs = [StepRequirement(0, 0.2, None, "paper", command_limited=True), StepRequirement(1, 0.3, 0.05, "small")]
    gains = (5.0, 20.0, 0.05)
    free = prefilter_lp(gains, models, reqs, horizon_s=1.0, sample_time_s=TS)
    held = prefilter_lp(gains, models, reqs, horizon_s=1.0, sample_time_s=TS, command_limit_v=3.0)
    assert held.violation >= free.violation - 1e-9
    if held.taps is not None:
        _, u = path_response(held.taps, gains, models[0], TS)
        assert np.max(np.abs(u)) <= 3.0 + 1e-6


def test_an_unstable_feedback_gets_no_path():
    model = FopdtModel(1.0, 0.3, 0.05)
    bound = prefilter_lp((60.0, 10.0, 0.0), [model], [StepRequirement(0, 0.5, 0.05, "x")], horizon_s=2.0)
    assert math.isinf(bound.violation) and bound.taps is None


def test_the_responses_need_a_proportional_gain():
    with pytest.raises(ValueError, match="Kp"):
        feedback_responses((0.0, 10.0, 0.0), [FopdtModel(1.0, 0.3, 0.03)], 10)


def test_the_grid_holds_the_nominal_model_and_the_box_corners():
    from servotune.design.envelope import box_corners
    from servotune.design.prefilter_bound import grid_and_corners

    nominal = FopdtModel(0.9, 0.4, 0.03)
    models, ni, corners = grid_and_corners(nominal)
    assert len(models) == 27 and models[ni] == nominal and len(set(corners)) == 8
    for i, c in zip(corners, box_corners(nominal), strict=True):
        assert models[i].gain == pytest.approx(c.gain) and models[i].dead_time_s == pytest.approx(c.dead_time_s)
        assert models[i].time_constant_s == pytest.approx(c.time_constant_s)
