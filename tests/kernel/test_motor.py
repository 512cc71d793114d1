"""The physical CE110 (servotune.kernel.motor): the paper's FOPDT while moving, friction, files."""

import dataclasses
import json

import numpy as np
import pytest

from servotune.cli import main
from servotune.kernel.errors import InputError
from servotune.kernel.model import PAPER_MODEL, P2dModel
from servotune.kernel.model_file import load_model, load_plant, write_model_file, write_motor_file
from servotune.kernel.motor import (
    DEFAULT_MOTOR,
    Ce110Motor,
    MotorPlant,
    motor_for,
    motor_with_ripple,
    random_motor,
    small_signal_fopdt,
    small_signal_p2d,
)
from servotune.kernel.pid import PidController
from servotune.kernel.plant import FopdtPlant, P2dPlant
from servotune.kernel.scenarios import make_scenario
from servotune.kernel.simulate import run_plant_loop, simulate_closed_loop, simulate_open_loop
from servotune.runtime.backends import SimBackend
from servotune.sysid.identify import identify
from servotune.sysid.p2d import p2d_response

TS = 0.01
SEEDS = [1, 2, 3, 4, 5]


def step_record(motor, lo=1.0, hi=2.0, at_s=1.0, duration_s=6.0, noise_rpm=0.5, seed=0):
    u = np.where(np.arange(int(round(duration_s / TS))) * TS >= at_s - 1e-9, hi, lo)
    _, y = simulate_open_loop(MotorPlant(motor, TS), u, noise_rpm=noise_rpm, seed=seed)
    return np.arange(u.size) * TS, u, y


def test_the_default_motor_identifies_as_the_papers_fopdt_between_moving_levels():
    t, u, y = step_record(DEFAULT_MOTOR)
    model = identify(t, u, y).model
    for got, want in ((model.gain, PAPER_MODEL.gain), (model.time_constant_s, PAPER_MODEL.time_constant_s),
                      (model.dead_time_s, PAPER_MODEL.dead_time_s)):
        assert abs(got / want - 1.0) < 0.02, (model, PAPER_MODEL)
    # and its small-signal FOPDT is the paper's, by construction
    small = small_signal_fopdt(DEFAULT_MOTOR)
    assert small.gain == pytest.approx(0.946, rel=1e-9)
    assert small.time_constant_s == pytest.approx(0.4425, rel=1e-6)
    assert small.dead_time_s == pytest.approx(0.0325, rel=1e-3)


@pytest.mark.parametrize("seed", SEEDS, ids=[f"random{s}" for s in SEEDS])
def test_random_motors_identify_near_their_small_signal_fopdt(seed):
    motor = random_motor(seed)
    t, u, y = step_record(motor, seed=seed)
    model = identify(t, u, y).model
    small = small_signal_fopdt(motor)
    assert model.gain == pytest.approx(small.gain, rel=0.01)
    assert model.time_constant_s == pytest.approx(small.time_constant_s, rel=0.03)
    # the tacho filter (up to 30 ms) is a lag, not a delay: L within 6 ms of delay + lags
    assert model.dead_time_s == pytest.approx(small.dead_time_s, abs=0.006)


@pytest.mark.parametrize("u_v", [-3.0, -1.0, 0.5, 1.0, 2.5, 6.0])
def test_the_settled_speed_is_the_static_curve(u_v):
    motor = dataclasses.replace(DEFAULT_MOTOR, ripple_fraction=0.0)
    plant = MotorPlant(motor, TS)
    # from rest, held long (10 T): the speed settles on the moving branch K·(u + offset ∓ V_c)
    y, y_meas = simulate_open_loop(plant, np.full(500, u_v), u0_v=0.0)
    want = 0.946 * (u_v + motor.drive_offset_v - np.sign(u_v) * motor.coulomb_friction_v)
    assert motor.steady_speed_v(u_v) == pytest.approx(want, abs=3e-4)  # the DAC quantises u (0.3 mV LSB)
    assert y[-1] == pytest.approx(motor.steady_speed_v(u_v), abs=1e-4)  # 11 T: e^-11 of the step left
    assert y_meas[-1] == pytest.approx(y[-1], abs=1e-3)  # the filter has settled; ADC LSB 0.3 mV
    assert plant.steady_input_v(want) == pytest.approx(u_v, abs=1e-6)


