"""The ripple canceller (servotune.runtime.ripple_canceller) on seeded random physical motors."""

import dataclasses
import json

import numpy as np
import pytest

from servotune.autotune import held_steps
from servotune.cli import main
from servotune.kernel.controller_file import controller_to_dict, write_controller_file
from servotune.kernel.errors import InputError
from servotune.kernel.model import PAPER_MODEL, RPM_PER_VOLT
from servotune.kernel.model_file import write_motor_file
from servotune.kernel.motor import MotorPlant, random_motor, small_signal_fopdt
from servotune.kernel.pid import PidController
from servotune.kernel.scenarios import Scenario
from servotune.kernel.simulate import simulate_closed_loop
from servotune.runtime import ripple_canceller
from servotune.runtime.compensation import CompensatedController, compensated_from_file
from servotune.runtime.ripple_canceller import RippleCancelledController, RippleCanceller, at_fold
from servotune.sysid.ripple import apparent_frequency_hz

TS = 0.01
# A pid-opt envelope design for the paper's plant (crossover 21 rad/s): its band holds the
# frequencies to which the ripple folds at the speeds below.
PID = PidController(9.2588, 58.178, 0.094095, TS, setpoint_weight_p=0.777, setpoint_weight_d=1.32,
                    anti_windup="back-calculation", tracking_gain_per_s=7.37)


def held(controller, motor, rpm, hold_s=8.0):
    """From rest to ``rpm``, held: the true speed [RPM] (no sensor noise)."""
    res = simulate_closed_loop(controller, motor, Scenario("hold", hold_s, ((0.0, rpm),)))
    return res.y_v * RPM_PER_VOLT


def oscillation(y_rpm):
    """Half the peak-to-peak of the last second [RPM]."""
    return 0.5 * float(np.ptp(y_rpm[-int(1.0 / TS):]))


def cancelled(motor, **kw):
    canceller = RippleCanceller(motor.ripple_pulses_per_rev, small_signal_fopdt(motor),
                                tacho_filter_s=motor.tacho_filter_s, adapt_s=0.5, **kw)
    return RippleCancelledController(PID, canceller)


# Seeded random motors with ripple (issue 20's ranges), each at a speed where the 100 Hz sampling
# folds its ripple into the loop's band.
CASES = [(2, 815.0), (2, 1620.0), (4, 1180.0), (6, 690.0), (10, 640.0)]


@pytest.mark.parametrize("seed,rpm", CASES, ids=[f"motor{s}-{r:g}rpm" for s, r in CASES])
def test_the_canceller_stops_the_loop_following_the_folded_ripple(seed, rpm):
    motor = random_motor(seed)
    assert motor.ripple_fraction > 0.003
    folded = apparent_frequency_hz(rpm, motor.ripple_pulses_per_rev, TS)
    assert 1.0 < folded < 10.0
    plain = oscillation(held(PID, motor, rpm))
    ours = oscillation(held(cancelled(motor), motor, rpm))
    # Without it the true speed swings by RPM (the loop follows the folded ripple); with it the
    # swing is cut at least tenfold, and is well inside 3 % of a 10 RPM step.
    assert plain > 0.8
    assert ours < 0.1 * plain
    assert ours < 0.15


@pytest.mark.parametrize("seed", [2, 4])
def test_the_weight_converges_to_the_motors_ripple_fraction(seed):
    motor = random_motor(seed)
    c = cancelled(motor)
    rpm = 815.0 if seed == 2 else 1180.0
    scenario = Scenario("hold", 10.0, ((0.0, rpm),))
    state = None
    plant = MotorPlant(motor, TS)
    x = plant.initial_state(0.0)
    state = c.initial_state(0.0, 0.0, 0.0)
    for r in scenario.reference_v(TS):
        u, state = c.step(state, float(r), plant.measure(x))
        x = plant.step(x, u)
    assert abs(state.weight) == pytest.approx(motor.ripple_fraction, rel=0.1)


def test_without_ripple_the_canceller_leaves_the_loop_as_it_was():
    # On the FOPDT it was built for there is nothing to cancel: the step response is the PID's.
    c = RippleCancelledController(PID, RippleCanceller(12, PAPER_MODEL, tacho_filter_s=0.01))
    scenario = Scenario("steps", 12.0, ((0.0, 200.0), (4.0, 400.0), (8.0, 200.0)))
    a = simulate_closed_loop(PID, PAPER_MODEL, scenario)
    b = simulate_closed_loop(c, PAPER_MODEL, scenario)
    assert np.max(np.abs(a.y_v - b.y_v)) * RPM_PER_VOLT < 1e-6


