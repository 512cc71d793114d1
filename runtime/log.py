"""The CSV log of a run or an experiment (numpy only), written as the run goes.

One header line, one row per control cycle, a last row for the final 0 V write, then comment
lines saying how the run ended:

``t``           sample instant k·Ts of the reading [s] (the time axis ``servotune identify`` uses;
                it skips the instants the loop missed, see ``missed``)
``r``           set-point [tacho V, 1 V = 200 RPM] (in an open-loop experiment: the scheduled input [V])
``y``           measurement [tacho V]
``u``           command written [V]
``t_actual``    when the cycle really started, from the first cycle [s]
``lateness_ms`` cycle start minus its sample instant [ms] (0 when not paced)
``compute_ms``  read-to-write time of the cycle [ms]
``missed``      sample instants skipped just before this row (the loop had fallen behind)
``flags``       bits: 1 late, 2 learned, 4 controller event, 8 fault (no new command), 16 the
                final 0 V write

    ...,16        <- the final write: u = 0 (or the last command if that write failed), y repeated
    # final write: t=5 s, u=0 V, t_actual=5.0002 s, ok=1
    # ended: completed: completed 500 samples

Durability: rows go to ``LOG.csv.partial`` as the run goes, flushed to the OS at least every
``FLUSH_INTERVAL_S`` (by a small thread, so also while the loop is held up); at the end the
trailer is written, the file synced and renamed to ``LOG.csv``. After a SIGKILL, a crash or a
hung machine the ``.partial`` file holds every row up to the last flush, and
``servotune identify LOG.csv.partial --time t --input u --output y`` reads it (comment lines are
skipped). A power cut may also lose what the OS had not yet written to the disk. An existing
``LOG.csv`` is replaced only by a complete log, and an existing ``LOG.csv.partial`` (a crash log,
or the file of a run still going) is never replaced: the run is refused.
"""

from __future__ import annotations

import os
import threading
from pathlib import Path

import numpy as np

from servotune.kernel.errors import InputError

LOG_COLUMNS = ("t", "r", "y", "u", "t_actual", "lateness_ms", "compute_ms", "missed", "flags")
FLUSH_INTERVAL_S = 0.1
PARTIAL_SUFFIX = ".partial"
FLAG_SHUTDOWN = 16


def format_row(t, r, y, u, t_actual, lateness_ms, compute_ms, missed, flags) -> str:
    """One CSV row. r, y, u in the shortest form that reads back to the same float."""
    return (f"{t:.12g},{float(r)!r},{float(y)!r},{float(u)!r},{t_actual:.9g},{lateness_ms:.6g},"
            f"{compute_ms:.6g},{int(missed)},{int(flags)}\n")


def trailer_lines(final_t_s: float, final_u_v: float, final_t_actual_s: float, ok: bool, ended: str,
                  reason: str) -> str:
    """The comment lines that close a log."""
    reason = " ".join(str(reason).split())  # one line, whatever an exception said
    return (f"# final write: t={final_t_s:.12g} s, u={float(final_u_v)!r} V, t_actual={final_t_actual_s:.9g} s, "
            f"ok={int(bool(ok))}\n# ended: {ended}: {reason}\n")


def partial_path(path: str | os.PathLike) -> Path:
    """Where the log of ``path`` is written while the run goes."""
    path = Path(path)
    return path.with_name(path.name + PARTIAL_SUFFIX)


class LogStream:
    """Rows appended as the run goes, flushed every ``flush_interval_s``; renamed when closed.

    A small thread flushes the file every ``flush_interval_s``, so rows reach the OS within that
    time even while the loop is held up (a hung driver call, a stall); the loop itself only
    appends to the buffer (no system call per cycle).

    Parameters
    ----------
    path : path-like
        The final log file; rows go to ``path + ".partial"`` until ``close``.
    flush_interval_s : float
        Longest time a row stays in the process's buffer [s].
    """

    def __init__(self, path: str | os.PathLike, flush_interval_s: float = FLUSH_INTERVAL_S) -> None:
        self.path = Path(path)
        self.partial = partial_path(self.path)
        self.flush_interval_s = float(flush_interval_s)
        try:
            # Exclusive: a partial file already there is a crash log (or another run's), never replaced.
            self._fh = open(self.partial, "x", encoding="utf-8", newline="\n")
        except FileExistsError:
            raise InputError(_partial_exists(self.partial)) from None
        self._fh.write(",".join(LOG_COLUMNS) + "\n")
        self._fh.flush()
        self.rows = 0
        self._stop = threading.Event()
        self._flusher = threading.Thread(target=self._flush_every_interval, name="servotune-log-flush", daemon=True)
        self._flusher.start()

    def _flush_every_interval(self) -> None:
        while not self._stop.wait(self.flush_interval_s):
            try:
                self._fh.flush()  # the buffered writer's own lock makes this safe beside row()
            except (OSError, ValueError):
                return  # closed, or the disk refused: close() reports it

    def row(self, t, r, y, u, t_actual, lateness_ms, compute_ms, missed, flags) -> None:
        """Append one row."""
        self._fh.write(format_row(t, r, y, u, t_actual, lateness_ms, compute_ms, missed, flags))
        self.rows += 1

    def _stop_flusher(self) -> None:
        self._stop.set()
        if self._flusher.is_alive():
            self._flusher.join(timeout=1.0)

    def close(self, trailer: str) -> Path:
        """Write the trailer, sync, and rename the partial file over ``path``; returns ``path``."""
        self._stop_flusher()
        fh = self._fh
        fh.write(trailer)
        fh.flush()
        os.fsync(fh.fileno())
        fh.close()
        os.replace(self.partial, self.path)
        return self.path

    def abandon(self) -> None:
        """Close the partial file as it is (after an error that prevents a complete log)."""
        self._stop_flusher()
        try:
            self._fh.flush()
            self._fh.close()
        except (OSError, ValueError):
            pass


