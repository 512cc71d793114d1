"""``servotune experiment``: open-loop records on either backend, and the static-curve fit.

``step``: an input step, logged for ``identify``. ``staircase``: levels up and down through zero,
each held ``--hold`` seconds, logged and fitted (``servotune.sysid.static_curve``: dead band per
direction, offset, gain, with intervals). ``fit-staircase LOG.csv``: the same fit of a log
recorded before (on the rig).

Numpy only, like ``servotune run``.
"""

from __future__ import annotations

import sys

from servotune.commands.run import (
    add_rig_arguments,
    check_duration,
    check_rig_arguments,
    daq_backend,
    finish,
    realtime_priority,
    safety_limits,
)


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "experiment", help="record identification data: an open-loop step on the sim backend or the rig",
        description="Open-loop experiments whose log 'servotune identify LOG.csv --time t --input u --output y' reads.")
    sub = p.add_subparsers(dest="experiment", metavar="KIND", parser_class=type(p))
    s = sub.add_parser("step", help="hold --from V, step to --to V at --at s, record for --duration s",
                       description="Hold --from volts, step to --to volts at --at seconds, record until --duration.")
    s.add_argument("--backend", choices=("sim", "daq"), required=True)
    s.add_argument("--model", metavar="MODEL.json", help="plant of the sim backend (required with --backend sim)")
    s.add_argument("--from", dest="from_v", type=float, required=True, metavar="V", help="input before the step [V]")
    s.add_argument("--to", dest="to_v", type=float, required=True, metavar="V", help="input after the step [V]")
    s.add_argument("--at", dest="at_s", type=float, default=0.5, metavar="S",
                   help="time of the step (default 0.5 s; on the rig allow >= 5 T to settle at --from)")
    s.add_argument("--duration", type=float, required=True, metavar="S", help="length of the record [s]")
    s.add_argument("--sample-time", type=float, default=0.01, metavar="S", help="Ts (default 0.01 s)")
    s.add_argument("--noise", type=float, default=0.0, metavar="RPM", help="sensor noise std [RPM] (sim only)")
    s.add_argument("--seed", type=int, default=0, help="seed of the sensor noise (sim)")
    s.add_argument("--realtime", action="store_true", help="pace the sim backend in real time (daq always is)")
    s.add_argument("-o", "--output", required=True, metavar="STEP.csv", help="log file")
    s.add_argument("--json", action="store_true", help="print the summary as JSON")
    add_rig_arguments(s)
    s.set_defaults(func=handle_step)
    c = sub.add_parser("staircase", help="hold levels up and down through zero; fit the static curve",
                       description="Hold each of --levels for --hold seconds (default: 0 to ±3 V and back), "
                                   "then fit the dead band per direction, the offset and the gain.")
    c.add_argument("--backend", choices=("sim", "daq"), required=True)
    c.add_argument("--model", metavar="MODEL.json", help="plant of the sim backend (required with --backend sim)")
    c.add_argument("--levels", metavar="V,V,...", default=None,
                   help="the command levels [V] (default 0, 0.25, 0.5, 1 … 3, back to 0, down to -3 and back)")
    c.add_argument("--hold", type=float, default=3.0, metavar="S",
                   help="time on each level (default 3 s: about 7 T of the CE110, to settle)")
    c.add_argument("--sample-time", type=float, default=0.01, metavar="S", help="Ts (default 0.01 s)")
    c.add_argument("--noise", type=float, default=0.0, metavar="RPM", help="sensor noise std [RPM] (sim only)")
    c.add_argument("--seed", type=int, default=0, help="seed of the sensor noise (sim)")
    c.add_argument("--realtime", action="store_true", help="pace the sim backend in real time (daq always is)")
    c.add_argument("-o", "--output", required=True, metavar="STAIRS.csv", help="log file")
    c.add_argument("--plot", metavar="F.png", help="write the record and the static curve")
    c.add_argument("--json", action="store_true", help="print the summary and the fit as JSON")
    add_rig_arguments(c)
    c.set_defaults(func=handle_staircase)
    f = sub.add_parser("fit-staircase", help="fit the static curve of a staircase log recorded before",
                       description="Fit dead band per direction, offset and gain to a record of held levels.")
    f.add_argument("log", metavar="LOG.csv", help="a staircase record (servotune experiment staircase -o)")
    f.add_argument("--time", default="t", help="time column (default t)")
    f.add_argument("--input", default="u", help="command column (default u)")
    f.add_argument("--output", default="y", help="speed column (default y)")
    f.add_argument("--plot", metavar="F.png", help="write the record and the static curve")
    f.add_argument("--json", action="store_true", help="print the fit as JSON")
    f.add_argument("--compensate", metavar="CTRL.json",
                   help="write a copy of this controller file with the dead-band compensation (needs -c)")
    f.add_argument("-c", "--compensated", metavar="OUT.json", help="the compensated controller file to write")
    f.add_argument("--smooth", type=float, default=0.05, metavar="V",
                   help="smooth zone of the compensation near zero (default 0.05 V)")
    f.add_argument("--fraction", type=float, default=1.0, metavar="F",
                   help="share of the dead band compensated, 0..1 (default 1)")
    f.set_defaults(func=handle_fit_staircase)
    p.set_defaults(func=lambda args: _missing_kind(p))


