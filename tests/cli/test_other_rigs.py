"""Rigs that are not the CE110, from records generated here from stated models: a 0–24 V drive
with speed in RPM, a thermal plant in °C with a 0–100 % heater, a quadrature-encoder speed in
rad/s. Each goes identify → design → simulate → validate with one set of units, no spurious
warning, and validate of the designed controller run on its own plant says AGREE."""

import json
from dataclasses import dataclass

import pytest

from servotune.cli import main
from servotune.kernel.controller_file import load_controller_file
from tests.cli.rig_plants import Plant, closed_loop_log, step_record


@dataclass(frozen=True)
class Case:
    plant: Plant
    ts_s: float
    header: str
    u_levels: tuple
    hold_s: float
    noise: float
    y_unit: str
    u_unit: str
    u_range: tuple
    setpoints: tuple
    design_args: tuple = ()


CASES = {
    # a DC motor on a 0–24 V drive, speed in RPM, with the affine offset of an operating-point fit
    "drive-24V-rpm": Case(Plant(150.0, 0.30, 0.02, offset=-161.0), 0.01, "Zeit,Spannung,Geschwindigkeit_rpm",
                          (12.0, 16.0), 3.0, 2.0, "rpm", "V", (0.0, 24.0), (2000.0, 2500.0, 2000.0)),
    # a small heater element: ambient 23 °C, 0.6 °C per %, 0–100 %; TCLab-style names. (Lags of
    # minutes, as a TCLab's, outlast the design's 5–15 s scenarios: see docs/guide/other-rigs.md.)
    "thermal-degC-percent": Case(Plant(0.6, 0.8, 0.1, offset=23.0), 0.02, "Time (s),Q1 (%),T1 (°C)",
                                 (20.0, 40.0), 6.0, 0.005, "degC", "%", (0.0, 100.0), (40.0, 46.0, 42.0),
                                 ("--ts", "0.02")),
    # an encoder speed in rad/s on a ±12 V drive
    "encoder-rad-s": Case(Plant(25.0, 0.12, 0.006), 0.01, "t,u,omega (rad/s)", (4.0, 6.0), 1.5, 0.05,
                          "rad/s", "V", (-12.0, 12.0), (100.0, 150.0, 120.0)),
}


def _cli(capsys, *argv):
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


@pytest.fixture(scope="module", params=list(CASES))
def rig(request, tmp_path_factory):
    case = CASES[request.param]
    root = tmp_path_factory.mktemp(request.param)
    t, u, y = step_record(case.plant, case.ts_s, case.u_levels, case.hold_s, noise=case.noise, seed=1)
    (root / "step.csv").write_text(case.header + "\n" + "\n".join(
        f"{float(a)!r},{float(b)!r},{float(c)!r}" for a, b, c in zip(t, u, y)) + "\n")
    return request.param, case, root


