"""The physical motor behind the CLI: staircase record and fit, simulate and run on a motor file."""

import json

import pytest

from servotune.cli import main
from servotune.kernel.controller_file import controller_to_dict, write_controller_file
from servotune.kernel.model import PAPER_MODEL
from servotune.kernel.model_file import write_motor_file
from servotune.kernel.motor import random_motor
from servotune.kernel.pid import PidController

KUHN = (1.0571, 3.3719, 0.083853)


@pytest.fixture
def motor_file(tmp_path):
    path = tmp_path / "motor.json"
    write_motor_file(path, random_motor(11))
    return path


def test_the_staircase_records_and_fits_the_dead_band_and_offset(motor_file, tmp_path, capsys):
    log, png = tmp_path / "stairs.csv", tmp_path / "stairs.png"
    rc = main(["experiment", "staircase", "--backend", "sim", "--model", str(motor_file), "--noise", "0.5",
               "-o", str(log), "--plot", str(png), "--json"])
    out = json.loads(capsys.readouterr().out)
    assert rc == 0 and log.exists() and png.stat().st_size > 10_000
    motor = random_motor(11)
    curve = out["static_curve"]
    assert curve["dead_band_v"] == pytest.approx(motor.coulomb_friction_v, abs=0.02)
    assert curve["offset_v"] == pytest.approx(motor.drive_offset_v, abs=0.02)
    # the log alone gives the same fit
    assert main(["experiment", "fit-staircase", str(log), "--json"]) == 0
    again = json.loads(capsys.readouterr().out)
    assert again["dead_band_v"] == pytest.approx(curve["dead_band_v"], abs=1e-9)


@pytest.mark.parametrize("args, match", [
    (["--levels", "0,a"], "comma-separated"),
    (["--levels", "0,20"], "within"),
    (["--hold", "0.05"], "at least 20 samples"),
], ids=["not-a-number", "out-of-range", "short-hold"])
def test_bad_staircase_options_are_one_error_line(motor_file, tmp_path, capsys, args, match):
    log = tmp_path / "s.csv"
    rc = main(["experiment", "staircase", "--backend", "sim", "--model", str(motor_file), "-o", str(log), *args])
    err = capsys.readouterr().err
    assert rc == 2 and err.startswith("error: ") and match in err and err.count("\n") == 1
    assert not log.exists()


def test_simulate_and_run_take_a_motor_file(motor_file, tmp_path, capsys):
    ctrl = tmp_path / "pid.json"
    write_controller_file(ctrl, controller_to_dict(PidController(*KUHN), "kuhn", PAPER_MODEL, form="ideal"))
    assert main(["simulate", str(motor_file), str(ctrl), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["plant"] == "ce110-motor"
    assert out["segments"][0]["overshoot_percent"] >= 0.0
    log = tmp_path / "run.csv"
    assert main(["run", str(ctrl), "--backend", "sim", "--model", str(motor_file), "--scenario", "step",
                 "-o", str(log), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["ended"] == "completed" and log.exists()


def test_a_dead_tacho_still_stops_the_staircase_at_zero_volts():
    from servotune.kernel.model import PAPER_MODEL
    from servotune.kernel.plant import FopdtPlant
    from servotune.runtime.backends import SimBackend
    from servotune.runtime.experiment import StaircaseExperiment, run_step_experiment

    class Unplugged(FopdtPlant):
        def measure(self, state, noise_v=0.0):
            return 0.0012 + noise_v  # the ADC's offset, whatever the motor does

    backend = SimBackend(Unplugged(PAPER_MODEL, 0.01), 0.01, noise_rpm=0.5)
    result = run_step_experiment(StaircaseExperiment(), backend)
    assert result.ended != "completed" and "sensor not responding" in result.reason
    # caught on the first level at 1.5 V (from 12 s), within its first 1 s
    assert 12.0 < result.t_s[-1] < 13.2
    assert backend.writes[-1] == 0.0


def test_the_staircase_check_does_not_trip_on_random_motors_in_their_dead_band():
    from servotune.kernel.motor import MotorPlant
    from servotune.runtime.backends import SimBackend
    from servotune.runtime.experiment import StaircaseExperiment, run_step_experiment

    for seed in (1, 4, 9, 13):  # the largest friction among the seeds 1-20 (up to 0.38 V)
        result = run_step_experiment(StaircaseExperiment(), SimBackend(MotorPlant(random_motor(seed), 0.01), 0.01,
                                                                       noise_rpm=0.5))
        assert result.ended == "completed", (seed, result.reason)
