"""``servotune pipeline`` end to end on the bundled data, its refusals, and the report it writes."""

import contextlib
import copy
import io
import json
import math
import re
from pathlib import Path

import numpy as np
import pytest

from servotune import pipeline
from servotune.cli import main
from servotune.commands import pipeline as pipeline_command
from servotune.report import render_report, target_check, warnings

DATA = Path(__file__).resolve().parents[2] / "data"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _run(argv):
    """(exit code, stdout, stderr) of an in-process CLI call."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(argv)
    return code, out.getvalue(), err.getvalue()


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    """One pipeline run on the bundled step record, ``--nominal`` (the robust default is the slow
    test below). Its PIDNN optimisation is the stored one of tests/golden (tests/test_golden.py runs
    it again, slow); every other step runs."""
    import servotune.design.optimise
    from tests.designs import Replay

    out = tmp_path_factory.mktemp("pipeline") / "ce110"
    replay = Replay("pidnn-pipeline")
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(servotune.design.optimise, "optimise_pidnn", replay)
        code, stdout, stderr = _run(["pipeline", str(DATA / "ce110_step.csv"), "--out", str(out), "--json",
                                     "--nominal", "--no-envelope"])
    assert code == 0, stderr
    assert replay.used == 1, "the pipeline's optimisation is not the stored one: python -m tests.designs"
    return out, json.loads(stdout), stderr


def test_writes_every_file_and_nothing_else(run_dir):
    out, summary, _ = run_dir
    written = set(pipeline.FILES) - set(pipeline.ROBUST_FILES) - {"tradeoff.png"}
    assert sorted(p.name for p in out.iterdir()) == sorted(written)
    assert not list(out.parent.glob(".*partial"))  # the staging folder is gone
    for name in written:
        assert (out / name).stat().st_size > 0, name
    for png in out.glob("*.png"):
        assert png.read_bytes()[:8] == PNG_MAGIC, png.name


def test_every_link_in_the_report_exists(run_dir):
    out, _, _ = run_dir
    text = (out / "report.md").read_text(encoding="utf-8")
    links = set(re.findall(r"\]\(([^)]+)\)", text))
    # every image and file the report promises is there, and every written file is linked
    assert links == set(pipeline.FILES) - set(pipeline.ROBUST_FILES) - {"report.md", "tradeoff.png"}
    for link in links:
        assert (out / link).is_file(), link


def test_exported_files_load_and_agree_with_the_report(run_dir):
    import scipy.io

    from servotune.kernel.controller_file import load_controller_file
    from servotune.kernel.model_file import load_model_file
    from servotune.kernel.pidnn import PidnnController

    out, summary, _ = run_dir
    model, data = load_model_file(out / "model.json")
    # the bundled record is simulated from the paper's model: the pipeline must recover it
    assert model.gain == pytest.approx(0.946, rel=0.02)
    assert model.time_constant_s == pytest.approx(0.4425, rel=0.03)
    assert model.dead_time_s == pytest.approx(0.0325, abs=0.004)
    assert data["ci95"]["K"][0] < model.gain < data["ci95"]["K"][1]
    kuhn, kuhn_data = load_controller_file(out / "kuhn.json")
    assert kuhn_data["method"] == "kuhn" and kuhn_data["form"] == "parallel"
    assert kuhn.kp == pytest.approx(1.0 / model.gain)  # Kuhn: K_R = 1/Ks
    opt, opt_data = load_controller_file(out / "pidnn_opt.json")
    assert isinstance(opt, PidnnController) and opt_data["method"] == "pidnn-opt"
    mat = scipy.io.loadmat(out / "pidnn_opt.mat")
    np.testing.assert_allclose(mat["W"], np.asarray(opt.input_weights))
    report = (out / "report.md").read_text(encoding="utf-8")
    assert f"{kuhn_data['Kp']:.5g}" in report
    assert f"{opt_data['input_weights'][0][0]:.5g}" in report
    assert f"{summary['identification']['fit_percent']:.2f} %" in report


def test_files_reproduce_the_reported_metrics(run_dir):
    """The controller file on disk, re-simulated by ``servotune simulate``, gives the report's numbers."""
    out, summary, _ = run_dir
    code, stdout, stderr = _run(["simulate", str(out / "model.json"), str(out / "pidnn_opt.json"),
                                 "--scenario", "profile", "--json"])
    assert code == 0, stderr
    again = {s["name"]: s for s in json.loads(stdout)["segments"]}
    for seg in summary["controllers"]["pidnn_opt"]["metrics"]["profile"]:
        assert again[seg["name"]]["settling_time_s"] == seg["settling_time_s"]
        assert again[seg["name"]]["overshoot_percent"] == pytest.approx(seg["overshoot_percent"])


