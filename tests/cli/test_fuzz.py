"""Hostile input to every command, in-process through ``servotune.cli.main``: the bad-input contract.

For every case: exit status 2, exactly one ``error:`` line on stderr, no traceback, and every file
that existed before byte-identical (no new file either, no temporary left behind). Cases that are
legitimate but odd must exit 0 with a warning that names the problem. A hand-written table holds
the cases of issue 12; hypothesis draws option values, model files and CSV bytes besides.
"""

from __future__ import annotations

import errno
import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from servotune.cli import main
from servotune.design.methods import design_controller_file
from servotune.kernel.controller_file import CONTROLLER_SCHEMA
from servotune.kernel.model import FopdtModel
from servotune.kernel.model_file import MODEL_SCHEMA
from servotune.outputs import output_folder_lock
from tests.sysid.synthetic import step_record

MODEL = {"schema": MODEL_SCHEMA, "K": 0.946, "T": 0.4425, "L": 0.0325}


def _csv_text(t, u, y, header="t,u,y") -> str:
    rows = zip(np.asarray(t).tolist(), np.asarray(u).tolist(), np.asarray(y).tolist())
    return header + "\n" + "".join(f"{a!r},{b!r},{c!r}\n" for a, b, c in rows)


@pytest.fixture(scope="module")
def originals(tmp_path_factory) -> Path:
    """The well-formed files every case starts from (copied into each case's own folder)."""
    root = tmp_path_factory.mktemp("fuzz-originals")
    t, u, y = step_record(0.946, 0.4425, 0.0325, noise_v=0.01, seed=5)
    (root / "rec.csv").write_text(_csv_text(t, u, y))
    (root / "model.json").write_text(json.dumps(MODEL))
    model = FopdtModel(0.946, 0.4425, 0.0325)
    for name, method in (("ctrl.json", "kuhn"), ("nn.json", "pidnn")):
        data = design_controller_file(model, method)
        (root / name).write_text(json.dumps({"schema": CONTROLLER_SCHEMA, **data}))
    (root / "old.csv").write_text("an older log\n")
    (root / "sub").mkdir()
    return root


def _snapshot(folder: Path) -> dict:
    """Every entry under ``folder``: a file's bytes, a link's target, else what it is."""
    def what(p: Path):
        if p.is_symlink():
            return ("link", os.readlink(p))
        if p.is_file():
            return p.read_bytes()
        return "dir" if p.is_dir() else "special"  # a fifo stays a fifo
    return {str(p.relative_to(folder)): what(p) for p in sorted(folder.rglob("*"))}


def _call(argv, capsys):
    try:
        code = main([str(a) for a in argv])
    except SystemExit as exc:  # argparse's own checks end this way, through cli._Parser.error
        code = exc.code
    out, err = capsys.readouterr()
    return code, out, err


def _assert_refused(code, err, before, after, expect: str | None = None):
    assert "Traceback" not in err, err
    errors = [line for line in err.splitlines() if line.startswith("error:")]
    assert code == 2, (code, err)
    assert len(errors) == 1, err
    if expect is not None:
        assert expect.lower() in errors[0].lower(), errors[0]
    assert after == before, "a file was changed, created or removed"


def _model_with(**values) -> str:
    return json.dumps({**MODEL, **values})


def _ctrl_with(folder: Path, **values) -> str:
    data = json.loads((folder / "ctrl.json").read_text())
    data.update(values)
    return json.dumps(data)


def _reverse_record() -> str:
    """A step record of a reverse-acting plant (the tacho wired the other way round)."""
    t, u, y = step_record(0.946, 0.4425, 0.0325, noise_v=0.01, seed=7)
    return _csv_text(t, u, -np.asarray(y))


# Each case: id -> (setup(ws) -> None, argv, text the error line must contain).
def _write(name, text):
    return lambda ws: (ws / name).write_text(text if isinstance(text, str) else text(ws))


def _hardlink(src, dst):
    return lambda ws: os.link(ws / src, ws / dst)


def _symlink(src, dst):
    return lambda ws: os.symlink(ws / src, ws / dst)


def _nothing(ws):
    return None


SIM_STEP = ["experiment", "step", "--backend", "sim", "--model", "model.json", "--from", "0", "--to", "1",
            "--duration", "2"]
LONG_NAME = "a" * 251 + ".json"  # 256 bytes: one over the limit