def log_text(result) -> str:
    """The complete CSV text of a ``servotune.runtime.loop.RunResult`` (what ``LogStream`` writes)."""
    lines = [",".join(LOG_COLUMNS) + "\n"]
    for i in range(result.t_s.size):
        lines.append(format_row(result.t_s[i], result.r_v[i], result.y_v[i], result.u_v[i], result.t_actual_s[i],
                                result.lateness_ms[i], result.compute_ms[i], result.missed[i], result.flags[i]))
    lines.append(trailer_lines(result.t_s[-1], result.u_v[-1], result.t_actual_s[-1], result.safe_stop_ok,
                               result.ended, result.reason))
    return "".join(lines)


def _partial_exists(partial: Path) -> str:
    return (f"{partial}: the rows of a run that did not finish (a crash, SIGKILL or power cut) or of one still "
            f"running are there; it is never overwritten: read it with 'servotune identify {partial} --time t "
            "--input u --output y', then move it away, or choose another -o")


def check_log_path(path: str | os.PathLike) -> Path:
    """Refuse, before a run starts, a log path that could not be written, or whose partial file exists."""
    path = Path(path)
    if path.is_dir():
        raise InputError(f"{path}: is a folder; give a file name for the log")
    if os.path.lexists(partial_path(path)):
        raise InputError(_partial_exists(partial_path(path)))
    folder = path.parent if str(path.parent) else Path(".")
    if not folder.is_dir():
        raise InputError(f"cannot write {path}: folder {folder} does not exist")
    if not os.access(folder, os.W_OK):
        raise InputError(f"cannot write {path}: folder {folder} is not writable")
    return path


def write_log(path: str | os.PathLike, result) -> None:
    """Write the log of ``result`` to ``path`` atomically."""
    from servotune.kernel.jsonfile import write_atomic

    write_atomic(path, log_text(result))


def read_log(path: str | os.PathLike, partial: bool = False) -> dict:
    """Read a log back: its control rows (numpy columns) and how it ended.

    Returns the columns of ``LOG_COLUMNS`` for the control rows (without the final-write row),
    ``final_u_v``, ``final_t_s``, ``final_ok`` and ``ended``. With ``partial=True`` a log
    without its trailer (a ``.partial`` file after a crash) is accepted; ``ended`` is then None.
    Raises ``InputError`` otherwise, or if the file is not a servotune log.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
        lines = text.splitlines()
        header = lines[0].strip().split(",")
        body = lines[1:]
        if partial and body and not text.endswith("\n"):
            body = body[:-1]  # a crash cut the last row half-way: only whole rows count
        rows = [ln for ln in body if ln and not ln.startswith("#")]
        data = np.loadtxt(rows, delimiter=",", ndmin=2) if rows else np.empty((0, len(LOG_COLUMNS)))
    except (OSError, ValueError, IndexError, UnicodeDecodeError) as exc:
        raise InputError(f"{path}: cannot read the log ({exc})") from None
    if tuple(header) != LOG_COLUMNS:
        raise InputError(f"{path}: columns {header} are not those of a servotune log {list(LOG_COLUMNS)}")
    flags = data[:, LOG_COLUMNS.index("flags")].astype(int) if data.size else np.zeros(0, int)
    control = (flags & FLAG_SHUTDOWN) == 0
    out: dict = {name: data[control, i] for i, name in enumerate(LOG_COLUMNS)}
    trailer = [ln[1:].strip() for ln in lines if ln.startswith("#")]
    final = next((t for t in trailer if t.startswith("final write:")), None)
    ended = next((t for t in trailer if t.startswith("ended:")), None)
    if final is None or ended is None:
        if not partial:
            raise InputError(f"{path}: no final-write / ended lines: not a complete servotune log")
        out.update(final_t_s=None, final_u_v=None, final_ok=None, ended=None)
        return out
    fields = dict(part.strip().split("=", 1) for part in final[len("final write:"):].split(","))
    out["final_t_s"] = float(fields["t"].split()[0])
    out["final_u_v"] = float(fields["u"].split()[0])
    out["final_ok"] = fields["ok"].strip() == "1"
    out["ended"] = ended[len("ended:"):].strip()
    return out
