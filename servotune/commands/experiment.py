"""``servotune experiment step``: an open-loop input step on either backend, logged for ``identify``.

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
    p.set_defaults(func=lambda args: _missing_kind(p))


def _missing_kind(parser) -> int:
    parser.print_usage(sys.stderr)
    sys.stderr.write("error: no experiment given; choose one of: step (see 'servotune experiment --help')\n")
    return 2


def handle_step(args) -> int:
    from servotune.commands.loop_options import check_range
    from servotune.kernel.errors import InputError
    from servotune.kernel.model import FopdtModel
    from servotune.kernel.model_file import load_model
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
        model = load_model(args.model, experiment.sample_time_s, args.allow_negative_gain)
        backend = SimBackend(model, experiment.sample_time_s, noise_rpm=args.noise, seed=args.seed,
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