CASES = {
    # --- output over an input (data loss before issue 12) ---
    "identify-out-is-input": (_nothing, ["identify", "rec.csv", "-o", "rec.csv"], "is the input"),
    "identify-out-hardlink": (_hardlink("rec.csv", "hl.json"), ["identify", "rec.csv", "-o", "hl.json"], "link"),
    "identify-out-symlink": (_symlink("rec.csv", "sl.json"), ["identify", "rec.csv", "-o", "sl.json"], "link"),
    "identify-out-dotdot": (_nothing, ["identify", "rec.csv", "-o", "sub/../rec.csv"], "input"),
    "design-out-is-model": (_nothing, ["design", "model.json", "-o", "model.json"], "is the input"),
    "design-mat-is-model": (_hardlink("model.json", "m.mat"), ["design", "model.json", "--mat", "m.mat"], "input"),
    "design-out-and-mat-same": (_nothing, ["design", "model.json", "-o", "c.json", "--mat", "c.json"], ".mat"),
    "simulate-plot-is-input": (
        _hardlink("model.json", "p.png"),
        ["simulate", "model.json", "ctrl.json", "--plot", "p.png"],
        "input",
    ),
    "run-out-is-controller": (_nothing, ["run", "nn.json", "--backend", "sim", "-o", "nn.json"], "is the input"),
    "run-out-is-model": (
        _nothing,
        ["run", "ctrl.json", "--backend", "sim", "--model", "model.json", "-o", "model.json"],
        "input",
    ),
    "experiment-out-is-model": (_nothing, SIM_STEP + ["-o", "model.json"], "is the input"),
    "pipeline-out-holds-input": (
        _write("sub/model.json", _model_with()),
        ["pipeline", "sub/model.json", "--out", "sub", "--force"],
        "input",
    ),
    "reproduce-out-holds-input": (
        lambda ws: shutil.copy(ws / "nn.json", ws / "sub" / "reproduction.json"),
        ["reproduce", "--pidnn", "sub/reproduction.json", "--out", "sub"],
        "input",
    ),
    # --- outputs that cannot be written ---
    "identify-name-too-long": (_nothing, ["identify", "rec.csv", "-o", LONG_NAME], "longer than 255"),
    "identify-out-is-folder": (_nothing, ["identify", "rec.csv", "-o", "sub"], "is a folder"),
    "identify-out-is-fifo": (
        lambda ws: os.mkfifo(ws / "fifo.json"),
        ["identify", "rec.csv", "-o", "fifo.json"],
        "not a regular file",
    ),
    "identify-out-missing-folder": (_nothing, ["identify", "rec.csv", "-o", "nope/m.json"], "does not exist"),
    "run-reference-folder": (
        _nothing,
        ["run", "ctrl.json", "--backend", "sim", "--reference", "sub", "-o", "old.csv"],
        "folder",
    ),
    "run-reference-dev-zero": (
        _nothing,
        ["run", "ctrl.json", "--backend", "sim", "--reference", "/dev/zero", "-o", "old.csv"],
        "not a regular file",
    ),
    "run-out-is-folder": (_nothing, ["run", "ctrl.json", "--backend", "sim", "-o", "sub"], "folder"),
    "reproduce-out-is-file": (_nothing, ["reproduce", "--no-opt", "--out", "rec.csv"], "folder"),
    # --- inputs that are not files ---
    "design-dot": (_nothing, ["design", "."], "is a folder"),
    "design-dev-stdin": (_nothing, ["design", "/dev/stdin"], "not a regular file"),
    "design-dev-zero": (_nothing, ["design", "/dev/zero"], "not a regular file"),
    "identify-dev-zero": (_nothing, ["identify", "/dev/zero"], "larger than"),
    "identify-folder": (_nothing, ["identify", "sub"], "folder"),
    "identify-missing": (_nothing, ["identify", "nope.csv"], "no such file"),
    "identify-newline-name": (_nothing, ["identify", "a\nerror: b.csv"], "no such file"),
    # --- options out of range or doing nothing ---
    "no-command": (_nothing, [], "no command"),
    "experiment-no-kind": (_nothing, ["experiment"], "no experiment"),
    "design-ts-100": (_nothing, ["design", "model.json", "--ts", "100"], "allowed range"),
    "design-ts-0": (_nothing, ["design", "model.json", "--ts", "0"], "allowed range"),
    "design-ts-newline": (_nothing, ["design", "model.json", "--ts", "1\nerror: x"], "not a number"),
    "design-ts-nan": (_nothing, ["design", "model.json", "--ts", "nan"], "allowed range"),
    "design-u-max-20": (_nothing, ["design", "model.json", "--u-max", "20"], "allowed range"),
    "design-u-range-empty": (_nothing, ["design", "model.json", "--u-min", "5", "--u-max", "1"], "below"),
    "design-load-inf": (_nothing, ["design", "model.json", "--load", "inf"], "allowed range"),
    "pipeline-ts-100": (_nothing, ["pipeline", "rec.csv", "--out", "p", "--ts", "100"], "allowed range"),
    "pipeline-range-v-0": (_nothing, ["pipeline", "rec.csv", "--out", "p", "--range-v", "0"], "allowed range"),
    "identify-range-v-0": (_nothing, ["identify", "rec.csv", "--range-v", "0"], "allowed range"),
    "identify-range-v-neg": (_nothing, ["identify", "rec.csv", "--range-v", "-5"], "allowed range"),
    "identify-rpm-0": (_nothing, ["identify", "rec.csv", "--rpm-per-volt", "0"], "allowed range"),
    "identify-max-delay-neg": (_nothing, ["identify", "rec.csv", "--max-delay", "-1"], "allowed range"),
    "identify-max-delay-not-lsq": (
        _nothing,
        ["identify", "rec.csv", "--method", "smith", "--max-delay", "1"],
        "lsq only",
    ),
    "simulate-seed-neg": (_nothing, ["simulate", "model.json", "ctrl.json", "--seed", "-1"], "allowed range"),
    "simulate-noise-nan": (_nothing, ["simulate", "model.json", "ctrl.json", "--noise", "nan"], "allowed range"),
    "simulate-seed-no-noise": (_nothing, ["simulate", "model.json", "ctrl.json", "--seed", "3"], "--noise"),
    "pipeline-robust-set-alone": (_nothing, ["pipeline", "rec.csv", "--out", "p", "--robust-set", "ci95"], "--robust"),
    "simulate-zoom-no-plot": (_nothing, ["simulate", "model.json", "ctrl.json", "--zoom", "1"], "--plot"),
    "simulate-plot-not-png": (_nothing, ["simulate", "model.json", "ctrl.json", "--plot", "x.pdf"], "png"),
    "reproduce-pidnn-is-pid": (_nothing, ["reproduce", "--pidnn", "ctrl.json"], "PIDNN"),
    # --- model files: numbers must be numbers, bounded, plausible ---
    "model-K-string": (_write("bad.json", _model_with(K="0.946")), ["design", "bad.json"], "JSON number"),
    "model-K-true": (_write("bad.json", _model_with(K=True)), ["design", "bad.json"], "JSON number"),
    "model-K-zero": (_write("bad.json", _model_with(K=0)), ["design", "bad.json"], "non-zero"),
    "model-K-negative": (_write("bad.json", _model_with(K=-0.946)), ["design", "bad.json"], "allow-negative-gain"),
    "model-K-1e308": (_write("bad.json", _model_with(K=1e308)), ["design", "bad.json"], "outside"),
    "model-T-1e-300": (_write("bad.json", _model_with(T=1e-300)), ["design", "bad.json"], "outside"),
    "model-T-1e12": (_write("bad.json", _model_with(T=1e12)), ["simulate", "bad.json", "ctrl.json"], "outside"),
    "model-L-1e9": (_write("bad.json", _model_with(L=1e9)), ["design", "bad.json"], "above"),
    "model-K-NaN": (
        _write("bad.json", '{"schema": "servotune.model/1", "K": NaN, "T": 1, "L": 0}'),
        ["design", "bad.json"],
        "NaN",
    ),
    "model-deep": (
        _write("bad.json", '{"schema": "servotune.model/1", "x": ' + "[" * 100000 + "]" * 100000 + "}"),
        ["design", "bad.json"],
        "nested",
    ),
    "model-huge-int": (
        _write("bad.json", '{"schema": "servotune.model/1", "K": 1' + "0" * 5000 + ', "T": 1, "L": 0}'),
        ["design", "bad.json"],
        "bad.json",
    ),
    "model-huge-file": (
        _write("bad.json", '{"schema": "servotune.model/1", "pad": "' + "x" * (5 * 2**20) + '"}'),
        ["design", "bad.json"],
        "too large",
    ),
    "model-utf16": (
        lambda ws: (ws / "bad.json").write_bytes(_model_with().encode("utf-16")),
        ["design", "bad.json"],
        "UTF-8",
    ),
    "model-for-experiment-negative": (
        _write("bad.json", _model_with(K=-1.0)),
        SIM_STEP[:5] + ["bad.json"] + SIM_STEP[6:] + ["-o", "e.csv"],
        "allow-negative-gain",
    ),
    # --- controller files ---
    "ctrl-ts-1000": (
        _write("bad.json", lambda ws: _ctrl_with(ws, sample_time_s=1000)),
        ["run", "bad.json", "--backend", "sim", "-o", "old.csv"],
        "sample_time_s' = 1000",
    ),
    "ctrl-ts-1e-9": (
        _write("bad.json", lambda ws: _ctrl_with(ws, sample_time_s=1e-9)),
        ["simulate", "model.json", "bad.json"],
        "sample_time_s",
    ),
    "ctrl-kp-string": (
        _write("bad.json", lambda ws: _ctrl_with(ws, Kp="1.0")),
        ["simulate", "model.json", "bad.json"],
        "JSON number",
    ),
    "ctrl-kp-huge": (
        _write("bad.json", lambda ws: _ctrl_with(ws, Kp=1e300)),
        ["run", "bad.json", "--backend", "sim", "-o", "old.csv"],
        "magnitude",
    ),
    "ctrl-model-K-string": (
        _write("bad.json", lambda ws: _ctrl_with(ws, model={"K": "1", "T": 0.4, "L": 0})),
        ["run", "bad.json", "--backend", "sim", "-o", "old.csv"],
        "JSON number",
    ),
    "ctrl-model-L-1e9": (
        _write("bad.json", lambda ws: _ctrl_with(ws, model={"K": 0.9, "T": 0.4, "L": 1e9})),
        ["run", "bad.json", "--backend", "sim", "-o", "old.csv"],
        "'model': L = 1e+09 s is above",
    ),
    "simulate-model-is-ctrl": (_nothing, ["simulate", "ctrl.json", "ctrl.json"], "schema"),
    # --- CSV files ---
    "csv-unknown-unit": (
        _write("bad.csv", lambda ws: (ws / "rec.csv").read_text().replace("t,u,y\n", "t,u,y\ns,V,furlong\n", 1)),
        ["identify", "bad.csv"],
        "accepted units",
    ),
    "csv-binary": (lambda ws: (ws / "bad.csv").write_bytes(bytes(range(256)) * 20), ["identify", "bad.csv"], "NUL"),
    "csv-empty": (_write("bad.csv", ""), ["identify", "bad.csv"], "empty"),
    "pipeline-csv-folder": (_nothing, ["pipeline", "sub", "--out", "p"], "folder"),
    "pipeline-negative-gain": (
        _write("neg.csv", lambda ws: _reverse_record()),
        ["pipeline", "neg.csv", "--out", "p"],
        "allow-negative-gain",
    ),
    # --- validate (added with the merge of the lab-data branch) ---
    "validate-plot-is-model": (
        _hardlink("model.json", "v.png"),
        ["validate", "model.json", "ctrl.json", "rec.csv", "--plot", "v.png"],
        "input",
    ),
    "validate-u-limit-0": (
        _nothing,
        ["validate", "model.json", "ctrl.json", "rec.csv", "--u-limit", "0"],
        "allowed range",
    ),
    "validate-rpm-neg": (
        _nothing,
        ["validate", "model.json", "ctrl.json", "rec.csv", "--rpm-per-volt", "-2"],
        "allowed range",
    ),
    "validate-log-dev-zero": (_nothing, ["validate", "model.json", "ctrl.json", "/dev/zero"], "dev/zero"),
    "validate-model-K-string": (
        _write("bad.json", _model_with(K="0.946")),
        ["validate", "bad.json", "ctrl.json", "rec.csv"],
        "JSON number",
    ),
    # --- issue 21: data loss, silent wrong models, hangs, silent nonsense ---
    "run-over-a-crash-log": (
        _write("old.csv.partial", "t,r,y,u,t_actual,lateness_ms,compute_ms,missed,flags\n0,1.0,0.0,2.5,0,0,0.1,0,0\n"),
        ["run", "ctrl.json", "--backend", "sim", "-o", "old.csv"],
        "never overwritten",
    ),
    "experiment-over-a-crash-log": (
        _write("e.csv.partial", "t,r,y,u,t_actual,lateness_ms,compute_ms,missed,flags\n"),
        SIM_STEP + ["-o", "e.csv"],
        "never overwritten",
    ),
    "run-over-a-crash-log-link": (  # a dangling link at the partial's name is somebody's too
        lambda ws: os.symlink(ws / "gone.csv", ws / "new.csv.partial"),
        ["run", "ctrl.json", "--backend", "sim", "-o", "new.csv"],
        "never overwritten",
    ),
    "design-ci95-without-intervals": (
        _nothing,
        ["design", "model.json", "--method", "pidnn-opt", "--robust", "--robust-set", "ci95"],
        "no 95 % intervals",
    ),
    "design-ci95-empty-intervals": (
        _write("m2.json", _model_with(ci95={})),
        ["design", "m2.json", "--method", "pidnn-opt", "--robust", "--robust-set", "ci95"],
        "no 95 % intervals",
    ),
    "identify-fifo": (lambda ws: os.mkfifo(ws / "rec.fifo"), ["identify", "rec.fifo"], "pipe"),
    "identify-fifo-named-csv": (lambda ws: os.mkfifo(ws / "pipe.csv"), ["identify", "pipe.csv"], "pipe"),
    "identify-socket": (lambda ws: _unix_socket(ws / "rec.sock"), ["identify", "rec.sock"], "socket"),
    "experiment-step-of-size-zero": (
        _nothing,
        SIM_STEP[:7] + ["1", "--to", "1"] + SIM_STEP[10:] + ["-o", "e.csv"],
        "size zero",
    ),
    "experiment-step-of-size-zero-negative": (
        _nothing,
        SIM_STEP[:7] + ["-0.5", "--to", "-0.5"] + SIM_STEP[10:] + ["-o", "e.csv"],
        "size zero",
    ),
    "tdms-time-unit-unknown": (
        lambda ws: _tdms(ws / "odd.tdms", time_unit="furlong"),
        ["identify", "odd.tdms", "--time", "rec/Time", "--input", "rec/u", "--output", "rec/y"],
        "accepted units",
    ),
    "run-watchdog-line-not-a-line": (
        _nothing,
        ["run", "ctrl.json", "--backend", "daq", "--watchdog-line", "Dev1/ao1", "-o", "old.csv"],
        "one digital line",
    ),
}