def _missing_kind(parser) -> int:
    parser.print_usage(sys.stderr)
    sys.stderr.write("error: no experiment given; choose one of: step, staircase, fit-staircase "
                     "(see 'servotune experiment --help')\n")
    return 2


def handle_step(args) -> int:
    from servotune.commands.loop_options import check_range
    from servotune.kernel.errors import InputError
    from servotune.kernel.model import FopdtModel
    from servotune.kernel.model_file import load_model, load_plant
    from servotune.runtime.backends import Backend, SimBackend
    from servotune.runtime.experiment import StepExperiment, run_step_experiment
    from servotune.runtime.log import check_log_path
    from servotune.runtime.timing import WindowsTimerResolution

    check_range("--sample-time", args.sample_time, 1e-4, 1.0)
    check_range("--from", args.from_v, -10.0, 10.0)
    check_range("--to", args.to_v, -10.0, 10.0)
    check_range("--at", args.at_s, 0.0, None)
    check_range("--noise", args.noise, 0.0, 2000.0)
    check_range("--seed", args.seed, 0, 2**63 - 1, integer=True)
    check_rig_arguments(args, args.sample_time)
    check_duration(args.duration, args.sample_time)
    if args.from_v == args.to_v:
        raise InputError(f"--from and --to are both {args.from_v:g} V: a step of size zero excites nothing to identify")
    try:
        experiment = StepExperiment(args.from_v, args.to_v, args.at_s, args.duration, args.sample_time)
    except ValueError as exc:
        raise InputError(str(exc)) from None
    limits = safety_limits(args)
    priority = realtime_priority(args)
    model: FopdtModel | None
    backend: Backend
    if args.backend == "sim":
        if not args.model:
            raise InputError("--backend sim needs --model MODEL.json (the plant to simulate)")
        plant, model = load_plant(args.model, experiment.sample_time_s, args.allow_negative_gain)
        backend = SimBackend(plant, experiment.sample_time_s, noise_rpm=args.noise, seed=args.seed,
                             u0_v=experiment.from_v)
        realtime = args.realtime
    else:
        if args.noise:
            raise InputError("--noise applies to the sim backend only")
        model = load_model(args.model, experiment.sample_time_s, args.allow_negative_gain) if args.model else None
        backend = daq_backend(args, experiment.sample_time_s)
        realtime = True
    check_log_path(args.output)
    from servotune.outputs import guard_outputs

    guard_outputs([args.model], [args.output])
    from servotune.outputs import output_folder_lock

    lock = output_folder_lock(args.output, "log")  # a second experiment onto this log gets an error line
    try:
        check_log_path(args.output)  # again under the lock
        with priority, WindowsTimerResolution() as timer:
            result = run_step_experiment(experiment, backend, args.output, realtime, limits,
                                         model=None if args.no_follow_check else model)
    except ValueError as exc:
        if isinstance(exc, InputError):
            raise
        raise InputError(str(exc)) from None
    finally:
        lock.release()
    summary = {"experiment": "step", "backend": args.backend, "from_v": args.from_v, "to_v": args.to_v,
               "at_s": args.at_s, "duration_s": args.duration, "log": args.output,
               "model": None if model is None else model.to_dict(), "priority": priority.note,
               "timer": timer.note, "watchdog": getattr(backend, "watchdog_note", None), **result.summary()}
    return finish(result, summary, args.json, "experiment")


