"""The CE110 on an NI PCIe-6321 through ``nidaqmx`` (imported only when the backend opens).

Pacing (``DaqConfig.pacing``):

- ``"hardware"`` (default): the AI task runs in hardware-timed single-point mode at 1/Ts
  (``timing.cfg_samp_clk_timing(rate, sample_mode=AcquisitionType.HW_TIMED_SINGLE_POINT)``,
  which X Series cards support), and each cycle's ``AnalogSingleChannelReader.read_one_sample``
  blocks until the next sample clock edge: the card's clock, not the PC's, sets the sampling
  instants. The AO task stays *on demand*: ``write_one_sample`` goes out as soon as the step is
  computed, a small fraction of Ts after the edge, which is the output delay the simulator and
  the design assume. A clocked AO would hold every command until the next edge — one whole extra
  sample of dead time in the loop.
- ``"software"``: both tasks on demand, and ``servotune.runtime.loop`` paces the cycles on the PC clock.

Missed sample clocks. After each read the card's own count of samples acquired
(``in_stream.total_samp_per_chan_acquired``) says which sample clock edge the sample belongs to,
so the edges a stall skipped are counted exactly whatever its length (``servotune.runtime.timing.
edge_of_read``), and the clock's origin is re-anchored on that count (the earliest return after an
edge bounds it from above). A driver that refuses the count falls back to estimating the edges
from when each read is called and returns (``classify_read``). Driver reports of lateness (errors
or warnings −209800…−209802) are counted too. A sample older than the loop's tolerance (a read
that returned at once, after a stall) is dropped, and the next edge is awaited: the loop only
steps on fresh samples.

Timeouts. Every read and write passes an explicit timeout (``DaqConfig.timeout_s``, 2·Ts by
default) instead of the driver's 10 s, so no call can hold the loop — or a signal's stop —
for longer.

Watchdog. The X Series watchdog (``nidaqmx.system.WatchdogTask``) sets *digital* lines (DIO/PFI)
to their expiration states when it is not reset in time; it has no expiration state for an
analog output (the card refuses one), so it cannot set the motor's AO channel to 0 V. What it can
do is cut the drive: with ``DaqConfig.watchdog_line`` (``--watchdog-line Dev1/port0/line0``) wired to
the drive's enable input (high = enabled), a DO task holds that line high during the run, the
watchdog's expiration state for it is low, and the loop resets the watchdog on every write; if
the process hangs or dies without closing its tasks, the card drops the enable after
``DaqConfig.watchdog_s`` and the motor coasts to a stop, whatever the AO still holds. The line is
set low again after the final 0 V write. Without a line no watchdog is armed, and
``watchdog_note`` says so; a device that refuses the watchdog is noted, not an error.

Safety at the boundary: the AO task is created first and 0 V is written as soon as it exists;
``close()`` writes 0 V again before stopping and closing the tasks. An X Series card keeps its
last AO value after its task is cleared or its process dies: ``zero_output`` (``servotune
zero``) writes 0 V from a new process.
"""

from __future__ import annotations

import importlib
import math
import warnings
from collections.abc import Callable
from dataclasses import dataclass
from types import ModuleType
from typing import Any

from servotune.kernel.errors import InputError
from servotune.runtime.daq_types import AnalogReader, AnalogWriter, DaqTask, LineWriter, Watchdog
from servotune.runtime.pacing import Clock
from servotune.runtime.timing import REAL_CLOCK, LateCycleError, classify_read, edge_of_read

