"""Does the reading follow the command? The model-based check of a run (numpy only).

The noise-band check of ``servotune.runtime.safety`` asks whether the reading stays still while
the command drives; a floating tacho input that moves (an offset with noise, a drift, mains hum)
passes it. This check asks instead whether the reading moves *as the plant would* under the
commands written, on the model the controller was designed for.

For the sampled FOPDT plant y[j+1] = a·y[j] + (1 − a)·K·u[j − d] (a = e^(−Ts/T), L ≈ d·Ts), summing
over the last N samples gives the mean input that explains the readings, whatever the state:

    v̂ = [ (y[k] − y[k−N]) / (1 − a) + Σ_{j=k−N}^{k−1} y[j] ] / (K·N)

— an integral form of a one-step-ahead predictor, with no derivative of the noisy reading. On the
model itself v̂ equals the mean command ū over the window (shifted by the dead time). The bound is
generous:

- K: v̂ = (K_true / K)·ū, so v̂ may lie anywhere in [(1 − tol)·ū, (1 + tol)·ū] (``tolerance``, 0.5:
  a gain off by a factor 1.5 either way, well beyond the robust box's ±20 %);
- T: the first term scales with T / T_true; ``time_constant_tolerance`` (0.3) of it is allowed;
- L: ū is taken over every whole-sample delay in L·(1 ± ``dead_time_tolerance``) (0.3);
- load and friction: an input-referred disturbance of up to ``allowance`` (0.15) of the clamp
  (1.5 V at ±10 V: a load step or Coulomb friction far above the CE110's);
- noise: the first term divides the difference of two readings by (1 − a)·N = N·Ts / T; over a
  window of ``window_s`` (0.2 s) 10 mV of noise moves v̂ by about 0.03 V.

The check trips when v̂ lies outside that band for ``samples`` windows in a row. As the band
contains 0 V only while |ū| < allowance / (1 − tol) (30 % of the clamp), it can trip only while the
command is large, and a tacho that reads anything but the plant (0 V, an offset, a slow drift, hum)
is caught within a window and a half of the command going large. The trip is named "wrong sign"
only if the *negated* command explains the readings (reversed motor or tacho leads); otherwise it
is "the reading does not follow the command".
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

from servotune.kernel.model import FopdtModel


@dataclass(frozen=True)
class FollowSettings:
    """The bound of the follow check (see the module doc).

    Parameters
    ----------
    window_s : float
        Length of the window over which the mean input is compared [s].
    samples : int
        Windows in a row outside the band that end the run.
    tolerance : float
        Relative error of the plant's gain allowed (0.5: from 0.5 K to 1.5 K).
    time_constant_tolerance : float
        Relative error of the time constant's share allowed.
    dead_time_tolerance : float
        Relative error of the dead time allowed.
    allowance : float
        Input-referred load and friction allowed, as a fraction of the clamp's larger side.
    """

    window_s: float = 0.2
    samples: int = 10
    tolerance: float = 0.5
    time_constant_tolerance: float = 0.3
    dead_time_tolerance: float = 0.3
    allowance: float = 0.15

    def __post_init__(self) -> None:
        if not (math.isfinite(self.window_s) and self.window_s > 0.0):
            raise ValueError(f"window_s must be > 0, got {self.window_s!r}")
        if not (isinstance(self.samples, int) and self.samples >= 1):
            raise ValueError(f"samples must be an integer >= 1, got {self.samples!r}")
        for name in ("tolerance", "time_constant_tolerance", "dead_time_tolerance", "allowance"):
            value = getattr(self, name)
            if not (math.isfinite(value) and 0.0 <= value < 1.0):
                raise ValueError(f"{name} must be in [0, 1), got {value!r}")


@dataclass(frozen=True)
class FollowVerdict:
    """One window's comparison: the mean input the readings imply and the band the commands allow [V]."""

    implied_v: float
    command_v: float
    low_v: float
    high_v: float
    level_v: float = 0.0  # the mean reading over the window [V]
    reversed: bool = False  # the negated commands explain the readings (see ``reversed_inside``)

    @property
    def inside(self) -> bool:
        return self.low_v <= self.implied_v <= self.high_v

    def reversed_inside(self) -> bool:
        """Whether the negated commands explain the readings (reversed leads).

        The command must be larger than the load and friction allowance (a small command cannot
        tell a plant that answers from one that does not); the readings must imply an input of
        the other sign, at least (1 − tolerance) of the command's size, within the negated band;
        and the reading must sit on the other side of zero: a reading that drops at once to near
        0 V (a wire coming off at speed) implies a large input of the other sign over the window
        that holds the drop, but it is no reversal.
        """
        return self.reversed