def _levels(text: str | None) -> tuple:
    from servotune.kernel.errors import InputError
    from servotune.runtime.experiment import DEFAULT_STAIRCASE_V

    if text is None:
        return DEFAULT_STAIRCASE_V
    try:
        levels = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise InputError(f"--levels {text!r}: give comma-separated volts, e.g. 0,0.5,1,-0.5,-1,0") from None
    if len(levels) < 2 or not all(-10.0 <= v <= 10.0 for v in levels):
        raise InputError(f"--levels {text!r}: give at least two levels within [-10, 10] V")
    return levels


def handle_staircase(args) -> int:
    from servotune.commands.loop_options import check_range
    from servotune.kernel.errors import InputError
    from servotune.kernel.model import FopdtModel
    from servotune.kernel.model_file import load_model, load_plant
    from servotune.runtime.backends import Backend, SimBackend
    from servotune.runtime.experiment import StaircaseExperiment, run_step_experiment
    from servotune.runtime.log import check_log_path
    from servotune.runtime.timing import WindowsTimerResolution

    check_range("--sample-time", args.sample_time, 1e-4, 1.0)
    check_range("--hold", args.hold, 0.0, 600.0, lo_open=True)
    check_range("--noise", args.noise, 0.0, 2000.0)
    check_range("--seed", args.seed, 0, 2**63 - 1, integer=True)
    check_rig_arguments(args, args.sample_time)
    if args.plot:
        from servotune.plots.style import require_png

        require_png(args.plot)
    try:
        experiment = StaircaseExperiment(_levels(args.levels), args.hold, args.sample_time)
    except ValueError as exc:
        raise InputError(str(exc)) from None
    check_duration(experiment.duration_s, args.sample_time)
    limits = safety_limits(args)
    priority = realtime_priority(args)
    backend: Backend
    model: FopdtModel | None
    if args.backend == "sim":
        if not args.model:
            raise InputError("--backend sim needs --model MODEL.json (the plant to simulate)")
        plant, model = load_plant(args.model, experiment.sample_time_s, args.allow_negative_gain)
        backend = SimBackend(plant, experiment.sample_time_s, noise_rpm=args.noise, seed=args.seed,
                             u0_v=experiment.initial_v)
        realtime = args.realtime
    else:
        if args.noise:
            raise InputError("--noise applies to the sim backend only")
        model = load_model(args.model, experiment.sample_time_s, args.allow_negative_gain) if args.model else None
        backend = daq_backend(args, experiment.sample_time_s)
        realtime = True
    check_log_path(args.output)
    from servotune.outputs import guard_outputs

    guard_outputs([args.model], [args.output, args.plot])
    try:
        with priority, WindowsTimerResolution() as timer:
            result = run_step_experiment(experiment, backend, args.output, realtime, limits)
    except ValueError as exc:
        if isinstance(exc, InputError):
            raise
        raise InputError(str(exc)) from None
    summary = {"experiment": "staircase", "backend": args.backend, "levels_v": list(experiment.levels_v),
               "hold_s": experiment.hold_s, "duration_s": experiment.duration_s, "log": args.output,
               "model": None if model is None else model.to_dict(), "priority": priority.note,
               "timer": timer.note, "watchdog": getattr(backend, "watchdog_note", None), **result.summary()}
    if result.ended == "completed":
        summary["static_curve"] = _fit_and_plot(result.t_s, result.u_v, result.y_v, args.plot, args.output,
                                                args.json)
    return finish(result, summary, args.json, "experiment")


