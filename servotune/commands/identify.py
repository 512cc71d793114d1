"""``servotune identify``: an FOPDT model from a CSV, .mat or TDMS record.

Contract (other tools and tests rely on it)::

    servotune identify RECORD [--time C] [--input C] [--output C] [--rpm-per-volt N]
                       [--u-range MIN MAX] [--y-units UNIT]
                       [--method lsq|smith|sk|tangent|area] [--structure p1d|p2d]
                       [-o MODEL.json] [--plot FIT.png] [--json]

``--json`` prints one JSON object (``K``, ``T``, ``L`` [s], ``offset``, ``fit_percent``, ``std``,
``ci95``, ``method``, ``n_samples``, ``warnings`` …); ``-o`` writes the same object as a
``servotune.model/2`` file, with the ``rig`` it was identified on (``servotune.kernel.rig``: the
CE110 unless the record's units, its input range or ``--u-range``/``--y-units`` say otherwise; K is
then in the output's unit per input unit, ``units.K``). Warnings also go to stderr, one
``warning:`` line each. Nothing is written unless the identification succeeded, and files are replaced atomically.
"""

from __future__ import annotations

import json
import sys

from servotune.arg_types import real
from servotune.commands.rig_options import add_rig_options, rig_from_args
from servotune.kernel.jsonfile import json_safe
from servotune.sysid.identify import METHODS

# Ranges of the numeric options (shared with ``servotune pipeline``).
RPM_PER_VOLT_RANGE = (0.0, 1e6)  # open at 0
MAX_DELAY_RANGE_S = (0.0, 1e4)  # open at 0
RANGE_V_RANGE = (0.0, 1000.0)  # open at 0: a converter range of 0 V would switch clipping detection off

_HELP_COLUMN = "column name or 0-based index (default: detected from the header, else the first three)"


def register(subparsers) -> None:
    p = subparsers.add_parser("identify", help="identify an FOPDT (or P2D) model from a CSV, .mat or TDMS record",
                              description="Identify an FOPDT model K·e^(−Ls)/(1+Ts) (or a P2D with --structure p2d) "
                                          "from a CSV, .mat or TDMS record of time, input and output.")
    p.add_argument("csv", metavar="RECORD",
                   help="CSV, MATLAB .mat or NI TDMS record with time [s], input [V], output [V or RPM] "
                        "(format from the content; columns are .mat variables or struct fields, TDMS group/channel)")
    p.add_argument("--time", metavar="C", help=_HELP_COLUMN)
    p.add_argument("--input", metavar="C", help=_HELP_COLUMN)
    p.add_argument("--output", metavar="C", help=_HELP_COLUMN)
    p.add_argument("--rpm-per-volt", metavar="N", type=real(*RPM_PER_VOLT_RANGE, lo_open=True, unit="RPM/V"),
                   default=None,
                   help="the output is in RPM: divide by N to get tacho volts (CE110: 200)")
    add_rig_options(p)
    p.add_argument("--method", choices=METHODS, default="lsq",
                   help="lsq (default): output-error fit with a real-valued delay; the others are "
                        "classical single-step methods")
    p.add_argument("--max-delay", metavar="S", type=real(*MAX_DELAY_RANGE_S, lo_open=True, unit="s"), default=None,
                   help="upper search bound for the delay L [s] (lsq; default 30%% of the record)")
    p.add_argument("--initial", choices=("auto", "settled", "free"), default="auto",
                   help="lsq: the plant was settled on the first input sample (settled), on an unknown "
                        "input such as rest in a closed-loop log (free), or free only on overwhelming evidence "
                        "(auto, default)")
    p.add_argument("--range-v", metavar="V", type=real(*RANGE_V_RANGE, lo_open=True, unit="V"), default=10.0,
                   help="analog input range ±V used to detect a clipped output (default 10)")
    p.add_argument("--structure", choices=("p1d", "p2d"), default="p1d",
                   help="p1d (default): K·e^(−Ls)/(1+Ts); p2d: K·e^(−Ls)/((1+T1·s)(1+T2·s)) (lsq only; the model "
                        "file then also holds its FOPDT equivalent by the half rule, which design uses)")
    p.add_argument("--closed-loop", metavar="CTRL.json", default=None,
                   help="the CSV is a closed-loop log (columns t, r, u, y of servotune run, from rest) of "
                        "this controller file: identify by the indirect output-error method")
    p.add_argument("-o", "--out", metavar="MODEL.json", help="write the model file")
    p.add_argument("--plot", metavar="FIT.png", help="write a plot of data, model and residuals")
    p.add_argument("--json", action="store_true", help="print the result as one JSON object")
    p.set_defaults(func=run)