TERMINAL_CONFIGS = ("RSE", "NRSE", "DIFF", "DEFAULT")
PACINGS = ("hardware", "software")
# nidaqmx versions spell the differential configuration differently.
_TERMINAL_NAMES = {"RSE": ("RSE",), "NRSE": ("NRSE",), "DIFF": ("DIFF", "DIFFERENTIAL"), "DEFAULT": ("DEFAULT",)}
# Errors nidaqmx raises when the package is there but the NI-DAQmx driver is not.
_DRIVER_MISSING = ("DaqNotFoundError", "DaqNotSupportedError", "DaqFunctionNotSupportedError")
# DAQmx: read / write not complete before the next sample clock; wait detected missed clocks.
MISSED_CLOCK_CODES = (-209800, -209801, -209802, 209800, 209801, 209802)
# Reads in a row that may be dropped as stale before the sample clock counts as lost (default).
MAX_STALE_READS = 4
# Share of a fresh read's staleness by which the estimated edge moves later (clock drift).
EDGE_DRIFT_GAIN = 0.05


@dataclass(frozen=True)
class DaqConfig:
    """Channels, ranges and timing of the card.

    Parameters
    ----------
    ai_channel : str
        Physical channel of the tacho (speed socket), e.g. ``Dev1/ai0``.
    ao_channel : str
        Physical channel of the motor drive input, e.g. ``Dev1/ao0``.
    ai_min_v, ai_max_v : float
        Input range [V] (the card picks the smallest gain range that contains it).
    ao_min_v, ao_max_v : float
        Output range [V]; must contain 0 V, the safe output. Part of the run's clamp.
    terminal_config : {"RSE", "NRSE", "DIFF", "DEFAULT"}
        How the tacho is wired to the AI channel.
    pacing : {"hardware", "software"}
        Who paces the loop: the card's AI sample clock, or the PC (see the module doc).
    sample_time_s : float
        Ts [s]: the AI sample clock's period in hardware pacing.
    timeout_s : float or None
        Timeout of every read and write [s]; None for 2·Ts.
    late_fraction : float
        A sample older than late_fraction·Ts is dropped (the loop's ``LoopSettings.late_fraction``).
    watchdog_s : float or None
        Expiration time of the DAQmx watchdog [s]; None or 0 not to arm it.
    watchdog_line : str or None
        The digital line wired to the drive's enable (``Dev1/port0/line0``): high while the run
        goes, low when the watchdog expires and after the run. None: no watchdog (the X Series
        watchdog cannot act on the AO channel).
    max_stale_reads : int
        Reads in a row that may come too late to be used before the run ends ("lost the sample
        clock"); meanwhile the output holds the last command.
    """

    ai_channel: str = "Dev1/ai0"
    ao_channel: str = "Dev1/ao0"
    ai_min_v: float = -10.0
    ai_max_v: float = 10.0
    ao_min_v: float = -10.0
    ao_max_v: float = 10.0
    terminal_config: str = "RSE"
    pacing: str = "hardware"
    sample_time_s: float = 0.01
    timeout_s: float | None = None
    late_fraction: float = 0.25
    watchdog_s: float | None = 0.25
    max_stale_reads: int = MAX_STALE_READS
    watchdog_line: str | None = None

    def __post_init__(self) -> None:
        for name in ("ai_channel", "ao_channel"):
            if not isinstance(getattr(self, name), str) or not getattr(self, name).strip():
                raise ValueError(f"{name} must be a channel name such as Dev1/ai0")
        for name in ("ai_min_v", "ai_max_v", "ao_min_v", "ao_max_v", "sample_time_s", "late_fraction"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"{name} must be finite")
        if not self.ai_min_v < self.ai_max_v:
            raise ValueError("ai_min_v must be < ai_max_v")
        if not self.ao_min_v < 0.0 < self.ao_max_v:
            raise ValueError("the AO range must contain 0 V strictly inside it")
        if self.terminal_config not in TERMINAL_CONFIGS:
            raise ValueError(f"terminal_config must be one of {TERMINAL_CONFIGS}")
        if self.pacing not in PACINGS:
            raise ValueError(f"pacing must be one of {PACINGS}")
        if not self.sample_time_s > 0.0:
            raise ValueError("sample_time_s must be > 0")
        if self.timeout_s is not None and not (math.isfinite(self.timeout_s) and self.timeout_s > 0.0):
            raise ValueError("timeout_s must be > 0 or None")
        if self.watchdog_s is not None and not (math.isfinite(self.watchdog_s) and self.watchdog_s >= 0.0):
            raise ValueError("watchdog_s must be >= 0 or None")
        if not (isinstance(self.max_stale_reads, int) and self.max_stale_reads >= 1):
            raise ValueError("max_stale_reads must be an integer >= 1")
        if self.watchdog_line is not None:
            parts = str(self.watchdog_line).split("/")
            if len(parts) != 3 or not parts[1].startswith("port") or not parts[2].startswith("line"):
                raise ValueError(f"watchdog_line must name one digital line such as Dev1/port0/line0, got "
                                 f"{self.watchdog_line!r}")

    @property
    def device(self) -> str:
        """The device part of the AO channel (``Dev1`` of ``Dev1/ao0``)."""
        return self.ao_channel.split("/")[0].strip()

    @property
    def io_timeout_s(self) -> float:
        return 2.0 * self.sample_time_s if self.timeout_s is None else self.timeout_s


