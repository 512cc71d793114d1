"""The pipeline and the reproduction called from Python, with typed options (no argparse namespace)."""

import json
from pathlib import Path

import numpy as np
import pytest

from servotune.design.kuhn import kuhn_paper_table1, kuhn_pid
from servotune.design.optimise import optimise_pidnn, robust_model_set
from servotune.design.search import SearchSettings
from servotune.kernel.controller_file import load_controller_file
from servotune.kernel.errors import InputError
from servotune.kernel.model import PAPER_MODEL
from servotune.kernel.pidnn import PidnnController
from servotune.pipeline import FILES, PipelineOptions, run_pipeline
from servotune.reproduction import FIGURES, ReproductionOptions, run_reproduction
from servotune.sysid.identify import identify
from servotune.sysid.records import read_step_record

DATA = Path(__file__).resolve().parents[2] / "data"
# A small budget (the pre-search alone): the pipeline's own logic is what is checked, and the
# optimiser's answer for this budget is recomputed independently below.
SMALL = SearchSettings(stages=("presearch",), candidates=200)


@pytest.fixture(scope="module")
def robust_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("lib") / "run"
    lines = []
    options = PipelineOptions(uncertainty=(0.1, 0.1, 0.15), search=SMALL, envelope=False)
    return run_pipeline(DATA / "ce110_step.csv", out, options, progress=lines.append), lines


def test_run_pipeline_identifies_and_designs_what_the_parts_give(robust_run):
    result, lines = robust_run
    record = read_step_record(str(DATA / "ce110_step.csv"))
    model = identify(record.t_s, record.u_v, record.y_v).model
    ident = result.summary["identification"]
    assert (ident["K"], ident["T"], ident["L"]) == (model.gain, model.time_constant_s, model.dead_time_s)
    kuhn, _ = load_controller_file(result.folder / "kuhn.json")
    assert kuhn == kuhn_pid(model).controller(0.01, -10.0, 10.0)
    nominal, _ = load_controller_file(result.folder / "pidnn_opt.json")
    assert nominal == optimise_pidnn(model, settings=SMALL).controller
    # The robust design is over the model set the options name, and it is the one recommended.
    spreads = {"K": 0.1, "T": 0.1, "L": 0.15}
    robust = result.controller_file("pidnn_robust")
    assert robust["optimisation"]["model_set"] == [m.to_dict() for m in robust_model_set(model, None, spreads)]
    assert robust["uncertainty"] == "K ±10 %, T ±10 %, L ±15 %"
    rec = result.controller_file("recommended")
    assert rec["recommended"]["source"] == "pidnn_robust.json" and rec["input_weights"] == robust["input_weights"]
    assert result.summary["recommended"]["controller"] == "pidnn_robust"
    assert any(line.startswith("identified K") for line in lines)


def test_run_pipeline_writes_its_files_and_report(robust_run):
    result, _ = robust_run
    written = sorted(p.name for p in result.folder.iterdir())
    # Without the envelope there is no 2-DOF PID over it: the robust PIDNN is the robust design.
    assert written == sorted(set(FILES) - {"tradeoff.png", "pid_robust.json", "pid_robust.mat", "pid_path.json",
                                           "pid_path.mat"})
    on_disk = json.loads((result.folder / "pipeline.json").read_text())
    assert on_disk == result.summary
    assert result.report_path.read_text(encoding="utf-8").startswith("#")
    from servotune.report import warnings

    assert list(result.warnings) == warnings(result.summary)


def test_run_pipeline_refuses_a_full_folder_and_bad_options(tmp_path):
    full = tmp_path / "full"
    full.mkdir()
    (full / "mine.txt").write_text("keep")
    with pytest.raises(InputError, match="not empty"):
        run_pipeline(DATA / "ce110_step.csv", full, PipelineOptions(nominal=True, search=SMALL))
    assert [p.name for p in full.iterdir()] == ["mine.txt"]
    for kwargs, message in (
        ({"u_min_v": 5.0, "u_max_v": 1.0}, "below"),
        ({"nominal": True, "trade_off": True}, "nominal"),
        ({"uncertainty": (0.2, 0.2)}, "three"),
        ({"rpm_per_volt": -1.0}, "positive"),
    ):
        with pytest.raises(InputError, match=message):
            PipelineOptions(**kwargs)


