"""``servotune design`` and ``servotune simulate`` end to end (in-process, through cli.main)."""

import json

import numpy as np
import pytest

from servotune.cli import main
from servotune.kernel.controller_file import load_controller_file
from servotune.kernel.model_file import write_model_file
from servotune.kernel.pidnn import PidnnController

REQUIRED_SEGMENT_KEYS = {"name", "overshoot_percent", "settling_time_s", "steady_state_error_rpm",
                         "bound_continuous_s", "bound_settling_time_s", "settling_ratio", "rise_time_s",
                         "iae", "ise", "itae", "total_variation_u", "peak_abs_u_v"}


@pytest.fixture
def model_file(tmp_path):
    path = tmp_path / "model.json"
    write_model_file(path, {"K": 0.946, "T": 0.4425, "L": 0.0325, "method": "paper",
                            "ci95": {"K": [0.9, 1.0], "T": [0.42, 0.46], "L": [0.03, 0.035]}})
    return path


def _json(capsys, argv):
    assert main(argv) == 0
    return json.loads(capsys.readouterr().out)


def test_kuhn_parallel_json_and_file(model_file, tmp_path, capsys):
    out = tmp_path / "kuhn.json"
    data = _json(capsys, ["design", str(model_file), "--method", "kuhn", "-o", str(out), "--json"])
    assert data["schema"] == "servotune.controller/1"
    assert data["form"] == "parallel" and data["method"] == "kuhn"
    assert (round(data["Kp"], 4), round(data["Ki"], 4), round(data["Kd"], 5)) == (1.0571, 3.3719, 0.08385)
    assert data["model"] == {"K": 0.946, "T": 0.4425, "L": 0.0325} and data["sample_time_s"] == 0.01
    assert set(data["metrics"]) == {"step", "profile", "load"}
    for segments in data["metrics"].values():
        for seg in segments:
            assert REQUIRED_SEGMENT_KEYS <= set(seg)
    step = data["metrics"]["step"][0]
    assert 18 < step["settling_ratio"] < 27 and step["bound_settling_time_s"] == pytest.approx(0.09)
    ctrl, on_disk = load_controller_file(out)
    assert on_disk["Kp"] == data["Kp"] and ctrl.ki_per_s == pytest.approx(data["Ki"])


def test_paper_table1(model_file, capsys):
    data = _json(capsys, ["design", str(model_file), "--paper-table1", "--json"])
    assert data["form"] == "ideal" and data["paper_table1"] is True
    assert (round(data["Kp"], 3), round(data["Ki"], 3), round(data["Kd"], 5)) == (1.057, 3.125, 0.08016)


def test_ideal_form_same_controller(model_file, tmp_path, capsys):
    a, b = tmp_path / "a.json", tmp_path / "b.json"
    assert main(["design", str(model_file), "-o", str(a)]) == 0
    assert main(["design", str(model_file), "--form", "ideal", "-o", str(b)]) == 0
    capsys.readouterr()
    ca, _ = load_controller_file(a)
    cb, db = load_controller_file(b)
    assert db["form"] == "ideal" and db["Ki"] == pytest.approx(1 / (0.66 * 0.475))
    assert (cb.kp, cb.ki_per_s, cb.kd_s) == pytest.approx((ca.kp, ca.ki_per_s, ca.kd_s))


@pytest.mark.parametrize("method", ["kuhn-fast", "kuhn-pi", "simc", "amigo", "zn", "cohen-coon", "imc"])
def test_every_pid_method_writes_a_loadable_file(model_file, tmp_path, capsys, method):
    out = tmp_path / f"{method}.json"
    assert main(["design", str(model_file), "--method", method, "-o", str(out)]) == 0
    text = capsys.readouterr().out
    assert method in text and "settle" in text
    _, data = load_controller_file(out)
    assert data["kind"] == "pid" and data["rule"] and len(data["metrics"]["profile"]) == 3


