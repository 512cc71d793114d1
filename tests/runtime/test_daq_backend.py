"""The DAQ backend against the real ``nidaqmx`` package, with only its library interpreter faked.

``tests.runtime.fake_daqmx`` replaces what ``nidaqmx.utils._select_interpreter`` returns, so
``Task``, the channel collections, the timing, the stream reader/writer and ``WatchdogTask``
are the installed package's code; every call that reaches the fake is bound against the real
``LibraryInterpreter`` signature. The card runs on virtual time (``VirtualClock``), so 1,000
hardware-timed cycles take a fraction of a second. What this cannot check: the real driver's
timing, the electrical side, the wiring.
"""

import gc
import math
import sys

import nidaqmx
import numpy as np
import pytest
from nidaqmx.constants import AcquisitionType, Level, TerminalConfiguration
from nidaqmx.errors import DaqError
from nidaqmx.stream_writers import AnalogSingleChannelWriter

from servotune.kernel.errors import InputError
from servotune.kernel.model import FopdtModel
from servotune.runtime.daq_backend import DaqBackend, DaqConfig, import_nidaqmx, zero_output
from servotune.runtime.log import read_log
from servotune.runtime.loop import FLAG_LATE, FLAG_SHUTDOWN, LoopSettings, run
from servotune.runtime.safety import SafetyLimits

TS = 0.01


def _calls(interp, name):
    return [c for c in interp.calls if c[0] == name]


def _ao_writes(card):
    return [e[2] for e in card.journal if e[0] == "write"]


def _run(backend, controller, n, tmp_path, limits=SafetyLimits(), reference=None):
    ref = np.ones(n) if reference is None else reference
    return run(controller, backend, ref, LoopSettings(TS, realtime=True), limits, log_path=tmp_path / "log.csv")


def test_fake_is_held_to_the_real_interpreter_signatures(fake_rig):
    card, interp = fake_rig()
    with pytest.raises(TypeError):
        interp.read_analog_scalar_f64(None)  # the real method takes (task, timeout)
    with pytest.raises(NotImplementedError, match="does not imitate"):
        interp.read_analog_f64  # noqa: B018 - a real method the fake does not imitate fails loudly
    with pytest.raises(AttributeError):
        interp.no_such_method  # noqa: B018


def test_hardware_timed_setup_channels_ranges_watchdog(fake_rig, kuhn_pidnn, tmp_path):
    card, interp = fake_rig(name="Dev2")
    cfg = DaqConfig("Dev2/ai3", "Dev2/ao1", -5.0, 5.0, -8.0, 8.0, "DIFF", watchdog_line="Dev2/port0/line3")
    backend = DaqBackend(cfg, clock=card.clock)
    result = _run(backend, kuhn_pidnn, 50, tmp_path)
    assert result.ended == "completed" and result.pacing == "hardware"
    (_, ai_args, _), = _calls(interp, "create_ai_voltage_chan")
    assert ai_args[1] == "Dev2/ai3" and ai_args[3] == TerminalConfiguration.DIFF.value and ai_args[4:6] == (-5.0, 5.0)
    (_, ao_args, _), = _calls(interp, "create_ao_voltage_chan")
    assert ao_args[1] == "Dev2/ao1" and ao_args[3:5] == (-8.0, 8.0)
    # AI hardware-timed single point at 1/Ts = 100 Hz.
    (_, clk, _), = _calls(interp, "cfg_samp_clk_timing")
    assert clk[1] == pytest.approx(100.0) and clk[4] == AcquisitionType.HW_TIMED_SINGLE_POINT.value
    # Explicit timeouts of 2 Ts on every read and write, never the driver's 10 s.
    assert {c[1][1] for c in _calls(interp, "read_analog_scalar_f64")} == {2 * TS}
    assert {c[1][2] for c in _calls(interp, "write_analog_scalar_f64")} == {2 * TS}
    # 0 V on the output before the input even exists.
    names = [c[0] for c in interp.calls]
    first_write = names.index("write_analog_scalar_f64")
    assert interp.calls[first_write][1][3] == 0.0 and first_write < names.index("create_ai_voltage_chan")
    # The watchdog: on the drive's enable line (low on expiry), never on the AO channel (the X Series
    # refuses that); reset every cycle, closed after the AO and DO tasks.
    (_, wd_args, _), = _calls(interp, "create_watchdog_timer_task_ex")
    assert wd_args[0] == "Dev2" and wd_args[2] == pytest.approx(0.25)
    assert not _calls(interp, "cfg_watchdog_ao_expir_states")
    (_, exp, _), = _calls(interp, "cfg_watchdog_do_expir_states")
    assert exp[1] == "Dev2/port0/line3" and list(exp[2]) == [Level.LOW.value]
    assert len([c for c in _calls(interp, "control_watchdog_task") if c[1][1] == 0]) >= 50
    assert "watchdog armed: Dev2/port0/line3" in backend.watchdog_note
    line = [e for e in card.journal if e[0] == "write" and e[1] == "Dev2/port0/line3"]
    assert [e[2] for e in line] == [False, True, False]  # low at set-up, high for the run, low after
    kinds = [e for e in card.journal if e[0] in ("clear", "write")]
    assert kinds[-7:] == [
        ("write", "Dev2/ao1", 0.0),
        ("write", "Dev2/ao1", 0.0),
        ("clear", "ao"),
        ("write", "Dev2/port0/line3", False),
        ("clear", "do"),
        ("clear", "watchdog"),
        ("clear", "ai"),
    ]
    assert card.ao == {"Dev2/ao1": 0.0}


