"""The autotune's steps on their own: the step plan, the identification at the operating point, the
structure model, and the box that is never narrowed below the structure error (issues 20 and 23).

These run the open-loop rig steps only (no design): seconds each, in the default suite.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from servotune.autotune import (
    AutotuneSettings,
    ModelBox,
    Probe,
    RigSession,
    StepModel,
    StepPlan,
    identify_step,
    keep_structure_error,
    plan_step,
    probe_step,
    step_experiment,
    structure_centred,
    widened_box,
)
from servotune.kernel.errors import InputError
from servotune.kernel.model import PAPER_MODEL, FopdtModel, P2dModel
from servotune.kernel.motor import random_motor, small_signal_p2d
from servotune.runtime.backends import SimBackend

TS = 0.01


def experiments(plant, tmp_path, settings=None, seed=0):
    settings = settings or AutotuneSettings()
    rig = RigSession(lambda i: SimBackend(plant, TS, noise_rpm=0.5, seed=seed + i), settings, tmp_path,
                     lambda s: None, lambda s: None, [], [])
    probe = probe_step(rig)
    plan = plan_step(probe, settings)
    return probe, plan, identify_step(step_experiment(rig, probe, plan), plan, settings), rig


def test_the_plan_steps_between_moving_levels_above_the_probe():
    settings = AutotuneSettings(setpoint_rpm=200.0)
    # A dead band of 0.4 V seen from rest at 1 V: the probe's K is 60 % of the moving gain.
    probe = Probe(FopdtModel(0.6 * 0.946, 0.45, 0.03), 1.0)
    plan = plan_step(probe, settings)
    # The lower level is at least the probe's own input (which broke away), and above the dead band
    # by as much: the motor is moving there.
    assert plan.from_v >= probe.probe_v
    assert 0.946 * (plan.from_v - 0.4) >= settings.setpoint_v
    assert plan.to_v == pytest.approx(2 * plan.from_v) and plan.steps > 1
    assert plan.at_s >= 6 * 0.48 - 1e-9 and plan.fit_from_s < plan.at_s
    levels = plan.experiment(TS).input_v()
    assert levels[0] == plan.from_v and levels[-1] == plan.to_v
    assert np.count_nonzero(np.diff(levels)) == plan.steps
    # From rest (the old experiment): one step from 0 V.
    rest = plan_step(probe, dataclasses.replace(settings, moving_step=False))
    assert rest.from_v == 0.0 and rest.steps == 1 and rest.fit_from_s == 0.0


def test_the_plan_refuses_levels_the_clamp_cannot_hold():
    probe = Probe(FopdtModel(0.946, 0.45, 0.03), 1.0)
    with pytest.raises(InputError, match="no room"):
        plan_step(probe, AutotuneSettings(setpoint_rpm=900.0, u_limit_v=5.5))
    with pytest.raises(InputError, match="beyond the clamp"):
        plan_step(probe, AutotuneSettings(setpoint_rpm=900.0, u_limit_v=4.0))


@pytest.mark.parametrize("seed", [1, 3, 4, 8], ids=lambda s: f"motor{s}")
def test_the_step_at_the_operating_point_gives_the_moving_gain_and_the_tacho_lag(tmp_path, seed):
    motor = random_motor(seed)  # friction 0.2, 0.03, 0.38, 0.13 V; tacho filters 28, 17, 2.4, 24 ms
    probe, plan, step, rig = experiments(motor, tmp_path, seed=100 * seed)
    # Between moving levels the dead band is no part of K: it is the moving gain (from rest, the
    # probe's K is low by the dead band's share of its input).
    assert step.model.gain == pytest.approx(motor.moving_gain, rel=0.01)
    if motor.coulomb_friction_v > 0.1:
        assert probe.model.gain < 0.95 * motor.moving_gain
    assert [r["step"] for r in rig.steps] == ["probe", "step experiment"] and all(r["safe_stop_ok"] for r in rig.steps)
    # A tacho filter of 15 ms or more is a significant second lag, found near its value.
    if motor.tacho_filter_s > 0.015:
        assert step.second_lag["significant"] and step.structure is not None
        truth = small_signal_p2d(motor)
        assert step.structure.lag2_s == pytest.approx(truth.lag2_s, rel=0.25)
        assert step.structure.gain == pytest.approx(truth.gain, rel=0.01)


def test_an_fopdt_plant_has_no_structure_model(tmp_path):
    _, _, step, _ = experiments(PAPER_MODEL, tmp_path, seed=5)
    assert step.structure is None and not step.second_lag["significant"]
    assert step.model.gain == pytest.approx(PAPER_MODEL.gain, rel=0.01)


def _step_model(model, ci, structure=None):
    class Ident:
        pass

    ident = Ident()
    ident.model, ident.ci95 = model, ci
    return StepModel(ident, StepPlan(1.0, 2.0, 3.0, 18.0, 2.0, 5), structure)


def test_the_box_keeps_the_step_estimate_only_where_the_experiments_disagree():
    ol = FopdtModel(0.946, 0.444, 0.044)
    step = _step_model(ol, {"K": (0.940, 0.952), "T": (0.440, 0.448), "L": (0.042, 0.046)})
    cl = FopdtModel(0.947, 0.470, 0.0435)  # T biased high by a tacho lag; K and L agree
    ci = {"K": (0.945, 0.949), "T": (0.468, 0.472), "L": (0.0430, 0.0440)}
    box = widened_box(cl, ci, (0.01, 0.01, 0.02))
    kept = keep_structure_error(box, step, cl, ci)
    assert kept.intervals["K"] == box.intervals["K"] and kept.intervals["L"] == box.intervals["L"]
    assert kept.intervals["T"] == (pytest.approx(ol.time_constant_s), box.intervals["T"][1])
    # Agreement within the intervals: the box as it was.
    same = keep_structure_error(box, _step_model(cl, ci), cl, ci)
    assert same is box


def test_a_structure_model_recentres_the_box_on_its_lag_as_delay_fopdt():
    box = ModelBox(FopdtModel(0.95, 0.47, 0.043), {"K": (0.94, 0.96), "T": (0.465, 0.475), "L": (0.042, 0.044)})
    structure = P2dModel(0.946, 0.443, 0.017, 0.0275)
    out = structure_centred(box, _step_model(box.centre, {}, structure))
    assert out.centre == FopdtModel(0.95, 0.443, 0.0275 + 0.017)
    assert out.contains(out.centre) and all(out.contains(m) for m in box.models())
    assert structure_centred(box, _step_model(box.centre, {})) is box
