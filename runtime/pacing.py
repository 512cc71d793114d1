"""Pacing strategies of the loop: who decides when a cycle starts, and which sample instant it is.

The loop (``servotune.runtime.loop``) asks its pacer for the next sample with
:meth:`Pacer.next_sample`; the pacer waits as its strategy says, reads the backend, and hands back a
:class:`Sample` — the reading and the instant it belongs to. Three strategies (``RunResult.pacing``):

- :class:`FreeRunning` (``"none"``): as fast as it can (simulation); lateness is not measured.
- :class:`SoftwareClock` (``"software"``): cycle k starts at the deadline t0 + k·Ts on the PC's (or a
  virtual) clock. It sleeps until about ``spin_s`` before it and spins for the rest; instants whose
  tolerance has run out are skipped (``servotune.runtime.timing.software_instant``), and a backend on
  virtual time is advanced over them (``hold``).
- :class:`SampleClock` (``"hardware"``): the backend's read blocks until the card's next sample clock
  edge (``backend.hardware_timed``; ``servotune.runtime.daq_backend``), and the card's own sample
  count says which instant it is.

A pacer never runs a control step: it only says which instant the next one is for. An instant at or
past the run's end comes back as a sample with ``past_end`` set, and the loop stops there.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol, cast

from servotune.runtime.timing import REAL_CLOCK, software_instant

__all__ = ["Clock", "FreeRunning", "HardwareTimed", "Pacer", "Reader", "Sample", "SampleClock", "SoftwareClock",
           "make_pacer", "run_clock"]


class Clock(Protocol):
    """A time base: ``now()`` [s] and ``sleep(s)`` (``servotune.runtime.timing.RealClock``, or a virtual one)."""

    def now(self) -> float: ...

    def sleep(self, seconds: float) -> None: ...


class Reader(Protocol):
    """What a pacer reads: the backend's ``read_y`` (``servotune.runtime.backends.Backend``)."""

    def read_y(self) -> float: ...


class HardwareTimed(Reader, Protocol):
    """A backend whose ``read_y`` waits for the card's sample clock and then says which edge it was."""

    sample_index: int  # sample clock edges since the first sample
    staleness_s: float  # age of the sample when the read returned [s]
    t_read_s: float  # clock time of the return [s]


@dataclass(frozen=True)
class Sample:
    """One reading of the backend and the sample instant it belongs to.

    Attributes
    ----------
    k : int
        The sample instant (time k·Ts from the first cycle).
    y : float
        The reading [the sensor's unit]; NaN when none was taken (an instant past the end).
    start_s : float
        Clock time the cycle started [s].
    lateness_s : float
        How long after its instant the cycle started [s] (0 when not paced).
    missed : int
        Instants skipped before this one.
    past_end : bool
        The instant is at or past the run's last one: no step is run for it.
    """

    k: int
    y: float
    start_s: float
    lateness_s: float
    missed: int
    past_end: bool = False

    def __post_init__(self) -> None:
        if self.k < 0 or self.missed < 0:
            raise ValueError(f"a sample needs k >= 0 and missed >= 0, got k={self.k}, missed={self.missed}")


class Pacer(Protocol):
    """A pacing strategy: ``name`` (one of ``PACINGS``), the clock time of instant 0, and the next sample."""

    name: str
    t0_s: float | None  # clock time of instant 0; None until the first sample

    def next_sample(self, k_next: int) -> Sample:
        """The sample of the first instant >= ``k_next`` this strategy can still serve."""
        ...


class FreeRunning:
    """No pacing: one instant after the other, as fast as the backend answers."""

    name = "none"

    def __init__(self, backend: Reader, clock: Clock) -> None:
        self.backend, self.clock = backend, clock
        self.t0_s: float | None = None

    def next_sample(self, k_next: int) -> Sample:
        start = self.clock.now()
        if self.t0_s is None:
            self.t0_s = start
        return Sample(k_next, float(self.backend.read_y()), start, 0.0, 0)


