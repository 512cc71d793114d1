"""``servotune run`` and ``servotune experiment step``: the CLI contract, errors, SIGINT, round trip."""

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from servotune.cli import main
from servotune.design.metrics import response_metrics
from servotune.kernel.controller_file import controller_to_dict, write_controller_file
from servotune.kernel.model import PAPER_MODEL, FopdtModel
from servotune.kernel.model_file import write_model_file
from servotune.kernel.pid import PidController
from servotune.kernel.pidnn import PidnnController
from servotune.kernel.scenarios import make_scenario
from servotune.kernel.simulate import simulate_closed_loop
from servotune.runtime.log import read_log

ROOT = Path(__file__).resolve().parents[2]
KUHN = (1.0571, 3.3719, 0.083853)
OTHER_MODEL = FopdtModel(1.5, 0.15, 0.02)


@pytest.fixture
def files(tmp_path):
    paths = {"pidnn": tmp_path / "pidnn.json", "pid": tmp_path / "pid.json", "bare": tmp_path / "bare.json",
             "model": tmp_path / "model.json", "other": tmp_path / "other.json"}
    net = PidnnController.from_pid(*KUHN)
    write_controller_file(paths["pidnn"], controller_to_dict(net, "kuhn-pidnn", PAPER_MODEL))
    write_controller_file(paths["pid"], controller_to_dict(PidController(*KUHN), "kuhn", PAPER_MODEL, form="ideal"))
    write_controller_file(paths["bare"], controller_to_dict(net, "by-hand"))  # no 'model' key
    write_model_file(paths["model"], PAPER_MODEL.to_dict())
    write_model_file(paths["other"], OTHER_MODEL.to_dict())
    return {k: str(v) for k, v in paths.items()}


def _json_run(capsys, argv):
    code = main(argv)
    out, err = capsys.readouterr()
    return code, (json.loads(out) if out.strip().startswith("{") else None), err


def test_run_json_summary_has_simulate_metrics_and_timing(files, tmp_path, capsys):
    log = tmp_path / "run.csv"
    code, summary, err = _json_run(capsys, ["run", files["pidnn"], "--backend", "sim", "--scenario", "profile",
                                           "-o", str(log), "--json"])
    assert code == 0, err
    assert "designed for" in err  # no --model: it says which plant it simulates
    assert summary["ended"] == "completed" and summary["late_cycles"] == 0 and summary["final_write_v"] == 0.0
    assert set(summary["timing"]["compute_ms"]) == {"p50", "p99", "max"}
    assert summary["model"]["source"] == "controller file"
    scenario = make_scenario("profile")
    sim = simulate_closed_loop(PidnnController.from_pid(*KUHN), PAPER_MODEL, scenario)
    expected = [m.to_dict() for m in response_metrics(sim, scenario, PAPER_MODEL)]
    assert [m["name"] for m in summary["segments"]] == ["step", "accelerate", "decelerate"]
    for got, want in zip(summary["segments"], expected):
        for key in ("overshoot_percent", "settling_time_s", "iae", "steady_state_error_rpm"):
            assert got[key] == pytest.approx(want[key], rel=0.01, abs=1e-9), key
    data = read_log(log)
    assert data["t"].size == 1500 and data["final_u_v"] == 0.0 and data["ended"].startswith("completed")


@pytest.mark.parametrize("scenario", ["step", "load"])
def test_run_sim_matches_the_simulate_command_within_1_percent(files, tmp_path, capsys, scenario):
    argv_sim = ["simulate", files["model"], files["pidnn"], "--scenario", scenario, "--json"]
    argv_run = ["run", files["pidnn"], "--backend", "sim", "--model", files["model"], "--scenario", scenario,
                "-o", str(tmp_path / "r.csv"), "--json"]
    if scenario == "load":
        argv_sim += ["--load", "0.5"]
        argv_run += ["--load", "0.5"]
    code_sim, simulated, _ = _json_run(capsys, argv_sim)
    code_run, ran, _ = _json_run(capsys, argv_run)
    assert code_sim == code_run == 0
    assert len(ran["segments"]) == len(simulated["segments"]) >= 1
    for got, want in zip(ran["segments"], simulated["segments"]):
        assert got.keys() == want.keys()
        for key, value in want.items():
            if isinstance(value, float):
                assert got[key] == pytest.approx(value, rel=0.01, abs=1e-9), (got["name"], key)
            else:
                assert got[key] == value, (got["name"], key)


