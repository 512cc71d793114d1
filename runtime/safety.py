"""Safety around the loop: the clamp, sensor and wiring checks, controller checks, stop requests.

The rules, whatever the controller does:

- the command written is clamped to the intersection of the user's limit, the controller's own
  range and the card's AO range (``effective_clamp``), and, if asked, slew-limited; a set-point
  that this clamp cannot hold at steady state is refused before anything is written
  (``check_setpoints_holdable``);
- a reading that is NaN/inf or outside the sensor range is a *sensor fault*;
- **sensor not responding**: the command has been at the clamp, or away by more than
  ``response_du_v`` from the command at which the reading last moved, for ``response_samples``
  samples in a row while the reading stayed within a noise band of where it was (in a closed
  loop: while the error stayed outside the band and the command pushed towards it). The band's
  half-width is ``noise_band_v``, or, by default, derived from the first ``noise_samples``
  readings (a robust noise estimate from third differences, times ``NOISE_BAND_SIGMAS``, at least
  ``noise_band_floor_v``, at most ``NOISE_BAND_CAP_V``). An unplugged tacho that reads
  0 V ± ADC noise is caught by this, where a bit-identical "stuck" check never fires on a real
  16-bit ADC;
- **wrong sign**: for ``wrong_sign_samples`` samples the command has kept one sign (beyond
  ``response_du_v``) while the speed, already of the other sign, moved further away from zero
  (reversed motor or tacho wiring: the loop would run away);
- a controller output that is NaN, infinite or beyond ``CONTROLLER_OUTPUT_LIMIT_V``, a command
  that only swings from clamp to clamp for ``CHATTER_SAMPLES`` samples (broken gains or
  weights: a relay), or an exception in the controller, is a *controller fault*, never a silent 0 V;
- ``max_consecutive_late`` late cycles in a row end the run;
- SIGINT, SIGTERM, SIGHUP, SIGQUIT (and on Windows SIGBREAK, and closing the console window
  through a console control handler) request a stop, honoured at the end of the current
  cycle; a second signal during the run escalates (``EmergencyStop``: the cycle is abandoned);
  a third ends the process, even while the loop is blocked inside a driver call (where no Python
  signal handler can run): a watcher thread tries 0 V from a fresh task for up to
  ``EMERGENCY_ZERO_S``, says on stderr that the output may still be driven, and exits;
- whatever ended the run, the loop writes 0 V last (no slew limit on that write: stopping the
  motor must not wait) and the log is closed with the truth about that write.
"""

from __future__ import annotations

import math
import os
import signal
import sys
import threading
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from servotune.kernel.model import FopdtModel
from servotune.runtime.follow import FollowCheck, FollowSettings

# A command this far beyond any actuator range is a broken controller, not a strong one.
CONTROLLER_OUTPUT_LIMIT_V = 1e6
# Half-width of the noise band in noise standard deviations, and the widest derived band [V]
# (50 RPM): a wider one would hide a dead sensor behind what is really a moving plant.
NOISE_BAND_SIGMAS = 5.0
NOISE_BAND_CAP_V = 0.25
# Samples in a row at the clamps, with this many switches between them, that mean a broken controller.
CHATTER_SAMPLES = 50
CHATTER_SWITCHES = 4
# Weight of the newest command in the smoothed command level (about a 5-sample average).
COMMAND_SMOOTHING = 0.2
# The longest the third signal waits for a fresh-task 0 V write before it ends the process [s].
EMERGENCY_ZERO_S = 1.0