def run(args) -> int:
    from servotune.kernel.errors import InputError
    from servotune.sysid.identify import identify

    if args.plot:
        from servotune.plots.style import require_png

        require_png(args.plot)
    if args.method != "lsq" and (args.max_delay is not None or args.initial != "auto"):
        raise InputError(f"--max-delay and --initial apply to --method lsq only, not {args.method}")
    from servotune.outputs import guard_outputs

    if args.closed_loop is not None:
        return _run_closed_loop(args)
    guard_outputs([args.csv], [args.out, args.plot])
    from servotune.kernel.rig import CE110
    from servotune.sysid.identify import finish_rig, record_rig, report_units, swapped_columns_warning
    from servotune.sysid.records import read_step_record

    rig_from_args(CE110, args)  # refuses an empty --u-range before the record is read
    if args.rpm_per_volt is not None and args.y_units not in (None, "V"):
        raise InputError(f"--rpm-per-volt converts the output to tacho volts; it cannot go with "
                         f"--y-units {args.y_units}")
    keep = None if args.y_units is None else args.y_units != "V"
    if keep is None and args.u_range is not None and (args.u_range[0] < -10.0 or args.u_range[1] > 10.0):
        keep = True  # a drive beyond the CE110's ±10 V: the output is not its tacho either
    record = read_step_record(args.csv, time=args.time, input=args.input, output=args.output,
                              rpm_per_volt=args.rpm_per_volt, keep_units=keep)
    rig, rig_notes = record_rig(record, tuple(args.u_range) if args.u_range else None, args.y_units)
    record_notes = list(record.notes) + rig_notes
    # The ±range clipping check reads converter volts only: an RPM or °C output is not clipped at 10.
    range_v = args.range_v if rig.output_in_converter_volts else 0.0
    if args.structure == "p2d":
        return _run_p2d(args, record, rig, record_notes, range_v)
    result = identify(record.t_s, record.u_v, record.y_v, method=args.method,
                      converter_range_v=range_v, dead_time_max_s=args.max_delay,
                      initial_state=args.initial)
    warnings = record_notes + list(result.warnings)
    if {"input", "output"} & set(record.guessed):
        w = swapped_columns_warning(record.t_s, record.u_v, record.y_v, result.fit_percent, args.method)
        if w:
            warnings.append(w)
    report = result.to_dict()
    rig = finish_rig(rig, result.model.gain)
    report["warnings"] = warnings
    report["units"] = report_units(rig)
    report["rig"] = rig.to_dict()
    report["source"] = {"file": record.source, "columns": record.columns, "rpm_per_volt": record.rpm_per_volt}

    if args.plot:
        from servotune.plots.fit import plot_fit

        plot_fit(record, result, args.plot, rig.y_unit, rig.u_unit)
    return _emit(args, report, _summary)


def _units(r: dict) -> tuple[str, str]:
    units = r.get("units") or {}
    return units.get("K", "V/V"), units.get("offset", "V")


def _summary(r: dict) -> str:
    k_unit, y_unit = _units(r)

    def pm(key: str, scale: float = 1.0, unit: str = "") -> str:
        s = r["std"].get(key)
        spread = f" ± {1.96 * s * scale:.3g}" if s is not None else ""
        return f"{r[key] * scale:.4g}{spread}{unit}"

    lines = [
        f"G(s) = K·e^(−L·s)/(1 + T·s)   [{r['method']}, {r['n_samples']} samples from {r['source']['file']}]",
        f"  K      = {pm('K')} {k_unit}",
        f"  T      = {pm('T', 1.0, ' s')}",
        f"  L      = {pm('L', 1000.0, ' ms')}",
        f"  offset = {pm('offset', 1.0, ' ' + y_unit)}",
        f"  fit    = {r['fit_percent']:.2f} %   (± are 95 % intervals, {r['uncertainty']})",
    ]
    if r.get("initial_state") == "free":
        lines.append(f"  initial state estimated (the plant was not settled on the first input sample; "
                     f"deviation {r.get('initial_deviation_v', float('nan')):.4g} {y_unit})")
    return "\n".join(lines) + "\n"


def _run_p2d(args, record, rig, record_notes, range_v) -> int:
    from servotune.kernel.errors import InputError
    from servotune.sysid.identify import finish_rig, report_units
    from servotune.sysid.identify_p2d import identify_p2d

    if args.method != "lsq":
        raise InputError("--structure p2d is fitted by lsq only; drop --method")
    report, fitted = identify_p2d(record.t_s, record.u_v, record.y_v, converter_range_v=range_v,
                             dead_time_max_s=args.max_delay,
                             initial_state="settled" if args.initial == "settled" else args.initial)
    rig = finish_rig(rig, report["K"])
    report["warnings"] = record_notes + report["warnings"]
    report["units"] = {**report.get("units", {}), **report_units(rig)}
    report["rig"] = rig.to_dict()
    report["source"] = {"file": record.source, "columns": record.columns, "rpm_per_volt": record.rpm_per_volt}
    if args.plot:
        from servotune.plots.fit_p2d import plot_fit_p2d
        from servotune.sysid.response import fopdt_response

        f = report["fopdt_fit"]
        fopdt = fopdt_response(record.t_s, record.u_v, f["K"], f["T"], f["L"], offset_v=f["offset"])
        plot_fit_p2d(record, report, fitted, fopdt, args.plot)
    return _emit(args, report, _summary_p2d)


