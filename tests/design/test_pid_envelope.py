"""The envelope's 2-DOF PID (``--method pid-opt`` with an envelope): its kernel law (back-calculation
without the integral clamp, the lead-lag set-point filter), its batch loops against the step
contract, its sensitivity peak against python-control, its file form, and designs on seeded random
plants judged on step sizes drawn at random."""

import numpy as np
import pytest

from servotune.design.envelope import EnvelopeTargets, box_corners, build_envelope, simulate_steps
from servotune.design.exact_loop import pid_batch, pid_batch_many
from servotune.design.margins import loop_margins, pid_ms
from servotune.design.windows import ScenarioEvent, WindowSpec
from servotune.kernel.controller_file import controller_from_dict, controller_to_dict
from servotune.kernel.model import RPM_PER_VOLT, FopdtModel
from servotune.kernel.pid import PidController
from servotune.kernel.plant import discretise, initial_state, step

TS = 0.01
MODEL = FopdtModel(0.946, 0.4425, 0.0325)
LIMITS = (10.0, 10.0, -10.0, 10.0)
# (Kp, Ki, Kd, b, c, Kt, Tf, a): near the envelope design, a slow one, a lead filter, a lag filter
GAINS = np.array([[8.07, 44.1, 0.106, 0.665, 0.44, 7.7, 0.047, 0.61],
                  [1.06, 3.37, 0.084, 1.0, 0.0, 3.0, 0.02, 1.0],
                  [4.0, 20.0, 0.05, 0.4, 0.1, 20.0, 0.1, 1.8],
                  [6.0, 30.0, 0.0, 0.8, 0.0, 1.0, 0.3, 0.0]])


def _pid(g) -> PidController:
    return PidController(g[0], g[1], g[2], TS, setpoint_weight_p=g[3], setpoint_weight_d=g[4],
                         anti_windup="back-calculation", tracking_gain_per_s=g[5], setpoint_filter_s=g[6],
                         setpoint_lead=g[7])


def _window(model, r0, r1, load0=0.0, load1=0.0, n=150):
    ev = ScenarioEvent("w", r0, r1, load0, load1)
    return WindowSpec(ev, 0, discretise(model, TS), model.gain, n, 10, 0.02, abs(r1 - r0) or 1.0, 0.05, 1.0)


def _reference(ctrl, model, r0, r1, load0, load1, n):
    plant = discretise(model, TS)
    u_in0 = r0 / model.gain
    ps = initial_state(plant, u_in0, model.gain)
    cs = ctrl.initial_state(r0, r0, u_in0 - load0)
    ys = []
    for _ in range(n):
        ys.append(ps.y)
        u, cs = ctrl.step(cs, r1, ps.y)
        ps = step(plant, ps, u + load1)
    return np.array(ys)


EVENTS = [(0.0, 1.0, 0.0, 0.0), (6.0, 0.0, 0.0, 0.0), (0.0, 6.5, 0.0, 0.3), (3.0, 3.05, 0.3, 0.3)]


def test_the_batch_loops_equal_the_controller_on_the_step_contract():
    models = [MODEL, FopdtModel(0.76, 0.53, 0.042), FopdtModel(1.13, 0.35, 0.0227)]
    wins = [_window(m, *ev) for m in models for ev in EVENTS]
    fused = pid_batch_many(GAINS, wins, LIMITS, TS)
    for win, (y_many, _, feasible) in zip(wins, fused):
        y_one, _, feasible_one = pid_batch(GAINS, win, LIMITS, TS)
        assert np.array_equal(y_many, y_one) and np.array_equal(feasible, feasible_one)
        m = models[[discretise(x, TS) for x in models].index(win.plant)]
        ev = win.event
        for i, g in enumerate(GAINS):
            y_ref = _reference(_pid(g), m, ev.r0_v, ev.r1_v, ev.load0_v, ev.load1_v, win.n_samples)
            assert np.max(np.abs(y_one[i] - y_ref)) < 1e-12


def test_back_calculation_holds_a_weighted_set_point_beyond_the_actuator_range():
    """With b < 1 the integral must hold u + Kp·(1 − b)·r: 4.2 + 8·0.5·6 = 28 V at 1200 RPM."""
    r = 1200.0 / RPM_PER_VOLT
    back = _pid([8.0, 45.0, 0.1, 0.5, 0.0, 8.0, 0.0, 1.0])
    state = back.initial_state(r, r, r / MODEL.gain)
    assert state.integral_v == pytest.approx(r / MODEL.gain + 8.0 * 0.5 * r)
    (res,) = simulate_steps(back, MODEL, [(600.0, 1200.0)])
    assert abs(res.steady_state_error_rpm) < 1e-6
    clamped = PidController(8.0, 45.0, 0.1, TS, setpoint_weight_p=0.5, anti_windup="clamp")
    (miss,) = simulate_steps(clamped, MODEL, [(600.0, 1200.0)])
    assert miss.steady_state_error_rpm > 100.0  # the clamp leaves it short: why back-calculation has none


