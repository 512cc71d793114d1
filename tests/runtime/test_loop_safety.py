"""Faults end with 0 V as the last write and a complete, parseable log; clamp, slew, pacing."""

import math
import os
import signal
import time

import numpy as np
import pytest

from servotune.kernel.model import PAPER_MODEL, FopdtModel
from servotune.kernel.pid import PidController
from servotune.kernel.pidnn import PidnnController
from servotune.kernel.scenarios import make_scenario
from servotune.runtime.log import read_log
from servotune.runtime.loop import FLAG_FAULT, FLAG_LATE, FLAG_SHUTDOWN, LoopSettings, run
from servotune.runtime.safety import (
    SafetyGuard,
    SafetyLimits,
    check_setpoints_holdable,
    effective_clamp,
    robust_noise_std,
)
from tests.runtime.doubles import KUHN_GAINS, FaultyBackend

TS = 0.01


def _check_stopped_safely(result, backend, log_path):
    """The common promise: 0 V written last, backend closed after it, log complete."""
    assert backend.writes[-1] == 0.0
    kinds = [c for c, _ in backend.calls]
    assert kinds[-1] == "close" and kinds[-2] == "write"  # 0 V, then close
    log = read_log(log_path)
    assert log["t"].size == result.n_cycles  # every cycle
    assert log["final_u_v"] == 0.0 and log["final_ok"]  # and the final 0 V write, in the trailer
    assert log["final_t_s"] == pytest.approx(log["t"][-1] + TS)  # the instant after the last cycle
    assert log["ended"].startswith(result.ended)
    assert int(result.flags[-1]) & FLAG_SHUTDOWN and result.u_v[-1] == 0.0
    # Row k is instant k plus every instant skipped up to it.
    np.testing.assert_allclose(log["t"], (np.arange(log["t"].size) + np.cumsum(log["missed"])) * TS, atol=1e-12)
    # The log holds exactly what was written, cycle by cycle (a fault row wrote nothing).
    wrote = (log["flags"].astype(int) & FLAG_FAULT) == 0
    np.testing.assert_array_equal(log["u"][wrote], backend.writes[:-1])
    return log


def test_nan_from_the_sensor_stops_with_zero_volts(kuhn_pidnn, tmp_path):
    backend = FaultyBackend("nan", at=30)
    result = run(kuhn_pidnn, backend, np.ones(200), LoopSettings(TS), log_path=tmp_path / "log.csv")
    assert result.ended == "sensor fault" and "nan" in result.reason
    assert result.n_cycles == 31  # 30 good cycles and the faulty reading
    log = _check_stopped_safely(result, backend, tmp_path / "log.csv")
    assert int(log["flags"][30]) & FLAG_FAULT and math.isnan(log["y"][30])
    assert len(backend.writes) == 31  # 30 commands, no command from the NaN, then 0 V


def test_reading_out_of_range_stops(kuhn_pidnn, tmp_path):
    backend = FaultyBackend("range", at=10)
    result = run(kuhn_pidnn, backend, np.ones(100), LoopSettings(TS), log_path=tmp_path / "log.csv")
    assert result.ended == "sensor fault" and "outside" in result.reason
    _check_stopped_safely(result, backend, tmp_path / "log.csv")


def test_frozen_sensor_is_not_responding_after_the_command_moves(kuhn_pidnn, tmp_path):
    backend = FaultyBackend("stuck", at=100)  # frozen at ~0.9 V on the way to 1 V
    reference = np.concatenate([np.ones(150), 2.0 * np.ones(250)])  # then a step the plant must follow
    result = run(kuhn_pidnn, backend, reference, LoopSettings(TS), log_path=tmp_path / "log.csv")
    assert result.ended == "sensor not responding" and "sensor not responding" in result.reason
    # It cannot be flagged before the command has moved, nor later than response_samples plus
    # the smoothing of the command after.
    assert 150 < result.n_cycles <= 150 + SafetyLimits().response_samples + 15
    _check_stopped_safely(result, backend, tmp_path / "log.csv")


@pytest.mark.parametrize("noise_rpm", [0.0, 1.0, 3.0])
def test_wire_off_is_sensor_not_responding_within_half_a_second(kuhn_pidnn, tmp_path, noise_rpm):
    backend = FaultyBackend("wire-off", at=100, noise_rpm=noise_rpm, seed=3)  # 0 V ± noise from 1 s
    result = run(kuhn_pidnn, backend, make_scenario("profile").reference_v(TS), LoopSettings(TS),
                 log_path=tmp_path / "log.csv")
    assert result.ended == "sensor not responding", result.reason
    assert 1.0 < result.t_s[result.n_cycles - 1] <= 1.5
    _check_stopped_safely(result, backend, tmp_path / "log.csv")