@dataclass(frozen=True)
class SafetyLimits:
    """What the loop enforces on every sample.

    Parameters
    ----------
    u_min_v, u_max_v : float
        Actuator clamp [V]; narrowed to the controller's range and the card's AO range.
    slew_v_per_s : float or None
        Largest |du/dt| of the command [V/s]; None for no limit.
    y_min_v, y_max_v : float
        Plausible sensor range [the sensor's unit, ``y_unit``; tacho V on the CE110]; a reading
        outside it is a fault. ``-inf``/``inf`` for a sensor of unknown range (only a NaN or an
        infinite reading is then a fault).
    response_samples : int
        Samples in a row of driving command with a still reading that mean "not responding"
        (the CE110 answers a move within its dead time plus a fraction of its time constant).
    response_du_v : float
        How far [V] the command must be from the one at which the reading last moved to count
        as driving (above the command's jitter from sensor noise).
    noise_band_v : float or None
        Half-width [V] of the band in which a reading counts as "not moved"; None to derive it
        from the first ``noise_samples`` readings.
    noise_samples : int
        Readings used to estimate the noise (no not-responding check before them).
    noise_band_floor_v : float
        Smallest derived half-width [V] (a noise-free or quantised reading has zero spread).
    wrong_sign_samples : int
        Samples of one-signed command with the speed running away the other way that mean
        reversed wiring.
    max_consecutive_late : int or None
        Late cycles in a row that end the run; None or 0 to never stop for lateness.
    follow : FollowSettings
        The bound of the model-based follow check (``servotune.runtime.follow``), used when the run
        knows the plant's model.
    noise_band_cap_v : float
        The widest derived noise band [sensor unit] (``NOISE_BAND_CAP_V`` on the CE110's tacho).
    y_unit : str
        The sensor's unit, for messages (``V`` on the CE110: tacho volts).
    u_unit : str
        The actuator's unit, for messages.
    """

    u_min_v: float = -10.0
    u_max_v: float = 10.0
    slew_v_per_s: float | None = None
    y_min_v: float = -10.0
    y_max_v: float = 10.0
    response_samples: int = 25
    response_du_v: float = 0.5
    noise_band_v: float | None = None
    noise_samples: int = 25
    noise_band_floor_v: float = 0.005
    wrong_sign_samples: int = 30
    max_consecutive_late: int | None = 5
    follow: FollowSettings = FollowSettings()
    noise_band_cap_v: float = NOISE_BAND_CAP_V
    y_unit: str = "V"
    u_unit: str = "V"

    def __post_init__(self) -> None:
        for name in ("u_min_v", "u_max_v", "response_du_v", "noise_band_floor_v", "noise_band_cap_v"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value)):
                raise ValueError(f"{name} must be a finite number, got {value!r}")
        for name in ("y_min_v", "y_max_v"):  # a sensor of unknown range: -inf / inf
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and not math.isnan(value)):
                raise ValueError(f"{name} must be a number, got {value!r}")
        if not self.u_min_v < self.u_max_v:
            raise ValueError(f"u_min_v ({self.u_min_v}) must be < u_max_v ({self.u_max_v})")
        if not self.u_min_v <= 0.0 <= self.u_max_v:
            raise ValueError("the actuator range must contain 0 V, the safe output")
        if not self.y_min_v < self.y_max_v:
            raise ValueError(f"y_min_v ({self.y_min_v}) must be < y_max_v ({self.y_max_v})")
        if self.slew_v_per_s is not None and not (math.isfinite(self.slew_v_per_s) and self.slew_v_per_s > 0.0):
            raise ValueError(f"slew_v_per_s must be > 0 or None, got {self.slew_v_per_s!r}")
        for name in ("response_samples", "noise_samples", "wrong_sign_samples"):
            value = getattr(self, name)
            if not (isinstance(value, int) and value >= 4):
                raise ValueError(f"{name} must be an integer >= 4, got {value!r}")
        if not self.response_du_v > 0.0 or not 0.0 < self.noise_band_floor_v <= self.noise_band_cap_v:
            raise ValueError("response_du_v must be > 0 and 0 < noise_band_floor_v <= noise_band_cap_v")
        if self.noise_band_v is not None and not (math.isfinite(self.noise_band_v) and self.noise_band_v > 0.0):
            raise ValueError(f"noise_band_v must be > 0 or None, got {self.noise_band_v!r}")
        if self.max_consecutive_late is not None and self.max_consecutive_late < 0:
            raise ValueError("max_consecutive_late must be >= 0 or None")

    def narrowed_to(self, u_min_v: float, u_max_v: float) -> SafetyLimits:
        """The same limits with the clamp narrowed to another range (a controller's, the AO's)."""
        lo, hi = max(self.u_min_v, u_min_v), min(self.u_max_v, u_max_v)
        if not lo < hi or not lo <= 0.0 <= hi:
            raise ValueError(f"range [{u_min_v:g}, {u_max_v:g}] V does not overlap the clamp "
                             f"[{self.u_min_v:g}, {self.u_max_v:g}] V around 0 V")
        return replace(self, u_min_v=lo, u_max_v=hi)


