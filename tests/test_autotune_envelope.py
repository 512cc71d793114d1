"""The autotune's envelope designs: a margin inside the nominal targets, and a verification that
requires the envelope on the box's centre (issue 19: the controller must hold the envelope on its
own plant, which lies inside the box, not on its centre).

The designs themselves are slow (tests/cli/test_autotune.py runs one autotune, marked slow); these
test the targets, the windows, the verification and the redesign rule with fixed controllers.
"""

from __future__ import annotations

import pytest

import servotune.autotune as autotune_module
from servotune.autotune import (
    AutotuneSettings,
    ModelBox,
    design_pid,
    envelope_excess,
    predicted_metrics,
    widened_box,
)
from servotune.design.envelope import EnvelopeTargets, check_envelope, default_envelope
from servotune.design.problem import envelope_windows
from servotune.kernel.model import PAPER_MODEL
from servotune.kernel.pid import PidController

TS = 0.01
LIMITS = (10.0, 10.0, -10.0, 10.0)
# Near a pid-opt envelope design of the paper's model (tests/design/test_pid_envelope.py): it holds
# the run's profile, and misses the envelope's settling by one sample on two steps.
NEAR = PidController(8.07, 44.1, 0.106, TS, setpoint_weight_p=0.665, setpoint_weight_d=0.44,
                     anti_windup="back-calculation", tracking_gain_per_s=7.7, setpoint_filter_s=0.047,
                     setpoint_lead=0.61)


def test_the_design_targets_are_the_nominal_ones_tightened():
    nominal = EnvelopeTargets()
    t = AutotuneSettings().envelope_design_targets()
    assert t.overshoot_percent == 1.7 < nominal.overshoot_percent
    assert t.limit_ratio == pytest.approx(0.9 * nominal.limit_ratio)
    assert t.settle_floor_s == pytest.approx(0.9 * nominal.settle_floor_s)
    assert (t.sse_fraction, t.sse_rpm) == (nominal.sse_fraction, nominal.sse_rpm)
    none = AutotuneSettings(envelope_design_overshoot_percent=2.0, envelope_design_settle_fraction=1.0)
    assert none.envelope_design_targets() == nominal
    for bad in ({"envelope_design_overshoot_percent": 0.0}, {"envelope_design_overshoot_percent": 2.5},
                {"envelope_design_settle_fraction": 1.1}, {"envelope_design_settle_fraction": 0.2}):
        with pytest.raises(ValueError):
            AutotuneSettings(**bad)


def test_the_nominal_windows_take_the_tighter_targets_and_the_corners_keep_theirs():
    box = widened_box(PAPER_MODEL, {}, (0.2, 0.2, 0.3))
    models = box.models()
    env = default_envelope(models)
    tight = AutotuneSettings().envelope_design_targets()
    plain = envelope_windows(models, 0, TS, LIMITS, env, True)
    tighter = envelope_windows(models, 0, TS, LIMITS, env, True, nominal_targets=tight)
    assert [(w.event, w.model_index) for w in plain] == [(w.event, w.model_index) for w in tighter]
    nominal = [(a, b) for a, b in zip(plain, tighter) if a.model_index == 0]
    corners = [(a, b) for a, b in zip(plain, tighter) if a.model_index != 0]
    assert nominal and corners
    for a, b in nominal:
        assert a.overshoot_max == pytest.approx(0.02) and b.overshoot_max == pytest.approx(0.017)
        assert b.settle_k < a.settle_k  # 0.9 x the allowance, at least a sample earlier at 10 ms
    for a, b in corners:
        assert a == b and a.overshoot_max == pytest.approx(0.05)


def test_the_verification_requires_the_envelope_on_the_centre():
    box = widened_box(PAPER_MODEL, {}, (0.01, 0.01, 0.02))
    profile_only = predicted_metrics(NEAR, box, AutotuneSettings())
    assert profile_only["ok"]  # the run's profile alone accepts it
    env = default_envelope([box.centre])  # a nominal design's envelope: its model's
    reported = predicted_metrics(NEAR, box, AutotuneSettings(envelope=True))
    predicted = predicted_metrics(NEAR, box, AutotuneSettings(envelope=True), design_envelope=env)
    check = check_envelope(NEAR, box.centre, env)
    assert not check.ok
    # Without the design's envelope (a designer that knows none) it is reported, not required.
    assert reported["envelope"]["ok"] is False and reported["ok"]
    assert predicted["envelope"]["ok"] is False and not predicted["ok"]
    assert predicted["envelope"]["settle_over_allowed"] == check.worst()["settle_over_allowed"] > 1.0
    assert predicted["envelope"]["design_targets"]["overshoot_percent"] == 1.7


