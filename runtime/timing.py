"""Timing of the loop: clocks, which sample instant a cycle belongs to, the Windows timer.

Two ways to pace a cycle, one rule for both: *a control step is run only on a fresh sample*.
Each cycle belongs to a sample instant k (time k·Ts from the first cycle); a step starts at most
``late_tol_s`` after its instant. When the loop falls behind (a stall, a page fault, a busy
PC), the instants that have gone by are *skipped* — counted as missed samples and logged — and
the loop goes on from the next instant it can still meet, on the same grid. It never runs the
overdue cycles back to back (a burst of steps a few µs apart, each integrating as if Ts had
passed), so two consecutive steps are always at least Ts − late_tol_s apart.

- **Software pacing** (``software_instant``): the loop sleeps until the instant's deadline
  t0 + k·Ts, then spins.
- **Hardware pacing** (``edge_of_read``): the card's sample clock paces the loop; a read
  blocks until the next clock edge. The card's own sample count says which edge the sample is
  of, and when the read returned how stale it is; a stale one is dropped and the next edge
  awaited. Without the count (``classify_read``), when the read was called and when it returned,
  against the estimated edges, say both.

Pure functions here; the clocks are small objects so that tests can run on virtual time.
"""

from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass


class LateCycleError(RuntimeError):
    """The loop cannot keep up with its sample clock (read after read came too late to be used)."""


class RealClock:
    """``time.perf_counter`` and ``time.sleep``."""

    now = staticmethod(time.perf_counter)
    sleep = staticmethod(time.sleep)


REAL_CLOCK = RealClock()


@dataclass(frozen=True)
class Instant:
    """The sample instant chosen for the next cycle.

    ``k`` its index, ``deadline_s`` its time on the clock, ``missed`` the instants skipped
    before it.
    """

    k: int
    deadline_s: float
    missed: int


def software_instant(now_s: float, t0_s: float, k_next: int, sample_time_s: float,
                     late_tol_s: float) -> Instant:
    """The first instant k >= ``k_next`` that can still start within ``late_tol_s`` of its deadline.

    Parameters
    ----------
    now_s : float
        The clock now [s].
    t0_s : float
        Clock time of instant 0 [s].
    k_next : int
        The instant after the last one run.
    sample_time_s : float
        Ts [s].
    late_tol_s : float
        How late a step may start after its instant [s] (``LoopSettings.late_fraction``·Ts).

    Returns
    -------
    Instant
        Its deadline may be in the future (wait for it) or up to ``late_tol_s`` in the past.
    """
    behind = now_s - (t0_s + k_next * sample_time_s) - late_tol_s
    k = k_next
    if behind > 0.0:
        k += int(math.ceil(behind / sample_time_s))
        # Rounding at the boundary: never pick an instant whose tolerance has run out.
        while now_s > t0_s + k * sample_time_s + late_tol_s:
            k += 1
    return Instant(k, t0_s + k * sample_time_s, k - k_next)


@dataclass(frozen=True)
class ReadTiming:
    """What a hardware-timed read says about the sample it returned.

    ``edges`` sample-clock edges went by since the last accepted sample (>= 1): the sample is the
    one of the latest edge, ``staleness_s`` old when the read returned, ``fresh`` if that is
    within the tolerance.
    """

    edges: int
    staleness_s: float
    fresh: bool


def classify_read(call_s: float, return_s: float, sample_time_s: float, late_tol_s: float) -> ReadTiming:
    """Classify a hardware-timed single-point read from when it was called and when it returned.

    In hardware-timed single-point mode a read returns the latest sample: at once if an edge
    has gone by since the last read, else when the next edge comes. So the edges counted are
    those before the *call* (at least the one the read then waits for), and the sample's age is
    measured at the *return*: a read that returns at once just before an edge is told apart from
    one that waited for it.

    Parameters
    ----------
    call_s, return_s : float
        When the read was called and when it returned, minus the (estimated) clock edge of the
        last accepted sample [s].
    sample_time_s : float
        The sample-clock period Ts [s].
    late_tol_s : float
        Largest staleness of a sample that a control step may use [s].

    Returns
    -------
    ReadTiming
    """
    edges = max(1, int(math.floor(call_s / sample_time_s)))
    staleness = max(0.0, return_s - edges * sample_time_s)
    return ReadTiming(edges, staleness, staleness <= late_tol_s)


def edge_of_read(count: int, return_s: float, origin_s: float, last_edge: int,
                 sample_time_s: float) -> tuple[int, float, float]:
    """Which sample clock edge a hardware-timed read returned, from the card's own sample count.

    Re-anchoring on the count means no stall, however long, can leave the edge estimate behind
    the card: the count says how many edges went by, and the clock only serves to say how old the
    sample is.

    Parameters
    ----------
    count : int
        The card's count of samples acquired, queried just after the read returned (edge n is
        the count's n-th sample).
    return_s : float
        When the read returned (clock time) [s].
    origin_s : float
        Estimated clock time of the count's edge 0 [s]: never earlier than the truth, since a
        read never returns before its edge.
    last_edge : int
        The edge of the last accepted sample.
    sample_time_s : float
        Ts [s].

    Returns
    -------
    edge : int
        The edge of the sample returned (> ``last_edge``). An edge that came between the return
        and the count query (the count then runs one ahead of the sample: its edge would be more
        than half a period after the return) is not counted.
    origin_s : float
        The origin, moved earlier if this return bounds it more tightly.
    staleness_s : float
        How old the sample was when the read returned [s] (>= 0).
    """
    n = int(count)
    if return_s < origin_s + (n - 0.5) * sample_time_s:
        n -= 1
    n = max(n, last_edge + 1)
    origin_s = min(origin_s, return_s - n * sample_time_s)
    return n, origin_s, max(0.0, return_s - (origin_s + n * sample_time_s))


class WindowsTimerResolution:
    """Raise the Windows timer resolution to 1 ms for the run (``timeBeginPeriod``), restore after.

    Windows' default timer tick is 15.6 ms: ``time.sleep`` and the driver's waits would round
    up to it. Elsewhere this does nothing. ``winmm`` may be given (tests pass a stand-in);
    by default it is ``ctypes.windll.winmm``. Not verified on Windows here.
    """

    def __init__(self, period_ms: int = 1, winmm=None, platform: str | None = None) -> None:
        self.period_ms = int(period_ms)
        self._winmm = winmm
        self._platform = sys.platform if platform is None else platform
        self._active = False
        self.note = "timer resolution unchanged (not Windows)"

    def __enter__(self) -> WindowsTimerResolution:
        if self._platform != "win32":
            return self
        try:
            winmm = self._winmm
            if winmm is None:
                import ctypes

                winmm = ctypes.windll.winmm  # type: ignore[attr-defined]
            self._winmm = winmm
            # TIMERR_NOERROR is 0; anything else means the period was refused.
            if winmm.timeBeginPeriod(self.period_ms) == 0:
                self._active = True
                self.note = f"Windows timer resolution {self.period_ms} ms for the run"
            else:
                self.note = f"Windows refused a {self.period_ms} ms timer resolution"
        except (OSError, AttributeError) as exc:
            self.note = f"Windows timer resolution unchanged ({exc})"
        return self

    def __exit__(self, *exc) -> None:
        if self._active:
            self._winmm.timeEndPeriod(self.period_ms)
            self._active = False