def test_optimised_pidnn_is_near_the_limit_and_kuhn_is_not(run_dir):
    """The optimiser's own targets are servotune.design.optimise's tests; here: the report's comparison holds
    and every missed target is reported, on stderr and in the report."""
    out, summary, stderr = run_dir
    step_opt = summary["controllers"]["pidnn_opt"]["metrics"]["step"][0]
    step_kuhn = summary["controllers"]["kuhn"]["metrics"]["step"][0]
    assert step_kuhn["settling_ratio"] > 10 * step_opt["settling_ratio"]
    assert step_opt["settling_ratio"] < 2.0  # near the limit, whatever the exact tuning
    report = (out / "report.md").read_text(encoding="utf-8")
    for check in target_check(summary):
        line = f"optimised PIDNN misses the target {check['target']} on {check['segment']}"
        assert (line in stderr) == (not check["met"]) and (line in report) == (not check["met"])


def test_figures_and_paper_table(run_dir):
    _, summary, stderr = run_dir
    assert set(summary["figures"]) == {"step", "profile", "load"}
    for fig in summary["figures"].values():
        assert "PIDNN optimised" in fig["traces"] and "PIDNN initialised from Kuhn" in fig["traces"]
        # PID(1,1,1) is drawn only where it settles
    for name, settles in summary["pid111"]["settles"].items():
        assert ("PID (1,1,1), N = 100" in summary["figures"][name]["traces"]) == settles
    rows = summary["paper"]["table2"]
    assert {(r["controller"], r["case"]) for r in rows} >= {("Neural PID", "step"), ("PID–Kuhn", "decelerate")}
    assert "progress:" in stderr  # the optimisation shows progress


def test_refuses_a_non_empty_folder(tmp_path):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "notes.txt").write_text("keep me")
    code, _, stderr = _run(["pipeline", str(DATA / "ce110_step.csv"), "--out", str(out)])
    assert code == 2
    assert stderr.startswith("error: ") and stderr.count("\n") == 1 and "--force" in stderr
    assert [p.name for p in out.iterdir()] == ["notes.txt"]
    assert (out / "notes.txt").read_text() == "keep me"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["mine"]


def test_refuses_a_file_as_folder(tmp_path):
    target = tmp_path / "report"
    target.write_text("x")
    code, _, stderr = _run(["pipeline", str(DATA / "ce110_step.csv"), "--out", str(target)])
    assert code == 2 and "not a folder" in stderr and target.read_text() == "x"


@pytest.mark.parametrize("content", ["", "time,u,y\n0,a,b\n1,c,d\n", "just one line of text\n"],
                         ids=["empty", "not-numbers", "no-columns"])
def test_bad_csv_exits_2_and_writes_nothing(tmp_path, content):
    csv = tmp_path / "bad.csv"
    csv.write_text(content)
    out = tmp_path / "out"
    code, stdout, stderr = _run(["pipeline", str(csv), "--out", str(out)])
    assert code == 2 and stderr.startswith("error: ") and "Traceback" not in stderr
    assert not out.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.csv"]


def test_missing_csv_and_bad_options(tmp_path):
    code, _, stderr = _run(["pipeline", str(tmp_path / "nope.csv"), "--out", str(tmp_path / "o")])
    assert code == 2 and stderr.startswith("error: ")
    code, _, stderr = _run(["pipeline", str(DATA / "ce110_step.csv"), "--out", str(tmp_path / "o"),
                            "--u-min", "5", "--u-max", "1"])
    assert code == 2 and "--u-min" in stderr
    assert not (tmp_path / "o").exists()


def test_force_replaces_only_the_pipelines_files(tmp_path):
    staging, out = tmp_path / "staging", tmp_path / "out"
    staging.mkdir()
    out.mkdir()
    (staging / "report.md").write_text("new")
    (out / "report.md").write_text("old")
    (out / "notes.txt").write_text("mine")
    pipeline.move_in(staging, out, ["report.md"])
    assert (out / "report.md").read_text() == "new" and (out / "notes.txt").read_text() == "mine"


def test_an_empty_existing_folder_is_accepted(tmp_path):
    out = tmp_path / "empty"
    out.mkdir()
    args = pipeline_args(["pipeline", "x.csv", "--out", str(out)])
    assert pipeline_command._check_args(args) == out


