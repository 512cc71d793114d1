"""What a rig is: its actuator's range and its sensor (quantity, unit, scale, range); CE110 by default.

A model file carries the rig it was identified on (key ``rig``), and every later command reads it
from there: ``design`` takes the actuator range for its clamp, ``simulate`` and ``validate`` the
units. Files written before the key existed are CE110 records.

Units. The model's K is in the sensor's unit per the actuator's unit (``V/V`` on the CE110, whose
speed is read in tacho volts; ``rpm/V`` for a drive logged in RPM; ``degC/%`` for a heater).
The design layer's scenarios and metrics are written for the CE110's tacho, where 1 V is 200 RPM
(``servotune.kernel.scenarios``). :meth:`Rig.design_scale` is the number of sensor units that
play the part of one tacho volt there — 1 for the CE110, the scenario's step size otherwise — and
:meth:`Rig.to_design` / :meth:`Rig.from_design` convert a model or a signal into and out of that
frame, so a 0–24 V drive in RPM is designed with the same code as the CE110 and reported in RPM.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any, TypeVar

from servotune.kernel.model import RPM_PER_VOLT, FopdtModel
from servotune.kernel.units import parse_unit

if TYPE_CHECKING:  # annotations only (the simulator imports the plants; a rig needs only the protocol)
    from servotune.kernel.jsonfile import JsonObject
    from servotune.kernel.simulate import ScenarioSignals

_C = TypeVar("_C")  # a controller class (its rescaled copy has the same)

__all__ = ["CE110", "QUANTITY_OF_UNIT", "Rig", "controller_scaled", "metrics_in_rig_units", "nice_step",
           "rig_from_dict"]

# What each accepted sensor unit measures.
QUANTITY_OF_UNIT = {"V": "voltage", "rpm": "speed", "rad/s": "speed", "degC": "temperature", "%": "percent"}
_ACTUATOR_UNITS = ("V", "%")
ACTUATOR_LIMIT = 1000.0  # |u| above this is a unit mistake (mV for V), not an actuator


def nice_step(value: float) -> float:
    """The largest 1, 2 or 5 × 10^n not above ``value`` (> 0): a round scenario step.

    Parameters
    ----------
    value : float
        A positive size.

    Returns
    -------
    float
    """
    if not (math.isfinite(value) and value > 0):
        raise ValueError(f"a step size must be positive and finite, got {value!r}")
    exp = math.floor(math.log10(value))
    for mantissa in (5.0, 2.0, 1.0):
        if mantissa * 10.0 ** exp <= value * (1 + 1e-12):
            return mantissa * 10.0 ** exp
    return 10.0 ** exp


@dataclass(frozen=True)
class Rig:
    """An actuator and a sensor.

    Parameters
    ----------
    name : str
        ``ce110`` for the default profile, else free text.
    u_min, u_max : float
        Actuator range in ``u_unit`` (CE110: −10 … 10 V).
    u_unit : {"V", "%"}
        Drive volts, or a duty/heater percentage.
    y_unit : {"V", "rpm", "rad/s", "degC", "%"}
        The unit of the output in the model file and the logs. ``V`` is converter volts (the
        CE110 tacho), the only unit the ±10 V clipping check applies to.
    y_quantity : {"speed", "temperature", "percent", "voltage"}
        What is measured (the CE110's tacho volts measure a speed).
    rpm_per_y : float or None
        For a speed: RPM per ``y_unit`` (CE110 200, ``rpm`` 1, ``rad/s`` 60/2π).
    y_per_adc_volt : float or None
        Sensor units per ADC volt where the sensor is read through an ADC (None: read digitally,
        or in volts already).
    y_min, y_max : float or None
        The sensor's range in ``y_unit`` (CE110: the ADC's ±10 V).
    step_y : float
        The size of the design scenarios' step in ``y_unit`` (CE110: 1 V, i.e. 200 RPM).
    """

    name: str = "ce110"
    u_min: float = -10.0
    u_max: float = 10.0
    u_unit: str = "V"
    y_unit: str = "V"
    y_quantity: str = "speed"
    rpm_per_y: float | None = RPM_PER_VOLT
    y_per_adc_volt: float | None = None
    y_min: float | None = -10.0
    y_max: float | None = 10.0
    step_y: float = 1.0

    def __post_init__(self) -> None:
        for name in ("u_min", "u_max", "step_y"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ValueError(f"rig {name} must be a finite number, got {value!r}")
        if not self.u_min < self.u_max:
            raise ValueError(f"rig actuator range must have u_min < u_max, got [{self.u_min:g}, {self.u_max:g}]")
        if max(abs(self.u_min), abs(self.u_max)) > ACTUATOR_LIMIT:
            raise ValueError(f"rig actuator range [{self.u_min:g}, {self.u_max:g}] is beyond ±{ACTUATOR_LIMIT:g}; "
                             "check its unit")
        if self.u_unit not in _ACTUATOR_UNITS:
            raise ValueError(f"rig u_unit must be one of {', '.join(_ACTUATOR_UNITS)}, got {self.u_unit!r}")
        if self.y_unit not in QUANTITY_OF_UNIT:
            raise ValueError(f"rig y_unit must be one of {', '.join(QUANTITY_OF_UNIT)}, got {self.y_unit!r}")
        if self.y_unit != "V" and self.y_quantity != QUANTITY_OF_UNIT[self.y_unit]:
            raise ValueError(f"rig y_quantity {self.y_quantity!r} does not match y_unit {self.y_unit!r}")
        if self.y_quantity not in ("speed", "temperature", "percent", "voltage"):
            raise ValueError(f"rig y_quantity must be speed, temperature, percent or voltage, got {self.y_quantity!r}")
        for name in ("rpm_per_y", "y_per_adc_volt", "y_min", "y_max"):
            value = getattr(self, name)
            if value is not None and (isinstance(value, bool) or not isinstance(value, (int, float))
                                      or not math.isfinite(value)):
                raise ValueError(f"rig {name} must be a finite number or null, got {value!r}")
        for name in ("rpm_per_y", "y_per_adc_volt"):
            value = getattr(self, name)
            if value is not None and value <= 0:
                raise ValueError(f"rig {name} must be > 0, got {value!r}")
        if (self.y_quantity == "speed") != (self.rpm_per_y is not None):
            raise ValueError("rig rpm_per_y is given for a speed sensor, and only for one")
        if self.y_min is not None and self.y_max is not None and not self.y_min < self.y_max:
            raise ValueError(f"rig sensor range must have y_min < y_max, got [{self.y_min:g}, {self.y_max:g}]")
        if not self.step_y > 0:
            raise ValueError(f"rig step_y must be > 0, got {self.step_y!r}")

    # --- what the rig says about units -------------------------------------------------------------
    @property
    def is_ce110(self) -> bool:
        """The default profile exactly (every figure of the paper holds for it)."""
        return self == CE110

    @property
    def k_unit(self) -> str:
        """The unit of the model's K: sensor unit per actuator unit (``V/V``, ``rpm/V``, ``degC/%``)."""
        return f"{self.y_unit}/{self.u_unit}"

    @property
    def output_in_converter_volts(self) -> bool:
        """The output is read as converter volts: the ±range clipping check applies."""
        return self.y_unit == "V"

    def design_scale(self) -> float:
        """Sensor units per design-frame volt (the CE110 tacho volt of 200 RPM): ``step_y``."""
        return float(self.step_y)

    def to_design(self, model: FopdtModel) -> FopdtModel:
        """The model in the design frame: K divided by :meth:`design_scale` (T and L unchanged)."""
        return replace(model, gain=model.gain / self.design_scale())

    def from_design_rpm(self, value_rpm: float | None) -> float | None:
        """A metric the design layer gives in its "RPM" (200 per frame volt) in ``y_unit``."""
        if value_rpm is None:
            return None
        return float(value_rpm) / RPM_PER_VOLT * self.design_scale()

    def with_overrides(self, u_range: tuple[float, float] | None = None, y_unit: str | None = None) -> Rig:
        """This rig with the command line's ``--u-range MIN MAX`` and ``--y-units UNIT`` applied.

        Parameters
        ----------
        u_range : (float, float), optional
            Actuator range.
        y_unit : str, optional
            Any spelling :func:`servotune.kernel.units.parse_unit` reads (``RPM``, ``°C``, ``%``).

        Returns
        -------
        Rig
        """
        rig = self
        if u_range is not None:
            rig = replace(rig, u_min=float(u_range[0]), u_max=float(u_range[1]), name=_renamed(rig))
        if y_unit is not None:
            unit = sensor_unit(y_unit)
            if unit != rig.y_unit:
                rig = replace(rig, name=_renamed(rig), y_unit=unit, y_quantity=QUANTITY_OF_UNIT[unit]
                              if unit != "V" else "voltage",
                              rpm_per_y=_rpm_per(unit), y_min=None, y_max=None,
                              y_per_adc_volt=None)
        return rig

    def to_dict(self) -> dict:
        """The model file's ``rig`` object."""
        return {"name": self.name, "actuator": {"min": self.u_min, "max": self.u_max, "unit": self.u_unit},
                "sensor": {"unit": self.y_unit, "quantity": self.y_quantity, "rpm_per_unit": self.rpm_per_y,
                           "per_adc_volt": self.y_per_adc_volt, "min": self.y_min, "max": self.y_max},
                "step": self.step_y, "K_unit": self.k_unit}


