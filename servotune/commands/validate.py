"""``servotune validate``: a measured closed-loop run held against the model and the controller.

Contract::

    servotune validate MODEL.json CTRL.json LOG [--time C] [--setpoint C] [--input C] [--output C]
                       [--rpm-per-volt N] [--u-limit V] [--u-range MIN MAX] [--plot FIG.png] [--json]

LOG is a ``servotune run`` log or any CSV, .mat or TDMS record with time [s], set-point, command
[V] and speed [tacho V, or RPM when the name or unit says so], one sample per control cycle. The
controller is re-simulated on the model with the measured set-point, and the measured command is
replayed on the model open loop (``servotune.design.validation``; the record is read by
``servotune.validation.read_closed_loop_record``); the report lists per set-point step the
measured and predicted overshoot, rise and settling time, IAE and peak command, the fit % of
speed and command, and warnings with likely causes when they disagree beyond the stated
thresholds. ``--json`` prints the report as one object. Exit status 0 also when it warns.

The model file's rig (``servotune.kernel.rig``) gives the units: on another rig than the CE110 the
log's set-point and speed are in the rig's output unit, and the report says so. The prediction
starts from the measured state and the model's offset; a P2D model is simulated as a P2D.
"""

from __future__ import annotations

import json
import sys

from servotune.arg_types import real
from servotune.commands.rig_options import add_rig_options, rig_from_args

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
    add_rig_options(p, y_units=False)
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
    import dataclasses

    from servotune.design.on_rig import controller_in_frame
    from servotune.kernel.model import P2dModel
    from servotune.kernel.model_file import model_rig

    model, model_data = load_model_file(args.model, warn=lambda text: sys.stderr.write(f"warning: {text}\n"))
    rig = rig_from_args(model_rig(model_data), args)
    notes: list[str] = []
    p2d = P2dModel.from_dict(model_data["p2d"]) if model_data.get("structure") == "p2d" else None
    controller, ctrl_data = load_controller(args.controller)
    if ctrl_data.get("rig") and (ctrl_data["rig"].get("sensor") or {}).get("unit", "V") != rig.y_unit:
        raise InputError(f"{args.controller} acts on an output in {ctrl_data['rig']['sensor']['unit']}, the model "
                         f"{args.model} is in {rig.y_unit}")
    if args.u_range is not None:
        controller = dataclasses.replace(controller, u_min_v=rig.u_min, u_max_v=rig.u_max)  # type: ignore[type-var]
    from servotune.validation import read_closed_loop_record

    rec = read_closed_loop_record(args.log, args.time, args.setpoint, args.input, args.output, args.rpm_per_volt,
                                  y_unit=rig.y_unit)
    t, r, u, y, columns, read_notes = rec.t_s, rec.r_v, rec.u_v, rec.y_v, rec.columns, rec.notes
    # In the design frame (the identity on the CE110): the step table's RPM are the frame's.
    scale = rig.design_scale()
    frame_p2d = None if p2d is None else dataclasses.replace(p2d, gain=p2d.gain / scale)
    offset = float(model_data.get("offset") or 0.0)
    try:
        result = validate_run(controller_in_frame(controller, rig), rig.to_design(model), t, r / scale, u, y / scale,
                              u_limit_v=args.u_limit, offset_v=offset / scale, p2d=frame_p2d,
                              y_per_v=scale, y_unit=rig.y_unit, u_unit=rig.u_unit)
    except ValueError as exc:
        raise InputError(f"{args.log}: {exc}") from None
    body = result.to_dict()
    if rig.y_unit != "V":
        body = _in_rig_units(body, rig)
    report = {"model": {**model.to_dict(), "file": args.model, "structure": model_data.get("structure", "p1d")},
              "controller": args.controller, "log": {"file": args.log, "columns": columns}, **body,
              "agrees": not result.warnings}
    if rig.y_unit != "V":
        report["units"] = {"K": rig.k_unit, "y": rig.y_unit, "u": rig.u_unit}
    report["warnings"] = notes + list(read_notes) + report["warnings"]
    if args.plot:
        from servotune.plots.validation import plot_validation

        if rig.y_unit == "V":
            plot_validation(result, args.plot, title=f"{args.log}: measured against the model")
        else:
            plot_validation(result, args.plot, title=f"{args.log}: measured against the model", y_scale=scale,
                            y_label=f"output [{rig.y_unit}]")
    for w in report["warnings"]:
        sys.stderr.write(f"warning: {w}\n")
    if args.json:
        sys.stdout.write(json.dumps(json_safe(report), allow_nan=False) + "\n")
    else:
        sys.stdout.write(_summary(report))
        if args.plot:
            sys.stdout.write(f"plot written to {args.plot}\n")
    return 0


def _in_rig_units(body: dict, rig) -> dict:
    """The report's frame figures (RPM, IAE in tacho V·s) in the rig's output unit."""
    from servotune.kernel.rig import metrics_in_rig_units

    scale = rig.design_scale()
    out = dict(body)
    out["max_abs_speed_error_y"] = rig.from_design_rpm(out.pop("max_abs_speed_error_rpm"))
    steps = []
    for step in body["steps"]:
        s = {k: v for k, v in step.items() if k not in ("from_rpm", "to_rpm")}
        s["from_y"], s["to_y"] = rig.from_design_rpm(step["from_rpm"]), rig.from_design_rpm(step["to_rpm"])
        for kind in ("measured", "predicted", "difference"):
            s[kind] = metrics_in_rig_units([step[kind]], rig)[0]
            s[kind].pop("y_unit", None)
        steps.append(s)
    out["steps"] = steps
    if "diagnosis" in out and "misfit_rms" in out["diagnosis"]:
        out["diagnosis"] = {**out["diagnosis"], "misfit_rms": out["diagnosis"]["misfit_rms"] * scale,
                            "noise_sigma": out["diagnosis"]["noise_sigma"] * scale}
    return out


def _fmt(x, digits: int = 4) -> str:
    return "—" if x is None else f"{x:.{digits}g}"


def _summary(r: dict) -> str:
    f = r["fit_percent"]
    units = r.get("units") or {}
    k_unit, y_unit, u_unit = units.get("K", "V/V"), units.get("y", "V"), units.get("u", "V")
    error = (f"{r['max_abs_speed_error_rpm']:.3g} RPM" if "max_abs_speed_error_rpm" in r
             else f"{r['max_abs_speed_error_y']:.3g} {y_unit}")
    lines = [f"{r['log']['file']}: {r['n_samples']} samples against model K={r['model']['K']:.4g} {k_unit}, "
             f"T={r['model']['T']:.4g} s, L={r['model']['L']:.4g} s"
             + (" (simulated as its P2D)" if r["model"].get("structure") == "p2d" else "") + f" and {r['controller']}",
             f"fit: speed {f['speed']:.2f} %, command {f['command']:.2f} % (closed loop); "
             f"speed {f['speed_open_loop']:.2f} % (model fed the measured command)",
             f"gain ratio (plant/model) {r['gain_ratio']:.4g}, delay shift {1000 * r['delay_shift_s']:.0f} ms, "
             f"max speed error {error}"]
    if r.get("initial", {}).get("settled"):
        lines.append("the log starts settled at its first set-point: that is the initial condition, not a step")
    if r["steps"]:
        lines.append(f"{'step':11} {'at s':>6}  {'':9} {'overshoot %':>11} {'rise s':>8} {'settle s':>8} "
                     f"{'IAE ' + y_unit + '·s':>8} {'peak u ' + u_unit:>8}")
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
