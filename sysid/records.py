"""Records in any of the formats a rig is logged in: CSV, MATLAB/Simulink .mat, NI TDMS.

The format is decided by the file's content (a TDMS lead-in ``TDSm``, a MATLAB 5 header, an
HDF5 signature), and by its extension only when the content says nothing (a MATLAB v4 file has
no header). Every format becomes a ``Table`` of named numeric columns; ``select`` picks the
columns of each role with ``servotune.sysid.columns`` (the same options, synonyms and notes for all
formats), and ``read_step_record`` gives the ``StepRecord`` identification needs. CSV step
records still go through ``servotune.sysid.csvload`` unchanged, so CSV behaviour does not depend on this
module.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from servotune.kernel.errors import InputError
from servotune.sysid.columns import resolve_columns
from servotune.sysid.csvload import StepRecord, _text_unit, checked_step_record, read_step_csv
from servotune.sysid.csvtable import read_csv_table
from servotune.sysid.matload import read_mat_table
from servotune.sysid.table import Table
from servotune.sysid.tdmsload import read_tdms_table

FORMATS = ("csv", "mat", "tdms")


def file_format(path: str | os.PathLike) -> str:
    """``csv``, ``mat`` or ``tdms`` from the content (and the extension); ``mat73`` for HDF5 .mat."""
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: no such file")
    if path.is_dir():
        raise InputError(f"{path}: is a folder, not a record file")
    if path.is_fifo() or path.is_socket():  # a FIFO would block the open until a writer came
        raise InputError(f"{path}: is a pipe or a socket, not a file; give a file saved on disk")
    try:
        with path.open("rb") as fh:
            head = fh.read(520)
    except OSError as exc:
        raise InputError(f"{path}: cannot read ({exc.strerror})") from None
    if head[:4] == b"TDSm":
        return "tdms"
    if head.startswith(b"MATLAB 7.3") or head[512:520] == b"\x89HDF\r\n\x1a\n" or head[:8] == b"\x89HDF\r\n\x1a\n":
        return "mat73"
    if head.startswith(b"MATLAB 5.0") or head.startswith(b"MATLAB 7"):
        return "mat"
    suffix = path.suffix.lower()
    if suffix == ".mat" and b"\x00" in head:
        return "mat"  # v4 files have no header; the NUL bytes say it is not text
    if suffix == ".tdms":
        raise InputError(f"{path}: not a TDMS file (no 'TDSm' lead-in); is it a .tdms_index or a renamed file?")
    return "csv"


def read_table(path: str | os.PathLike) -> Table:
    """Every numeric column of a CSV, .mat or TDMS file as a ``Table``."""
    kind = file_format(path)
    if kind == "mat73":
        raise InputError(f"{path}: a MATLAB v7.3 (HDF5) .mat file, which is not read; in MATLAB save it "
                         "as version 7: save('file.mat', ..., '-v7')")
    if kind == "mat":
        return read_mat_table(path)
    if kind == "tdms":
        return read_tdms_table(path)
    return read_csv_table(path)


def select(table: Table, given: dict) -> tuple[dict, dict, list]:
    """Pick one column per role of ``given`` (role → option or None).

    Returns ``({role: values}, {role: column name}, notes)``; the columns have one length.
    """
    if not table.columns:
        raise InputError(f"{table.source}: no numeric columns or variables found")
    chosen, notes = resolve_columns(table.source, list(table.names), len(table.names), given,
                                    values=lambda i: table.columns[i], detect_names=list(table.detect_names))
    lengths = {role: table.columns[i].size for role, i in chosen.items()}
    if len(set(lengths.values())) > 1:
        listed = ", ".join(f"{role} {table.names[chosen[role]]!r}: {n}" for role, n in lengths.items())
        raise InputError(f"{table.source}: the chosen columns differ in length ({listed} samples); they must "
                         "be on one time base (resample, or log them at one sample time)")
    return ({role: table.columns[i] for role, i in chosen.items()},
            {role: table.names[i] for role, i in chosen.items()}, list(table.notes) + notes)


def read_step_record(path: str | os.PathLike, time: str | None = None, input: str | None = None,
                     output: str | None = None, rpm_per_volt: float | None = None,
                     keep_units: bool | None = None) -> StepRecord:
    """A validated step record from a CSV, .mat or TDMS file (the format from its content).

    Parameters
    ----------
    path : path-like
        The record.
    time, input, output : str, optional
        Column names (CSV header, .mat variable or ``struct.field``, TDMS ``group/channel``) or
        0-based indices given as text; detected when omitted.
    rpm_per_volt : float, optional
        Divide the output by this (it is in RPM).
    keep_units : bool, optional
        Keep a speed output in its own unit (``servotune.sysid.csvload.checked_step_record``).

    Returns
    -------
    StepRecord

    Raises
    ------
    InputError
        Unreadable file or column, and every check of ``servotune.sysid.csvload.read_step_csv``.
    """
    if file_format(path) == "csv":
        return read_step_csv(path, time=time, input=input, output=output, rpm_per_volt=rpm_per_volt,
                             keep_units=keep_units)
    table = read_table(path)
    values, label, notes = select(table, {"time": time, "input": input, "output": output})
    source = table.source
    for role, v in values.items():
        bad = np.flatnonzero(~np.isfinite(v))
        if bad.size:
            raise InputError(f"{source}: {label[role]!r}, sample {int(bad[0])}: {v[bad[0]]} is not a finite number")
    units = {role: _text_unit(table.units[table.names.index(label[role])]) or _text_unit(label[role])
             for role in values}
    # The time unit wherever the file states it (a TDMS channel's unit_string, a name's bracket).
    t, t_unit = values["time"], units["time"]
    stated = table.units[table.names.index(label["time"])]
    if t_unit is not None and t_unit.quantity == "time":
        if t_unit.factor != 1.0:
            t = t * t_unit.factor
            notes = [*notes, f"time column {label['time']!r} is in {t_unit.symbol}: converted to s"]
    elif stated.strip():  # the file states a unit, and it is none of time's
        raise InputError(f"{source}: the time column {label['time']!r} gives its unit as {stated!r}; accepted "
                         "units are s, ms, us, min, h")
    y, y_unit = values["output"], None
    if units["output"] is not None and units["output"].quantity == "voltage":
        y = y * units["output"].factor
    elif units["output"] is not None and units["output"].quantity != "time":
        y_unit = units["output"].symbol
    u_unit = "%" if units["input"] is not None and units["input"].quantity == "percent" else "V"
    guessed = tuple(role for role in values if any(f"{role} = column" in n for n in notes))
    return checked_step_record(source, t, values["input"], y, label, rpm_per_volt,
                               False, notes, y_unit=y_unit, u_unit=u_unit, keep_units=keep_units, guessed=guessed)
