"""MATLAB/Simulink ``.mat`` records (v4, v5, v7 through ``scipy.io.loadmat``) as a ``Table``.

What a lab's .mat holds, and the columns it gives (the names ``--time``/``--input``/``--output``
take):

* plain variables of equal length (``t``, ``u``, ``y``; German ``Zeit``, ``Motorspannung``
  …): one column each, named by the variable;
* a matrix n×m (m ≤ 16, e.g. ``data = [t u y]``): columns ``data(:,1)`` … (MATLAB's 1-based
  column numbers), taken by position with a note;
* a struct of such fields (``rec.t``, ``rec.u``): columns ``rec.t`` …, detected by field name;
* a timeseries-like struct with ``Time`` and ``Data`` (``struct(ts)``, or Simulink's logging as
  a struct): the time vector ``x.Time`` and the data ``x.Data``, detected by the struct's
  ``Name`` field or else the variable name;
* a Simulink ``To Workspace`` "Structure With Time": ``x.time`` and ``x.signals.values``,
  detected by ``x.signals.label`` or else the variable name.

MATLAB ``timeseries`` and ``Simulink.SimulationData.Dataset`` *objects* are stored as opaque
MCOS objects that scipy cannot decode; they are skipped with a note saying how to save them as
plain data, and a file with nothing else is refused with that advice. v7.3 files are HDF5 and
are refused by ``servotune.sysid.records`` with the fix (save with ``-v7``).
"""

from __future__ import annotations

import os
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from servotune.kernel.errors import InputError
from servotune.sysid.table import Table, merge_equal_time_columns

MAX_MATRIX_COLUMNS = 16
_OBJECT_ADVICE = ("in MATLAB save its time and data as plain variables, e.g. t = ts.Time; y = ts.Data; "
                  "save('rec.mat', 't', 'y', '-v7') (for a Dataset: ds.get(1).Values.Time and .Data)")


def read_mat_table(path: str | os.PathLike) -> Table:
    """Every numeric vector of a .mat file, flattened through structs, as a ``Table``.

    Raises
    ------
    InputError
        Unreadable file, or no numeric data in it.
    """
    path = Path(path)
    data, notes = _load_mat(path)
    found = _Found()
    for key, value in data.items():
        if key.startswith("__"):
            continue
        _walk(found, key, key, value)
    if found.opaque:
        notes.append(f"{', '.join(repr(n) for n in found.opaque)}: MATLAB object(s) (timeseries, Dataset …) that "
                     f"cannot be read from a .mat file outside MATLAB: skipped; {_OBJECT_ADVICE}")
    if not found.columns:
        what = (f"only MATLAB objects ({', '.join(found.opaque)}), which cannot be read outside MATLAB; "
                f"{_OBJECT_ADVICE}" if found.opaque else "no numeric vectors")
        raise InputError(f"{path}: {what}")
    merge_equal_time_columns(found.names, found.detect, found.columns, found.units)
    return Table(str(path), tuple(found.names), tuple(found.detect), tuple(found.columns), tuple(found.units),
                 tuple(notes))


def _load_mat(path: Path) -> tuple[dict, list]:
    """The .mat file's variables (structs as dicts) and scipy's warnings as notes."""
    import scipy.io

    try:
        # scipy warns (duplicate names, odd headers) through ``warnings``: kept as notes, not printed.
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            data = scipy.io.loadmat(str(path), simplify_cells=True)
    except NotImplementedError:
        raise InputError(f"{path}: a MATLAB v7.3 (HDF5) .mat file, which is not read; in MATLAB save it "
                         "as version 7: save('file.mat', ..., '-v7')") from None
    except (ValueError, TypeError, OSError, EOFError) as exc:
        raise InputError(f"{path}: cannot read as a MATLAB .mat file ({exc})") from None
    return data, [f"reading the .mat: {w.message}" for w in caught]


