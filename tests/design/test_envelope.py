"""The operating envelope: its default, its file form, the steps the check runs, and the check's
figures against closed forms."""

import math

import numpy as np
import pytest

from servotune.design.envelope import (
    Envelope,
    EnvelopeTargets,
    box_corners,
    build_envelope,
    check_envelope,
    default_envelope,
    envelope_steps,
    held_input_limit_s,
    parse_envelope,
    parse_steps,
    simulate_steps,
    top_speed_rpm,
)
from servotune.design.problem import build_problem, envelope_holds
from servotune.design.windows import can_rest, robust_model_set
from servotune.kernel.errors import InputError
from servotune.kernel.model import PAPER_MODEL, RPM_PER_VOLT, FopdtModel
from servotune.kernel.pid import PidController


def test_the_default_top_is_what_every_plant_holds_with_headroom_under_the_largest_load(standard_plant):
    models = robust_model_set(standard_plant)
    k_min = min(m.gain for m in models)
    top = top_speed_rpm(models, 10.0, 0.3)
    assert top == math.floor(k_min * (0.9 * 10.0 - 0.3) * RPM_PER_VOLT / 10.0) * 10.0
    env = default_envelope(models)
    assert env.setpoint_min_rpm == 0.0 and env.setpoint_max_rpm == top and env.step_min_rpm == 10.0
    assert env.step_max_rpm == top
    # Every plant of the set holds the top under the largest load with 10 % of the range free.
    assert all(top / RPM_PER_VOLT / m.gain + 0.3 <= 9.0 + 1e-9 for m in models)


def test_the_file_form_round_trips_and_bad_content_is_an_input_error():
    env = Envelope(100.0, 900.0, 20.0, 500.0, 0.0, 0.5)
    assert Envelope.from_dict(env.to_dict()) == env
    bad = env.to_dict()
    bad["setpoint_max_rpm"] = 50.0
    with pytest.raises(InputError):
        Envelope.from_dict(bad)
    with pytest.raises(InputError):
        Envelope.from_dict({**env.to_dict(), "colour": "red"})


@pytest.mark.parametrize("text, expected", [
    ("0:1200", {"setpoint_min_rpm": 0.0, "setpoint_max_rpm": 1200.0}),
    ("0:auto,step=20:800", {"setpoint_min_rpm": 0.0, "setpoint_max_rpm": None, "step_min_rpm": 20.0,
                            "step_max_rpm": 800.0}),
    ("100:900,load=0:0.5", {"setpoint_min_rpm": 100.0, "setpoint_max_rpm": 900.0, "load_min_v": 0.0,
                            "load_max_v": 0.5}),
])
def test_parse_envelope(text, expected):
    assert parse_envelope(text) == expected


@pytest.mark.parametrize("text", ["", "1200", "0:x", "0:1200,steps=1:2", "0:nan", "auto:100"])
def test_bad_envelope_text_is_an_input_error(text):
    with pytest.raises(InputError):
        parse_envelope(text)


def test_an_envelope_above_what_the_set_holds_is_refused():
    with pytest.raises(InputError, match="holds"):
        build_envelope({"setpoint_max_rpm": 5000.0}, [PAPER_MODEL], 10.0)
    assert build_envelope({"setpoint_max_rpm": 800.0}, [PAPER_MODEL], 10.0).setpoint_max_rpm == 800.0


def test_the_steps_cover_sizes_directions_and_positions():
    env = Envelope(0.0, 1300.0)
    steps = envelope_steps(env, extra_sizes_rpm=(37.0, 5.0, 5000.0))
    sizes = {s.size_rpm for s in steps}
    assert {10.0, 37.0, 1300.0} <= sizes and 5.0 not in sizes and 5000.0 not in sizes
    for size in (10.0, 37.0):
        mine = [s for s in steps if s.size_rpm == size]
        assert {s.where for s in mine} == {"from rest", "to rest", "at the top", "in motion"}
        assert any(s.to_rpm > s.from_rpm for s in mine) and any(s.to_rpm < s.from_rpm for s in mine)
    assert all(0.0 <= min(s.from_rpm, s.to_rpm) and max(s.from_rpm, s.to_rpm) <= 1300.0 for s in steps)
    assert len({(s.from_rpm, s.to_rpm) for s in steps}) == len(steps)


def test_the_check_measures_the_p_controllers_steady_state_error_as_the_closed_form():
    """A P controller leaves e = r/(1 + Kp·K): the check must measure exactly that and flag it."""
    kp = 4.0
    ctrl = PidController(kp, 0.0, 0.0, 0.01)
    model = FopdtModel(1.0, 0.2, 0.02)
    res = simulate_steps(ctrl, model, [(0.0, 200.0), (0.0, 20.0)])
    for r, to in zip(res, (200.0, 20.0)):
        assert r.steady_state_error_rpm == pytest.approx(to / (1.0 + kp * model.gain), rel=1e-6)
        assert r.sse_allowed_rpm == pytest.approx(0.005 * to + 1.0)
        assert not r.ok_sse and not r.ok  # 40 RPM / 4 RPM off (allowed 2 / 1.1): never inside ±2 % either
        assert r.settling_time_s is None


