"""The fixed-rate control loop: sample instants, missed-sample accounting, safe stop, live log.

The loop is built around a pacer (``servotune.runtime.pacing``; ``RunResult.pacing``), chosen from
``LoopSettings.realtime`` and the backend: ``"none"`` (as fast as it can: simulation),
``"software"`` (deadlines t0 + k·Ts on the PC's clock) or ``"hardware"`` (the card's sample
clock, ``backend.hardware_timed``). The pacer hands the loop a typed ``Sample``: the reading and the
instant it belongs to. ``run_loop`` is its named steps: the limits of the run, the pacer, the
cycles (``_Cycles``: command → write → account, each returning an ``Ending`` or None), the shut-down
(``Shutdown``: the final 0 V write, then the backend closed) and the log's trailer.

Either way a cycle belongs to a sample instant, and a step is only run on a fresh sample
(``servotune.runtime.timing``): after a stall the instants that went by are skipped, counted in the log's
``missed`` column and flagged late, and the loop re-anchors on the next instant it can meet —
never a burst of overdue steps. ``SafetyLimits.max_consecutive_late`` late cycles in a row
end the run with 0 V; each skipped instant counts as one (a 1 s freeze at 10 ms is 100 of them).
A paced run collects garbage before its first cycle, freezes what survives (``gc.freeze``) and
runs its cycles with the collector off; it is back on after the run. The controller steps once
per cycle run (its Ts is fixed); the skipped instants are simply not seen by it.

One cycle, in the order ``servotune.kernel.simulate`` uses: read y[k] → sensor checks → ``controller.step
(state, r[k], y)`` → controller checks → clamp / slew limit → write u[k]. The controller's first
state is the bumpless start from the first reading (``servotune.runtime.controllers.bumpless_state``).

The log: every column is also a numpy array allocated before the first sample (the
``RunResult``), and, given a ``LogStream``, each row is appended to the ``.partial`` file as
the cycle ends (``servotune.runtime.log``), so a killed process leaves its data behind.
"""

from __future__ import annotations

import gc
import math
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from servotune.kernel.contract import Controller
from servotune.kernel.model import FopdtModel
from servotune.runtime.backends import Backend
from servotune.runtime.controllers import bumpless_state
from servotune.runtime.log import FLAG_SHUTDOWN, LogStream, trailer_lines
from servotune.runtime.pacing import Clock, Pacer, Sample, make_pacer, run_clock
from servotune.runtime.safety import EmergencyStop, SafetyGuard, SafetyLimits, StopRequest
from servotune.runtime.timing import LateCycleError

if TYPE_CHECKING:  # os is imported where the platform needs it (RealtimePriority)
    import os

# Bits of the log's ``flags`` column.
FLAG_LATE = 1  # the cycle started late, or instants were missed before it
FLAG_LEARNING = 2  # the controller learned from this sample
FLAG_EVENT = 4  # the controller reported an event (e.g. a learning fall-back)
FLAG_FAULT = 8  # the reading (or the controller output) of this sample was a fault; no new command
# FLAG_SHUTDOWN (16, the final 0 V write, last row) is defined with the log format in servotune.runtime.log.

# How a run ended (``RunResult.ended``).
ENDINGS = ("completed", "sensor fault", "sensor not responding", "reading does not follow", "wrong sign",
           "controller fault", "late cycles", "signal", "exception")
PACINGS = ("none", "software", "hardware")
# Bytes per sample of the in-memory record (9 float64 columns) and the most a run may take.
BYTES_PER_SAMPLE = 9 * 8
MAX_RECORD_BYTES = 2 * 1024**3