def test_design_export_runs_and_matches_simulate(files, tmp_path, capsys):
    """experiment → identify → design → run: the design command's own PIDNN export."""
    ctrl = str(tmp_path / "designed.json")
    assert main(["design", files["model"], "--method", "pidnn", "-o", ctrl]) == 0
    capsys.readouterr()
    _, simulated, _ = _json_run(capsys, ["simulate", files["model"], ctrl, "--scenario", "profile", "--json"])
    code, ran, _ = _json_run(capsys, ["run", ctrl, "--backend", "sim", "--scenario", "profile",
                                     "-o", str(tmp_path / "r.csv"), "--json"])
    assert code == 0 and ran["kind"] == "pidnn"
    for got, want in zip(ran["segments"], simulated["segments"], strict=True):
        for key in ("overshoot_percent", "settling_time_s", "iae", "total_variation_u"):
            assert got[key] == pytest.approx(want[key], rel=0.01, abs=1e-9), key


def test_model_option_replaces_the_design_model(files, tmp_path, capsys):
    code, summary, err = _json_run(capsys, ["run", files["pid"], "--backend", "sim", "--model", files["other"],
                                           "--duration", "2", "-o", str(tmp_path / "r.csv"), "--json"])
    assert code == 0 and "designed for" not in err
    assert summary["model"]["K"] == 1.5 and summary["model"]["source"] == files["other"]
    assert summary["cycles"] == 200


def test_learn_reports_weights_within_bounds(files, tmp_path, capsys):
    code, summary, _ = _json_run(capsys, ["run", files["pidnn"], "--backend", "sim", "--model", files["other"],
                                         "--scenario", "load", "--load", "0.5", "--learn", "--learning-rate", "0.5",
                                         "-o", str(tmp_path / "r.csv"), "--json"])
    assert code == 0
    learning = summary["learning"]
    assert learning["updates"] > 0 and learning["within_bounds"] is True
    assert learning["final_weights"] != learning["initial_weights"]


@pytest.mark.parametrize("rule", ["model", "model-gn"])
def test_model_learning_rule_runs_on_the_design_model_and_stays_in_its_box(files, tmp_path, capsys, rule):
    argv = ["run", files["pidnn"], "--backend", "sim", "--model", files["other"], "--scenario", "profile",
            "--json"]
    code, frozen, _ = _json_run(capsys, argv + ["-o", str(tmp_path / "f.csv")])
    code_l, learned, _ = _json_run(
        capsys, argv + ["--learn", "--learning-rule", rule, "-o", str(tmp_path / "l.csv")]
    )
    assert code == 0 and code_l == 0
    learning = learned["learning"]
    assert learning["rule"] == "model" and learning["updates"] > 0 and learning["within_bounds"] is True
    assert learning["step_rule"] == {"model": "nlms", "model-gn": "gauss-newton"}[rule]
    assert learning["final_weights"] != learning["initial_weights"]
    # learning changed the loop (same plant, same set-points): the run is not the frozen one
    assert [m["iae"] for m in learned["segments"]] != [m["iae"] for m in frozen["segments"]]


def test_learning_rule_without_learn_is_refused(files, tmp_path, capsys):
    code, _, err = _json_run(capsys, ["run", files["pidnn"], "--backend", "sim", "--learning-rule", "model",
                                      "-o", str(tmp_path / "r.csv")])
    assert code == 2 and err.startswith("error: --learning-rule applies to online learning only")
    assert not (tmp_path / "r.csv").exists()

    ref = tmp_path / "ref.csv"
    ref.write_text("t,r_rpm\n0,100\n2,300\n")
    code, summary, _ = _json_run(capsys, ["run", files["pidnn"], "--backend", "sim", "--reference", str(ref),
                                         "--duration", "4", "--noise", "2", "-o", str(tmp_path / "r.csv"), "--json"])
    assert code == 0 and summary["cycles"] == 400
    assert [m["to_rpm"] for m in summary["segments"]] == [100.0, 300.0]
    log = read_log(tmp_path / "r.csv")
    assert log["r"][0] == pytest.approx(0.5) and log["r"][250] == pytest.approx(1.5)