def _renamed(rig: Rig) -> str:
    return "custom" if rig.name == "ce110" else rig.name


def _rpm_per(unit: str) -> float | None:
    if unit == "rpm":
        return 1.0
    if unit == "rad/s":
        return 60.0 / (2.0 * math.pi)
    return None


def sensor_unit(text: str) -> str:
    """The canonical sensor unit (``V``, ``rpm``, ``rad/s``, ``degC``, ``%``) a text names.

    Parameters
    ----------
    text : str
        A unit in any spelling :func:`servotune.kernel.units.parse_unit` reads.

    Returns
    -------
    str

    Raises
    ------
    ValueError
        Not a unit a sensor output can have.
    """
    unit = parse_unit(text)
    if unit is None or unit.symbol not in QUANTITY_OF_UNIT:
        raise ValueError(f"{text!r} is not a sensor unit; give one of V, rpm, rad/s, degC, %")
    return unit.symbol


# The CE110 default profile: ±10 V drive, speed read as tacho volts (200 RPM/V), ±10 V ADC.
CE110 = Rig()


def rig_from_dict(data: dict | None) -> Rig:
    """The rig of a model file's ``rig`` object; the CE110 when it is absent (older files).

    Parameters
    ----------
    data : dict or None
        The ``rig`` object (:meth:`Rig.to_dict`).

    Returns
    -------
    Rig

    Raises
    ------
    ValueError
        A malformed object, naming the field.
    """
    if data is None:
        return CE110
    if not isinstance(data, dict):
        raise ValueError("'rig' must be an object with 'actuator' and 'sensor'")
    act, sensor = data.get("actuator", {}), data.get("sensor", {})
    if not isinstance(act, dict) or not isinstance(sensor, dict):
        raise ValueError("'rig': 'actuator' and 'sensor' must be objects")
    try:
        return Rig(name=str(data.get("name", "custom")), u_min=act.get("min"), u_max=act.get("max"),  # type: ignore[arg-type]
                   u_unit=act.get("unit", "V"), y_unit=sensor.get("unit", "V"),
                   y_quantity=sensor.get("quantity", "speed"), rpm_per_y=sensor.get("rpm_per_unit"),
                   y_per_adc_volt=sensor.get("per_adc_volt"), y_min=sensor.get("min"), y_max=sensor.get("max"),
                   step_y=data.get("step", 1.0))
    except (TypeError, ValueError) as exc:
        raise ValueError(f"'rig': {exc}") from None


