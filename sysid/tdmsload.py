"""NI TDMS records (LabVIEW, ``nidaqmx``'s ``in_stream.configure_logging``) as a ``Table``, via npTDMS.

Every numeric channel is a column named ``group/channel`` (``--output Speed`` also finds it by
channel name alone when that is unique); its ``unit_string`` property, when present, is its unit
(so a channel in RPM is converted as a CSV column headed RPM is). A channel with a waveform time
base (``wf_increment``, ``wf_start_offset``) adds the column ``group/channel:time`` =
wf_start_offset + k·wf_increment, detected as time; channels sharing one time base give one
such column. A time channel of its own (``Time``, ``Zeit`` …) is found by name as in a CSV.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

import numpy as np

from servotune.kernel.errors import InputError
from servotune.sysid.table import Table, merge_equal_time_columns


def read_tdms_table(path: str | os.PathLike) -> Table:
    """Every numeric channel of a TDMS file (and its waveform time) as a ``Table``.

    Raises
    ------
    InputError
        Unreadable file, or no numeric channel in it.
    """
    try:
        from nptdms import TdmsFile
    except ImportError:
        raise InputError("reading TDMS files needs npTDMS: pip install npTDMS") from None
    path = Path(path)
    # npTDMS reports damage through logging (to stderr); collect it for the one error line instead.
    # Its module loggers print through one console handler of its own, silenced meanwhile.
    from nptdms.log import log_manager

    logger = logging.getLogger("nptdms")
    heard = _Collect()
    saved = logger.propagate, log_manager.console_handler.level
    logger.addHandler(heard)
    logger.propagate = False
    log_manager.console_handler.setLevel(logging.CRITICAL + 1)
    try:
        tdms = TdmsFile.read(str(path))
    except Exception as exc:  # npTDMS raises ValueError, KeyError, struct.error … on damaged files
        raise InputError(f"{path}: cannot read as a TDMS file ({type(exc).__name__}: {exc})") from None
    finally:
        logger.removeHandler(heard)
        logger.propagate = saved[0]
        log_manager.console_handler.setLevel(saved[1])
    if heard.messages:
        raise InputError(f"{path}: cannot read as a TDMS file ({'; '.join(dict.fromkeys(heard.messages))})")
    names, detect, columns, units = [], [], [], []
    time_names, time_detect, time_columns, time_units = [], [], [], []
    for group in tdms.groups():
        for channel in group.channels():
            data = np.asarray(channel[:])
            if data.dtype.kind not in "fiu" or data.size < 2:
                continue
            name = f"{group.name}/{channel.name}"
            names.append(name)
            detect.append(channel.name)
            columns.append(data.astype(float))
            units.append(str(channel.properties.get("unit_string", "") or ""))
            if "wf_increment" in channel.properties:
                try:
                    increment = float(channel.properties["wf_increment"])
                    offset = float(channel.properties.get("wf_start_offset", 0.0))
                except (TypeError, ValueError) as exc:
                    raise InputError(f"{path}: channel {name!r}: bad waveform time base ({exc})") from None
                if not (np.isfinite(increment) and increment > 0 and np.isfinite(offset)):
                    raise InputError(f"{path}: channel {name!r}: wf_increment {increment!r} is not a positive "
                                     "sample interval")
                # As npTDMS's time_track(): offset + k·increment (without wf_start_offset: 0).
                track = np.linspace(offset, offset + (data.size - 1) * increment, data.size)
                time_names.append(f"{name}:time")
                time_detect.append("time")
                time_columns.append(track)
                time_units.append("s")
    if not columns:
        raise InputError(f"{path}: no numeric channels")
    # Waveform time columns after the channels: a time channel of the file's own is found first.
    names += time_names
    detect += time_detect
    columns += time_columns
    units += time_units
    merge_equal_time_columns(names, detect, columns, units)
    return Table(str(path), tuple(names), tuple(detect), tuple(columns), tuple(units), ())


class _Collect(logging.Handler):
    """Keeps npTDMS's warnings (a damaged or truncated file) as text."""

    def __init__(self) -> None:
        super().__init__(logging.WARNING)
        self.messages: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.messages.append(record.getMessage())
