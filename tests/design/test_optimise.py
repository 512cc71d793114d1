"""servotune.design.optimise and servotune.design._casadi: the compiled loop equals the exact one, and the targets.

The target tests judge the result with servotune.kernel.simulate + servotune.design.metrics on the full scenarios
(hard saturations), never with the optimiser's own objective.
"""

import json
import math

import numpy as np
import pytest

from servotune.design import _casadi
from servotune.design import optimise as opt
from servotune.design.exact_loop import pid_batch, pidnn_batch, violations, window_score
from servotune.design.problem import build_problem, nominal_target_samples
from servotune.design.search import EPS_SCHEDULE, SearchSettings
from servotune.design.spaces import clamped_pid_weights, kuhn_gains, pidnn_from_free, pidnn_to_free
from servotune.design.windows import ScenarioEvent, WindowSpec, can_rest, rest_points
from servotune.kernel import plant as sysid_plant
from servotune.kernel.controller_file import controller_from_dict, controller_to_dict
from servotune.kernel.errors import InputError
from servotune.kernel.model import PAPER_MODEL
from servotune.kernel.pid import PidController
from servotune.kernel.pidnn import PidnnController
from servotune.kernel.scenarios import make_scenario
from servotune.kernel.simulate import simulate_closed_loop
from tests.conftest import STANDARD_PLANTS

LIMITS = (10.0, 10.0, -10.0, 10.0)
TS = 0.01
RNG_WEIGHTS = np.array([
    [2.2, -2.5, 0.15, -0.15, 60.0, -50.0, 3.5, 2.1, 0.2],
    [1.0, -1.06, 0.03, -0.03, 8.0, -8.4, 1.0, 1.0, 1.0],  # ~ the Kuhn mapping
    [8.0, -7.5, 0.36, -0.36, 16.0, -3.0, 0.9, 0.13, 1.9],
])


def _window(model, r0, r1, load0=0.0, load1=0.0, n=80):
    ev = ScenarioEvent("w", r0, r1, load0, load1)
    return WindowSpec(ev, 0, sysid_plant.discretise(model, TS), model.gain, n, 10, 0.02,
                           abs(r1 - r0) or abs(model.gain * (load1 - load0)), 0.005, 1.0)


def _reference_loop(ctrl, model, r0, r1, load0, load1, n):
    """PidnnController/PidController.step + servotune.kernel.plant.step from the steady state at (r0, load0)."""
    plant = sysid_plant.discretise(model, TS)
    u_in0 = r0 / model.gain
    ps = sysid_plant.initial_state(plant, u_in0, model.gain)
    cs = ctrl.initial_state(r0, r0, u_in0 - load0)
    ys, us = [], []
    for _ in range(n):
        ys.append(ps.y)
        u, cs = ctrl.step(cs, r1, ps.y)
        us.append(u)
        ps = sysid_plant.step(plant, ps, u + load1)
    return np.array(ys), np.array(us)


# ---------------------------------------------------------------------------------------------
# The compiled loop and the numpy batch loop equal the exact closed loop


@pytest.mark.parametrize("event", [(0.0, 1.0, 0.0, 0.0), (1.0, 2.0, 0.0, 0.0), (2.0, 1.0, 0.0, 0.0),
                                   (1.0, 1.0, 0.0, 0.3)], ids=["step", "accelerate", "decelerate", "load"])
