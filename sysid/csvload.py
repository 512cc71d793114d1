"""Loading step-response records from CSV: time [s], input [V], output [V or RPM].

What real files look like, and what is accepted:

* separators ``,`` ``;`` tab (or runs of spaces); a decimal comma when the separator is not ``,``;
* comment lines starting with ``#``, ``%`` or ``//`` anywhere; blank lines;
* an optional header row, and an optional units row under it (``s; V; RPM``);
* columns chosen by name or 0-based index, else detected from common header names (``t``, ``time``,
  ``Time (s)``, ``u``, ``input``, ``Voltage (V)``, ``y``, ``speed``, ``Speed (RPM)`` …), else the
  first three columns; extra columns (a runtime log's ``r``, ``late``, ``cycle_ms``) are ignored;
* units from the units row, else the header (``Speed (RPM)``, ``speed_rpm``, ``T1 [°C]``), read by
  the one parser ``servotune.kernel.units``: time s/ms/us/min/h, input V/mV/%, output
  V/mV/RPM/rad/s/°C/%;
* output in RPM converted to tacho volts by ``rpm_per_volt`` (the CE110's 200 RPM/V is used, with a
  note, when the header or units row says RPM and no factor is given), unless the record cannot be
  a CE110's (beyond its ±10 V) or ``keep_units`` says so: then it stays in its unit, as °C and %
  always do.

Everything a user can get wrong raises ``InputError`` with the file, row and column concerned.
"""

from __future__ import annotations

import io
import math
import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from servotune.kernel.errors import InputError
from servotune.kernel.model import RPM_PER_VOLT
from servotune.kernel.units import Unit, parse_unit, unit_in_name
from servotune.sysid.columns import _UNIT_TOKENS, resolve_columns  # noqa: F401  (_UNIT_TOKENS: kept importable here)
from servotune.sysid.columns import NAMES as _NAMES  # noqa: F401  (the names moved to sysid.columns)
from servotune.sysid.columns import normalise as _normalise  # noqa: F401

MIN_SAMPLES = 20
# A CE110 record is kilobytes; 64 MiB is about two million rows. Reading is bounded so /dev/zero
# or a disk image given by mistake ends in a message, not in an exhausted memory.
MAX_CSV_BYTES = 64 * 1024 * 1024
RAD_PER_S_TO_RPM = 60.0 / (2.0 * math.pi)
# Output units kept as they are when the rig is not the CE110 (K then is in them per input unit).
NATIVE_OUTPUT_UNITS = ("rpm", "rad/s", "degC", "%")
# A CE110 tacho read at 200 RPM/V through the ±10 V converter cannot log more than 2000 RPM.
CE110_ADC_RANGE_V = 10.0
_COMMENT_PREFIXES = ("#", "%", "//")


@dataclass(frozen=True)
class StepRecord:
    """A validated record: increasing times, input and output, all finite.

    Attributes
    ----------
    t_s, u_v, y_v : numpy.ndarray
        Time [s], input [V], output [V] (converted from RPM when asked).
    source : str
        Where it came from (file name).
    columns : dict
        Which column was used for ``time``, ``input``, ``output`` (header name or index).
    rpm_per_volt : float or None
        The conversion applied to the output, if any.
    notes : tuple of str
        Decisions the loader took that a user should know about (shown as warnings).
    y_unit : str
        The unit of ``y_v``: ``V`` (converter volts: the CE110 tacho, RPM converted at 200 RPM/V),
        or the record's own ``rpm``, ``rad/s``, ``degC``, ``%`` when kept (``keep_units``).
    u_unit : str
        The unit of ``u_v``: ``V``, or ``%`` for a duty cycle or heater power.
    guessed : tuple of str
        The roles taken by position (no option, no recognised name).
    """

    t_s: np.ndarray
    u_v: np.ndarray
    y_v: np.ndarray
    source: str
    columns: dict
    rpm_per_volt: float | None
    notes: tuple = ()
    y_unit: str = "V"
    u_unit: str = "V"
    guessed: tuple = ()

    @property
    def n_samples(self) -> int:
        return int(self.t_s.size)


