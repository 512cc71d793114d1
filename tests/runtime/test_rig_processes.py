"""Signals and a crash on the card, in real child processes (the real nidaqmx on the fake card).

(SIGQUIT and the SIGKILL without watchdog are slow-marked: ``pytest -m slow``; the same
signals are also tested in-process in ``test_loop_safety.py``.)

SIGHUP (the terminal closed) and SIGQUIT end a run with 0 V last and a complete log; SIGKILL
leaves the ``.partial`` log, which ``servotune identify`` reads, and the DAC at its last value
either way (the X Series watchdog acts on digital lines only); an armed watchdog drops the drive's
enable line instead. ``servotune zero`` then sets 0 V and the enable low, and says what it found.
"""

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from servotune.kernel.controller_file import controller_to_dict, write_controller_file
from servotune.kernel.model import PAPER_MODEL
from servotune.kernel.pidnn import PidnnController
from servotune.runtime.log import partial_path, read_log
from tests.runtime.doubles import KUHN_GAINS
from tests.runtime.fake_daqmx import dac_after_process_death, lines_after_process_death

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture
def ctrl(tmp_path):
    path = tmp_path / "ctrl.json"
    write_controller_file(path, controller_to_dict(PidnnController.from_pid(*KUHN_GAINS), "kuhn-pidnn", PAPER_MODEL))
    return str(path)


def _start(state, argv, card=None):
    import os

    env = dict(os.environ, SERVOTUNE_FAKE_CARD=json.dumps(card or {}))
    return subprocess.Popen([sys.executable, "-m", "tests.runtime.fake_rig_main", str(state), *argv], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)


def _wait_for_rows(log, rows, proc, timeout_s=20.0):
    partial = partial_path(log)
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if proc.poll() is not None:
            raise AssertionError(f"the run ended early: {proc.communicate()}")
        if partial.exists() and partial.read_text().count("\n") > rows:
            return
        time.sleep(0.05)
    raise AssertionError("the run did not start logging")


@pytest.mark.parametrize("signame", ["SIGHUP", pytest.param("SIGQUIT", marks=pytest.mark.slow)])
def test_sighup_and_sigquit_end_with_zero_volts_and_a_complete_log(ctrl, tmp_path, signame):
    state, log = tmp_path / "card.json", tmp_path / "run.csv"
    proc = _start(state, ["run", ctrl, "--backend", "daq", "--duration", "30", "--max-late", "0", "--rt-priority", "20",
                          "-o", str(log), "--json"])
    try:
        _wait_for_rows(log, 30, proc)
        proc.send_signal(getattr(signal, signame))
        out, err = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 128 + getattr(signal, signame), err
    summary = json.loads(out)
    assert summary["ended"] == "signal" and signame in summary["reason"] and summary["final_write_v"] == 0.0
    data = read_log(log)
    assert data["final_ok"] and data["final_u_v"] == 0.0 and signame in data["ended"]
    assert data["t"].size == summary["cycles"] and not partial_path(log).exists()
    assert max(data["u"]) > 0.5  # the motor was driven until the signal
    assert dac_after_process_death(state) == {"Dev1/ao0": 0.0}


@pytest.mark.parametrize(
    "watchdog", ["0.25", pytest.param("0", marks=pytest.mark.slow)], ids=["watchdog", "no-watchdog"]
)
def test_sigkill_leaves_a_partial_log_identify_reads(ctrl, tmp_path, capsys, watchdog):
    state, log = tmp_path / "card.json", tmp_path / "run.csv"
    proc = _start(state, ["run", ctrl, "--backend", "daq", "--duration", "30", "--max-late", "0", "--rt-priority",
                          "20", "--watchdog", watchdog, "--watchdog-line", "Dev1/port0/line0", "-o", str(log)])
    try:
        _wait_for_rows(log, 80, proc)
        proc.kill()  # SIGKILL: no handler, no finally, no 0 V write
        proc.communicate(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == -signal.SIGKILL
    assert not log.exists()
    data = read_log(partial_path(log), partial=True)
    assert data["ended"] is None and data["t"].size >= 60  # every row up to the last flush
    from servotune.cli import main

    assert main(["identify", str(partial_path(log)), "--time", "t", "--input", "u", "--output", "y", "--json"]) == 0
    found = json.loads(capsys.readouterr().out)
    assert found["K"] > 0 and found["T"] > 0  # read and identified as data (a closed-loop record)
    # The DAC holds its last value either way: the X Series watchdog has no analog expiration state.
    assert abs(dac_after_process_death(state)["Dev1/ao0"]) > 0.5  # the card still drives the AO ...
    enable = lines_after_process_death(state)["Dev1/port0/line0"]
    # ... but an armed watchdog drops the drive's enable once nobody resets it.
    assert enable is (watchdog == "0")
    zero = subprocess.run([sys.executable, "-m", "tests.runtime.fake_rig_main", str(state), "zero", "--backend",
                           "daq", "--watchdog-line", "Dev1/port0/line0"], cwd=ROOT, capture_output=True, text=True,
                          timeout=30)
    assert zero.returncode == 0, zero.stderr
    assert dac_after_process_death(state) == {"Dev1/ao0": 0.0}  # ... until `servotune zero`
    assert lines_after_process_death(state) == {"Dev1/port0/line0": False}
    said = zero.stdout
    assert ("an expired watchdog was cleared" in said) is (watchdog != "0"), said
    assert ("no watchdog had expired" in said) is (watchdog == "0"), said


def test_a_third_signal_ends_a_run_hung_inside_a_driver_call(ctrl, tmp_path):
    """Issue 21: a hang inside a blocking driver call delayed 0 V past two Ctrl-C and a Ctrl-\\. No Python
    signal handler can run while the main thread is inside the call; the third signal ends the process
    from a watcher thread, after 0 V from a fresh task, with a line that says the output may be driven."""
    state, log = tmp_path / "card.json", tmp_path / "run.csv"
    proc = _start(state, ["run", ctrl, "--backend", "daq", "--duration", "30", "--max-late", "0", "--rt-priority", "20",
                          "-o", str(log)],
                  card={"stalls": {"60": 60.0}, "hang_in_driver": True})
    try:
        _wait_for_rows(log, 40, proc)
        rows, still = -1, 0
        while still < 5:  # the log stops growing: the loop is inside the hung write (its 60th non-zero one)
            time.sleep(0.2)
            now = partial_path(log).read_text().count("\n")
            still, rows = (still + 1, rows) if now == rows else (0, now)
        assert dac_after_process_death(state)["Dev1/ao0"] != 0.0
        sent = time.monotonic()
        for sig in (signal.SIGINT, signal.SIGINT, signal.SIGQUIT):
            proc.send_signal(sig)
            time.sleep(0.2)
        out, err = proc.communicate(timeout=20)
        took = time.monotonic() - sent
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 128 + signal.SIGQUIT, err
    assert took < 10.0, took  # not the 60 s of the hang
    assert "third stop signal (SIGQUIT)" in err and "0 V was written from a fresh task" in err, err
    assert "may still be driven" in err and "servotune zero" in err
    assert dac_after_process_death(state) == {"Dev1/ao0": 0.0}  # the fresh task's write
    assert partial_path(log).exists() and not log.exists()  # the rows so far are kept