def test_reversed_wiring_is_wrong_sign(kuhn_pidnn, tmp_path):
    backend = FaultyBackend("reversed", at=0, noise_rpm=2.0)
    result = run(kuhn_pidnn, backend, np.ones(300), LoopSettings(TS), log_path=tmp_path / "log.csv")
    assert result.ended == "wrong sign" and result.n_cycles < 100
    _check_stopped_safely(result, backend, tmp_path / "log.csv")


def _fault_free_runs(seeds, model):
    scenario = make_scenario("profile")
    reference = scenario.reference_v(TS)
    controller = PidnnController.from_pid(*KUHN_GAINS)
    endings = []
    for seed in seeds:
        backend = FaultyBackend(None, model=model, noise_rpm=3.0, seed=int(seed))
        endings.append(run(controller, backend, reference, LoopSettings(TS)).ended)
    return endings


MISMATCHED = FopdtModel(PAPER_MODEL.gain * 0.8, PAPER_MODEL.time_constant_s, PAPER_MODEL.dead_time_s * 1.3)


@pytest.mark.parametrize("model", [PAPER_MODEL, MISMATCHED], ids=["paper", "K-20%-L+30%"])
def test_no_false_trip_fault_free_profile_runs_fast_subset(model):
    assert _fault_free_runs(range(100, 104), model) == ["completed"] * 4


@pytest.mark.slow
@pytest.mark.parametrize("model", [PAPER_MODEL, MISMATCHED], ids=["paper", "K-20%-L+30%"])
def test_no_false_trip_in_100_fault_free_profile_runs(model):
    endings = _fault_free_runs(range(100), model)
    assert endings == ["completed"] * 100, {e: endings.count(e) for e in set(endings)}


def test_noise_estimate_matches_the_noise_on_a_step_response():
    rng = np.random.default_rng(5)
    for sigma in (0.002, 0.015, 0.05):
        t = np.arange(25) * TS
        clean = PAPER_MODEL.step_response(t, 1.0)
        est = robust_noise_std(clean + sigma * rng.standard_normal(t.size))
        assert 0.5 * sigma < est < 1.6 * sigma, (sigma, est)
    assert robust_noise_std(PAPER_MODEL.step_response(np.arange(25) * TS, 5.0)) < 1e-3  # the curve is not noise


def test_plant_at_rest_with_constant_command_is_not_stuck(kuhn_pidnn):
    # Noise-free plant at rest, r = 0: the reading is exactly 0 for ever, and that is fine.
    backend = FaultyBackend(None)
    result = run(kuhn_pidnn, backend, np.zeros(300), LoopSettings(TS))
    assert result.ended == "completed" and result.n_cycles == 300


def test_exception_inside_the_controller_stops_with_zero_volts(kuhn_pidnn, tmp_path):
    class Exploding:
        sample_time_s, u_min_v, u_max_v = TS, -10.0, 10.0

        def initial_state(self, r=0.0, y=0.0, u=0.0):
            return (kuhn_pidnn.initial_state(r, y, u), 0)

        def step(self, state, r, y):
            inner, k = state
            if k == 40:
                raise ZeroDivisionError("bug in the control law")
            u, inner = kuhn_pidnn.step(inner, r, y)
            return u, (inner, k + 1)

    backend = FaultyBackend(None)
    result = run(Exploding(), backend, np.ones(200), LoopSettings(TS), log_path=tmp_path / "log.csv")
    assert result.ended == "exception" and "ZeroDivisionError" in result.reason
    assert "bug in the control law" in result.error  # the traceback is kept for the report
    assert result.n_cycles == 40
    assert backend.writes[39] > 0.5  # the motor was being driven when it happened
    _check_stopped_safely(result, backend, tmp_path / "log.csv")


def test_backend_exception_mid_run_still_writes_zero(kuhn_pidnn, tmp_path):
    backend = FaultyBackend("raise", at=25)
    result = run(kuhn_pidnn, backend, np.ones(100), LoopSettings(TS), log_path=tmp_path / "log.csv")
    assert result.ended == "exception" and "tacho cable" in result.reason
    _check_stopped_safely(result, backend, tmp_path / "log.csv")


