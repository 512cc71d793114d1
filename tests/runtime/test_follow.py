"""The model-based follow check (servotune.runtime.follow): a floating tacho is caught, no plant of the
robust box trips it, and it names the fault for what it is.

The floating-tacho cases run on the fake card through the real ``nidaqmx`` package (virtual time);
the fault-free cases on the simulated backend over the robust box (K ±20 %, T ±20 %, L ±30 %)
with noise and load steps, and on a motor with Coulomb friction and stiction (not an FOPDT).
"""

import numpy as np
import pytest

from servotune.kernel.model import PAPER_MODEL, FopdtModel
from servotune.kernel.pidnn import PidnnController
from servotune.runtime.backends import SimBackend
from servotune.runtime.follow import FollowCheck, FollowSettings
from servotune.runtime.loop import LoopSettings, run
from servotune.runtime.safety import SafetyLimits
from tests.runtime.doubles import KUHN_GAINS, FaultyBackend, FrictionMotor

TS = 0.01


def _box_plant(rng):
    return FopdtModel(PAPER_MODEL.gain * rng.uniform(0.8, 1.2), PAPER_MODEL.time_constant_s * rng.uniform(0.8, 1.2),
                      PAPER_MODEL.dead_time_s * rng.uniform(0.7, 1.3))


def _floating(rng):
    """A tacho input left floating: offset 0-100 mV, noise 0-10 mV, drift ±0.05-0.2 V/s (or none), mains hum."""
    drift = float(rng.choice([-1.0, 1.0]) * rng.uniform(0.05, 0.2)) if rng.random() < 0.75 else 0.0
    return {"offset_v": float(rng.choice([-1.0, 1.0]) * rng.uniform(0.0, 0.1)),
            "noise_v": float(rng.uniform(0.0, 0.01)), "drift_v_per_s": drift,
            "hum_v": float(rng.uniform(0.0, 0.05)), "hum_hz": float(rng.choice([50.0, 60.0]))}


def _floating_case(seed, fake_rig):
    from servotune.runtime.daq_backend import DaqBackend, DaqConfig

    rng = np.random.default_rng(seed)
    truth, setpoint_v = _box_plant(rng), float(rng.uniform(100.0, 800.0)) / 200.0
    off_s, floating = float(rng.uniform(1.5, 4.0)), _floating(rng)
    card, _ = fake_rig(model=truth, noise_rpm=float(rng.uniform(0.0, 2.0)), seed=seed, wire_off_at_s=off_s,
                       floating=floating)
    ctrl = PidnnController.from_pid(*KUHN_GAINS)
    result = run(ctrl, DaqBackend(DaqConfig(), clock=card.clock), np.full(800, setpoint_v),
                 LoopSettings(TS, realtime=True), model=PAPER_MODEL)
    return result, off_s, floating, card


@pytest.mark.parametrize("seed", range(12))
def test_a_floating_tacho_is_caught_within_half_a_second_of_the_clamp(fake_rig, seed):
    result, off_s, floating, card = _floating_case(seed, fake_rig)
    assert result.ended == "reading does not follow", (floating, result.reason)
    assert "polarity" not in result.reason  # not a wiring fault: the user must not be sent there
    rows = result.control_rows()
    t, u = result.t_s[rows], result.u_v[rows]
    t_trip = t[-1]
    # Never before the wire came off (the log's t starts at the first sample, about one Ts after the
    # card's clock origin, from which the wire's time is counted).
    assert t_trip > off_s - 2 * TS
    at_clamp = t[(t >= off_s) & (np.abs(u) >= 10.0 - 1e-9)]
    if at_clamp.size:
        assert t_trip - at_clamp[0] <= 0.5, (floating, t_trip, at_clamp[0])
    assert card.ao["Dev1/ao0"] == 0.0 and result.safe_stop_ok


@pytest.mark.slow
def test_a_floating_tacho_is_caught_in_100_seeded_cases(fake_rig):
    late = []
    for seed in range(100, 200):
        result, off_s, floating, _ = _floating_case(seed, fake_rig)
        rows = result.control_rows()
        t, u = result.t_s[rows], result.u_v[rows]
        at_clamp = t[(t >= off_s) & (np.abs(u) >= 10.0 - 1e-9)]
        ok = result.ended == "reading does not follow" and t[-1] > off_s - 2 * TS and (
            at_clamp.size == 0 or t[-1] - at_clamp[0] <= 0.5)
        if not ok:
            late.append((seed, floating, result.ended, result.reason))
    assert not late, late


