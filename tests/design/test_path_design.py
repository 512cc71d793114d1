"""The LP-designed set-point path with its governor: the design, its checks, on the CE110 and on random plants."""

from __future__ import annotations

import numpy as np
import pytest

from servotune.design.envelope import (
    EnvelopeTargets,
    check_envelope,
    default_envelope,
    held_input_limit_s,
    simulate_steps,
)
from servotune.design.path_design import (
    box_corner_indices,
    design_path_pid,
    path_feedback_rule,
    path_verification,
)
from servotune.design.prefilter_bound import grid_and_corners, path_response
from servotune.design.windows import robust_model_set
from servotune.kernel.model import FopdtModel

CE110 = FopdtModel(0.9459, 0.4438, 0.03208)  # identified from data/ce110_step.csv


def test_the_feedback_rule_on_the_ce110_is_the_bounds_search_point():
    kp, ki, kd = path_feedback_rule(CE110)
    # bench/envelope_bound.py's best feedback: Kp 8.26, Ki 16.7 1/s, Kd 0.0822 s
    assert kp == pytest.approx(8.26, rel=0.01) and ki == pytest.approx(16.7, rel=0.01)
    assert kd == pytest.approx(0.0822, rel=0.02)


def test_the_box_corners_of_the_grid_are_its_eight_corners():
    models = robust_model_set(CE110)
    assert box_corner_indices(models) == grid_and_corners(CE110)[2]


@pytest.fixture(scope="module")
def ce110_design():
    return design_path_pid(CE110, robust_model_set(CE110))


def test_the_ce110_design_meets_its_lp_and_the_governor_predicts_its_own_loop(ce110_design):
    d = ce110_design
    assert d.violation <= 0.0 and d.level <= 5.0
    c = d.controller
    y, u = path_response(np.concatenate([np.array(c.path_taps), np.zeros(300)]), (c.kp, c.ki_per_s, c.kd_s), CE110)
    np.testing.assert_allclose(u[:300], c.governor_response_v[:300], atol=1e-9)
    assert y[-1] == pytest.approx(1.0, abs=1e-3) and max(abs(v) for v in u) <= 10.0


def test_the_ce110_design_holds_steps_of_sizes_no_test_names(ce110_design):
    """Random sizes from rest, in motion and to rest on the model (nominal targets): overshoot,
    settling and steady state at the envelope's top and bottom; the paper step on the grid by its level."""
    c = ce110_design.controller
    models = robust_model_set(CE110)
    env = default_envelope(models, 10.0)
    rng = np.random.default_rng(41)
    top = env.setpoint_max_rpm
    steps = [(0.0, s) for s in rng.uniform(10.0, top, 3)] + [(top, top - s) for s in rng.uniform(10.0, 300.0, 2)] \
        + [(s, 0.0) for s in rng.uniform(10.0, top, 2)] + [(0.0, top), (top, 0.0)]
    targets = EnvelopeTargets()
    for res in simulate_steps(c, CE110, steps, targets):
        assert res.ok, res
    for m in models[::4]:
        step = simulate_steps(c, m, [(0.0, 200.0)])[0]
        limit = held_input_limit_s(m, 0.0, 200.0, 0.01, -10.0, 10.0)
        assert step.settling_time_s / limit <= ce110_design.level + 1e-9


def _random_plant(seed: int) -> FopdtModel:
    rng = np.random.default_rng(seed)
    return FopdtModel(rng.uniform(0.6, 1.6), rng.uniform(0.25, 0.8), rng.uniform(0.015, 0.05))


def _issue_properties(controller, model, models, env, rng) -> list:
    """The issue's random-plant contract, as the steps that break it: the steady state at the
    envelope's top and at rest, and the overshoot of small steps of random sizes, on the model (2 %)
    and on the corners (5 %)."""
    top = env.setpoint_max_rpm
    sizes = rng.uniform(10.0, 40.0, 2)
    small = [(0.0, s) for s in sizes] + [(top, top - s) for s in sizes] + [(s, 0.0) for s in sizes]
    ends = [(0.0, top), (top, 0.0), (top / 3, top), (top, top / 3)]
    broken = []
    corners = [models[i] for i in box_corner_indices(models)]
    for plant, targets in [(model, EnvelopeTargets())] + [(c, EnvelopeTargets.robust()) for c in corners]:
        broken += [r for r in simulate_steps(controller, plant, small, targets) if not (r.ok_overshoot and r.ok_sse)]
        broken += [r for r in simulate_steps(controller, plant, ends, targets) if not r.ok_sse]
    return broken


@pytest.mark.slow
@pytest.mark.parametrize("seed, verified", [(3, True), (8, False), (11, True)])
def test_on_seeded_random_plants_the_design_holds_the_issue_contract_or_says_it_does_not(seed, verified):
    """Where the design's verification holds (what the pipeline recommends it on), the steady
    states and the small steps hold too, and the exact loop settles the paper step by the level the
    LP met. On seed 8 (T/L = 30) one corner ends a full-range step to rest 1.2 RPM short after
    its window (the weak integral after saturating where the nominal prediction did not): the
    verification says so, and the pipeline recommends the 2-DOF PID there."""
    model = _random_plant(seed)
    models = robust_model_set(model)
    d = design_path_pid(model, models)
    env = default_envelope(models, 10.0)
    ver = path_verification(d.controller, model, models, env)
    holds = ver["ok"] and check_envelope(d.controller, model, env).ok
    assert holds == verified, ver
    broken = _issue_properties(d.controller, model, models, env, np.random.default_rng(seed))
    if holds:
        assert not broken, broken[:3]
    if d.violation <= 0.0:  # the LP met its level: the exact loop does too
        assert ver["worst_paper_ratio"] <= d.level + 1e-9
