"""A tacho lag is found when it is there: the P2D fit of a step of the physical motor."""

import dataclasses

import numpy as np
import pytest

from servotune.kernel.motor import DEFAULT_MOTOR, MotorPlant
from servotune.kernel.simulate import simulate_open_loop
from servotune.sysid.identify_p2d import identify_p2d

TS = 0.01


def step(motor, seed=0):
    t = np.arange(600) * TS
    u = np.where(t >= 1.0, 2.0, 1.0)
    _, y = simulate_open_loop(MotorPlant(motor, TS), u, noise_rpm=0.5, seed=seed)
    return t, u, y


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_30_ms_tacho_filter_is_found_as_a_significant_second_lag(seed):
    motor = dataclasses.replace(DEFAULT_MOTOR, tacho_filter_s=0.03, ripple_fraction=0.0)
    report, _ = identify_p2d(*step(motor, seed))
    assert report["p2d"]["second_lag"]["significant"]
    lo, hi = report["p2d"]["ci95"]["T2"]
    assert lo - 0.005 <= 0.03 <= hi + 0.005  # the filter, within its interval (and the 0.4 ms armature lag)
    assert report["p2d"]["T1"] == pytest.approx(0.4425, rel=0.01)


def test_without_a_filter_there_is_no_significant_second_lag():
    motor = dataclasses.replace(DEFAULT_MOTOR, tacho_filter_s=0.0, ripple_fraction=0.0)
    report, _ = identify_p2d(*step(motor))
    assert not report["p2d"]["second_lag"]["significant"]
