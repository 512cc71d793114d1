"""A record as named numeric columns, the form every reader gives (CSV, .mat, TDMS): its own
module so that ``servotune.sysid.records`` and the readers import it without a cycle."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Table", "merge_equal_time_columns"]


@dataclass(frozen=True)
class Table:
    """Named numeric columns of one record (they may differ in length until selected).

    Attributes
    ----------
    source : str
        The file, for messages.
    names : tuple of str
        What the user types to choose a column (``t``, ``speed.signals.values``, ``group/channel``).
    detect_names : tuple of str
        The names compared with the role synonyms (``speed`` for ``speed.signals.values``).
    columns : tuple of numpy.ndarray
        The values, float64.
    units : tuple of str
        Unit text of each column when the file has one (``""`` otherwise).
    notes : tuple of str
        What the reader decided that a user should know.
    """

    source: str
    names: tuple
    detect_names: tuple
    columns: tuple
    units: tuple
    notes: tuple = ()


def merge_equal_time_columns(names: list, detect: list, columns: list, units: list) -> None:
    """Keep one of several time vectors that hold the same values (two To Workspace blocks, two
    TDMS groups on one waveform base), so detection by name does not find them ambiguous."""
    seen: list[int] = []
    k = 0
    while k < len(names):
        if detect[k] == "time":
            twin = next((j for j in seen if np.array_equal(columns[j], columns[k])), None)
            if twin is not None:
                for lst in (names, detect, columns, units):
                    del lst[k]
                continue
            seen.append(k)
        k += 1