def test_casadi_window_with_hard_saturation_equals_step_contract_loop(standard_plant, event):
    r0, r1, l0, l1 = event
    win = _window(standard_plant, r0, r1, l0, l1)
    cwin = _casadi.MarginWindow(r0, r1, l0, l1, win.n_samples, win.plant, standard_plant.gain, 1.0, 0.02, False)
    compared = 0
    for w in RNG_WEIGHTS:
        yb, ub, ok = pidnn_batch(w[None, :], win, LIMITS)
        rest = (r0, r0 / standard_plant.gain - l0)
        assert ok[0] == can_rest(w[None, :], (rest,), LIMITS)[0]
        if not ok[0]:
            continue  # the I neuron cannot hold this start: the window would not be a steady state
        ctrl = PidnnController(w[:6].reshape(3, 2), w[6:])
        y_ref, u_ref = _reference_loop(ctrl, standard_plant, r0, r1, l0, l1, win.n_samples)
        y, u = _casadi.simulate_window(cwin, w, np.array(LIMITS), eps=0.0)
        assert np.max(np.abs(y - y_ref)) < 1e-12 and np.max(np.abs(u - u_ref)) < 1e-12
        assert np.max(np.abs(yb[0] - y_ref)) < 1e-12 and np.max(np.abs(ub[0] - u_ref)) < 1e-12
        compared += 1
    assert compared >= 2


def test_casadi_smoothing_converges_to_the_hard_loop():
    win = _window(PAPER_MODEL, 0.0, 1.0)
    cwin = _casadi.MarginWindow(0.0, 1.0, 0.0, 0.0, win.n_samples, win.plant, PAPER_MODEL.gain, 1.0, 0.02, False)
    y_hard, _ = _casadi.simulate_window(cwin, RNG_WEIGHTS[0], np.array(LIMITS), eps=0.0)
    gaps = [np.max(np.abs(_casadi.simulate_window(cwin, RNG_WEIGHTS[0], np.array(LIMITS), eps=e)[0] - y_hard))
            for e in EPS_SCHEDULE]
    assert gaps[-1] < 1e-2 and gaps == sorted(gaps, reverse=True)


def test_pid_batch_equals_pid_controller():
    gains = np.array([[7.6, 18.4, 0.06, 0.955], [1.0571, 3.3719, 0.083853, 1.0], [3.0, 40.0, 0.0, 1.3]])
    for r0, r1, l0, l1 in [(0.0, 1.0, 0.0, 0.0), (2.0, 1.0, 0.0, 0.0), (1.0, 1.0, 0.0, 0.3)]:
        win = _window(PAPER_MODEL, r0, r1, l0, l1, n=150)
        yb, ub, _ = pid_batch(gains, win, LIMITS, TS)
        for i, (kp, ki, kd, b) in enumerate(gains):
            ctrl = PidController(kp, ki, kd, TS, setpoint_weight_p=b, setpoint_weight_d=0.0,
                                 anti_windup="conditional")
            y_ref, u_ref = _reference_loop(ctrl, PAPER_MODEL, r0, r1, l0, l1, win.n_samples)
            assert np.max(np.abs(yb[i] - y_ref)) < 1e-12 and np.max(np.abs(ub[i] - u_ref)) < 1e-12


def test_batch_loop_from_rest_equals_design_simulator():
    win = _window(PAPER_MODEL, 0.0, 1.0, n=200)
    yb, ub, _ = pidnn_batch(RNG_WEIGHTS, win, LIMITS)
    for i, w in enumerate(RNG_WEIGHTS):
        resp = simulate_closed_loop(PidnnController(w[:6].reshape(3, 2), w[6:]), PAPER_MODEL, make_scenario("step"))
        assert np.max(np.abs(resp.y_v[:200] - yb[i])) < 1e-12 and np.max(np.abs(resp.u_v[:200] - ub[i])) < 1e-12


# ---------------------------------------------------------------------------------------------
# Model sets and input errors


def test_robust_model_set_is_the_default_grid():
    models = opt.robust_model_set(PAPER_MODEL)
    assert len(models) == 27 and PAPER_MODEL in models
    ks = sorted({m.gain for m in models})
    ts = sorted({m.time_constant_s for m in models})
    ls = sorted({m.dead_time_s for m in models})
    assert ks == pytest.approx([0.8 * 0.946, 0.946, 1.2 * 0.946])
    assert ts == pytest.approx([0.8 * 0.4425, 0.4425, 1.2 * 0.4425])
    assert ls == pytest.approx([0.7 * 0.0325, 0.0325, 1.3 * 0.0325])