def test_pidnn_from_kuhn(model_file, capsys):
    data = _json(capsys, ["design", str(model_file), "--method", "pidnn", "--json"])
    g = data["initial_pid"]
    expected = PidnnController.from_pid(g["Kp"], g["Ki"], g["Kd"])
    assert data["kind"] == "pidnn"
    np.testing.assert_allclose(np.ravel(data["input_weights"]), np.ravel(expected.input_weights))
    assert data["output_weights"] == [1.0, 1.0, 1.0] and data["scaling"]["y_scale_v"] == 10.0


def test_pidnn_opt_is_wired_to_design_optimise(model_file, capsys, monkeypatch):
    import servotune.design.optimise

    calls = {}

    class Fake:
        controller = PidnnController.from_pid(2.0, 5.0, 0.05)

        def to_dict(self):
            return {"objective": 0.5, "solve_time_s": 0.1}

    def fake(model, **kwargs):
        calls.update(kwargs, model=model)
        kwargs["progress"]("working")
        return Fake()

    monkeypatch.setattr(servotune.design.optimise, "optimise_pidnn", fake)
    assert main(["design", str(model_file), "--method", "pidnn-opt", "--robust", "--json"]) == 0
    captured = capsys.readouterr()
    data = json.loads(captured.out)
    assert "progress: working" in captured.err
    # The default robust set is the grid (ci95 None lets the optimiser build it) ...
    assert calls["robust"] is True and calls["ci95"] is None and calls["sample_time_s"] == 0.01
    assert data["optimisation"]["objective"] == 0.5 and data["method"] == "pidnn-opt"
    assert data["input_weights"][0][0] == pytest.approx(2.0)
    # ... and --robust-set ci95 hands over the model file's intervals.
    assert main(["design", str(model_file), "--method", "pidnn-opt", "--robust", "--robust-set", "ci95"]) == 0
    assert calls["ci95"]["K"] == [0.9, 1.0]


def test_pid_path_is_robust_by_construction_and_takes_its_set(model_file, tmp_path, capsys, monkeypatch):
    """``--method pid-path`` designs over the grid by default and over the file's intervals with
    ``--robust --robust-set ci95``; the file is a pid-path controller (the LP and its checks are
    replaced here by a fake: tests/design/test_path_design.py runs them)."""
    import servotune.design.methods as methods
    from servotune.design.path_design import PathDesign
    from servotune.kernel.path_pid import PathPidController

    seen = []

    def fake_design(model, models, *args, **kwargs):
        seen.append(list(models))
        return PathDesign(PathPidController(8.0, 16.0, 0.08, 5.0, (3.0, -2.0)), 4.5, -0.01, (), 1.7, 3.9, ())

    monkeypatch.setattr(methods, "design_path_pid", fake_design)
    monkeypatch.setattr(methods, "path_verification", lambda *a, **k: {"ok": True, "worst_paper_ratio": 4.5})
    out = tmp_path / "path.json"
    assert main(["design", str(model_file), "--method", "pid-path", "-o", str(out)]) == 0
    assert main(["design", str(model_file), "--method", "pid-path", "--robust", "--robust-set", "ci95",
                 "-o", str(tmp_path / "ci.json")]) == 0
    capsys.readouterr()
    ctrl, data = load_controller_file(out)
    assert type(ctrl) is PathPidController and data["kind"] == "pid-path" and data["verification"]["ok"]
    grid, intervals = seen
    assert len(grid) == 27 and max(m.gain for m in grid) == pytest.approx(0.946 * 1.2)
    assert max(m.gain for m in intervals) == pytest.approx(1.0)  # the file's 95 % interval of K


def test_mat_export(model_file, tmp_path, capsys):
    from scipy.io import loadmat

    mat = tmp_path / "k.mat"
    assert main(["design", str(model_file), "--form", "ideal", "--mat", str(mat)]) == 0
    capsys.readouterr()
    v = {k: (np.squeeze(x) if isinstance(x, np.ndarray) and x.dtype != object else x)
         for k, x in loadmat(mat).items()}
    assert float(v["Kp"]) == pytest.approx(1.0570825) and float(v["I"]) == pytest.approx(1 / (0.66 * 0.475))
    assert float(v["Ki"]) == pytest.approx(3.371874, rel=1e-6) and float(v["Ts"]) == 0.01
    assert str(v["form"]) == "ideal" and float(v["L"]) == 0.0325
    nn = tmp_path / "nn.mat"
    assert main(["design", str(model_file), "--method", "pidnn", "--mat", str(nn)]) == 0
    capsys.readouterr()
    assert loadmat(nn)["W"].shape == (3, 2)