def _says_rpm(*texts: str) -> bool:
    """A name or unit text states RPM (``speed_rpm``, ``Speed (RPM)``, ``U/min``): the one units parser."""
    return any(getattr(_text_unit(t), "symbol", None) == "rpm" for t in texts)


def _text_unit(text: str | None) -> Unit | None:
    """The unit a units cell (``rpm``) or a column name (``Geschwindigkeit_rpm``) states."""
    if not text:
        return None
    try:
        unit = parse_unit(text)
    except ValueError:
        unit = None
    return unit if unit is not None else unit_in_name(text)


def _is_number(cell: str) -> bool:
    try:
        float(cell)
    except ValueError:
        return False
    return True


def _clean_lines(text: str) -> tuple[list[str], list[int]]:
    lines, numbers = [], []
    for number, line in enumerate(text.splitlines(), start=1):
        stripped = line.strip()
        if not stripped or stripped.startswith(_COMMENT_PREFIXES):
            continue
        lines.append(line.rstrip("\r\n"))
        numbers.append(number)
    return lines, numbers


def _detect_format(lines: list[str]) -> tuple[str, str]:
    """(separator, decimal) from the first rows."""
    sample = lines[:50]
    for sep in ("\t", ";", ","):
        counts = [line.count(sep) for line in sample]
        if min(counts) > 0 and max(counts) == min(counts):
            break
    else:
        # No consistent separator: the most frequent one, else runs of whitespace.
        totals = {sep: sum(line.count(sep) for line in sample) for sep in ("\t", ";", ",")}
        sep = max(totals, key=totals.__getitem__) if max(totals.values()) > 0 else r"\s+"
    decimal = "."
    if sep != ",":
        cells = [c.strip() for line in sample for c in (re.split(sep, line) if sep == r"\s+" else line.split(sep))]
        if any(re.fullmatch(r"[-+]?\d+,\d+([eE][-+]?\d+)?", c) for c in cells):
            decimal = ","
    return sep, decimal


def _to_float(cell, decimal: str) -> float | None:
    if cell is None or (isinstance(cell, float) and math.isnan(cell)):
        return None
    text = str(cell).strip().strip('"').strip()
    if decimal == ",":
        text = text.replace(",", ".")
    try:
        return float(text)
    except ValueError:
        return None


def read_step_csv(path: str | os.PathLike, time: str | None = None, input: str | None = None,
                  output: str | None = None, rpm_per_volt: float | None = None,
                  keep_units: bool | None = None) -> StepRecord:
    """Read and validate a step-response CSV file.

    Parameters
    ----------
    path : path-like
        The CSV file.
    time, input, output : str, optional
        Column names, or 0-based indices given as text (``"2"``); detected when omitted.
    rpm_per_volt : float, optional
        Divide the output by this (the output column is in RPM); the CE110 tacho is 200 RPM/V.
    keep_units : bool, optional
        Keep a speed output in its own unit rather than CE110 tacho volts (``checked_step_record``).

    Returns
    -------
    StepRecord

    Raises
    ------
    InputError
        Missing or empty file, fewer than three columns, unknown column, non-numeric or non-finite
        cells, time not increasing, fewer than 20 samples, input never changing, constant output.
    """
    text = read_csv_text(path, "a step record (cut it to the step, or decimate it)")
    return parse_step_csv(text, str(path), time=time, input=input, output=output, rpm_per_volt=rpm_per_volt,
                          keep_units=keep_units)