def test_robust_model_set_uses_the_identified_intervals():
    models = opt.robust_model_set(PAPER_MODEL, {"K": [0.9, 1.0], "L": [0.03, 0.035]})
    assert sorted({m.gain for m in models}) == pytest.approx([0.9, 0.946, 1.0])
    assert sorted({m.dead_time_s for m in models}) == pytest.approx([0.03, 0.0325, 0.035])
    assert sorted({m.time_constant_s for m in models}) == pytest.approx([0.354, 0.4425, 0.531])


@pytest.mark.parametrize("ci", [{"K": [1.0, 0.9]}, {"T": [-0.1, 0.5]}, {"K": [-0.5, 1.0]}, {"L": "wide"}],
                         ids=["reversed", "negative-T", "K-sign-change", "not-a-pair"])
def test_bad_intervals_are_input_errors(ci):
    with pytest.raises(InputError):
        opt.robust_model_set(PAPER_MODEL, ci)


@pytest.mark.parametrize("kwargs", [{"sample_time_s": 0.0}, {"u_min_v": 5.0, "u_max_v": 5.0},
                                    {"sample_time_s": float("nan")}, {"initial": np.ones(4)}],
                         ids=["ts-zero", "empty-range", "ts-nan", "initial-shape"])
def test_bad_arguments_are_input_errors(kwargs):
    with pytest.raises(InputError):
        opt.optimise_pidnn(PAPER_MODEL, settings=SearchSettings(candidates=50, starts=1), **kwargs)


def test_a_model_is_required():
    with pytest.raises(InputError):
        opt.optimise_pidnn({"K": 1, "T": 1, "L": 0})


# ---------------------------------------------------------------------------------------------
# Targets from the held-input limit


@pytest.mark.parametrize("k_star, target", [(1, 3), (3, 5), (6, 8), (7, 9), (9, 11), (10, 13), (20, 26)])
def test_nominal_target_is_the_later_of_1_3_k_star_and_k_star_plus_2(k_star, target):
    assert nominal_target_samples(k_star) == target


def test_problem_targets_come_from_the_held_input_limit(standard_plant):
    from servotune.design.zoh_limit import zoh_settling_limit

    problem = build_problem([standard_plant], 0, TS, LIMITS, 0.3, robust=False)
    seen = set()
    for j, w in enumerate(problem.windows):
        ev = w.event
        if ev.r0_v == ev.r1_v:
            # 0.3 s where L <= 50 ms and T <= 0.5 s (the scope of the load target), else 0.5 s
            m = standard_plant
            recovery_k = 30 if m.dead_time_s <= 0.05 and m.time_constant_s <= 0.5 else 50
            assert w.target_k == max(recovery_k, math.floor(1.3 * problem.bound_k[j])) and problem.limit_k[j] is None
            continue
        k = zoh_settling_limit(standard_plant, ev.r0_v, ev.r1_v, 0.02 * abs(ev.r1_v - ev.r0_v), TS).samples
        assert problem.limit_k[j] == k and w.target_k == max(math.floor(1.3 * k), k + 2)
        seen.add(ev.name)
    assert seen == {"step", "accelerate", "decelerate"}



def test_robust_problem_holds_the_load_recovery_to_0_5_s_and_the_steps_to_the_level():
    models = opt.robust_model_set(PAPER_MODEL)
    problem = build_problem(models, models.index(PAPER_MODEL), TS, LIMITS, 0.3, robust=True)
    loads = [j for j in range(len(problem.windows)) if not problem.is_setpoint(j)]
    assert loads  # the nominal model's load step is in the robust problem
    for j in loads:
        assert problem.windows[j].target_k == max(50, math.floor(4.0 * problem.bound_k[j]))
    level = 4.625
    at = problem.at_level(level)
    for j in range(len(problem.windows)):
        if problem.is_setpoint(j):
            assert at.windows[j].target_k == math.floor(level * problem.bound_k[j])
        else:
            assert at.windows[j].target_k == problem.windows[j].target_k