def _fit_and_plot(t, u, y, plot, source, as_json: bool) -> dict | None:
    """Fit the static curve; print it (text mode) and draw it. A record that allows no fit is a warning."""
    from servotune.kernel.errors import InputError
    from servotune.sysid.static_curve import fit_static_curve

    try:
        curve = fit_static_curve(t, u, y)
    except InputError as exc:
        sys.stderr.write(f"warning: no static curve: {exc}\n")
        return None
    if plot:
        from servotune.plots.static_curve import plot_static_curve

        plot_static_curve(t, u, y, curve, plot, title=f"{source}: staircase")
    if not as_json:
        print(static_curve_summary(curve))
    return curve.to_dict()


def static_curve_summary(curve) -> str:
    """The fit in a few lines (intervals are 95 %)."""
    def iv(key: str, scale: float = 1.0, fmt: str = "+.1f") -> str:
        lo, hi = curve.ci95[key]
        return f"[{lo * scale:{fmt}}, {hi * scale:{fmt}}]"

    lines = [f"static curve: K {curve.gain:.4g} {iv('gain', fmt='.4g')}"]
    if curve.zero_up_v is not None:
        lines.append(f"  zero speed forward at u = {1000 * curve.zero_up_v:+.1f} mV {iv('zero_up_v', 1000)}")
    if curve.zero_down_v is not None:
        lines.append(f"  zero speed backward at u = {1000 * curve.zero_down_v:+.1f} mV {iv('zero_down_v', 1000)}")
    if curve.dead_band_v is not None:
        lines.append(f"  dead band ±{1000 * curve.dead_band_v:.1f} mV {iv('dead_band_v', 1000)}, "
                     f"offset {1000 * curve.offset_v:+.1f} mV {iv('offset_v', 1000)} (add it to the command)")
    for name, bracket in (("forward", curve.breakaway_up_v), ("backward", curve.breakaway_down_v)):
        if bracket is not None:
            lo, hi = bracket
            lines.append(f"  breakaway {name} from rest: stuck at {'-' if lo is None else f'{lo:g} V'}, "
                         f"moved at {'-' if hi is None else f'{hi:g} V'}")
    lines += [f"warning: {w}" for w in curve.warnings]
    return "\n".join(lines)


def handle_fit_staircase(args) -> int:
    import json

    from servotune.kernel.jsonfile import json_safe
    from servotune.sysid.csvload import read_step_csv

    if args.plot:
        from servotune.plots.style import require_png

        require_png(args.plot)
    from servotune.kernel.errors import InputError
    from servotune.outputs import guard_outputs

    if bool(args.compensate) != bool(args.compensated):
        raise InputError("--compensate CTRL.json and -c OUT.json go together")
    guard_outputs([args.log, args.compensate], [args.plot, args.compensated])
    record = read_step_csv(args.log, time=args.time, input=args.input, output=args.output)
    from servotune.sysid.static_curve import fit_static_curve

    curve = fit_static_curve(record.t_s, record.u_v, record.y_v)
    compensation = None
    if args.compensate:
        from servotune.kernel.controller_file import load_controller_file, write_controller_file
        from servotune.runtime.compensation import DeadBandCompensation

        _, data = load_controller_file(args.compensate)
        try:
            comp = DeadBandCompensation.from_static_curve(curve, args.smooth, args.fraction)
        except ValueError as exc:
            raise InputError(f"--compensate: {exc}") from None
        compensation = comp.to_dict()
        data = {k: v for k, v in data.items() if k != "schema"}
        write_controller_file(args.compensated, {**data, "compensation": compensation,
                                                 "compensation_source": str(args.log)})
    if args.plot:
        from servotune.plots.static_curve import plot_static_curve

        plot_static_curve(record.t_s, record.u_v, record.y_v, curve, args.plot, title=f"{args.log}: staircase")
    if args.json:
        print(json.dumps(json_safe({"log": args.log, **curve.to_dict(), "compensation": compensation}), indent=2,
                         allow_nan=False))
    else:
        print(static_curve_summary(curve))
        if compensation is not None:
            print(f"compensation: wrote {args.compensated} (offset {1000 * compensation['offset_v']:+.1f} mV, "
                  f"dead band ±{1000 * compensation['dead_band_v']:.1f} mV, smooth ±{compensation['smooth_v']:g} V)")
    return 0
