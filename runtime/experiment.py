"""Open-loop experiments that record identification data, on either backend (numpy only).

``servotune experiment step`` holds ``from_v`` until ``at_s``, then ``to_v`` until the end, and
logs t, u, y in the format ``servotune identify`` reads (``servotune.runtime.log``). The schedule runs as a
controller on the step contract, through the same loop, safety and log as a closed-loop run, so
an experiment on the rig gets the same 0 V stop, sensor checks and timing record.

On the simulated backend the plant starts settled at ``from_v`` (a step from steady state). On
the rig the motor starts wherever it is and the card's output is 0 V until the first sample:
choose ``at_s`` of at least 5 time constants so that it has settled at ``from_v`` before the step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from servotune.runtime.loop import LoopSettings, RunResult, run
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


class ScheduleState(NamedTuple):
    k: int


@dataclass(frozen=True)
class OpenLoopSchedule:
    """A fixed input sequence on the step contract (ignores r and y); 0 V after its end."""

    u_v: tuple
    sample_time_s: float
    u_min_v: float = -10.0
    u_max_v: float = 10.0

    def initial_state(self, r: Any = 0.0, y: Any = 0.0, u: Any = 0.0) -> ScheduleState:  # noqa: ARG002
        return ScheduleState(0)

    def step(self, state: ScheduleState, r: Any, y: Any) -> tuple[float, ScheduleState]:  # noqa: ARG002
        k = state.k
        u = self.u_v[k] if k < len(self.u_v) else 0.0
        return u, ScheduleState(k + 1)


def run_step_experiment(experiment: StepExperiment, backend: Any, log_path=None, realtime: bool = False,
                        limits: SafetyLimits = SafetyLimits(), clock: Any = None, model: Any = None) -> RunResult:
    """Run ``experiment`` on ``backend`` (the loop, safety and log of ``servotune.runtime.loop.run``).

    The log's ``r`` column holds the scheduled input (an open-loop run has no set-point).

    Parameters
    ----------
    experiment : StepExperiment
        The open-loop step schedule.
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
    out_range = getattr(backend, "output_range_v", None)
    if out_range is not None:
        limits = limits.narrowed_to(*out_range)  # the card's AO range is part of the clamp
    if u.min() < limits.u_min_v or u.max() > limits.u_max_v:
        raise ValueError(f"the step {experiment.from_v} V -> {experiment.to_v} V leaves the actuator range "
                         f"[{limits.u_min_v}, {limits.u_max_v}] V")
    schedule = OpenLoopSchedule(tuple(float(v) for v in u), experiment.sample_time_s, limits.u_min_v, limits.u_max_v)
    # A settled simulated plant has been at from_v all along; the rig's card starts at 0 V.
    u0 = experiment.from_v if getattr(backend, "name", "") == "sim" else 0.0
    return run(schedule, backend, u, LoopSettings(experiment.sample_time_s, realtime), limits, log_path, u0_v=u0,
               clock=clock, closed_loop=False, model=model)