def test_identify_design_simulate_validate_in_one_set_of_units(rig, capsys):
    name, case, root = rig
    lo, hi = case.u_range
    code, out, err = _cli(capsys, "identify", root / "step.csv", "--u-range", lo, hi, "-o", root / "m.json", "--json")
    assert code == 0, err
    report = json.loads(out)
    k_unit = f"{case.y_unit}/{case.u_unit}"
    assert report["units"]["K"] == k_unit and report["rig"]["K_unit"] == k_unit
    assert report["K"] == pytest.approx(case.plant.gain, rel=0.02)
    assert report["T"] == pytest.approx(case.plant.lag_s, rel=0.05)
    assert report["offset"] == pytest.approx(case.plant.offset, abs=0.02 * case.plant.gain * max(case.u_levels) + 1e-9)
    # no spurious warning: no ±10 V range, no tacho conversion, no positional guess
    assert err == "", err
    assert f"{k_unit}" in _cli(capsys, "identify", root / "step.csv", "--u-range", lo, hi)[1]

    code, out, err = _cli(capsys, "design", root / "m.json", *case.design_args, "-o", root / "c.json")
    assert code == 0, err
    assert err == "" and f"K {report['K']:.4g} {k_unit}" in out and f"u in [{lo:g}, {hi:g}] {case.u_unit}" in out
    data = json.loads((root / "c.json").read_text())
    assert (data["u_min_v"], data["u_max_v"]) == (lo, hi) and data["rig"]["sensor"]["unit"] == case.y_unit
    assert data["model"]["K"] == pytest.approx(report["K"], rel=1e-12)  # K in the rig's units, as identified

    code, out, err = _cli(capsys, "simulate", root / "m.json", root / "c.json", "--json")
    assert code == 0 and err == "", err
    sim = json.loads(out)
    step = sim["segments"][0]
    assert step["y_unit"] == case.y_unit and "steady_state_error_rpm" not in step
    assert step["to_y"] == pytest.approx(data["rig"]["step"])  # the scenario step in the rig's unit
    assert abs(step["steady_state_error_y"]) < 0.01 * step["to_y"]
    assert step["overshoot_percent"] < 25.0

    controller, _ = load_controller_file(root / "c.json")
    t, r, u, y = closed_loop_log(controller, case.plant, case.ts_s, case.setpoints, 8 * case.hold_s / 3,
                                 noise=case.noise, seed=3)
    (root / "run.csv").write_text("t,r,u,y\n" + "\n".join(
        f"{float(a)!r},{float(b)!r},{float(c)!r},{float(d)!r}" for a, b, c, d in zip(t, r, u, y)) + "\n")
    code, out, err = _cli(capsys, "validate", root / "m.json", root / "c.json", root / "run.csv", "--json")
    assert code == 0, err
    result = json.loads(out)
    assert result["agrees"], result["warnings"]
    assert err == "" and result["initial"]["settled"]
    assert result["units"]["y"] == case.y_unit and "max_abs_speed_error_y" in result
    assert [s["name"] for s in result["steps"]] == ["accelerate" if case.setpoints[1] > case.setpoints[0]
                                                    else "decelerate", "decelerate"]
    assert result["steps"][0]["from_y"] == pytest.approx(case.setpoints[0])  # the initial condition, not 0
    code, out, err = _cli(capsys, "validate", root / "m.json", root / "c.json", root / "run.csv")
    assert "agree within the thresholds" in out and f"K={report['K']:.4g} {k_unit}" in out


def test_a_plant_other_than_the_model_is_named_in_the_rig_units(rig, capsys):
    name, case, root = rig
    lo, hi = case.u_range
    assert _cli(capsys, "identify", root / "step.csv", "--u-range", lo, hi, "-o", root / "m2.json")[0] == 0
    assert _cli(capsys, "design", root / "m2.json", *case.design_args, "-o", root / "c2.json")[0] == 0
    controller, _ = load_controller_file(root / "c2.json")
    slower = Plant(case.plant.gain * 1.25, case.plant.lag_s, case.plant.dead_time_s, offset=case.plant.offset)
    t, r, u, y = closed_loop_log(controller, slower, case.ts_s, case.setpoints, 8 * case.hold_s / 3,
                                 noise=case.noise, seed=4)
    (root / "gain.csv").write_text("t,r,u,y\n" + "\n".join(
        f"{float(a)!r},{float(b)!r},{float(c)!r},{float(d)!r}" for a, b, c, d in zip(t, r, u, y)) + "\n")
    code, out, err = _cli(capsys, "validate", root / "m2.json", root / "c2.json", root / "gain.csv", "--json")
    result = json.loads(out)
    assert result["causes"] == ["gain"], result["warnings"]
    assert f"{case.y_unit}/{case.u_unit}" in err  # the re-identified K, in the rig's units


def test_the_ce110_record_still_gives_a_ce110_model(tmp_path, capsys):
    t, u, y = step_record(Plant(0.946, 0.4425, 0.0325), 0.01, (1.0, 2.0), 3.0, noise=0.005, seed=2)
    (tmp_path / "step.csv").write_text("t,u,y\n" + "\n".join(
        f"{float(a)!r},{float(b)!r},{float(c)!r}" for a, b, c in zip(t, u, y)) + "\n")
    code, out, err = _cli(capsys, "identify", tmp_path / "step.csv", "--json")
    report = json.loads(out)
    assert code == 0 and report["units"]["K"] == "V/V" and report["rig"]["name"] == "ce110"


def test_an_empty_u_range_is_one_error_line(tmp_path, capsys):
    (tmp_path / "m.json").write_text("{}")
    code, out, err = _cli(capsys, "design", tmp_path / "m.json", "--u-range", "5", "5")
    assert code == 2 and err.startswith("error: ") and err.count("\n") == 1


