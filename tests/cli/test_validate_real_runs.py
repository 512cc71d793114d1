"""``validate`` on runs as a lab logs them (issue 22, and issue 20's "validate names the real cause").

Logs are generated here by an independent simulator (tests/cli/rig_plants.py) from the model with
one known change drawn from a seeded stream — K, L, T, a second lag, an input offset, a dead band,
a ripple on the measurement —
and validate must name that change and no other. The run of the designed controller on its own
plant agrees; a log that starts settled at its first set-point has no step from 0; the model's
offset and a P2D are used as they are.
"""

import json

import numpy as np
import pytest

from servotune.cli import main
from servotune.design.methods import DesignLoop, design_controller_file
from servotune.design.validation import initial_condition, noise_sigma, validate_run
from servotune.kernel.controller_file import controller_from_dict
from servotune.kernel.model import FopdtModel, P2dModel
from servotune.kernel.model_file import write_model_file
from tests.cli.rig_plants import Plant, closed_loop_log

K, T, L = 0.946, 0.4425, 0.0325
MODEL = FopdtModel(K, T, L)
TS = 0.01
CHANGES = ("gain", "delay", "time_constant", "second_lag", "offset", "dead_band", "ripple")


@pytest.fixture(scope="module")
def controller():
    return controller_from_dict(design_controller_file(MODEL, "kuhn", DesignLoop()))


def _changed_plant(kind: str, rng) -> Plant:
    """The model with one change of a random size (large enough to matter, as a lab would see)."""
    sign = rng.choice([-1.0, 1.0])
    p = dict(gain=K, lag_s=T, dead_time_s=L)
    if kind == "gain":
        p["gain"] = K * (1.0 + sign * rng.uniform(0.1, 0.3))
    elif kind == "delay":
        p["dead_time_s"] = L + rng.uniform(0.02, 0.06)
    elif kind == "time_constant":
        p["lag_s"] = T * (1.0 + sign * rng.uniform(0.25, 0.5))
    elif kind == "second_lag":
        p["lag2_s"] = rng.uniform(0.03, 0.08)
    elif kind == "offset":
        p["input_offset"] = sign * rng.uniform(0.15, 0.4)
    elif kind == "dead_band":
        p["dead_band"] = rng.uniform(0.15, 0.4)
    elif kind == "ripple":  # 0.5–2 % of the 1 V level, between 3 and 20 Hz
        p["ripple_amp"], p["ripple_hz"] = rng.uniform(0.005, 0.02), rng.uniform(3.0, 20.0)
    return Plant(**p)


@pytest.mark.parametrize("seed, noise", [(s, 0.005) for s in range(14)] + [(s, 0.01) for s in range(100, 107)],
                         ids=lambda v: str(v))
def test_one_known_change_is_named_and_no_other(controller, seed, noise):
    # noise of 0.005 and 0.01 V: 1 and 2 RPM on the CE110's tacho
    rng = np.random.default_rng(1000 + seed)
    kind = CHANGES[int(rng.integers(len(CHANGES)))]
    plant = _changed_plant(kind, rng)
    # A dead band shows only where the command passes through zero: that log starts from rest.
    t, r, u, y = closed_loop_log(controller, plant, TS, (1.0, 2.0, 1.0), 4.0, noise=noise, seed=seed,
                                 from_rest=kind == "dead_band")
    result = validate_run(controller, MODEL, t, r, u, y)
    assert list(result.causes) == [kind], (plant, result.warnings)


@pytest.mark.parametrize("from_rest", [False, True], ids=["settled", "from-rest"])
def test_the_designed_controller_on_its_own_plant_agrees(controller, from_rest):
    t, r, u, y = closed_loop_log(controller, Plant(K, T, L), TS, (1.0, 2.0, 1.0), 4.0, noise=0.005, seed=7,
                                 from_rest=from_rest)
    result = validate_run(controller, MODEL, t, r, u, y)
    assert not result.warnings and result.causes == ()
    assert result.initial["settled"] is not from_rest


def test_a_log_that_starts_settled_has_no_step_from_zero(controller):
    t, r, u, y = closed_loop_log(controller, Plant(K, T, L), TS, (2.0, 2.5), 4.0, noise=0.0)
    result = validate_run(controller, MODEL, t, r, u, y)
    assert [s["name"] for s in result.steps] == ["accelerate"]
    assert result.steps[0]["from_rpm"] == pytest.approx(400.0) and result.steps[0]["to_rpm"] == pytest.approx(500.0)
    assert not result.warnings


