"""Loading step-response records from CSV: time [s], input [V], output [V or RPM].

What real files look like, and what is accepted:

* separators ``,`` ``;`` tab (or runs of spaces); a decimal comma when the separator is not ``,``;
* comment lines starting with ``#``, ``%`` or ``//`` anywhere; blank lines;
* an optional header row, and an optional units row under it (``s; V; RPM``);
* columns chosen by name or 0-based index, else detected from common header names (``t``, ``time``,
  ``Time (s)``, ``u``, ``input``, ``Voltage (V)``, ``y``, ``speed``, ``Speed (RPM)`` …), else the
  first three columns; extra columns (a runtime log's ``r``, ``late``, ``cycle_ms``) are ignored;
* output in RPM converted to tacho volts by ``rpm_per_volt`` (the CE110's 200 RPM/V is used, with a
  note, when the header or units row says RPM and no factor is given).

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
from servotune.sysid.columns import _UNIT_TOKENS, resolve_columns  # noqa: F401  (_UNIT_TOKENS: kept importable here)
from servotune.sysid.columns import NAMES as _NAMES  # noqa: F401  (the names moved to sysid.columns)
from servotune.sysid.columns import normalise as _normalise  # noqa: F401

MIN_SAMPLES = 20
# A CE110 record is kilobytes; 64 MiB is about two million rows. Reading is bounded so /dev/zero
# or a disk image given by mistake ends in a message, not in an exhausted memory.
MAX_CSV_BYTES = 64 * 1024 * 1024
RAD_PER_S_TO_RPM = 60.0 / (2.0 * math.pi)
# Units a units row (or a header's bracket) may give, per role, and the factor to s / V / RPM.
_TIME_UNITS = {"s": 1.0, "sec": 1.0, "secs": 1.0, "second": 1.0, "seconds": 1.0, "ms": 1e-3, "msec": 1e-3,
               "us": 1e-6, "usec": 1e-6, "min": 60.0, "h": 3600.0, "hr": 3600.0, "hour": 3600.0, "hours": 3600.0}
_VOLT_UNITS = {"v": 1.0, "volt": 1.0, "volts": 1.0, "mv": 1e-3}
_SPEED_UNITS = {"rpm": 1.0, "1/min": 1.0, "u/min": 1.0, "rad/s": RAD_PER_S_TO_RPM, "rad s": RAD_PER_S_TO_RPM,
                "rad/sec": RAD_PER_S_TO_RPM}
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
    """

    t_s: np.ndarray
    u_v: np.ndarray
    y_v: np.ndarray
    source: str
    columns: dict
    rpm_per_volt: float | None
    notes: tuple = ()

    @property
    def n_samples(self) -> int:
        return int(self.t_s.size)


def _says_rpm(*texts: str) -> bool:
    return any(re.search(r"\brpm\b|1/min|u/min", (t or "").lower()) for t in texts)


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
                  output: str | None = None, rpm_per_volt: float | None = None) -> StepRecord:
    """Read and validate a step-response CSV file.

    Parameters
    ----------
    path : path-like
        The CSV file.
    time, input, output : str, optional
        Column names, or 0-based indices given as text (``"2"``); detected when omitted.
    rpm_per_volt : float, optional
        Divide the output by this (the output column is in RPM); the CE110 tacho is 200 RPM/V.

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
    return parse_step_csv(text, str(path), time=time, input=input, output=output, rpm_per_volt=rpm_per_volt)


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


def _unit_text(unit_cell: str, header_name: str) -> tuple[str, str]:
    """(unit, where it came from): the units row's cell, else the bracket of the header name."""
    cell = (unit_cell or "").strip().strip('"').strip()
    if cell:
        where = "units row"
    else:
        match = re.search(r"[\(\[\{]\s*([^\)\]\}]*)\s*[\)\]\}]", header_name or "")
        cell, where = (match.group(1).strip(), "header") if match else ("", "")
    cell = cell.lower().replace("µ", "u").replace("μ", "u").replace("°", "deg").replace(" ", "")
    return cell.replace("rads", "rad/s") if cell == "rads" else cell, where