# --- design --envelope and the pipeline on the other rigs (issue 22) ------------------------------

SMALL_SEARCH = {"stages": ("presearch",), "candidates": 300, "starts": 1}


@pytest.fixture
def small_search(monkeypatch):
    """Every PIDNN optimisation with a pre-search of 300 candidates: these tests judge the units
    of what is written, not the design's quality (bench/ and tests/design judge that)."""
    import servotune.design.optimise as optimise
    from servotune.design.search import SearchSettings

    real = optimise.optimise_pidnn

    def small(*args, **kwargs):
        return real(*args, **{**kwargs, "settings": SearchSettings(**SMALL_SEARCH)})

    monkeypatch.setattr(optimise, "optimise_pidnn", small)


def _identified(rig, capsys, name="me.json"):
    _, case, root = rig
    lo, hi = case.u_range
    code, out, err = _cli(capsys, "identify", root / "step.csv", "--u-range", lo, hi, "-o", root / name, "--json")
    assert code == 0 and err == "", err
    return json.loads(out)


def test_design_envelope_is_in_the_rig_units_from_its_actuator_range(rig, capsys, small_search):
    name, case, root = rig
    model = _identified(rig, capsys)
    lo, hi = case.u_range
    code, out, err = _cli(capsys, "design", root / "me.json", "--method", "pidnn-opt", "--envelope", "0:auto",
                          *case.design_args, "-o", root / "ce.json")
    assert code == 0, err
    assert "warning" not in err, err
    data = json.loads((root / "ce.json").read_text())
    env = data["envelope"]
    assert env["y_unit"] == case.y_unit and "setpoint_max_rpm" not in env
    assert f"envelope 0..{env['setpoint_max_y']:g} {case.y_unit}, steps {env['step_min_y']:g}.." in out
    # The default top: what the plant holds with 10 % of the actuator's top free under the 0.3 load,
    # in the output's unit, from the rig's range (0–24 V: 21.6 V, not the CE110's 9 V); the bottom
    # of the range is the output at zero command, not a negative speed.
    reach = model["K"] * (0.9 * hi - 0.3)
    assert 0.97 * reach <= env["setpoint_max_y"] <= reach
    assert env["setpoint_min_y"] == 0.0 and env["step_max_y"] == env["setpoint_max_y"]
    check = data["envelope_check"]
    assert check["envelope"] == env and check["models"][0]["K"] == pytest.approx(model["K"], rel=1e-12)
    sizes = [row["step_y"] for row in check["by_size"]]
    assert sizes == sorted(sizes) and sizes[0] == pytest.approx(env["step_min_y"])
    assert sizes[-1] == pytest.approx(env["setpoint_max_y"])
    steps = check["failures"]
    assert all(min(s["from_y"], s["to_y"]) >= 0.0 for s in steps)  # down steps end at the bottom
    # The same design simulates in the same units, with no warning.
    code, out, err = _cli(capsys, "simulate", root / "me.json", root / "ce.json", "--json")
    assert code == 0 and err == "", err
    assert json.loads(out)["segments"][0]["y_unit"] == case.y_unit


def test_design_envelope_given_in_the_rig_units_is_kept_and_checked(rig, capsys, small_search):
    name, case, root = rig
    model = _identified(rig, capsys, "mg.json")
    half = round(0.5 * model["K"] * (0.9 * case.u_range[1] - 0.3), 1)
    code, out, err = _cli(capsys, "design", root / "mg.json", "--method", "pidnn-opt", *case.design_args,
                          "--envelope", f"0:{half!r},step={half / 8!r}:{half / 2!r}", "-o", root / "cg.json")
    assert code == 0, err
    env = json.loads((root / "cg.json").read_text())["envelope"]
    assert (env["setpoint_max_y"], env["step_min_y"], env["step_max_y"]) == pytest.approx((half, half / 8, half / 2))
    # Above the reach: one error line, in the rig's unit.
    too_high = 2 * model["K"] * case.u_range[1]
    code, out, err = _cli(capsys, "design", root / "mg.json", "--method", "pidnn-opt", *case.design_args,
                          "--envelope", f"0:{too_high:g}", "-o", root / "cx.json")
    assert code == 2 and err.startswith("error: --envelope: ") and err.count("\n") == 1, err
    assert f"{too_high:g} {case.y_unit} is above" in err and not (root / "cx.json").exists()