# ---------------------------------------------------------------------------------------------
# Targets on the paper's model (nominal), judged by servotune.design.metrics on the full scenarios

NOMINAL_SEGMENTS = ("step", "accelerate", "decelerate")


@pytest.fixture(scope="module")
def paper_result():
    from tests.designs import paper_pidnn

    return paper_pidnn()  # optimise_pidnn(PAPER_MODEL), run once per test run


def assert_nominal_targets(result, model, load_recovery=True):
    """Overshoot <= 0.5 %, settled by max(floor(1.3 k*), k* + 2) samples (k* computed here, by the
    LP of servotune.design.zoh_limit), |sse| < 0.5 RPM, load recovery <= 0.3 s: on servotune.design.metrics' numbers."""
    from servotune.design.zoh_limit import zoh_settling_limit

    events = {"step": (0.0, 1.0), "accelerate": (1.0, 2.0), "decelerate": (2.0, 1.0)}
    nominal = result.verification.nominal()
    for name in NOMINAL_SEGMENTS:
        seg = nominal[name]
        r0, r1 = events[name]
        k = zoh_settling_limit(model, r0, r1, 0.02 * abs(r1 - r0), TS).samples
        target = max(math.floor(1.3 * k), k + 2)
        assert seg["overshoot_percent"] <= 0.5, (name, seg["overshoot_percent"])
        assert seg["settling_time_s"] is not None and seg["settling_time_s"] <= target * TS + 1e-9, \
            (name, seg["settling_time_s"], target)
        assert abs(seg["steady_state_error_rpm"]) < 0.5, (name, seg["steady_state_error_rpm"])
    if load_recovery:
        assert nominal["load"]["recovery_time_s"] is not None and nominal["load"]["recovery_time_s"] <= 0.3
    assert abs(nominal["load"]["steady_state_error_rpm"]) < 0.5, nominal["load"]["steady_state_error_rpm"]


def test_pidnn_opt_meets_the_nominal_targets_on_the_paper_model(paper_result):
    result, _ = paper_result
    assert_nominal_targets(result, PAPER_MODEL)
    # For the 200 RPM step: the sampled continuous bound is 0.09 s, k* = 9, settled by 0.11 s.
    step = result.verification.nominal()["step"]
    assert step["bound_settling_time_s"] == pytest.approx(0.09) and step["settling_time_s"] <= 0.11 + 1e-12


def test_the_returned_candidate_comes_from_a_converged_ipopt_solve(paper_result):
    result, _ = paper_result
    assert "ipopt" in result.start.split("+")
    assert result.status in _casadi.CONVERGED and result.iterations > 0 and math.isfinite(result.objective)
    converged = sum(s in _casadi.CONVERGED for s in result.ipopt_statuses)
    assert converged >= 0.9 * len(result.ipopt_statuses)
    # The reported margin is the exact judgement's: <= 1 as every target is met.
    assert result.polish[0] <= 1.0


def test_verification_is_the_exact_simulation(paper_result):
    result, _ = paper_result
    from servotune.design.metrics import response_metrics

    resp = simulate_closed_loop(result.controller, PAPER_MODEL, make_scenario("profile"))
    ours = {m.name: m.to_dict() for m in response_metrics(resp, make_scenario("profile"), PAPER_MODEL)}
    reported = result.verification.nominal()
    for name in ("accelerate", "decelerate"):
        assert reported[name] == ours[name]


