"""``servotune simulate --steps`` and ``--reference``: any set-points a user asks for, and the margins."""

import contextlib
import io
import json

import pytest

from servotune.cli import main
from servotune.design.envelope import simulate_steps
from servotune.design.margins import loop_margins
from servotune.kernel.controller_file import controller_to_dict, write_controller_file
from servotune.kernel.model import PAPER_MODEL
from servotune.kernel.model_file import write_model_file
from servotune.kernel.pid import PidController


def _run(argv):
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(argv)
    return code, out.getvalue(), err.getvalue()


@pytest.fixture
def files(tmp_path):
    model = tmp_path / "model.json"
    write_model_file(model, PAPER_MODEL.to_dict())
    ctrl = PidController(2.0, 8.0, 0.05, 0.01)
    path = tmp_path / "pid.json"
    write_controller_file(path, controller_to_dict(ctrl, "pid-test", PAPER_MODEL))
    return model, path, ctrl


def test_steps_json_are_the_library_figures(files):
    model, path, ctrl = files
    code, out, err = _run(["simulate", str(model), str(path), "--steps", "0:20,0:800,800:790,1200:0", "--json"])
    assert code == 0, err
    data = json.loads(out)
    expected = simulate_steps(ctrl, PAPER_MODEL, [(0, 20), (0, 800), (800, 790), (1200, 0)])
    assert [(s["from_rpm"], s["to_rpm"]) for s in data["steps"]] == [(0, 20), (0, 800), (800, 790), (1200, 0)]
    for row, ref in zip(data["steps"], expected):
        assert row["overshoot_percent"] == pytest.approx(ref.overshoot_percent)
        assert row["ok"] == ref.ok and row["held_input_limit_s"] == ref.limit_s
    assert data["margins"]["ms"] == pytest.approx(loop_margins(ctrl, PAPER_MODEL).ms)


def test_steps_table_and_margins_on_stdout(files):
    model, path, _ = files
    code, out, err = _run(["simulate", str(model), str(path), "--steps", "0:50"])
    assert code == 0, err
    assert "0 → 50" in out and "margins: GM" in out


@pytest.mark.parametrize("extra, text", [
    (["--steps", "5:5"], "size zero"),
    (["--steps", "0:50:60"], "FROM:TO"),
    (["--steps", "0:5000"], "cannot be held"),
    (["--steps", "0:50", "--plot", "x.png"], "--plot"),
    (["--steps", "0:50", "--reference", "r.csv"], "not both"),
    (["--steps", "0:50", "--scenario", "load"], "--scenario"),
    (["--duration", "3"], "--reference"),
])
def test_bad_step_options_are_one_error_line(files, tmp_path, extra, text, monkeypatch):
    model, path, _ = files
    monkeypatch.chdir(tmp_path)
    code, out, err = _run(["simulate", str(model), str(path), *extra])
    assert code == 2 and err.startswith("error:") and err.count("\n") == 1 and text in err, err
    assert not (tmp_path / "x.png").exists()


def test_reference_file_is_simulated_with_its_segments(files, tmp_path):
    model, path, _ = files
    ref = tmp_path / "ref.csv"
    ref.write_text("t,r_rpm\n0,0\n0.5,300\n3,1000\n")
    code, out, err = _run(["simulate", str(model), str(path), "--reference", str(ref), "--json"])
    assert code == 0, err
    data = json.loads(out)
    assert data["scenario"] == "reference"
    assert [(s["from_rpm"], s["to_rpm"]) for s in data["segments"]] == [(0.0, 300.0), (300.0, 1000.0)]
    assert data["segments"][-1]["end_s"] == pytest.approx(6.0)
