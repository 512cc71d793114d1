"""The stop signals treated like Ctrl-C while a command runs, so that every ``finally`` runs.

Python's default SIGTERM, SIGHUP and SIGQUIT end the process at once: no ``finally``, so a
half-built staging folder or an output-folder lock would stay behind, and an autotune would end
without its report. :func:`stop_signals_raise` turns each of them into :class:`Terminated` (a
``KeyboardInterrupt``, so that code which stops cleanly on Ctrl-C stops cleanly on them too; the
IPOPT stage of :mod:`servotune.design.search` raises it again when CasADi reports the interrupt as a
solver status). ``servotune.cli`` maps it to exit status 128 + the signal's number (143 for SIGTERM,
129 SIGHUP, 131 SIGQUIT), Ctrl-C to 130. While a rig run is in progress its own handlers
(``servotune.runtime.safety.StopRequest``) take over and are restored after it.
"""

from __future__ import annotations

import contextlib
import signal
import threading

# The signals that end a command like Ctrl-C (those this OS has).
TERMINATING = tuple(getattr(signal, n) for n in ("SIGTERM", "SIGHUP", "SIGQUIT") if hasattr(signal, n))


class Terminated(KeyboardInterrupt):
    """Raised in the main thread by SIGTERM, SIGHUP or SIGQUIT while :func:`stop_signals_raise` is active.

    ``signum`` is the signal's number (SIGTERM when raised without one).
    """

    def __init__(self, name: str = "SIGTERM", signum: int | None = None) -> None:
        super().__init__(name)
        self.signum = int(signal.SIGTERM if signum is None else signum)


# Set by the handler: CasADi catches the Terminated raised inside IPOPT's callbacks, and the
# solver wrapper can only raise a plain KeyboardInterrupt again; the CLI reads this to still
# end with 128 + the signal, not 130.
_received: dict = {"signum": None}


def received_signal() -> int | None:
    """The number of the last stop signal (SIGINT included) received while :func:`stop_signals_raise` was active."""
    return _received["signum"]


def sigterm_received() -> bool:
    """True once a terminating signal (SIGTERM, SIGHUP, SIGQUIT) arrived under :func:`stop_signals_raise`."""
    return _received["signum"] not in (None, int(signal.SIGINT))


def interrupt_signal(exc: KeyboardInterrupt) -> int:
    """The signal behind a KeyboardInterrupt: the terminating signal received, else SIGINT."""
    if isinstance(exc, Terminated):
        return exc.signum
    return int(_received["signum"] or signal.SIGINT)


def _raise_terminated(signum, frame) -> None:  # noqa: ARG001 - signal handler signature
    _received["signum"] = int(signum)
    raise Terminated(signal.Signals(signum).name, signum)


def _raise_interrupt(signum, frame) -> None:  # noqa: ARG001 - signal handler signature
    _received["signum"] = int(signum)
    raise KeyboardInterrupt


@contextlib.contextmanager
def stop_signals_raise():
    """While active (main thread only; elsewhere a no-op), SIGTERM, SIGHUP and SIGQUIT raise :class:`Terminated`."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    _received["signum"] = None  # a signal of an earlier command in this process is not this one's
    previous = {}
    for sig in TERMINATING:
        try:
            previous[sig] = signal.signal(sig, _raise_terminated)
        except (OSError, ValueError):
            pass
    if signal.getsignal(signal.SIGINT) is signal.default_int_handler:
        # Ctrl-C still raises KeyboardInterrupt; recorded too, so that an ImportError it caused
        # inside a C extension's initialisation can be told from a broken installation.
        previous[signal.SIGINT] = signal.signal(signal.SIGINT, _raise_interrupt)
    try:
        yield
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)


# The name of the first version, which handled SIGTERM only.
sigterm_raises = stop_signals_raise