def test_stiction_sticks_from_rest_and_the_moving_motor_keeps_turning_in_between():
    motor = DEFAULT_MOTOR  # V_c 0.21, V_s 0.25, offset +0.02
    plant = MotorPlant(motor, TS)
    u_between = 0.23 - motor.drive_offset_v  # drive 0.23 V: between the Coulomb and the static friction
    y_rest, _ = simulate_open_loop(plant, np.full(300, u_between), u0_v=0.0)
    assert np.all(y_rest == 0.0)  # never breaks away
    down = np.concatenate([np.full(300, 1.0), np.full(600, u_between)])
    y_down, _ = simulate_open_loop(plant, down, u0_v=1.0)
    assert y_down[-1] == pytest.approx(0.946 * 0.02, abs=1e-4)  # still turning, at K·(0.23 − 0.21)
    y_in_band, _ = simulate_open_loop(plant, np.concatenate([np.full(300, 1.0), np.full(300, 0.1)]), u0_v=1.0)
    assert abs(y_in_band[-1]) < 1e-12  # inside the band it stops, and stays stopped (the filter decays)
    plant_state = plant.initial_state(1.0)
    for _ in range(300):
        plant_state = plant.step(plant_state, 0.1)
    assert plant_state.speed_rad_s == 0.0 and plant_state.direction == 0
    y_break, _ = simulate_open_loop(plant, np.full(300, 0.26 - motor.drive_offset_v), u0_v=0.0)
    assert y_break[-1] > 0.0


def test_ripple_is_periodic_in_the_angle_and_filtered_by_the_tacho():
    raw = dataclasses.replace(DEFAULT_MOTOR, tacho_filter_s=0.0, ripple_fraction=0.02, adc_bits=0)
    filtered = dataclasses.replace(raw, tacho_filter_s=0.03)
    u = np.full(400, 2.0)
    y_true, y_raw = simulate_open_loop(MotorPlant(raw, TS), u)
    _, y_filt = simulate_open_loop(MotorPlant(filtered, TS), u)
    ripple_raw = y_raw - y_true
    # unfiltered, the reading is g·ω·(1 + a·sin(pθ)): its amplitude is a·y
    assert np.max(np.abs(ripple_raw)) == pytest.approx(0.02 * y_true[-1], rel=0.05)
    assert np.max(np.abs(ripple_raw)) <= 0.02 * y_true[-1] * (1 + 1e-9)
    assert np.std(y_filt - y_true) < 0.5 * np.std(ripple_raw)


def test_the_plants_share_the_loop_and_the_fast_fopdt_path_agrees():
    pid = PidController(1.0, 2.0, 0.05, sample_time_s=TS)
    sc = make_scenario("profile")
    fast = simulate_closed_loop(pid, PAPER_MODEL, sc, noise_rpm=1.0, seed=3)
    generic = simulate_closed_loop(pid, FopdtPlant(PAPER_MODEL, TS), sc, noise_rpm=1.0, seed=3)
    np.testing.assert_array_equal(fast.y_v, generic.y_v)
    y, u = np.empty(fast.y_v.size), np.empty(fast.y_v.size)
    noise = 1.0 / 200.0 * np.random.default_rng(3).standard_normal(y.size)
    run_plant_loop(pid, FopdtPlant(PAPER_MODEL, TS), fast.r_v, fast.load_v, noise, -10, 10, 0.0, 0.0, y, u)
    np.testing.assert_allclose(y, fast.y_v, rtol=0, atol=1e-12)


@pytest.mark.parametrize("model", [P2dModel(0.9, 0.4, 0.05, 0.0325), P2dModel(1.2, 0.3, 0.3, 0.0)],
                         ids=["split", "equal-lags"])
def test_the_p2d_plant_is_the_exact_sampling_of_the_p2d_response(model):
    u = np.concatenate([np.full(50, 0.5), np.full(150, 1.5), np.full(100, -0.3)])
    t = np.arange(u.size) * TS
    y, _ = simulate_open_loop(P2dPlant(model, TS), u)
    np.testing.assert_allclose(y, p2d_response(t, u, model), atol=1e-9)


def test_the_sim_backend_runs_the_motor_as_the_simulator_does():
    pid = PidController(1.0, 2.0, 0.0, sample_time_s=TS)
    sc = make_scenario("step")
    res = simulate_closed_loop(pid, DEFAULT_MOTOR, sc)
    backend = SimBackend(DEFAULT_MOTOR, TS)
    state = pid.initial_state(0.0, 0.0, 0.0)
    ys = []
    for r in res.r_v:
        ys.append(backend.true_y())
        u, state = pid.step(state, r, backend.read_y())
        backend.write_u(min(max(u, -10.0), 10.0))
    np.testing.assert_allclose(ys, res.y_v, atol=1e-12)


def test_a_motor_file_round_trips_and_loads_as_its_small_signal_fopdt(tmp_path):
    path = tmp_path / "motor.json"
    motor = random_motor(7)
    write_motor_file(path, motor)
    plant, model = load_plant(path)
    assert plant == motor
    assert model == load_model(path) == small_signal_fopdt(motor)
    data = json.loads(path.read_text())
    data["K"] = 0.5  # no longer the motor's: refused, not silently used
    path.write_text(json.dumps(data))
    with pytest.raises(InputError, match="small-signal"):
        load_model(path)


