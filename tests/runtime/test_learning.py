"""The model-based online learning rule (servotune.runtime.learning)."""

import numpy as np
import pytest

from servotune.kernel.errors import InputError
from servotune.kernel.model import PAPER_MODEL, FopdtModel
from servotune.kernel.scenarios import Scenario
from servotune.runtime.controllers import LearningPidnn, LearningSettings, with_learning
from servotune.runtime.learning import ModelLearningPidnn
from servotune.sysid.closed_loop import simulate_loop
from tests.runtime.learning_loops import network as _network
from tests.runtime.learning_loops import random_plant as _random_plant
from tests.runtime.learning_loops import run_loop

TS = 0.01


def _run(controller, plant: FopdtModel, r: np.ndarray, noise_v: float = 0.0, seed: int = 0):
    """Closed loop; returns (e = r − y, the states after each step)."""
    e, _, states = run_loop(controller, plant, r, noise_v, seed)
    return e, states


def _profile(reps: int) -> np.ndarray:
    changes = [(0.0, 200.0)]
    for i in range(reps):
        changes += [(15.0 * i + 5.0, 400.0), (15.0 * i + 10.0, 200.0)]
    return Scenario("reps", 15.0 * reps, tuple(changes)).reference_v(TS)


@pytest.mark.parametrize("seed", [1, 2])
def test_sensitivities_equal_finite_differences_of_the_model_loop(seed):
    # The recurrent sensitivities s_y = dy/dw against central differences of the frozen
    # network's loop on the same model (servotune.sysid.closed_loop.simulate_loop), every weight.
    model = _random_plant(seed)
    net = _network(PAPER_MODEL)
    r = _profile(1)[:400]
    learner = ModelLearningPidnn(net, model, LearningSettings(rate=0.0, error_band_v=0.0))
    _, states = _run(learner, model, r)
    s_y = np.array([st.s_y for st in states[:-1]])  # s_y after step k is dy[k+1]/dw
    w0 = net.weights
    for i in range(9):
        h = 1e-6 * max(abs(w0[i]), 1e-3)
        wp, wm = w0.copy(), w0.copy()
        wp[i] += h
        wm[i] -= h
        fd = (simulate_loop(net.with_weights(wp), model, r)[0]
              - simulate_loop(net.with_weights(wm), model, r)[0]) / (2 * h)
        np.testing.assert_allclose(s_y[:, i], fd[1:], atol=1e-6 * np.max(np.abs(fd)) + 1e-12)


def test_rate_zero_is_the_frozen_network():
    plant = _random_plant(3)
    net = _network(PAPER_MODEL)
    r = _profile(1)[:600]
    learner = ModelLearningPidnn(net, PAPER_MODEL, LearningSettings(rate=0.0))
    e_learn, _ = _run(learner, plant, r, 0.005, seed=4)
    e_frozen, _ = _run(net, plant, r, 0.005, seed=4)
    # Float-for-float the same forward pass, up to the order of the additions.
    np.testing.assert_allclose(e_learn, e_frozen, rtol=0, atol=1e-12)


def test_weights_stay_in_the_box_and_the_integral_row_stays_tied():
    plant = FopdtModel(PAPER_MODEL.gain * 1.2, PAPER_MODEL.time_constant_s * 0.8, PAPER_MODEL.dead_time_s * 1.3)
    net = _network(PAPER_MODEL)
    learner = ModelLearningPidnn(net, PAPER_MODEL, LearningSettings(rate=1.9, error_band_v=0.0, loss_growth=None,
                                                                   bound_fraction=0.2))
    _, states = _run(learner, plant, _profile(1), 0.005)
    lo, hi = learner.weight_bounds
    w = np.array([st.weights for st in states])
    assert states[-1].updates > 100
    assert np.all(w >= lo - 1e-15) and np.all(w <= hi + 1e-15)
    np.testing.assert_allclose(w[:, 2], -w[:, 3], rtol=1e-12)
    assert not np.allclose(w[-1], net.weights)  # it did learn


def test_fall_back_restores_the_initial_weights():
    net = _network(PAPER_MODEL)
    learner = ModelLearningPidnn(net, PAPER_MODEL, LearningSettings(rate=1.0, error_band_v=0.0,
                                                                   loss_limit_v2=1e-4))
    _, states = _run(learner, FopdtModel(1.1, 0.4, 0.04), _profile(1), 0.005)
    events = [st.event for st in states if st.event]
    assert len(events) == 1 and "fall-back" in events[0]
    assert states[-1].fallbacks == 1 and not states[-1].active
    np.testing.assert_array_equal(states[-1].weights, net.weights)