def _pipeline(rig, capsys, out_name, *extra):
    name, case, root = rig
    lo, hi = case.u_range
    code, out, err = _cli(capsys, "pipeline", root / "step.csv", "--u-range", lo, hi, "--out", root / out_name,
                          "--nominal", *case.design_args, *extra, "--json")
    assert code == 0, err
    return json.loads(out), err, root / out_name


def _assert_in_rig_units(summary, report, case):
    y, k_unit = case.y_unit, f"{case.y_unit}/{case.u_unit}"
    assert summary["units"]["K"] == k_unit and summary["rig"]["sensor"]["unit"] == y
    assert (summary["settings"]["u_min_v"], summary["settings"]["u_max_v"]) == case.u_range
    assert summary["identification"]["K"] == pytest.approx(case.plant.gain, rel=0.02)
    for key, data in summary["controllers"].items():
        assert data["rig"]["sensor"]["unit"] == y, key
        for segments in data["metrics"].values():
            assert all("steady_state_error_y" in m and "steady_state_error_rpm" not in m for m in segments), key
    assert all("steady_state_error_y" in m for segs in summary["pid111"]["metrics"].values() for m in segs)
    assert summary["robustness"]["models"][13]["K"] == pytest.approx(summary["identification"]["K"])
    assert "skipped" in summary["paper"]  # the paper's tables are the CE110's
    # The report: every unit the rig's, no CE110 RPM or tacho volt anywhere but the paper's skip note.
    assert f"| gain K | {summary['identification']['K']:.4g} |" in report and f"| {k_unit} |" in report
    assert f"| sse {y} | peak abs u {case.u_unit} | load peak dev {y} |" in report
    assert f"u in [{case.u_range[0]:g}, {case.u_range[1]:g}] {case.u_unit}" in report
    assert "RPM" not in report and "V/V" not in report


# The pipelines' envelopes, in each rig's output unit: inside what the robust set reaches, with few
# step sizes (the check's held-input limits of every step on every corner cost most of a run).
PIPELINE_ENVELOPES = {"drive-24V-rpm": (2000.0, 500.0), "thermal-degC-percent": (30.0, 5.0),
                      "encoder-rad-s": (150.0, 30.0)}


def _pipeline_in_rig_units(rig, capsys, out_name):
    name, case, root = rig
    env_top, env_step = PIPELINE_ENVELOPES[name]
    envelope = f"0:{env_top:g},step={env_step:g}:{env_top:g}"
    summary, err, folder = _pipeline(rig, capsys, out_name, "--envelope", envelope)
    report = (folder / "report.md").read_text()
    _assert_in_rig_units(summary, report, case)
    # No spurious warning: nothing about the ±10 V converter, a tacho, or a guessed column.
    assert summary["identification"]["warnings"] == [] and "identification:" not in err
    assert "±10 V" not in err and "tacho" not in err
    # What is left is about the designs' quality on this plant, not units.
    warned = [line for line in err.splitlines() if line.startswith("warning: ")]
    assert all(w.startswith(("warning: optimised PIDNN misses", "warning: the recommended controller")) for w in warned)
    model = json.loads((folder / "model.json").read_text())
    assert model["rig"]["K_unit"] == f"{case.y_unit}/{case.u_unit}" and model["units"]["y"] == case.y_unit
    # The pipeline's model file is the identify command's: the same K and rig.
    ident = _identified(rig, capsys, "mp.json")
    assert model["K"] == pytest.approx(ident["K"], rel=1e-9) and model["rig"] == ident["rig"]
    # Its controller files run through simulate in the same units, with the same figures, no warning.
    code, out, err = _cli(capsys, "simulate", folder / "model.json", folder / "pidnn_opt.json", "--json")
    assert code == 0 and err == "", err
    step = json.loads(out)["segments"][0]
    reported = summary["controllers"]["pidnn_opt"]["metrics"]["step"][0]
    assert step["steady_state_error_y"] == pytest.approx(reported["steady_state_error_y"], abs=1e-9)
    assert step["overshoot_percent"] == pytest.approx(reported["overshoot_percent"], rel=1e-9, abs=1e-12)
    # The envelope: the optimised PIDNN designed for it and every controller checked on it, in the
    # output's unit, from the bottom of the actuator's range.
    env = summary["envelope"]["envelope"]
    assert env["y_unit"] == case.y_unit and env["setpoint_min_y"] == 0.0
    assert (env["setpoint_max_y"], env["step_min_y"], env["step_max_y"]) == pytest.approx((env_top, env_step, env_top))
    assert f"set-points 0…{env_top:g} {case.y_unit}" in report
    assert f"| controller | step {case.y_unit} | overshoot % |" in report
    for res in summary["envelope"]["controllers"].values():
        assert [r["step_y"] for r in res["nominal"]][-1] == pytest.approx(env["setpoint_max_y"])
    corners = summary["envelope"]["corner_models"]
    assert min(m["K"] for m in corners) == pytest.approx(0.8 * summary["identification"]["K"])
    designed = json.loads((folder / "pidnn_opt.json").read_text())["envelope"]
    assert designed == env  # the one the PIDNN was designed for