def _unix_socket(path):
    import socket

    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    sock.bind(str(path))
    sock.close()  # the socket file stays on disk


def _tdms(path, time_unit="s", scale=1.0, seed=11, plant=(0.946, 0.4425, 0.0325)):
    """A TDMS step record of a seeded plant whose time channel is in ``time_unit`` (``scale`` per s)."""
    from nptdms import ChannelObject, TdmsWriter

    t, u, y = step_record(*plant, noise_v=0.01, seed=seed)
    with TdmsWriter(str(path)) as writer:
        writer.write_segment([
            ChannelObject("rec", "Time", np.asarray(t) * scale, properties={"unit_string": time_unit}),
            ChannelObject("rec", "u", np.asarray(u), properties={"unit_string": "V"}),
            ChannelObject("rec", "y", np.asarray(y), properties={"unit_string": "V"})])


@pytest.mark.parametrize("case", list(CASES), ids=list(CASES))
def test_hostile_case_is_refused_and_changes_nothing(case, originals, tmp_path, monkeypatch, capsys):
    ws = tmp_path / "ws"
    shutil.copytree(originals, ws)
    setup, argv, expect = CASES[case]
    setup(ws)
    monkeypatch.chdir(ws)
    before = _snapshot(ws)
    code, out, err = _call(argv, capsys)
    _assert_refused(code, err, before, _snapshot(ws), expect)


