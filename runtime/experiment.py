"""Open-loop experiments that record identification data, on either backend (numpy only).

``servotune experiment step`` holds ``from_v`` until ``at_s``, then ``to_v`` until the end, and
logs t, u, y in the format ``servotune identify`` reads (``servotune.runtime.log``).
``servotune experiment staircase`` holds a sequence of levels, up and down through zero, each for
``hold_s``, for the static curve (``servotune.sysid.static_curve``: dead band per direction,
offset, gain). The schedule runs as a
controller on the step contract, through the same loop, safety and log as a closed-loop run, so
an experiment on the rig gets the same 0 V stop, sensor checks and timing record.

On the simulated backend the plant starts settled at ``from_v`` (a step from steady state). On
the rig the motor starts wherever it is and the card's output is 0 V until the first sample:
choose ``at_s`` of at least 5 time constants so that it has settled at ``from_v`` before the step.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from servotune.kernel.contract import FloatOrArray
from servotune.kernel.model import FopdtModel
from servotune.runtime.backends import Backend
from servotune.runtime.loop import LoopSettings, RunResult, run
from servotune.runtime.pacing import Clock
from servotune.runtime.safety import SafetyLimits


@dataclass(frozen=True)
class StepExperiment:
    """An input step from ``from_v`` to ``to_v`` [V] at ``at_s`` [s], recorded for ``duration_s``."""

    from_v: float
    to_v: float
    at_s: float
    duration_s: float
    sample_time_s: float = 0.01

    def __post_init__(self) -> None:
        for name in ("from_v", "to_v", "at_s", "duration_s", "sample_time_s"):
            value = getattr(self, name)
            if not (isinstance(value, (int, float)) and math.isfinite(value)):
                raise ValueError(f"{name} must be a finite number, got {value!r}")
        if self.sample_time_s <= 0.0:
            raise ValueError("the sample time must be > 0")
        if self.at_s < 0.0:
            raise ValueError(f"--at must be >= 0 s, got {self.at_s}")
        if not self.duration_s > self.at_s + 2 * self.sample_time_s:
            raise ValueError(f"--duration ({self.duration_s} s) must end after the step at {self.at_s} s "
                             "(leave time for the response)")

    @property
    def n_samples(self) -> int:
        return int(round(self.duration_s / self.sample_time_s))

    def input_v(self) -> np.ndarray:
        """The command at every sample instant: ``from_v`` before ``at_s``, ``to_v`` from it on."""
        t = np.arange(self.n_samples) * self.sample_time_s
        # The same rule as servotune.kernel.scenarios: a change acts from the first sample at or after it.
        return np.where(t >= self.at_s - 1e-9 * self.sample_time_s, self.to_v, self.from_v).astype(float)


    @property
    def initial_v(self) -> float:
        """The input the plant is settled at before the record starts [V]."""
        return self.from_v


# Up to 3 V and down to −3 V and back, through zero: small levels near the dead band, larger ones
# for the slope; 29 levels of 3 s (about 7 T of the CE110) last 87 s.
DEFAULT_STAIRCASE_V = (0.0, 0.25, 0.5, 1.0, 1.5, 2.0, 2.5, 3.0, 2.5, 2.0, 1.5, 1.0, 0.5, 0.25, 0.0,
                       -0.25, -0.5, -1.0, -1.5, -2.0, -2.5, -3.0, -2.5, -2.0, -1.5, -1.0, -0.5, -0.25, 0.0)


# A motor in its dead band does not answer the levels near zero: with stiction it can stand still
# from +0.25 V down to about -0.6 V. The loop's sensor check (servotune.runtime.safety) of a
# staircase therefore waits for a 1 V move of the command before it calls a still reading a dead
# sensor, and the staircase adds its own check on the large levels (StaircaseSchedule).
STAIRCASE_RESPONSE_DU_V = 1.0


@dataclass(frozen=True)
class StaircaseExperiment:
    """Input levels ``levels_v`` [V], each held for ``hold_s`` [s]: the record of the static curve.

    Each level should be held until the speed has settled (5 T or more: 3 s on the CE110); the
    fit (``servotune.sysid.static_curve``) reads the end of each level and says when one had not
    settled.
    """

    levels_v: tuple = DEFAULT_STAIRCASE_V
    hold_s: float = 3.0
    sample_time_s: float = 0.01

    def __post_init__(self) -> None:
        if not (isinstance(self.levels_v, tuple) and len(self.levels_v) >= 2):
            raise ValueError("a staircase needs at least two levels")
        for value in (*self.levels_v, self.hold_s, self.sample_time_s):
            if isinstance(value, bool) or not (isinstance(value, (int, float)) and math.isfinite(value)):
                raise ValueError(f"levels, hold and sample time must be finite numbers, got {value!r}")
        if self.sample_time_s <= 0.0:
            raise ValueError("the sample time must be > 0")
        if self.hold_s < 20 * self.sample_time_s:
            raise ValueError(f"--hold ({self.hold_s} s) must be at least 20 samples; the CE110 needs 3 s "
                             "(5 T or more) to settle on each level")

    @property
    def samples_per_level(self) -> int:
        return int(round(self.hold_s / self.sample_time_s))

    @property
    def n_samples(self) -> int:
        return self.samples_per_level * len(self.levels_v)

    @property
    def duration_s(self) -> float:
        return self.n_samples * self.sample_time_s

    @property
    def initial_v(self) -> float:
        """The first level: the plant is settled there before the record starts [V]."""
        return float(self.levels_v[0])

    def input_v(self) -> np.ndarray:
        """The command at every sample instant: each level for ``samples_per_level`` samples."""
        return np.repeat(np.asarray(self.levels_v, dtype=float), self.samples_per_level)


class ScheduleState(NamedTuple):
    k: int


@dataclass(frozen=True)
class OpenLoopSchedule:
    """A fixed input sequence on the step contract (ignores r and y); 0 V after its end."""

    u_v: tuple
    sample_time_s: float
    u_min_v: float = -10.0
    u_max_v: float = 10.0

    def initial_state(self, r: FloatOrArray = 0.0, y: FloatOrArray = 0.0,  # noqa: ARG002
                      u: FloatOrArray = 0.0) -> ScheduleState:  # noqa: ARG002
        return ScheduleState(0)

    def step(self, state: ScheduleState, r: FloatOrArray, y: FloatOrArray) -> tuple[float, ScheduleState]:  # noqa: ARG002
        k = state.k
        u = self.u_v[k] if k < len(self.u_v) else 0.0
        return u, ScheduleState(k + 1)


# The staircase's own dead-sensor check: a command this far from zero turns any CE110 (friction
# up to 0.4 V, stiction 1.3 times it, offset 50 mV: below 0.6 V), so a reading that stays under
# SENSOR_DEAD_V (10 RPM) for SENSOR_DEAD_SAMPLES samples in a row while it is held is a dead tacho.
SENSOR_CHECK_MIN_V = 1.5
SENSOR_DEAD_V = 0.05
SENSOR_DEAD_SAMPLES = 100


class SensorNotResponding(RuntimeError):
    """The staircase's reading stayed at zero while the command was far outside any dead band."""