def test_zero_mean_noise_on_an_open_input_is_not_called_a_polarity_fault(fake_rig):
    """Issue 21: 2-10 mV of zero-mean noise on an open input was caught by the wrong-sign check, which
    then sent the user to the wiring polarity."""
    from servotune.runtime.daq_backend import DaqBackend, DaqConfig

    for noise_v in (0.002, 0.005, 0.01):
        card, _ = fake_rig(wire_off_at_s=1.0, floating={"noise_v": noise_v})
        result = run(PidnnController.from_pid(*KUHN_GAINS), DaqBackend(DaqConfig(), clock=card.clock),
                     np.ones(400), LoopSettings(TS, realtime=True), model=PAPER_MODEL)
        assert result.ended == "reading does not follow" and "polarity" not in result.reason, result.reason
        assert "does not follow the command" in result.reason


def test_reversed_tacho_is_still_named_wrong_sign(fake_rig):
    from servotune.runtime.daq_backend import DaqBackend, DaqConfig

    card, _ = fake_rig(reversed_tacho=True, noise_rpm=1.0)
    result = run(PidnnController.from_pid(*KUHN_GAINS), DaqBackend(DaqConfig(), clock=card.clock), np.ones(300),
                 LoopSettings(TS, realtime=True), model=PAPER_MODEL)
    assert result.ended == "wrong sign" and "polarity" in result.reason and result.n_cycles < 60


# ---------------------------------------------------------------------------------------------
# No false trip


def _fault_free(seed, plant="fopdt"):
    rng = np.random.default_rng(seed)
    n = 1200
    reference = np.zeros(n)
    k = 0
    while k < n:  # set-points 50-800 RPM, 1.5-4 s each
        hold = int(rng.uniform(1.5, 4.0) / TS)
        reference[k:k + hold] = rng.uniform(50.0, 800.0) / 200.0
        k += hold
    load = np.zeros(n)
    for _ in range(2):  # two load steps of up to ±0.6 V (the paper's is 0.3 V)
        load[int(rng.integers(100, n)):] += rng.uniform(-0.6, 0.6)
    noise = float(rng.uniform(0.0, 3.0))
    if plant == "fopdt":
        backend = SimBackend(_box_plant(rng), TS, load_v=load, noise_rpm=noise, seed=seed)
    elif plant == "physical":  # issue 20's physical CE110, a seeded random one (friction 0-0.4 V, ripple, lag)
        from servotune.kernel.motor import random_motor

        backend = SimBackend(random_motor(seed), TS, load_v=load, noise_rpm=noise, seed=seed)
    else:  # the motor issue's ranges: Coulomb 0-0.4 V, static 1-1.3 times it, a lag of 0-30 ms
        coulomb = float(rng.uniform(0.0, 0.4))
        backend = FrictionMotor(_box_plant(rng), TS, friction_v=coulomb, static_v=coulomb * rng.uniform(1.0, 1.3),
                                lag_s=float(rng.uniform(0.0, 0.03)), noise_rpm=noise, seed=seed,
                                load_v=float(rng.uniform(-0.05, 0.05)))
    return run(PidnnController.from_pid(*KUHN_GAINS), backend, reference, LoopSettings(TS), model=PAPER_MODEL)


@pytest.mark.parametrize("plant", ["fopdt", "friction", "physical"])
def test_no_false_trip_fast_subset(plant):
    endings = [_fault_free(seed, plant) for seed in range(6)]
    assert [r.ended for r in endings] == ["completed"] * 6, [r.reason for r in endings if r.ended != "completed"]


@pytest.mark.slow
@pytest.mark.parametrize("plant", ["fopdt", "friction", "physical"])
def test_no_false_trip_in_200_fault_free_runs_over_the_robust_box(plant):
    bad = [(seed, r.reason) for seed in range(1000, 1200) if (r := _fault_free(seed, plant)).ended != "completed"]
    assert not bad, bad


@pytest.mark.parametrize("friction_v, noise_rpm", [(0.2, 0.0), (0.4, 1.0), (0.4, 3.0), (1.0, 3.0)])
def test_a_400_to_50_rpm_step_on_a_motor_with_friction_is_no_fault(friction_v, noise_rpm):
    """Issue 21: 'sensor not responding' 0.5 s after a 400 -> 50 RPM step on a motor with friction, its
    speed still approaching 50 RPM. With the model, a command that creeps while the reading is still is
    judged on the dynamics (the follow check), and the noise band keeps only the clamp case."""
    reference = np.concatenate([np.full(300, 2.0), np.full(500, 0.25)])
    backend = FrictionMotor(friction_v=friction_v, static_v=1.3 * friction_v, lag_s=0.02, noise_rpm=noise_rpm,
                            seed=3)
    result = run(PidnnController.from_pid(*KUHN_GAINS), backend, reference, LoopSettings(TS), model=PAPER_MODEL)
    assert result.ended == "completed", result.reason
    assert abs(result.y_v[result.n_cycles - 1] * 200.0 - 50.0) < 10.0


