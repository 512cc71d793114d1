"""The Gauss–Newton step rule of the model-based learning PIDNN (servotune.runtime.learning)."""

import numpy as np
import pytest

from servotune.kernel.model import PAPER_MODEL, FopdtModel
from servotune.kernel.plant import discretise, initial_state, step
from servotune.runtime.controllers import LearningSettings, with_learning
from servotune.runtime.learning import ModelLearningPidnn, gauss_newton_step
from servotune.sysid.closed_loop import simulate_loop
from tests.runtime.learning_loops import network as _network
from tests.runtime.learning_loops import random_plant as _random_plant
from tests.runtime.learning_loops import run_loop

TS = 0.01


def _run(controller, plant: FopdtModel, r: np.ndarray, noise_v: float = 0.0, seed: int = 0):
    """Closed loop; returns (u, the states after each step)."""
    _, u, states = run_loop(controller, plant, r, noise_v, seed)
    return u, states


def _steps(n_seg: int = 150) -> np.ndarray:
    """0 → 1 V, 1 → 2 V after n_seg samples, 2 → 1 V after 2·n_seg, held n_seg more."""
    return np.concatenate([np.full(n_seg, 1.0), np.full(n_seg, 2.0), np.full(n_seg, 1.0)])


def _reduced(h, tie=True):
    p = np.delete(np.eye(9), 3, axis=1)
    p[3, 2] = -1.0
    return p if tie else np.eye(9)


@pytest.mark.parametrize("loss", ["ise", "iae"])
@pytest.mark.parametrize("seed", [11, 12])
def test_first_step_equals_a_finite_difference_gauss_newton_step_on_the_model(seed, loss):
    # On its own model (the plant is the model, no noise), the rule's first step, taken at the
    # second set-point change from the two segments before it, against a Gauss–Newton step
    # computed independently: the Jacobian of e = r − y by central differences of the frozen
    # network's loop (servotune.sysid.closed_loop.simulate_loop), the IRLS weights from the run.
    model = _random_plant(seed)
    net = _network(model)
    r = _steps()
    k_step = 300
    damping = 0.05
    settings = LearningSettings(rate=1.0, error_band_v=0.0, bound_fraction=1e3, loss_limit_v2=1e9,
                                loss_growth=None)
    learner = ModelLearningPidnn(net, model, settings, loss=loss, step_rule="gauss-newton", damping=damping,
                                 trust_radius=1e6)
    _, states = _run(learner, model, r)
    assert states[k_step - 1].updates == 0 and states[k_step].updates == 1
    np.testing.assert_array_equal(states[k_step - 1].weights, net.weights)  # unchanged until the step

    w0 = net.weights
    scale = np.maximum(np.abs(w0), settings.bound_floor)
    y0 = simulate_loop(net, model, r[:k_step])[0]
    e = (r[:k_step] - y0)[1:]  # the samples k = 1 … k_step − 1 the rule learned from
    jac = np.empty((e.size, 9))
    for i in range(9):
        h = 1e-6 * scale[i]
        wp, wm = w0.copy(), w0.copy()
        wp[i] += h
        wm[i] -= h
        dy = (simulate_loop(net.with_weights(wp), model, r[:k_step])[0]
              - simulate_loop(net.with_weights(wm), model, r[:k_step])[0]) / (2 * h)
        jac[:, i] = dy[1:] * scale[i]  # ∂y/∂θ: e(θ + Δ) ≈ e − J·Δ
    c = np.ones(e.size) if loss == "ise" else 1.0 / np.maximum(np.abs(e), 0.005)
    p = _reduced(None)
    jr = jac @ p
    hess = jr.T @ (c[:, None] * jr)
    grad = jr.T @ (c * e)
    # A weight the segments do not excite (a zero column) gets the rule's floor of curvature.
    diag = np.maximum(np.diag(hess), 1e-12 * np.diag(hess).max())
    delta = np.linalg.solve(hess + damping * np.diag(diag), grad)
    expected = w0 + scale * (p @ delta)
    np.testing.assert_allclose(states[k_step].weights, expected, rtol=1e-5, atol=1e-8 * np.max(np.abs(w0)))
    assert not np.allclose(expected, w0, rtol=1e-3)  # a step that moves