class SoftwareClock:
    """Deadlines t0 + k·Ts on ``clock``: sleep, then spin; skip the instants that went by.

    Parameters
    ----------
    backend : Backend
        Read once per sample; its ``hold(n)``, if it has one, lives through skipped instants.
    clock : Clock
    sample_time_s : float
        Ts [s].
    late_tol_s : float
        How late a cycle may start after its instant [s].
    spin_s : float
        How long before a deadline the sleep ends and the spin begins [s].
    n_samples : int
        The run's instants (an instant >= it is past the end).
    """

    name = "software"

    def __init__(self, backend: Reader, clock: Clock, sample_time_s: float, late_tol_s: float, spin_s: float,
                 n_samples: int) -> None:
        self.backend, self.clock = backend, clock
        self.ts, self.late_tol, self.spin, self.n = sample_time_s, late_tol_s, spin_s, n_samples
        self.t0_s: float | None = None

    def next_sample(self, k_next: int) -> Sample:
        now, sleep = self.clock.now, self.clock.sleep
        t_now = now()
        if self.t0_s is None:
            self.t0_s = t_now
        while True:
            inst = software_instant(t_now, self.t0_s, k_next, self.ts, self.late_tol)
            if inst.k >= self.n:
                return Sample(inst.k, math.nan, t_now, 0.0, inst.missed, past_end=True)
            wait = inst.deadline_s - now()
            if wait > self.spin:
                sleep(wait - self.spin)
            while now() < inst.deadline_s:
                pass
            start = now()
            # A sleep that overslept past the tolerance (a busy PC) moves on to the next instant
            # too, rather than stepping on a stale deadline.
            if start - inst.deadline_s <= self.late_tol:
                break
            t_now = start
        hold = getattr(self.backend, "hold", None)
        if inst.missed and hold is not None:
            hold(inst.missed)  # a plant on virtual time lives through the skipped instants too
        return Sample(inst.k, float(self.backend.read_y()), start, start - inst.deadline_s, inst.missed)


class SampleClock:
    """The card's sample clock: the read blocks until the next usable edge; its count names the instant.

    Parameters
    ----------
    backend : Backend
        ``hardware_timed``, with ``sample_index``, ``staleness_s`` and ``t_read_s`` set by each read.
    sample_time_s : float
        Ts [s].
    n_samples : int
        The run's instants.
    """

    name = "hardware"

    def __init__(self, backend: HardwareTimed, sample_time_s: float, n_samples: int) -> None:
        self.backend, self.ts, self.n = backend, sample_time_s, n_samples
        self.t0_s: float | None = None

    def next_sample(self, k_next: int) -> Sample:
        b = self.backend
        y = float(b.read_y())  # blocks until the next usable sample clock edge
        start = float(b.t_read_s)
        if self.t0_s is None:
            self.t0_s = start - b.sample_index * self.ts
        k = int(b.sample_index)
        if k < k_next:  # a backend bug, and the record has one row per instant at most
            raise RuntimeError(f"the backend's sample index went back from {k_next} to {k}")
        return Sample(k, y, start, float(b.staleness_s), k - k_next, past_end=k >= self.n)


def run_clock(backend: object, clock: Clock | None = None) -> Clock:
    """The time base of a run: ``clock``, else the backend's ``clock`` if it has one, else the wall clock.

    Parameters
    ----------
    backend : Backend
        A backend on virtual time brings its own clock.
    clock : Clock, optional
        Given by the caller (tests pass a virtual one).

    Returns
    -------
    Clock
    """
    return clock or getattr(backend, "clock", None) or REAL_CLOCK


def make_pacer(backend: Reader, realtime: bool, clock: Clock, sample_time_s: float, late_tol_s: float,
               spin_s: float, n_samples: int) -> Pacer:
    """The pacing strategy of a run: the card's clock for a hardware-timed backend, else the PC's.

    Parameters
    ----------
    backend : Backend
        A ``hardware_timed`` one paces a real-time run itself.
    realtime : bool
        Pace in real time (False: :class:`FreeRunning`).
    clock : Clock
        The run's time base (:func:`run_clock`).
    sample_time_s : float
        Ts [s].
    late_tol_s : float
        How late a cycle may start after its instant [s].
    spin_s : float
        Software pacing's spin before each deadline [s].
    n_samples : int
        The run's instants.

    Returns
    -------
    Pacer
    """
    if realtime and getattr(backend, "hardware_timed", False):
        return SampleClock(cast(HardwareTimed, backend), sample_time_s, n_samples)
    if realtime:
        return SoftwareClock(backend, clock, sample_time_s, late_tol_s, spin_s, n_samples)
    return FreeRunning(backend, clock)