def import_nidaqmx():
    """The ``nidaqmx`` package, or an ``InputError`` that says how to get it."""
    try:
        return importlib.import_module("nidaqmx")
    except ImportError:
        raise InputError("the daq backend needs the nidaqmx package (pip install 'servotune[daq]') "
                         "and NI-DAQmx from ni.com; use --backend sim without a card") from None


def _daq_error_types(nidaqmx: ModuleType) -> tuple:
    errors = getattr(nidaqmx, "errors", None)
    found = [getattr(errors, "DaqError", None), getattr(nidaqmx, "DaqError", None)]
    return tuple({t for t in found if isinstance(t, type)})


def _error_code(exc: object) -> int | None:
    code: Any = getattr(exc, "error_code", None)  # an int or an enum with .value, by nidaqmx version
    try:
        return int(getattr(code, "value", code))
    except (TypeError, ValueError):
        return None


def _missed_clocks(exc: object) -> bool:
    """Whether a driver error or warning reports missed sample clocks."""
    code = _error_code(exc)
    return code is not None and code in MISSED_CLOCK_CODES


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def _setup_error(exc: BaseException, what: str, daq_errors: tuple) -> BaseException:
    """The ``InputError`` a set-up failure becomes (or the exception itself)."""
    if type(exc).__name__ in _DRIVER_MISSING or isinstance(exc, OSError):
        return InputError(f"NI-DAQmx driver not usable ({type(exc).__name__}: {exc}); install NI-DAQmx "
                          "from ni.com, or use --backend sim")
    if daq_errors and isinstance(exc, daq_errors):
        return InputError(f"cannot set up {what}: {_first_line(exc)}")
    return exc