def read_csv_text(path: str | os.PathLike, too_large: str) -> str:
    """The decoded text of a CSV file, read bounded so /dev/zero or a disk image ends in a message.

    ``too_large`` finishes the message for a file over ``MAX_CSV_BYTES`` ("not …").
    """
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: no such file")
    if path.is_dir():
        raise InputError(f"{path}: is a folder, not a CSV file")
    if path.is_fifo() or path.is_socket():  # a FIFO would block the open until a writer came
        raise InputError(f"{path}: is a pipe or a socket, not a file; give a file saved on disk")
    try:
        with open(path, "rb") as fh:
            raw = fh.read(MAX_CSV_BYTES + 1)
    except OSError as exc:
        raise InputError(f"{path}: cannot read ({exc.strerror})") from None
    if len(raw) > MAX_CSV_BYTES:
        raise InputError(f"{path}: larger than {MAX_CSV_BYTES // 2**20} MiB; not {too_large}")
    return decode_csv_bytes(raw, str(path))


def decode_csv_bytes(raw: bytes, source: str = "<csv>") -> str:
    """Text of a CSV file: UTF-8 (with or without BOM), UTF-16 (Excel's "Unicode text"), else Latin-1.

    Raises ``InputError`` for binary data (NUL bytes that are not UTF-16).
    """
    if raw.startswith((b"\xff\xfe", b"\xfe\xff")):
        try:
            return raw.decode("utf-16")
        except UnicodeDecodeError:
            raise InputError(f"{source}: starts as UTF-16 but does not decode; re-save it as UTF-8 CSV") from None
    head = raw[:4096]
    if head and b"\x00" in head:
        # UTF-16 without a BOM: ASCII text has a NUL in every other byte.
        for codec, zeros in (("utf-16-le", head[1::2]), ("utf-16-be", head[0::2])):
            if len(zeros) and zeros.count(0) >= 0.9 * len(zeros):
                try:
                    return raw.decode(codec)
                except UnicodeDecodeError:
                    break
        raise InputError(f"{source}: not a text file (contains NUL bytes); give a CSV file "
                         "(if it is a spreadsheet, save it as CSV UTF-8)")
    try:
        return raw.decode("utf-8-sig")
    except UnicodeDecodeError:
        return raw.decode("latin-1")  # old Windows exports; every byte decodes


_ACCEPTED = {"time": "s, ms, us, min, h", "input": "V, mV, %",
             "output": "V, mV, RPM, rad/s, °C (degC), %"}
_ROLE_QUANTITIES = {"time": ("time",), "input": ("voltage", "percent"),
                    "output": ("voltage", "speed", "temperature", "percent")}


def _role_units(source: str, header: list | None, units: list, chosen: dict,
                label: dict) -> tuple[dict, list]:
    """The unit of each role's column (``servotune.kernel.units``), from the units row, else the
    header name (``Speed (RPM)``, ``speed_rpm``, ``T1 [°C]``); None where neither says.

    A unit the units row states and we do not know, or that does not fit the role, is refused;
    a header we cannot read as a unit (``Time (since start)``) is a name, and is ignored.
    """
    found: dict = {}
    for role, idx in chosen.items():
        cell = (units[idx] or "").strip().strip('"').strip()
        if cell:
            try:
                unit = parse_unit(cell)
            except ValueError as exc:
                raise InputError(f"{source}: the units row gives {cell!r} for the {role} column "
                                 f"{label[role]!r}: {exc}") from None
            if unit is None or unit.quantity not in _ROLE_QUANTITIES[role]:
                raise InputError(f"{source}: the units row gives {cell!r} for the {role} column {label[role]!r}; "
                                 f"accepted units are {_ACCEPTED[role]}")
            found[role] = unit
            continue
        unit = unit_in_name(header[idx]) if header else None
        found[role] = unit if unit is not None and unit.quantity in _ROLE_QUANTITIES[role] else None
    return found, []