def test_the_fake_card_refuses_an_analog_expiration_state_as_the_x_series_does(fake_rig):
    """Issue 21: two tests passed only because the fake accepted an AO expiration state."""
    import nidaqmx
    from nidaqmx.constants import WatchdogAOExpirState
    from nidaqmx.system import WatchdogTask
    from nidaqmx.types import AOExpirationState

    fake_rig()
    wd = WatchdogTask("Dev1", timeout=0.25)
    with pytest.raises(nidaqmx.errors.DaqError) as info:
        wd.cfg_watchdog_ao_expir_states([AOExpirationState(physical_channel="Dev1/ao0", expiration_state=0.0,
                                                           output_type=WatchdogAOExpirState.VOLTAGE)])
    assert info.value.error_code == -200452
    wd.close()


def test_without_a_watchdog_line_no_watchdog_is_armed_and_the_note_says_why(fake_rig, kuhn_pidnn, tmp_path):
    card, interp = fake_rig()
    backend = DaqBackend(DaqConfig(), clock=card.clock)
    assert _run(backend, kuhn_pidnn, 50, tmp_path).ended == "completed"
    assert not _calls(interp, "create_watchdog_timer_task_ex")
    assert "not armed" in backend.watchdog_note and "digital lines only" in backend.watchdog_note


def test_software_pacing_on_the_card_has_no_sample_clock(fake_rig, kuhn_pidnn, tmp_path):
    card, interp = fake_rig()
    backend = DaqBackend(DaqConfig(pacing="software", watchdog_s=None), clock=card.clock)
    result = _run(backend, kuhn_pidnn, 200, tmp_path)
    assert result.ended == "completed" and result.pacing == "software" and result.missed_samples == 0
    assert not _calls(interp, "cfg_samp_clk_timing") and not _calls(interp, "create_watchdog_timer_task_ex")
    assert abs(result.y_v[-2] - 1.0) < 0.05  # it really controlled the plant behind the card
    np.testing.assert_allclose(result.t_actual_s[:-1] - result.lateness_ms[:-1] * 1e-3, np.arange(200) * TS, atol=1e-9)


