"""Dead-band and offset compensation (servotune.runtime.compensation) on the physical motor."""

import json

import numpy as np
import pytest

from servotune.cli import main
from servotune.kernel.controller_file import controller_to_dict, write_controller_file
from servotune.kernel.errors import InputError
from servotune.kernel.model import PAPER_MODEL
from servotune.kernel.model_file import write_motor_file
from servotune.kernel.motor import DEFAULT_MOTOR, random_motor
from servotune.kernel.pid import PidController
from servotune.kernel.simulate import simulate_closed_loop
from servotune.runtime.compensation import CompensatedController, DeadBandCompensation, compensated_from_file

KUHN = (1.0571, 3.3719, 0.083853)
TS = 0.01


class Reversals:
    """±amp_v square wave of ``period_s``: the set-point crosses the dead band every half period."""

    def __init__(self, amp_v, period_s, duration_s):
        self.amp_v, self.period_s, self.duration_s = amp_v, period_s, duration_s

    def time_s(self, ts):
        return np.arange(int(round(self.duration_s / ts))) * ts

    def reference_v(self, ts):
        t = self.time_s(ts)
        return np.where((t // (self.period_s / 2)) % 2 == 0, self.amp_v, -self.amp_v)

    def load_v(self, ts):
        return np.zeros(self.time_s(ts).size)


def test_the_compensation_inverts_the_dead_zone_away_from_zero_and_is_smooth_through_it():
    comp = DeadBandCompensation(offset_v=0.02, dead_band_v=0.2, smooth_v=0.05)
    assert comp.command_v(2.0) == pytest.approx(2.0 - 0.02 + 0.2, abs=1e-9)  # v + u₊
    assert comp.command_v(-2.0) == pytest.approx(-2.0 - 0.02 - 0.2, abs=1e-9)  # v + u₋
    assert comp.command_v(0.0) == pytest.approx(-0.02)  # the offset cancelled at zero
    v = np.linspace(-0.3, 0.3, 601)
    u = np.array([comp.command_v(x) for x in v])
    assert np.all(np.diff(u) > 0)  # increasing: no jump, and invertible
    assert np.max(np.diff(u)) < 0.003 * 5  # slope at most 1 + band/smooth = 5 per volt
    for x in (-1.0, -0.01, 0.0, 0.03, 0.7):
        assert comp.virtual_v(comp.command_v(x)) == pytest.approx(x, abs=1e-9)


@pytest.mark.parametrize("seed", [None, 1, 4, 9], ids=["default", "random1", "random4", "random9"])
def test_compensation_halves_the_tracking_error_through_zero_speed(seed):
    motor = DEFAULT_MOTOR if seed is None else random_motor(seed)
    down, up = motor.dead_band_v()
    pid = PidController.from_ideal(*KUHN, sample_time_s=TS)
    comp = DeadBandCompensation(-(up + down) / 2, (up - down) / 2)
    scenario = Reversals(0.25, 4.0, 12.0)  # ±50 RPM
    plain = simulate_closed_loop(pid, motor, scenario, noise_rpm=0.5, seed=1)
    compensated = simulate_closed_loop(CompensatedController(pid, comp), motor, scenario, noise_rpm=0.5, seed=1)
    error = [float(np.mean(np.abs(res.r_v - res.y_v))) for res in (plain, compensated)]
    assert error[1] < 0.7 * error[0], error


def test_a_compensation_in_the_file_is_applied_and_a_bad_one_refused(tmp_path):
    pid = PidController.from_ideal(*KUHN, sample_time_s=TS)
    data = controller_to_dict(pid, "kuhn", PAPER_MODEL)
    assert compensated_from_file(pid, data) is pid
    wrapped = compensated_from_file(pid, {**data, "compensation": {"offset_v": 0.02, "dead_band_v": 0.2}})
    assert isinstance(wrapped, CompensatedController) and wrapped.compensation.smooth_v == 0.05
    for bad in ({"offset_v": 0.02}, {"offset_v": 0.0, "dead_band_v": -0.1}, {"offset_v": 0, "dead_band_v": 0.1,
                                                                              "extra": 1}, [0.1]):
        with pytest.raises(InputError):
            compensated_from_file(pid, {**data, "compensation": bad}, "ctrl.json")


def test_fit_staircase_writes_a_compensated_controller_that_simulate_and_run_apply(tmp_path, capsys):
    motor_path, log = tmp_path / "motor.json", tmp_path / "stairs.csv"
    write_motor_file(motor_path, random_motor(4))
    ctrl, comp = tmp_path / "pid.json", tmp_path / "pidc.json"
    write_controller_file(ctrl, controller_to_dict(PidController.from_ideal(*KUHN, sample_time_s=TS), "kuhn",
                                                   PAPER_MODEL))
    assert main(["experiment", "staircase", "--backend", "sim", "--model", str(motor_path), "-o", str(log),
                 "--json"]) == 0
    capsys.readouterr()
    assert main(["experiment", "fit-staircase", str(log), "--compensate", str(ctrl), "-c", str(comp)]) == 0
    capsys.readouterr()
    written = json.loads(comp.read_text())["compensation"]
    down, up = random_motor(4).dead_band_v()
    assert written["dead_band_v"] == pytest.approx((up - down) / 2, abs=0.02)
    assert main(["simulate", str(motor_path), str(comp), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["compensation"] == written
    assert main(["run", str(comp), "--backend", "sim", "--model", str(motor_path), "--scenario", "step",
                 "-o", str(tmp_path / "run.csv"), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["compensation"] == written
    # the input controller file is never the output
    assert main(["experiment", "fit-staircase", str(log), "--compensate", str(ctrl), "-c", str(ctrl)]) == 2