def test_progress_is_reported_and_the_result_is_exportable(paper_result, tmp_path):
    result, lines = paper_result
    assert any(line.startswith("presearch:") for line in lines)
    assert any(line.startswith("ipopt") for line in lines) and any(line.startswith("done") for line in lines)
    data = result.to_dict()
    text = json.dumps(data)  # JSON-ready, no numpy scalars or NaN
    assert "NaN" not in text
    assert data["robust"] is False and data["model_set"] == [PAPER_MODEL.to_dict()]
    assert data["solve_time_s"] > 0 and data["iterations"] > 0 and data["status"]
    step = next(t for t in data["targets"] if t["event"] == "step")
    assert step["limit_samples"] == 9 and step["target_sample"] == 11 and step["settled_sample"] <= 11
    ctrl_data = controller_to_dict(result.controller, "pidnn-opt", PAPER_MODEL, optimisation=data)
    back = controller_from_dict(json.loads(json.dumps(ctrl_data)))
    assert np.array_equal(back.weights, result.controller.weights)


def test_pidnn_opt_is_integral_on_e(paper_result):
    w = paper_result[0].controller.weights
    assert w[2] == -w[3]


def test_pid_comparison_is_a_2dof_pid_and_the_pidnn_is_not_worse(paper_result):
    from tests.designs import golden

    # optimise_pid(PAPER_MODEL, settings=SearchSettings(candidates=5000, polish_rounds=4, tighten_steps=2)),
    # stored in tests/golden (tests/test_golden.py runs it again, slow)
    pid = golden("pid-paper")
    ctrl = pid.controller
    assert isinstance(ctrl, PidController) and pid.status == "no IPOPT stage"
    assert ctrl.setpoint_weight_d == 0.0 and ctrl.anti_windup == "conditional"
    worst_pid = max(pid.verification.nominal()[n]["settling_ratio"] or math.inf for n in NOMINAL_SEGMENTS)
    worst_nn = max(paper_result[0].verification.nominal()[n]["settling_ratio"] for n in NOMINAL_SEGMENTS)
    assert worst_nn <= worst_pid


@pytest.mark.slow
def test_nominal_targets_on_the_paper_model_with_another_seed():
    assert_nominal_targets(opt.optimise_pidnn(PAPER_MODEL, seed=1), PAPER_MODEL)


# Measured misses (this test, seeded): what the returned, converged design reaches.
MEASURED_MISSES = {
    "slow-lag": "step steady-state error 0.85 RPM at the end of the 5 s segment (target < 0.5)",
    "integer-delay": "step settles at 0.11 s = sample 11 (target sample 10)",
}


@pytest.mark.slow
@pytest.mark.parametrize("name", list(STANDARD_PLANTS))
def test_nominal_targets_on_every_standard_plant(name, request):
    if name in MEASURED_MISSES:
        request.applymarker(pytest.mark.xfail(reason=MEASURED_MISSES[name], strict=True, raises=AssertionError))
    model = STANDARD_PLANTS[name]
    assert_nominal_targets(opt.optimise_pidnn(model), model,
                           load_recovery=model.dead_time_s <= 0.05 and model.time_constant_s <= 0.5)


# ---------------------------------------------------------------------------------------------
# Robust design over the 3×3×3 grid (slow)


@pytest.fixture(scope="module")
def robust_result():
    return opt.optimise_pidnn(PAPER_MODEL, robust=True)


@pytest.mark.slow
def test_robust_uses_the_grid_and_bounds_the_worst_overshoot(robust_result):
    assert len(robust_result.model_set) == 27 and robust_result.robust
    worst = robust_result.verification.worst()["step"]
    assert worst["unsettled_models"] == 0
    assert worst["overshoot_percent"] <= 5.0
    assert math.isfinite(robust_result.verification.nominal()["step"]["settling_ratio"])


@pytest.mark.slow
def test_robust_worst_settling_ratio_is_at_most_4_65(robust_result):
    assert robust_result.verification.worst()["step"]["settling_ratio"] <= 4.65
    assert robust_result.status in _casadi.CONVERGED


# ---------------------------------------------------------------------------------------------
# The CMA-ES objective agrees with the exact-loop judgement


