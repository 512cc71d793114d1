"""The closed-loop fit's input-offset stage: a motor's dead band is an offset, not a lower K."""

import numpy as np
import pytest

from servotune.autotune import AutotuneSettings
from servotune.kernel.model import PAPER_MODEL
from servotune.kernel.motor import DEFAULT_MOTOR, MotorPlant, random_motor
from servotune.kernel.pid import PidController
from servotune.kernel.plant import FopdtPlant
from servotune.kernel.simulate import run_plant_loop
from servotune.sysid.closed_loop import INPUT_OFFSET_EVIDENCE, fit_closed_loop

TS = 0.01
KUHN = (1.0571, 3.3719, 0.083853)


def closed_loop_log(plant, seed):
    pid = PidController.from_ideal(*KUHN, sample_time_s=TS)
    profile = AutotuneSettings(setpoint_rpm=200.0).profile()
    t, r = profile.time_s(TS), profile.reference_v(TS)
    noise = 0.5 / 200 * np.random.default_rng(seed).standard_normal(t.size)
    y, u, y_meas = np.empty(t.size), np.empty(t.size), np.empty(t.size)
    run_plant_loop(pid, plant, r, np.zeros(t.size), noise, -10.0, 10.0, 0.0, 0.0, y, u, y_meas)
    return pid, t, r, y_meas, u


@pytest.mark.parametrize("motor", [DEFAULT_MOTOR, random_motor(4), random_motor(9)],
                         ids=["default", "random4", "random9"])
def test_the_offset_stage_puts_the_dead_band_in_d_and_recovers_the_moving_gain(motor):
    pid, t, r, y, u = closed_loop_log(MotorPlant(motor, TS), seed=1)
    fit = fit_closed_loop(t, r, y, pid, u_v=u, start=PAPER_MODEL, noise_draws=8)
    assert fit.input_offset_statistic > INPUT_OFFSET_EVIDENCE
    assert fit.model.gain == pytest.approx(motor.moving_gain, rel=0.02)
    # forward motion: the offset is minus the dead band's forward edge
    assert fit.input_offset_v == pytest.approx(-motor.dead_band_v()[1], abs=0.02)
    without = fit_closed_loop(t, r, y, pid, u_v=u, start=PAPER_MODEL, noise_draws=8, input_offset="off")
    assert without.model.gain < 0.95 * motor.moving_gain  # what the FOPDT alone makes of the band
    lo, hi = without.ci95["K"]
    assert not lo <= motor.moving_gain <= hi


def test_an_fopdt_loop_keeps_the_three_parameter_fit():
    pid, t, r, y, u = closed_loop_log(FopdtPlant(PAPER_MODEL, TS), seed=2)
    fit = fit_closed_loop(t, r, y, pid, u_v=u, start=PAPER_MODEL, noise_draws=8)
    assert fit.input_offset_statistic < INPUT_OFFSET_EVIDENCE
    assert fit.input_offset_v == 0.0 and fit.input_offset_std_v is None
    assert fit.model.gain == pytest.approx(PAPER_MODEL.gain, rel=0.01)


def test_an_unknown_offset_mode_is_refused():
    pid, t, r, y, u = closed_loop_log(FopdtPlant(PAPER_MODEL, TS), seed=3)
    with pytest.raises(ValueError, match="input_offset"):
        fit_closed_loop(t, r, y, pid, u_v=u, input_offset="maybe")