class DaqBackend:
    """The backend interface on the card: ``read_y`` = one AI sample, ``write_u`` = one AO sample.

    In hardware pacing (``hardware_timed``), after each ``read_y`` the attributes
    ``sample_index`` (sample clock edges since the first sample), ``missed`` (edges skipped
    before this one), ``staleness_s`` (age of the sample when the read returned) and
    ``t_read_s`` (clock time of the return) describe the sample; ``driver_late_reports``
    counts the driver's own missed-clock reports.

    Parameters
    ----------
    config : DaqConfig
        Channels, ranges and timing.
    nidaqmx_module : module, optional
        The ``nidaqmx`` package to use; by default imported on ``open``.
    clock : object with ``now()`` and ``sleep(s)``, optional
        The clock read after each read returns (tests pass a virtual one).
    """

    name = "daq"

    def __init__(self, config: DaqConfig = DaqConfig(), nidaqmx_module: ModuleType | None = None,
                 clock: Clock | None = None) -> None:
        self.config = config
        self._module = nidaqmx_module
        self.clock = clock or REAL_CLOCK
        self.hardware_timed = config.pacing == "hardware"
        self.output_range_v = (config.ao_min_v, config.ao_max_v)
        # nidaqmx objects once open (the driver's package has no type information: servotune.runtime.daq_types)
        self._ai: DaqTask | None = None
        self._ao: DaqTask | None = None
        self._wd: Watchdog | None = None
        self._ao_created = False  # whether open() got as far as the AO channel
        self._do: DaqTask | None = None  # the drive-enable line's task (with watchdog_line)
        self._do_writer: LineWriter | None = None
        self._reader: AnalogReader | None = None
        self._writer: AnalogWriter | None = None
        self._daq_errors: tuple = ()
        self.watchdog_note = "watchdog not armed"
        self.sample_index = -1
        self.missed = 0
        self.staleness_s = 0.0
        self.t_read_s = math.nan
        self.driver_late_reports = 0
        self.dropped_reads = 0
        self._edge_s: float | None = None
        # The card's sample count: None until known to work (then the edges come from it), False
        # once the driver refused it (then they are estimated from the call and return times).
        self._counted: bool | None = None
        self._n_first = self._n_last = 0
        self._origin_s = math.nan  # clock time of the count's edge 0 (an upper bound of it)

    # -- set-up ------------------------------------------------------------------------------

    def open(self) -> None:
        nidaqmx = self._module if self._module is not None else import_nidaqmx()
        cfg = self.config
        self._daq_errors = _daq_error_types(nidaqmx)
        zeroed = False  # whether the set-up's own 0 V write went out
        try:
            from nidaqmx.constants import AcquisitionType
            from nidaqmx.stream_readers import AnalogSingleChannelReader
            from nidaqmx.stream_writers import AnalogSingleChannelWriter

            self._ao_created = False
            self._ao = nidaqmx.Task()
            self._ao.ao_channels.add_ao_voltage_chan(cfg.ao_channel, min_val=cfg.ao_min_v, max_val=cfg.ao_max_v)
            self._ao_created = True  # the channel exists: from here on the output is the card's to hold
            self._ao.start()
            self._writer = AnalogSingleChannelWriter(self._ao.out_stream, auto_start=False)
            self._writer.write_one_sample(0.0, timeout=cfg.io_timeout_s)
            zeroed = True
            self._ai = nidaqmx.Task()
            self._ai.ai_channels.add_ai_voltage_chan(cfg.ai_channel, terminal_config=self._terminal(nidaqmx),
                                                     min_val=cfg.ai_min_v, max_val=cfg.ai_max_v)
            if self.hardware_timed:
                self._ai.timing.cfg_samp_clk_timing(1.0 / cfg.sample_time_s,
                                                    sample_mode=AcquisitionType.HW_TIMED_SINGLE_POINT)
            self._reader = AnalogSingleChannelReader(self._ai.in_stream)
            self._arm_watchdog(nidaqmx)
            self._ai.start()
            if self._do_writer is not None:
                self._do_writer.write_one_sample_one_line(True, timeout=cfg.io_timeout_s)  # enable the drive
        except BaseException as exc:
            try:
                self._close_tasks()
            except RuntimeError:
                pass  # the set-up error below is the one worth reporting
            err = _setup_error(exc, f"{cfg.ao_channel} / {cfg.ai_channel}", self._daq_errors)
            if isinstance(err, InputError) and self._ao_created and not zeroed:
                # The output exists but 0 V could not be written: it may still hold an earlier value.
                err = InputError(f"{err}; the 0 V write at set-up failed, so the output may still be driven by an "
                                 "earlier run: switch the CE110 drive off and run 'servotune zero --backend daq'")
            if err is exc:
                raise
            raise err from None
        self.sample_index, self._edge_s = -1, None
        self._counted = None

    def _terminal(self, nidaqmx: ModuleType) -> object:
        enum = nidaqmx.constants.TerminalConfiguration
        for name in _TERMINAL_NAMES[self.config.terminal_config]:
            if hasattr(enum, name):
                return getattr(enum, name)
        raise InputError(f"this nidaqmx has no terminal configuration {self.config.terminal_config}")

    def _arm_watchdog(self, nidaqmx: ModuleType) -> None:
        cfg = self.config
        if cfg.watchdog_line is not None:
            from nidaqmx.stream_writers import DigitalSingleChannelWriter

            # The enable line first, low (drive off) until the run starts; driven with or without
            # the watchdog, so that a drive wired to it runs either way.
            self._do = nidaqmx.Task()
            self._do.do_channels.add_do_chan(cfg.watchdog_line)
            self._do_writer = DigitalSingleChannelWriter(self._do.out_stream, auto_start=True)
            self._do_writer.write_one_sample_one_line(False, timeout=cfg.io_timeout_s)
        if not cfg.watchdog_s:
            self.watchdog_note = "watchdog off"
            return
        if cfg.watchdog_line is None:
            self.watchdog_note = (f"watchdog not armed: the X Series watchdog acts on digital lines only, not on "
                                  f"{cfg.ao_channel}; wire the drive's enable to a DO line and give --watchdog-line")
            return
        from nidaqmx.constants import Level
        from nidaqmx.system import WatchdogTask
        from nidaqmx.types import DOExpirationState

        try:
            wd = WatchdogTask(cfg.device, timeout=cfg.watchdog_s)
        except self._daq_errors as exc:
            self.watchdog_note = f"watchdog not available on {cfg.device}: {_first_line(exc)}"
            return
        try:
            wd.cfg_watchdog_do_expir_states([DOExpirationState(physical_channel=cfg.watchdog_line,
                                                               expiration_state=Level.LOW)])
            wd.start()
        except self._daq_errors as exc:
            self.watchdog_note = f"watchdog not available on {cfg.device}: {_first_line(exc)}"
            try:
                wd.close()
            except self._daq_errors:
                pass
            return
        self._wd = wd
        self.watchdog_note = (f"watchdog armed: {cfg.watchdog_line} (the drive's enable) goes low after "
                              f"{cfg.watchdog_s:g} s without a cycle")

    # -- the cycle ---------------------------------------------------------------------------

    def _read_once(self) -> tuple[float, bool]:
        """One read; (value or nan, whether the driver reported missed clocks)."""
        timeout = self.config.io_timeout_s
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            try:
                value = self._reader.read_one_sample(timeout=timeout)  # type: ignore[union-attr]  # open() set it
            except self._daq_errors as exc:
                if _missed_clocks(exc):
                    return math.nan, True
                raise
        reported = any(_missed_clocks(w.message) for w in caught)
        for w in caught:
            if not _missed_clocks(w.message):
                warnings.warn_explicit(w.message, w.category, w.filename, w.lineno)
        return float(value), reported

    def _acquired(self) -> int | None:
        """The card's count of samples acquired since the task started, or None if it refuses it."""
        if self._counted is False:
            return None
        try:
            count = int(self._ai.in_stream.total_samp_per_chan_acquired)  # type: ignore[union-attr]  # as above
        except self._daq_errors:
            self._counted = False
            return None
        self._counted = True
        return count

    def read_y(self) -> float:
        value = self._read_y()
        if self.missed and self._wd is not None and self._watchdog_expired():
            # A stall long enough for the watchdog: the drive's enable is low (and stays low until
            # cleared), so the plant no longer follows the commands; end the run with 0 V.
            raise RuntimeError(f"the watchdog expired during a stall of {self.missed} samples: "
                               f"{self.config.watchdog_line} (the drive's enable) is low; run 'servotune zero'")
        return value

    def _watchdog_expired(self) -> bool:
        try:
            return bool(self._wd.expired)  # type: ignore[union-attr]  # read_y calls it with a watchdog
        except self._daq_errors:
            return False

    def _read_y(self) -> float:
        if not self.hardware_timed:
            return self._read_once()[0]
        if self._counted is False:
            return self._read_y_estimated()
        cfg = self.config
        ts, tol = cfg.sample_time_s, cfg.late_fraction * cfg.sample_time_s
        now = self.clock.now
        for _ in range(cfg.max_stale_reads):
            value, reported = self._read_once()
            t = now()
            if reported:
                self.driver_late_reports += 1
            count = self._acquired()
            if count is None:
                return self._read_y_estimated()
            if self._edge_s is None:  # the first sample: the clock's origin
                if math.isnan(value):
                    continue
                self._edge_s, self.sample_index = t, 0
                self._n_first = self._n_last = count
                self._origin_s = t - count * ts
                self.missed, self.staleness_s, self.t_read_s = 0, 0.0, t
                return value
            n, self._origin_s, staleness = edge_of_read(count, t, self._origin_s, self._n_last, ts)
            # Two steps closer than half a period would be a burst, whatever the count says.
            spaced = t - self.t_read_s >= 0.5 * ts
            if staleness <= tol and spaced and not math.isnan(value):
                # A small share of a fresh read's staleness lets the origin follow a card clock
                # slower than the PC's (the earliest returns keep it from running ahead).
                self._origin_s += EDGE_DRIFT_GAIN * staleness
                self.missed = n - self._n_last - 1
                self.sample_index = n - self._n_first
                self._n_last, self._edge_s = n, t - staleness
                self.staleness_s, self.t_read_s = staleness, t
                return value
            # Stale (or no value): its edge is missed; the next read waits for a fresh edge.
            self.dropped_reads += 1
        raise LateCycleError(f"lost the sample clock: {cfg.max_stale_reads} reads in a row came too late to be used")

    def _read_y_estimated(self) -> float:
        """``read_y`` on a driver without the sample count: the edges estimated from call and return times."""
        cfg = self.config
        ts, tol = cfg.sample_time_s, cfg.late_fraction * cfg.sample_time_s
        now = self.clock.now
        skipped = 0
        for _ in range(cfg.max_stale_reads):
            t_call = now()
            value, reported = self._read_once()
            t = now()
            if reported:
                self.driver_late_reports += 1
            if self._edge_s is None:  # the first sample: the clock's origin
                if math.isnan(value):
                    continue
                self._edge_s, self.sample_index = t, 0
                self.missed, self.staleness_s, self.t_read_s = 0, 0.0, t
                return value
            timing = classify_read(t_call - self._edge_s, t - self._edge_s, ts, tol)
            predicted = self._edge_s + timing.edges * ts
            # A read never returns before its edge, so its return bounds the edge from above: the
            # estimate follows the earliest returns (it starts at the first read's return, which
            # may have been late) and is never ahead of the card. A small share of a fresh read's
            # staleness lets it follow a card clock slower than the PC's.
            bound = t
            # Two steps closer than half a period would be a burst, whatever the estimate says.
            spaced = t - self.t_read_s >= 0.5 * ts
            if timing.fresh and spaced and not math.isnan(value):
                self._edge_s = min(bound, predicted + EDGE_DRIFT_GAIN * timing.staleness_s)
                self.sample_index += skipped + timing.edges
                self.missed = skipped + timing.edges - 1
                self.staleness_s, self.t_read_s = timing.staleness_s, t
                return value
            # Stale (or no value): its edges are missed; the next read waits for a fresh edge.
            self._edge_s = min(bound, predicted)
            skipped += timing.edges
            self.dropped_reads += 1
        raise LateCycleError(f"lost the sample clock: {cfg.max_stale_reads} reads in a row came too late to be used")

    def write_u(self, u_v: float) -> None:
        self._writer.write_one_sample(float(u_v), timeout=self.config.io_timeout_s)  # type: ignore[union-attr]
        if self._wd is not None:
            self._wd.reset_timer()

    # -- shutdown ----------------------------------------------------------------------------

    def emergency_zero(self) -> None:
        """0 V from a fresh task (``zero_output``), for a third stop signal while the loop hangs in a call."""
        zero_output(self.config, self._module)

    def close(self) -> None:
        self._close_tasks()

    def _close_tasks(self) -> None:
        # 0 V first, then stop and close; each step is attempted even if an earlier one failed.
        # The watchdog goes after the AO task: until then it still guards the output.
        problems = []
        ao, ai, wd, writer = self._ao, self._ai, self._wd, self._writer
        do, do_writer = self._do, self._do_writer
        self._ao = self._ai = self._wd = self._writer = self._reader = self._do = self._do_writer = None
        timeout = self.config.io_timeout_s
        actions: list[Callable[[], object]] = []
        if ao is not None:
            zero = (lambda: writer.write_one_sample(0.0, timeout=timeout)) if writer is not None else (lambda: None)
            actions += [zero, ao.stop, ao.close]
        if do is not None:  # the drive disabled after the 0 V write
            low = (lambda: do_writer.write_one_sample_one_line(False, timeout=timeout)) if do_writer else (lambda: None)
            actions += [low, do.stop, do.close]
        if wd is not None:
            actions += [wd.stop, wd.close]
        if ai is not None:
            actions += [ai.stop, ai.close]
        for action in actions:
            try:
                action()
            except Exception as exc:  # noqa: BLE001 - keep going; reported below
                problems.append(f"{type(exc).__name__}: {_first_line(exc)}")
        if problems:
            raise RuntimeError("closing the DAQ tasks: " + "; ".join(problems))