@pytest.mark.parametrize("extra, message", [
    (["--learn"], "PIDNN"),
    (["--load", "0.3"], "--scenario load"),
    (["--duration", "0.01"], "--duration"),
    (["--noise", "-1"], "--noise"),
    (["--u-limit", "0"], "--u-limit must be in (0, 10]"),
    (["--u-limit", "nan"], "--u-limit must be a finite number"),
    (["--rt-priority", "-3"], "--rt-priority must be in [0, 99]"),
    (["--noise", "nan"], "--noise must be a finite number in [0, 2000]"),
    (["--learning-rate", "0.1"], "add --learn"),
    (["--duration", "1e9"], "--duration must be in (0, 86400]"),
    (["--seed", "-1"], "--seed must be in [0,"),
    (["--max-late", "-2"], "--max-late must be in [0,"),
    (["--slew", "-5"], "--slew must be in (0, inf]"),
    (["--watchdog", "0.001", "--backend", "daq"], "--watchdog must be 0 (off) or at least two samples"),
    (["--ao-range", "1", "5"], "--ao-range must contain 0 V"),
    (["--ai-range", "-20", "10"], "--ai-range MIN must be in [-10, 10]"),
    (["--pacing", "hardware"], "--pacing hardware needs the card"),
    (["--noise-band", "0"], "--noise-band must be in (0, 10]"),
], ids=["learn-pid", "load-without-load-scenario", "short", "negative-noise", "zero-clamp", "nan-clamp", "bad-priority",
        "nan-noise", "rate-without-learn", "day-long", "negative-seed", "negative-max-late", "negative-slew",
        "tiny-watchdog", "ao-range-without-0", "ai-range-too-wide", "hardware-pacing-on-sim", "zero-noise-band"])
def test_bad_options_are_one_line_errors(files, tmp_path, capsys, extra, message):
    log = tmp_path / "r.csv"
    log.write_text("precious\n")  # an earlier log: never touched by a refused run
    code = main(["run", files["pid"], "--backend", "sim", "-o", str(log)] + extra)
    err = capsys.readouterr().err
    assert code == 2 and message in err and err.startswith("error:") and "Traceback" not in err, err
    assert err.count("\n") == 1
    assert log.read_text() == "precious\n" and not (tmp_path / "r.csv.partial").exists()


def test_sim_without_any_model_says_what_to_do(files, tmp_path, capsys):
    assert main(["run", files["bare"], "--backend", "sim", "-o", str(tmp_path / "r.csv")]) == 2
    assert "--model" in capsys.readouterr().err