def test_second_pipeline_into_a_locked_folder_is_refused(originals, tmp_path, monkeypatch, capsys):
    ws = tmp_path / "ws"
    shutil.copytree(originals, ws)
    monkeypatch.chdir(ws)
    lock = output_folder_lock(ws / "p")  # the first run, still writing
    try:
        before = _snapshot(ws)
        code, out, err = _call(["pipeline", "rec.csv", "--out", "p"], capsys)
        _assert_refused(code, err, before, _snapshot(ws), "another servotune run is writing")
    finally:
        lock.release()
    assert not (ws / ".p.lock").exists()


@pytest.mark.parametrize("argv", [["identify", "rec.csv", "-o", "old.csv"],
                                  ["design", "model.json", "-o", "ctrl.json"],
                                  ["run", "ctrl.json", "--backend", "sim", "-o", "old.csv"]],
                         ids=["identify", "design", "run"])
@pytest.mark.parametrize("err_no", [errno.ENOSPC, errno.EACCES, errno.EROFS], ids=["ENOSPC", "EACCES", "EROFS"])
def test_write_failures_end_as_one_error_line_with_the_path(argv, err_no, originals, tmp_path, monkeypatch, capsys):
    ws = tmp_path / "ws"
    shutil.copytree(originals, ws)
    monkeypatch.chdir(ws)

    def fail(fd):
        raise OSError(err_no, os.strerror(err_no))

    monkeypatch.setattr(os, "fsync", fail)
    before = _snapshot(ws)
    code, out, err = _call(argv, capsys)
    after = _snapshot(ws)
    if argv[0] == "run":
        # A run's rows go to LOG.partial as it runs (they must survive a crash): that file is the
        # data up to the failure and stays; the user's old file must still be untouched.
        partial = after.pop(argv[-1] + ".partial")
        assert partial.startswith(b"t,r,y,u"), partial[:40]
    _assert_refused(code, err, before, after, f"{argv[-1]}: {os.strerror(err_no)}")


