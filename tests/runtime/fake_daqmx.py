"""A fake NI-DAQmx *library interpreter* under the real ``nidaqmx`` package, driving a simulated CE110.

``nidaqmx`` (1.x) sends every driver call through an interpreter object that
``nidaqmx.utils._select_interpreter`` returns (a ``LibraryInterpreter`` wrapping the C library).
``install`` replaces that function, so everything above it — ``Task``, the channel collections,
``timing.cfg_samp_clk_timing``, the stream readers and writers, ``system.WatchdogTask``, the
error classes — is the real package code. Only the lowest layer is ours, and it is held to the
real one: each method must exist on ``LibraryInterpreter`` and every call is bound against the
real method's signature (a call the real library would reject as a Python call fails here
too); methods the fake does not imitate raise, so nothing passes by being ignored.

What the fake card imitates (an X Series card such as the PCIe-6321 with a CE110 on it):

- task handles, which become invalid when cleared (error −200088 on any later use);
- AO channels with a range: a value outside it is error −200561; the DAC keeps its last value
  after the task is stopped or cleared, and after the process is gone (``state_path``);
- AI channels, read on demand or in hardware-timed single-point mode with a sample clock:
  a read blocks until the next edge (on the given clock), returns at once with the latest
  sample if edges went by, and reports missed edges per ``late_policy`` ("silent", "error":
  −209800, "warning": +209802); a read that would wait past its timeout is error −200474;
- a 16-bit ADC over the AI range with ±``noise_lsb`` LSB of uniform noise, plus optional
  Gaussian noise [RPM]; a tacho wire that comes off at ``wire_off_at_s`` (reads 0 V ± noise, or
  a ``floating`` input: an offset, its own noise, a drift and mains hum);
  reversed tacho wiring;
- a watchdog timer task that, once started, sets its *digital* lines to their expiration states
  when not reset in time and holds them there until cleared; as on the X Series, it refuses an
  analog-output expiration state (−200452: its watchdog acts on DIO/PFI lines only), and
  ``watchdog_supported=False`` is a device without one;
- digital output lines (``port0/line0`` … ``port2/line7``), written one sample at a time;
- the AI task's count of samples acquired (the edges its sample clock has made since the start;
  ``count_supported=False``: refused as −200197);
- stalls (the process held up for some seconds inside a given write) and a device that stops
  answering after some writes (−201003), or at writes a test picks (``write_fault``), to test
  what a real rig does to the loop.

The plant is the exact FOPDT of ``servotune.kernel.plant`` on a fine grid (Ts/10), fed with the AO value
in force on each fine step.
"""

from __future__ import annotations

import functools
import inspect
import json
import math
import os
import time
import warnings
from dataclasses import dataclass, field

import nidaqmx
import nidaqmx.utils
import numpy as np
from nidaqmx._library_interpreter import LibraryInterpreter
from nidaqmx.constants import AcquisitionType, TerminalConfiguration, VoltageUnits
from nidaqmx.errors import DaqError, DaqWarning

from servotune.kernel.model import PAPER_MODEL, RPM_PER_VOLT, FopdtModel
from servotune.kernel.plant import discretise, initial_state, step

FINE_STEPS_PER_SAMPLE = 10


class VirtualClock:
    """Virtual time: ``sleep`` advances it; every ``now`` advances it by ``tick_s`` (a cost per call)."""

    def __init__(self, tick_s: float = 1e-6) -> None:
        self.t = 0.0
        self.tick_s = tick_s

    def now(self) -> float:
        self.t += self.tick_s
        return self.t

    def sleep(self, s: float) -> None:
        if s > 0:
            self.t += s


class RealClock:
    now = staticmethod(time.perf_counter)
    sleep = staticmethod(time.sleep)