def test_missing_files_and_folders_are_exit_2(files, tmp_path, capsys):
    assert main(["run", str(tmp_path / "nope.json"), "--backend", "sim"]) == 2
    assert "no such file" in capsys.readouterr().err
    assert main(["run", files["pidnn"], "--backend", "sim", "-o", str(tmp_path / "no" / "r.csv")]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert main(["run", files["pidnn"], "--backend", "sim", "--reference", str(tmp_path / "ref.csv"),
                 "-o", str(tmp_path / "r.csv")]) == 2


def test_daq_without_nidaqmx_is_exit_2_and_keeps_the_old_log(files, tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "nidaqmx", None)
    log = tmp_path / "r.csv"
    log.write_text("precious\n")
    assert main(["run", files["pidnn"], "--backend", "daq", "-o", str(log)]) == 2
    assert "nidaqmx" in capsys.readouterr().err
    assert log.read_text() == "precious\n"
    assert main(["run", files["pidnn"], "--backend", "daq", "--noise", "3", "-o", str(log)]) == 2
    assert "sim backend only" in capsys.readouterr().err


def test_sigint_mid_run_in_a_real_subprocess(files, tmp_path):
    """A paced run, Ctrl-C after it has started: exit 130, 0 V written last, complete log."""
    log = tmp_path / "r.csv"
    proc = subprocess.Popen([sys.executable, "-m", "servotune", "run", files["pidnn"], "--backend", "sim",
                             "--realtime", "--duration", "30", "--max-late", "0", "-o", str(log), "--json"],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stderr.readline()  # printed just before the loop starts
        assert "designed for" in line
        time.sleep(0.8)
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err
    summary = json.loads(out)
    assert summary["ended"] == "signal" and "SIGINT" in summary["reason"]
    assert summary["final_write_v"] == 0.0
    data = read_log(log)
    assert 20 < data["t"].size < 3000  # stopped part-way, after running for a while
    assert data["final_u_v"] == 0.0 and data["final_ok"] and "SIGINT" in data["ended"]
    assert np.all(np.isfinite(data["y"])) and data["t"].size == summary["cycles"]
    assert np.max(np.abs(data["u"])) > 0.5  # the motor was driven until the signal


def test_experiment_step_log_is_identification_data(files, tmp_path, capsys):
    log = tmp_path / "step.csv"
    code, summary, _ = _json_run(capsys, ["experiment", "step", "--backend", "sim", "--model", files["model"],
                                         "--from", "1", "--to", "3", "--at", "0.5", "--duration", "4",
                                         "-o", str(log), "--json"])
    assert code == 0 and summary["ended"] == "completed"
    data = read_log(log)
    k_step = 50
    assert np.all(data["u"][:k_step] == 1.0) and np.all(data["u"][k_step:] == 3.0) and data["final_u_v"] == 0.0
    # Settled at --from, then the exact FOPDT response.
    expected = PAPER_MODEL.gain * 1.0 + PAPER_MODEL.step_response(data["t"] - 0.5, 2.0)
    np.testing.assert_allclose(data["y"], expected, atol=1e-9)


def test_experiment_errors(files, tmp_path, capsys):
    out = str(tmp_path / "s.csv")
    assert (
        main(["experiment", "step", "--backend", "sim", "--from", "0", "--to", "1", "--duration", "2", "-o", out]) == 2
    )
    assert "--model" in capsys.readouterr().err
    assert main(["experiment", "step", "--backend", "sim", "--model", files["model"], "--from", "0", "--to", "12",
                 "--duration", "2", "-o", out]) == 2
    assert "--to must be in [-10, 10]" in capsys.readouterr().err
    assert main(["experiment", "step", "--backend", "sim", "--model", files["model"], "--from", "0", "--to", "5",
                 "--u-limit", "3", "--duration", "2", "-o", out]) == 2
    assert "actuator range" in capsys.readouterr().err
    assert main(["experiment", "step", "--backend", "sim", "--model", files["model"], "--from", "0", "--to", "1",
                 "--at", "3", "--duration", "2", "-o", out]) == 2
    assert not Path(out).exists()


@pytest.mark.parametrize(
    "model, from_v, to_v, noise",
    [
        (PAPER_MODEL, 0.0, 2.0, 2.0),
        (FopdtModel(0.6, 0.9, 0.06), 0.0, 2.0, 2.0),
        (PAPER_MODEL, 1.0, 3.0, 2.0),
        (PAPER_MODEL, 0.0, 2.0, 0.0),
    ],
    ids=["paper", "slow-lag", "paper-from-1V", "paper-noise-free"],
)
def test_round_trip_experiment_then_identify_recovers_the_model(tmp_path, capsys, model, from_v, to_v, noise):
    """experiment step on the sim backend, identify on its log as it is: K 1 %, T 3 %, L 3 ms.

    With 2 RPM of sensor noise, as a rig has, and without (a record from rest has a K = 0 /
    long-delay twin under a free initial state, which identify must not pick).
    """
    pytest.importorskip("servotune.sysid.identify")
    model_path, log = tmp_path / "m.json", tmp_path / "step.csv"
    write_model_file(model_path, model.to_dict())
    assert main(["experiment", "step", "--backend", "sim", "--model", str(model_path), "--from", str(from_v),
                 "--to", str(to_v), "--at", "0.5", "--duration", str(0.5 + 8 * model.time_constant_s),
                 "--noise", str(noise), "--seed", "7",
                 "-o", str(log)]) == 0
    capsys.readouterr()
    assert main(["identify", str(log), "--time", "t", "--input", "u", "--output", "y", "--json"]) == 0
    found = json.loads(capsys.readouterr().out)
    assert found["K"] == pytest.approx(model.gain, rel=0.01)
    assert found["T"] == pytest.approx(model.time_constant_s, rel=0.03)
    assert found["L"] == pytest.approx(model.dead_time_s, abs=0.003)


# -- the card: the real nidaqmx package on a fake library interpreter, in real time -------------

# Real time on a shared machine: real-time priority (granted to root, else a note) and no stop
# for a few late cycles, so that other jobs on the machine do not end these runs early.
STEADY = ("--max-late", "0", "--rt-priority", "20")

@pytest.fixture
def card(monkeypatch):
    from tests.runtime.fake_daqmx import FakeCard, RealClock, install

    made = {}

    def make(**options):
        made["card"] = FakeCard(clock=RealClock(), **options)
        made["card"].interp = install(monkeypatch, made["card"])
        return made["card"]

    return make


def test_run_on_the_card_is_hardware_timed_and_ends_at_zero(files, tmp_path, capsys, card):
    rig = card(noise_lsb=1)
    log = tmp_path / "r.csv"
    code, summary, err = _json_run(capsys, ["run", files["pidnn"], "--backend", "daq", "--duration", "0.6",
                                           "--watchdog-line", "Dev1/port0/line0", *STEADY, "-o", str(log), "--json"])
    assert code == 0, err
    assert summary["pacing"] == "hardware" and summary["final_write_v"] == 0.0 and summary["safe_stop_ok"]
    assert "watchdog armed: Dev1/port0/line0" in summary["watchdog"] and summary["clamp_v"] == [-10.0, 10.0]
    assert rig.ao == {"Dev1/ao0": 0.0} and rig.do == {"Dev1/port0/line0": False}  # the drive disabled after
    assert ("write", "Dev1/port0/line0", True) in rig.journal  # enabled during the run
    data = read_log(log)
    # Every instant of the 0.6 s is either a cycle or a missed sample (a busy machine misses some).
    assert data["final_ok"] and summary["cycles"] + summary["missed_samples"] == 60 == data["t"].size + \
        summary["missed_samples"]
    assert max(data["u"]) > 0.5  # it drove the motor


def test_final_zero_write_failing_is_exit_1_and_never_claims_zero(files, tmp_path, capsys, card):
    rig = card(fail_writes_after=20)
    log = tmp_path / "r.csv"
    code, summary, err = _json_run(capsys, ["run", files["pidnn"], "--backend", "daq", "--duration", "1",
                                           *STEADY, "-o", str(log), "--json"])
    assert code == 1
    assert summary["safe_stop_ok"] is False and summary["final_write_v"] is None
    assert summary["output_may_be_v"] == pytest.approx(rig.ao["Dev1/ao0"]) and rig.ao["Dev1/ao0"] > 0.5
    assert "may still be driven" in err and "servotune zero" in err
    assert not read_log(log)["final_ok"]
    # The text summary says so too.
    rig2 = card(fail_writes_after=20)
    assert main(["run", files["pidnn"], "--backend", "daq", "--duration", "1", *STEADY, "-o", str(log)]) == 1
    out = capsys.readouterr().out
    assert "last write: FAILED" in out and "last write: 0 V" not in out and rig2.ao["Dev1/ao0"] > 0.5


def test_setpoint_the_clamp_cannot_hold_is_refused_before_any_output(files, tmp_path, capsys, card):
    rig = card()
    ref, log = tmp_path / "ref.csv", tmp_path / "r.csv"
    ref.write_text("t,r\n0,1\n1,3\n")  # 3 V needs 3.17 V of drive on the paper's plant
    log.write_text("precious\n")
    code = main(["run", files["pidnn"], "--backend", "daq", "--ao-range", "-2", "2", "--reference", str(ref),
                 "--duration", "2", "-o", str(log)])
    err = capsys.readouterr().err
    assert code == 2 and err.startswith("error: set-point 3 V") and err.count("\n") == 1 and "--ao-range" in err
    assert card and not [c for c in rig.journal if c[0] == "write"]  # nothing was ever written to the card
    assert log.read_text() == "precious\n"


def test_zero_command_writes_zero_after_a_dead_process(tmp_path, capsys, card):
    rig = card()
    rig.ao["Dev1/ao1"] = 4.2  # what a killed run left on the DAC
    assert main(["zero", "--backend", "daq", "--ao-channel", "Dev1/ao1"]) == 0
    assert rig.ao["Dev1/ao1"] == 0.0 and "0 V written to Dev1/ao1" in capsys.readouterr().out
    assert main(["zero", "--backend", "daq", "--ao-channel", "Dev7/ao0"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: cannot set up Dev7/ao0") and "may still be driven" in err
    assert main(["zero", "--backend", "daq", "--ao-range", "1", "2"]) == 2
    assert "contain 0 V" in capsys.readouterr().err


def test_experiment_on_the_card_respects_the_ao_range(files, tmp_path, capsys, card):
    rig = card()
    out = tmp_path / "s.csv"
    assert main(["experiment", "step", "--backend", "daq", "--from", "0", "--to", "3", "--ao-range", "-2", "2",
                 "--duration", "1", "-o", str(out)]) == 2
    assert "actuator range" in capsys.readouterr().err and not out.exists()
    assert not [c for c in rig.journal if c[0] == "write"]


def test_software_pacing_on_the_card(files, tmp_path, capsys, card):
    rig = card()
    code, summary, err = _json_run(capsys, ["run", files["pidnn"], "--backend", "daq", "--pacing", "software",
                                           "--watchdog", "0", "--duration", "0.3", "--max-late", "0",  # real clock
                                           "-o", str(tmp_path / "r.csv"), "--json"])
    assert code == 0, err
    assert summary["pacing"] == "software" and summary["watchdog"] == "watchdog off" and rig.ao["Dev1/ao0"] == 0.0
    names = [c[0] for c in rig.interp.calls]
    assert "read_analog_scalar_f64" in names and "cfg_samp_clk_timing" not in names  # on-demand AI


def test_bad_device_on_the_card_is_exit_2_without_a_partial_log(files, tmp_path, capsys, card):
    card()
    log = tmp_path / "r.csv"
    log.write_text("precious\n")
    assert main(["run", files["pidnn"], "--backend", "daq", "--ai-channel", "Dev3/ai0", "-o", str(log)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: cannot set up") and "Device identifier is invalid" in err and err.count("\n") == 1
    assert log.read_text() == "precious\n" and not (tmp_path / "r.csv.partial").exists()


@pytest.mark.parametrize("extra, message", [
    (["--sample-time", "0"], "--sample-time must be in [0.0001, 1]"),
    (["--at", "-1"], "--at must be in [0, inf]"),
    (["--from", "nan"], "--from must be a finite number"),
    (["--sample-time", "0.0001", "--duration", "86000"], "GB"),
    (["--noise", "inf"], "--noise must be a finite number"),
], ids=["zero-ts", "negative-at", "nan-from", "record-too-big", "inf-noise"])
def test_experiment_options_are_range_checked(files, tmp_path, capsys, extra, message):
    out = tmp_path / "s.csv"
    argv = ["experiment", "step", "--backend", "sim", "--model", files["model"], "--from", "0", "--to", "1",
            "--duration", "2", "-o", str(out)]
    for i in range(0, len(extra), 2):  # later options replace earlier ones
        if extra[i] in argv:
            argv[argv.index(extra[i]) + 1] = extra[i + 1]
        else:
            argv += extra[i:i + 2]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("error:") and message in err and err.count("\n") == 1, err
    assert not out.exists()


@pytest.mark.slow
def test_run_command_1000_cycles_with_a_35_ms_stall_on_the_card(files, tmp_path, capsys, card):
    """The must-show through the command, in real time (10 s): hardware-timed single point at 100 Hz."""
    rig = card(stalls={500: 0.035}, noise_lsb=1)
    log = tmp_path / "r.csv"
    # Real-time priority (granted to root; otherwise a note) keeps a busy machine's other jobs
    # from holding the loop up for several periods at a time.
    code, summary, err = _json_run(capsys, ["run", files["pidnn"], "--backend", "daq", "--duration", "10",
                                           "--max-late", "0", "--rt-priority", "20", "-o", str(log), "--json"])
    assert code == 0, err
    (clk,) = [c for c in rig.interp.calls if c[0] == "cfg_samp_clk_timing"]
    assert clk[1][1] == pytest.approx(100.0) and clk[1][4] == 12522  # HW_TIMED_SINGLE_POINT
    data = read_log(log)
    assert summary["cycles"] + summary["missed_samples"] == 1000
    assert data["missed"][500] >= 3  # the row after the stalled write (a busy PC may add its own misses)
    assert np.diff(data["t_actual"]).min() >= 0.5 * 0.01
    assert data["final_u_v"] == 0.0 and data["final_ok"] and rig.ao["Dev1/ao0"] == 0.0


def test_a_sigstop_freeze_counts_every_sample_it_missed(files, tmp_path):
    """Issue 21: frozen by SIGSTOP for 1 s, a paced run missed about 100 instants; they used to count as
    one late cycle (exit 0 with --max-late 3). Each skipped instant counts: the run ends 'late cycles'
    (--max-late 40 here, so that this busy machine's own jitter cannot end it first)."""
    log = tmp_path / "r.csv"
    proc = subprocess.Popen([sys.executable, "-m", "servotune", "run", files["pidnn"], "--backend", "sim",
                             "--realtime", "--duration", "6", "--max-late", "40", "-o", str(log), "--json"],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert "designed for" in proc.stderr.readline()  # printed just before the loop starts
        time.sleep(0.8)
        proc.send_signal(signal.SIGSTOP)
        time.sleep(1.0)
        proc.send_signal(signal.SIGCONT)
        out, err = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 1, err
    summary = json.loads(out)
    assert summary["ended"] == "late cycles" and summary["missed_samples"] >= 80, summary["reason"]
    assert summary["final_write_v"] == 0.0
    data = read_log(log)
    assert data["missed"].max() >= 80 and data["final_ok"]  # the freeze is one row's skipped instants
    assert summary["cycles"] < 300  # it ended at the freeze (0.8 s in), not at the end of the 6 s


def test_a_sensor_read_through_the_adc_in_its_own_unit_on_the_card(tmp_path, capsys, card):
    """The CE110's tacho described as a speed sensor in rpm at 200 rpm per ADC volt: the card reads
    volts, the loop sees rpm (set-points, log, checks), and the clamp is the drive's ±10 V."""
    from servotune.kernel.model import PAPER_MODEL
    from servotune.kernel.model_file import write_model_file
    from servotune.kernel.rig import Rig

    rig = Rig(name="ce110-in-rpm", y_unit="rpm", y_quantity="speed", rpm_per_y=1.0, y_per_adc_volt=200.0,
              y_min=-2000.0, y_max=2000.0, step_y=200.0)
    model = {**PAPER_MODEL.to_dict(), "K": PAPER_MODEL.gain * 200.0, "rig": rig.to_dict()}
    write_model_file(tmp_path / "m.json", model)
    assert main(["design", str(tmp_path / "m.json"), "-o", str(tmp_path / "c.json")]) == 0
    card(noise_lsb=1)
    capsys.readouterr()
    log = tmp_path / "r.csv"
    code, summary, err = _json_run(capsys, ["run", str(tmp_path / "c.json"), "--backend", "daq", "--duration", "1",
                                            *STEADY, "-o", str(log), "--json"])
    assert code == 0, err
    assert summary["ended"] == "completed" and summary["units"]["y"] == "rpm" and summary["clamp_v"] == [-10.0, 10.0]
    rows = [line.split(",") for line in log.read_text().splitlines()[1:] if line and not line.startswith("#")]
    r, y = [float(row[1]) for row in rows[:-1]], [float(row[2]) for row in rows[:-1]]
    assert set(r) == {200.0} and 100.0 < max(y) < 260.0  # rpm, read as volts × 200