def test_learning_reduces_the_iae_on_a_mismatched_plant_shu_does_not():
    # The Kuhn network of the paper's model on K +20 %, T −20 %, L +30 %: it rings. IAE of the
    # last of three repetitions of the profile, 1 RPM noise.
    plant = FopdtModel(PAPER_MODEL.gain * 1.2, PAPER_MODEL.time_constant_s * 0.8, PAPER_MODEL.dead_time_s * 1.3)
    net = _network(PAPER_MODEL)
    r = _profile(3)
    last = slice(r.size - 1500, r.size)

    def last_iae(ctrl):
        return float(np.sum(np.abs(_run(ctrl, plant, r, 0.005, seed=7)[0][last])) * TS)

    frozen = last_iae(net)
    model = last_iae(ModelLearningPidnn(net, PAPER_MODEL, LearningSettings(rate=0.5, error_band_v=0.0)))
    shu = last_iae(LearningPidnn(net, LearningSettings()))
    assert model < 0.9 * frozen, (model, frozen)
    assert abs(shu / frozen - 1.0) < 0.05, (shu, frozen)


def test_settings_choose_the_rule():
    net = _network(PAPER_MODEL)
    assert isinstance(with_learning(net, LearningSettings()), LearningPidnn)
    assert isinstance(with_learning(net, LearningSettings(rule="model"), PAPER_MODEL), ModelLearningPidnn)
    with pytest.raises(InputError, match="needs the plant model"):
        with_learning(net, LearningSettings(rule="model"))
    with pytest.raises(ValueError, match="rule must be one of"):
        LearningSettings(rule="hebb")
    with pytest.raises(ValueError, match="loss must be one of"):
        ModelLearningPidnn(net, PAPER_MODEL, loss="max")


def test_segment_guard_rejects_a_worse_segment_and_halves_the_rate():
    # A high rate makes some segment worse than the last of its kind (at 1.9 the weights sit on
    # the box and nothing changes any more).
    plant = FopdtModel(PAPER_MODEL.gain * 0.8, PAPER_MODEL.time_constant_s * 1.2, PAPER_MODEL.dead_time_s * 1.3)
    net = _network(PAPER_MODEL)
    settings = LearningSettings(rate=1.0, error_band_v=0.0, loss_growth=None)
    _, states = _run(ModelLearningPidnn(net, plant, settings, segment_guard=True), plant, _profile(3), 0.005)
    final = states[-1]
    assert final.rejections >= 1
    assert final.rate_scale == 0.5 ** final.rejections
    # Each rejection puts back weights that started an earlier segment.
    starts = [tuple(st.seg_weights) for st in states]
    for k in range(1, len(states)):
        if states[k].rejections > states[k - 1].rejections:
            assert tuple(states[k].weights) in set(starts[:k])
    _, unguarded = _run(ModelLearningPidnn(net, plant, settings), plant, _profile(3), 0.005)
    assert unguarded[-1].rejections == 0 and unguarded[-1].rate_scale == 1.0


@pytest.mark.slow
def test_corner_plants_from_the_optimised_design_never_worse_than_frozen():
    # What bench/learning.py measures, as a check: the model rule (paper model's sensitivities)
    # is never more than 2 % worse than frozen on the last of 5 repetitions, and Shu's within 2 %.
    # (The issue's ≥ 30 % reduction is not reached; see the README.)
    import itertools

    from tests.designs import paper_pidnn

    net = paper_pidnn()[0].controller  # optimise_pidnn(PAPER_MODEL), once per test run
    r = _profile(5)
    last = slice(r.size - 1500, r.size)
    for a, b, c in itertools.product((0.8, 1.2), (0.8, 1.2), (0.7, 1.3)):
        plant = FopdtModel(PAPER_MODEL.gain * a, PAPER_MODEL.time_constant_s * b, PAPER_MODEL.dead_time_s * c)

        def last_iae(ctrl, plant=plant):
            return float(np.sum(np.abs(_run(ctrl, plant, r, 0.005, seed=3)[0][last])) * TS)

        frozen = last_iae(net)
        model = last_iae(ModelLearningPidnn(net, PAPER_MODEL, LearningSettings(rate=0.5, error_band_v=0.0)))
        shu = last_iae(LearningPidnn(net, LearningSettings()))
        assert model <= 1.02 * frozen, (a, b, c, model, frozen)
        assert abs(shu / frozen - 1.0) <= 0.02, (a, b, c, shu, frozen)
