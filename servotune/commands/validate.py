"""``servotune validate``: a measured closed-loop run held against the model and the controller.

Contract::

    servotune validate MODEL.json CTRL.json LOG [--time C] [--setpoint C] [--input C] [--output C]
                       [--rpm-per-volt N] [--u-limit V] [--plot FIG.png] [--json]

LOG is a ``servotune run`` log or any CSV, .mat or TDMS record with time [s], set-point, command
[V] and speed [tacho V, or RPM when the name or unit says so], one sample per control cycle. The
controller is re-simulated on the model with the measured set-point, and the measured command is
replayed on the model open loop (``servotune.design.validation``; the record is read by
``servotune.validation.read_closed_loop_record``); the report lists per set-point step the
measured and predicted overshoot, rise and settling time, IAE and peak command, the fit % of
speed and command, and warnings with likely causes when they disagree beyond the stated
thresholds. ``--json`` prints the report as one object. Exit status 0 also when it warns.
"""

from __future__ import annotations

import json
import sys

from servotune.arg_types import real

_HELP_COLUMN = "column/variable/channel name or 0-based index (default: detected by name)"


def register(subparsers) -> None:
    p = subparsers.add_parser("validate", help="compare a measured closed-loop run with the model's prediction",
                              description=__doc__.splitlines()[0])
    p.add_argument("model", metavar="MODEL.json", help="model file ('servotune identify -o')")
    p.add_argument("controller", metavar="CTRL.json", help="controller file that ran ('servotune design -o')")
    p.add_argument("log", metavar="LOG", help="run log, or a CSV/.mat/TDMS record of time, set-point, command, speed")
    p.add_argument("--time", metavar="C", help=_HELP_COLUMN)
    p.add_argument("--setpoint", metavar="C", help=_HELP_COLUMN)
    p.add_argument("--input", metavar="C", help="the command [V]; " + _HELP_COLUMN)
    p.add_argument("--output", metavar="C", help="the speed; " + _HELP_COLUMN)
    p.add_argument("--rpm-per-volt", metavar="N", type=real(0, None, lo_open=True, unit="RPM/V"), default=None,
                   help="set-point and speed are in RPM: divide by N (default 200 when the names say RPM)")
    p.add_argument("--u-limit", metavar="V", type=real(0, 1000, lo_open=True, unit="V"), default=None,
                   help="the run's output clamp ±V ('servotune run --u-limit'; default: the controller's range)")
    p.add_argument("--plot", metavar="FIG.png", help="write measured and predicted overlaid")
    p.add_argument("--json", action="store_true", help="print the report as one JSON object")
    p.set_defaults(func=run)


def run(args) -> int:
    from servotune.design.validation import validate_run
    from servotune.kernel.errors import InputError
    from servotune.kernel.jsonfile import json_safe
    from servotune.kernel.model_file import load_model_file
    from servotune.runtime.controllers import load_controller

    if args.plot:
        from servotune.plots.style import require_png

        require_png(args.plot)
    from servotune.outputs import guard_outputs

    guard_outputs([args.model, args.controller, args.log], [args.plot])
    model, model_data = load_model_file(args.model, warn=lambda text: sys.stderr.write(f"warning: {text}\n"))
    notes = []
    if model_data.get("structure", "p1d") != "p1d":
        notes.append(f"{args.model}: a {model_data['structure']} model; validated with its FOPDT (K, T, L) keys")
    controller, _ = load_controller(args.controller)
    from servotune.validation import read_closed_loop_record

    rec = read_closed_loop_record(args.log, args.time, args.setpoint, args.input, args.output, args.rpm_per_volt)
    t, r, u, y, columns, read_notes = rec.t_s, rec.r_v, rec.u_v, rec.y_v, rec.columns, rec.notes
    try:
        result = validate_run(controller, model, t, r, u, y, u_limit_v=args.u_limit)
    except ValueError as exc:
        raise InputError(f"{args.log}: {exc}") from None
    report = {"model": {**model.to_dict(), "file": args.model}, "controller": args.controller,
              "log": {"file": args.log, "columns": columns}, **result.to_dict(),
              "agrees": not result.warnings}
    report["warnings"] = notes + list(read_notes) + report["warnings"]
    if args.plot:
        from servotune.plots.validation import plot_validation

        plot_validation(result, args.plot, title=f"{args.log}: measured against the model")
    for w in report["warnings"]:
        sys.stderr.write(f"warning: {w}\n")
    if args.json:
        sys.stdout.write(json.dumps(json_safe(report), allow_nan=False) + "\n")
    else:
        sys.stdout.write(_summary(report))
        if args.plot:
            sys.stdout.write(f"plot written to {args.plot}\n")
    return 0


def _fmt(x, digits: int = 4) -> str:
    return "—" if x is None else f"{x:.{digits}g}"


def _summary(r: dict) -> str:
    f = r["fit_percent"]
    lines = [f"{r['log']['file']}: {r['n_samples']} samples against model K={r['model']['K']:.4g}, "
             f"T={r['model']['T']:.4g} s, L={r['model']['L']:.4g} s and {r['controller']}",
             f"fit: speed {f['speed']:.2f} %, command {f['command']:.2f} % (closed loop); "
             f"speed {f['speed_open_loop']:.2f} % (model fed the measured command)",
             f"gain ratio (plant/model) {r['gain_ratio']:.4g}, delay shift {1000 * r['delay_shift_s']:.0f} ms, "
             f"max speed error {r['max_abs_speed_error_rpm']:.3g} RPM"]
    if r["steps"]:
        lines.append(f"{'step':11} {'at s':>6}  {'':9} {'overshoot %':>11} {'rise s':>8} {'settle s':>8} "
                     f"{'IAE V·s':>8} {'peak u V':>8}")
        for s in r["steps"]:
            for kind in ("measured", "predicted"):
                m = s[kind]
                lines.append(
                    f"{s['name'] if kind == 'measured' else '':11} "
                    f"{_fmt(s['start_s'], 3) if kind == 'measured' else '':>6}  {kind:9} "
                    f"{_fmt(m['overshoot_percent'], 3):>11} {_fmt(m['rise_time_s'], 3):>8} "
                    f"{_fmt(m['settling_time_s'], 3):>8} {_fmt(m['iae'], 3):>8} {_fmt(m['peak_abs_u_v'], 3):>8}"
                )
    lines.append("measured and predicted agree within the thresholds" if r["agrees"]
                 else "measured and predicted DISAGREE beyond the thresholds: see the warnings")
    return "\n".join(lines) + "\n"
