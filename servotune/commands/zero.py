"""``servotune zero``: write 0 V to the card's motor output and exit (the first thing after a crash).

An NI X Series card (the PCIe-6321 included) keeps its last AO value after the process that
wrote it has died — a SIGKILL, a crash or a closed laptop lid leaves the motor driven. This
command clears an expired watchdog where the device has one (and says whether one had expired),
opens a new AO task, writes 0 V and closes; with ``--watchdog-line`` it also sets the drive's
enable line low. It prints what it did. Numpy only, like ``servotune run``.
"""

from __future__ import annotations

import sys


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "zero", help="write 0 V to the card's motor output and exit (run it first after a crash)",
        description="Write 0 V to the AO channel of the NI card and exit. The card holds its last output after "
                    "the process that drove it has died; run this before anything else after a crash.")
    p.add_argument("--backend", choices=("daq",), required=True, help="the card (the sim backend has nothing to zero)")
    p.add_argument("--ao-channel", default="Dev1/ao0", help="motor drive output channel (default Dev1/ao0)")
    p.add_argument("--ao-range", type=float, nargs=2, default=(-10.0, 10.0), metavar=("MIN", "MAX"),
                   help="AO range in V (default -10 10)")
    p.add_argument("--watchdog-line", default=None, metavar="DevN/portP/lineL",
                   help="the digital line wired to the drive's enable (as given to 'servotune run'): set low")
    p.set_defaults(func=handle)


def handle(args) -> int:
    from servotune.commands.loop_options import check_range
    from servotune.kernel.errors import InputError
    from servotune.runtime.daq_backend import DaqConfig, zero_output

    lo, hi = args.ao_range
    check_range("--ao-range MIN", lo, -10.0, 10.0)
    check_range("--ao-range MAX", hi, -10.0, 10.0)
    if not lo < 0.0 < hi:
        raise InputError("--ao-range must contain 0 V strictly inside it")
    try:
        config = DaqConfig(ao_channel=args.ao_channel, ao_min_v=lo, ao_max_v=hi, watchdog_line=args.watchdog_line)
    except ValueError as exc:
        raise InputError(f"--ao-channel / --watchdog-line: {exc}") from None
    done = zero_output(config)
    sys.stdout.write(f"zero: {done}\n")
    return 0