class _Check:
    """What design_pid reads of an envelope check."""

    def __init__(self, excess: float) -> None:
        self.targets = EnvelopeTargets()
        self.ok = excess <= 1.0
        self._worst = {"overshoot_percent": 0.0, "settle_over_allowed": excess, "sse_over_allowed": 0.0,
                       "steps": 1, "misses": int(not self.ok)}

    def worst(self) -> dict:
        return self._worst


def _fake_designs(monkeypatch, outcomes: list) -> list:
    """design_pid's search replaced by ``outcomes`` [(margin, envelope excess), ...] in turn; the
    options each design was asked with are returned (a list, filled as it runs)."""
    import servotune.design.methods as methods
    import servotune.kernel.controller_file as controller_file

    seen: list = []

    def design(model, method, loop, options, progress=None):
        seen.append(options)
        margin, excess = outcomes[len(seen) - 1]
        return {"n": len(seen), "excess": excess, "optimisation": {"judgement": {"margin": margin}}}

    monkeypatch.setattr(methods, "design_controller_file", design)
    monkeypatch.setattr(controller_file, "controller_from_dict", lambda data, where="": data)
    monkeypatch.setattr(autotune_module, "check_envelope", lambda ctrl, model, env: _Check(ctrl["excess"]))
    return seen


@pytest.mark.parametrize("outcomes, chosen, designs", [
    ([(0.95, 0.9)], 1, 1),                                  # meets its own targets and the envelope: once
    ([(0.95, 1.03), (0.97, 0.8)], 2, 2),                    # misses the envelope on its model: again, the second kept
    ([(3.0, 0.9), (2.0, 1.2), (0.9, 0.95)], 3, 3),          # both aimed inside miss their own targets: the
                                                            # design at the nominal targets, which meets them
    ([(3.0, 0.9), (2.0, 1.2), (1.5, 1.3)], 1, 3),           # all three miss: the nearest to the envelope
    ([(1.2, 1.5), (1.1, 1.1), (1.3, 1.4)], 2, 3),           # all three miss: the nearest
])
def test_a_design_that_misses_the_envelope_is_made_again_and_the_nearer_kept(monkeypatch, outcomes, chosen,
                                                                              designs):
    """Aimed inside the targets at 1× and 2× the search, then at the nominal targets themselves (random
    motor 1 of bench/motor.py: both aimed designs miss their corners' windows, the third holds)."""
    seen = _fake_designs(monkeypatch, outcomes)
    settings = AutotuneSettings(envelope=True)
    box = ModelBox(PAPER_MODEL, {"K": (0.9, 1.0), "T": (0.4, 0.5), "L": (0.03, 0.035)})
    ctrl, data = design_pid(PAPER_MODEL, box, False, settings)
    assert data["n"] == chosen and ctrl is data and len(seen) == designs
    expected_targets = [settings.envelope_design_targets()] * 2 + [None]
    assert [o.envelope_targets for o in seen] == expected_targets[:designs]
    assert [o.settings.candidates for o in seen] == [s * seen[0].settings.candidates for s in (1, 2, 1)][:designs]


def test_envelope_excess_is_the_worst_figure_against_its_target():
    check = check_envelope(NEAR, PAPER_MODEL, default_envelope([PAPER_MODEL]))
    w = check.worst()
    assert envelope_excess(check) == max(w["overshoot_percent"] / 2.0, w["settle_over_allowed"],
                                         w["sse_over_allowed"])
    assert (envelope_excess(check) <= 1.0) == check.ok


def test_the_report_shows_the_envelope_each_design_was_verified_on():
    from types import SimpleNamespace

    from servotune.autotune_report import _envelope_lines

    box = widened_box(PAPER_MODEL, {}, (0.01, 0.01, 0.02))
    predicted = predicted_metrics(NEAR, box, AutotuneSettings(envelope=True))
    result = SimpleNamespace(iterations=[SimpleNamespace(index=1, design=SimpleNamespace(predicted=predicted))])
    lines = _envelope_lines(result)
    env = predicted["envelope"]
    assert "1.7 %" in lines[1] and "1.8 × the limit, 0.27 s" in lines[1]
    assert lines[-1] == (f"| 1 | no | {env['overshoot_percent']:.3g} | {env['settle_over_allowed']:.3g} | "
                         f"{env['sse_over_allowed']:.3g} | {env['misses']} of {env['steps']} |")
    paper = SimpleNamespace(iterations=[SimpleNamespace(index=1, design=SimpleNamespace(
        predicted=predicted_metrics(NEAR, box, AutotuneSettings())))])
    assert _envelope_lines(paper) == []  # no envelope, no section