@dataclass
class _Found:
    """The signals found so far: their names, detection labels, values and units; the objects skipped."""

    names: list = field(default_factory=list)
    detect: list = field(default_factory=list)
    columns: list = field(default_factory=list)
    units: list = field(default_factory=list)
    opaque: list = field(default_factory=list)


def _add(found: _Found, name: str, label: str, value) -> None:
    """A numeric vector as one signal, a short matrix as one signal per column; anything else ignored."""
    arr = np.asarray(value)
    if arr.dtype.kind not in "fiub" or arr.size < 2:
        return
    arr = arr.astype(float)
    if arr.ndim == 1 or (arr.ndim == 2 and 1 in arr.shape):
        found.names.append(name)
        found.detect.append(label)
        found.columns.append(arr.reshape(-1))
        found.units.append("")
    elif arr.ndim == 2 and min(arr.shape) <= MAX_MATRIX_COLUMNS:
        if arr.shape[0] < arr.shape[1]:
            arr = arr.T  # signals along the rows of a short matrix: one signal per row
        for j in range(arr.shape[1]):
            found.names.append(f"{name}(:,{j + 1})")
            found.detect.append(f"{label} {j + 1}")
            found.columns.append(arr[:, j].copy())
            found.units.append("")


def _walk(found: _Found, name: str, label: str, value) -> None:
    """Every signal in ``value``: through structs, struct arrays, Simulink and timeseries-like structs."""
    if _is_opaque(value):
        found.opaque.append(name)
        return
    if isinstance(value, dict):
        _walk_struct(found, name, label, value)
        return
    if isinstance(value, (list, tuple)) or (isinstance(value, np.ndarray) and value.dtype == object):
        items = (list(value) if isinstance(value, (list, tuple))
                 else list(np.asarray(value, dtype=object).reshape(-1)))
        if any(_is_opaque(v) for v in items):
            found.opaque.append(name)
            return
        if items and all(isinstance(v, dict) for v in items):
            for i, item in enumerate(items):  # a struct array: one struct per element
                _walk(found, name if len(items) == 1 else f"{name}({i + 1})", label, item)
        return  # cell arrays of other content are not signals
    _add(found, name, label, value)


def _walk_struct(found: _Found, name: str, label: str, value: dict) -> None:
    keys = {k.lower(): k for k in value}
    signals = value.get(keys.get("signals", ""), None)
    group = ([signals] if isinstance(signals, dict)
             else list(signals) if isinstance(signals, (list, tuple)) else [])
    if ("time" in keys and group and all(isinstance(g, dict) and "values" in {k.lower() for k in g}
                                         for g in group)):
        # Simulink To Workspace, "Structure With Time" (a struct array for several ports).
        _add(found, f"{name}.{keys['time']}", "time", value[keys["time"]])
        for i, sig in enumerate(group):
            sig_keys = {k.lower(): k for k in sig}
            text = sig.get(sig_keys.get("label", ""), "")
            where = f"{name}.{keys['signals']}" + (f"({i + 1})" if len(group) > 1 else "")
            _add(found, f"{where}.{sig_keys['values']}", text if isinstance(text, str) and text.strip()
                 else (label if len(group) == 1 else f"{label} {i + 1}"), sig[sig_keys["values"]])
        return
    if "time" in keys and "data" in keys:
        # timeseries-like: Time and Data (and perhaps Name).
        text = value.get(keys.get("name", ""), "")
        _add(found, f"{name}.{keys['time']}", "time", value[keys["time"]])
        _add(found, f"{name}.{keys['data']}", text if isinstance(text, str) and text.strip() else label,
             value[keys["data"]])
        return
    for key, item in value.items():
        _walk(found, f"{name}.{key}", key, item)


def _is_opaque(value) -> bool:
    from scipy.io.matlab import MatlabOpaque

    return isinstance(value, MatlabOpaque) or (isinstance(value, np.ndarray) and value.dtype.names is not None
                                                and {"s0", "s1", "s2", "arr"} <= set(value.dtype.names))
