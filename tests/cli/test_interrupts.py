"""Ctrl-C and SIGTERM while the optimiser runs: a prompt stop, exit 130 / 143, nothing written.

"Prompt" is timed from the signal to the end of the process, interpreter teardown included; the
bound leaves room for a loaded 2-core machine (a stop that waited for a solve or a stage to end
would take several seconds).

Real subprocesses: the signal is sent once the progress output shows the optimiser has started
(for ``pipeline``: the PIDNN design), so it arrives inside the search (numpy stages or IPOPT).
"""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from servotune.kernel.model_file import write_model_file

DATA = Path(__file__).resolve().parents[2] / "data"
STOP_S = 2.5


def _start(argv, cwd, **extra_env):
    env = dict(os.environ, PYTHONUNBUFFERED="1", **extra_env)
    return subprocess.Popen([sys.executable, "-m", "servotune", *argv], cwd=cwd, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _signal_when(proc, marker: str, sig, timeout_s: float = 120.0) -> tuple[int, str, float]:
    """Send ``sig`` once a stderr line contains ``marker``; (exit code, stderr, seconds to exit)."""
    lines = []
    deadline = time.monotonic() + timeout_s
    for line in proc.stderr:
        lines.append(line)
        if marker in line:
            break
        assert time.monotonic() < deadline, "".join(lines)
    else:
        pytest.fail("the process ended before the marker: " + "".join(lines))
    time.sleep(0.3)  # inside the stage that announced itself
    sent = time.monotonic()
    proc.send_signal(sig)
    try:
        rest = proc.communicate(timeout=10.0)[1]
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.communicate()
        pytest.fail("did not stop within 10 s of the signal")
    return proc.returncode, "".join(lines) + rest, time.monotonic() - sent


@pytest.fixture
def model_file(tmp_path):
    path = tmp_path / "model.json"
    write_model_file(path, {"K": 0.946, "T": 0.4425, "L": 0.0325, "method": "paper"})
    return path


@pytest.mark.parametrize("sig, code, marker", [
    (signal.SIGINT, 130, "presearch:"),
    pytest.param(signal.SIGTERM, 143, "margin NLP built", marks=pytest.mark.slow),
    pytest.param(signal.SIGINT, 130, "margin NLP built", marks=pytest.mark.slow),
], ids=["sigint-presearch", "sigterm-ipopt", "sigint-ipopt"])
def test_design_stops_promptly_and_writes_nothing(model_file, tmp_path, sig, code, marker):
    out = tmp_path / "ctrl.json"
    proc = _start(["design", str(model_file), "--method", "pidnn-opt", "-o", str(out)], tmp_path)
    rc, err, took = _signal_when(proc, marker, sig)
    assert rc == code, err
    assert took < STOP_S, took
    assert "Traceback" not in err and err.rstrip().splitlines()[-1].startswith("error: ")
    assert not out.exists() and sorted(p.name for p in tmp_path.iterdir()) == ["model.json"]


def _processes_with(marker: str) -> list[int]:
    """The processes whose environment holds ``marker`` (a spawned child inherits its parent's)."""
    found = []
    for entry in Path("/proc").iterdir():
        try:
            if entry.name.isdigit() and marker.encode() in (entry / "environ").read_bytes():
                found.append(int(entry.name))
        except OSError:  # gone, or not ours
            continue
    return found


@pytest.mark.parametrize("sig, code", [(signal.SIGTERM, 143), (signal.SIGHUP, 129),
                                       pytest.param(signal.SIGQUIT, 131, marks=pytest.mark.slow),
                                       pytest.param(signal.SIGINT, 130, marks=pytest.mark.slow)],
                         ids=["sigterm", "sighup", "sigquit", "sigint"])
def test_pipeline_stops_promptly_and_removes_its_staging_folder(tmp_path, sig, code):
    out = tmp_path / "run"
    marker = f"{os.getpid()}-{time.monotonic_ns()}"
    proc = _start(["pipeline", str(DATA / "ce110_step.csv"), "--out", str(out)], tmp_path,
                  SERVOTUNE_TEST_MARKER=marker)
    rc, err, took = _signal_when(proc, "designing pidnn-opt", sig)
    assert rc == code, err
    assert took < STOP_S, took
    assert "Traceback" not in err
    assert list(tmp_path.iterdir()) == []  # neither OUT nor the hidden .run.*.partial/ staging folder
    if Path("/proc/self/environ").exists():  # the robust PID's second process ended with it
        assert _processes_with("SERVOTUNE_TEST_MARKER=" + marker) == []


@pytest.mark.parametrize("sig, code", [(signal.SIGHUP, 129), pytest.param(signal.SIGQUIT, 131, marks=pytest.mark.slow),
                                       pytest.param(signal.SIGTERM, 143, marks=pytest.mark.slow)],
                         ids=["sighup", "sigquit", "sigterm"])
def test_autotune_stops_on_every_stop_signal_with_an_error_line_and_a_report(model_file, tmp_path, sig, code):
    out = tmp_path / "at"
    proc = _start(["autotune", "--backend", "sim", "--model", str(model_file), "--setpoint", "200", "-o", str(out)],
                  tmp_path)
    rc, err, _took = _signal_when(proc, "robust design over", sig)  # promptness: the design's tests above
    assert rc == code, err
    assert "Traceback" not in err and err.rstrip().splitlines()[-1].startswith("error: "), err
    assert "interrupted during the first design" in (out / "report.md").read_text()
    assert not (out / "controller.json").exists()
    assert not (tmp_path / ".at.lock").exists()  # the folder's lock is released


def test_an_interrupt_while_the_commands_are_imported_is_one_error_line(monkeypatch, capsys):
    import servotune.cli as cli

    def interrupted():  # Ctrl-C while build_parser imports the command modules
        raise KeyboardInterrupt

    monkeypatch.setattr(cli, "build_parser", interrupted)
    assert cli.main(["identify", "x.csv"]) == 130
    assert capsys.readouterr().err == "error: interrupted\n"


def test_a_signal_inside_a_c_extensions_initialisation_is_no_traceback(monkeypatch, capsys):
    """A signal that lands while a C extension initialises comes out as an ImportError with no link to it
    (scipy: 'PyCapsule_Import could not import module ...'): the command still ends as stopped by it."""
    import servotune.cli as cli

    def importing():
        try:
            os.kill(os.getpid(), signal.SIGHUP)
        except KeyboardInterrupt:
            pass  # what the extension's initialisation does with it
        raise ImportError("PyCapsule_Import could not import module \"datetime\"")

    monkeypatch.setattr(cli, "build_parser", importing)
    assert cli.main(["identify", "x.csv"]) == 129
    assert capsys.readouterr().err == "error: terminated (SIGHUP)\n"
    monkeypatch.setattr(cli, "build_parser", lambda: (_ for _ in ()).throw(ImportError("a broken installation")))
    with pytest.raises(ImportError):  # not every ImportError is an interrupt
        cli.main(["identify", "x.csv"])


def test_an_interrupt_while_the_script_imports_the_cli_is_one_line(tmp_path):
    """The console script imports servotune.cli before main() runs: a Ctrl-C from the cli module's first
    lines on is one error line and 130 (Python's own start-up, before it, is out of reach)."""
    proc = subprocess.run([sys.executable, "-c", "import servotune.cli\nraise KeyboardInterrupt"], cwd=tmp_path,
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 130 and proc.stderr == "error: interrupted\n", proc.stderr
    other = subprocess.run([sys.executable, "-c", "import servotune.cli\nraise ValueError('x')"], cwd=tmp_path,
                           capture_output=True, text=True, timeout=60)
    assert other.returncode == 1 and "ValueError: x" in other.stderr  # other errors keep their traceback