@dataclass(frozen=True)
class LoopSettings:
    """Timing of the loop.

    Parameters
    ----------
    sample_time_s : float
        Ts [s].
    realtime : bool
        Pace cycles in real time (software pacing, unless the backend is hardware-timed).
    spin_s : float
        How long before each deadline software pacing stops sleeping and spins [s] (at most Ts/4).
    late_fraction : float
        A step may start at most late_fraction·Ts after its sample instant; later ones are
        skipped (missed) and the loop goes on from the next instant.
    """

    sample_time_s: float = 0.01
    realtime: bool = False
    spin_s: float = 0.001
    late_fraction: float = 0.25

    def __post_init__(self) -> None:
        if not (math.isfinite(self.sample_time_s) and self.sample_time_s > 0.0):
            raise ValueError(f"sample_time_s must be > 0, got {self.sample_time_s!r}")
        if not (0.0 <= self.spin_s and 0.0 < self.late_fraction < 0.5):
            raise ValueError("spin_s must be >= 0 and late_fraction in (0, 0.5)")


def record_bytes(n_samples: int) -> int:
    """Memory the in-memory record of ``n_samples`` takes [bytes]."""
    return (int(n_samples) + 1) * BYTES_PER_SAMPLE


@dataclass(frozen=True)
class RunResult:
    """What a run recorded: one row per cycle plus the final 0 V write (last row).

    Columns (numpy arrays of one length): ``t_s`` sample instant k·Ts, ``r_v``, ``y_v``
    [tacho V], ``u_v`` [V] as written, ``t_actual_s`` when the cycle really started (from the
    first cycle), ``lateness_ms`` start minus instant (0 when not paced), ``compute_ms`` read to
    write, ``missed`` instants skipped before the row, ``flags`` (bits ``FLAG_*``).
    ``safe_stop_ok`` is False if the final 0 V write failed: the output may then still be
    driven at ``u_v[-1]``.
    """

    t_s: np.ndarray
    r_v: np.ndarray
    y_v: np.ndarray
    u_v: np.ndarray
    t_actual_s: np.ndarray
    lateness_ms: np.ndarray
    compute_ms: np.ndarray
    missed: np.ndarray
    flags: np.ndarray
    sample_time_s: float
    pacing: str
    ended: str
    reason: str
    late_cycles: int
    events: tuple = ()
    error: str | None = None
    safe_stop_ok: bool = True
    final_state: object = field(default=None, compare=False)  # the controller's state at the end
    log_path: str | os.PathLike[str] | None = None
    # Set when the log could not be completed (a full disk): the run still ended at 0 V, but the
    # user must hear that the file they asked for is not there; the rows are in the partial file.
    log_error: str | None = None

    @property
    def realtime(self) -> bool:
        return self.pacing != "none"

    @property
    def n_cycles(self) -> int:
        """Control cycles run (rows without the final 0 V write)."""
        return int(self.t_s.size - 1)

    @property
    def missed_samples(self) -> int:
        return int(np.sum(self.missed))

    def control_rows(self) -> slice:
        """The rows of the control cycles, without the final 0 V write."""
        return slice(0, self.n_cycles)

    def timing_ms(self) -> dict:
        """p50 / p99 / max of the lateness (paced runs only) and of the compute time [ms]."""
        rows = self.control_rows()
        out = {"compute_ms": _percentiles(self.compute_ms[rows])}
        out["lateness_ms"] = _percentiles(self.lateness_ms[rows]) if self.realtime else None
        return out

    def summary(self) -> dict:
        """The JSON-ready account of the run (without metrics, which need a scenario).

        ``final_write_v`` is 0.0 only if the final 0 V write succeeded; otherwise it is None and
        ``output_may_be_v`` holds the last command the card accepted.
        """
        return {
            "ended": self.ended,
            "reason": self.reason,
            "cycles": self.n_cycles,
            "sample_time_s": self.sample_time_s,
            "realtime": self.realtime,
            "pacing": self.pacing,
            "late_cycles": self.late_cycles,
            "missed_samples": self.missed_samples,
            "timing": self.timing_ms(),
            "events": [{"t_s": t, "message": m} for t, m in self.events],
            "final_write_v": float(self.u_v[-1]) if self.safe_stop_ok else None,
            "safe_stop_ok": self.safe_stop_ok,
            "output_may_be_v": None if self.safe_stop_ok else float(self.u_v[-1]),
        }


def _percentiles(x: np.ndarray) -> dict | None:
    x = x[np.isfinite(x)]
    if x.size == 0:
        return None
    p50, p99 = np.percentile(x, [50.0, 99.0])
    return {"p50": float(p50), "p99": float(p99), "max": float(np.max(x))}


