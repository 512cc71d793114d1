"""A measured closed-loop record read for ``servotune validate``: time, set-point, command, speed.

The record is a ``servotune run`` log or any CSV, .mat or TDMS table with those four columns, one
sample per control cycle. A run log's final row (the 0 V shutdown write, flagged) is not a
control cycle and is dropped; set-point and speed in RPM are converted to tacho volts. This is
the application layer: it reads the runtime's log flags and the identification layer's tables.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from servotune.kernel.units import parse_unit

__all__ = ["ClosedLoopRecord", "read_closed_loop_record"]


@dataclass(frozen=True)
class ClosedLoopRecord:
    """One closed-loop run, one sample per control cycle.

    Attributes
    ----------
    t_s : ndarray
        Time [s].
    r_v, u_v, y_v : ndarray
        Set-point [tacho V], command [V], speed [tacho V].
    columns : dict
        Role → the column it was read from.
    notes : tuple of str
        What was assumed (e.g. an RPM conversion).
    """

    t_s: np.ndarray
    r_v: np.ndarray
    u_v: np.ndarray
    y_v: np.ndarray
    columns: dict
    notes: tuple[str, ...]


def read_closed_loop_record(path: str | os.PathLike, time: str | None = None, setpoint: str | None = None,
                            input: str | None = None, output: str | None = None,
                            rpm_per_volt: float | None = None, y_unit: str = "V") -> ClosedLoopRecord:
    """Read a closed-loop record; ``InputError`` for a missing column or a non-finite sample.

    Parameters
    ----------
    path : str or path-like
        A run log, CSV, .mat or TDMS file.
    time, setpoint, input, output : str, optional
        Column, variable or channel name or 0-based index; None: detected by name.
    rpm_per_volt : float, optional
        Set-point and speed are in RPM: divide by this; None: 200 when the names or units say RPM.
    y_unit : str
        The unit the model's output is in (its rig's, ``servotune.kernel.rig``): ``V`` reads RPM
        columns as CE110 tacho volts (above); another unit keeps set-point and speed in it,
        converting a column that states another unit of the same quantity (rad/s for rpm).

    Returns
    -------
    ClosedLoopRecord
    """
    from servotune.kernel.errors import InputError
    from servotune.kernel.model import RPM_PER_VOLT
    from servotune.sysid.csvload import _says_rpm, _text_unit
    from servotune.sysid.records import read_table, select

    table = read_table(path)
    values, label, notes = select(table, {"time": time, "setpoint": setpoint, "input": input, "output": output})
    if "flags" in table.names:  # a servotune run log: its last row is the final 0 V write, not a cycle
        from servotune.runtime.log import FLAG_SHUTDOWN

        flags = table.columns[table.names.index("flags")]
        if flags.size == values["time"].size:
            keep = (np.nan_to_num(flags).astype(np.int64) & FLAG_SHUTDOWN) == 0
            values = {role: v[keep] for role, v in values.items()}
    for role in ("setpoint", "output"):
        unit = table.units[table.names.index(label[role])]
        if y_unit != "V":
            stated = _text_unit(unit) or _text_unit(label[role])
            if stated is not None and stated.quantity not in ("time", "voltage") and stated.symbol != y_unit:
                want = parse_unit(y_unit)
                if want is None or want.quantity != stated.quantity:
                    raise InputError(f"{table.source}: {role} {label[role]!r} is in {stated.symbol}, the model's "
                                     f"output in {y_unit}")
                values[role] = values[role] * stated.factor / want.factor
                notes.append(f"{role} {label[role]!r} is in {stated.symbol}: converted to {y_unit}")
            continue
        if rpm_per_volt is not None or _says_rpm(label[role].replace("_", " "), unit):  # Drehzahl_rpm
            factor = rpm_per_volt or RPM_PER_VOLT
            values[role] = values[role] / factor
            if rpm_per_volt is None:
                notes.append(f"{role} {label[role]!r} is in RPM: converted with {RPM_PER_VOLT:g} RPM/V")
    for role, v in values.items():
        bad = np.flatnonzero(~np.isfinite(v))
        if bad.size:
            raise InputError(f"{table.source}: {label[role]!r}, sample {int(bad[0])}: not a finite number "
                             "(a sensor fault or an empty cell); cut the log before it")
    return ClosedLoopRecord(values["time"], values["setpoint"], values["input"], values["output"], label, tuple(notes))