@pytest.mark.parametrize("motor, match", [
    ({"resistance_ohm": -1.0}, "resistance_ohm"),
    ({"coulomb_friction_v": 0.3, "static_friction_v": 0.2}, "static_friction_v"),
    ({"no_such": 1.0}, "unknown motor parameter"),
    ({"ripple_fraction": "0.01"}, "JSON number"),
    ("not an object", "object"),
], ids=["negative-R", "static-below-coulomb", "unknown-key", "string", "not-object"])
def test_a_bad_motor_file_is_one_input_error(tmp_path, motor, match):
    path = tmp_path / "bad.json"
    write_model_file(tmp_path / "ok.json", PAPER_MODEL.to_dict())
    data = json.loads((tmp_path / "ok.json").read_text())
    data.update({"kind": "ce110-motor", "motor": motor})
    path.write_text(json.dumps(data))
    with pytest.raises(InputError, match=match):
        load_model(path)


def test_an_unknown_kind_is_refused(tmp_path):
    path = tmp_path / "m.json"
    write_model_file(path, {**PAPER_MODEL.to_dict(), "kind": "stepper"})
    with pytest.raises(InputError, match="'kind' must be one of"):
        load_model(path)


def test_the_motor_command_writes_the_default_a_random_one_and_refuses_bad_overrides(tmp_path, capsys):
    out = tmp_path / "m.json"
    assert main(["motor", "-o", str(out)]) == 0
    assert load_plant(out)[0] == DEFAULT_MOTOR
    assert main(["motor", "-o", str(out), "--seed", "4", "--set", "tacho_filter_s=0.02"]) == 0
    assert load_plant(out)[0] == dataclasses.replace(random_motor(4), tacho_filter_s=0.02)
    capsys.readouterr()
    for bad in (["--set", "nope=1"], ["--set", "tacho_filter_s=x"], ["--set", "inductance_h=-1"]):
        assert main(["motor", "-o", str(tmp_path / "b.json"), *bad]) == 2
        err = capsys.readouterr().err
        assert err.startswith("error: ") and err.count("\n") == 1
    assert not (tmp_path / "b.json").exists()


def test_motor_for_gives_the_asked_gain_and_time_constant():
    motor = motor_for(1.2, 0.3, torque_constant_nm_per_a=0.03)
    assert motor.moving_gain == pytest.approx(1.2, rel=1e-12)
    assert motor.poles_s()[0] == pytest.approx(0.3, rel=1e-9)
    with pytest.raises(ValueError, match="negative viscous"):
        motor_for(3.0, 0.3)
    p2d = small_signal_p2d(dataclasses.replace(DEFAULT_MOTOR, tacho_filter_s=0.02))
    assert (p2d.lag1_s, p2d.lag2_s) == pytest.approx((0.4425, 0.02), rel=1e-6)


def test_invalid_parameters_raise_value_error():
    with pytest.raises(ValueError, match="ripple_fraction"):
        Ce110Motor(ripple_fraction=1.5)
    with pytest.raises(ValueError, match="finite"):
        Ce110Motor(inertia_kg_m2=float("nan"))


def test_plant_kinds_are_a_registry():
    from servotune.kernel.kinds import MOTOR_PLANT, PlantKind, plant_kind_names, plant_kind_of, register_plant_kind

    assert plant_kind_names() == ("fopdt", "ce110-motor")
    assert plant_kind_of(DEFAULT_MOTOR) is MOTOR_PLANT
    assert plant_kind_of(PAPER_MODEL).name == "fopdt"
    with pytest.raises(ValueError, match="registered already"):
        register_plant_kind(PlantKind("ce110-motor", Ce110Motor, MOTOR_PLANT.from_dict, MOTOR_PLANT.small_signal))
    with pytest.raises(TypeError, match="not a registered plant kind"):
        plant_kind_of(object())


@pytest.mark.parametrize("tau_s", [0.0, 0.003, 0.012])
def test_the_motor_with_an_identified_ripple_has_the_identified_fopdt(tau_s):
    model = PAPER_MODEL
    motor = motor_with_ripple(model, 15, 0.012, tau_s)
    small = small_signal_fopdt(motor)
    assert small.gain == pytest.approx(model.gain, rel=1e-9)
    assert small.time_constant_s == pytest.approx(model.time_constant_s, rel=1e-6)
    assert small.dead_time_s == pytest.approx(model.dead_time_s, abs=1e-9)
    assert (motor.ripple_pulses_per_rev, motor.ripple_fraction, motor.tacho_filter_s) == (15, 0.012, tau_s)
    assert motor.coulomb_friction_v == 0.0 and motor.drive_offset_v == 0.0