@dataclass(frozen=True)
class Ending:
    """How a run ended: one of ``ENDINGS``, the reason in words, and a traceback for an exception."""

    ended: str
    reason: str
    error: str | None = None

    def __post_init__(self) -> None:
        if self.ended not in ENDINGS:
            raise ValueError(f"ended must be one of {ENDINGS}, got {self.ended!r}")


@dataclass(frozen=True)
class Shutdown:
    """The final 0 V write and what it left: whether it succeeded, the output then, the row's time."""

    safe_stop_ok: bool
    u_final_v: float
    t_end_s: float
    k_final: int
    t_final_s: float  # k_final·Ts: the instant of the 0 V row
    note: str  # appended to the ending's reason (a refused write, a failed close)


class _Record:
    """The run's columns, allocated before the first sample, and the live log that receives each row."""

    def __init__(self, n: int, log: LogStream | None) -> None:
        self.cols = np.full((9, n + 1), np.nan)
        self.cols[7:] = 0.0  # missed, flags
        self.rows = 0
        self.log = log

    def append(self, t, r, y, u, t_actual, late_ms, comp_ms, missed, flags) -> None:
        self.cols[:, self.rows] = (t, r, y, u, t_actual, late_ms, comp_ms, missed, flags)
        self.rows += 1
        if self.log is not None:
            self.log.row(t, r, y, u, t_actual, late_ms, comp_ms, missed, flags)

    def last_t_s(self) -> float:
        return float(self.cols[0, self.rows - 1])

    def columns(self) -> list[np.ndarray]:
        """The nine columns of the rows recorded (``missed`` and ``flags`` as integers)."""
        keep = self.cols[:, :self.rows].copy()
        return [*keep[:7], keep[7].astype(np.int64), keep[8].astype(np.int64)]