def zero_output(config: DaqConfig = DaqConfig(), nidaqmx_module: ModuleType | None = None) -> str:
    """Write 0 V to ``config.ao_channel`` from a new task, then close it; what was done, as text.

    The first thing to run after a crash: an X Series card holds its last AO value after the
    process that wrote it has died (its watchdog cannot change it). An expired watchdog, which
    holds its digital lines at their expiration states, is cleared first, and the text says
    whether one had expired; with ``config.watchdog_line`` that line (the drive's enable) is then
    set low, so the drive stays off until the next run enables it. Raises ``InputError`` if the
    card cannot be reached.
    """
    nidaqmx = nidaqmx_module if nidaqmx_module is not None else import_nidaqmx()
    daq_errors = _daq_error_types(nidaqmx)
    done = []
    try:
        from nidaqmx.system import WatchdogTask

        wd = WatchdogTask(config.device, timeout=-1)  # a watchdog that never expires: to look and clear
        try:
            try:
                wd.start()
                expired = bool(wd.expired)
            except daq_errors:
                expired = None
            if expired is False:
                done.append("no watchdog had expired")
            else:
                wd.clear_expiration()
                done.append("an expired watchdog was cleared" if expired else
                            "asked the card to clear a watchdog expiration (whether one had expired, the driver "
                            "did not say)")
        finally:
            wd.close()
    except daq_errors:
        done.append(f"no watchdog on {config.device}")
    except BaseException as exc:
        err = _setup_error(exc, config.ao_channel, daq_errors)
        if err is exc:
            raise
        raise err from None
    task = None
    try:
        from nidaqmx.stream_writers import AnalogSingleChannelWriter

        task = nidaqmx.Task()
        task.ao_channels.add_ao_voltage_chan(config.ao_channel, min_val=config.ao_min_v, max_val=config.ao_max_v)
        AnalogSingleChannelWriter(task.out_stream, auto_start=True).write_one_sample(0.0, timeout=config.io_timeout_s)
        done.append(f"0 V written to {config.ao_channel}")
        if config.watchdog_line is not None:
            from nidaqmx.stream_writers import DigitalSingleChannelWriter

            line = nidaqmx.Task()
            try:
                line.do_channels.add_do_chan(config.watchdog_line)
                DigitalSingleChannelWriter(line.out_stream, auto_start=True).write_one_sample_one_line(
                    False, timeout=config.io_timeout_s)
            finally:
                line.close()
            done.append(f"{config.watchdog_line} (the drive's enable) set low")
    except BaseException as exc:
        err = _setup_error(exc, config.ao_channel, daq_errors)
        if isinstance(err, InputError):
            err = InputError(f"{err}; the output may still be driven: switch the CE110 drive off")
        if err is exc:
            raise
        raise err from None
    finally:
        if task is not None:
            try:
                task.close()
            except daq_errors:
                pass
    return "; ".join(done)