def test_run_reproduction_without_optimising(tmp_path):
    result = run_reproduction(ReproductionOptions(optimise=False), tmp_path / "rep")
    assert [p.name for p in result.figures] == list(FIGURES.values())
    assert all(p.read_bytes()[:4] == b"\x89PNG" for p in result.figures)
    rep = result.reproduction.to_dict()
    assert json.loads((tmp_path / "rep" / "reproduction.json").read_text()) == json.loads(json.dumps(rep))
    # Table 1 "ours" is Kuhn's rule as the paper rounds it, computed here from the rule itself.
    g = kuhn_paper_table1(PAPER_MODEL)
    table1 = {r["controller"]: r for r in rep["table1"]}
    assert list(table1["PID–Kuhn"]["ours"]) == [g.kp, g.ki, g.kd] and np.allclose(
        table1["PID–Kuhn"]["paper"], (1.057, 3.125, 0.08016)
    )
    # The neural PID row is the Kuhn-initialised network, as asked (no optimisation).
    assert result.pidnn_label == "" and any("initialised from the Kuhn PID" in n for n in rep["notes"])
    net = result.reproduction.controllers["Neural PID"]
    k = kuhn_pid(PAPER_MODEL)
    assert net == PidnnController.from_pid(k.kp, k.ki, k.kd, 0.01)


def test_run_reproduction_refuses_what_is_not_a_network(tmp_path):
    from servotune.design.methods import design_controller_file
    from servotune.kernel.controller_file import write_controller_file

    pid = tmp_path / "pid.json"
    write_controller_file(pid, design_controller_file(PAPER_MODEL, "kuhn"))
    with pytest.raises(InputError, match="needs a PIDNN"):
        run_reproduction(ReproductionOptions(pidnn_file=pid))
    with pytest.raises(InputError, match="either"):
        ReproductionOptions(pidnn_file=pid, optimise=False)


def test_run_signals_cut_a_scenario_and_read_a_setpoint_file(tmp_path):
    from servotune.kernel.scenarios import make_scenario
    from servotune.run_setup import run_signals

    full = make_scenario("profile")
    cut = run_signals(0.01, "profile", duration_s=7.0)
    assert cut.scenario.duration_s == 7.0
    assert cut.scenario.setpoints_rpm == tuple(c for c in full.setpoints_rpm if c[0] < 7.0)
    np.testing.assert_array_equal(cut.reference_v, full.reference_v(0.01)[:cut.reference_v.size])
    ref = tmp_path / "ref.csv"
    ref.write_text("t,r_rpm\n0,100\n0.5,300\n")
    sig = run_signals(0.01, reference_file=ref)
    assert sig.reference_v.size == 51 and np.allclose(sig.reference_v[[0, 49, 50]], [0.5, 0.5, 1.5])
    with pytest.raises(InputError, match="--load sets the load step of --scenario load"):
        run_signals(0.01, "step", load_v=0.2)
    with pytest.raises(InputError, match="full scale"):
        ref.write_text("t,r_rpm\n0,100\n0.5,2000\n")
        run_signals(0.01, reference_file=ref)


def test_learning_controller_needs_a_network_and_for_the_model_rule_a_model():
    from servotune.design.methods import design_controller_file
    from servotune.kernel.controller_file import controller_from_dict
    from servotune.run_setup import learning_controller

    net_file = design_controller_file(PAPER_MODEL, "pidnn")
    net = controller_from_dict(net_file)
    wrapped = learning_controller(net, net_file, "nn.json", "model", 0.05)
    assert wrapped.settings.rule == "model" and wrapped.settings.rate == 0.05 and wrapped.model == PAPER_MODEL
    no_model = {k: v for k, v in net_file.items() if k != "model"}
    with pytest.raises(InputError, match="--learning-rule model needs it"):
        learning_controller(net, no_model, "nn.json", "model")
    assert learning_controller(net, no_model, "nn.json").settings.rule == "shu"
    pid_file = design_controller_file(PAPER_MODEL, "kuhn")
    with pytest.raises(InputError, match="--learn needs a PIDNN"):
        learning_controller(controller_from_dict(pid_file), pid_file, "k.json")


