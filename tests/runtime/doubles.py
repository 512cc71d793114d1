"""Test doubles for the runtime: a backend that misbehaves on cue and records every call."""

import math
import time

import numpy as np

from servotune.kernel.model import PAPER_MODEL
from servotune.runtime.backends import SimBackend

# Kuhn's PID "normal" for the paper's plant in parallel form (PAPER.md), as a PIDNN.
KUHN_GAINS = (1.0571, 3.3719, 0.083853)


class FaultyBackend:
    """A simulated plant whose sensor or timing goes wrong from sample ``at`` on.

    ``mode``: "nan" (reads NaN), "stuck" (reads the same value for ever), "range" (reads 12 V),
    "slow" (each read takes ``delay_s``), "raise" (read raises RuntimeError), "wire-off" (reads
    0 V plus the noise), "reversed" (reads −y), or None. ``noise_rpm`` is Gaussian sensor noise,
    ``seed`` its seed.
    """

    name = "sim"

    def __init__(self, mode=None, at=20, delay_s=0.0, model=PAPER_MODEL, ts=0.01, noise_rpm=0.0, seed=0, load_v=0.0):
        self.inner = SimBackend(model, ts, load_v=load_v)
        self.noise_v = noise_rpm / 200.0
        self.rng = np.random.default_rng(seed)
        self.mode, self.at, self.delay_s = mode, at, delay_s
        self.reads = 0
        self.opened = self.closed = False
        self.calls = []  # ("open"|"read"|"write"|"close", value)

    @property
    def writes(self):
        return [v for c, v in self.calls if c == "write"]

    def open(self):
        self.opened = True
        self.calls.append(("open", None))

    def read_y(self):
        k = self.reads
        self.reads += 1
        y = self.inner.read_y()
        if self.mode is not None and k >= self.at:
            if self.mode == "nan":
                y = math.nan
            elif self.mode == "stuck":
                y = self._stuck = getattr(self, "_stuck", y)
            elif self.mode == "range":
                y = 12.0
            elif self.mode == "slow":
                time.sleep(self.delay_s)
            elif self.mode == "raise":
                raise RuntimeError("tacho cable unplugged")
            elif self.mode == "wire-off":
                y = 0.0
            elif self.mode == "reversed":
                y = -y
        if self.noise_v and math.isfinite(y):
            y += self.noise_v * float(self.rng.standard_normal())
        self.calls.append(("read", y))
        return y

    def write_u(self, u):
        self.calls.append(("write", u))
        self.inner.write_u(u)

    def close(self):
        self.closed = True
        self.calls.append(("close", None))


class FrictionMotor:
    """A DC motor with Coulomb friction and stiction: not an FOPDT (the no-false-trip tests need one).

    T·dω/dt = K·(u(t − L) + load − c·sign(ω)) − ω while it turns; at rest it stays at rest while
    |u(t − L) + load| <= c. Integrated on ``substeps`` per sample; the reading is ω [tacho V] plus
    Gaussian noise [RPM]. ``friction_v`` is c, input-referred [V].
    """

    name = "sim"

    def __init__(self, model=PAPER_MODEL, ts=0.01, friction_v=0.4, noise_rpm=0.0, seed=0, load_v=0.0, substeps=20,
                 u0_v=0.0, static_v=None, lag_s=0.0):
        self.model, self.ts, self.c, self.load_v = model, ts, friction_v, load_v
        self.static = friction_v if static_v is None else static_v
        self.lag_s = lag_s  # a second lag (armature, tacho filter) in series
        self.noise_v = noise_rpm / 200.0
        self.rng = np.random.default_rng(seed)
        self.substeps = substeps
        self.delay = int(round(model.dead_time_s / ts))
        self.u_hist = [u0_v] * (self.delay + 1)
        drive = abs(u0_v) - friction_v
        self.w = math.copysign(model.gain * drive, u0_v) if drive > 0 else 0.0
        self.v = u0_v  # the lagged drive
        self.writes = []
        self.opened = self.closed = False

    def open(self):
        self.opened = True

    def read_y(self):
        return self.w + (self.noise_v * float(self.rng.standard_normal()) if self.noise_v else 0.0)

    def write_u(self, u):
        self.writes.append(float(u))
        self.u_hist.append(float(u))
        target = self.u_hist.pop(0) + self.load_v
        k, t = self.model.gain, self.model.time_constant_s
        h = self.ts / self.substeps
        for _ in range(self.substeps):
            self.v = target if self.lag_s <= 0 else self.v + (target - self.v) * (1.0 - math.exp(-h / self.lag_s))
            drive = self.v
            if self.w == 0.0 and abs(drive) <= self.static:
                continue  # stiction holds it
            s = math.copysign(1.0, self.w) if self.w != 0.0 else math.copysign(1.0, drive)
            w_new = self.w + h * (k * (drive - self.c * s) - self.w) / t
            self.w = 0.0 if w_new * s < 0.0 else w_new  # friction stops it, never reverses it
        return None

    def hold(self, samples):
        for _ in range(int(samples)):
            self.write_u(self.writes[-1] if self.writes else 0.0)
            self.writes.pop()

    def close(self):
        self.closed = True