def parse_step_csv(text: str, source: str = "<csv>", time: str | None = None, input: str | None = None,
                   output: str | None = None, rpm_per_volt: float | None = None,
                   keep_units: bool | None = None) -> StepRecord:
    """Parse CSV ``text``; same contract as ``read_step_csv`` (``source`` names it in errors)."""
    cells, numbers, sep, decimal = _csv_cells(text, source)
    header, units, first = _header_and_units(cells, decimal)
    n_cols = cells.shape[1]
    if n_cols < 3:
        raise InputError(f"{source}: found {n_cols} column{'s' if n_cols != 1 else ''} "
                         f"(separator {_sep_name(sep)}); need time, input and output")
    data = cells[first:]
    rows = numbers[first:]

    chosen, column_notes = resolve_columns(
        source, header, n_cols, {"time": time, "input": input, "output": output},
        values=lambda i: np.array([_to_float(c, decimal) for c in data[:, i]], dtype=float))
    label = {role: (header[idx] if header and header[idx] else str(idx)) for role, idx in chosen.items()}
    values = {role: _column(data[:, idx], decimal, source, label[role], rows) for role, idx in chosen.items()}
    found, unit_notes = _role_units(source, header, units, chosen, label)
    t, u, u_unit, y, y_unit = _in_units(values, found, label, unit_notes)
    guessed = tuple(role for role in chosen if any(f"{role} = column" in n for n in column_notes))
    return checked_step_record(source, t, u, y, label, rpm_per_volt, False,
                               list(column_notes) + list(unit_notes),
                               where=lambda k: f"line {rows[k]}", what="column ", y_unit=y_unit, u_unit=u_unit,
                               keep_units=keep_units, guessed=guessed)


def _csv_cells(text: str, source: str):
    """(cells, line numbers, separator, decimal mark) of CSV ``text``: every cell as text."""
    import pandas as pd  # heavy; only identification loads CSV

    if "\x00" in text:
        raise InputError(f"{source}: not a text file (contains NUL bytes); give a CSV file "
                         "(if it is a spreadsheet, save it as CSV UTF-8)")
    lines, numbers = _clean_lines(text)
    if not lines:
        raise InputError(f"{source}: empty file (no data rows)")
    sep, decimal = _detect_format(lines)
    try:
        table = pd.read_csv(io.StringIO("\n".join(lines)), sep=sep, header=None, dtype=str,
                            keep_default_na=False, skipinitialspace=True, skip_blank_lines=False,
                            engine="python" if sep == r"\s+" else "c")
    except pd.errors.ParserError as exc:
        detail = str(exc).strip().splitlines()[-1] if str(exc).strip() else "malformed rows"
        line_match = re.search(r"line (\d+)", detail)
        if line_match and int(line_match.group(1)) - 1 < len(numbers):
            detail = re.sub(r"line \d+", f"line {numbers[int(line_match.group(1)) - 1]}", detail)
        raise InputError(f"{source}: rows do not all have the same number of columns ({detail})") from None
    except (pd.errors.EmptyDataError, UnicodeError, ValueError) as exc:
        raise InputError(f"{source}: cannot parse as CSV ({exc})") from None
    cells = table.to_numpy(dtype=object)
    if cells.ndim != 2 or cells.shape[0] == 0:
        raise InputError(f"{source}: empty file (no data rows)")
    return cells, numbers, sep, decimal


def _header_and_units(cells, decimal: str) -> tuple[list | None, list, int]:
    """(header names or None, the units row or blanks, the first data row) of the cells."""
    def numeric_row(row) -> bool:
        return all(_to_float(c, decimal) is not None for c in row if str(c).strip() != "")

    header = None
    units = [""] * cells.shape[1]
    first = 0
    if not numeric_row(cells[0]):
        header = [str(c).strip().strip('"').strip() for c in cells[0]]
        first = 1
        if cells.shape[0] > 1 and all(_to_float(c, decimal) is None for c in cells[1] if str(c).strip() != "") \
                and any(str(c).strip() != "" for c in cells[1]):
            units = [str(c).strip() for c in cells[1]]
            first = 2
    return header, units, first