def test_the_settling_target_is_twice_the_held_input_limit_or_0_3_s():
    ctrl = PidController(2.0, 8.0, 0.0, 0.01)
    res = simulate_steps(ctrl, PAPER_MODEL, [(0.0, 1200.0), (400.0, 410.0)])
    for r in res:
        limit = held_input_limit_s(PAPER_MODEL, r.from_rpm, r.to_rpm, 0.01, -10.0, 10.0)
        assert r.limit_s == limit and r.settle_by_s == pytest.approx(max(2.0 * limit, 0.3))
    assert res[0].limit_s > 0.15 > res[1].limit_s  # the big step is bound by the actuator, the small by 0.3 s


def test_the_check_runs_every_plant_and_counts_misses():
    ctrl = PidController(1.0, 3.0, 0.05, 0.01)
    env = Envelope(0.0, 600.0)
    corners = box_corners(PAPER_MODEL)
    assert len(corners) == 8 and len({(m.gain, m.time_constant_s, m.dead_time_s) for m in corners}) == 8
    check = check_envelope(ctrl, corners, env, EnvelopeTargets.robust())
    assert len(check.steps) == 8 * len(envelope_steps(env))
    w = check.worst()
    assert w["misses"] == len(check.failures) and check.ok == (w["misses"] == 0)
    rows = check.by_size()
    assert [r["step_rpm"] for r in rows] == sorted({s.size_rpm for s in envelope_steps(env)})


def test_step_lists():
    assert parse_steps("0:50, 50:800,800:790") == [(0.0, 50.0), (50.0, 800.0), (800.0, 790.0)]
    for bad in ("", "0:50:60", "a:b", "5:5"):
        with pytest.raises(InputError):
            parse_steps(bad)


def test_an_envelope_problem_holds_the_top_under_the_largest_load_as_a_hard_constraint():
    models = robust_model_set(PAPER_MODEL)
    env = default_envelope(models)
    holds = envelope_holds(models, env)
    assert (env.top_v, env.top_v / min(m.gain for m in models) + env.load_max_v) in holds
    problem = build_problem(models, 13, 0.01, (10.0, 10.0, -10.0, 10.0), 0.3, True, env)
    assert set(holds) <= set(problem.holds)
    roles = [w.event.role for w in problem.windows]
    assert "envelope" in roles and problem.ms_bounds[0][0] == 13
    # A network whose I path spans 8 V cannot hold the weakest plant's 9 V at the top: refused;
    # one spanning 10 V can.
    from servotune.kernel.pidnn import PidnnController

    wide = PidnnController.from_pid(8.0, 40.0, 0.1).weights
    narrow = wide.copy()
    narrow[7] = 0.8
    assert list(can_rest(np.array([wide, narrow]), problem.holds, problem.limits)) == [True, False]
    # Envelope windows keep their targets when the search moves the level.
    moved = problem.at_level(0.5)
    for j, w in enumerate(problem.windows):
        if w.event.role == "envelope":
            assert moved.windows[j].target_k == w.target_k


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_random_plants_and_step_sizes_the_holds_match_the_steady_states(seed):
    """On seeded random plants, the envelope's top is exactly where the steady input of the
    weakest plant under the largest load reaches 90 % of the range."""
    rng = np.random.default_rng(seed)
    model = FopdtModel(rng.uniform(0.5, 2.0), rng.uniform(0.1, 1.0), rng.uniform(0.005, 0.08))
    models = robust_model_set(model)
    load = rng.uniform(0.0, 1.0)
    top = top_speed_rpm(models, 10.0, load)
    k_min = min(m.gain for m in models)
    assert top / RPM_PER_VOLT / k_min + load <= 9.0 + 1e-9
    assert (top + 10.0) / RPM_PER_VOLT / k_min + load > 9.0


@pytest.mark.slow
@pytest.mark.parametrize("seed", [11, 12])
def test_an_envelope_design_on_a_random_plant_holds_the_top_the_bottom_and_small_steps(seed):
    """A nominal envelope design on a seeded random plant, checked on step sizes drawn at random
    (none of them named anywhere): the steady state at the envelope's top and bottom, and the
    overshoot of small steps."""
    from servotune.design.envelope import TRACKING_GAIN
    from servotune.design.optimise import optimise_pidnn

    rng = np.random.default_rng(seed)
    model = FopdtModel(rng.uniform(0.7, 1.3), rng.uniform(0.25, 0.7), rng.uniform(0.015, 0.05))
    env = default_envelope([model])
    ctrl = optimise_pidnn(model, envelope=env, tracking_gain=TRACKING_GAIN).controller
    top, targets = env.setpoint_max_rpm, EnvelopeTargets()
    sizes = np.exp(rng.uniform(np.log(10.0), np.log(top), 6))
    small = rng.uniform(10.0, 40.0, 3)
    steps = [(0.0, top), (top, 0.0)] + [(top - s, top) for s in sizes] + [(s, 0.0) for s in sizes]
    for r in simulate_steps(ctrl, model, steps, targets):
        assert r.ok_sse, r  # the steady state holds at the top and at rest
    for r in simulate_steps(ctrl, model, [(0.0, s) for s in small] + [(top, top - s) for s in small], targets):
        assert r.overshoot_percent <= targets.overshoot_percent, r