def effective_clamp(limits: SafetyLimits, *ranges: tuple[float, float] | None) -> SafetyLimits:
    """``limits`` with the clamp narrowed to every given (min, max) range [V] (None: skipped).

    The clamp of a run is the intersection of ``--u-limit``, the controller's range and the
    card's AO range: a command the card cannot produce would otherwise end the run mid-way with
    a driver error. Raises ``ValueError`` if they leave no range around 0 V.
    """
    for r in ranges:
        if r is not None:
            limits = limits.narrowed_to(float(r[0]), float(r[1]))
    return limits


def check_setpoints_holdable(reference_v: np.ndarray, gain: float, u_min_v: float, u_max_v: float,
                             y_unit: str = "V", u_unit: str = "V") -> None:
    """Refuse a set-point whose steady-state command r/K lies outside the clamp (``ValueError``).

    Parameters
    ----------
    reference_v : array
        Set-points [tacho V].
    gain : float
        Static gain K of the plant model [tacho V / V].
    u_min_v, u_max_v : float
        The run's clamp [V].
    y_unit, u_unit : str
        The sensor's and the actuator's units (``V``, ``V``: the CE110's tacho and drive).
    """
    r = np.asarray(reference_v, dtype=float)
    if r.size == 0 or not (math.isfinite(gain) and gain != 0.0):
        return
    needed = r / gain
    bad = np.flatnonzero((needed > u_max_v) | (needed < u_min_v))
    if bad.size:
        k = int(bad[np.argmax(np.abs(needed[bad]))])
        what = f"{r[k]:g} V ({r[k] * 200.0:g} RPM)" if y_unit == "V" else f"{r[k]:g} {y_unit}"
        raise ValueError(f"set-point {what} needs {needed[k]:.3g} {u_unit} at steady state "
                         f"(K = {gain:g}), outside the clamp [{u_min_v:g}, {u_max_v:g}] {u_unit} (the intersection of "
                         "--u-limit, the controller's range and --ao-range); lower the set-point or widen the clamp")


def robust_noise_std(y_v: np.ndarray) -> float:
    """Standard deviation of white noise on a smooth signal, from the median |third difference|.

    Third differences all but cancel a level, a ramp and the smooth curve of a step response
    (which scales with (Ts/T)^3); the median ignores the few large ones at a kink (where the
    dead time ends). For white noise of std s, the third difference has std s·sqrt(20).
    """
    y = np.asarray(y_v, dtype=float)
    if y.size < 4:
        return 0.0
    d3 = np.diff(y, 3)
    return float(np.median(np.abs(d3)) / (0.6745 * math.sqrt(20.0)))