def _column(cells, decimal: str, source: str, label: str, rows: list) -> np.ndarray:
    """One column's numbers; an empty, non-numeric or non-finite cell is refused naming its line."""
    column = np.empty(len(cells))
    for k, cell in enumerate(cells):
        v = _to_float(cell, decimal)
        if v is None:
            shown = "" if cell is None or (isinstance(cell, float) and math.isnan(cell)) else str(cell).strip()
            what = "empty cell" if shown == "" else f"non-numeric value {shown[:40]!r}"
            raise InputError(f"{source}: line {rows[k]}, column {label!r}: {what}")
        if not math.isfinite(v):
            raise InputError(f"{source}: line {rows[k]}, column {label!r}: {v} is not a finite number")
        column[k] = v
    return column


def _in_units(values: dict, found: dict, label: dict, unit_notes: list):
    """(t [s], u, u_unit, y, y_unit or None) with the stated units applied; notes added to ``unit_notes``."""
    t = values["time"] * (found["time"].factor if found["time"] else 1.0)
    if found["time"] is not None and found["time"].factor != 1.0:
        unit_notes.append(f"time column {label['time']!r} is in {found['time'].symbol}: converted to s")
    u, u_unit = values["input"], "V"
    if found["input"] is not None:
        u_unit = "%" if found["input"].quantity == "percent" else "V"
        u = u * found["input"].factor
        if found["input"].factor != 1.0:
            unit_notes.append(f"input column {label['input']!r} is in {found['input'].symbol}: converted to V")
    y, y_unit = values["output"], None
    out = found["output"]
    if out is not None and out.quantity == "voltage":
        y = y * out.factor
        if out.factor != 1.0:
            unit_notes.append(f"output column {label['output']!r} is in {out.symbol}: converted to V")
    elif out is not None:
        y_unit = out.symbol
    return t, u, u_unit, y, y_unit


def checked_step_record(source: str, t, u, y, label: dict, rpm_per_volt, in_rpm: bool, notes: list,
                        where=lambda k: f"sample {k}", what: str = "", *, y_unit: str | None = None,
                        u_unit: str = "V", keep_units: bool | None = None, guessed: tuple = ()) -> StepRecord:
    """The checks every step record passes, whatever file it came from, and the record.

    Parameters
    ----------
    source : str
        The file, for messages.
    t, u, y : numpy.ndarray
        Time [s], input [V or %] and output (in ``y_unit``; tacho V when that is None, or RPM
        when ``in_rpm`` or ``rpm_per_volt``).
    label : dict
        Role -> column name, for messages.
    rpm_per_volt : float or None
        The user's factor; None to convert with the CE110's when the output is in RPM.
    in_rpm : bool
        The file says the output is in RPM (the same as ``y_unit="rpm"``).
    notes : list of str
        Notes so far; the conversion note is added.
    where : callable
        Sample index -> where it is in the file ("line 12", "sample 11").
    what : str
        Word before a column name in messages ("column " for CSV).
    y_unit : {None, "V", "rpm", "rad/s", "rps", "degC", "%"}
        The output's unit as the file states it (None: not stated, volts).
    u_unit : {"V", "%"}
        The input's unit.
    keep_units : bool or None
        Keep a speed output in its own unit (True), convert it to CE110 tacho volts (False), or
        decide (None): kept when the CE110's 200 RPM/V would put it beyond the ±10 V converter,
        or the input is beyond ±10 V, since then the record is not from a CE110.
    guessed : tuple of str
        Roles chosen by position, recorded for the swapped-columns check.

    Returns
    -------
    StepRecord
    """
    if t.size < MIN_SAMPLES:
        raise InputError(f"{source}: {t.size} samples; need at least {MIN_SAMPLES}")
    dt = np.diff(t)
    bad = np.flatnonzero(dt <= 0)
    if bad.size:
        k = int(bad[0]) + 1
        kind = "duplicated" if dt[bad[0]] == 0 else "decreasing"
        raise InputError(f"{source}: time {what}{label['time']!r} is {kind} at {where(k)} "
                         f"(t = {t[k]:g} after {t[k - 1]:g}); times must increase")
    notes = list(notes)
    if in_rpm and y_unit in (None, "V"):
        y_unit = "rpm"
    factor = rpm_per_volt
    if factor is not None:
        if not (isinstance(factor, (int, float)) and math.isfinite(factor) and factor > 0):
            raise InputError(f"--rpm-per-volt must be a positive number, got {factor!r}")
    out_unit = "V"
    if y_unit in ("rpm", "rad/s", "rps"):
        y, out_unit, factor = _speed_output(y, u, y_unit, u_unit, factor, keep_units, f"{what}{label['output']!r}",
                                            notes)
    elif y_unit in ("degC", "%"):
        out_unit = y_unit
        if factor is not None:
            raise InputError(f"--rpm-per-volt converts a speed; the output {what}{label['output']!r} is in "
                             f"{y_unit}")
    elif factor is not None:
        y = y / float(factor)  # the user says the unlabelled output is in RPM
    if np.all(u == u[0]):
        raise InputError(f"{source}: input {what}{label['input']!r} never changes; "
                         "a step (or any input change) is needed to identify a model")
    if np.all(y == y[0]):
        raise InputError(f"{source}: output {what}{label['output']!r} is constant; the plant did not respond")
    return StepRecord(t_s=np.asarray(t, dtype=float), u_v=np.asarray(u, dtype=float),
                      y_v=np.asarray(y, dtype=float), source=source, columns=label,
                      rpm_per_volt=float(factor) if factor is not None and out_unit == "V" else None,
                      notes=tuple(notes), y_unit=out_unit, u_unit=u_unit, guessed=tuple(guessed))


