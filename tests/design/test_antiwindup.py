"""The PIDNN's I-neuron back-calculation: one definition, the same in the controller, the batch
loop and the CasADi loop; the paper's network unchanged; less windup where the output saturates."""

import numpy as np
import pytest

from servotune.design import _casadi
from servotune.design.exact_loop import pidnn_batch
from servotune.design.windows import ScenarioEvent, WindowSpec
from servotune.kernel import plant as kplant
from servotune.kernel.controller_file import controller_from_dict, controller_to_dict
from servotune.kernel.model import PAPER_MODEL
from servotune.kernel.pidnn import PidnnController, pidnn_forward

TS = 0.01
# A network with a wide I path (it holds 1600 RPM) and a strong P path that saturates the output.
WIDE = np.array([3.36, -6.59, 0.123, -0.123, 0.17, -10.0, 3.0, 4.0, 1.0])


def _window(model, r0, r1, n=150):
    return WindowSpec(ScenarioEvent("w", r0, r1, 0.0, 0.0), 0, kplant.discretise(model, TS), model.gain, n, 10,
                      0.02, abs(r1 - r0), 0.02, 1.0)


def _loop(ctrl, model, r0, r1, n):
    plant = kplant.discretise(model, TS)
    ps = kplant.initial_state(plant, r0 / model.gain, model.gain)
    cs = ctrl.initial_state(r0, r0, r0 / model.gain)
    ys, us, xi = [], [], []
    for _ in range(n):
        ys.append(ps.y)
        u, cs = ctrl.step(cs, r1, ps.y)
        us.append(u)
        xi.append(cs.x_i)
        ps = kplant.step(plant, ps, u)
    return np.array(ys), np.array(us), np.array(xi)


def _net(w, aw="back-calculation", beta=0.1):
    return PidnnController(w[:6].reshape(3, 2), w[6:], TS, anti_windup=aw, tracking_gain=beta)


@pytest.mark.parametrize("beta", [0.05, 0.3, 1.0])
@pytest.mark.parametrize("r0, r1", [(0.0, 8.0), (8.0, 0.5), (2.0, 2.05)], ids=["big-up", "big-down", "small"])
def test_batch_and_casadi_loops_equal_the_controller(beta, r0, r1, standard_plant):
    if r1 / standard_plant.gain > 10.0 or r0 / standard_plant.gain > 10.0:
        pytest.skip("the set-point cannot be held on this plant")
    ctrl = _net(WIDE, beta=beta)
    win = _window(standard_plant, r0, r1)
    y_ref, u_ref, _ = _loop(ctrl, standard_plant, r0, r1, win.n_samples)
    limits = (10.0, 10.0, -10.0, 10.0, beta)
    yb, ub, ok = pidnn_batch(WIDE[None, :], win, limits)
    assert ok[0]
    assert np.max(np.abs(yb[0] - y_ref)) < 1e-12 and np.max(np.abs(ub[0] - u_ref)) < 1e-12
    cwin = _casadi.MarginWindow(r0, r1, 0.0, 0.0, win.n_samples, win.plant, standard_plant.gain, 1.0, 0.02, False)
    y, u = _casadi.simulate_window(cwin, WIDE, np.array(limits), eps=0.0)
    # CasADi orders the back-calculation's division and products its own way: rounding, grown a
    # little along a loop that rings, not a different law.
    assert np.max(np.abs(y - y_ref)) < 1e-8 and np.max(np.abs(u - u_ref)) < 1e-8


def test_small_steps_are_the_papers_network_exactly():
    """Where the output never saturates, back-calculation changes nothing."""
    y_bc, u_bc, _ = _loop(_net(WIDE), PAPER_MODEL, 2.0, 2.05, 200)
    y_cl, u_cl, _ = _loop(_net(WIDE, "clamp", 0.0), PAPER_MODEL, 2.0, 2.05, 200)
    assert np.max(np.abs(u_bc)) < 10.0
    assert np.array_equal(y_bc, y_cl) and np.array_equal(u_bc, u_cl)


def test_while_saturated_the_command_is_unchanged_and_the_neuron_winds_up_less():
    ctrl_bc, ctrl_cl = _net(WIDE), _net(WIDE, "clamp", 0.0)
    s_bc = ctrl_bc.initial_state(0.0, 0.0, 0.0)
    s_cl = ctrl_cl.initial_state(0.0, 0.0, 0.0)
    saturated = 0
    for y in np.linspace(0.0, 3.0, 40):  # far below the 8 V set-point: the output stays at +10 V
        u_bc, s_bc = ctrl_bc.step(s_bc, 8.0, y)
        u_cl, s_cl = ctrl_cl.step(s_cl, 8.0, y)
        assert u_bc == u_cl == 10.0
        saturated += 1
        assert s_bc.x_i <= s_cl.x_i + 1e-15
    assert saturated == 40 and s_bc.x_i < s_cl.x_i - 0.1


def test_tracking_gain_one_puts_the_output_exactly_on_the_limit():
    w = WIDE.copy()
    net, hidden, v = pidnn_forward(w, 0.8, 0.1, 0.2, 0.0, tracking=(1.0, -1.0, 1.0))
    assert abs(hidden[1]) < 1.0 and v == pytest.approx(1.0, abs=1e-12)


def test_the_controller_file_records_back_calculation_and_leaves_the_papers_network_as_it_was():
    bc = _net(WIDE, beta=0.25)
    data = controller_to_dict(bc, "pidnn-opt", PAPER_MODEL)
    assert data["anti_windup"] == "back-calculation" and data["tracking_gain"] == 0.25
    back = controller_from_dict(data)
    assert back == bc
    clamp = controller_to_dict(_net(WIDE, "clamp", 0.0), "pidnn-opt", PAPER_MODEL)
    assert "anti_windup" not in clamp and "tracking_gain" not in clamp


@pytest.mark.parametrize("kwargs", [dict(anti_windup="back-calculation", tracking_gain=0.0),
                                    dict(anti_windup="back-calculation", tracking_gain=1.5),
                                    dict(anti_windup="clamp", tracking_gain=0.1),
                                    dict(anti_windup="conditional")])
def test_bad_anti_windup_settings_are_refused(kwargs):
    with pytest.raises(ValueError):
        PidnnController(WIDE[:6].reshape(3, 2), WIDE[6:], TS, **kwargs)