def _summary_p2d(report: dict) -> str:
    p = report["p2d"]

    def pm(key, scale=1.0, unit=""):
        s = p["std"].get(key)
        return f"{p[key] * scale:.4g}" + (f" ± {1.96 * s * scale:.3g}" if s is not None else "") + unit

    lag = p["second_lag"]
    k_unit, _ = _units(report)
    return "\n".join([
        f"G(s) = K·e^(−L·s)/((1 + T1·s)(1 + T2·s))   [p2d lsq, {report['n_samples']} samples from "
        f"{report['source']['file']}]",
        f"  K      = {pm('K')} {k_unit}",
        f"  T1     = {pm('T1', 1.0, ' s')}",
        f"  T2     = {pm('T2', 1.0, ' s')}",
        f"  L      = {pm('L', 1000.0, ' ms')}",
        f"  fit    = {report['fit_percent']:.2f} %   (FOPDT fit {report['fopdt_fit']['fit_percent']:.2f} %; second lag "
        f"{'significant' if lag['significant'] else 'not significant'}, statistic {lag['statistic']:.1f})",
        f"  FOPDT equivalent (half rule, used by design): K = {report['K']:.4g}, T = {report['T']:.4g} s, "
        f"L = {1000 * report['L']:.3g} ms",
    ]) + "\n"


def _run_closed_loop(args) -> int:
    """``identify LOG.csv --closed-loop CTRL.json``: servotune.sysid.closed_loop on a run log."""
    from servotune.kernel.controller_file import load_controller_file
    from servotune.kernel.errors import InputError
    from servotune.outputs import guard_outputs
    from servotune.runtime.log import read_log
    from servotune.sysid.closed_loop import fit_closed_loop
    from servotune.sysid.identify import IdentificationResult

    given = [name for name, value in (("--method", args.method != "lsq"), ("--max-delay", args.max_delay),
                                      ("--initial", args.initial != "auto"), ("--plot", args.plot),
                                      ("--time", args.time), ("--input", args.input), ("--output", args.output),
                                      ("--rpm-per-volt", args.rpm_per_volt),
                                      ("--structure p2d", args.structure != "p1d"), ("--u-range", args.u_range),
                                      ("--y-units", args.y_units)) if value]
    if given:
        raise InputError(f"--closed-loop reads a servotune run log as it is; it takes no {', '.join(given)}")
    guard_outputs([args.csv, args.closed_loop], [args.out])
    controller, ctrl_data = load_controller_file(args.closed_loop)
    log = read_log(args.csv)
    try:
        fit = fit_closed_loop(log["t"], log["r"], log["y"], controller, u_v=log["u"])
    except ValueError as exc:
        raise InputError(f"{args.csv}: {exc}") from None
    m = fit.model
    result = IdentificationResult(
        model=m, offset_v=0.0, std={**fit.std, "offset": None}, ci95=fit.ci95, fit_percent=fit.fit_percent,
        method="closed-loop", n_samples=int(log["t"].size), uncertainty="closed-loop sandwich",
        extra={"controller_file": str(args.closed_loop), "used_input": fit.used_input})
    report = result.to_dict()
    if ctrl_data.get("rig"):  # the rig the controller ran on (a CE110 file has none)
        from servotune.kernel.rig import rig_from_dict
        from servotune.sysid.identify import report_units

        try:
            rig = rig_from_dict(ctrl_data["rig"])
        except ValueError as exc:
            raise InputError(f"{args.closed_loop}: {exc}") from None
        report["rig"], report["units"] = rig.to_dict(), report_units(rig)
    report["source"] = {"file": str(args.csv), "columns": {"time": "t", "setpoint": "r", "input": "u", "output": "y"}}
    return _emit(args, report, _summary)


def _emit(args, report: dict, summary) -> int:
    """Write the model file, the warnings, then the JSON or the ``summary(report)`` text."""
    if args.out:
        from servotune.kernel.model_file import write_model_file

        write_model_file(args.out, report)
    for w in report["warnings"]:
        sys.stderr.write(f"warning: {w}\n")
    if args.json:
        sys.stdout.write(json.dumps(json_safe(report), allow_nan=False) + "\n")
        return 0
    sys.stdout.write(summary(report))
    if args.out:
        sys.stdout.write(f"model written to {args.out}\n")
    if getattr(args, "plot", None):
        sys.stdout.write(f"plot written to {args.plot}\n")
    return 0