@pytest.fixture(scope="module")
def envelope_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("lib") / "env"
    lines = []
    # The envelope is the pipeline's default; nominal with the small budget keeps this fast.
    return run_pipeline(DATA / "ce110_step.csv", out, PipelineOptions(nominal=True, search=SMALL),
                        progress=lines.append), lines


def test_the_envelope_pipeline_designs_for_it_and_reports_it(envelope_run):
    from servotune.design.envelope import Envelope, EnvelopeTargets, box_corners, check_envelope
    from servotune.design.problem import envelope_holds
    from servotune.design.windows import can_rest

    result, lines = envelope_run
    assert any(line.startswith("operating envelope: 0..") for line in lines)
    assert (result.folder / "envelope.png").read_bytes()[:4] == b"\x89PNG"
    report = result.report_path.read_text(encoding="utf-8")
    assert "Over the operating envelope" in report and "(envelope.png)" in report
    ctrl, data = load_controller_file(result.folder / "pidnn_opt.json")
    assert data["anti_windup"] == "back-calculation" and data["tracking_gain"] == pytest.approx(0.1)
    env = Envelope.from_dict(data["envelope"])
    model = identify(*(lambda r: (r.t_s, r.u_v, r.y_v))(read_step_record(str(DATA / "ce110_step.csv")))).model
    # The nominal design's envelope is what the identified model holds with 10 % headroom.
    assert env.setpoint_max_rpm == pytest.approx(np.floor(model.gain * 8.7 * 200.0 / 10.0) * 10.0)
    # Its I path holds the top under the largest load (the design's hard constraint), even with
    # the pre-search's small budget.
    w = ctrl.weights
    assert can_rest(w[None, :], envelope_holds([model], env), (10.0, 10.0, -10.0, 10.0))[0]
    # The file's check and the report's figures are the check of the file's controller.
    assert data["envelope_check"]["worst"] == check_envelope(ctrl, model, env).worst()
    summary = result.summary["envelope"]
    report_env = Envelope.from_dict(summary["envelope"])
    assert set(summary["controllers"]) == {"kuhn", "pidnn_opt"}
    kuhn, _ = load_controller_file(result.folder / "kuhn.json")
    corners = box_corners(model)
    kuhn_rows = summary["controllers"]["kuhn"]
    assert kuhn_rows["worst"]["corners"] == json.loads(json.dumps(
        check_envelope(kuhn, corners, report_env, EnvelopeTargets.robust()).worst()))
    assert kuhn_rows["margins"]["nominal"]["ms"] > 1.0 and "margins" in data


@pytest.mark.slow
def test_the_robust_envelope_pipeline_recommends_the_pid_that_holds_the_corners(tmp_path):
    """The default pipeline (envelope on, robust): the 2-DOF PID and the path PID over the envelope
    are designed, the robust PIDNN only with ``robust_pidnn``; the path PID is recommended where its
    own checks hold, and the recommended file holds the envelope's steps on the model and on the
    corners (the report's check) with the paper step on the 27-grid by 5 × its limit."""
    out = tmp_path / "run"
    result = run_pipeline(DATA / "ce110_step.csv", out, PipelineOptions(search=SMALL))
    assert (out / "pid_robust.json").exists() and (out / "pid_path.json").exists()
    assert not (out / "pidnn_robust.json").exists()
    rec = result.controller_file("recommended")
    assert rec["recommended"]["source"] == "pid_path.json" and rec["kind"] == "pid-path"
    assert rec["verification"]["ok"] and rec["envelope_check"]["ok"]
    summary = result.summary
    assert summary["recommended"]["controller"] == "pid_path"
    assert summary["recommended"]["worst_settling_ratio_default_grid"] <= 5.0
    for key in ("pid_path", "pid_robust"):
        ok = summary["envelope"]["controllers"][key]["ok"]
        assert ok == {"nominal": True, "corners": True}, summary["envelope"]["controllers"][key]["worst"]
