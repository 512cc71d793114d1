"""One function run in a second process while the caller goes on: how the pipeline designs its
robust PID next to the nominal PIDNN on a machine with two cores.

The two designs share nothing (each is a pure function of the model, the loop and its options), and
each is single-threaded for most of its time (IPOPT; the PID's numpy loops), so on two cores the
pipeline takes about the longer of the two instead of their sum. The function's progress lines are
collected in the child and handed back with its result, so the caller prints them in one block.

The child is started with ``spawn`` (a fresh interpreter: no state forked from a process that has
CasADi and matplotlib loaded), and it always ends: :meth:`SideProcess.close` terminates it if it is
still running (Ctrl-C, SIGTERM or an error in the caller), so no design outlives its command.
"""

from __future__ import annotations

import multiprocessing
import os
from collections.abc import Callable
from multiprocessing.connection import Connection

__all__ = ["SideProcess", "cores_available"]


def cores_available() -> int:
    """The cores this process may run on (the affinity mask where the OS has one)."""
    if hasattr(os, "sched_getaffinity"):
        return len(os.sched_getaffinity(0))
    return os.cpu_count() or 1


def _child(conn: Connection, fn: Callable, args: tuple, kwargs: dict) -> None:
    lines: list[str] = []
    try:
        result = fn(*args, progress=lines.append, **kwargs)
        conn.send(("ok", result, lines))
    except BaseException as exc:  # noqa: BLE001 - everything goes back to the caller, which raises it
        try:
            conn.send(("error", exc, lines))
        except Exception:  # noqa: BLE001 - an exception that does not pickle: its text does
            conn.send(("error", RuntimeError(f"{type(exc).__name__}: {exc}"), lines))
    finally:
        conn.close()


class SideProcess:
    """``fn(*args, progress=..., **kwargs)`` in a spawned process; :meth:`result` waits for it.

    Use as a context manager so that the child ends with the block, whatever happens in it.

    Parameters
    ----------
    fn : callable
        A module-level function (it is pickled by name) taking a ``progress`` keyword.
    *args, **kwargs
        Its arguments (picklable).
    """

    def __init__(self, fn: Callable, *args: object, **kwargs: object) -> None:
        ctx = multiprocessing.get_context("spawn")
        self._conn, child_conn = ctx.Pipe(duplex=False)
        self._process = ctx.Process(target=_child, args=(child_conn, fn, args, kwargs), daemon=True)
        self._process.start()
        child_conn.close()  # the child holds its end: EOF here once it is gone

    def result(self) -> tuple[object, list[str]]:
        """Wait for the function; its return value and progress lines (its exception is raised here).

        Returns
        -------
        (value, lines)
        """
        try:
            status, value, lines = self._conn.recv()
        except EOFError:
            self._process.join()
            raise RuntimeError(f"the second process ended without a result (exit code "
                               f"{self._process.exitcode})") from None
        self._process.join()
        if status == "error":
            raise value
        return value, lines

    def close(self) -> None:
        """End the child if it still runs, and release the pipe."""
        if self._process.is_alive():
            self._process.terminate()
        self._process.join()
        self._conn.close()

    def __enter__(self) -> SideProcess:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