def pipeline_args(argv):
    from servotune.cli import build_parser

    return build_parser().parse_args(argv)


# ---------------------------------------------------------------------------------------------
# The report as a function of the summary


def test_report_warns_when_a_target_is_missed(run_dir):
    _, summary, _ = run_dir
    worse = copy.deepcopy(summary)
    seg = worse["controllers"]["pidnn_opt"]["metrics"]["profile"][1]
    seg["overshoot_percent"] = 0.8
    seg["settling_ratio"] = None  # never settles
    seg["settling_time_s"] = None
    before = {(c["segment"], c["target"]) for c in target_check(summary) if not c["met"]}
    missed = {(c["segment"], c["target"]) for c in target_check(worse) if not c["met"]}
    target = next(t for t in summary["controllers"]["pidnn_opt"]["optimisation"]["targets"]
                  if t["event"] == seg["name"])
    settle_label = f"settled by sample {target['target_sample']} (k* {target['limit_samples']})"
    assert target["target_sample"] == max(math.floor(1.3 * target["limit_samples"]), target["limit_samples"] + 2)
    assert missed - before == {(f"profile/{seg['name']}", "overshoot ≤ 0.5 %"),
                               (f"profile/{seg['name']}", settle_label)} - before
    assert before <= missed
    text = render_report(worse)
    assert "misses the target overshoot ≤ 0.5 % on profile/accelerate: measured 0.8" in text
    assert any("settled by sample" in w and "measured —" in w for w in warnings(worse))


def test_report_tables_are_well_formed(run_dir):
    """Every row of every Markdown table has as many cells as its header (a stray "|" in a cell,
    as in |y|, would add one)."""
    out, _, _ = run_dir
    blocks, current = [], []
    for line in (out / "report.md").read_text(encoding="utf-8").splitlines() + [""]:
        if line.startswith("| "):
            current.append(len(re.split(r"(?<!\\)\|", line)) - 2)
        elif current:
            blocks.append(current)
            current = []
    assert len(blocks) >= 6 and all(len(set(b)) == 1 for b in blocks), blocks


def test_robust_designs_are_judged_on_the_worst_case(run_dir):
    """With --robust the targets are the worst case over the model set on the 200 RPM step
    (≤ 5 % overshoot, ratio ≤ 4), not the nominal ones."""
    _, summary, _ = run_dir
    robust = copy.deepcopy(summary)
    robust["settings"]["robust"] = True
    opt = robust["controllers"]["pidnn_opt"]["optimisation"]
    opt["robust"] = True
    opt["model_set"] = [{"K": 1.0, "T": 0.4, "L": 0.03}] * 27
    worst = opt["verification"]["worst"]
    worst["step"].update(overshoot_percent=4.9, settling_ratio=4.2, unsettled_models=0)
    checks = {c["target"]: c for c in target_check(robust)}
    assert set(checks) == {"worst overshoot ≤ 5 %", "worst settling ratio ≤ 4"}
    assert checks["worst overshoot ≤ 5 %"]["met"] and not checks["worst settling ratio ≤ 4"]["met"]
    assert "misses the target worst settling ratio ≤ 4 on step over 27 models: measured 4.2" in render_report(robust)
    worst["step"].update(settling_ratio=2.0, unsettled_models=3)  # a model that never settles fails it
    assert not {c["target"]: c for c in target_check(robust)}["worst settling ratio ≤ 4"]["met"]


def test_out_in_a_folder_that_does_not_exist_yet(tmp_path):
    """The README runs ``--out out/pipeline`` on a fresh checkout: the parent is created. A bad
    CSV still leaves nothing but that (empty) parent."""
    csv = tmp_path / "bad.csv"
    csv.write_text("nothing here\n")
    code, _, _ = _run(["pipeline", str(csv), "--out", str(tmp_path / "out" / "pipeline")])
    assert code == 2 and list((tmp_path / "out").iterdir()) == []
    args = pipeline_args(["pipeline", "x.csv", "--out", str(tmp_path / "new" / "deeper")])
    assert pipeline_command._check_args(args) == tmp_path / "new" / "deeper"


