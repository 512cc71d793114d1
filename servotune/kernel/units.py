"""One parser for units: in column names, in a units row, and in command-line options (numpy-free).

Every loader and command reads a unit through :func:`parse_unit` (a unit's text: ``rpm``,
``°C``, ``degC``, ``rad/s``, ``%``, ``ms``, ``mV``) or :func:`unit_in_name` (a column name:
``speed_rpm``, ``Speed (RPM)``, ``T1 [°C]``, ``Geschwindigkeit_rpm``), so that ``identify``,
``validate`` and the rest see the same unit in the same header.

A :class:`Unit` has a quantity (``time``, ``voltage``, ``speed``, ``temperature``, ``percent``),
a canonical symbol (``s``, ``V``, ``rpm``, ``degC``, ``%``) and the factor that converts a value
in it to its quantity's reference (seconds, volts, RPM, °C, percent). Temperatures in kelvin or
°F are offsets as well as scales; only °C is accepted, and the message says so.
"""

from __future__ import annotations

import math
import re
import unicodedata
from dataclasses import dataclass

__all__ = ["QUANTITIES", "Unit", "parse_unit", "time_scale_to_s", "unit_in_name"]

QUANTITIES = ("time", "voltage", "speed", "temperature", "percent")
RAD_PER_S_TO_RPM = 60.0 / (2.0 * math.pi)

# normalised text -> (quantity, canonical symbol, factor to the quantity's reference unit)
_TABLE: dict[str, tuple[str, str, float]] = {}


def _add(quantity: str, symbol: str, factor: float, *spellings: str) -> None:
    for text in spellings:
        _TABLE[text] = (quantity, symbol, factor)


_add("time", "s", 1.0, "s", "sec", "secs", "second", "seconds", "sek", "sekunden", "segundos", "secondes")
_add("time", "ms", 1e-3, "ms", "msec", "msecs", "millisecond", "milliseconds")
_add("time", "us", 1e-6, "us", "usec", "microsecond", "microseconds")
_add("time", "min", 60.0, "min", "mins", "minute", "minutes")
_add("time", "h", 3600.0, "h", "hr", "hrs", "hour", "hours", "std")
_add("voltage", "V", 1.0, "v", "volt", "volts", "vdc")
_add("voltage", "mV", 1e-3, "mv", "millivolt", "millivolts")
_add("speed", "rpm", 1.0, "rpm", "1/min", "u/min", "rev/min", "r/min", "min-1", "min^-1", "upm")
_add("speed", "rad/s", RAD_PER_S_TO_RPM, "rad/s", "rad/sec", "rads", "rad s", "rad/s", "rad*s^-1")
_add("speed", "rps", 60.0, "rps", "rev/s")
_add("temperature", "degC", 1.0, "degc", "deg c", "c", "celsius", "oc")
_add("percent", "%", 1.0, "%", "percent", "pct", "prozent")

# Units refused with a reason rather than an "unknown unit".
_REFUSED = {"k": "kelvin", "kelvin": "kelvin", "degf": "°F", "f": "°F", "fahrenheit": "°F"}


@dataclass(frozen=True)
class Unit:
    """A parsed unit.

    Attributes
    ----------
    quantity : str
        One of ``QUANTITIES``.
    symbol : str
        Canonical spelling (``s``, ``ms``, ``V``, ``mV``, ``rpm``, ``rad/s``, ``degC``, ``%``).
    factor : float
        Multiply a value in this unit by it to get the quantity's reference unit (s, V, RPM, °C, %).
    """

    quantity: str
    symbol: str
    factor: float

    def __post_init__(self) -> None:
        if self.quantity not in QUANTITIES:
            raise ValueError(f"quantity must be one of {QUANTITIES}, got {self.quantity!r}")
        if not (math.isfinite(self.factor) and self.factor > 0):
            raise ValueError(f"factor must be a positive finite number, got {self.factor!r}")


def _normal(text: str) -> str:
    text = unicodedata.normalize("NFKC", str(text)).strip().strip('"').strip("'").strip()
    text = text.replace("µ", "u").replace("μ", "u").replace("°", "deg ").replace("º", "deg ")
    text = text.lower().replace("⁻¹", "^-1")
    text = re.sub(r"\s+", " ", text).strip()
    text = re.sub(r"\s*/\s*", "/", text)
    if text.startswith("deg ") or text == "deg":
        text = "deg" + text[4:] if text.startswith("deg ") else text
        text = text.replace(" ", "")  # "deg" alone stays: it may be an angle
    return text


def parse_unit(text: str) -> Unit | None:
    """The unit a text names, None when it names none we know.

    Parameters
    ----------
    text : str
        ``rpm``, ``RPM``, ``U/min``, ``rad/s``, ``°C``, ``degC``, ``%``, ``V``, ``mV``, ``s``,
        ``ms``, ``min``, ``h`` … (case, spaces and the degree sign's spelling ignored).

    Returns
    -------
    Unit or None

    Raises
    ------
    ValueError
        A temperature unit that is not °C (kelvin, °F): a scale with an offset, converted nowhere.
    """
    if text is None:
        return None
    key = _normal(text)
    if not key:
        return None
    if key in _REFUSED:
        raise ValueError(f"{text!r} is a temperature in {_REFUSED[key]}; give it in °C (degC)")
    hit = _TABLE.get(key)
    return Unit(*hit) if hit else None


def time_scale_to_s(text: str) -> float:
    """Seconds per unit of a time unit (``s`` 1, ``ms`` 1e-3, ``min`` 60, ``h`` 3600).

    Parameters
    ----------
    text : str
        The unit.

    Returns
    -------
    float

    Raises
    ------
    ValueError
        Not a time unit.
    """
    unit = parse_unit(text)
    if unit is None or unit.quantity != "time":
        raise ValueError(f"{text!r} is not a time unit (s, ms, us, min, h)")
    return unit.factor


# A unit in brackets anywhere: ``Speed (RPM)``, ``T1 [°C]``, ``u {V}``.
_BRACKET = re.compile(r"[\(\[\{]\s*([^\)\]\}]*?)\s*[\)\]\}]")
# A unit as the last token after ``_`` or a space: ``speed_rpm``, ``Geschwindigkeit_rpm``, ``temp degC``.
_SUFFIX = re.compile(r"(?:[_\s]|^)(rpm|rad_?s|rad/s|degc|deg_c|°c|ms|mv|v|s|pct|percent|%|min|h)\s*$", re.IGNORECASE)


def unit_in_name(name: str) -> Unit | None:
    """The unit a column name states, in brackets or as a ``_unit`` suffix; None if none.

    Parameters
    ----------
    name : str
        A column name (``Speed (RPM)``, ``speed_rpm``, ``T1 [°C]``, ``Q1 (%)``, ``t_ms``).

    Returns
    -------
    Unit or None
        An unknown bracket (``Time (since start)``) or a refused one (``[K]``) gives None: a name
        is a weak statement, unlike a units row.
    """
    if not name:
        return None
    text = str(name)
    for bracket in _BRACKET.finditer(text):
        try:
            unit = parse_unit(bracket.group(1))
        except ValueError:
            return None
        if unit is not None:
            return unit
    bare = _BRACKET.sub(" ", text).strip()
    match = _SUFFIX.search(bare)
    if match and match.start(1) > 0:  # a bare "s" or "V" is a name, not a unit
        token = match.group(1).lower().replace("_", "/" if "rad" in match.group(1).lower() else " ")
        try:
            return parse_unit(token)
        except ValueError:
            return None
    return None