def _speed_output(y, u, y_unit: str, u_unit: str, factor, keep_units: bool | None, name: str,
                  notes: list) -> tuple[np.ndarray, str, float | None]:
    """(y, its unit, the RPM/V factor used) of a speed output: kept in its unit when ``keep_units``
    or when it cannot be a CE110's tacho, else converted to tacho volts; a note says which."""
    to_rpm = {"rpm": 1.0, "rad/s": 60.0 / (2.0 * math.pi), "rps": 60.0}[y_unit]
    y_rpm = y * to_rpm
    beyond = (factor is None and keep_units is None
              and (float(np.max(np.abs(y_rpm))) / RPM_PER_VOLT > CE110_ADC_RANGE_V
                   or float(np.max(np.abs(u))) > CE110_ADC_RANGE_V))
    if keep_units or beyond:
        out_unit = "rpm" if y_unit == "rps" else y_unit
        if beyond:
            notes.append(f"output {name} is in {y_unit}, and "
                         + (f"reaches {np.max(np.abs(y_rpm)):.4g} RPM, beyond the {CE110_ADC_RANGE_V:g} V a "
                            f"CE110 tacho gives at {RPM_PER_VOLT:g} RPM/V"
                            if float(np.max(np.abs(y_rpm))) / RPM_PER_VOLT > CE110_ADC_RANGE_V else
                            f"the input reaches {np.max(np.abs(u)):.4g} V, beyond the CE110's ±10 V")
                         + f": not a CE110, kept in {out_unit} (K in {out_unit}/{u_unit}; give "
                         "--rpm-per-volt to convert to tacho volts instead)")
        return (y_rpm if y_unit == "rps" else y), out_unit, factor
    if factor is None:
        factor = RPM_PER_VOLT
        notes.append(f"output {name} is in "
                     + ("RPM" if y_unit == "rpm" else f"{y_unit}: converted to RPM (× {to_rpm:.6g}), then")
                     + f"{': converted' if y_unit == 'rpm' else ''} with the CE110 tacho's "
                     f"{RPM_PER_VOLT:g} RPM/V (give --rpm-per-volt to use another factor, or --y-units "
                     f"{y_unit} to keep it)")
    return y_rpm / float(factor), "V", factor


def _sep_name(sep: str) -> str:
    return {"\t": "tab", ";": "';'", ",": "','"}.get(sep, "whitespace")