def _expected_missed(stall_s, tol_s=0.25 * TS):
    """Instants skipped after a stall of ``stall_s`` that starts at an instant: the ones it covers,
    and the one it ends in if it ends more than ``tol_s`` after it (independent of servotune.runtime.timing)."""
    whole = int(stall_s // TS)
    return whole if stall_s - whole * TS > tol_s else whole - 1


@pytest.mark.parametrize("policy", ["silent", "error", "warning"])
def test_1000_cycles_with_a_35_ms_stall_log_exactly_the_missed_samples(fake_rig, kuhn_pidnn, tmp_path, policy):
    card, interp = fake_rig(stalls={500: 0.035}, late_policy=policy)
    backend = DaqBackend(DaqConfig(), clock=card.clock)
    result = _run(backend, kuhn_pidnn, 1000, tmp_path)
    assert result.ended == "completed" and result.pacing == "hardware"
    log = read_log(tmp_path / "log.csv")
    assert int(log["missed"].sum()) == 3 == _expected_missed(0.035)
    (row,) = np.flatnonzero(log["missed"])
    assert log["missed"][row] == 3 and int(log["flags"][row]) & FLAG_LATE
    assert log["t"][row] - log["t"][row - 1] == pytest.approx(4 * TS)  # t skips the 3 missed instants
    assert log["t"].size == 1000 - 3
    steps = np.diff(log["t_actual"])
    assert steps.min() >= 0.5 * TS  # no burst of overdue steps
    assert log["final_u_v"] == 0.0 and log["final_ok"] and card.ao["Dev1/ao0"] == 0.0
    assert _ao_writes(card)[-1] == 0.0
    assert backend.driver_late_reports == (0 if policy == "silent" else 1)


def test_random_stalls_skip_exactly_the_instants_they_cover(fake_rig, kuhn_pidnn, tmp_path):
    rng = np.random.default_rng(11)
    stalls = {int(k): float(s) for k, s in zip(rng.choice(np.arange(20, 380, 40), 6, replace=False),
                                               rng.uniform(0.004, 0.08, 6))}
    card, _ = fake_rig(stalls=dict(stalls))
    result = _run(DaqBackend(DaqConfig(watchdog_s=None), clock=card.clock), kuhn_pidnn, 450, tmp_path,
                  SafetyLimits(max_consecutive_late=None))
    assert result.ended == "completed"
    assert result.missed_samples == sum(_expected_missed(s) for s in stalls.values())
    assert np.diff(result.t_actual_s[:-1]).min() >= 0.5 * TS


def test_range_error_200561_and_the_clamp_that_prevents_it(fake_rig, kuhn_pidnn, tmp_path):
    card, _ = fake_rig()
    task = nidaqmx.Task()
    task.ao_channels.add_ao_voltage_chan("Dev1/ao0", min_val=-2.0, max_val=2.0)
    with pytest.raises(DaqError) as err:
        AnalogSingleChannelWriter(task.out_stream, auto_start=True).write_one_sample(3.0, timeout=0.02)
    assert err.value.error_code == -200561
    task.close()
    # The backend's AO range narrows the clamp: a loop that wants 3 V gets 2 V, not a driver error.
    backend = DaqBackend(DaqConfig(ao_min_v=-2.0, ao_max_v=2.0), clock=card.clock)
    result = _run(backend, kuhn_pidnn, 100, tmp_path, reference=np.full(100, 3.0))
    assert result.ended == "completed" and max(result.u_v) == 2.0


def test_invalid_task_200088_after_clear_and_the_dac_keeps_its_value(fake_rig):
    card, _ = fake_rig()
    task = nidaqmx.Task()
    task.ao_channels.add_ao_voltage_chan("Dev1/ao0")
    writer = AnalogSingleChannelWriter(task.out_stream, auto_start=True)
    writer.write_one_sample(2.5, timeout=0.02)
    task.close()
    assert card.ao["Dev1/ao0"] == 2.5  # cleared task, output still driven (X Series behaviour)
    with pytest.raises(DaqError) as err:
        writer.write_one_sample(0.0, timeout=0.02)
    assert err.value.error_code == -200088
    assert "0 V written to Dev1/ao0" in zero_output(DaqConfig())
    assert card.ao["Dev1/ao0"] == 0.0  # what `servotune zero` is for


def test_final_zero_write_failing_is_reported_not_claimed(fake_rig, kuhn_pidnn, tmp_path):
    card, _ = fake_rig(fail_writes_after=120)
    result = _run(DaqBackend(DaqConfig(), clock=card.clock), kuhn_pidnn, 300, tmp_path)
    assert result.ended == "exception" and "cannot be accessed" in result.reason
    assert not result.safe_stop_ok and "output may still be driven" in result.reason
    summary = result.summary()
    assert summary["final_write_v"] is None and summary["output_may_be_v"] == pytest.approx(card.ao["Dev1/ao0"])
    assert card.ao["Dev1/ao0"] > 0.5  # the DAC really is still driven
    log = read_log(tmp_path / "log.csv")
    assert not log["final_ok"] and log["final_u_v"] == pytest.approx(card.ao["Dev1/ao0"])


def test_the_watchdog_drops_the_drive_enable_when_the_loop_hangs(fake_rig, kuhn_pidnn, tmp_path):
    card, _ = fake_rig(stalls={60: 0.4})  # hung for 0.4 s inside a write: longer than the 0.25 s watchdog
    result = _run(DaqBackend(DaqConfig(watchdog_line="Dev1/port0/line0"), clock=card.clock), kuhn_pidnn, 200,
                  tmp_path)
    assert any(e[0] == "watchdog expired" for e in card.journal)
    assert card.do["Dev1/port0/line0"] is False and card.locked  # the card cut the drive by itself
    # The loop sees the expiry after the stall and stops with 0 V (the AO still held the command:
    # the watchdog cannot touch it); the line stays locked low until 'servotune zero' clears it.
    assert result.ended == "exception" and "watchdog expired" in result.reason and result.safe_stop_ok
    assert card.ao["Dev1/ao0"] == 0.0


def test_device_without_watchdog_runs_with_a_note(fake_rig, kuhn_pidnn, tmp_path):
    card, _ = fake_rig(watchdog_supported=False)
    backend = DaqBackend(DaqConfig(watchdog_line="Dev1/port0/line0"), clock=card.clock)
    result = _run(backend, kuhn_pidnn, 50, tmp_path)
    assert result.ended == "completed" and "not available" in backend.watchdog_note


@pytest.mark.parametrize("lsb", [1, 3])
def test_wire_off_with_adc_noise_is_sensor_not_responding_within_half_a_second(fake_rig, kuhn_pidnn, tmp_path, lsb):
    card, _ = fake_rig(noise_lsb=lsb, wire_off_at_s=1.0, seed=lsb)
    result = _run(DaqBackend(DaqConfig(), clock=card.clock), kuhn_pidnn, 500, tmp_path)
    assert result.ended == "sensor not responding", result.reason
    t_stop = result.t_s[result.n_cycles - 1]
    assert 1.0 < t_stop <= 1.5
    assert card.ao["Dev1/ao0"] == 0.0 and result.safe_stop_ok


def test_reversed_tacho_is_wrong_sign(fake_rig, kuhn_pidnn, tmp_path):
    card, _ = fake_rig(reversed_tacho=True, noise_lsb=2)
    result = _run(DaqBackend(DaqConfig(), clock=card.clock), kuhn_pidnn, 300, tmp_path)
    assert result.ended == "wrong sign" and "polarity" in result.reason
    assert result.t_s[result.n_cycles - 1] < 1.0 and card.ao["Dev1/ao0"] == 0.0


def test_bad_device_is_an_input_error_and_the_output_task_is_closed(fake_rig):
    card, interp = fake_rig()
    with pytest.raises(InputError, match="Device identifier is invalid"):
        DaqBackend(DaqConfig(ai_channel="Dev9/ai0"), clock=card.clock).open()
    assert card.ao == {"Dev1/ao0": 0.0}
    # The AO task (zeroed first) and the half-made AI task; the watchdog was not armed yet.
    assert [e for e in card.journal if e[0] == "clear"] == [("clear", "ao"), ("clear", None)]


def test_no_driver_is_a_clear_input_error():
    # The real package with its real interpreter: this machine has no NI-DAQmx library.
    with pytest.raises(InputError, match="NI-DAQmx driver not usable"):
        DaqBackend().open()


def test_missing_package_is_a_clear_input_error(monkeypatch):
    monkeypatch.setitem(sys.modules, "nidaqmx", None)  # import nidaqmx raises ImportError
    with pytest.raises(InputError, match="pip install"):
        import_nidaqmx()


def test_bad_config_is_refused():
    with pytest.raises(ValueError, match="0 V"):
        DaqConfig(ao_min_v=0.5)
    with pytest.raises(ValueError, match="terminal_config"):
        DaqConfig(terminal_config="XYZ")
    with pytest.raises(ValueError, match="pacing"):
        DaqConfig(pacing="psychic")


def test_shutdown_row_is_the_last_data_row(fake_rig, kuhn_pidnn, tmp_path):
    card, _ = fake_rig()
    _run(DaqBackend(DaqConfig(), clock=card.clock), kuhn_pidnn, 80, tmp_path)
    rows = [ln for ln in (tmp_path / "log.csv").read_text().splitlines() if ln and not ln.startswith("#")]
    last = rows[-1].split(",")
    assert float(last[3]) == 0.0 and int(last[-1]) & FLAG_SHUTDOWN and float(last[0]) == pytest.approx(0.8)
    assert math.isfinite(float(last[2]))


def test_a_dead_sample_clock_ends_the_run_after_one_explicit_timeout(fake_rig, kuhn_pidnn, tmp_path):
    card, _ = fake_rig(clock_dead=True)
    t0 = card.clock.t
    result = _run(DaqBackend(DaqConfig(), clock=card.clock), kuhn_pidnn, 100, tmp_path)
    assert result.ended == "exception" and "-200474" in result.reason
    assert card.clock.t - t0 < 2 * TS + 0.005  # the read gave up after its 2 Ts timeout, not the driver's 10 s
    assert result.n_cycles == 0 and card.ao["Dev1/ao0"] == 0.0 and result.safe_stop_ok


def test_step_experiment_on_the_card_then_identify_recovers_the_model(fake_rig, tmp_path, capsys):
    """experiment → identify through the real nidaqmx package: K 1 %, T 3 %, L 3 ms."""
    from servotune.cli import main
    from servotune.runtime.experiment import StepExperiment, run_step_experiment

    model = FopdtModel(0.9, 0.35, 0.045)
    card, _ = fake_rig(model=model, noise_lsb=2, seed=4)
    experiment = StepExperiment(0.0, 2.0, 0.5, 0.5 + 8 * model.time_constant_s)
    result = run_step_experiment(experiment, DaqBackend(DaqConfig(), clock=card.clock), tmp_path / "step.csv", True)
    assert result.ended == "completed" and result.pacing == "hardware" and card.ao["Dev1/ao0"] == 0.0
    assert main(["identify", str(tmp_path / "step.csv"), "--time", "t", "--input", "u", "--output", "y", "--json"]) == 0
    found = __import__("json").loads(capsys.readouterr().out)
    assert found["K"] == pytest.approx(model.gain, rel=0.01)
    assert found["T"] == pytest.approx(model.time_constant_s, rel=0.03)
    assert found["L"] == pytest.approx(model.dead_time_s, abs=0.003)


def test_reads_that_always_come_too_late_end_as_late_cycles_never_a_stale_step(fake_rig, kuhn_pidnn, tmp_path):
    # From 0.5 s on every sample is 4 ms old when the read returns: more than Ts/4.
    card, _ = fake_rig(read_latency_s=0.4 * TS, latency_from_s=0.5)
    backend = DaqBackend(DaqConfig(), clock=card.clock)
    result = _run(backend, kuhn_pidnn, 100, tmp_path)
    assert result.ended == "late cycles" and "lost the sample clock" in result.reason
    assert 0.45 <= result.t_s[result.n_cycles - 1] <= 0.5  # no step on any of the late samples
    assert backend.dropped_reads == 4 and card.ao["Dev1/ao0"] == 0.0


@pytest.mark.slow
def test_35_ms_stall_in_real_time(monkeypatch, kuhn_pidnn, tmp_path):
    """The same stall on the real clock (3 s): the PC's own hiccups may add missed samples."""
    from tests.runtime.fake_daqmx import FakeCard, RealClock, install

    card = FakeCard(clock=RealClock(), stalls={150: 0.035}, noise_lsb=1)
    install(monkeypatch, card)
    result = _run(DaqBackend(DaqConfig()), kuhn_pidnn, 300, tmp_path, SafetyLimits(max_consecutive_late=None))
    assert result.ended == "completed"
    rows = result.control_rows()
    assert np.all(result.u_v[:150] != 0.0)  # row i wrote the (i+1)-th non-zero value ...
    assert result.missed[150] >= 3  # ... so the row after write 150 follows the stall
    assert np.diff(result.t_actual_s[rows]).min() >= 0.5 * TS
    assert card.ao["Dev1/ao0"] == 0.0


@pytest.mark.parametrize("fault", ["nan", "exception"])
def test_controller_faults_on_the_card_end_at_zero_volts(fake_rig, kuhn_pidnn, tmp_path, fault):
    class Failing:
        sample_time_s, u_min_v, u_max_v = TS, -10.0, 10.0

        def initial_state(self, r=0.0, y=0.0, u=0.0):
            return (kuhn_pidnn.initial_state(r, y, u), 0)

        def step(self, state, r, y):
            inner, k = state
            if k == 40:
                if fault == "exception":
                    raise FloatingPointError("weights overflowed")
                return math.nan, state
            u, inner = kuhn_pidnn.step(inner, r, y)
            return u, (inner, k + 1)

    card, _ = fake_rig()
    result = _run(DaqBackend(DaqConfig(), clock=card.clock), Failing(), 200, tmp_path)
    assert result.ended == ("controller fault" if fault == "nan" else "exception")
    assert result.n_cycles == 41 if fault == "nan" else result.n_cycles == 40
    assert _ao_writes(card)[-1] == 0.0 and card.ao["Dev1/ao0"] == 0.0 and result.safe_stop_ok
    assert max(_ao_writes(card)) > 0.5  # it had been driving the motor


# Each case runs 56 real stalls (25 s): the default suite runs the first, -m slow the other three.
@pytest.mark.parametrize("latency_ms, offset_ms", [(0.0, 0.0), pytest.param(0.3, 0.7, marks=pytest.mark.slow),
                                                   pytest.param(0.7, 0.3, marks=pytest.mark.slow),
                                                   pytest.param(0.7, 0.7, marks=pytest.mark.slow)])
def test_no_stall_from_5_to_60_ms_loses_the_sample_clock_and_each_counts_its_missed_samples(fake_rig, kuhn_pidnn,
                                                                                          latency_ms, offset_ms):
    """Issue 21: a 29.3 ms stall with the next read 0.3–0.7 ms from an edge left the edge estimate one
    period behind the card ("lost the sample clock"). Re-anchored on the card's sample count, every
    stall from 5 to 60 ms in 1 ms steps ends "completed", with the missed samples the card counts:
    the edges no read returned plus the stale ones dropped."""
    for whole_ms in range(5, 61):  # the offset puts the next read near an edge (29.3 ms at 0.7 ms latency)
        stall_ms = whole_ms - offset_ms
        card, _ = fake_rig(stalls={100: stall_ms / 1000}, read_latency_s=latency_ms / 1000)
        backend = DaqBackend(DaqConfig(), clock=card.clock)
        # A paced run makes a full collection before its first cycle (runtime.loop._PausedCollector);
        # in the test process's heap that is most of each run's cost, 56 times, and on virtual time it
        # changes nothing. Frozen first, the collection walks only what this run made; the run still
        # collects, freezes and unfreezes as it does on the rig.
        gc.freeze()
        result = run(kuhn_pidnn, backend, np.ones(300), LoopSettings(TS, realtime=True),
                     SafetyLimits(max_consecutive_late=None))
        assert result.ended == "completed", (stall_ms, result.reason)
        assert result.missed_samples == card.missed_edges + backend.dropped_reads
        (row,) = np.flatnonzero(result.missed) if result.missed_samples else (None,)
        if row is not None:  # the instants skipped are the ones the log's t jumps over
            assert result.t_s[row] - result.t_s[row - 1] == pytest.approx((1 + result.missed[row]) * TS)


def test_a_driver_without_the_sample_count_falls_back_to_the_estimated_edges(fake_rig, kuhn_pidnn, tmp_path):
    card, _ = fake_rig(stalls={500: 0.035}, count_supported=False)
    backend = DaqBackend(DaqConfig(), clock=card.clock)
    result = _run(backend, kuhn_pidnn, 1000, tmp_path)
    assert result.ended == "completed" and backend._counted is False
    assert result.missed_samples == 3 == _expected_missed(0.035)


def test_a_final_write_the_runs_task_refuses_comes_from_a_fresh_task(fake_rig, kuhn_pidnn, tmp_path):
    """The run's AO task becomes invalid mid-run (-200088): its own 0 V writes fail, a new task's succeeds,
    and the log says which wrote it."""
    card, interp = fake_rig()

    class LosesItsTask(DaqBackend):
        writes = 0

        def write_u(self, u_v):
            self.writes += 1
            if self.writes == 30:
                interp.clear_task(self._ao._handle)  # the task is gone behind the run's back
            super().write_u(u_v)

    backend = LosesItsTask(DaqConfig(), clock=card.clock)
    result = _run(backend, kuhn_pidnn, 100, tmp_path)
    assert result.ended == "exception" and result.safe_stop_ok
    assert "0 V was written from a fresh task" in result.reason and "invalid" in result.reason
    assert card.ao["Dev1/ao0"] == 0.0
    assert read_log(tmp_path / "log.csv")["final_ok"]


def test_a_failed_zero_volt_write_at_set_up_says_the_output_may_still_be_driven(fake_rig):
    """Issue 21: when the card kept refusing writes, the next rig step said only "cannot set up Dev1/ao0"."""
    card, _ = fake_rig(fail_writes_after=0)
    with pytest.raises(InputError) as info:
        DaqBackend(DaqConfig(), clock=card.clock).open()
    text = str(info.value)
    assert text.startswith("cannot set up Dev1/ao0") and "may still be driven" in text and "servotune zero" in text
    card, _ = fake_rig(name="Dev2")  # a device that is not there: no output exists, nothing to warn about
    with pytest.raises(InputError) as info:
        DaqBackend(DaqConfig(), clock=card.clock).open()
    assert "may still be driven" not in str(info.value)
