"""Every numeric column of a CSV file as a ``servotune.sysid.table.Table`` (for records with more roles
than a step record's three: ``servotune validate`` needs time, set-point, command and speed).

The text rules are those of ``servotune.sysid.csvload`` (comments, separators, decimal comma, header and
units rows), whose helpers it uses; a non-numeric cell makes its column unusable (NaN), which is
reported only if that column is chosen.
"""

from __future__ import annotations

import io
import os
from pathlib import Path

import numpy as np

from servotune.kernel.errors import InputError
from servotune.sysid.csvload import _clean_lines, _detect_format, _to_float, read_csv_text
from servotune.sysid.table import Table


def read_csv_table(path: str | os.PathLike) -> Table:
    """The header and numeric columns of a CSV file (columns named by index without a header)."""
    import pandas as pd

    path = Path(path)
    text = read_csv_text(path, "a run log (cut it to the run, or decimate it)")
    lines, _ = _clean_lines(text)
    if not lines:
        raise InputError(f"{path}: empty file (no data rows)")
    sep, decimal = _detect_format(lines)
    try:
        table = pd.read_csv(io.StringIO("\n".join(lines)), sep=sep, header=None, dtype=str,
                            keep_default_na=False, skipinitialspace=True,
                            engine="python" if sep == r"\s+" else "c")
    except (pd.errors.ParserError, pd.errors.EmptyDataError, ValueError) as exc:
        reason = str(exc).strip().splitlines()[-1] if str(exc).strip() else exc
        raise InputError(f"{path}: cannot parse as CSV ({reason})") from None
    cells = table.to_numpy(dtype=object)
    n_cols = cells.shape[1]
    first_numeric = all(_to_float(c, decimal) is not None for c in cells[0] if str(c).strip())
    header = None if first_numeric else [str(c).strip().strip('"').strip() for c in cells[0]]
    start = 0 if header is None else 1
    units = [""] * n_cols
    if (header is not None and cells.shape[0] > 1
            and all(_to_float(c, decimal) is None for c in cells[1] if str(c).strip())):
        units = [str(c).strip() for c in cells[1]]
        start = 2
    data = cells[start:]
    columns = tuple(np.array([_to_float(c, decimal) if _to_float(c, decimal) is not None else np.nan
                              for c in data[:, j]], dtype=float) for j in range(n_cols))
    names = tuple(header) if header is not None else tuple(str(j) for j in range(n_cols))
    return Table(str(path), names, names, columns, tuple(units), ())