# --- legitimate but odd: exit 0 and a warning that names the problem ---------------------------

def _clipped(ws):
    t, u, y = step_record(0.946, 0.4425, 0.0325, noise_v=0.01, seed=5)
    (ws / "odd.csv").write_text(_csv_text(t, u, np.minimum(y, 1.0)))


def _rpm_unlabelled(ws):
    t, u, y = step_record(0.946, 0.4425, 0.0325, noise_v=0.01, seed=5)
    (ws / "odd.csv").write_text(_csv_text(t, u, 200.0 * y))


def _blip_last_row(ws):
    t, u, y = step_record(0.946, 0.4425, 0.0325, noise_v=0.01, seed=5)
    u = u.copy()
    u[-1] = 0.0
    (ws / "odd.csv").write_text(_csv_text(t, u, y))


def _fast_lag_20ms(ws):
    t, u, y = step_record(0.946, 1e-4, 0.0, noise_v=0.01, seed=5, sample_time_s=0.02)
    (ws / "odd.csv").write_text(_csv_text(t, u, y))


ODD = {
    "clipped-at-1V": (_clipped, ["identify", "odd.csv"], "clipped"),
    "rpm-without-units": (_rpm_unlabelled, ["identify", "odd.csv"], "exceeds the converter range"),
    "utf16-record": (lambda ws: (ws / "odd.csv").write_bytes((ws / "rec.csv").read_text().encode("utf-16")),
                     ["identify", "odd.csv"], None),
    "units-row-ms": (_write("odd.csv", lambda ws: "t,u,y\nms,V,V\n" + "".join(
        f"{float(a) * 1000!r},{b},{c}" + "\n" for a, b, c in
        (line.split(",") for line in (ws / "rec.csv").read_text().split("\n")[1:] if line))),
                     ["identify", "odd.csv"], "in ms"),
    "blip-on-last-row": (_blip_last_row, ["identify", "odd.csv"], None),
    "delay-dominant-L-10s": (_write("odd.json", _model_with(L=10.0)), ["design", "odd.json"], "delay-dominant"),
    "T-at-lower-bound": (_fast_lag_20ms, ["identify", "odd.csv"], "lower search bound"),
    "negative-gain-allowed": (_write("odd.json", _model_with(K=-0.946)),
                              ["design", "odd.json", "--allow-negative-gain"], "reverse-acting"),
}


