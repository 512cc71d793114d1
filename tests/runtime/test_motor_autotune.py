"""The autotune with a physical motor as its plant (slow: a whole autotune)."""

import math

import pytest

from servotune.autotune import AutotuneSettings, autotune, held_steps
from servotune.design.envelope import Envelope, envelope_steps
from servotune.design.metrics import response_metrics
from servotune.kernel.controller_file import controller_from_dict
from servotune.kernel.motor import random_motor, small_signal_fopdt
from servotune.kernel.simulate import simulate_closed_loop
from servotune.runtime.backends import SimBackend
from servotune.runtime.compensation import compensated_from_file
from servotune.runtime.ripple_canceller import at_fold

TS = 0.01


@pytest.mark.slow
@pytest.mark.parametrize("seed", [1, 4], ids=["motor1-28ms-filter", "motor4-0.38V-friction"])
def test_autotune_on_a_random_motor_meets_the_issues_targets(tmp_path, seed):
    # 1: 0.2 V of friction, a 28 ms tacho filter (a second lag); 4: 0.38 V, +48 mV offset, 2 ms, 1.2 % ripple
    motor = random_motor(seed)
    settings = AutotuneSettings(setpoint_rpm=200.0)
    result = autotune(lambda i: SimBackend(motor, TS, noise_rpm=0.5, seed=100 * seed + i), settings, tmp_path)
    assert result.final_index is not None
    final = result.iterations[result.final_index - 1]
    # the closed-loop fit's input offset takes the dead band: K is the moving gain
    assert final.fit_model.gain == pytest.approx(motor.moving_gain, rel=0.02)
    profile = settings.profile()
    # as `servotune run` loads the file: with its compensation (a ripple canceller when the
    # step experiment named the ripple's pulses per revolution)
    controller = compensated_from_file(controller_from_dict(result.final_data), result.final_data)
    truth = simulate_closed_loop(controller, motor, profile)
    steps = [m for m in response_metrics(truth, profile, small_signal_fopdt(motor), -10.0, 10.0)
             if m.kind == "setpoint"]
    true_os = max(m.overshoot_percent or 0.0 for m in steps)
    assert true_os <= 3.0
    # The prediction is the structure model's when the step experiment found a second lag.
    if motor.tacho_filter_s > 0.015:
        assert final.design.predicted.get("structure") is not None
    assert abs(final.design.predicted["predicted_overshoot_percent"] - true_os) <= 1.5
    for m in steps:
        assert abs(m.steady_state_error_rpm) <= 0.01 * abs(m.to_rpm) + 2.0


@pytest.mark.slow
def test_the_autotune_cancels_a_ripple_that_folds_into_the_loop_and_its_envelope_holds(tmp_path):
    # Motor 2: 1.2 % ripple at 15 pulses per revolution, which the 100 Hz sampling folds to a few
    # hertz at 380-420 and 780-830 RPM; without a canceller a 10 RPM step there overshoots 28-32 %.
    motor = random_motor(2)
    settings = AutotuneSettings(setpoint_rpm=200.0, envelope=True)
    result = autotune(lambda i: SimBackend(motor, TS, noise_rpm=0.5, seed=200 + i), settings, tmp_path)
    assert result.final_index is not None
    ripple = result.final_data["compensation"]["ripple"]
    assert ripple["pulses_per_rev"] == motor.ripple_pulses_per_rev
    controller = compensated_from_file(controller_from_dict(result.final_data), result.final_data)
    env = Envelope.from_dict(result.final_data["envelope"])
    pairs = [(s.from_rpm, s.to_rpm) for s in envelope_steps(env)]
    rows = held_steps(controller, motor, pairs)
    p = motor.ripple_pulses_per_rev
    fold = [r for r in rows if at_fold(r["from"], p, TS) or at_fold(r["to"], p, TS)]
    # Off the 0 Hz fold every step within 3 %; at it (the ripple's phase unobservable) within 3 %
    # plus the folded ripple's amplitude over the step (bench/motor.py's judgement).
    assert max(r["os"] for r in rows if r not in fold) <= 3.0
    for r in fold:
        amplitude = max(motor.ripple_fraction * abs(n) / math.hypot(1.0, p * abs(n) * 2 * math.pi / 60
                                                                    * motor.tacho_filter_s)
                        for n in (r["from"], r["to"]) if at_fold(n, p, TS))
        assert r["os"] <= 3.0 + 100.0 * amplitude / abs(r["to"] - r["from"])
    assert max(r["sse"] - 0.01 * abs(r["to"]) for r in rows) <= 2.0
    plain = held_steps(controller.inner, motor, [(825.0, 815.0)])[0]
    assert plain["os"] > 10.0  # the same design without the canceller: the loop follows the ripple