class StaircaseState(NamedTuple):
    k: int
    still: int  # samples in a row of a large command with a reading at zero


@dataclass(frozen=True)
class StaircaseSchedule:
    """The staircase's inputs on the step contract, with a dead-sensor check of its own.

    The loop's sensor check waits for a 1 V move in a staircase (``STAIRCASE_RESPONSE_DU_V``);
    this one stops the run (an exception: the loop writes 0 V) when the command has been at
    ``SENSOR_CHECK_MIN_V`` or more for ``SENSOR_DEAD_SAMPLES`` samples while the reading stayed
    within ``SENSOR_DEAD_V`` of zero.
    """

    u_v: tuple
    sample_time_s: float
    u_min_v: float = -10.0
    u_max_v: float = 10.0

    def initial_state(self, r: FloatOrArray = 0.0, y: FloatOrArray = 0.0,  # noqa: ARG002
                      u: FloatOrArray = 0.0) -> StaircaseState:  # noqa: ARG002
        return StaircaseState(0, 0)

    def step(self, state: StaircaseState, r: FloatOrArray, y: FloatOrArray) -> tuple[float, StaircaseState]:  # noqa: ARG002
        k = state.k
        u = self.u_v[k] if k < len(self.u_v) else 0.0
        held = k > 0 and abs(self.u_v[min(k, len(self.u_v)) - 1]) >= SENSOR_CHECK_MIN_V
        still = state.still + 1 if held and abs(float(y)) < SENSOR_DEAD_V else 0
        if still >= SENSOR_DEAD_SAMPLES:
            raise SensorNotResponding(
                f"sensor not responding: the command was {self.u_v[k - 1]:g} V for {still} samples while the "
                f"reading stayed within ±{SENSOR_DEAD_V:g} V of 0 (tacho disconnected, or the drive off)")
        return u, StaircaseState(k + 1, still)


