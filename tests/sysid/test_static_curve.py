"""The static-curve fit (servotune.sysid.static_curve) on seeded random physical motors."""

import dataclasses

import numpy as np
import pytest

from servotune.kernel.errors import InputError
from servotune.kernel.model import PAPER_MODEL
from servotune.kernel.motor import DEFAULT_MOTOR, MotorPlant, random_motor
from servotune.kernel.plant import FopdtPlant
from servotune.kernel.simulate import simulate_open_loop
from servotune.runtime.experiment import StaircaseExperiment
from servotune.sysid.identify import identify
from servotune.sysid.static_curve import dead_band_start, fit_static_curve

TS = 0.01
SEEDS = list(range(1, 9))


def staircase(motor, noise_rpm=0.5, seed=0, **kwargs):
    u = StaircaseExperiment(**kwargs).input_v()
    _, y = simulate_open_loop(MotorPlant(motor, TS), u, u0_v=u[0], noise_rpm=noise_rpm, seed=seed)
    return np.arange(u.size) * TS, u, y


@pytest.mark.parametrize("seed", SEEDS, ids=[f"random{s}" for s in SEEDS])
def test_the_fit_recovers_dead_band_and_offset_within_20_mv_on_random_motors(seed):
    motor = random_motor(seed)
    curve = fit_static_curve(*staircase(motor, seed=seed))
    down, up = motor.dead_band_v()
    assert curve.zero_up_v == pytest.approx(up, abs=0.02)
    assert curve.zero_down_v == pytest.approx(down, abs=0.02)
    assert curve.dead_band_v == pytest.approx(motor.coulomb_friction_v, abs=0.02)
    assert curve.offset_v == pytest.approx(motor.drive_offset_v, abs=0.02)
    assert curve.gain == pytest.approx(motor.moving_gain, rel=0.01)
    # the intervals hold the truth (the 95 % claim, on every seed here)
    for key, truth in (("dead_band_v", motor.coulomb_friction_v), ("offset_v", motor.drive_offset_v)):
        lo, hi = curve.ci95[key]
        assert lo <= truth <= hi, (key, truth, curve.ci95[key])
    assert not curve.warnings


def test_the_breakaway_is_bracketed_by_levels_from_rest():
    motor = dataclasses.replace(DEFAULT_MOTOR, coulomb_friction_v=0.3, static_friction_v=0.38, drive_offset_v=0.0)
    curve = fit_static_curve(*staircase(motor, levels_v=(0.0, 0.2, 0.35, 0.0, 0.45, 1.0, 2.0, 0.0, -0.45, -1.0,
                                                          -2.0, 0.0)))
    stuck, moved = curve.breakaway_up_v
    assert stuck == pytest.approx(0.35)  # above the Coulomb friction, but below the static: stuck from rest
    assert moved == pytest.approx(0.45)
    assert curve.dead_band_v == pytest.approx(0.3, abs=0.01)


def test_an_fopdt_has_no_dead_band_and_no_offset():
    u = StaircaseExperiment().input_v()
    _, y = simulate_open_loop(FopdtPlant(PAPER_MODEL, TS), u, noise_rpm=0.5, seed=1)
    curve = fit_static_curve(np.arange(u.size) * TS, u, y)
    assert abs(curve.dead_band_v) < 0.005 and abs(curve.offset_v) < 0.005
    assert curve.gain == pytest.approx(PAPER_MODEL.gain, rel=0.005)


def test_short_holds_are_said_and_a_record_with_too_few_levels_is_refused():
    t, u, y = staircase(DEFAULT_MOTOR, hold_s=0.4)  # < 1 T: nothing settles
    curve = None
    try:
        curve = fit_static_curve(t, u, y)
    except InputError:
        pass
    assert curve is None or any("not settled" in w for w in curve.warnings)
    t, u, y = staircase(DEFAULT_MOTOR, levels_v=(1.0, 2.0))
    with pytest.raises(InputError, match="three or more settled moving levels"):
        fit_static_curve(t, u, y)


def test_a_step_from_rest_warns_of_the_dead_band_and_one_between_moving_levels_does_not():
    plant = MotorPlant(DEFAULT_MOTOR, TS)
    t = np.arange(600) * TS
    for lo, hi, warned in ((0.0, 1.0, True), (1.0, 2.0, False), (0.1, 1.0, True)):
        u = np.where(t >= 1.0, hi, lo)
        _, y = simulate_open_loop(plant, u, u0_v=lo, noise_rpm=0.5, seed=2)
        assert (dead_band_start(t, u, y) is not None) is warned, (lo, hi)
        assert any("dead band" in w for w in identify(t, u, y).warnings) is warned