@pytest.mark.parametrize("case", list(ODD), ids=list(ODD))
def test_odd_but_legitimate_input_runs_with_a_warning(case, originals, tmp_path, monkeypatch, capsys):
    ws = tmp_path / "ws"
    shutil.copytree(originals, ws)
    setup, argv, warning = ODD[case]
    setup(ws)
    monkeypatch.chdir(ws)
    before = _snapshot(ws)
    code, out, err = _call(argv, capsys)
    assert code == 0 and "Traceback" not in err and "error:" not in err, err
    assert _snapshot(ws) == before  # nothing was asked to be written
    warnings = [line for line in err.splitlines() if line.startswith("warning:")]
    if warning is None:  # nothing to say: in particular no "does not settle" for a one-sample blip
        assert not any("settles" in w for w in warnings), warnings
    else:
        assert any(warning in w for w in warnings), err


def test_rpm_record_warns_once_not_per_sample(originals, tmp_path, monkeypatch, capsys):
    ws = tmp_path / "ws"
    shutil.copytree(originals, ws)
    _rpm_unlabelled(ws)
    monkeypatch.chdir(ws)
    code, out, err = _call(["identify", "odd.csv"], capsys)
    assert code == 0
    assert sum("converter range" in line for line in err.splitlines()) == 1
    assert "clipped" not in err


# --- hypothesis: drawn option values, model files and CSV bytes --------------------------------

NUMBER_TEXT = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.integers(-10**6, 10**6).map(str),
    st.sampled_from(["nan", "-inf", "1e400", "-0", "0x10", "", " ", "1,5", "abc", "1e-320"]),
)
OPTIONS = [("design", "model.json", "--ts"), ("design", "model.json", "--u-min"), ("design", "model.json", "--load"),
           ("identify", "rec.csv", "--range-v"), ("identify", "rec.csv", "--rpm-per-volt"),
           ("identify", "rec.csv", "--max-delay"), ("simulate", "model.json ctrl.json", "--noise"),
           ("simulate", "model.json ctrl.json --noise 1", "--seed"),
           ("simulate", "model.json ctrl.json --scenario load", "--load")]
FAST = settings(max_examples=25, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])


def _contract(code, err, before, after):
    """Either success with no file touched (nothing was asked to be written), or a clean refusal."""
    assert "Traceback" not in err, err
    if code == 0:
        assert after == before and "error:" not in err, err
    else:
        _assert_refused(code, err, before, after)


@pytest.fixture
def workspace(originals, tmp_path, monkeypatch):
    ws = tmp_path / "ws"
    shutil.copytree(originals, ws)
    monkeypatch.chdir(ws)
    return ws


@FAST
@given(option=st.sampled_from(OPTIONS), value=NUMBER_TEXT)
def test_drawn_option_values_keep_the_contract(option, value, workspace, capsys):
    command, positional, flag = option
    argv = [command, *positional.split(), f"{flag}={value}"]
    if command == "identify" and flag == "--max-delay":
        argv += ["--method", "lsq"]
    before = _snapshot(workspace)
    code, out, err = _call(argv, capsys)
    _contract(code, err, before, _snapshot(workspace))


JSON_VALUE = st.recursive(
    st.one_of(st.none(), st.booleans(), st.floats(allow_nan=False), st.integers(), st.text(max_size=8)),
    lambda inner: st.one_of(st.lists(inner, max_size=3), st.dictionaries(st.text(max_size=4), inner, max_size=3)),
    max_leaves=6)


@FAST
@given(key=st.sampled_from(["K", "T", "L", "ci95", "schema"]), value=JSON_VALUE)
def test_drawn_model_files_keep_the_contract(key, value, workspace, capsys):
    (workspace / "drawn.json").write_text(json.dumps({**MODEL, key: value}))
    before = _snapshot(workspace)
    code, out, err = _call(["design", "drawn.json"], capsys)
    _contract(code, err, before, _snapshot(workspace))


@FAST
@given(key=st.sampled_from(["sample_time_s", "Kp", "Ki", "u_min_v", "u_max_v", "kind", "form", "model"]),
       value=JSON_VALUE)
