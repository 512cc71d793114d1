"""The backend interface (read y, write u) and the simulated CE110: any kernel ``Plant`` from a model.

A backend is used by the loop as::

    backend.open()            # before the first sample; the output is 0 V afterwards
    y = backend.read_y()      # the measurement of this sample [tacho V]
    backend.write_u(u)        # the command for this sample [V]
    backend.close()           # after the final 0 V write, whatever happened

Optional attributes the loop uses when present: ``output_range_v`` (min, max) [V], which
narrows the clamp; ``clock`` (``now()``, ``sleep(s)``), the time base of a paced run; and
``hardware_timed`` True for a backend whose ``read_y`` waits for a sample clock, with
``sample_index``, ``staleness_s`` and ``t_read_s`` describing each sample (``servotune.runtime.daq_backend``).

The simulated backend follows the design simulator (``servotune.kernel.simulate``) sample for sample:
``read_y`` returns the plant's ``measure`` of y[k] (noise included; for the physical motor of
``servotune.kernel.motor`` also its tacho filter, ripple and ADC), and ``write_u(u)`` holds u[k] +
load[k] for one sample, advancing the plant's ``step`` (for an FOPDT the exact fractional-delay
discretisation of ``servotune.kernel.plant``). Its time is virtual: it
advances one sample per write, paced or not, and ``hold(n)`` advances it over instants a paced
loop skipped.
"""

from __future__ import annotations

import math
from typing import Protocol, runtime_checkable

import numpy as np

from servotune.kernel.model import RPM_PER_VOLT, FopdtModel, P2dModel
from servotune.kernel.motor import Ce110Motor
from servotune.kernel.plant import Plant
from servotune.kernel.simulate import as_plant


@runtime_checkable
class Backend(Protocol):
    """What the loop needs from a plant, simulated or real."""

    name: str

    def open(self) -> None: ...

    def read_y(self) -> float: ...

    def write_u(self, u_v: float) -> None: ...

    def close(self) -> None: ...


class SimBackend:
    """The plant of a model file as a backend.

    Parameters
    ----------
    model : FopdtModel, P2dModel, Ce110Motor or Plant
        The plant (``servotune.kernel.simulate.as_plant``).
    sample_time_s : float
        Ts of the loop that will drive it.
    load_v : float or array, optional
        Input-referred load [V] added to the command over each sample: a constant, or one value
        per sample (the last value holds after the end).
    noise_rpm : float
        Standard deviation of white Gaussian measurement noise [RPM] (1 V = 200 RPM).
    noise_y : float, optional
        The noise's standard deviation in the plant's own output unit instead (a rig other than
        the CE110, whose output is not tacho volts); given, ``noise_rpm`` must be 0.
    offset_y : float
        Added to the plant's output (a model's identified offset: a heater's ambient).
    seed : int or None
        Seed of the noise.
    u0_v : float
        The plant starts settled at this constant input (0: from rest).
    """

    name = "sim"

    def __init__(self, model: FopdtModel | P2dModel | Ce110Motor | Plant, sample_time_s: float, load_v=0.0,
                 noise_rpm: float = 0.0,
                 seed: int | None = 0, u0_v: float = 0.0, noise_y: float | None = None,
                 offset_y: float = 0.0) -> None:
        if noise_rpm < 0.0 or (noise_y is not None and not noise_y >= 0.0):
            raise ValueError("noise_rpm and noise_y must be >= 0")
        if noise_y is not None and noise_rpm:
            raise ValueError("give the noise as noise_rpm or as noise_y, not both")
        self.model = model
        self.plant = as_plant(model, sample_time_s)
        self._load = np.atleast_1d(np.asarray(load_v, dtype=float))
        self._noise_v = noise_rpm / RPM_PER_VOLT if noise_y is None else float(noise_y)
        self._rng = np.random.default_rng(seed)
        self._u0 = float(u0_v)
        if not math.isfinite(offset_y):
            raise ValueError(f"offset_y must be finite, got {offset_y!r}")
        self.offset_y = float(offset_y)
        self._state = self.plant.initial_state(self._u0)
        self.k = 0  # samples the plant has advanced
        self.writes: list[float] = []  # every command written, for tests and summaries
        self.opened = self.closed = False

    def open(self) -> None:
        self.opened = True

    def read_y(self) -> float:
        noise = self._noise_v * float(self._rng.standard_normal()) if self._noise_v else 0.0
        return float(self.plant.measure(self._state, noise)) + self.offset_y

    def true_y(self) -> float:
        """The plant's true output now (no noise, no sensor): what a test judges the run on."""
        return float(self.plant.output_v(self._state)) + self.offset_y

    def write_u(self, u_v: float) -> None:
        load = self._load
        d = load[self.k] if self.k < load.size else load[-1]
        self._state = self.plant.step(self._state, float(u_v), float(d))
        self.writes.append(float(u_v))
        self.k += 1

    def hold(self, samples: int) -> None:
        """Advance the plant ``samples`` samples under the last command (instants the loop missed).

        The plant's time is virtual; without this a paced run that skips instants would give it
        fewer samples than the wall clock saw.
        """
        u = self.writes[-1] if self.writes else self._u0
        load = self._load
        for _ in range(int(samples)):
            d = load[self.k] if self.k < load.size else load[-1]
            self._state = self.plant.step(self._state, float(u), float(d))
            self.k += 1

    def close(self) -> None:
        self.closed = True
