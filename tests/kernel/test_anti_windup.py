"""PID anti-windup schemes (servotune.kernel.pid): back-calculation against its closed form, the
schemes ordered as theory says on a saturating step, and ``design --anti-windup`` recording the
scheme that ``simulate`` then runs."""

import json
import math

import numpy as np
import pytest

from servotune.cli import main
from servotune.kernel.controller_file import controller_from_dict, controller_to_dict
from servotune.kernel.model import FopdtModel
from servotune.kernel.model_file import write_model_file
from servotune.kernel.pid import PidController
from servotune.kernel.scenarios import Scenario
from servotune.kernel.simulate import simulate_closed_loop

MODEL = FopdtModel(0.946, 0.4425, 0.0325)


def test_back_calculation_pulls_the_integral_back_by_kt_ts_times_the_excess():
    pid = PidController(2.0, 4.0, 0.0, 0.01, -1.0, 1.0, anti_windup="back-calculation", tracking_gain_per_s=5.0)
    state = pid.initial_state(0.0, 0.0, 0.0)
    u, state = pid.step(state, 1.0, 0.0)  # v = 2·1 + 0.04 = 2.04, clipped to 1
    assert u == 1.0
    integral = 0.04 + 5.0 * 0.01 * (1.0 - 2.04)
    assert state.integral_v == pytest.approx(integral, abs=1e-15)


def test_default_tracking_gain_is_one_over_sqrt_ti_td():
    pid = PidController(2.0, 4.0, 0.1, 0.01, anti_windup="back-calculation")
    ti, td = 2.0 / 4.0, 0.1 / 2.0
    assert pid.tracking_gain() == pytest.approx(1.0 / math.sqrt(ti * td))
    assert PidController(2.0, 4.0, 0.0, anti_windup="back-calculation").tracking_gain() == pytest.approx(1 / ti)
    with pytest.raises(ValueError):
        PidController(2.0, 4.0, 0.0, tracking_gain_per_s=-1.0)


def _overshoot(scheme: str) -> float:
    # A tight actuator range: the step saturates, and the integral winds unless prevented.
    pid = PidController(6.0, 12.0, 0.0, 0.01, 0.0, 1.3, anti_windup=scheme)
    res = simulate_closed_loop(pid, MODEL, Scenario("s", 6.0, ((0.0, 200.0),)), u_min_v=0.0, u_max_v=1.3)
    return float(np.max(res.y_v) - 1.0)


def test_the_schemes_order_as_windup_theory_says():
    none, clamp, back, cond = (_overshoot(s) for s in ("none", "clamp", "back-calculation", "conditional"))
    assert none > clamp >= back - 1e-12 and none > cond
    assert back < 0.5 * none


def test_the_file_keeps_the_scheme_and_its_gain():
    pid = PidController(2.0, 4.0, 0.1, anti_windup="back-calculation", tracking_gain_per_s=3.0)
    data = controller_to_dict(pid, "kuhn", MODEL)
    assert data["anti_windup"] == "back-calculation" and data["tracking_gain_per_s"] == 3.0
    assert controller_from_dict(data) == pid
    assert "tracking_gain_per_s" not in controller_to_dict(PidController(2.0, 4.0, 0.1), "kuhn", MODEL)


@pytest.mark.parametrize("scheme", ["none", "clamp", "back-calculation"])
def test_design_records_the_scheme_and_simulate_runs_it(tmp_path, capsys, scheme):
    write_model_file(tmp_path / "m.json", MODEL.to_dict())
    assert main(["design", str(tmp_path / "m.json"), "--anti-windup", scheme, "--u-range", "-1.5", "1.5",
                 "-o", str(tmp_path / "c.json")]) == 0
    data = json.loads((tmp_path / "c.json").read_text())
    assert data["anti_windup"] == scheme and not data["anti_windup_note"].startswith("conditional")
    capsys.readouterr()
    assert main(["simulate", str(tmp_path / "m.json"), str(tmp_path / "c.json"), "--json"]) == 0
    sim = json.loads(capsys.readouterr().out)
    assert sim["segments"][0]["overshoot_percent"] == pytest.approx(data["metrics"]["step"][0]["overshoot_percent"])


def test_anti_windup_for_a_pidnn_is_refused_until_it_has_one(tmp_path, capsys):
    write_model_file(tmp_path / "m.json", MODEL.to_dict())
    assert main(["design", str(tmp_path / "m.json"), "--method", "pidnn", "--anti-windup", "clamp"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "--anti-windup" in err