def test_pipeline_on_the_drive_in_rpm(rig, capsys, small_search):
    if rig[0] != "drive-24V-rpm":
        pytest.skip("the other rigs' pipelines are the slow test below")
    _pipeline_in_rig_units(rig, capsys, "pipe-drive")


@pytest.mark.slow
def test_pipeline_on_every_rig(rig, capsys, small_search):
    _pipeline_in_rig_units(rig, capsys, "pipe")


def test_autotune_reads_the_rig_from_the_model_and_refuses_one_it_cannot_drive(rig, capsys, tmp_path):
    name, case, root = rig
    _identified(rig, capsys, "ma.json")
    code, out, err = _cli(capsys, "autotune", "--backend", "sim", "--model", root / "ma.json", "--setpoint", "200",
                          "-o", tmp_path / "tune")
    assert code == 2 and err.startswith("error: ") and err.count("\n") == 1, err
    assert f"output in {case.y_unit}" in err and f"[{case.u_range[0]:g}, {case.u_range[1]:g}] {case.u_unit}" in err
    assert not (tmp_path / "tune").exists()


@pytest.fixture(scope="module")
def designed(rig):
    """The rig's step record identified and a controller designed for it, once per rig: (name, case, root,
    model file, controller file)."""
    name, case, root = rig
    lo, hi = case.u_range
    model, ctrl = root / "m_run.json", root / "c_run.json"
    assert main(["identify", str(root / "step.csv"), "--u-range", str(lo), str(hi), "-o", str(model)]) == 0
    assert main(["design", str(model), *case.design_args, "-o", str(ctrl)]) == 0
    return name, case, root, model, ctrl


def _read_run_log(path):
    rows = [line.split(",") for line in path.read_text().splitlines()[1:] if line and not line.startswith("#")]
    return [[float(v) for v in row[:4]] for row in rows]  # t, r, y, u