@pytest.mark.parametrize("argv,message", [
    (["--method", "simc", "--paper-table1"], "paper-table1"),
    (["--robust"], "robust"),
    (["--method", "pidnn", "--form", "ideal"], "form"),
    (["--ts", "0"], "--ts"),
    (["--u-min", "5", "--u-max", "1"], "u-min"),
    (["--method", "lqr"], "invalid choice"),
], ids=["table1-simc", "robust-kuhn", "pidnn-form", "ts", "limits", "method"])
def test_usage_mistakes_exit_2(model_file, capsys, argv, message):
    assert_exit_2(capsys, ["design", str(model_file)] + argv, message)


def assert_exit_2(capsys, argv, message):
    try:
        code = main(argv)
    except SystemExit as exc:  # argparse's own mistakes
        code = exc.code
    err = capsys.readouterr().err
    assert code == 2 and err.startswith("error:") and message in err and "Traceback" not in err


def test_bad_files_exit_2_and_keep_existing_output(tmp_path, capsys):
    assert_exit_2(capsys, ["design", str(tmp_path / "missing.json")], "missing.json")
    bad = tmp_path / "bad.json"
    bad.write_text('{"schema": "servotune.model/1", "K": 1.0, "T": -1, "L": 0.1}')
    assert_exit_2(capsys, ["design", str(bad)], "bad.json")
    nodelay = tmp_path / "nodelay.json"
    write_model_file(nodelay, {"K": 1.0, "T": 0.4, "L": 0.0})
    existing = tmp_path / "ctrl.json"
    existing.write_text("keep me")
    assert_exit_2(capsys, ["design", str(nodelay), "--method", "zn", "-o", str(existing)], "dead time")
    assert existing.read_text() == "keep me"
    assert_exit_2(capsys, ["design", str(nodelay), "-o", str(tmp_path / "no" / "dir.json")], "does not exist")


def test_simulate_json_matches_design_metrics(model_file, tmp_path, capsys):
    ctrl = tmp_path / "kuhn.json"
    design = _json(capsys, ["design", str(model_file), "-o", str(ctrl), "--json"])
    for scenario in ("step", "profile", "load"):
        sim = _json(capsys, ["simulate", str(model_file), str(ctrl), "--scenario", scenario, "--json"])
        assert sim["scenario"] == scenario and sim["segments"] == design["metrics"][scenario]
    load = _json(capsys, ["simulate", str(model_file), str(ctrl), "--scenario", "load", "--load", "0.6", "--json"])
    seg = load["segments"][-1]
    assert seg["name"] == "load" and seg["load_step_v"] == -0.6  # a 0.6 V braking load
    assert seg["peak_deviation_rpm"] > design["metrics"]["load"][-1]["peak_deviation_rpm"]


def test_simulate_noise_and_plot(model_file, tmp_path, capsys):
    ctrl = tmp_path / "nn.json"
    assert main(["design", str(model_file), "--method", "pidnn", "-o", str(ctrl)]) == 0
    capsys.readouterr()
    plot = tmp_path / "r.png"
    noisy = _json(capsys, ["simulate", str(model_file), str(ctrl), "--noise", "2", "--plot", str(plot),
                           "--zoom", "0.5", "--json"])
    assert plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    clean = _json(capsys, ["simulate", str(model_file), str(ctrl), "--json"])
    assert noisy["segments"][0]["iae"] != clean["segments"][0]["iae"]
    assert_exit_2(capsys, ["simulate", str(model_file), str(ctrl), "--load", "0.2"], "--scenario load only")
    assert_exit_2(capsys, ["simulate", str(model_file), str(ctrl), "--noise", "-1"], "noise")
    assert_exit_2(capsys, ["simulate", str(model_file), str(model_file)], "schema")