class _Cycles:
    """The cycles of one run: pace, read, check, step, write, account, until an ending.

    Small mutable state of one run (like ``SafetyGuard``), not a controller on the step contract.
    """

    def __init__(self, controller: Controller, backend: Backend, ref: np.ndarray, settings: LoopSettings,
                 limits: SafetyLimits,
                 pacer: Pacer, clock: Clock, guard: SafetyGuard, record: _Record, closed_loop: bool,
                 u0_v: float) -> None:
        self.controller, self.backend, self.ref = controller, backend, ref
        self.pacer, self.now, self.guard, self.record = pacer, clock.now, guard, record
        self.ts = settings.sample_time_s
        self.late_tol = settings.late_fraction * self.ts
        self.max_late = limits.max_consecutive_late or 0
        self.closed_loop = closed_loop
        self.n = int(ref.size)
        self.events: list[tuple[float, str]] = []
        self.late_total = self.consecutive = 0
        self.state: object = None  # the controller's (its own type)
        self.k_next = 0
        self.y = self.y_last_ok = math.nan
        self.u_written = float(u0_v)
        self.end_skipped = 0  # instants skipped after the last cycle (a stall at the very end)
        self.r = float(ref[0])

    def run(self, stop: StopRequest | None) -> Ending:
        """Cycles until the reference ends or something ends the run; every exception becomes an ending."""
        try:
            if stop is not None:
                stop.emergency_zero = getattr(self.backend, "emergency_zero", None)  # for a third signal
                stop.armed = True  # inside the try: an escalation always reaches the 0 V write
            while self.k_next < self.n:
                sample = self.pacer.next_sample(self.k_next)
                self.y = sample.y
                if sample.past_end:
                    self.end_skipped, self.k_next = self.n - self.k_next, self.n
                    break
                ending = self.cycle(sample) or self.stop_requested(stop)
                if ending is not None:
                    return self.ended(ending, sample.k)
            return Ending("completed", f"completed {self.n} samples")
        except EmergencyStop as exc:
            return self.ended(Ending("signal", f"stopped by {stop.reason if stop else 'a signal'}, then {exc}"))
        except KeyboardInterrupt:
            return self.ended(Ending("signal", "stopped by SIGINT (KeyboardInterrupt)"))
        except LateCycleError as exc:
            return self.ended(Ending("late cycles", str(exc)))
        except Exception as exc:  # the motor must stop whatever went wrong; the error is reported
            why = f"{type(exc).__name__}: {exc}"
            self.events.append((self.k_next * self.ts, f"exception: {why}"))
            return Ending("exception", why, traceback.format_exc())
        finally:
            if stop is not None:
                stop.armed = False

    def ended(self, ending: Ending, k: int | None = None) -> Ending:
        """``ending``, noted as an event at instant ``k`` (default: the next one)."""
        self.events.append(((self.k_next if k is None else k) * self.ts, ending.reason))
        return ending

    def cycle(self, sample: Sample) -> Ending | None:
        """One cycle on a fresh sample: checks, the controller's step, the write; an ending or None."""
        self.guard.skipped(sample.missed)
        self.r = float(self.ref[sample.k])
        checked = self.command(sample)
        if isinstance(checked, Ending):
            self.record.append(sample.k * self.ts, self.r, sample.y, self.guard.u_prev_v,
                               sample.start_s - self.t0_s(), sample.lateness_s * 1e3, 0.0, sample.missed, FLAG_FAULT)
            return checked
        self.backend.write_u(checked)
        self.u_written = checked
        self.guard.commanded(checked)
        done = self.now()
        return self.account(sample, checked, done)

    def t0_s(self) -> float:
        t0 = self.pacer.t0_s
        return math.nan if t0 is None else t0

    def command(self, sample: Sample) -> float | Ending:
        """The command to write for ``sample``, or the ending a sensor or controller check calls."""
        guard, y = self.guard, sample.y
        fault = guard.sensor_fault(y)
        if fault is not None:
            return Ending("sensor fault", fault)
        self.y_last_ok = y
        response = guard.response_fault(y, self.r if self.closed_loop else None)
        if response is not None:
            return Ending(*response)
        if self.state is None:
            self.state = bumpless_state(self.controller, y, guard.u_prev_v)
        u_cmd, self.state = self.controller.step(self.state, self.r, y)
        u_cmd = float(u_cmd)
        bad = guard.controller_fault(u_cmd)
        if bad is not None:
            return Ending("controller fault", bad)
        u = guard.limit_output(u_cmd)
        bad = guard.chatter_fault(u)
        return u if bad is None else Ending("controller fault", bad)

    def account(self, sample: Sample, u: float, done_s: float) -> Ending | None:
        """Flags, events and lateness of a cycle run; its row; the late-cycles ending, if reached."""
        k, ts = sample.k, self.ts
        flags = 0
        event = getattr(self.state, "event", "")
        if event:
            flags |= FLAG_EVENT
            self.events.append((k * ts, event))
        if getattr(self.state, "learned", False):
            flags |= FLAG_LEARNING
        if sample.missed > 0 or sample.lateness_s > self.late_tol:
            flags |= FLAG_LATE
            self.late_total += 1
            # Every instant a stall or a freeze (SIGSTOP, a swapped-out process) skipped is a
            # cycle that did not run: a 1 s freeze is 100 late instants, not one late cycle.
            self.consecutive += sample.missed + (1 if sample.lateness_s > self.late_tol else 0)
        else:
            self.consecutive = 0
        self.record.append(k * ts, self.r, sample.y, u, sample.start_s - self.t0_s(), sample.lateness_s * 1e3,
                           (done_s - sample.start_s) * 1e3, sample.missed, flags)
        self.k_next = k + 1
        if self.max_late and self.consecutive >= self.max_late:
            return Ending("late cycles", f"{self.consecutive} consecutive late cycles (sample instants missed, or "
                                         f"cycles that started > {self.late_tol * 1e3:.3g} ms after their instant)")
        return None

    def stop_requested(self, stop: StopRequest | None) -> Ending | None:
        if stop is not None and stop.reason:
            return Ending("signal", f"stopped by {stop.reason}")
        return None