def run_step_experiment(experiment: StepExperiment | StaircaseExperiment, backend: Backend, log_path=None,
                        realtime: bool = False, limits: SafetyLimits = SafetyLimits(),
                        clock: Clock | None = None, model: FopdtModel | None = None) -> RunResult:
    """Run ``experiment`` on ``backend`` (the loop, safety and log of ``servotune.runtime.loop.run``).

    The log's ``r`` column holds the scheduled input (an open-loop run has no set-point).

    Parameters
    ----------
    experiment : StepExperiment or StaircaseExperiment
        The open-loop schedule (its ``input_v()`` and ``initial_v``).
    backend : Backend
        The simulated plant or the DAQ card; opened and closed by the loop.
    log_path : path-like, optional
        The CSV log to write; None writes none.
    realtime : bool
        Pace the loop on the wall clock (or the card's sample clock) rather than as fast as it runs.
    limits : SafetyLimits
        The safety limits, narrowed to the backend's output range.
    clock : object with ``now()`` and ``sleep(s)``, optional
        Default: the backend's clock, else the wall clock.
    model : FopdtModel, optional
        A model of the plant: the reading is checked against what it predicts (``servotune.runtime.follow``).

    Returns
    -------
    RunResult
        The run, its ``r`` column the scheduled input.

    Raises
    ------
    ValueError
        If the step leaves the actuator range.
    """
    u = experiment.input_v()
    if isinstance(experiment, StaircaseExperiment) and limits.response_du_v < STAIRCASE_RESPONSE_DU_V:
        limits = dataclasses.replace(limits, response_du_v=STAIRCASE_RESPONSE_DU_V)
    out_range = getattr(backend, "output_range_v", None)
    if out_range is not None:
        limits = limits.narrowed_to(*out_range)  # the card's AO range is part of the clamp
    if u.min() < limits.u_min_v or u.max() > limits.u_max_v:
        raise ValueError(f"the schedule from {u.min():g} V to {u.max():g} V leaves the actuator range "
                         f"[{limits.u_min_v}, {limits.u_max_v}] V")
    kind = StaircaseSchedule if isinstance(experiment, StaircaseExperiment) else OpenLoopSchedule
    schedule = kind(tuple(float(v) for v in u), experiment.sample_time_s, limits.u_min_v, limits.u_max_v)
    # A settled simulated plant has been at the first input all along; the rig's card starts at 0 V.
    u0 = experiment.initial_v if getattr(backend, "name", "") == "sim" else 0.0
    return run(schedule, backend, u, LoopSettings(experiment.sample_time_s, realtime), limits, log_path, u0_v=u0,
               clock=clock, closed_loop=False, model=model)
