"""``servotune`` command line: one sub-command per module of ``servotune.commands``.

Each command module has ``register(subparsers)``, which adds its parser and sets ``func``; the
module imports what it needs (scipy, CasADi …) inside its handler, so ``servotune run`` on the rig
does not pay for the design stack. Mistakes a user can make end as one ``error:`` line on stderr
and exit status 2.
"""

from __future__ import annotations

import sys


def _interrupted_while_importing(kind, value, tb, _previous=sys.excepthook):  # noqa: ANN001 - excepthook signature
    # A Ctrl-C while the script imports this module (before main() and its handlers run) would end
    # in a traceback; say it as main() would. Anything else goes to the hook that was there.
    if issubclass(kind, KeyboardInterrupt):
        sys.stderr.write("error: interrupted\n")
        sys.stderr.flush()
        import os

        os._exit(130)
    _previous(kind, value, tb)


sys.excepthook = _interrupted_while_importing

import argparse  # noqa: E402 - after the hook: a Ctrl-C from here on is one line
import importlib  # noqa: E402
import os  # noqa: E402
import signal  # noqa: E402

from servotune import __version__  # noqa: E402
from servotune.interrupts import interrupt_signal, received_signal, stop_signals_raise  # noqa: E402
from servotune.kernel.errors import InputError  # noqa: E402

# Order is the order of the pipeline, and of ``servotune --help``.
COMMAND_MODULES = ("identify", "design", "simulate", "reproduce", "pipeline", "run", "experiment", "autotune",
                   "validate", "zero", "motor")


class _Parser(argparse.ArgumentParser):
    """argparse that reports a usage mistake as one line, like every other user error."""

    def error(self, message: str) -> None:  # type: ignore[override]
        message = message.replace("\r", "\\r").replace("\n", "\\n")
        sys.stderr.write(f"error: {message} (see '{self.prog} --help')\n")
        raise SystemExit(2)


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="servotune", description=__doc__.splitlines()[0])
    parser.add_argument("--version", action="version", version=f"servotune {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for name in COMMAND_MODULES:
        try:
            module = importlib.import_module(f"servotune.commands.{name}")
        except ModuleNotFoundError as exc:
            if exc.name != f"servotune.commands.{name}":
                raise
            continue  # a command not built yet
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    try:
        # SIGTERM, SIGHUP and SIGQUIT unwind like Ctrl-C (staging folders and locks are removed),
        # from the first import of a command module on: a Ctrl-C there is no traceback either.
        with stop_signals_raise():
            parser = build_parser()
            args = parser.parse_args(argv)
            if not getattr(args, "func", None):
                parser.print_usage(sys.stderr)
                sys.stderr.write(f"error: no command given; choose one of {', '.join(COMMAND_MODULES)} "
                                 "(see 'servotune --help')\n")
                return 2
            return int(args.func(args) or 0)
    except InputError as exc:
        # One line, whatever a file name or a cell held (a newline in a name would split it).
        text = str(exc).replace("\r", "\\r").replace("\n", "\\n")
        sys.stderr.write(f"error: {text}\n")
        return 2
    except (FileNotFoundError, IsADirectoryError, PermissionError) as exc:
        sys.stderr.write(f"error: {exc.filename or ''}: {exc.strerror}\n")
        return 2
    except MemoryError:
        sys.stderr.write("error: out of memory; shorten the run or lower the sample rate\n")
        return 2
    except KeyboardInterrupt as exc:
        return _interrupted(exc)
    except ImportError as exc:
        # A signal that lands while a C extension initialises (scipy, CasADi, imported when a
        # stage first needs them) comes out as "ImportError: initialization failed".
        cause = _interrupt_behind(exc)
        if cause is None and received_signal() is None:
            raise
        return _interrupted(cause or KeyboardInterrupt())
    except BrokenPipeError:
        # Output piped into `head` and the like: not an error of ours, and no traceback.
        try:
            sys.stdout = open(os.devnull, "w")
        except OSError:
            pass
        return 0
    except OSError as exc:
        # Disk full, quota, read-only file system … on a path the command did not wrap itself.
        where = f"{exc.filename}: " if exc.filename else ""
        sys.stderr.write(f"error: {where}{exc.strerror or exc}\n")
        return 2


def _interrupt_behind(exc: BaseException) -> KeyboardInterrupt | None:
    """The KeyboardInterrupt (or ``Terminated``) an exception was raised from, if any."""
    seen = set()
    link: BaseException | None = exc
    while link is not None and id(link) not in seen:
        if isinstance(link, KeyboardInterrupt):
            return link
        seen.add(id(link))
        link = link.__cause__ or link.__context__
    return None


def _interrupted(exc: KeyboardInterrupt) -> int:
    """The error line and exit status of a command stopped by a signal: 130 for Ctrl-C, else 128 + signal."""
    signum = interrupt_signal(exc)
    if signum != signal.SIGINT:
        sys.stderr.write(f"error: terminated ({signal.Signals(signum).name})\n")
        return 128 + signum
    sys.stderr.write("error: interrupted\n")
    return 130