def run_loop(controller: Controller, backend: Backend, reference_v: np.ndarray, settings: LoopSettings,
             limits: SafetyLimits = SafetyLimits(), stop: StopRequest | None = None,
             u0_v: float = 0.0, log: LogStream | None = None, clock: Clock | None = None, closed_loop: bool = True,
             model: FopdtModel | None = None, y_offset: float = 0.0) -> RunResult:
    """Run ``controller`` on ``backend`` over the sample instants of ``reference_v``; see the module doc.

    Parameters
    ----------
    controller : step-contract controller
    backend : Backend
        Opened and closed here, after the final 0 V write. A ``hardware_timed`` backend paces
        the loop itself when ``settings.realtime``.
    reference_v : array
        Set-point of every sample instant [the sensor's unit; tacho V on the CE110].
    settings : LoopSettings
    limits : SafetyLimits
        Narrowed here to the controller's range and to the backend's ``output_range_v``.
    stop : StopRequest, optional
        Installed signal handling.
    u0_v : float
        The output applied before the run (for the bumpless start).
    log : servotune.runtime.log.LogStream, optional
        Receives every row as it is recorded, and the trailer.
    clock : object with ``now()`` and ``sleep(s)``, optional
        Default: the backend's ``clock`` if it has one, else ``time.perf_counter``/``time.sleep``.
    closed_loop : bool
        False for an open-loop schedule (see ``SafetyGuard``).
    model : FopdtModel, optional
        The plant the controller was designed for: the reading is checked against what it
        predicts from the commands written (``servotune.runtime.follow``).
    y_offset : float
        The reading at rest under 0 command [the sensor's unit] (a model's identified offset, such
        as a heater's ambient): the follow and wrong-sign checks judge the reading less it.

    Returns
    -------
    RunResult
        A failure to open the backend propagates (nothing has been written yet); every later
        exception ends the run as ``"exception"`` with its traceback in ``error``.
    """
    ref = _checked_reference(reference_v)
    n, ts = int(ref.size), settings.sample_time_s
    limits = _run_limits(limits, controller, backend)
    clock = run_clock(backend, clock)
    # Never spin more than a quarter period: at 1 kHz a 1 ms spin would be a busy loop (and a
    # SCHED_FIFO busy loop gets throttled by the kernel for tens of ms).
    pacer = make_pacer(backend, settings.realtime, clock, ts, settings.late_fraction * ts,
                       min(settings.spin_s, 0.25 * ts), n)
    guard = SafetyGuard(limits, ts, closed_loop=closed_loop, model=model, u0_v=float(u0_v), y_offset_v=y_offset)
    guard.u_prev_v = float(u0_v)
    record = _Record(n, log)
    cycles = _Cycles(controller, backend, ref, settings, limits, pacer, clock, guard, record, closed_loop, u0_v)
    collector = _PausedCollector(pacer.name != "none")
    collector.pause()
    try:
        backend.open()
    except BaseException:
        collector.resume()
        raise
    ending = Ending("completed", f"completed {n} samples")  # what the log says if a SystemExit gets through
    try:
        ending = cycles.run(stop)
    finally:  # whatever ended the cycles, even an exception no ending names: 0 V, then the log
        down = _shut_down(backend, cycles, clock)
        t0 = _origin(pacer, down.t_end_s)
        record.append(down.t_final_s, cycles.r, cycles.y_last_ok if math.isfinite(cycles.y_last_ok) else cycles.y,
                      down.u_final_v, down.t_end_s - t0, 0.0, 0.0, cycles.end_skipped, FLAG_SHUTDOWN)
        collector.resume()
        log_error, reason = _close_log(log, down, ending.ended, ending.reason + down.note, t0)
    t, r, y, u, t_actual, lateness, compute, missed, flags = record.columns()
    return RunResult(t, r, y, u, t_actual, lateness, compute, missed, flags, ts, pacer.name, ending.ended, reason,
                     cycles.late_total, tuple(cycles.events), ending.error, down.safe_stop_ok, cycles.state,
                     None if log is None else log.path, log_error)


