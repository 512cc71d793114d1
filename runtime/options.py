"""The options of a run on a rig, built once: the rig it runs on, its safety limits, pacing and the card.

The commands (``run``, ``experiment``, ``autotune``) parse their options into one
:class:`RigOptions`; everything the loop and the backends need is derived from it here, in the
runtime, rather than in each command:

- the clamp: the rig's actuator range (``servotune.kernel.rig``; the CE110's ±10 V by default),
  narrowed to ±``u_limit`` when one is given;
- the sensor checks in the sensor's own unit: its range (the CE110's ±10 V tacho converter; a
  sensor of unknown range is checked only for NaN and infinity) and the noise band's floor and
  cap, scaled by the rig's design step (:meth:`servotune.kernel.rig.Rig.design_scale`: 1 on the
  CE110, 200 on a drive logged in RPM whose design step is 200 RPM);
- the card (:class:`servotune.runtime.daq_backend.DaqConfig`) and, for a sensor read through the
  ADC in other units, the scale of each reading (:class:`ScaledSensor`).

The ±10 V converter limit applies only to an output read in converter volts.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from types import ModuleType
from typing import Any

from servotune.kernel.rig import CE110, Rig
from servotune.runtime.backends import Backend
from servotune.runtime.daq_backend import DaqBackend, DaqConfig
from servotune.runtime.loop import RealtimePriority
from servotune.runtime.safety import NOISE_BAND_CAP_V, SafetyLimits

__all__ = ["RigOptions", "ScaledSensor"]

# Stale hardware-timed reads in a row that end a run given max_late 0 ("never for lateness").
STALE_READS_WITHOUT_LIMIT = 25
# The CE110's actuator span [V]: the command thresholds of ``SafetyLimits`` are set for it.
CE110_SPAN_V = 20.0
# The PCIe-6321's AO full scale [V].
CARD_AO_LIMIT_V = 10.0
_DEFAULTS = SafetyLimits()


@dataclass(frozen=True)
class RigOptions:
    """The rig a run drives and how: limits, pacing, the card's channels (see the module doc).

    Parameters
    ----------
    rig : Rig
        The actuator and the sensor (the controller file's ``rig``; the CE110 by default).
    u_limit : float or None
        Clamp the command to ±u_limit [the actuator's unit]; None: the rig's actuator range only.
    slew_per_s : float or None
        Largest |du/dt| of the command [actuator unit / s]; None for no limit.
    max_late : int
        Late cycles in a row that end the run (0: never), and, on the card, stale reads in a row.
    noise_band_y : float or None
        Half-width of the "not moving" band [the sensor's unit]; None: derived from the readings.
    follow_check : bool
        Check the reading against the model's prediction from the commands.
    rt_priority : int
        SCHED_FIFO priority of the loop (0: normal priority).
    pacing : {"hardware", "software"} or None
        The card's pacing (None: hardware).
    watchdog_s : float or None
        The card's watchdog [s]; None: 0.25 s, or two samples at a longer Ts; 0: off.
    watchdog_line : str or None
        The digital line wired to the drive's enable input.
    ai_channel, ao_channel : str
        The card's channels.
    ai_range_v, ao_range_v : (float, float)
        The card's input and output ranges [V].
    terminal_config : str
        The AI terminal configuration.
    """

    rig: Rig = CE110
    u_limit: float | None = None
    slew_per_s: float | None = None
    max_late: int = 5
    noise_band_y: float | None = None
    follow_check: bool = True
    rt_priority: int = 0
    pacing: str | None = None
    watchdog_s: float | None = None
    watchdog_line: str | None = None
    ai_channel: str = "Dev1/ai0"
    ao_channel: str = "Dev1/ao0"
    ai_range_v: tuple[float, float] = field(default=(-10.0, 10.0))
    ao_range_v: tuple[float, float] = field(default=(-10.0, 10.0))
    terminal_config: str = "RSE"

    def __post_init__(self) -> None:
        if self.u_limit is not None and not (math.isfinite(self.u_limit) and self.u_limit > 0.0):
            raise ValueError(f"u_limit must be > 0 or None, got {self.u_limit!r}")
        if not (isinstance(self.max_late, int) and self.max_late >= 0):
            raise ValueError(f"max_late must be an integer >= 0, got {self.max_late!r}")
        if not (isinstance(self.rt_priority, int) and 0 <= self.rt_priority <= 99):
            raise ValueError(f"rt_priority must be an integer in 0..99, got {self.rt_priority!r}")
        for name in ("ai_range_v", "ao_range_v"):
            lo, hi = getattr(self, name)
            if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
                raise ValueError(f"{name} must be (min, max) with min < max, got {(lo, hi)!r}")
        self.clamp()  # the actuator range and the limit must leave a range around 0

    # --- the loop -------------------------------------------------------------------------------------
    def clamp(self) -> tuple[float, float]:
        """The command's range: the rig's actuator range, narrowed to ±``u_limit`` [actuator unit]."""
        lo, hi = float(self.rig.u_min), float(self.rig.u_max)
        if self.u_limit is not None:
            lo, hi = max(lo, -abs(self.u_limit)), min(hi, abs(self.u_limit))
        if not (lo < hi and lo <= 0.0 <= hi):
            raise ValueError(f"the clamp [{lo:g}, {hi:g}] {self.rig.u_unit} (the rig's actuator range "
                             f"[{self.rig.u_min:g}, {self.rig.u_max:g}] and the limit) leaves no range around 0, "
                             "the safe output")
        return lo, hi

    def sensor_range(self, daq: bool = False) -> tuple[float, float]:
        """The plausible readings [the sensor's unit]; on the card, a scaled sensor also within the AI range."""
        rig = self.rig
        lo = -math.inf if rig.y_min is None else float(rig.y_min)
        hi = math.inf if rig.y_max is None else float(rig.y_max)
        if daq and not rig.output_in_converter_volts:  # tacho volts: the CE110's ±10 V, as ever
            scale = self.y_per_adc_volt()
            a, b = sorted((self.ai_range_v[0] * scale, self.ai_range_v[1] * scale))
            lo, hi = max(lo, a), min(hi, b)
        return lo, hi

    def y_per_adc_volt(self) -> float:
        """Sensor units per ADC volt: 1 for an output read in converter volts (``ValueError`` if unknown)."""
        rig = self.rig
        if rig.output_in_converter_volts:
            return 1.0
        if rig.y_per_adc_volt is None:
            raise ValueError(f"the rig's sensor reads in {rig.y_unit}, and its file gives no scale to the card's "
                             "volts (rig.sensor.per_adc_volt): the card reads volts; give the scale in the model "
                             "file's rig, or run on --backend sim")
        return float(rig.y_per_adc_volt)

    def safety_limits(self, daq: bool = False) -> SafetyLimits:
        """The loop's ``SafetyLimits`` in the rig's units (the CE110's are the defaults exactly).

        Parameters
        ----------
        daq : bool
            The run reads the card: the sensor range is also what the AI range can read.

        Returns
        -------
        SafetyLimits
        """
        rig = self.rig
        if daq:
            self.check_card()
        lo, hi = self.clamp()
        y_lo, y_hi = self.sensor_range(daq)
        y_scale = rig.design_scale()
        u_scale = (rig.u_max - rig.u_min) / CE110_SPAN_V
        return SafetyLimits(lo, hi, self.slew_per_s, y_lo, y_hi, response_du_v=_DEFAULTS.response_du_v * u_scale,
                            noise_band_v=self.noise_band_y, max_consecutive_late=self.max_late or None,
                            noise_band_floor_v=_DEFAULTS.noise_band_floor_v * y_scale,
                            noise_band_cap_v=NOISE_BAND_CAP_V * y_scale, y_unit=rig.y_unit, u_unit=rig.u_unit)

    def realtime_priority(self) -> RealtimePriority:
        """The ``RealtimePriority`` context of ``rt_priority``."""
        return RealtimePriority(self.rt_priority)

    # --- the card -------------------------------------------------------------------------------------
    def check_card(self) -> None:
        """Refuse (``ValueError``) a rig the card cannot drive: its actuator, then its sensor."""
        rig = self.rig
        lo, hi = self.clamp()
        # The command is written to the AO as volts, one to one (the CE110's drive input is ±10 V);
        # the clamp is narrowed to --ao-range later. A drive beyond what the card can give at all has
        # an amplifier between them, whose gain the rig description does not carry.
        if rig.u_unit != "V" or lo < -CARD_AO_LIMIT_V or hi > CARD_AO_LIMIT_V:
            raise ValueError(f"the clamp [{lo:g}, {hi:g}] {rig.u_unit} is written to the card's AO as volts, and the "
                             f"card gives ±{CARD_AO_LIMIT_V:g} V at most: a drive beyond that has an amplifier whose "
                             "gain the rig description does not carry; narrow the clamp with --u-limit or --u-range, "
                             "or run on --backend sim")
        self.y_per_adc_volt()  # refuses a sensor in other units without its scale

    def daq_config(self, sample_time_s: float) -> DaqConfig:
        """The card's ``DaqConfig`` at Ts = ``sample_time_s`` (``ValueError`` for a rig it cannot drive)."""
        self.check_card()
        ao_lo, ao_hi = self.ao_range_v
        return DaqConfig(self.ai_channel, self.ao_channel, self.ai_range_v[0], self.ai_range_v[1], ao_lo, ao_hi,
                         self.terminal_config, pacing=self.pacing or "hardware", sample_time_s=sample_time_s,
                         # Default: 0.25 s, or two samples at a longer Ts.
                         watchdog_s=(max(0.25, 2 * sample_time_s) if self.watchdog_s is None
                                     else (self.watchdog_s or None)),
                         # max_late also bounds the stale reads in a row; 0 ("never") still stops
                         # after a quarter second without a usable sample.
                         max_stale_reads=max(4, self.max_late) if self.max_late else STALE_READS_WITHOUT_LIMIT,
                         watchdog_line=self.watchdog_line)

    def daq_backend(self, sample_time_s: float, nidaqmx_module: ModuleType | None = None) -> Backend:
        """The card as a backend whose readings are in the sensor's unit (:class:`ScaledSensor` if it must be)."""
        backend = DaqBackend(self.daq_config(sample_time_s), nidaqmx_module)
        scale = self.y_per_adc_volt()
        return backend if scale == 1.0 else ScaledSensor(backend, scale)


class ScaledSensor:
    """A backend whose readings are multiplied by ``y_per_volt``: a sensor read through an ADC in its own unit.

    Everything else (``write_u``, the pacing attributes, ``emergency_zero``) is the wrapped backend's.

    Parameters
    ----------
    backend : Backend
        The card.
    y_per_volt : float
        Sensor units per ADC volt.
    """

    def __init__(self, backend: Backend, y_per_volt: float) -> None:
        if not (math.isfinite(y_per_volt) and y_per_volt > 0.0):
            raise ValueError(f"y_per_volt must be > 0, got {y_per_volt!r}")
        self.inner, self.y_per_volt = backend, float(y_per_volt)
        self.name = backend.name

    def open(self) -> None:
        self.inner.open()

    def read_y(self) -> float:
        return float(self.inner.read_y()) * self.y_per_volt

    def write_u(self, u_v: float) -> None:
        self.inner.write_u(u_v)

    def close(self) -> None:
        self.inner.close()

    def __getattr__(self, name: str) -> Any:
        # Only reached for names this adapter does not define: the card's own.
        return getattr(self.__dict__["inner"], name) if "inner" in self.__dict__ else super().__getattribute__(name)