def test_the_weight_is_kept_below_max_fraction():
    motor = dataclasses.replace(random_motor(2), ripple_fraction=0.04)
    c = cancelled(motor, max_fraction=0.01)
    y = held(c, motor, 815.0)
    assert np.all(np.isfinite(y))
    plant = MotorPlant(motor, TS)
    x, state = plant.initial_state(0.0), c.initial_state()
    for _ in range(500):
        u, state = c.step(state, 815.0 / RPM_PER_VOLT, plant.measure(x))
        x = plant.step(x, u)
        assert abs(state.weight) <= 0.01 + 1e-12


def test_the_file_object_round_trips_and_bad_ones_are_one_clear_error():
    c = RippleCanceller(15, PAPER_MODEL, adapt_s=0.5, tacho_filter_s=0.01)
    assert RippleCanceller.from_dict(json.loads(json.dumps(c.to_dict()))) == c
    for bad, says in [({"pulses_per_rev": 15}, "pulses_per_rev and model"),
                      ({**c.to_dict(), "gain": 1}, "unknown key"),
                      ({**c.to_dict(), "pulses_per_rev": 0}, "pulses_per_rev"),
                      ({**c.to_dict(), "pulses_per_rev": 2.5}, "pulses_per_rev"),
                      ({**c.to_dict(), "adapt_s": -1}, "adapt_s"),
                      ({**c.to_dict(), "model": {"K": 1}}, "ripple")]:
        with pytest.raises(InputError, match=says):
            RippleCanceller.from_dict(bad, "c.json")


def test_a_file_with_ripple_and_dead_band_compensation_wraps_both():
    c = RippleCanceller(15, PAPER_MODEL)
    data = {"compensation": {"ripple": c.to_dict()}}
    only = compensated_from_file(PID, data)
    assert isinstance(only, RippleCancelledController) and only.inner is PID
    both = compensated_from_file(PID, {"compensation": {"offset_v": 0.02, "dead_band_v": 0.2, "ripple": c.to_dict()}})
    assert isinstance(both, CompensatedController) and isinstance(both.inner, RippleCancelledController)


def test_servotune_simulate_runs_a_ripple_cancelled_file_on_a_random_motor(tmp_path, capsys):
    motor = random_motor(2)
    write_motor_file(tmp_path / "m.json", motor)
    data = controller_to_dict(PID, "test", PAPER_MODEL)
    canceller = RippleCanceller(motor.ripple_pulses_per_rev, small_signal_fopdt(motor), adapt_s=0.5)
    data["compensation"] = {"ripple": canceller.to_dict()}
    write_controller_file(tmp_path / "c.json", data)
    assert main(["simulate", str(tmp_path / "m.json"), str(tmp_path / "c.json"), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["compensation"]["ripple"]["pulses_per_rev"] == motor.ripple_pulses_per_rev
    bad = {**data, "compensation": {"ripple": {**canceller.to_dict(), "pulses_per_rev": -3}}}
    (tmp_path / "bad.json").write_text(json.dumps({"schema": "servotune.controller/1", **bad}))
    assert main(["simulate", str(tmp_path / "m.json"), str(tmp_path / "bad.json")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error:") and "pulses_per_rev" in err and "Traceback" not in err


def test_the_0_hz_fold_is_where_the_ripple_folds_below_twice_the_fade():
    # 15 pulses at 100 Hz: the ripple folds to 0 Hz at 400, 800, 1200 RPM; 4 RPM off, to 1 Hz.
    for rpm in (400.0, 800.0, 1203.0, -800.0):
        assert at_fold(rpm, 15, TS)
    for rpm in (0.0, 405.0, 815.0, 200.0):
        assert not at_fold(rpm, 15, TS)


def test_at_the_0_hz_fold_the_loop_settles_within_the_folded_ripple_and_keeps_its_angle():
    # Motor 2 held at 800 RPM, where its ripple folds to 0 Hz: the estimate fades out, the loop
    # locks where the folded ripple crosses zero (no mirrored-phase lock), and a 10 RPM step
    # after it is cancelled again (7.0 % here; the same loop without the fade: 22 %, ±0.9 RPM).
    motor = random_motor(2)
    c = cancelled(motor)
    y = held(c, motor, 800.0, 8.0)
    assert abs(float(np.mean(y[-100:])) - 800.0) < 0.5
    step = held_steps(c, motor, [(800.0, 810.0)])[0]
    assert step["os"] < 10.0
    assert step["osc_after"] < 0.15


def test_without_the_fade_the_0_hz_fold_locks_to_a_mirrored_phase(monkeypatch):
    # The same loop with the estimate kept at the fold: the phase slips to the mirrored lock, and
    # the step after it overshoots (22 % here) with the ripple doubled, not cancelled.
    monkeypatch.setattr(ripple_canceller, "FADE_HZ", 1e-9)
    motor = random_motor(2)
    step = held_steps(cancelled(motor), motor, [(800.0, 810.0)])[0]
    assert step["os"] > 15.0
    assert step["osc_after"] > 0.5