def _checked_reference(reference_v: np.ndarray) -> np.ndarray:
    ref = np.asarray(reference_v, dtype=float)
    n = int(ref.size)
    if n < 1:
        raise ValueError("a run needs at least one sample")
    if record_bytes(n) > MAX_RECORD_BYTES:
        raise ValueError(f"{n} samples need {record_bytes(n) / 1e9:.3g} GB of record; the most is "
                         f"{MAX_RECORD_BYTES / 1e9:.3g} GB: shorten the run")
    return ref


def _run_limits(limits: SafetyLimits, controller: Controller, backend: Backend) -> SafetyLimits:
    """The limits narrowed to the controller's range and to the backend's ``output_range_v``."""
    limits = limits.narrowed_to(getattr(controller, "u_min_v", limits.u_min_v),
                                getattr(controller, "u_max_v", limits.u_max_v))
    out_range = getattr(backend, "output_range_v", None)
    return limits if out_range is None else limits.narrowed_to(*out_range)


def _origin(pacer: Pacer, t_end_s: float) -> float:
    """Clock time of instant 0 (the end itself when no sample was ever taken)."""
    return t_end_s if pacer.t0_s is None else pacer.t0_s


class _PausedCollector:
    """Garbage collection off during a paced run's cycles, and what survives out of the collector's sight.

    A full collection in a big process (an autotune after its designs) takes 25-40 ms, several
    samples. It collects before the first cycle, freezes what survives, and resumes after the run.
    """

    def __init__(self, paced: bool) -> None:
        self.paced, self.was_enabled, self.paused = paced, gc.isenabled(), False

    def pause(self) -> None:
        if self.paced:
            gc.collect()
            gc.freeze()
            gc.disable()
            self.paused = True

    def resume(self) -> None:
        if self.paused:
            gc.unfreeze()
            if self.was_enabled:
                gc.enable()
            self.paused = False


def _shut_down(backend: Backend, cycles: _Cycles, clock: Clock) -> Shutdown:
    """The final 0 V write (whatever ended the run), then the backend closed."""
    safe_ok, note = _write_zero(backend)
    u_final = 0.0 if safe_ok else cycles.u_written  # what the card last accepted
    t_end = clock.now()
    cycles.guard.u_prev_v = u_final
    rows, ts = cycles.record.rows, cycles.ts
    k_final = cycles.k_next if rows == 0 else max(cycles.k_next, int(round(cycles.record.last_t_s() / ts)) + 1)
    try:
        backend.close()
    except Exception as exc:  # noqa: BLE001
        note += f"; closing the backend failed: {type(exc).__name__}: {exc}"
    return Shutdown(safe_ok, u_final, t_end, k_final, k_final * ts, note)


def _close_log(log: LogStream | None, down: Shutdown, ended: str, reason: str, t0_s: float) -> tuple[str | None, str]:
    """The log's trailer and rename; (the error to report if the file could not be completed, the reason)."""
    if log is None:
        return None, reason
    try:
        log.close(trailer_lines(down.t_final_s, down.u_final_v, down.t_end_s - t0_s,
                                down.safe_stop_ok, ended, reason))
    except OSError as exc:  # a full disk must not hide how the run ended
        log.abandon()
        return (f"cannot write {log.path}: {exc.strerror or exc}; the rows up to the failure are in {log.partial}",
                reason + f"; the log could not be completed ({exc}); its rows are in {log.partial}")
    return None, reason


def _write_zero(backend: Backend) -> tuple[bool, str]:
    """The final 0 V write, tried twice, then from a fresh task where the backend has one; (succeeded, text to add
    to the reason)."""
    problems: list[str] = []
    attempts: list[Callable[[float], object]] = [backend.write_u, backend.write_u]
    fresh = getattr(backend, "emergency_zero", None)
    if fresh is not None:
        attempts.append(lambda _v: fresh())  # a new task: the run's own may be what is broken
    for i, write in enumerate(attempts):
        try:
            write(0.0)
            return True, ("" if i < 2 else "; the run's output task refused the final 0 V write (" +
                          "; ".join(problems) + "); 0 V was written from a fresh task")
        except EmergencyStop:
            problems.append("interrupted by a signal")
        except Exception as exc:  # noqa: BLE001 - reported, and the backend is still closed
            # The first line only: a driver's message runs over several lines, the reason is one.
            text = str(exc).strip().splitlines()
            problems.append(f"{type(exc).__name__}: {text[0] if text else ''}")
    return False, "; the final 0 V write failed (" + "; ".join(problems) + "): the output may still be driven"