def test_repeated_late_cycles_stop_the_run(kuhn_pidnn, tmp_path):
    # From sample 10 every read takes 2 Ts: every following cycle misses instants.
    backend = FaultyBackend("slow", at=10, delay_s=2 * TS)
    limits = SafetyLimits(max_consecutive_late=4)
    result = run(kuhn_pidnn, backend, np.ones(100), LoopSettings(TS, realtime=True), limits,
                 log_path=tmp_path / "log.csv")
    assert result.ended == "late cycles"
    assert result.late_cycles >= 1
    log = _check_stopped_safely(result, backend, tmp_path / "log.csv")
    late = (log["flags"].astype(int) & FLAG_LATE) > 0
    trailing = int(np.argmin(late[::-1])) if not late.all() else late.size  # the late rows at the end
    assert trailing >= 1 and np.all(log["missed"][-trailing:] >= 1)  # each after skipping the instants its read covered
    # Every skipped instant counts as a late cycle: the four are reached by the missed instants.
    import re

    counted = int(re.match(r"(\d+) consecutive", result.reason).group(1))
    assert counted >= 4 and counted <= int(log["missed"][-trailing:].sum()) + trailing


def test_controller_nan_is_a_fault_never_a_silent_zero(tmp_path):
    class NanAt(PidController):
        def step(self, state, r, y):
            u, state = super().step(state, r, y)
            return (math.nan if r > 1.5 else u), state

    backend = FaultyBackend(None)
    ref = np.concatenate([np.ones(50), 2.0 * np.ones(50)])
    result = run(NanAt(*KUHN_GAINS, sample_time_s=TS), backend, ref, LoopSettings(TS), log_path=tmp_path / "log.csv")
    assert result.ended == "controller fault" and "nan" in result.reason
    assert result.n_cycles == 51 and len(backend.writes) == 51  # 50 commands, no command from the NaN, 0 V
    _check_stopped_safely(result, backend, tmp_path / "log.csv")


def test_absurd_gains_are_a_controller_fault(tmp_path):
    backend = FaultyBackend(None)
    result = run(PidController(1e300, 0.0, 0.0, sample_time_s=TS), backend, np.ones(100), LoopSettings(TS),
                 log_path=tmp_path / "log.csv")
    assert result.ended == "controller fault" and "a relay" in result.reason, result.reason
    assert result.n_cycles < 100
    _check_stopped_safely(result, backend, tmp_path / "log.csv")


def test_second_signal_escalates_and_abandons_the_cycle(kuhn_pidnn, tmp_path):
    class Hanging:
        sample_time_s, u_min_v, u_max_v = TS, -10.0, 10.0

        def initial_state(self, r=0.0, y=0.0, u=0.0):
            return (kuhn_pidnn.initial_state(r, y, u), 0)

        def step(self, state, r, y):
            inner, k = state
            if k == 30:
                os.kill(os.getpid(), signal.SIGINT)  # Ctrl-C: stop at the end of this cycle ...
                os.kill(os.getpid(), signal.SIGINT)  # ... Ctrl-C again: stop now
                time.sleep(5.0)  # a cycle that would never end on its own
            u, inner = kuhn_pidnn.step(inner, r, y)
            return u, (inner, k + 1)

    backend = FaultyBackend(None)
    t0 = time.perf_counter()
    result = run(Hanging(), backend, np.ones(200), LoopSettings(TS), log_path=tmp_path / "log.csv")
    assert time.perf_counter() - t0 < 2.0
    assert result.ended == "signal" and "second signal (SIGINT)" in result.reason and result.n_cycles == 30
    _check_stopped_safely(result, backend, tmp_path / "log.csv")
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


@pytest.mark.parametrize("signame", ["SIGHUP", "SIGQUIT", "SIGTERM"])
def test_every_stop_signal_ends_cleanly(kuhn_pidnn, tmp_path, signame):
    sig = getattr(signal, signame)

    class Signalling(FaultyBackend):
        def read_y(self):
            if self.reads == 50:
                os.kill(os.getpid(), sig)
            return super().read_y()

    backend = Signalling(None)
    result = run(kuhn_pidnn, backend, np.ones(500), LoopSettings(TS), log_path=tmp_path / "log.csv")
    assert result.ended == "signal" and signame in result.reason and result.n_cycles == 51
    _check_stopped_safely(result, backend, tmp_path / "log.csv")
    assert signal.getsignal(sig) == signal.SIG_DFL


def test_sigterm_mid_run_stops_cleanly(kuhn_pidnn, tmp_path):
    class Signalling(FaultyBackend):
        def read_y(self):
            if self.reads == 50:
                os.kill(os.getpid(), signal.SIGTERM)  # the handler only sets a flag
            return super().read_y()

    backend = Signalling(None)
    result = run(kuhn_pidnn, backend, np.ones(500), LoopSettings(TS), log_path=tmp_path / "log.csv")
    assert result.ended == "signal" and "SIGTERM" in result.reason
    assert result.n_cycles == 51  # the cycle in progress is finished, then the run stops
    _check_stopped_safely(result, backend, tmp_path / "log.csv")
    assert signal.getsignal(signal.SIGTERM) == signal.SIG_DFL  # handlers restored