class FollowCheck:
    """The follow check of one run: feed each reading with ``observe``, each command with ``commanded``.

    Parameters
    ----------
    model : FopdtModel
        The plant the controller was designed for (K > 0 or < 0).
    sample_time_s : float
        Ts [s].
    u_limit_v : float
        The clamp's larger side [V] (the allowance is a fraction of it).
    settings : FollowSettings
    u0_v : float
        The command in force before the run (fills the dead-time history).
    """

    def __init__(self, model: FopdtModel, sample_time_s: float, u_limit_v: float,
                 settings: FollowSettings = FollowSettings(), u0_v: float = 0.0) -> None:
        self.model, self.settings = model, settings
        self.ts = float(sample_time_s)
        self.n = max(4, int(round(settings.window_s / self.ts)))
        self.one_minus_a = -math.expm1(-self.ts / model.time_constant_s)
        ratio = model.dead_time_s / self.ts
        tol = settings.dead_time_tolerance
        self.d_lo = int(math.floor(ratio * (1.0 - tol)))
        self.d_hi = int(math.ceil(ratio * (1.0 + tol)))
        self.d_mid = int(round(ratio))
        self.allowance_v = settings.allowance * abs(u_limit_v)
        self._y: deque = deque(maxlen=self.n + 1)
        self._u: deque = deque([float(u0_v)] * (self.n + self.d_hi + 1), maxlen=self.n + self.d_hi + 1)
        self.outside = 0  # windows in a row outside the band
        self.last: FollowVerdict | None = None

    def commanded(self, u_v: float) -> None:
        """The command written for the current sample (it holds until the next)."""
        self._u.append(float(u_v))

    def skip(self, samples: int, u_held_v: float) -> None:
        """``samples`` instants went by unobserved under ``u_held_v``: the window starts again."""
        for _ in range(int(samples)):
            self._u.append(float(u_held_v))
        self._y.clear()
        self.outside = 0

    def _mean_command(self, d: int) -> float:
        # self._u[-1] is u[k-1] (the command in force over the last interval), y[k] just read:
        # the window's intervals j = k-N .. k-1 were driven by u[j - d].
        u = self._u
        end = len(u) - d  # index after u[k-1-d]
        return sum(u[i] for i in range(end - self.n, end)) / self.n

    def observe(self, y_v: float) -> FollowVerdict | None:
        """Compare the window ending at this reading; the verdict, or None until the window is full."""
        self._y.append(float(y_v))
        if len(self._y) <= self.n:
            return None
        s, m = self.settings, self.model
        ys = self._y
        rise = (ys[-1] - ys[0]) / self.one_minus_a
        level = sum(ys[i] for i in range(self.n))
        implied = (rise + level) / (m.gain * self.n)
        means = [self._mean_command(d) for d in range(self.d_lo, self.d_hi + 1)]
        lo_u, hi_u = min(means), max(means)
        # The gain's tolerance scales the command's effect; the time constant's the rise term.
        lo = min(lo_u * (1.0 - s.tolerance), lo_u * (1.0 + s.tolerance))
        hi = max(hi_u * (1.0 - s.tolerance), hi_u * (1.0 + s.tolerance))
        widen = self.allowance_v + s.time_constant_tolerance * abs(rise / (m.gain * self.n))
        command = self._mean_command(min(max(self.d_mid, self.d_lo), self.d_hi))
        mean_y = level / self.n
        reversed_ = (abs(command) > self.allowance_v and mean_y * command < 0.0 and implied * command < 0.0
                     and abs(implied) >= (1.0 - s.tolerance) * abs(command)
                     and -(hi + widen) <= implied <= -(lo - widen))
        verdict = FollowVerdict(implied, command, lo - widen, hi + widen, mean_y, reversed_)
        self.last = verdict
        self.outside = 0 if verdict.inside else self.outside + 1
        return verdict

    @property
    def tripped(self) -> bool:
        """The readings have disagreed with the commands for ``settings.samples`` windows in a row."""
        return self.outside >= self.settings.samples

    def reason(self) -> tuple[str, str]:
        """``(ending, reason)`` of a trip: "wrong sign" if the negated commands explain it, else "reading does not
        follow"."""
        v = self.last if self.last is not None else FollowVerdict(math.nan, math.nan, math.nan, math.nan)
        m = self.model
        where = (f"for {self.outside} samples the commands (mean {v.command_v:+.3g} V over {self.n * self.ts:.3g} s) "
                 f"should have moved the reading as an input in [{v.low_v:+.3g}, {v.high_v:+.3g}] V does on the "
                 f"model (K {m.gain:.4g}, T {m.time_constant_s:.4g} s, L {m.dead_time_s:.4g} s), but it moved as "
                 f"{v.implied_v:+.3g} V would")
        if v.reversed_inside():
            return ("wrong sign", f"wrong sign: {where}: the command's opposite; check the motor and tacho wiring "
                                  "polarity")
        return ("reading does not follow",
                f"the reading does not follow the command: {where} (tacho disconnected or its input floating, "
                "motor drive off, or a plant far from its model)")