def test_rate_zero_is_the_frozen_network_bit_for_bit():
    plant = _random_plant(13)
    net = _network(PAPER_MODEL)
    r = np.tile(_steps(100), 3)
    learner = ModelLearningPidnn(net, PAPER_MODEL, LearningSettings(rate=0.0, error_band_v=0.0),
                                 step_rule="gauss-newton")
    u_learn, states = _run(learner, plant, r, 0.005, seed=5)
    u_frozen, _ = _run(net, plant, r, 0.005, seed=5)
    np.testing.assert_array_equal(u_learn, u_frozen)
    assert states[-1].updates > 3  # it did take its (zero) steps
    np.testing.assert_array_equal(states[-1].weights, net.weights)


def test_weights_stay_in_the_box_and_the_integral_row_stays_tied():
    plant = FopdtModel(PAPER_MODEL.gain * 1.2, PAPER_MODEL.time_constant_s * 0.8, PAPER_MODEL.dead_time_s * 1.3)
    net = _network(PAPER_MODEL)
    settings = LearningSettings(rate=1.0, error_band_v=0.0, loss_growth=None, loss_limit_v2=1e9,
                                bound_fraction=0.2)
    learner = ModelLearningPidnn(net, PAPER_MODEL, settings, step_rule="gauss-newton", trust_radius=1.0)
    _, states = _run(learner, plant, np.tile(_steps(200), 3), 0.005)
    lo, hi = learner.weight_bounds
    w = np.array([st.weights for st in states])
    assert states[-1].updates >= 5
    assert np.all(w >= lo - 1e-15) and np.all(w <= hi + 1e-15)
    np.testing.assert_allclose(w[:, 2], -w[:, 3], rtol=1e-12)
    assert np.any(np.isclose(w[-1], lo) | np.isclose(w[-1], hi))  # the box bound
    # Weights change only at set-point changes.
    changed = np.flatnonzero(np.any(np.diff(w, axis=0) != 0.0, axis=1)) + 1
    r = np.tile(_steps(200), 3)
    assert changed.size and np.all(r[changed] != r[changed - 1])


def test_trust_radius_limits_each_step():
    plant = FopdtModel(PAPER_MODEL.gain * 1.2, PAPER_MODEL.time_constant_s * 0.8, PAPER_MODEL.dead_time_s * 1.3)
    net = _network(PAPER_MODEL)
    settings = LearningSettings(rate=1.0, error_band_v=0.0, loss_growth=None, loss_limit_v2=1e9,
                                bound_fraction=10.0)
    learner = ModelLearningPidnn(net, PAPER_MODEL, settings, step_rule="gauss-newton", trust_radius=0.03)
    _, states = _run(learner, plant, np.tile(_steps(200), 3), 0.005)
    scale = np.maximum(np.abs(net.weights), settings.bound_floor)
    theta = np.array([st.weights for st in states]) / scale
    assert np.max(np.abs(np.diff(theta, axis=0))) <= 0.03 * (1 + 1e-9)
    assert np.max(np.abs(np.diff(theta, axis=0))) >= 0.03 * (1 - 1e-9)  # and it is reached


def test_fall_back_restores_the_initial_weights_and_stops_learning():
    net = _network(PAPER_MODEL)
    settings = LearningSettings(rate=1.0, error_band_v=0.0, loss_limit_v2=2e-3)
    learner = ModelLearningPidnn(net, PAPER_MODEL, settings, step_rule="gauss-newton", trust_radius=1.0)
    _, states = _run(learner, FopdtModel(1.3, 0.3, 0.05), np.tile(_steps(200), 3), 0.005)
    events = [k for k, st in enumerate(states) if st.event]
    assert len(events) == 1 and "fall-back" in states[events[0]].event
    assert states[events[0]].updates >= 1  # it had learned (the fall-back needs moved weights)
    after = states[events[0]:]
    assert all(not st.active and st.updates == states[events[0]].updates for st in after)
    for st in after:
        np.testing.assert_array_equal(st.weights, net.weights)