def test_clamp_and_slew_limit():
    guard = SafetyGuard(SafetyLimits(-5.0, 5.0, slew_v_per_s=100.0), TS)  # 1 V per sample
    assert guard.limit_output(3.0) == pytest.approx(1.0)
    assert guard.limit_output(3.0) == pytest.approx(2.0)
    guard = SafetyGuard(SafetyLimits(-5.0, 5.0), TS)
    assert guard.limit_output(12.0) == 5.0 and guard.limit_output(-7.0) == -5.0
    assert guard.controller_fault(math.nan) and guard.controller_fault(math.inf) and guard.controller_fault(-1e300)
    assert guard.controller_fault(12.0) is None  # merely beyond the clamp: clamped, not a fault


def test_clamp_is_the_intersection_and_unholdable_setpoints_are_refused():
    limits = effective_clamp(SafetyLimits(-10.0, 10.0), (-8.0, 9.0), (-2.0, 2.0))
    assert (limits.u_min_v, limits.u_max_v) == (-2.0, 2.0)
    with pytest.raises(ValueError, match="does not overlap"):
        effective_clamp(SafetyLimits(), (0.5, 5.0))
    check_setpoints_holdable(np.full(10, 1.8), 0.946, -2.0, 2.0)  # needs 1.90 V: holdable
    with pytest.raises(ValueError, match="needs 3.17 V"):
        check_setpoints_holdable(np.full(10, 3.0), 0.946, -2.0, 2.0)


def test_output_clamp_applies_in_the_loop(tmp_path):
    aggressive = PidController(50.0, 0.0, 0.0, sample_time_s=TS)  # wants 50 V on a 1 V step
    backend = FaultyBackend(None)
    result = run(aggressive, backend, np.ones(50), LoopSettings(TS), SafetyLimits(-4.0, 4.0))
    assert max(backend.writes) == 4.0 and result.ended == "completed"


def test_slew_limit_in_the_loop(kuhn_pidnn):
    backend = FaultyBackend(None)
    run(kuhn_pidnn, backend, np.ones(100), LoopSettings(TS), SafetyLimits(slew_v_per_s=50.0))
    du = np.diff([0.0] + backend.writes[:-1])
    assert np.max(np.abs(du)) <= 0.5 + 1e-12  # the final 0 V write is exempt (stopping must not wait)


def test_paced_loop_keeps_absolute_deadlines(kuhn_pidnn):
    backend = FaultyBackend(None)
    result = run(
        kuhn_pidnn, backend, np.ones(30), LoopSettings(TS, realtime=True), SafetyLimits(max_consecutive_late=None)
    )
    rows = result.control_rows()
    # Start k·Ts after the first cycle, give or take the lateness it records.
    # (on a busy machine a sleep may overshoot the tolerance: that instant is then skipped).
    np.testing.assert_allclose(result.t_actual_s[rows] - result.lateness_ms[rows] * 1e-3, result.t_s[rows], atol=1e-6)
    assert np.all(result.lateness_ms[rows] <= 0.25 * TS * 1e3 + 0.05)  # no step on a stale instant
    assert result.n_cycles + result.missed_samples == 30
    assert result.t_actual_s[result.n_cycles - 1] >= result.t_s[result.n_cycles - 1]  # it really waited
    assert result.timing_ms()["lateness_ms"] is not None


def test_realtime_priority_refused_is_a_note_not_an_error(monkeypatch):
    from servotune.runtime.loop import RealtimePriority

    def refuse(pid, policy, param):
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    with RealtimePriority(10) as priority:
        pass
    assert "refused" in priority.note and "Operation not permitted" in priority.note
    with RealtimePriority(0) as priority:
        assert priority.note == "normal priority"
    with pytest.raises(ValueError):
        RealtimePriority(150)