def test_identify_design_run_on_the_sim_backend_validate(designed, capsys):
    """``run --backend sim`` drives the rig's own plant (its offset included) in the rig's units: the
    actuator range is the clamp, the sensor has no ±10 V converter limit, the design scenario's
    set-points are its steps from the plant's rest level, a set-point file's are the lab's own
    (2000 → 2500 → 2000 rpm for the drive), and ``validate`` of the run's log says AGREE."""
    name, case, root, m3, c3 = designed
    lo, hi = case.u_range
    capsys.readouterr()
    model = json.loads(m3.read_text())
    step_y = json.loads(c3.read_text())["rig"]["step"]
    code, out, err = _cli(capsys, "run", c3, "--backend", "sim", "--model", m3,
                          "--scenario", "profile", "--noise", case.noise, "-o", root / "run3.csv", "--json")
    assert code == 0 and err == "", err
    summary = json.loads(out)
    assert summary["ended"] == "completed" and summary["clamp_v"] == [lo, hi]
    k_unit = f"{case.y_unit}/{case.u_unit}"
    assert summary["units"] == {"r": case.y_unit, "y": case.y_unit, "u": case.u_unit, "K": k_unit}
    segments = summary["segments"]
    assert [s["name"] for s in segments] == ["step", "accelerate", "decelerate"]
    for seg in segments:
        assert seg["y_unit"] == case.y_unit and "steady_state_error_rpm" not in seg
        assert abs(seg["steady_state_error_y"]) < 0.05 * step_y and seg["overshoot_percent"] < 25.0
    rows = _read_run_log(root / "run3.csv")
    assert rows[0][1] == pytest.approx(model["offset"] + step_y)  # the first design step from the rest level
    assert max(row[2] for row in rows) > 10.0  # beyond the CE110 converter's 10 V: no sensor fault here
    assert all(lo <= row[3] <= hi for row in rows)

    hold = 8 * case.hold_s / 3
    (root / "ref.csv").write_text("t,r\n" + "".join(f"{i * hold!r},{s!r}\n" for i, s in enumerate(case.setpoints)))
    code, out, err = _cli(capsys, "run", c3, "--backend", "sim", "--model", m3,
                          "--reference", root / "ref.csv", "--duration", 3 * hold, "--noise", case.noise,
                          "-o", root / "lab.csv", "--json")
    assert code == 0 and err == "" and json.loads(out)["ended"] == "completed", err
    control = _read_run_log(root / "lab.csv")[:-1]  # the last row is the final 0 V write
    assert [row[1] for row in control][::int(round(hold / case.ts_s))] == list(case.setpoints)
    code, out, err = _cli(capsys, "validate", m3, c3, root / "lab.csv", "--json")
    assert code == 0 and err == "", err
    result = json.loads(out)
    assert result["agrees"], result["warnings"]
    assert result["units"]["y"] == case.y_unit


def test_run_without_a_model_file_says_the_offset_is_not_simulated(designed, capsys):
    name, case, root, _, ctrl = designed
    capsys.readouterr()
    code, out, err = _cli(capsys, "run", ctrl, "--backend", "sim", "-o", root / "run4.csv", "--json")
    assert code == 0 and json.loads(out)["ended"] == "completed"
    assert f"{case.y_unit}/{case.u_unit}" in err and "gives no offset" in err


def test_run_refuses_an_output_unit_the_controller_was_not_designed_for(designed, capsys):
    name, case, root, model, ctrl = designed
    lo, hi = case.u_range
    capsys.readouterr()
    other = "V" if case.y_unit != "V" else "rpm"
    code, out, err = _cli(capsys, "run", ctrl, "--backend", "sim", "--y-units", other, "-o", root / "run5.csv")
    assert code == 2 and err.startswith("error: --y-units") and err.count("\n") == 1
    assert not (root / "run5.csv").exists()
    # --u-range narrows the actuator range the run may use
    code, out, err = _cli(capsys, "run", ctrl, "--backend", "sim", "--model", model,
                          "--u-range", lo, lo + 0.9 * (hi - lo), "-o", root / "run5.csv", "--json")
    assert code == 0, err
    assert json.loads(out)["clamp_v"] == [lo, pytest.approx(lo + 0.9 * (hi - lo))]


def test_the_card_is_refused_a_drive_beyond_its_output_before_anything_is_written(tmp_path, capsys):
    case = CASES["drive-24V-rpm"]
    t, u, y = step_record(case.plant, case.ts_s, case.u_levels, case.hold_s, noise=case.noise, seed=1)
    (tmp_path / "step.csv").write_text(case.header + "\n" + "\n".join(
        f"{float(a)!r},{float(b)!r},{float(c)!r}" for a, b, c in zip(t, u, y)) + "\n")
    assert _cli(capsys, "identify", tmp_path / "step.csv", "--u-range", 0, 24, "-o", tmp_path / "m.json")[0] == 0
    assert _cli(capsys, "design", tmp_path / "m.json", "-o", tmp_path / "c.json")[0] == 0
    code, out, err = _cli(capsys, "run", tmp_path / "c.json", "--backend", "daq", "--model", tmp_path / "m.json",
                          "-o", tmp_path / "daq.csv")
    assert code == 2 and err.count("\n") == 1 and "±10 V at most" in err, err
    assert not (tmp_path / "daq.csv").exists()
    # within the card's range, the sensor in rpm still needs its scale to the card's volts
    code, out, err = _cli(capsys, "run", tmp_path / "c.json", "--backend", "daq", "--model", tmp_path / "m.json",
                          "--u-limit", 10, "-o", tmp_path / "daq.csv")
    assert code == 2 and err.count("\n") == 1 and "per_adc_volt" in err, err