def test_robustness_grid_and_classical_methods(run_dir):
    """The grid holds the nominal model (its metrics are the report's), the worst case is no better
    than the nominal one, and every classical method gave a model or a reason."""
    out, summary, _ = run_dir
    rob = summary["robustness"]
    assert len(rob["models"]) == 27
    for key in ("kuhn", "pidnn_opt"):
        nominal, worst = rob["controllers"][key]["nominal"], rob["controllers"][key]["worst"]
        reported = {m["name"]: m for m in summary["controllers"][key]["metrics"]["profile"]}
        for name in ("step", "accelerate", "decelerate"):
            assert nominal[name]["settling_ratio"] == reported[name]["settling_ratio"]
            assert worst[name]["settling_ratio"] >= nominal[name]["settling_ratio"]
            assert worst[name]["overshoot_percent"] >= nominal[name]["overshoot_percent"]
    assert set(summary["classical_methods"]) == {"smith", "sk", "tangent", "area"}
    for method, r in summary["classical_methods"].items():
        assert "error" in r or abs(r["K"] - summary["identification"]["K"]) < 0.05, method
    report = (out / "report.md").read_text(encoding="utf-8")
    assert "## 4. Robustness to model error" in report and "`smith`" in report


def test_recommended_is_the_nominal_design_with_nominal(run_dir):
    out, summary, stdout_err = run_dir
    rec = json.loads((out / "recommended.json").read_text())
    nominal = json.loads((out / "pidnn_opt.json").read_text())
    assert rec["recommended"]["source"] == "pidnn_opt.json"
    assert rec["input_weights"] == nominal["input_weights"] and rec["output_weights"] == nominal["output_weights"]
    assert summary["recommended"]["controller"] == "pidnn_opt"
    assert "## Recommended controller" in (out / "report.md").read_text(encoding="utf-8")


@pytest.mark.parametrize("argv", [["--nominal", "--uncertainty", "10,10,10"], ["--uncertainty", "20,20"],
                                  ["--uncertainty", "abc"], ["--nominal", "--trade-off"], ["--uncertainty", "150,1,1"]],
                         ids=["nominal-and-uncertainty", "two-values", "not-numbers", "nominal-trade-off", "too-wide"])
def test_bad_uncertainty_options_exit_2(tmp_path, argv):
    code, _, stderr = _run(["pipeline", str(DATA / "ce110_step.csv"), "--out", str(tmp_path / "o"), *argv])
    assert code == 2 and stderr.startswith("error: ") and stderr.count("\n") == 1
    assert list(tmp_path.iterdir()) == []


@pytest.mark.slow
def test_robust_by_default_recommends_a_design_within_5_percent_overshoot_on_the_grid(tmp_path):
    out = tmp_path / "run"
    code, stdout, stderr = _run(["pipeline", str(DATA / "ce110_step.csv"), "--out", str(out), "--json"])
    assert code == 0, stderr
    summary = json.loads(stdout)
    rec = summary["recommended"]
    assert rec["controller"] == "pidnn_robust" and (out / "pidnn_robust.json").is_file()
    assert rec["worst_overshoot_percent_default_grid"] <= 5.0
    # Independently: re-simulate recommended.json on the default grid.
    from servotune.design.optimise import robust_model_set, verify
    from servotune.kernel.controller_file import load_controller_file
    from servotune.kernel.model import FopdtModel

    ident = summary["identification"]
    model = FopdtModel(ident["K"], ident["T"], ident["L"])
    ctrl, _ = load_controller_file(out / "recommended.json")
    grid = robust_model_set(model)
    worst = verify(ctrl, grid, grid.index(model)).worst()["step"]
    assert worst["overshoot_percent"] <= 5.0 and worst["unsettled_models"] == 0
    assert "recommended:" in stderr or "recommended" in (out / "report.md").read_text(encoding="utf-8")


def test_trade_off_figure_and_table(run_dir, tmp_path):
    """The trade-off rows as the report shows them and the figure they draw (rows made here: the
    designs behind them take minutes, see --trade-off)."""
    _, summary, _ = run_dir
    rows = [{"margin": m, "nominal_ratio": 1.2 + i, "worst_ratio": 9.0 - i, "worst_overshoot_percent": 50.0 / (i + 1)}
            for i, m in enumerate(["0", "ci95", "±5 %", "±10 %", "±20 %"])]
    pipeline.write_trade_off_figure(tmp_path / "tradeoff.png", rows)
    assert (tmp_path / "tradeoff.png").read_bytes()[:8] == PNG_MAGIC
    with_rows = copy.deepcopy(summary)
    with_rows["trade_off"] = rows
    text = render_report(with_rows)
    assert "![trade-off](tradeoff.png)" in text and "| ±10 % | 4.2 | 6 | 12.5 |" in text
    assert "](tradeoff.png)" not in render_report(summary)