def test_the_noise_band_false_trip_on_a_slow_friction_approach_is_gone():
    """A reproduced false 'sensor not responding' of the noise band (no model): the SIMC PID's slow
    approach to 400 RPM on a motor with 0.5 V of Coulomb friction and 3 RPM of noise. With the
    model the run completes, and a dead tacho is still caught."""
    from servotune.design.rules import simc_pid

    g = simc_pid(PAPER_MODEL)
    ctrl = PidnnController.from_pid(g.kp, g.ki, g.kd, TS)
    reference = np.concatenate([np.full(300, 2.0), np.full(500, 0.25)])

    def motor():
        return FrictionMotor(friction_v=0.5, noise_rpm=3.0, seed=1)

    without = run(ctrl, motor(), reference, LoopSettings(TS))
    assert without.ended == "sensor not responding"  # today's check alone
    assert run(ctrl, motor(), reference, LoopSettings(TS), model=PAPER_MODEL).ended == "completed"
    dead = run(ctrl, FaultyBackend("wire-off", at=150, noise_rpm=3.0, seed=1), reference, LoopSettings(TS),
               model=PAPER_MODEL)
    assert dead.ended == "reading does not follow" and 1.5 < dead.t_s[dead.n_cycles - 1] <= 2.0


# ---------------------------------------------------------------------------------------------
# The check itself


def test_on_the_model_itself_the_implied_input_is_the_command():
    """The window's implied input equals the mean delayed command on the exact sampled model (whole-sample delay)."""
    from servotune.kernel.plant import discretise, initial_state, step

    model = FopdtModel(0.9, 0.4, 0.03)
    check = FollowCheck(model, TS, 10.0)
    plant = discretise(model, TS)
    state = initial_state(plant, 0.0, model.gain)
    rng = np.random.default_rng(0)
    u = 0.0
    for k in range(300):
        v = check.observe(state.y)
        if v is not None:
            assert v.implied_v == pytest.approx(v.command_v, abs=1e-9) and v.inside
        u = float(np.clip(u + rng.normal(0.0, 1.0), -10, 10)) if k % 7 == 0 else u
        check.commanded(u)
        state = step(plant, state, u)
    assert not check.tripped


def test_settings_refuse_nonsense():
    for bad in ({"window_s": 0.0}, {"samples": 0}, {"tolerance": 1.0}, {"allowance": -0.1}):
        with pytest.raises(ValueError):
            FollowSettings(**bad)


def test_missed_instants_restart_the_window():
    check = FollowCheck(PAPER_MODEL, TS, 10.0)
    for _ in range(30):
        check.observe(0.0)
        check.commanded(10.0)
    assert check.outside > 0
    check.skip(5, 10.0)
    assert check.outside == 0 and check.observe(0.0) is None  # a new window fills first
    assert FollowCheck(PAPER_MODEL, TS, 10.0).reason()[0] == "reading does not follow"  # even before a window


def test_without_a_model_the_limits_behave_as_before():
    limits = SafetyLimits()
    assert limits.follow == FollowSettings()
    r = run(PidnnController.from_pid(*KUHN_GAINS), FaultyBackend("wire-off", at=100), np.ones(300), LoopSettings(TS))
    assert r.ended == "sensor not responding"


@pytest.mark.slow
def test_the_optimised_pidnn_on_the_box_corners_is_no_fault(tmp_path, capsys):
    """The design the pipeline recommends, run on each corner of the robust box (profile and load
    scenarios, 3 RPM of noise) with the follow check on the model it was designed for."""
    import itertools

    from servotune.cli import main
    from servotune.kernel.model_file import write_model_file
    from servotune.kernel.scenarios import make_scenario
    from servotune.runtime.controllers import load_controller

    write_model_file(tmp_path / "m.json", PAPER_MODEL.to_dict())
    assert main(["design", str(tmp_path / "m.json"), "--method", "pidnn-opt", "-o", str(tmp_path / "c.json")]) == 0
    capsys.readouterr()
    controller, _ = load_controller(tmp_path / "c.json")
    for (a, b, c), name in itertools.product(itertools.product((0.8, 1.2), (0.8, 1.2), (0.7, 1.3)),
                                             ("profile", "load")):
        corner = FopdtModel(PAPER_MODEL.gain * a, PAPER_MODEL.time_constant_s * b, PAPER_MODEL.dead_time_s * c)
        scenario = make_scenario(name)
        backend = SimBackend(corner, TS, load_v=scenario.load_v(TS), noise_rpm=3.0, seed=int(10 * a + b + c))
        result = run(controller, backend, scenario.reference_v(TS), LoopSettings(TS), model=PAPER_MODEL)
        assert result.ended == "completed", (corner, name, result.reason)