def test_the_set_point_filter_is_the_lead_lag_it_says():
    """a = 1 is no filter at all; otherwise the filtered set-point after a unit step is
    1 − (1 − a)·(Tf/(Tf + Ts))^k, the backward-Euler lead-lag."""
    g = GAINS[0]
    plain = PidController(g[0], g[1], g[2], TS, setpoint_weight_p=g[3], setpoint_weight_d=g[4],
                          anti_windup="back-calculation", tracking_gain_per_s=g[5])
    unit = _pid([*g[:6], 0.05, 1.0])
    assert np.array_equal(_reference(plain, MODEL, 0.0, 1.0, 0.0, 0.0, 100),
                          _reference(unit, MODEL, 0.0, 1.0, 0.0, 0.0, 100))
    p = PidController(1.0, 0.0, 0.0, TS, -100.0, 100.0, setpoint_filter_s=0.05, setpoint_lead=0.3)
    state = p.initial_state(0.0, 0.0, 0.0)
    for k in range(1, 6):
        u, state = p.step(state, 1.0, 0.0)
        assert u == pytest.approx(1.0 - 0.7 * (0.05 / 0.06) ** k, abs=1e-12)


def test_the_file_keeps_the_filter_and_old_files_are_unchanged():
    ctrl = _pid(GAINS[0])
    data = controller_to_dict(ctrl, "pid-opt", MODEL)
    assert data["setpoint_filter_s"] == GAINS[0][6] and data["setpoint_lead"] == GAINS[0][7]
    assert controller_from_dict(data) == ctrl
    old = controller_to_dict(PidController(2.0, 4.0, 0.1), "kuhn", MODEL)
    assert "setpoint_filter_s" not in old and "setpoint_lead" not in old
    with pytest.raises(ValueError):
        PidController(2.0, 4.0, 0.1, setpoint_filter_s=-0.1)


def test_the_search_sensitivity_peak_is_python_controls():
    for g in GAINS[:3]:
        for m in (MODEL, *box_corners(MODEL)[:3]):
            ms = pid_ms(g[None, :], [m], TS, n=4000)[0]
            assert ms == pytest.approx(loop_margins(_pid(g), m).ms, rel=2e-3)


@pytest.mark.slow
@pytest.mark.parametrize("seed", [21, 22])
def test_a_robust_pid_envelope_design_on_a_random_plant_holds_random_steps(seed):
    """A robust pid-opt envelope design on a seeded random plant, checked on step sizes drawn at
    random (named nowhere): the steady state at the top and at rest on every corner, and the
    overshoot of small steps on the model and on the corners within what the design's own exact
    judgement says (its margin: ≤ 1 when it met every target; a slower or longer-delay plant than
    the CE110 may not reach the absolute 0.3/0.6 s floors)."""
    from servotune.design.methods import DesignLoop, PidOptOptions, design_controller_file
    from servotune.design.optimise import robust_model_set

    rng = np.random.default_rng(seed)
    model = FopdtModel(rng.uniform(0.7, 1.3), rng.uniform(0.25, 0.7), rng.uniform(0.015, 0.05))
    models = robust_model_set(model)
    env = build_envelope(None, models, 10.0)
    data = design_controller_file(model, "pid-opt", DesignLoop(),
                                  PidOptOptions(robust=True, model_set=tuple(models), envelope=env))
    ctrl = controller_from_dict(data)
    margin = max(1.0, data["optimisation"]["judgement"]["margin"])
    top = env.setpoint_max_rpm
    sizes = np.exp(rng.uniform(np.log(10.0), np.log(top), 4))
    small = rng.uniform(10.0, 40.0, 2)
    for m in (model, *box_corners(model)):
        targets = EnvelopeTargets() if m is model else EnvelopeTargets.robust()
        steps = [(0.0, top), (top, 0.0)] + [(top - s, top) for s in sizes] + [(s, 0.0) for s in sizes]
        for r in simulate_steps(ctrl, m, steps, targets):
            assert r.ok_sse, (m, r)
        for r in simulate_steps(ctrl, m, [(0.0, s) for s in small] + [(top, top - s) for s in small], targets):
            assert r.overshoot_percent <= margin * targets.overshoot_percent + 1e-9, (m, r, margin)

