"""A record tiled from one step test (issue 22): the repeat is found, said, and one period is
fitted, so the delay cannot lock onto a whole number of periods."""

import numpy as np
import pytest

from servotune.sysid.identify import identify, input_period
from tests.cli.rig_plants import Plant, step_record

PLANT = Plant(0.946, 0.4425, 0.0325)


@pytest.fixture(scope="module")
def one():
    return step_record(PLANT, 0.01, (1.0, 2.0), 3.0, noise=0.005, seed=1)


@pytest.mark.parametrize("max_delay", [None, 1.0])
def test_a_tiled_record_is_fitted_on_one_period(one, max_delay):
    t, u, y = one
    n = 13
    tiled = identify(np.arange(n * t.size) * 0.01, np.tile(u, n), np.tile(y, n), dead_time_max_s=max_delay)
    single = identify(t, u, y, dead_time_max_s=max_delay)
    assert tiled.model == single.model and tiled.n_samples == t.size
    assert any("repeats every 600 samples" in w and "13 periods" in w for w in tiled.warnings)
    assert tiled.model.dead_time_s == pytest.approx(0.0325, abs=0.005)
    assert tiled.extra["periodic"]["period_samples"] == 600


@pytest.mark.parametrize("u", [np.r_[np.zeros(50), np.ones(50)],                      # one step
                               np.repeat([0.0, 1.0, 2.0, 1.0, 0.0, -1.0], 40),        # a staircase
                               np.random.default_rng(0).standard_normal(400),          # noise
                               np.r_[np.tile(np.r_[np.zeros(30), np.ones(30)], 3), np.ones(7) * 2]])  # almost
def test_inputs_that_do_not_repeat_exactly(u):
    assert input_period(u) is None


def test_input_period_of_a_square_wave():
    assert input_period(np.tile(np.r_[np.zeros(30), np.ones(20)], 4)) == 50