def _unit_factors(source: str, header: list | None, units: list, chosen: dict, label: dict,
                  rpm_per_volt_given: bool) -> tuple[dict, str | None, list]:
    """Scale factors to s and V per role, the output's speed unit (``"rpm"`` after scaling) or None,
    and notes. A unit the units row states and we do not know is refused; a header bracket we do
    not know (``Time (since start)``) is ignored."""
    factors, notes, speed = {"time": 1.0, "input": 1.0, "output": 1.0}, [], None
    tables = {"time": _TIME_UNITS, "input": _VOLT_UNITS, "output": {**_VOLT_UNITS, **_SPEED_UNITS}}
    for role, idx in chosen.items():
        unit, where = _unit_text(units[idx], header[idx] if header else "")
        if not unit:
            continue
        table = tables[role]
        if unit not in table:
            if where == "header":
                continue
            accepted = {"time": "s, ms, us, min, h", "input": "V, mV", "output": "V, mV, RPM, rad/s"}[role]
            raise InputError(f"{source}: the units row gives {unit!r} for the {role} column {label[role]!r}; "
                             f"accepted units are {accepted}")
        factors[role] = table[unit]
        if role == "output" and unit in _SPEED_UNITS:
            speed = "rpm"
            if unit.startswith("rad") and not rpm_per_volt_given:
                notes.append(f"output column {label['output']!r} is in rad/s: converted to RPM (× 60/2π)")
        elif factors[role] != 1.0:
            notes.append(f"{role} column {label[role]!r} is in {unit} ({where}): converted to "
                         f"{'s' if role == 'time' else 'V'}")
    return factors, speed, notes


def time_unit_factor(source: str, label: str, stated: str, name: str) -> tuple[float, list]:
    """The factor to seconds of a time column whose unit is ``stated`` (a TDMS ``unit_string``, a .mat
    field) or, failing that, in the bracket of its ``name`` (``Time (h)``); and the note to print.

    Parameters
    ----------
    source, label : str
        The file and the column, for messages.
    stated : str
        The unit its file gives (empty: none).
    name : str
        Its name (a bracket in it may give the unit).

    Returns
    -------
    (float, list of str)
        1.0 and no note when no unit is given (seconds).

    Raises
    ------
    InputError
        A stated unit that is not a time unit (a bracket that is not one, ``Time (since start)``, is ignored).
    """
    unit, where = _unit_text(stated, name)
    if where == "units row":
        where = "its unit property"
    if not unit:
        return 1.0, []
    if unit not in _TIME_UNITS:
        if where == "header":
            return 1.0, []
        raise InputError(f"{source}: the time column {label!r} gives its unit as {unit!r}; accepted units are "
                         "s, ms, us, min, h")
    factor = _TIME_UNITS[unit]
    return factor, ([] if factor == 1.0 else [f"time column {label!r} is in {unit} ({where}): converted to s"])