def rig_for_record(y_unit: str, u_min: float, u_max: float, u_unit: str = "V",
                   y_per_adc_volt: float | None = None) -> Rig:
    """A rig for a record whose output is not in CE110 tacho volts, from its units and range.

    Parameters
    ----------
    y_unit : str
        The output's canonical unit (``rpm``, ``rad/s``, ``degC``, ``%``).
    u_min, u_max : float
        Actuator range.
    u_unit : {"V", "%"}
        Actuator unit.
    y_per_adc_volt : float, optional
        Sensor units per ADC volt, if known.

    Returns
    -------
    Rig
        Its ``step_y`` is set later from the model (:func:`with_step_from_model`).
    """
    return Rig(name="custom", u_min=float(u_min), u_max=float(u_max), u_unit=u_unit, y_unit=y_unit,
               y_quantity=QUANTITY_OF_UNIT[y_unit] if y_unit != "V" else "voltage", rpm_per_y=_rpm_per(y_unit),
               y_per_adc_volt=y_per_adc_volt, y_min=None, y_max=None, step_y=1.0)


def with_step_from_model(rig: Rig, gain: float) -> Rig:
    """The rig with its scenario step set to a round tenth of what the actuator can move the output.

    The CE110 keeps its 1 V (200 RPM) step. Elsewhere the step is the largest 1-2-5 value not above
    |K|·(u_max − u_min)/10, so the ``profile`` scenario (twice the step) stays well inside reach.

    Parameters
    ----------
    rig : Rig
        The rig.
    gain : float
        The model's K in the rig's units.

    Returns
    -------
    Rig
    """
    if rig.is_ce110 or not (math.isfinite(gain) and gain != 0):
        return rig
    return replace(rig, step_y=nice_step(abs(gain) * (rig.u_max - rig.u_min) / 10.0))