class SafetyGuard:
    """The per-run checks of ``SafetyLimits`` (small mutable state of one run on one rig).

    Deliberately not a controller on the step contract. Call ``sensor_fault(y)`` with every
    reading, then ``response_fault(y)`` on a usable one (the command in force is ``u_prev_v``),
    then ``limit_output(u)`` for the command to write.

    Parameters
    ----------
    limits : SafetyLimits
    sample_time_s : float
    closed_loop : bool
        Whether a controller closes the loop (a command held at the clamp then means it is
        asking for more than it gets); an open-loop experiment may hold the clamp on purpose.
    model : FopdtModel, optional
        The plant's model, for the follow check.
    u0_v : float
        The command in force before the run.
    y_offset_v : float
        The reading at rest under 0 command (a model's identified offset: a thermal plant's
        ambient); the follow and wrong-sign checks judge the reading less it. 0 on the CE110.
    """

    def __init__(self, limits: SafetyLimits, sample_time_s: float, closed_loop: bool = True,
                 model: FopdtModel | None = None, u0_v: float = 0.0, y_offset_v: float = 0.0) -> None:
        self.limits = limits
        self.y_offset_v = float(y_offset_v)
        # The first line: does the reading move as the model says it must (servotune.runtime.follow)?
        self.follow = None if model is None else FollowCheck(
            model, sample_time_s, max(abs(limits.u_min_v), abs(limits.u_max_v)), limits.follow, u0_v)
        self.closed_loop = closed_loop
        self._max_du = None if limits.slew_v_per_s is None else limits.slew_v_per_s * sample_time_s
        self.u_prev_v = 0.0  # the output is 0 V when the run starts
        self.band_v = limits.noise_band_v
        self._first: list[float] = []
        self._y_a = math.nan  # where the reading last moved to, and the command then
        self._u_a = 0.0
        self._u_f: float | None = None  # smoothed command
        self._driving = 0  # samples in a row of driving command since then
        self._ys: deque = deque(maxlen=limits.wrong_sign_samples + 1)
        self._sign_run = 0  # samples in a row of one-signed command
        self._sign = 0
        self._clamp_run = 0  # samples in a row at a clamp
        self._switches = 0  # clamp-to-clamp switches in them
        self._clamp_side = 0

    def sensor_fault(self, y_v: float) -> str | None:
        """Why ``y_v`` cannot be used at all, or None if it can."""
        lim = self.limits
        if not math.isfinite(y_v):
            return f"sensor fault: reading is {y_v}"
        if not lim.y_min_v <= y_v <= lim.y_max_v:
            unit = lim.y_unit
            return f"sensor fault: reading {y_v:.4g} {unit} outside [{lim.y_min_v:g}, {lim.y_max_v:g}] {unit}"
        return None

    def response_fault(self, y_v: float, r_v: float | None = None) -> tuple[str, str] | None:
        """``(ending, reason)`` if the plant does not answer the command as a plant must, else None.

        ``r_v`` is the set-point of a closed loop (None for an open-loop schedule). In a closed
        loop the command only counts as driving while the error is outside the noise band and
        the command pushes towards it: a controller that settles (its command still moving
        while the speed sits at the set-point) is answered already.
        """
        lim = self.limits
        u = self.u_prev_v
        if self.follow is not None:
            self.follow.observe(y_v - self.y_offset_v)
            if self.follow.tripped:
                return self.follow.reason()
        # The command's level, smoothed: a controller's sample-to-sample jitter (derivative
        # action on a noisy or oscillating reading) is not a move the plant must answer.
        self._u_f = u if self._u_f is None else self._u_f + COMMAND_SMOOTHING * (u - self._u_f)
        if self.band_v is None:
            self._first.append(y_v)
            if len(self._first) < lim.noise_samples:
                return None
            sigma = robust_noise_std(np.array(self._first))
            self.band_v = min(lim.noise_band_cap_v, max(lim.noise_band_floor_v, NOISE_BAND_SIGMAS * sigma))
        if math.isnan(self._y_a) or abs(y_v - self._y_a) > self.band_v:
            self._y_a, self._u_a, self._driving = y_v, self._u_f, 0
        else:
            closed = self.closed_loop and r_v is not None
            push = 0
            if closed and r_v is not None:
                e = r_v - y_v
                push = 0 if abs(e) <= self.band_v else (1 if e > 0 else -1)
            at_clamp = closed and push != 0 and (u <= lim.u_min_v if push < 0 else u >= lim.u_max_v)
            moved = self._u_f - self._u_a
            # With a model, a command that moves while the reading stays put is the follow check's
            # to judge, on the plant's dynamics: a motor still approaching a set-point (friction,
            # a slow tail) reads "still" to a noise band while its controller's command creeps on.
            # What is left to this line is the command held at the clamp.
            pushing = (self.follow is None and abs(moved) > lim.response_du_v
                       and (not closed or moved * push > 0))
            if at_clamp or pushing:
                self._driving += 1
                if self._driving >= lim.response_samples:
                    why = f"at the {u:+g} {lim.u_unit} clamp" if at_clamp else f"moved {moved:+.3g} {lim.u_unit}"
                    return ("sensor not responding",
                            f"sensor not responding: command {why} for {self._driving} samples while the reading "
                            f"stayed within ±{self.band_v:.3g} {lim.y_unit} of {self._y_a:.4g} {lim.y_unit} "
                            "(tacho disconnected or stuck, motor drive off, or a plant that cannot follow the "
                            "set-point)")
            else:
                self._driving = 0
        return self._wrong_sign(y_v - self.y_offset_v, u, self.band_v)

    def _wrong_sign(self, y_v: float, u: float, band: float) -> tuple[str, str] | None:
        lim = self.limits
        self._ys.append(y_v)
        s = 1 if u > lim.response_du_v else (-1 if u < -lim.response_du_v else 0)
        if s == 0 or s != self._sign:
            self._sign, self._sign_run = s, (1 if s else 0)
            return None
        self._sign_run += 1
        w = lim.wrong_sign_samples
        if self._sign_run < w or len(self._ys) <= w:
            return None
        y_old, y_mid = self._ys[0], self._ys[w // 2]
        # Of the other sign and still running away from zero over the whole window: a plant of
        # positive gain cannot do that under a one-signed command lasting many dead times.
        if s * y_v < -band and s * (y_v - y_old) < -2.0 * band and s * (y_v - y_mid) < -band:
            if self.follow is not None and not (self.follow.last is not None and self.follow.last.reversed_inside()):
                # The reading runs the other way, but not as the reversed plant would: a load that
                # drives the motor against a braking command, or a drifting input. The follow check
                # judges those on the dynamics; this line names only what the model calls reversed.
                return None
            return ("wrong sign",
                    f"wrong sign: command {'positive' if s > 0 else 'negative'} for {self._sign_run} samples while "
                    f"the speed ran the other way ({y_old:.4g} V -> {y_v:.4g} V); check the motor and tacho "
                    "wiring polarity")
        return None

    def commanded(self, u_v: float) -> None:
        """The command just written (the follow check's history)."""
        if self.follow is not None:
            self.follow.commanded(u_v)

    def skipped(self, samples: int) -> None:
        """``samples`` instants went by unobserved under the command in force."""
        if self.follow is not None and samples > 0:
            self.follow.skip(samples, self.u_prev_v)

    def controller_fault(self, u_cmd: float) -> str | None:
        """Why a controller output cannot be used (NaN, inf, absurdly large), or None."""
        if not math.isfinite(u_cmd):
            return f"controller fault: output is {u_cmd}"
        if abs(u_cmd) > CONTROLLER_OUTPUT_LIMIT_V:
            return (f"controller fault: output {u_cmd:.3g} V is beyond any actuator range "
                    "(broken gains or weights)")
        return None

    def chatter_fault(self, u_v: float) -> str | None:
        """Why a clamped command that only ever swings from one clamp to the other is a fault.

        A controller whose gains or weights are absurd (1e300) still gives finite, clamped
        commands: a relay, bang-bang between the clamps. A tuned loop may sit at one clamp
        through a large step, and swing once to brake, but it does not stay at the clamps for
        ``CHATTER_SAMPLES`` samples in a row while switching sides ``CHATTER_SWITCHES`` times.
        """
        lim = self.limits
        side = 1 if u_v >= lim.u_max_v else (-1 if u_v <= lim.u_min_v else 0)
        if side == 0:
            self._clamp_run = self._switches = 0
        else:
            self._clamp_run += 1
            self._switches += int(side == -self._clamp_side)
        self._clamp_side = side
        if self._clamp_run >= CHATTER_SAMPLES and self._switches >= CHATTER_SWITCHES:
            return (f"controller fault: for {self._clamp_run} samples the command was only ever at the "
                    f"{lim.u_min_v:g} {lim.u_unit} or {lim.u_max_v:g} {lim.u_unit} clamp, switching {self._switches} "
                    "times "
                    "(a relay, not a controller: broken gains or weights)")
        return None

    def limit_output(self, u_v: float) -> float:
        """Clamp (and slew-limit) a finite command; remembers it as the last output."""
        lim = self.limits
        u = float(u_v)
        if self._max_du is not None:
            lo, hi = self.u_prev_v - self._max_du, self.u_prev_v + self._max_du
            u = lo if u < lo else (hi if u > hi else u)
        u = lim.u_min_v if u < lim.u_min_v else (lim.u_max_v if u > lim.u_max_v else u)
        self.u_prev_v = u
        return u


class EmergencyStop(BaseException):
    """Raised by the signal handler on a second signal: abandon the cycle, write 0 V, close.

    A ``BaseException`` so that no ``except Exception`` in a controller or a driver wrapper
    swallows it.
    """


def stop_signals() -> tuple:
    """The signals that end a run on this OS (SIGBREAK is Windows' Ctrl-Break and console close)."""
    names = ("SIGINT", "SIGTERM", "SIGHUP", "SIGQUIT", "SIGBREAK")
    return tuple(getattr(signal, n) for n in names if hasattr(signal, n))


STOP_SIGNAL_NUMBERS = frozenset(int(s) for s in stop_signals())


def _attempt(write_zero) -> str:
    try:
        write_zero()
    except Exception as exc:  # noqa: BLE001 - the process ends anyway; say what happened
        return f"the fresh-task 0 V write failed ({type(exc).__name__}: {exc})"
    return "0 V was written from a fresh task"


class StopRequest:
    """Signal handling of a run; the loop polls ``reason`` once per cycle.

    The first signal sets ``reason`` (the run stops at the end of the cycle). While ``armed``
    (the loop is running cycles), a second signal raises ``EmergencyStop`` in the main thread.
    The loop disarms before its final 0 V write, so that nothing can interrupt that write or
    the log's closing. Handlers are restored on exit.
    """

    def __init__(self) -> None:
        self.reason: str | None = None
        self.signum: int | None = None
        self.count = 0
        self.armed = False
        self._saved: dict = {}
        self._done = threading.Event()
        self._console_handler: object = None  # the ctypes callback, kept alive while installed

    def _handler(self, signum, frame) -> None:  # noqa: ARG002 - signal handler signature
        self.count += 1
        name = signal.Signals(signum).name
        if self.reason is None:
            self.reason, self.signum = f"signal {name}", signum
            return
        if self.armed:
            self.armed = False
            raise EmergencyStop(f"second signal ({name}) during the run: cycle abandoned")

    def __enter__(self) -> StopRequest:
        # Signal handlers can only be installed from the main thread; elsewhere (a test runner
        # thread) the loop still stops on KeyboardInterrupt, which it catches.
        if threading.current_thread() is threading.main_thread():
            for sig in stop_signals():
                try:
                    self._saved[sig] = signal.signal(sig, self._handler)
                except (OSError, ValueError):
                    pass  # a signal this process may not handle
            if sys.platform == "win32":
                self._install_console_handler()
            else:
                self._start_watcher()
        return self

    # A hung driver call. Python runs a signal's handler in the main thread between bytecodes: while
    # that thread is blocked inside a driver call, no handler runs, however many signals come. The
    # C-level handler still writes each signal's number to the wakeup fd; a watcher thread counts
    # them, and at the third it tries 0 V from a fresh task (``emergency_zero``, where the driver
    # allows a second caller; at most ``EMERGENCY_ZERO_S``), says so on stderr and ends the process.
    emergency_zero: Callable[[], object] | None = None  # set by the loop: the backend's fresh-task 0 V write, or None

    def _start_watcher(self) -> None:
        try:
            read_fd, write_fd = os.pipe()
            os.set_blocking(write_fd, False)
            self._old_wakeup = signal.set_wakeup_fd(write_fd, warn_on_full_buffer=False)
        except (OSError, ValueError):
            return
        self._pipe: tuple[int, int] | None = (read_fd, write_fd)
        self._watcher = threading.Thread(target=self._watch, args=(read_fd,), name="servotune-stop-watch", daemon=True)
        self._watcher.start()

    def _watch(self, read_fd: int) -> None:
        seen = 0
        while True:
            try:
                data = os.read(read_fd, 64)
            except OSError:
                return
            if not data:
                return  # closed by __exit__
            for signum in data:
                if signum not in STOP_SIGNAL_NUMBERS:
                    continue
                seen += 1
                if seen >= 3:
                    self._end_process(signum)

    def _end_process(self, signum: int) -> None:
        zero = self.emergency_zero
        said = "no fresh-task 0 V write was possible"
        if zero is not None:
            done: list = []
            worker = threading.Thread(target=lambda: done.append(_attempt(zero)), daemon=True)
            worker.start()
            worker.join(EMERGENCY_ZERO_S)
            said = done[0] if done else f"the fresh-task 0 V write did not return within {EMERGENCY_ZERO_S:g} s"
        name = signal.Signals(signum).name
        os.write(2, (f"error: third stop signal ({name}) while the loop was held up (a hung driver call?): ending "
                     f"the process now; {said}; the output may still be driven: switch off the CE110 drive and run "
                     "'servotune zero --backend daq'\n").encode())
        os._exit(128 + signum)

    def _install_console_handler(self) -> None:
        """Windows: closing the console window, logging off or shutting down is no signal.

        Windows calls a console control handler (in another thread) and ends the process when
        it returns, or after about 5 s; this one asks the loop to stop and waits for the run to
        finish (0 V written, log closed) for up to 4 s. Not verified on Windows here.
        """
        try:
            import ctypes

            kernel32 = ctypes.windll.kernel32  # type: ignore[attr-defined]
            routine = ctypes.WINFUNCTYPE(ctypes.c_int, ctypes.c_uint)  # type: ignore[attr-defined]

            def handler(event: int) -> int:
                if event in (2, 5, 6):  # CTRL_CLOSE_EVENT, CTRL_LOGOFF_EVENT, CTRL_SHUTDOWN_EVENT
                    if self.reason is None:
                        self.reason = "console closed (Windows)"
                    self._done.wait(4.0)
                    return 1
                return 0  # Ctrl-C / Ctrl-Break: the signal handlers above take them

            self._console_handler = routine(handler)
            kernel32.SetConsoleCtrlHandler(self._console_handler, 1)
        except (OSError, AttributeError):
            self._console_handler = None

    def __exit__(self, *exc) -> None:
        self._done.set()
        pipe = getattr(self, "_pipe", None)
        if pipe is not None:
            signal.set_wakeup_fd(self._old_wakeup)
            for fd in reversed(pipe):  # the write end first: the watcher's read then ends
                os.close(fd)
            self._pipe = None
        for sig, old in self._saved.items():
            signal.signal(sig, old)
        self._saved.clear()
        if self._console_handler is not None:
            import ctypes

            ctypes.windll.kernel32.SetConsoleCtrlHandler(self._console_handler, 0)  # type: ignore[attr-defined]
            self._console_handler = None