def test_drawn_controller_files_keep_the_contract(key, value, workspace, capsys):
    (workspace / "drawn.json").write_text(_ctrl_with(workspace, **{key: value}))
    before = _snapshot(workspace)
    code, out, err = _call(["simulate", "model.json", "drawn.json"], capsys)
    _contract(code, err, before, _snapshot(workspace))


@FAST
@given(data=st.binary(max_size=2000), keep=st.integers(0, 400))
def test_drawn_csv_bytes_keep_the_contract(data, keep, workspace, capsys):
    # Random bytes, and a good record with random bytes spliced in.
    good = (workspace / "rec.csv").read_bytes()
    (workspace / "drawn.csv").write_bytes(data if keep % 2 else good[:keep * 20] + data + good[keep * 20:])
    before = _snapshot(workspace)
    code, out, err = _call(["identify", "drawn.csv"], capsys)
    _contract(code, err, before, _snapshot(workspace))


def test_longest_legal_output_name_is_written(originals, tmp_path, monkeypatch, capsys):
    # 255 bytes is legal; the temporary name built from it must still fit the file system.
    ws = tmp_path / "ws"
    shutil.copytree(originals, ws)
    monkeypatch.chdir(ws)
    name = "é" * 125 + ".json"  # 250 + 5 bytes in UTF-8
    assert len(os.fsencode(name)) == 255
    code, out, err = _call(["design", "model.json", "-o", name], capsys)
    assert code == 0, err
    assert json.loads((ws / name).read_text())["schema"] == CONTROLLER_SCHEMA
    assert not [p for p in ws.iterdir() if p.name.startswith(".")]  # no temporary left


HEADERS = st.sampled_from(["t,u,y", "time,input,output", "Time (s),Voltage (V),Speed (RPM)", "y,y,y", ",,",
                           "a,b,c", "t,u", "t,u,y,extra", "t;u;y", "0,1,2"])
UNITS = st.sampled_from([None, "s,V,V", "ms,V,RPM", "us,mV,rad/s", "s,V,degC", "h,V,V", ",,", "s,V"])
CELLS = st.one_of(st.floats(allow_nan=True, allow_infinity=True, width=32).map(repr),
                  st.sampled_from(["", "x", "1,5", "1e999", "-0", "nan"]))


@FAST
@given(header=HEADERS, units=UNITS, bad_rows=st.lists(st.tuples(st.integers(0, 59), st.integers(0, 2), CELLS),
                                                       max_size=3),
       time_scale=st.sampled_from([1.0, 1e3, -1.0, 0.0]))
def test_drawn_structured_csv_keeps_the_contract(header, units, bad_rows, time_scale, workspace, capsys):
    # A small step record with a drawn header, units row, time axis and a few spoiled cells.
    rows = [[repr(0.01 * k * time_scale), "0.5" if k < 15 else "1.5",
             repr(0.47 + (0.9 * (1 - np.exp(-(k - 15) / 8.0)) if k >= 15 else 0.0) + 0.003 * np.sin(7 * k))]
            for k in range(60)]
    for row, col, cell in bad_rows:
        rows[row][col] = cell
    lines = [header] + ([units] if units else []) + [",".join(r) for r in rows]
    (workspace / "drawn.csv").write_text("\n".join(lines) + "\n")
    before = _snapshot(workspace)
    code, out, err = _call(["identify", "drawn.csv"], capsys)
    _contract(code, err, before, _snapshot(workspace))


# --- issue 21: time units wherever they are stated; locks; a sim experiment at a long Ts -------


def _plant(seed):
    """A plant the tests do not name: drawn around the paper's."""
    rng = np.random.default_rng(seed)
    return (float(rng.uniform(0.6, 1.4)), float(rng.uniform(0.2, 0.8)), float(rng.uniform(0.01, 0.06)))


def _identified(argv, capsys):
    code, out, err = _call(argv + ["--json"], capsys)
    assert code == 0 and "Traceback" not in err, err
    return json.loads(out), err


@pytest.mark.parametrize("seed", [101, 202, 303])
@pytest.mark.parametrize("unit, scale", [("ms", 1e3), ("s", 1.0), ("min", 1 / 60), ("h", 1 / 3600)],
                         ids=["ms", "s", "min", "h"])
def test_a_tdms_time_channel_unit_string_is_honoured(tmp_path, capsys, unit, scale, seed):
    plant = _plant(seed)
    _tdms(tmp_path / "r.tdms", time_unit=unit, scale=scale, seed=seed, plant=plant)
    found, err = _identified(["identify", str(tmp_path / "r.tdms"), "--time", "rec/Time", "--input", "rec/u",
                              "--output", "rec/y"], capsys)
    assert found["T"] == pytest.approx(plant[1], rel=0.05) and found["K"] == pytest.approx(plant[0], rel=0.05)
    assert (f"in {unit}" in err) is (unit != "s"), err  # the conversion is said