@pytest.mark.parametrize("seed", range(4))
def test_gauss_newton_step_solves_the_damped_normal_equations_inside_the_box(seed):
    # Independent check on random data: unconstrained, the step is the solution of the damped
    # normal equations on the tied coordinates; with a box, every free coordinate satisfies them
    # with the held ones fixed at their faces, and the result is inside the box and the radius.
    rng = np.random.default_rng(seed)
    s = rng.standard_normal((40, 9))
    h = s.T @ s
    b = rng.standard_normal(9) * 5
    theta = rng.standard_normal(9)
    theta[3] = -theta[2]
    wide = gauss_newton_step(h, b, theta, theta - 1e9, theta + 1e9, rate=0.7, damping=0.1, trust_radius=1e9)
    p = _reduced(None)
    hr = p.T @ h @ p
    expected = p @ np.linalg.solve(hr + 0.1 * np.diag(np.diag(hr)), 0.7 * p.T @ (b - h @ theta))
    np.testing.assert_allclose(wide, expected, rtol=1e-10, atol=1e-12)
    assert wide[3] == -wide[2]

    lo, hi = theta - 0.3 * np.abs(expected).max(), theta + 0.3 * np.abs(expected).max()
    lo[3], hi[3] = -hi[2], -lo[2]
    d = gauss_newton_step(h, b, theta, lo, hi, rate=0.7, damping=0.1, trust_radius=0.2)
    assert np.all(theta + d >= lo - 1e-12) and np.all(theta + d <= hi + 1e-12)
    assert np.all(np.abs(d) <= 0.2 + 1e-12)
    dr = np.delete(d, 3)
    lo_r, hi_r = np.maximum(np.delete(lo - theta, 3), -0.2), np.minimum(np.delete(hi - theta, 3), 0.2)
    held = np.isclose(dr, lo_r, atol=1e-12) | np.isclose(dr, hi_r, atol=1e-12)
    assert held.any()
    a = hr + 0.1 * np.diag(np.diag(hr))
    resid = a @ dr - 0.7 * p.T @ (b - h @ theta)
    np.testing.assert_allclose(resid[~held], 0.0, atol=1e-9 * np.abs(a).max())
    assert not np.any(gauss_newton_step(h, b, theta, lo, hi, rate=0.0))


def test_bad_settings_are_refused():
    net = _network(PAPER_MODEL)
    with pytest.raises(ValueError, match="step_rule must be one of"):
        ModelLearningPidnn(net, PAPER_MODEL, step_rule="newton")
    with pytest.raises(ValueError, match="segments_per_step"):
        ModelLearningPidnn(net, PAPER_MODEL, step_rule="gauss-newton", segments_per_step=0)
    with pytest.raises(ValueError, match="trust_radius"):
        ModelLearningPidnn(net, PAPER_MODEL, step_rule="gauss-newton", trust_radius=-1.0)
    with pytest.raises(ValueError, match="segment_guard"):
        ModelLearningPidnn(net, PAPER_MODEL, step_rule="gauss-newton", segment_guard=True)


@pytest.mark.slow
@pytest.mark.parametrize("factors, most", [((1.2, 0.8, 1.3), 0.70), ((1.2, 1.2, 1.3), 1.02)],
                         ids=["K+T-L+ at least 30 % below", "K+T+L+ at most 2 % worse"])
def test_corner_plants_end_to_end(factors, most):
    # What bench/learning.py measures on two corners: the optimised design for the paper's model,
    # the Gauss–Newton rule with the paper model's sensitivities (default trust and damping), the IAE of the
    # last of 5 repetitions of the profile at 1 RPM noise against the frozen network's.
    from tests.designs import paper_pidnn

    net = paper_pidnn()[0].controller
    a, b, c = factors
    plant = FopdtModel(PAPER_MODEL.gain * a, PAPER_MODEL.time_constant_s * b, PAPER_MODEL.dead_time_s * c)
    changes = [np.full(500, 1.0)]
    for _ in range(5):
        changes += [np.full(500, 2.0), np.full(1000, 1.0)]
    r = np.concatenate(changes)[:7500]

    def last_iae(ctrl):
        p = discretise(plant, TS)
        ps = initial_state(p)
        cs = ctrl.initial_state()
        rng = np.random.default_rng(21)
        e = np.empty(r.size)
        for k in range(r.size):
            e[k] = r[k] - ps.y
            u, cs = ctrl.step(cs, float(r[k]), ps.y + 0.005 * rng.standard_normal())
            ps = step(p, ps, u)
        return float(np.sum(np.abs(e[-1500:])) * TS)

    learner = ModelLearningPidnn(net, PAPER_MODEL, LearningSettings(rate=1.0, error_band_v=0.0),
                                 step_rule="gauss-newton")
    frozen, learned = last_iae(net), last_iae(learner)
    assert learned <= most * frozen, (learned, frozen)


def test_settings_choose_the_step_rule():
    net = _network(PAPER_MODEL)
    assert with_learning(net, LearningSettings(rule="model"), PAPER_MODEL).step_rule == "nlms"
    gn = with_learning(net, LearningSettings(rule="model", model_step_rule="gauss-newton"), PAPER_MODEL)
    assert isinstance(gn, ModelLearningPidnn) and gn.step_rule == "gauss-newton"
    with pytest.raises(ValueError, match="model_step_rule must be one of"):
        LearningSettings(model_step_rule="lbfgs")
