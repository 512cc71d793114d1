"""``servotune pipeline``: CSV record → model → Kuhn and PIDNN controllers → simulations → report.

Contract::

    servotune pipeline CSV [--out DIR] [--force] [--time C] [--input C] [--output C]
                       [--rpm-per-volt N] [--u-range MIN MAX] [--y-units UNIT] [--max-delay S]
                       [--range-v V] [--ts S] [--u-min V] [--u-max V] [--load V]
                       [--nominal | --uncertainty K,T,L|ci95] [--trade-off]
                       [--envelope MIN:MAX[,step=A:B][,load=A:B] | --no-envelope] [--robust-pidnn] [--json]

Identifies an FOPDT model, designs the Kuhn T-sum PID, the PIDNN initialised from it, the
PIDNN with optimised weights and (unless ``--nominal``) the robust PIDNN, simulates the paper's
three scenarios and writes every file and a report into ONE folder: ``servotune.pipeline.run_pipeline``,
which lists the files (``FILES``). ``--uncertainty`` sets the robust design's model set (default K ±20 %,
T ±20 %, L ±30 %; ``ci95``: the identified 95 % intervals); ``--trade-off`` adds ``tradeoff.png``.

The record is read as ``servotune identify`` reads it: a record from another rig (units in the
names or a units row, ``--u-range``, ``--y-units``; ``servotune.kernel.rig``) is designed in its
own units, and every table, axis and JSON field of the report says which (the envelope's
set-points and steps in the output's unit, counted from the model's zero-input output).

Nothing is written unless every step succeeded. An existing non-empty ``DIR`` is refused unless
``--force`` (which replaces only the pipeline's own files and leaves any other file alone).
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

from servotune.arg_types import real
from servotune.commands.identify import MAX_DELAY_RANGE_S, RANGE_V_RANGE, RPM_PER_VOLT_RANGE
from servotune.commands.loop_options import add_loop_options, check_loop_options
from servotune.commands.rig_options import add_rig_options
from servotune.pipeline import FILES, ROBUST_FILES  # noqa: F401  (the files a run writes; kept for scripts)


def register(subparsers) -> None:
    p = subparsers.add_parser("pipeline", help="identify, design Kuhn and PIDNN, simulate, write a report",
                              description=__doc__.splitlines()[0])
    p.add_argument("csv", metavar="CSV", help="step record: time [s], input [V], output [V or RPM]")
    p.add_argument("--out", metavar="DIR", default=None,
                   help="folder for every file (default: <CSV name>-pipeline in the current directory)")
    p.add_argument("--force", action="store_true",
                   help="write into an existing non-empty folder (replaces the pipeline's own files only)")
    column = "column name or 0-based index (default: detected from the header)"
    p.add_argument("--time", metavar="C", help=column)
    p.add_argument("--input", metavar="C", help=column)
    p.add_argument("--output", metavar="C", help=column)
    p.add_argument("--rpm-per-volt", metavar="N", type=real(*RPM_PER_VOLT_RANGE, lo_open=True, unit="RPM/V"),
                   default=None,
                   help="the output is in RPM: divide by N to get tacho volts (CE110: 200)")
    add_rig_options(p)
    p.add_argument("--max-delay", metavar="S", type=real(*MAX_DELAY_RANGE_S, lo_open=True, unit="s"), default=None,
                   help="upper search bound for the delay L [s] (default 30%% of the record)")
    p.add_argument("--range-v", metavar="V", type=real(*RANGE_V_RANGE, lo_open=True, unit="V"), default=10.0,
                   help="analog input range ±V used to detect a clipped output (default 10)")
    add_loop_options(p)
    p.add_argument("--nominal", action="store_true",
                   help="recommend the PIDNN optimised for the identified model alone (no robust design); "
                        "fast, but fragile off the model")
    p.add_argument("--uncertainty", metavar="K,T,L|ci95", default=None,
                   help="the model set of the recommended robust design: relative spreads in %% of K, T, L "
                        "(default 20,20,30: a rig drifts far more than one record's 95%% intervals) or ci95 "
                        "(the identified intervals)")
    p.add_argument("--trade-off", action="store_true",
                   help="also design for margins 0, ci95, ±5, ±10, ±20 %% and draw tradeoff.png (minutes)")
    p.add_argument("--robust", action="store_true",
                   help="kept for scripts: the robust design is now the default")
    p.add_argument("--robust-set", choices=("grid", "ci95"), default="grid",
                   help="kept for scripts: --robust-set ci95 is --uncertainty ci95")
    p.add_argument("--allow-negative-gain", action="store_true",
                   help="accept an identified K < 0 (reverse-acting plant): the controllers are inverted")
    p.add_argument("--envelope", metavar="MIN:MAX[,step=A:B][,load=A:B]", default=None,
                   help="the operating envelope the optimised PIDNNs must hold [RPM, RPM, V on the CE110; "
                        "the output's and input's units on another rig]; MAX may be auto (default: 0:auto, "
                        "steps from 10 RPM, loads 0..0.3 V: the whole range each design set holds with 10 %% "
                        "actuator headroom)")
    p.add_argument("--no-envelope", action="store_true",
                   help="design for the paper's three scenarios only, with the paper's network (no anti-windup)")
    p.add_argument("--robust-pidnn", action="store_true",
                   help="with the envelope, also design the robust PIDNN over it (pidnn_robust.json; slow); the "
                        "recommended robust design over the envelope is the 2-DOF PID (pid_robust.json)")
    p.add_argument("--json", action="store_true", help="print pipeline.json on stdout")
    p.set_defaults(func=run)


def _progress(text: str) -> None:
    sys.stderr.write(f"progress: {text}\n")
    sys.stderr.flush()


def _check_args(args) -> Path:
    """Refuse bad options (``InputError``); the output folder, checked."""
    from servotune.kernel.errors import InputError
    from servotune.pipeline import check_output_folder

    check_loop_options(args)
    if args.robust_set != "grid" and not args.robust:
        raise InputError("--robust-set applies with --robust only")
    if not math.isfinite(args.range_v):
        raise InputError("--range-v must be a finite number")
    if args.nominal and (args.robust or args.uncertainty is not None or args.robust_set != "grid"):
        raise InputError("--nominal designs for the identified model only: drop --robust/--uncertainty/--robust-set")
    if args.nominal and args.trade_off:
        raise InputError("--trade-off designs robust controllers: drop --nominal")
    if args.robust_pidnn and (args.nominal or args.no_envelope):
        raise InputError("--robust-pidnn adds the robust PIDNN over the envelope: drop --nominal/--no-envelope "
                         "(without the envelope the robust PIDNN is the recommended design already)")
    if args.u_range is not None and not args.u_range[0] < args.u_range[1]:
        raise InputError(f"--u-range: MIN ({args.u_range[0]:g}) must be below MAX ({args.u_range[1]:g})")
    if args.u_range is not None and (args.u_min, args.u_max) != (-10.0, 10.0):
        raise InputError("give the actuator range once: --u-range MIN MAX, or --u-min/--u-max")
    if args.rpm_per_volt is not None and args.y_units not in (None, "V"):
        raise InputError(f"--rpm-per-volt converts the output to tacho volts; it cannot go with "
                         f"--y-units {args.y_units}")
    args.spreads = _parse_uncertainty(args)
    out = Path(args.out) if args.out else Path(f"{Path(args.csv).stem}-pipeline")
    check_output_folder(out, args.force)
    return out


def _parse_uncertainty(args) -> dict | None:
    """Relative spreads {"K", "T", "L"} of --uncertainty; None for the identified 95 % intervals."""
    from servotune.kernel.errors import InputError

    spec = args.uncertainty
    if spec is None:
        return None if args.robust_set == "ci95" else {"K": 0.2, "T": 0.2, "L": 0.3}
    if spec.strip().lower() == "ci95":
        return None
    parts = spec.split(",")
    try:
        values = [float(v) for v in parts]
    except ValueError:
        values = []
    if len(values) != 3 or not all(math.isfinite(v) and 0.0 <= v < 100.0 for v in values):
        raise InputError(f"--uncertainty must be ci95 or three percentages K,T,L in [0, 100), got {spec!r}")
    return dict(zip("KTL", (v / 100.0 for v in values)))


def _options(args):
    """The command line as ``PipelineOptions``."""
    from servotune.pipeline import PipelineOptions

    return PipelineOptions(
        time_column=args.time, input_column=args.input, output_column=args.output, rpm_per_volt=args.rpm_per_volt,
        dead_time_max_s=args.max_delay, converter_range_v=args.range_v, sample_time_s=args.ts,
        u_min_v=args.u_min, u_max_v=args.u_max, load_v=args.load, nominal=args.nominal,
        uncertainty=None if args.spreads is None else tuple(args.spreads[k] for k in "KTL"),
        trade_off=args.trade_off, allow_negative_gain=args.allow_negative_gain,
        envelope=not args.no_envelope, envelope_spec=_envelope_spec(args),
        u_range=None if args.u_range is None else tuple(args.u_range), y_unit=args.y_units,
        robust_pidnn=args.robust_pidnn)


def _envelope_spec(args) -> dict | None:
    from servotune.design.envelope import parse_envelope
    from servotune.kernel.errors import InputError

    if args.envelope is None:
        return None
    if args.no_envelope:
        raise InputError("give --envelope or --no-envelope, not both")
    return parse_envelope(args.envelope, args.y_units or "RPM")


def run(args) -> int:
    from servotune.pipeline import run_pipeline
    from servotune.report import short_summary

    out = _check_args(args)
    result = run_pipeline(args.csv, out, _options(args), force=args.force, progress=_progress)
    for w in result.warnings:
        sys.stderr.write(f"warning: {w}\n")
    if args.json:
        sys.stdout.write(json.dumps(result.summary, indent=2, allow_nan=False) + "\n")
    else:
        sys.stdout.write(short_summary(result.summary))
        sys.stdout.write(f"report: {result.report_path}\n")
    return 0