def controller_scaled(controller: _C, factor: float) -> _C:
    """The same control law for an output measured in units ``factor`` times smaller.

    A controller acting on y' = y/factor acts on y as ``controller_scaled(c, 1/factor)`` does:
    the PID's three gains are multiplied by ``factor`` (its integral, clamp and tracking are in
    command units and do not change), a PIDNN's ``y_scale_v`` is divided by it. So the design
    frame's controller (``Rig.design_scale``) and the file's, in the rig's units, are one law.

    Parameters
    ----------
    controller : object on the step contract
        A ``PidController``, or a controller with a ``y_scale_v`` field (the PIDNN).
    factor : float
        > 0: multiply the gains by it.

    Returns
    -------
    object
        The scaled controller (``controller`` itself when ``factor`` is 1).

    Raises
    ------
    ValueError
        A controller kind with neither gains nor an output scale.
    """
    if factor == 1.0:
        return controller
    if not (math.isfinite(factor) and factor > 0):
        raise ValueError(f"scale factor must be positive and finite, got {factor!r}")
    c: Any = controller
    if callable(getattr(c, "scaled", None)):  # a kind whose other parameters act on y too (the path PID's taps)
        return c.scaled(factor)
    if hasattr(c, "__dataclass_fields__") and all(hasattr(c, f) for f in ("kp", "ki_per_s", "kd_s")):
        return replace(c, kp=c.kp * factor, ki_per_s=c.ki_per_s * factor, kd_s=c.kd_s * factor)
    if hasattr(c, "__dataclass_fields__") and hasattr(c, "y_scale_v"):
        return replace(c, y_scale_v=c.y_scale_v / factor)
    raise ValueError(f"a {type(controller).__name__} cannot be rescaled to another output unit")


_ERROR_INTEGRALS = {"iae": 1, "itae": 1, "ise": 2}  # the power of the output scale in each


def metrics_in_rig_units(segments: list, rig: Rig) -> list:
    """Segment metrics (``servotune.design.metrics`` dicts, in the design frame's RPM) in the rig's unit.

    The CE110's are returned as they are. Elsewhere every ``*_rpm`` key becomes ``*_y`` in
    ``rig.y_unit`` (``steady_state_error_rpm`` → ``steady_state_error_y``), since an RPM of the
    CE110 tacho is no unit of a heater or an encoder; the error integrals ``iae``, ``itae`` (in
    y·s) and ``ise`` (y²·s) are rescaled too.

    Parameters
    ----------
    segments : list of dict
        Segment metrics.
    rig : Rig
        The rig.

    Returns
    -------
    list of dict
    """
    if rig.is_ce110 or rig.y_unit == "V":
        return segments
    out = []
    for seg in segments:
        item: JsonObject = {}
        for key, value in seg.items():
            if key.endswith("_rpm"):
                item[key[:-4] + "_y"] = rig.from_design_rpm(value)
            elif key in _ERROR_INTEGRALS and value is not None:
                item[key] = value * rig.design_scale() ** _ERROR_INTEGRALS[key]
            else:
                item[key] = value
        item["y_unit"] = rig.y_unit
        out.append(item)
    return out


@dataclass(frozen=True)
class ScaledSignals:
    """A scenario (or measured schedule) with its set-point multiplied by ``factor``: the design
    frame's tacho volts into the rig's unit (``simulate_closed_loop`` reads it as a scenario)."""

    scenario: ScenarioSignals
    factor: float

    def time_s(self, sample_time_s: float):
        """The scenario's sample instants [s]."""
        return self.scenario.time_s(sample_time_s)

    def reference_v(self, sample_time_s: float):
        """The set-point in the rig's unit."""
        return self.scenario.reference_v(sample_time_s) * self.factor

    def load_v(self, sample_time_s: float):
        """The input-referred load [command units], unchanged."""
        return self.scenario.load_v(sample_time_s)