def parse_step_csv(text: str, source: str = "<csv>", time: str | None = None, input: str | None = None,
                   output: str | None = None, rpm_per_volt: float | None = None) -> StepRecord:
    """Parse CSV ``text``; same contract as ``read_step_csv`` (``source`` names it in errors)."""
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
    n_cols = cells.shape[1]

    def numeric_row(row) -> bool:
        return all(_to_float(c, decimal) is not None for c in row if str(c).strip() != "")

    header = None
    units = [""] * n_cols
    first = 0
    if not numeric_row(cells[0]):
        header = [str(c).strip().strip('"').strip() for c in cells[0]]
        first = 1
        if cells.shape[0] > 1 and all(_to_float(c, decimal) is None for c in cells[1] if str(c).strip() != "") \
                and any(str(c).strip() != "" for c in cells[1]):
            units = [str(c).strip() for c in cells[1]]
            first = 2
    if n_cols < 3:
        raise InputError(f"{source}: found {n_cols} column{'s' if n_cols != 1 else ''} "
                         f"(separator {_sep_name(sep)}); need time, input and output")
    data = cells[first:]
    rows = numbers[first:]

    chosen, column_notes = resolve_columns(
        source, header, n_cols, {"time": time, "input": input, "output": output},
        values=lambda i: np.array([_to_float(c, decimal) for c in data[:, i]], dtype=float))
    label = {role: (header[idx] if header and header[idx] else str(idx)) for role, idx in chosen.items()}

    values = {}
    for role, idx in chosen.items():
        column = np.empty(len(data))
        for k, cell in enumerate(data[:, idx]):
            v = _to_float(cell, decimal)
            if v is None:
                shown = "" if cell is None or (isinstance(cell, float) and math.isnan(cell)) else str(cell).strip()
                what = "empty cell" if shown == "" else f"non-numeric value {shown[:40]!r}"
                raise InputError(f"{source}: line {rows[k]}, column {label[role]!r}: {what}")
            if not math.isfinite(v):
                raise InputError(f"{source}: line {rows[k]}, column {label[role]!r}: {v} is not a finite number")
            column[k] = v
        values[role] = column

    factors, speed_unit, unit_notes = _unit_factors(source, header, units, chosen, label, rpm_per_volt is not None)
    t, u, y = values["time"] * factors["time"], values["input"] * factors["input"], values["output"] * factors["output"]
    in_rpm = speed_unit == "rpm" or (not units[chosen["output"]].strip()  # the units row, when given, decides
                                     and _says_rpm(header[chosen["output"]] if header else ""))
    return checked_step_record(source, t, u, y, label, rpm_per_volt, in_rpm,
                               list(column_notes) + list(unit_notes),
                               where=lambda k: f"line {rows[k]}", what="column ")


def checked_step_record(source: str, t, u, y, label: dict, rpm_per_volt, in_rpm: bool, notes: list,
                        where=lambda k: f"sample {k}", what: str = "") -> StepRecord:
    """The checks every step record passes, whatever file it came from, and the record.

    Parameters
    ----------
    source : str
        The file, for messages.
    t, u, y : numpy.ndarray
        Time [s], input [V] and output (tacho V, or RPM when ``in_rpm`` or ``rpm_per_volt``).
    label : dict
        Role -> column name, for messages.
    rpm_per_volt : float or None
        The user's factor; None to convert with the CE110's when ``in_rpm``.
    in_rpm : bool
        The file says the output is in RPM.
    notes : list of str
        Notes so far; the conversion note is added.
    where : callable
        Sample index -> where it is in the file ("line 12", "sample 11").
    what : str
        Word before a column name in messages ("column " for CSV).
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
    factor = rpm_per_volt
    if factor is not None:
        if not (isinstance(factor, (int, float)) and math.isfinite(factor) and factor > 0):
            raise InputError(f"--rpm-per-volt must be a positive number, got {factor!r}")
    elif in_rpm:
        factor = RPM_PER_VOLT
        notes.append(f"output {what}{label['output']!r} is in RPM: converted with the CE110 tacho's "
                     f"{RPM_PER_VOLT:g} RPM/V (give --rpm-per-volt to use another factor)")
    if factor is not None:
        y = y / float(factor)
    if np.all(u == u[0]):
        raise InputError(f"{source}: input {what}{label['input']!r} never changes; "
                         "a step (or any input change) is needed to identify a model")
    if np.all(y == y[0]):
        raise InputError(f"{source}: output {what}{label['output']!r} is constant; the plant did not respond")
    return StepRecord(t_s=np.asarray(t, dtype=float), u_v=np.asarray(u, dtype=float),
                      y_v=np.asarray(y, dtype=float), source=source, columns=label,
                      rpm_per_volt=float(factor) if factor is not None else None, notes=tuple(notes))


def _sep_name(sep: str) -> str:
    return {"\t": "tab", ";": "';'", ",": "','"}.get(sep, "whitespace")