def test_random_plants_no_false_trip_and_wire_off_caught(kuhn_pidnn):
    """Seeded plants around the paper's (K ±30 %, T ±30 %, L ±50 %), 0–3 RPM of noise."""
    rng = np.random.default_rng(2026)
    reference = make_scenario("profile").reference_v(TS)[:600]  # 200 RPM, then 400 RPM from 5 s
    for _ in range(6):
        model = FopdtModel(
            PAPER_MODEL.gain * rng.uniform(0.7, 1.3),
            PAPER_MODEL.time_constant_s * rng.uniform(0.7, 1.3),
            PAPER_MODEL.dead_time_s * rng.uniform(0.5, 1.5),
        )
        noise, seed, at = float(rng.uniform(0.0, 3.0)), int(rng.integers(1 << 30)), int(rng.integers(100, 400))
        healthy = run(kuhn_pidnn, FaultyBackend(None, model=model, noise_rpm=noise, seed=seed), reference,
                      LoopSettings(TS))
        assert healthy.ended == "completed", (model, noise, healthy.reason)
        broken = run(kuhn_pidnn, FaultyBackend("wire-off", at=at, model=model, noise_rpm=noise, seed=seed), reference,
                     LoopSettings(TS))
        assert broken.ended == "sensor not responding", (model, noise, broken.reason)
        assert at * TS < broken.t_s[broken.n_cycles - 1] <= at * TS + 0.5


@pytest.mark.parametrize("method", ["simc", "kuhn-fast", "zn", "imc", "amigo"])
def test_designed_controllers_no_false_trip_and_wire_off_caught(tmp_path, capsys, method):
    """Every tuning rule's controller: settling after a step (its command still moving while the
    speed sits at the set-point) is no 'not responding'; a wire off is."""
    from servotune.cli import main
    from servotune.kernel.model_file import write_model_file
    from servotune.runtime.controllers import load_controller

    write_model_file(tmp_path / "m.json", PAPER_MODEL.to_dict())
    assert main(["design", str(tmp_path / "m.json"), "--method", method, "-o", str(tmp_path / "c.json")]) == 0
    capsys.readouterr()
    controller, _ = load_controller(tmp_path / "c.json")
    reference = make_scenario("profile").reference_v(TS)
    for seed in (1, 2):
        ok = run(controller, FaultyBackend(None, noise_rpm=3.0, seed=seed), reference, LoopSettings(TS))
        assert ok.ended == "completed", ok.reason
    cut = run(controller, FaultyBackend("wire-off", at=520, noise_rpm=3.0, seed=3), reference, LoopSettings(TS))
    assert cut.ended == "sensor not responding" and 5.2 < cut.t_s[cut.n_cycles - 1] <= 5.7


@pytest.mark.parametrize("mode, ending", [("wire-off", "sensor not responding"), ("reversed", "wrong sign"),
                                          (None, "completed")])
def test_open_loop_step_experiment_checks_the_sensor_too(tmp_path, mode, ending):
    from servotune.runtime.experiment import StepExperiment, run_step_experiment

    backend = FaultyBackend(mode, at=0, noise_rpm=2.0, seed=9)
    result = run_step_experiment(StepExperiment(0.0, 2.0, 0.5, 3.0), backend, tmp_path / "step.csv")
    assert result.ended == ending, result.reason
    if mode is not None:  # caught within about half a second of the step
        assert 0.5 < result.t_s[result.n_cycles - 1] <= 1.1
    _check_stopped_safely(result, backend, tmp_path / "step.csv")


def test_no_garbage_collection_inside_a_paced_run(kuhn_pidnn):
    """Issue 21: after its designs, an autotune's full collections took 25-41 ms; one inside a run
    misses samples. A paced run collects before its first cycle, freezes the survivors and keeps the
    collector off until it has written 0 V."""
    import gc

    from tests.runtime.fake_daqmx import VirtualClock

    seen = []

    class Watching:
        sample_time_s, u_min_v, u_max_v = TS, -10.0, 10.0

        def initial_state(self, r=0.0, y=0.0, u=0.0):
            return kuhn_pidnn.initial_state(r, y, u)

        def step(self, state, r, y):
            seen.append((gc.isenabled(), gc.get_freeze_count() > 0))
            return kuhn_pidnn.step(state, r, y)

    assert gc.isenabled()
    clock = VirtualClock()
    backend = SimBackendOnClock(clock)
    result = run(Watching(), backend, np.ones(50), LoopSettings(TS, realtime=True), clock=clock)
    assert result.ended == "completed" and result.pacing == "software"
    assert seen and all(s == (False, True) for s in seen)
    assert gc.isenabled() and gc.get_freeze_count() == 0  # back on, nothing left frozen


class SimBackendOnClock:
    """The paper's plant, paced in software on a virtual clock."""

    name = "sim"

    def __init__(self, clock):
        from servotune.runtime.backends import SimBackend

        self.inner, self.clock = SimBackend(PAPER_MODEL, TS), clock

    def open(self):
        pass

    def read_y(self):
        return self.inner.read_y()

    def write_u(self, u):
        self.inner.write_u(u)

    def close(self):
        pass