def run(controller: Controller, backend: Backend, reference_v: np.ndarray, settings: LoopSettings,
        limits: SafetyLimits = SafetyLimits(), log_path=None, u0_v: float = 0.0, clock: Clock | None = None,
        closed_loop: bool = True, model: FopdtModel | None = None, y_offset: float = 0.0) -> RunResult:
    """``run_loop`` with the stop signals turned into a clean stop, and the log written as it goes.

    The rows go to ``log_path + ".partial"`` during the run; at the end it is renamed over
    ``log_path`` (an existing file is replaced only by a complete log). The signal handlers
    stay installed until the log is closed.

    Parameters
    ----------
    controller : step-contract controller
    backend : Backend
        Opened and closed by the loop, after the final 0 V write.
    reference_v : array
        Set-point of every sample instant [tacho V].
    settings : LoopSettings
    limits : SafetyLimits
        Narrowed to the controller's range and to the backend's ``output_range_v``.
    log_path : path-like, optional
        The CSV log to write (``servotune.runtime.log``); None writes none.
    u0_v : float
        The output applied before the run (for the bumpless start).
    clock : object with ``now()`` and ``sleep(s)``, optional
        Default: the backend's ``clock`` if it has one, else the wall clock.
    closed_loop : bool
        False for an open-loop schedule (see ``SafetyGuard``).
    model : FopdtModel, optional
        The plant the controller was designed for (``run_loop``'s follow check).
    y_offset : float
        The reading at rest under 0 command (``run_loop``).

    Returns
    -------
    RunResult
        As ``run_loop`` returns it; a stop signal ends the run cleanly (0 V written, the log
        completed) rather than raising.
    """
    from servotune.runtime.log import LogStream

    with StopRequest() as stop:
        log = LogStream(log_path) if log_path is not None else None
        try:
            return run_loop(controller, backend, reference_v, settings, limits, stop, u0_v, log, clock,
                            closed_loop, model, y_offset)
        except BaseException:
            # Only set-up errors get here (the loop itself always closes the log): no row was
            # written, so no partial file is worth keeping.
            if log is not None:
                log.abandon()
                if log.rows == 0:
                    log.partial.unlink(missing_ok=True)
            raise


class RealtimePriority:
    """Run the loop under SCHED_FIFO at ``priority`` (Linux), restoring the old policy after.

    Under load this is what makes the deadlines hold (``bench/runtime.py --fifo`` shows the
    difference on the machine at hand). It needs CAP_SYS_NICE (root, or
    ``setcap``/``ulimit -r``); without it, or on another OS, the run goes on at normal priority
    and ``note`` says why. ``priority`` 0 does nothing.
    """

    def __init__(self, priority: int = 0) -> None:
        if not (isinstance(priority, int) and 0 <= priority <= 99):
            raise ValueError(f"the real-time priority must be an integer in 0..99, got {priority!r}")
        self.priority = priority
        self.note = "normal priority"
        self._saved: tuple[int, os.sched_param] | None = None  # (policy, sched_param) to restore

    def __enter__(self) -> RealtimePriority:
        if self.priority == 0:
            return self
        import os

        if not hasattr(os, "sched_setscheduler"):
            self.note = "normal priority (SCHED_FIFO is not available on this OS)"
            return self
        try:
            saved = (os.sched_getscheduler(0), os.sched_getparam(0))
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(self.priority))
        except OSError as exc:
            self.note = f"normal priority (SCHED_FIFO {self.priority} refused: {exc.strerror or exc})"
            return self
        self._saved = saved
        self.note = f"SCHED_FIFO priority {self.priority}"
        return self

    def __exit__(self, *exc) -> None:
        if self._saved is not None:
            import os

            policy, param = self._saved
            os.sched_setscheduler(0, policy, param)
            self._saved = None
