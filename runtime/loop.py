"""The fixed-rate control loop: sample instants, missed-sample accounting, safe stop, live log.

Pacing (``RunResult.pacing``; chosen from ``LoopSettings.realtime`` and the backend):

- ``"none"``: as fast as it can (simulation); lateness is not measured.
- ``"software"``: cycle k starts at the deadline t0 + k·Ts. The loop sleeps until about
  ``spin_s`` (1 ms, at most Ts/4) before it and spins on the clock for the rest.
- ``"hardware"``: the backend's read blocks until the card's next sample clock edge
  (``backend.hardware_timed``; ``servotune.runtime.daq_backend``), which paces the loop.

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
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from servotune.runtime.controllers import bumpless_state
from servotune.runtime.log import FLAG_SHUTDOWN, trailer_lines
from servotune.runtime.safety import EmergencyStop, SafetyGuard, SafetyLimits, StopRequest
from servotune.runtime.timing import REAL_CLOCK, LateCycleError, software_instant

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
    final_state: Any = field(default=None, compare=False)
    log_path: Any = None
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


def run_loop(controller: Any, backend: Any, reference_v: np.ndarray, settings: LoopSettings,
             limits: SafetyLimits = SafetyLimits(), stop: StopRequest | None = None,
             u0_v: float = 0.0, log: Any = None, clock: Any = None, closed_loop: bool = True,
             model: Any = None) -> RunResult:
    """Run ``controller`` on ``backend`` over the sample instants of ``reference_v``; see the module doc.

    Parameters
    ----------
    controller : step-contract controller
    backend : Backend
        Opened and closed here, after the final 0 V write. A ``hardware_timed`` backend paces
        the loop itself when ``settings.realtime``.
    reference_v : array
        Set-point of every sample instant [tacho V].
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

    Returns
    -------
    RunResult
        A failure to open the backend propagates (nothing has been written yet); every later
        exception ends the run as ``"exception"`` with its traceback in ``error``.
    """
    ref = np.asarray(reference_v, dtype=float)
    n = int(ref.size)
    if n < 1:
        raise ValueError("a run needs at least one sample")
    if record_bytes(n) > MAX_RECORD_BYTES:
        raise ValueError(f"{n} samples need {record_bytes(n) / 1e9:.3g} GB of record; the most is "
                         f"{MAX_RECORD_BYTES / 1e9:.3g} GB: shorten the run")
    ts = settings.sample_time_s
    limits = limits.narrowed_to(getattr(controller, "u_min_v", limits.u_min_v),
                                getattr(controller, "u_max_v", limits.u_max_v))
    out_range = getattr(backend, "output_range_v", None)
    if out_range is not None:
        limits = limits.narrowed_to(*out_range)
    clock = clock or getattr(backend, "clock", None) or REAL_CLOCK
    now, sleep = clock.now, clock.sleep
    hardware = bool(settings.realtime and getattr(backend, "hardware_timed", False))
    pacing = "hardware" if hardware else ("software" if settings.realtime else "none")
    guard = SafetyGuard(limits, ts, closed_loop=closed_loop, model=model, u0_v=float(u0_v))
    guard.u_prev_v = float(u0_v)
    cols = np.full((9, n + 1), np.nan)
    t_col, r_col, y_col, u_col, ta_col, late_col, comp_col, miss_col, flag_col = cols
    flag_col[:] = 0.0
    miss_col[:] = 0.0
    late_tol = settings.late_fraction * ts
    max_late = limits.max_consecutive_late or 0
    # Never spin more than a quarter period: at 1 kHz a 1 ms spin would be a busy loop (and a
    # SCHED_FIFO busy loop gets throttled by the kernel for tens of ms).
    spin = min(settings.spin_s, 0.25 * ts)

    ended, reason, error = "completed", f"completed {n} samples", None
    events: list[tuple[float, str]] = []
    late_total = consecutive = 0
    state = None
    rows = 0
    k_next = 0
    y = math.nan
    y_last_ok = math.nan
    u_written = float(u0_v)
    end_skipped = 0  # instants skipped after the last cycle (a stall at the very end)
    r = float(ref[0])
    t0 = None

    def record(i, t, r_, y_, u_, ta, late_ms, comp_ms, missed, flags):
        t_col[i], r_col[i], y_col[i], u_col[i] = t, r_, y_, u_
        ta_col[i], late_col[i], comp_col[i], miss_col[i], flag_col[i] = ta, late_ms, comp_ms, missed, flags
        if log is not None:
            log.row(t, r_, y_, u_, ta, late_ms, comp_ms, missed, flags)

    def stop_with(i, k, t_start, lateness, missed, y_, ending, why):
        nonlocal ended, reason
        record(i, k * ts, r, y_, guard.u_prev_v, t_start - t0, lateness * 1e3, 0.0, missed, FLAG_FAULT)
        ended, reason = ending, why
        events.append((k * ts, why))

    paced = pacing != "none"
    gc_enabled = gc.isenabled()
    if paced:
        # Collect now, move what survives out of the collector's sight, and collect nothing during
        # the cycles: a full collection in a big process (an autotune after its designs) takes
        # 25-40 ms, several samples. Collection resumes after the run.
        gc.collect()
        gc.freeze()
        gc.disable()
    try:
        backend.open()
    except BaseException:
        if paced:
            gc.unfreeze()
            if gc_enabled:
                gc.enable()
        raise
    try:
        if stop is not None:
            stop.emergency_zero = getattr(backend, "emergency_zero", None)  # for a third signal
            stop.armed = True  # inside the try: an escalation always reaches the 0 V write below
        while k_next < n:
            if hardware:
                y = float(backend.read_y())  # blocks until the next usable sample clock edge
                start = float(backend.t_read_s)
                if t0 is None:
                    t0 = start - backend.sample_index * ts
                k = int(backend.sample_index)
                lateness = float(backend.staleness_s)
                if k < k_next:  # a backend bug, and the record has one row per instant at most
                    raise RuntimeError(f"the backend's sample index went back from {k_next} to {k}")
                if k >= n:
                    end_skipped, k_next = n - k_next, n
                    break
            elif pacing == "software":
                t_now = now()
                if t0 is None:
                    t0 = t_now
                while True:
                    inst = software_instant(t_now, t0, k_next, ts, late_tol)
                    if inst.k >= n:
                        break
                    wait = inst.deadline_s - now()
                    if wait > spin:
                        sleep(wait - spin)
                    while now() < inst.deadline_s:
                        pass
                    start = now()
                    # A sleep that overslept past the tolerance (a busy PC) moves on to the
                    # next instant too, rather than stepping on a stale deadline.
                    if start - inst.deadline_s <= late_tol:
                        break
                    t_now = start
                k = inst.k
                if k >= n:
                    end_skipped, k_next = n - k_next, n
                    break
                lateness = start - inst.deadline_s
                hold = getattr(backend, "hold", None)
                if inst.missed and hold is not None:
                    hold(inst.missed)  # a plant on virtual time lives through the skipped instants too
                y = float(backend.read_y())
            else:
                start = now()
                if t0 is None:
                    t0 = start
                k, lateness = k_next, 0.0
                y = float(backend.read_y())
            missed = k - k_next
            guard.skipped(missed)
            r = float(ref[k])
            flags = 0
            late = missed > 0 or lateness > late_tol
            fault = guard.sensor_fault(y)
            if fault is not None:
                stop_with(rows, k, start, lateness, missed, y, "sensor fault", fault)
                rows += 1
                break
            y_last_ok = y
            response = guard.response_fault(y, r if closed_loop else None)
            if response is not None:
                stop_with(rows, k, start, lateness, missed, y, *response)
                rows += 1
                break
            if state is None:
                state = bumpless_state(controller, y, guard.u_prev_v)
            u_cmd, state = controller.step(state, r, y)
            u_cmd = float(u_cmd)
            bad = guard.controller_fault(u_cmd)
            if bad is not None:
                stop_with(rows, k, start, lateness, missed, y, "controller fault", bad)
                rows += 1
                break
            u = guard.limit_output(u_cmd)
            bad = guard.chatter_fault(u)
            if bad is not None:
                stop_with(rows, k, start, lateness, missed, y, "controller fault", bad)
                rows += 1
                break
            backend.write_u(u)
            u_written = u
            guard.commanded(u)
            done = now()
            event = getattr(state, "event", "")
            if event:
                flags |= FLAG_EVENT
                events.append((k * ts, event))
            if getattr(state, "learned", False):
                flags |= FLAG_LEARNING
            if late:
                flags |= FLAG_LATE
                late_total += 1
                # Every instant a stall or a freeze (SIGSTOP, a swapped-out process) skipped is a
                # cycle that did not run: a 1 s freeze is 100 late instants, not one late cycle.
                consecutive += missed + (1 if lateness > late_tol else 0)
            else:
                consecutive = 0
            record(rows, k * ts, r, y, u, start - t0, lateness * 1e3, (done - start) * 1e3, missed, flags)
            rows += 1
            k_next = k + 1
            if max_late and consecutive >= max_late:
                ended = "late cycles"
                reason = (f"{consecutive} consecutive late cycles (sample instants missed, or cycles that started "
                          f"> {late_tol * 1e3:.3g} ms after their instant)")
                events.append((k * ts, reason))
                break
            if stop is not None and stop.reason:
                ended, reason = "signal", f"stopped by {stop.reason}"
                events.append((k * ts, reason))
                break
    except EmergencyStop as exc:
        ended, reason = "signal", f"stopped by {stop.reason if stop else 'a signal'}, then {exc}"
        events.append((k_next * ts, reason))
    except KeyboardInterrupt:
        ended, reason = "signal", "stopped by SIGINT (KeyboardInterrupt)"
        events.append((k_next * ts, reason))
    except LateCycleError as exc:
        ended, reason = "late cycles", str(exc)
        events.append((k_next * ts, reason))
    except Exception as exc:  # the motor must stop whatever went wrong; the error is reported
        ended, reason = "exception", f"{type(exc).__name__}: {exc}"
        error = traceback.format_exc()
        events.append((k_next * ts, f"exception: {reason}"))
    finally:
        if stop is not None:
            stop.armed = False
        safe_ok, reason_extra = _write_zero(backend)
        reason += reason_extra
        u_final = 0.0 if safe_ok else u_written  # what the card last accepted
        t_end = now()
        t0 = t_end if t0 is None else t0
        guard.u_prev_v = u_final
        k_final = k_next if rows == 0 else max(k_next, int(round(t_col[rows - 1] / ts)) + 1)
        y_final = y_last_ok if math.isfinite(y_last_ok) else y
        try:
            backend.close()
        except Exception as exc:  # noqa: BLE001
            reason += f"; closing the backend failed: {type(exc).__name__}: {exc}"
        record(rows, k_final * ts, r, y_final, u_final, t_end - t0, 0.0, 0.0, end_skipped, FLAG_SHUTDOWN)
        if paced:
            gc.unfreeze()
            if gc_enabled:
                gc.enable()
        log_error = None
        if log is not None:
            try:
                log.close(trailer_lines(k_final * ts, u_final, t_end - t0, safe_ok, ended, reason))
            except OSError as exc:  # a full disk must not hide how the run ended
                log.abandon()
                log_error = (f"cannot write {log.path}: {exc.strerror or exc}; the rows up to the failure are in "
                             f"{log.partial}")
                reason += f"; the log could not be completed ({exc}); its rows are in {log.partial}"

    keep = rows + 1
    return RunResult(t_col[:keep].copy(), r_col[:keep].copy(), y_col[:keep].copy(), u_col[:keep].copy(),
                     ta_col[:keep].copy(), late_col[:keep].copy(), comp_col[:keep].copy(),
                     miss_col[:keep].astype(np.int64), flag_col[:keep].astype(np.int64), ts, pacing, ended,
                     reason, late_total, tuple(events), error, safe_ok, state,
                     None if log is None else log.path, log_error)


def _write_zero(backend: Any) -> tuple[bool, str]:
    """The final 0 V write, tried twice, then from a fresh task where the backend has one; (succeeded, text to add
    to the reason)."""
    problems: list[str] = []
    attempts = [backend.write_u, backend.write_u]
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


def run(controller: Any, backend: Any, reference_v: np.ndarray, settings: LoopSettings,
        limits: SafetyLimits = SafetyLimits(), log_path=None, u0_v: float = 0.0, clock: Any = None,
        closed_loop: bool = True, model: Any = None) -> RunResult:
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
                            closed_loop, model)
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
        self._saved: tuple[int, Any] | None = None  # (policy, sched_param) to restore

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