def test_the_models_offset_starts_the_prediction_where_the_plant_was(controller):
    # the plant is offset + K·u: holding 2 V of speed takes (2 − offset)/K, not 2/K
    plant = Plant(K, T, L, offset=-0.3)
    t, r, u, y = closed_loop_log(controller, plant, TS, (2.0, 2.5, 2.0), 4.0, noise=0.002, seed=1)
    with_offset = validate_run(controller, MODEL, t, r, u, y, offset_v=-0.3)
    assert not with_offset.warnings
    assert with_offset.initial["u_model_hold_v"] == pytest.approx((2.0 + 0.3) / K, rel=1e-3)
    without = validate_run(controller, MODEL, t, r, u, y)  # a model file that dropped its offset
    assert list(without.causes) == ["offset"]


def test_a_p2d_is_simulated_as_a_p2d(controller):
    p2d = P2dModel(K, 0.40, 0.06, 0.02)
    plant = Plant(K, 0.40, 0.02, lag2_s=0.06)
    t, r, u, y = closed_loop_log(controller, plant, TS, (1.0, 2.0, 1.0), 4.0, noise=0.002, seed=2)
    as_p2d = validate_run(controller, p2d.to_fopdt(), t, r, u, y, p2d=p2d)
    as_fopdt = validate_run(controller, p2d.to_fopdt(), t, r, u, y)
    assert not as_p2d.warnings
    assert as_p2d.fit_percent["speed_open_loop"] > as_fopdt.fit_percent["speed_open_loop"]
    m, p = as_p2d.steps[0]["measured"], as_p2d.steps[0]["predicted"]
    assert p["rise_time_s"] == pytest.approx(m["rise_time_s"], rel=0.05)


def test_the_anti_windup_the_controller_ran_is_the_one_predicted():
    from dataclasses import replace

    base = controller_from_dict(design_controller_file(MODEL, "kuhn", DesignLoop(u_min_v=0.0, u_max_v=3.0)))
    ran = replace(base, anti_windup="none")
    t, r, u, y = closed_loop_log(ran, Plant(K, T, L), TS, (0.5, 2.8, 0.5), 4.0, noise=0.0)
    assert not validate_run(ran, MODEL, t, r, u, y).warnings  # the file says what ran
    assert validate_run(base, MODEL, t, r, u, y).causes == ("controller",)


def test_noise_and_initial_condition_estimates():
    rng = np.random.default_rng(0)
    y = np.sin(np.linspace(0, 3, 2000)) + 0.01 * rng.standard_normal(2000)
    assert noise_sigma(y) == pytest.approx(0.01, rel=0.1)
    r = np.full(100, 1.0)
    start = initial_condition(r, np.full(100, 1.06), np.full(100, 1.0), 0.0)
    assert start["settled"] and start["u_before_v"] == pytest.approx(1.06)
    start = initial_condition(r, np.full(100, 1.06), np.zeros(100), 0.0)
    assert not start["settled"] and start["from_rest"] and start["u_before_v"] == 0.0


def test_the_cli_reads_offset_and_p2d_from_the_model_file(controller, tmp_path, capsys):
    p2d = P2dModel(K, 0.40, 0.06, 0.02)
    f = p2d.to_fopdt()
    write_model_file(tmp_path / "m.json", {**f.to_dict(), "offset": -0.3, "structure": "p2d", "p2d": p2d.to_dict()})
    from servotune.kernel.controller_file import controller_to_dict, write_controller_file

    write_controller_file(tmp_path / "c.json", controller_to_dict(controller, "kuhn", f))
    t, r, u, y = closed_loop_log(controller, Plant(K, 0.40, 0.02, offset=-0.3, lag2_s=0.06), TS, (2.0, 2.5, 2.0),
                                 4.0, noise=0.002, seed=5)
    (tmp_path / "run.csv").write_text("t,r,u,y\n" + "\n".join(
        f"{float(a)!r},{float(b)!r},{float(c)!r},{float(d)!r}" for a, b, c, d in zip(t, r, u, y)) + "\n")
    code = main(["validate", str(tmp_path / "m.json"), str(tmp_path / "c.json"), str(tmp_path / "run.csv"), "--json"])
    out, err = capsys.readouterr()
    report = json.loads(out)
    assert code == 0 and report["agrees"], report["warnings"]
    assert report["model"]["structure"] == "p2d" and report["initial"]["settled"]