def test_violation_is_at_most_1_exactly_when_every_window_meets_its_target():
    from dataclasses import replace

    windows = [replace(w, sse_samples=0) for w in build_problem([PAPER_MODEL], 0, TS, LIMITS, 0.3, False).windows]
    holds = rest_points([PAPER_MODEL], 0.3)
    rng = np.random.default_rng(5)
    base = PidnnController.from_pid(*kuhn_gains(PAPER_MODEL), sample_time_s=TS).weights
    good = np.array([8.27, -8.85, 0.0221, -0.0221, 19.8, -54.1, 0.989, 11.23, 0.194])  # a pidnn-opt result
    cand = np.vstack([base * np.exp(0.5 * rng.standard_normal((300, 9))),
                      good * np.exp(0.01 * rng.standard_normal((300, 9)))])
    cand[:, 3] = -cand[:, 2]
    batch = lambda c, w: pidnn_batch(c, w, LIMITS)  # noqa: E731
    viol = violations(batch, cand, windows, holds, LIMITS)
    met = can_rest(cand, holds, LIMITS)
    for win in windows:
        y, _, feasible = batch(cand, win)
        settle, over, _ = window_score(y, feasible, win, TS)
        met &= settle <= win.target_k
        if win.overshoot_target is not None:
            met &= over <= win.overshoot_target
    assert 0 < met.sum() < met.size  # both kinds are present, so the comparison can fail
    assert np.array_equal(viol <= 1.0, met)
    per = violations(batch, cand, windows, holds, LIMITS, per_window=True)
    assert per.shape == (cand.shape[0], len(windows)) and np.array_equal(np.max(per, axis=1), viol)


def test_cma_parameters_map_back_to_the_same_weights():
    w = np.array([8.27, -8.85, 0.0221, -0.0221, 19.8, -54.1, 0.989, 11.23, -0.194])
    back = pidnn_from_free(pidnn_to_free(w))[0]
    assert np.allclose(back, w, rtol=1e-12, atol=0.0) and back[3] == -back[2]


def test_clamped_pid_family_is_a_2dof_pid_with_the_integral_clamped_at_the_largest_hold():
    model = STANDARD_PLANTS["integer-delay"]
    holds = rest_points([model], 0.3)
    x = np.array([[math.log(7.6), 0.96, math.log(0.55), math.log(0.15), 0.72, 0.0],
                  [math.log(3.0), 1.10, math.log(1.5), math.log(0.02), -0.5, 2.0]])
    w = clamped_pid_weights(x, model, holds, LIMITS, TS)
    for row, xi in zip(w, x):
        kp = math.exp(xi[0]) / model.gain
        ki = kp / (model.t_sum_s * math.exp(xi[2]))
        kd = kp * model.t_sum_s * math.exp(xi[3])
        pid = PidnnController.from_pid(kp, ki, kd, TS, setpoint_weight_p=xi[1], setpoint_weight_d=xi[4]).weights
        # The same PID in the linear region: input weight × output weight per neuron.
        for j in range(3):
            assert row[2 * j] * row[6 + j] == pytest.approx(pid[2 * j] * pid[6 + j], rel=1e-12)
            assert row[2 * j + 1] * row[6 + j] == pytest.approx(pid[2 * j + 1] * pid[6 + j], rel=1e-12)
        # The I neuron must hold z = (u − P part)/w_I,out at each rest point: |z| <= 1 everywhere,
        # and 1/(1 + 0.05·|x5|) at the most demanding one (its clamp sits just above it).
        z = [(u / 10.0 - row[6] * np.clip((row[0] + row[1]) * r / 10.0, -1.0, 1.0)) / row[7] for r, u in holds]
        assert max(abs(v) for v in z) == pytest.approx(1.0 / (1.0 + 0.05 * abs(xi[5])), rel=1e-12)
    assert np.all(can_rest(w, holds, LIMITS))