@pytest.mark.parametrize("seed", [7, 8])
@pytest.mark.parametrize("header, scale", [("Time (h),u,y", 1 / 3600), ("Zeit [min],u,y", 1 / 60),
                                            ("time (ms),u,y", 1e3)], ids=["h", "min", "ms"])
def test_a_time_unit_in_a_csv_header_is_honoured(tmp_path, capsys, header, scale, seed):
    plant = _plant(seed)
    t, u, y = step_record(*plant, noise_v=0.01, seed=seed)
    (tmp_path / "r.csv").write_text(_csv_text(np.asarray(t) * scale, u, y, header=header))
    found, _ = _identified(["identify", str(tmp_path / "r.csv")], capsys)
    assert found["T"] == pytest.approx(plant[1], rel=0.05)


@pytest.mark.parametrize("seed", [21, 22])
def test_an_index_column_named_like_time_is_not_the_time(tmp_path, capsys, seed):
    """Issue 21: ``Zeit,t,u,y`` whose Zeit counts samples gave T = 44.4 s (Zeit taken as seconds)."""
    plant = _plant(seed)
    t, u, y = step_record(*plant, noise_v=0.01, seed=seed)
    t, u, y = (np.asarray(v).tolist() for v in (t, u, y))
    rows = "".join(f"{k},{a!r},{b!r},{c!r}\n" for k, (a, b, c) in enumerate(zip(t, u, y)))
    (tmp_path / "r.csv").write_text("Zeit,t,u,y\n" + rows)
    found, _ = _identified(["identify", str(tmp_path / "r.csv")], capsys)
    assert found["T"] == pytest.approx(plant[1], rel=0.05)
    (tmp_path / "r2.csv").write_text("t,Zeit,u,y\n" + "".join(  # the other order too
        f"{a!r},{k},{b!r},{c!r}\n" for k, (a, b, c) in enumerate(zip(t, u, y))))
    assert _identified(["identify", str(tmp_path / "r2.csv")], capsys)[0]["T"] == pytest.approx(plant[1], rel=0.05)


@pytest.mark.parametrize("argv", [["run", "ctrl.json", "--backend", "sim", "-o", "old.csv"],
                                  SIM_STEP + ["-o", "old.csv"]], ids=["run", "experiment"])
def test_a_second_writer_of_one_log_is_refused_by_a_lock(argv, originals, tmp_path, monkeypatch, capsys):
    """Issue 21: two 'run -o log.csv' at once left a mix of both logs."""
    ws = tmp_path / "ws"
    shutil.copytree(originals, ws)
    monkeypatch.chdir(ws)
    lock = output_folder_lock(ws / "old.csv", "log")  # the first run, still writing
    try:
        before = _snapshot(ws)
        code, out, err = _call(argv, capsys)
        _assert_refused(code, err, before, _snapshot(ws), "another servotune run is writing this log")
    finally:
        lock.release()
    assert _call(argv, capsys)[0] == 0  # and once it is done, the next one runs


def test_a_crash_log_survives_and_the_next_run_is_refused_until_it_is_moved(originals, tmp_path, monkeypatch, capsys):
    ws = tmp_path / "ws"
    shutil.copytree(originals, ws)
    monkeypatch.chdir(ws)
    crash = "t,r,y,u,t_actual,lateness_ms,compute_ms,missed,flags\n" + "".join(
        f"{k * 0.01:.2f},1.0,0.5,2.0,{k * 0.01:.2f},0,0.1,0,0\n" for k in range(272))
    (ws / "run.csv.partial").write_text(crash)
    code, _, err = _call(["run", "ctrl.json", "--backend", "sim", "-o", "run.csv"], capsys)
    assert code == 2 and "never overwritten" in err and (ws / "run.csv.partial").read_text() == crash
    assert not (ws / "run.csv").exists()
    os.rename(ws / "run.csv.partial", ws / "crash.csv")
    assert _call(["run", "ctrl.json", "--backend", "sim", "-o", "run.csv"], capsys)[0] == 0


@pytest.mark.parametrize("ts", ["0.13", "0.2", "0.5"])
def test_a_sim_experiment_at_a_long_sample_time_is_not_refused_for_the_cards_watchdog(originals, tmp_path,
                                                                                   monkeypatch, capsys, ts):
    ws = tmp_path / "ws"
    shutil.copytree(originals, ws)
    monkeypatch.chdir(ws)
    code, out, err = _call(["experiment", "step", "--backend", "sim", "--model", "model.json", "--from", "0",
                            "--to", "1", "--duration", "20", "--sample-time", ts, "-o", "e.csv"], capsys)
    assert code == 0 and "error:" not in err, err
    # On the card, the default watchdog follows a long Ts; an explicit one too short is still refused.
    code, _, err = _call(["experiment", "step", "--backend", "daq", "--from", "0", "--to", "1", "--duration", "20",
                          "--sample-time", ts, "--watchdog", "0.1", "-o", "d.csv"], capsys)
    assert code == 2 and "at least two samples" in err
