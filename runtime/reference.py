"""A set-point file for ``servotune run --reference REF.csv`` (numpy only).

The file is a CSV with a header and the columns ``t`` [s] and either ``r`` [the sensor's unit:
tacho V on the CE110] or ``r_rpm`` [RPM, for a speed]; other columns are ignored. The set-point
is held from each row's ``t`` until the next (zero-order hold) and sampled at the controller's
Ts; before the first row it is the first row's value. A piecewise-constant reference with few changes also becomes a
``servotune.kernel.scenarios.Scenario``, so that the run can report segment metrics.
"""

from __future__ import annotations

import csv
import math
import os
from pathlib import Path

import numpy as np

from servotune.kernel.errors import InputError
from servotune.kernel.model import RPM_PER_VOLT
from servotune.kernel.scenarios import Scenario

MAX_SEGMENTS = 20  # beyond this the reference is a trajectory, not a set of steps
MAX_REFERENCE_BYTES = 16 * 1024 * 1024  # a set-point file is a few lines; bounded so memory is too


def load_reference(path: str | os.PathLike, rpm_per_y: float | None = RPM_PER_VOLT,
                   y_unit: str = "tacho V") -> tuple[np.ndarray, np.ndarray]:
    """``(t_s, r)`` of a reference file, r in the sensor's unit; ``InputError`` with the reason if unusable.

    Parameters
    ----------
    path : path-like
        The set-point file: columns ``t`` [s] and ``r`` [the sensor's unit] or ``r_rpm`` [RPM].
    rpm_per_y : float or None
        RPM per sensor unit, to read an ``r_rpm`` column (the CE110 tacho's 200; None: the sensor
        measures no speed, and only ``r`` is read).
    y_unit : str
        The sensor's unit, for messages.

    Returns
    -------
    t_s, r : ndarray
    """
    from servotune.kernel.jsonfile import describe_missing

    path = Path(path)
    if not path.is_file():
        raise InputError(describe_missing(path))
    if path.stat().st_size > MAX_REFERENCE_BYTES:
        raise InputError(f"{path}: larger than {MAX_REFERENCE_BYTES // 2**20} MiB; not a set-point file")
    try:
        with path.open(newline="", encoding="utf-8") as fh:
            rows = list(csv.reader(fh))
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise InputError(f"{path}: cannot read ({exc})") from None
    if not rows:
        raise InputError(f"{path}: empty file")
    header = [h.strip() for h in rows[0]]
    if "t" not in header or not ({"r", "r_rpm"} & set(header)):
        raise InputError(f"{path}: needs a header with 't' and 'r' ({y_unit}) or 'r_rpm'; found {header}")
    if "r" not in header and rpm_per_y is None:
        raise InputError(f"{path}: 'r_rpm' is a speed, and this rig's output is in {y_unit}; give the set-point "
                         f"in a column 'r' [{y_unit}]")
    it = header.index("t")
    ir, scale = (header.index("r"), 1.0) if "r" in header else (header.index("r_rpm"), 1.0 / float(rpm_per_y or 1.0))
    t, r = [], []
    for line, row in enumerate(rows[1:], start=2):
        if not row or all(not c.strip() for c in row):
            continue
        try:
            tv, rv = float(row[it]), float(row[ir]) * scale
        except (IndexError, ValueError):
            raise InputError(f"{path}: line {line}: 't' and the set-point must be numbers") from None
        if not (math.isfinite(tv) and math.isfinite(rv)):
            raise InputError(f"{path}: line {line}: values must be finite")
        t.append(tv)
        r.append(rv)
    if not t:
        raise InputError(f"{path}: no data rows")
    t_arr = np.array(t)
    if np.any(np.diff(t_arr) <= 0.0) or t_arr[0] < 0.0:
        raise InputError(f"{path}: 't' must start at >= 0 and increase")
    return t_arr, np.array(r)


def sample_reference(t_s: np.ndarray, r_v: np.ndarray, sample_time_s: float, duration_s: float) -> np.ndarray:
    """The held set-point at k·Ts for k < round(duration/Ts)."""
    n = int(round(duration_s / sample_time_s))
    if n < 2:
        raise InputError(f"the duration {duration_s} s is shorter than two samples")
    tk = np.arange(n) * sample_time_s
    idx = np.searchsorted(t_s, tk + 1e-9 * sample_time_s, side="right") - 1
    return r_v[np.clip(idx, 0, None)]


def reference_scenario(r_v: np.ndarray, sample_time_s: float) -> Scenario | None:
    """The sampled reference as a Scenario of set-point steps, or None if it has too many changes."""
    prev = np.concatenate([[0.0], r_v[:-1]])
    changes = np.flatnonzero(r_v != prev)
    if changes.size == 0 or changes.size > MAX_SEGMENTS:
        return None
    duration = r_v.size * sample_time_s
    return Scenario("reference", duration, tuple((float(k * sample_time_s), float(r_v[k] * RPM_PER_VOLT))
                                                 for k in changes))