@dataclass
class Handle:
    """A task handle; ``valid`` False once cleared."""

    number: int
    name: str
    kind: str | None = None  # "ai", "ao", "watchdog"
    channels: list = field(default_factory=list)
    ranges: dict = field(default_factory=dict)
    started: bool = False
    valid: bool = True
    rate_hz: float | None = None  # hardware-timed single point when set
    t_start: float = 0.0
    last_edge: int = 0
    watchdog_timeout_s: float = 0.0
    expiration_states: dict = field(default_factory=dict)
    last_reset: float = 0.0


class FakeCard:
    """The device behind the fake interpreter: a PCIe-6321 wired to a simulated CE110."""

    def __init__(self, model: FopdtModel = PAPER_MODEL, sample_time_s: float = 0.01, clock=None, *,
                 name: str = "Dev1", noise_lsb: int = 0, noise_rpm: float = 0.0, seed: int = 0,
                 wire_off_at_s: float | None = None, reversed_tacho: bool = False, late_policy: str = "silent",
                 stalls: dict | None = None, fail_writes_after: int | None = None, watchdog_supported: bool = True,
                 state_path: str | os.PathLike | None = None, load_v: float = 0.0, clock_dead: bool = False,
                 read_latency_s: float = 0.0, latency_from_s: float = 0.0, write_fault=None,
                 count_supported: bool = True, floating: dict | None = None, hang_in_driver: bool = False) -> None:
        self.model, self.name = model, name
        self.clock = clock or VirtualClock()
        self.noise_lsb, self.noise_v = int(noise_lsb), noise_rpm / RPM_PER_VOLT
        self.rng = np.random.default_rng(seed)
        self.wire_off_at_s, self.reversed_tacho = wire_off_at_s, reversed_tacho
        assert late_policy in ("silent", "error", "warning")
        self.late_policy = late_policy
        self.stalls = dict(stalls or {})  # write number (1-based, non-zero values) -> seconds
        self.fail_writes_after = fail_writes_after
        self.watchdog_supported = watchdog_supported
        self.state_path = state_path
        self.load_v = load_v
        # write_fault(card, value) -> bool: True makes this AO write fail as a lost device (-201003), as
        # ``fail_writes_after`` does, at a point a test chooses (e.g. only a rig step's final 0 V write).
        self.write_fault = write_fault
        # The AI task's count of samples acquired (``in_stream.total_samp_per_chan_acquired``);
        # False: the device refuses the property (-200197), as a driver without it would.
        self.count_supported = count_supported
        self.hang_in_driver = hang_in_driver  # a stall is a hang inside the driver's C code (see write)
        # What a tacho input that came off at wire_off_at_s reads (instead of 0 V): a floating
        # input, {"offset_v", "noise_v" (std), "drift_v_per_s", "hum_v" (amplitude), "hum_hz"}.
        self.floating = dict(floating or {})
        self.hum_phase = float(self.rng.uniform(0.0, 2.0 * math.pi))
        self.clock_dead = clock_dead  # the AI sample clock never ticks (e.g. its timebase is gone)
        # From latency_from_s on, a blocking read returns read_latency_s after its edge (a PC that
        # wakes up late); a latency that never changes cannot be told from the clock's phase.
        self.read_latency_s, self.latency_from_s = read_latency_s, latency_from_s
        self.dt = sample_time_s / FINE_STEPS_PER_SAMPLE
        self.plant = discretise(model, self.dt)
        self.state = initial_state(self.plant, 0.0, model.gain)
        self.t_plant = self.clock.now()
        self.t_origin = self.t_plant
        self.ao: dict[str, float] = {}
        self.do: dict[str, bool] = {}  # digital output lines
        if state_path is not None and os.path.exists(state_path):
            self.ao = dac_after_process_death(state_path)  # the DAC outlives the process that drove it
            self.do = lines_after_process_death(state_path)
        self.edge_values: dict[int, float] = {}
        self.ai_task: Handle | None = None
        self.writes = 0  # non-zero AO writes
        self.missed_edges = 0  # edges no read returned (what the driver would count)
        # Watchdog expired: its lines held at their expiration states until cleared (also when the
        # process that armed it died with it running: it has expired since).
        self.locked = bool(state_path is not None and os.path.exists(state_path) and _armed_at_death(state_path))
        self.journal: list[tuple] = []
        self._save()

    # The plant ----------------------------------------------------------------------------

    def _u(self) -> float:
        return float(sum(self.ao.values())) + self.load_v if self.ao else self.load_v

    def advance(self, t: float) -> None:
        """Step the plant on the fine grid up to time ``t`` with the AO value in force."""
        u = self._u()
        ai = self.ai_task
        while self.t_plant + self.dt <= t + 1e-12:
            self.state = step(self.plant, self.state, u)
            self.t_plant += self.dt
            if ai is not None and ai.rate_hz and ai.started:
                m = int(round((self.t_plant - ai.t_start) / self.dt))
                if m > 0 and m % FINE_STEPS_PER_SAMPLE == 0:
                    self.edge_values[m // FINE_STEPS_PER_SAMPLE] = self.state.y
                    self.edge_values.pop(m // FINE_STEPS_PER_SAMPLE - 8, None)

    def adc(self, y: float, t: float, lo: float, hi: float) -> float:
        """The tacho through the wiring and a 16-bit ADC over [lo, hi]."""
        if self.wire_off_at_s is not None and t - self.t_origin >= self.wire_off_at_s:
            f, since = self.floating, t - self.t_origin - self.wire_off_at_s
            y = (f.get("offset_v", 0.0) + f.get("drift_v_per_s", 0.0) * since
                 + f.get("hum_v", 0.0) * math.sin(2.0 * math.pi * f.get("hum_hz", 50.0) * t + self.hum_phase))
            if f.get("noise_v"):
                y += f["noise_v"] * float(self.rng.standard_normal())
        if self.reversed_tacho:
            y = -y
        if self.noise_v:
            y += self.noise_v * float(self.rng.standard_normal())
        lsb = (hi - lo) / 65536.0
        code = round((y - lo) / lsb) + (int(self.rng.integers(-self.noise_lsb, self.noise_lsb + 1))
                                        if self.noise_lsb else 0)
        return lo + min(max(code, 0), 65535) * lsb

    def check_watchdog(self, handle: Handle | None, now: float) -> None:
        if handle is None or not handle.started or handle.watchdog_timeout_s <= 0 or self.locked:
            return
        if now - handle.last_reset > handle.watchdog_timeout_s:
            self.advance(handle.last_reset + handle.watchdog_timeout_s)
            for line, value in handle.expiration_states.items():
                self.do[line] = bool(value)
            self.locked = True  # the lines stay at their expiration states until cleared
            self.journal.append(("watchdog expired", now))
            self._save()

    def _save(self, watchdog: Handle | None = None) -> None:
        if self.state_path is None:
            return
        data = {"ao": self.ao, "do": self.do, "t": time.time(), "watchdog": None}
        if watchdog is not None and watchdog.started and watchdog.valid:
            data["watchdog"] = {"timeout_s": watchdog.watchdog_timeout_s, "states": watchdog.expiration_states}
        tmp = f"{self.state_path}.tmp"
        with open(tmp, "w") as fh:
            json.dump(data, fh)
        os.replace(tmp, self.state_path)


def dac_after_process_death(state_path) -> dict:
    """What the card's AO channels hold after the process that drove them died: their last value.

    An X Series watchdog has no analog expiration state: it cannot change them.
    """
    with open(state_path) as fh:
        data = json.load(fh)
    return dict(data["ao"])


def _armed_at_death(state_path) -> bool:
    with open(state_path) as fh:
        return bool(json.load(fh).get("watchdog"))


def lines_after_process_death(state_path) -> dict:
    """What the card's digital lines hold after the process died: their last value, unless an armed
    watchdog expires (its timeout passes with nobody resetting it) and sets their expiration states."""
    with open(state_path) as fh:
        data = json.load(fh)
    do = {k: bool(v) for k, v in data.get("do", {}).items()}
    if data.get("watchdog"):
        do.update({k: bool(v) for k, v in data["watchdog"]["states"].items()})
    return do


def _error(code: int, message: str) -> DaqError:
    return DaqError(message, code)


def _checked(name, fn):
    real = getattr(LibraryInterpreter, name)
    signature = inspect.signature(real)

    @functools.wraps(fn)
    def wrapper(self, *args, **kwargs):
        signature.bind(self, *args, **kwargs)  # TypeError exactly where the real call would fail
        self.calls.append((name, args, kwargs))
        return fn(self, *args, **kwargs)

    return wrapper


class FakeInterpreter:
    """The interpreter the real ``nidaqmx`` package talks to (see the module doc)."""

    def __init__(self, card: FakeCard) -> None:
        self.card = card
        self.calls: list = []
        self._handles: list[Handle] = []

    def __getattr__(self, name):
        if hasattr(LibraryInterpreter, name):
            raise NotImplementedError(f"the fake interpreter does not imitate LibraryInterpreter.{name}")
        raise AttributeError(name)

    # Helpers -------------------------------------------------------------------------------

    def _task(self, task, kind=None) -> Handle:
        if not isinstance(task, Handle) or not task.valid or task not in self._handles:
            raise _error(-200088, "Task specified is invalid or does not exist.")
        if kind is not None and task.kind not in (None, kind):
            raise _error(-200089, f"Task does not hold {kind} channels.")
        return task

    def _now(self) -> float:
        return self.card.clock.now()

    def _watchdogs(self):
        return [h for h in self._handles if h.kind == "watchdog" and h.valid]

    def _tick(self) -> None:
        now = self._now()
        for wd in self._watchdogs():
            self.card.check_watchdog(wd, now)

    @staticmethod
    def _number(name, value, positive=False):
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise TypeError(f"{name} must be a finite number, got {value!r}")
        if positive and value <= 0:
            raise _error(-200077, f"{name} {value} is out of range")

    # Tasks ---------------------------------------------------------------------------------

    def create_task(self, session_name):
        if not isinstance(session_name, str):
            raise TypeError("session_name must be a str")
        h = Handle(len(self._handles) + 1, session_name or f"_unnamedTask<{len(self._handles)}>")
        self._handles.append(h)
        return h, True

    def hash_task_handle(self, task_handle):
        return hash(task_handle.number)

    def get_task_attribute_string(self, task, attribute):
        h = self._task(task)
        if attribute == 0x1276:  # DAQmx_Task_Name
            return h.name
        raise NotImplementedError(f"task attribute {attribute:#x}")

    def internal_get_last_created_chan(self):
        h = next(h for h in reversed(self._handles) if h.channels)
        return h.channels[-1]

    def start_task(self, task):
        h = self._task(task)
        now = self._now()
        self.card.advance(now)
        h.started = True
        if h.kind == "ai" and h.rate_hz:
            h.t_start, h.last_edge = now, 0
            self.card.ai_task = h
            self.card.edge_values.clear()
        if h.kind == "watchdog":
            h.last_reset = now
            self.card._save(h)
        self.card.journal.append(("start", h.kind))

    def stop_task(self, task):
        h = self._task(task)
        h.started = False
        if self.card.ai_task is h:
            self.card.ai_task = None
        if h.kind == "watchdog":
            self.card._save(None)
        self.card.journal.append(("stop", h.kind))

    def clear_task(self, task):
        h = self._task(task)
        self.stop_task(h)
        h.valid = False  # the DAC keeps its value: clearing a task does not touch the output
        self.card.journal.append(("clear", h.kind))

    # Channels ------------------------------------------------------------------------------

    def _physical(self, channel: str, kind: str) -> None:
        if not isinstance(channel, str):
            raise TypeError("physical_channel must be a str")
        dev, _, line = channel.partition("/")
        if dev != self.card.name:
            raise _error(-200220, f"Device identifier is invalid.\nDevice Specified: {dev}")
        if kind == "do":  # portP/lineL: the PCIe-6321's P0.0-7, P1.0-7, P2.0-7
            port, _, bit = line.partition("/")
            if not (port in ("port0", "port1", "port2") and bit.startswith("line") and bit[4:].isdigit()
                    and int(bit[4:]) <= 7):
                raise _error(-200170, f"Physical channel specified does not exist on this device.\nChannel: {channel}")
            return
        if (
            not line.startswith(kind)
            or not line[len(kind) :].isdigit()
            or int(line[len(kind) :]) > (15 if kind == "ai" else 1)
        ):
            raise _error(-200170, f"Physical channel specified does not exist on this device.\nChannel: {channel}")

    def create_ai_voltage_chan(self, task, physical_channel, name_to_assign_to_channel, terminal_config, min_val,
                               max_val, units, custom_scale_name):
        h = self._task(task, "ai")
        self._physical(physical_channel, "ai")
        if terminal_config not in {c.value for c in TerminalConfiguration}:
            raise _error(-200077, f"terminal configuration {terminal_config!r} is invalid")
        if units not in {c.value for c in VoltageUnits}:
            raise _error(-200077, f"units {units!r} invalid")
        self._number("min_val", min_val)
        self._number("max_val", max_val)
        if not -10.0 <= min_val < max_val <= 10.0:
            raise _error(-200082, f"Minimum/maximum value is not within the supported range: [{min_val}, {max_val}]")
        h.kind = "ai"
        h.channels.append(physical_channel)
        h.ranges[physical_channel] = (float(min_val), float(max_val), terminal_config)

    def create_ao_voltage_chan(self, task, physical_channel, name_to_assign_to_channel, min_val, max_val, units,
                               custom_scale_name):
        h = self._task(task, "ao")
        self._physical(physical_channel, "ao")
        self._number("min_val", min_val)
        self._number("max_val", max_val)
        if not -10.0 <= min_val < max_val <= 10.0:
            raise _error(-200082, f"Minimum/maximum value is not within the supported range: [{min_val}, {max_val}]")
        h.kind = "ao"
        h.channels.append(physical_channel)
        h.ranges[physical_channel] = (float(min_val), float(max_val))

    def cfg_samp_clk_timing(self, task, rate, source, active_edge, sample_mode, samps_per_chan):
        h = self._task(task)
        self._number("rate", rate, positive=True)
        if sample_mode not in {c.value for c in AcquisitionType}:
            raise _error(-200077, f"sample mode {sample_mode!r} invalid")
        if sample_mode != AcquisitionType.HW_TIMED_SINGLE_POINT.value:
            raise NotImplementedError("the fake card imitates hardware-timed single-point timing only")
        if rate > 250e3:
            raise _error(-200332, f"sample rate {rate} too high")
        h.rate_hz = float(rate)

    # Reads and writes ----------------------------------------------------------------------

    def read_analog_scalar_f64(self, task, timeout):
        h = self._task(task, "ai")
        self._number("timeout", timeout)
        if not h.started:
            h.started = True  # auto-start, as DAQmx does for a read
        self._tick()
        card = self.card
        now = self._now()
        lo, hi, _ = h.ranges[h.channels[0]]
        if not h.rate_hz:
            card.advance(now)
            return card.adc(card.state.y, now, lo, hi)
        period = 1.0 / h.rate_hz
        if card.clock_dead:
            card.clock.sleep(timeout)
            raise _error(-200474, "Wait Until Done did not indicate that the task was done within the specified "
                                  "timeout.")
        latest = int(math.floor((now - h.t_start) / period + 1e-9))
        if latest > h.last_edge:
            missed = latest - h.last_edge - 1
            h.last_edge = latest
            card.advance(now)
            if missed > 0:
                card.missed_edges += missed
                if card.late_policy == "error":
                    raise _error(-209800, "Read did not complete before the arrival of the next sample clock.")
                if card.late_policy == "warning":
                    warnings.warn(DaqWarning("Wait for next sample clock detected missed sample clocks.", 209802),
                                  stacklevel=2)
            edge = latest
        else:
            edge = h.last_edge + 1
            wait = h.t_start + edge * period - now
            if timeout >= 0 and wait > timeout:
                card.clock.sleep(timeout)
                raise _error(-200474, "Wait Until Done did not indicate that the task was done within the specified "
                                      "timeout.")
            late = card.read_latency_s if now - card.t_origin >= card.latency_from_s else 0.0
            card.clock.sleep(wait + late)
            h.last_edge = edge
            card.advance(card.clock.now())
        y = card.edge_values.get(edge, card.state.y)
        return card.adc(y, h.t_start + edge * period, lo, hi)

    def get_read_attribute_uint64(self, task, attribute):
        h = self._task(task, "ai")
        if attribute != 0x192A:  # DAQmx_Read_TotalSampPerChanAcquired
            raise NotImplementedError(f"read attribute {attribute:#x}")
        if not self.card.count_supported:
            raise _error(-200197, "Specified property is not supported by the device or is not applicable to the task.")
        if not (h.started and h.rate_hz):
            return 0
        # The edges the sample clock has made since the task started (each one a conversion).
        return max(0, int(math.floor((self._now() - h.t_start) * h.rate_hz + 1e-9)))

    def write_analog_scalar_f64(self, task, auto_start, timeout, value):
        h = self._task(task, "ao")
        self._number("timeout", timeout)
        if not isinstance(auto_start, bool):
            raise TypeError("auto_start must be a bool")
        self._number("value", value)
        card = self.card
        self._tick()
        if card.fail_writes_after is not None and card.writes >= card.fail_writes_after:
            raise _error(-201003, "Device cannot be accessed.")
        if card.write_fault is not None and card.write_fault(card, float(value)):
            raise _error(-201003, "Device cannot be accessed.")
        channel = h.channels[0]
        lo, hi = h.ranges[channel]
        if not lo <= value <= hi:
            raise _error(-200561, f"Attempted writing analog data that is too large or too small.\nValue: {value}\n"
                                  f"Range: [{lo}, {hi}]")
        if not h.started and not auto_start:
            raise _error(-200462, "Task must be started (or auto start set) before writing.")
        h.started = True
        card.advance(self._now())
        if value != 0.0:
            card.writes += 1
            stall = card.stalls.pop(card.writes, 0.0)
            if stall and card.hang_in_driver:
                # Held up inside the driver's C code: no Python signal handler runs in this thread
                # meanwhile (the signals stay pending for it; a thread that does not block them
                # gets their C-level handling, as with a real hung call).
                import signal

                blocked = {signal.SIGINT, signal.SIGTERM, signal.SIGHUP, signal.SIGQUIT}
                signal.pthread_sigmask(signal.SIG_BLOCK, blocked)
                try:
                    card.clock.sleep(stall)
                finally:
                    signal.pthread_sigmask(signal.SIG_UNBLOCK, blocked)
            elif stall:
                card.clock.sleep(stall)  # the process held up inside the write
        card.ao[channel] = float(value)
        card.journal.append(("write", channel, float(value)))
        card._save(next(iter(self._watchdogs()), None))

    # Watchdog ------------------------------------------------------------------------------

    def create_watchdog_timer_task_ex(self, device_name, session_name, timeout):
        if device_name != self.card.name:
            raise _error(-200220, f"Device identifier is invalid.\nDevice Specified: {device_name}")
        if not self.card.watchdog_supported:
            raise _error(-209876, "Function not supported for this device.")
        self._number("timeout", timeout)
        h, new = self.create_task(session_name)
        h.kind = "watchdog"
        h.watchdog_timeout_s = float(timeout)
        return h, new

    def cfg_watchdog_ao_expir_states(self, task, channel_names, expir_state_array, output_type_array):
        self._task(task, "watchdog")
        # The X Series watchdog acts on DIO and PFI lines; an analog expiration state is refused.
        raise _error(-200452, "Specified property is not supported by the device or is not applicable to the task.\n"
                              "Property: DAQmx_Watchdog_AO_ExpirState")

    def cfg_watchdog_do_expir_states(self, task, channel_names, expir_state_array):
        h = self._task(task, "watchdog")
        channels = [c.strip() for c in channel_names.split(",")]
        if len(channels) != len(expir_state_array):
            raise TypeError("expiration arrays must match the channels")
        for c in channels:
            self._physical(c, "do")
        # Level: HIGH 10192, LOW 10214, TRISTATE 10310, NO_CHANGE 10160 (nidaqmx.constants.Level)
        levels = {10192: True, 10214: False}
        for c, v in zip(channels, expir_state_array):
            if int(v) not in levels:
                raise NotImplementedError(f"the fake imitates HIGH and LOW expiration states only, got {v}")
            h.expiration_states[c] = levels[int(v)]

    def get_watchdog_attribute_bool(self, task, lines, attribute):
        h = self._task(task, "watchdog")
        if attribute != 0x21A8:  # DAQmx_Watchdog_HasExpired
            raise NotImplementedError(f"watchdog attribute {attribute:#x}")
        if not h.started:
            raise _error(-200983, "You can only get the specified property while the task is running.")
        return self.card.locked

    # Digital output ------------------------------------------------------------------------

    def create_do_chan(self, task, lines, name_to_assign_to_lines, line_grouping):
        h = self._task(task, "do")
        self._physical(lines, "do")
        h.kind = "do"
        h.channels.append(lines)

    def write_digital_lines(self, task, num_samps_per_chan, auto_start, timeout, data_layout, write_array):
        h = self._task(task, "do")
        self._number("timeout", timeout)
        self._tick()
        if num_samps_per_chan != 1 or len(write_array) != len(h.channels):
            raise NotImplementedError("the fake writes one sample of one line per channel")
        card = self.card
        for line, value in zip(h.channels, write_array):
            if card.locked and any(line in wd.expiration_states for wd in self._handles if wd.kind == "watchdog"):
                raise _error(-200453, "The watchdog timer expired: the line is locked at its expiration state.")
            card.do[line] = bool(value)
            card.journal.append(("write", line, bool(value)))
        h.started = h.started or bool(auto_start)
        card._save(next(iter(self._watchdogs()), None))
        return 1

    def control_watchdog_task(self, task, action):
        h = self._task(task, "watchdog")
        now = self._now()
        self.card.check_watchdog(h, now)
        if action == 0:  # reset timer
            h.last_reset = now
        elif action == 1:  # clear expiration
            self.card.locked = False
        else:
            raise _error(-200077, f"watchdog action {action!r} invalid")


def install(monkeypatch, card: FakeCard) -> FakeInterpreter:
    """Route every ``nidaqmx`` object created from now on to a fake interpreter of ``card``."""
    interpreter = FakeInterpreter(card)

    def select(grpc_options=None, interpreter=None, _fake=interpreter):
        return interpreter or _fake

    monkeypatch.setattr(nidaqmx.utils, "_select_interpreter", select)
    return interpreter


def install_globally(card: FakeCard) -> FakeInterpreter:
    """``install`` for a child process (no monkeypatch fixture): for the signal and crash tests."""
    interpreter = FakeInterpreter(card)
    nidaqmx.utils._select_interpreter = lambda grpc_options=None, interpreter=None, _fake=interpreter: (
        interpreter or _fake
    )
    return interpreter


# Every public method of the fake is held to the signature of the real LibraryInterpreter method.
for _name, _fn in list(vars(FakeInterpreter).items()):
    if callable(_fn) and not _name.startswith("_"):
        if not hasattr(LibraryInterpreter, _name):
            raise TypeError(f"FakeInterpreter.{_name} is not a LibraryInterpreter method")
        setattr(FakeInterpreter, _name, _checked(_name, _fn))
del _name, _fn
