"""``servotune autotune``: probe, step experiment, identify, robust design, verified closed-loop runs, narrow, redesign.

Contract::

    servotune autotune --backend sim|daq [--model PLANT.json] --setpoint RPM [--band PERCENT] -o OUT/
                       [--noise RPM] [--seed N] [--max-iterations N] [--overshoot-ceiling PERCENT]
                       [--margin K,T,L] [--json] [rig options of 'servotune run']

The library does the work (``servotune.autotune``); this parses, checks, and writes the report.
``OUT`` must be new or empty (no file in it is replaced). It receives ``probe.csv``,
``step.csv``, ``model_step.json``, ``iterN_controller.json``, ``iterN_run.csv``,
``iterN_model.json``, ``controller.json`` (the final controller, ``servotune design``'s schema),
``report.md``, ``autotune.png`` and ``autotune.json``. A second autotune into the same folder is
refused while this one holds its lock. Every rig step ends with a final 0 V write that is checked:
if one fails, the tuning stops there (no rest, no further step), stderr says that the output may
still be driven, at which value, and to run ``servotune zero``; ``report.md`` and ``autotune.json``
record it; exit status 1. SIGINT, SIGTERM, SIGHUP or SIGQUIT during a run stop it at 0 V (during a
design, the design), the report is written for what was done, and the exit status is 128 + the
signal's number as for ``servotune run``. Exit 1 if no controller ran safely.
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

from servotune.commands.run import add_rig_arguments, check_rig_arguments, daq_backend, realtime_priority


def register(subparsers) -> None:
    p = subparsers.add_parser("autotune", help="tune a controller on the rig or a simulated plant: experiment, "
                                               "identify, robust design, verified runs that narrow the model",
                              description=__doc__.splitlines()[0])
    p.add_argument("--backend", choices=("sim", "daq"), required=True)
    p.add_argument("--model", metavar="PLANT.json",
                   help="sim: the simulated plant (its truth is used only inside the backend)")
    p.add_argument("--setpoint", type=float, required=True, metavar="RPM",
                   help="operating point [RPM]; the profile is RPM, 2×RPM, RPM")
    p.add_argument("--band", type=float, default=2.0, metavar="PERCENT",
                   help="settling band of the measured metrics [%% of the step] (default 2, the design's)")
    p.add_argument("-o", "--out", required=True, metavar="OUT", help="folder for every file (new or empty)")
    p.add_argument("--noise", type=float, default=None, metavar="RPM",
                   help="sim: tacho noise std [RPM] (default 0.5)")
    p.add_argument("--seed", type=int, default=0, help="sim: seed of the noise")
    p.add_argument("--max-iterations", type=int, default=5, metavar="N", help="closed-loop runs at most (default 5)")
    p.add_argument("--overshoot-ceiling", type=float, default=5.0, metavar="PERCENT",
                   help="largest overshoot any verified design or run may have (default 5)")
    p.add_argument("--margin", default=None, metavar="K,T,L",
                   help="widening of the step experiment's 95%% intervals for the first robust design, %% of "
                        "each estimate (default 10,10,20: unmodelled change)")
    p.add_argument("--design", choices=("pid", "pidnn"), default="pid",
                   help="what is designed over the envelope: the 2-DOF PID the pipeline recommends (default) or "
                        "the PIDNN with the I neuron's anti-windup")
    p.add_argument("--json", action="store_true", help="print autotune.json on stdout")
    add_rig_arguments(p)
    p.set_defaults(func=run)


def _settings(args):
    from servotune.autotune import AutotuneSettings
    from servotune.kernel.errors import InputError

    options = {"setpoint_rpm": args.setpoint, "band_percent": args.band, "u_limit_v": abs(args.u_limit),
               "slew_v_per_s": args.slew, "max_consecutive_late": max(0, args.max_late) or None,
               "overshoot_ceiling_percent": args.overshoot_ceiling, "max_iterations": args.max_iterations,
               "follow_check": not args.no_follow_check,
               "envelope": True}  # the designs hold the whole envelope, not only the run's profile
    if args.margin is not None:
        try:
            values = tuple(float(v) / 100.0 for v in args.margin.split(","))
        except ValueError:
            values = ()
        if len(values) != 3:
            raise InputError(f"--margin must be three percentages K,T,L, got {args.margin!r}")
        options["first_margin"] = values
    for name, value in (("--setpoint", args.setpoint), ("--band", args.band),
                        ("--overshoot-ceiling", args.overshoot_ceiling)):
        if not math.isfinite(value):
            raise InputError(f"{name} must be a finite number, got {value:g}")
    try:
        return AutotuneSettings(**options)
    except ValueError as exc:
        text = str(exc)
        for key, flag in (("setpoint_rpm", "--setpoint [RPM]"), ("band_percent", "--band [%]"),
                          ("overshoot_ceiling_percent", "--overshoot-ceiling [%]"),
                          ("max_iterations", "--max-iterations"), ("first_margin", "--margin (as fractions)")):
            text = text.replace(key, flag)
        raise InputError(text) from None


def _check_out(out: Path) -> None:
    from servotune.kernel.errors import InputError

    if out.exists():
        if not out.is_dir():
            raise InputError(f"{out}: -o exists and is not a folder")
        if any(out.iterdir()):
            raise InputError(f"{out}: folder exists and is not empty; give a new or empty folder")
    elif out.parent.exists() and not out.parent.is_dir():
        raise InputError(f"{out}: {out.parent} is not a folder")


def _check_model_rig(args, ts: float) -> None:
    """The model file's rig (``servotune.kernel.rig``) must be one autotune drives: a ±U V drive
    of at least ``--u-limit``, its speed in tacho volts; another rig is one error line, not a
    plant in rpm or degC simulated as if it were tacho volts."""
    from servotune.kernel.errors import InputError
    from servotune.kernel.model_file import load_model_file, model_rig

    rig = model_rig(load_model_file(args.model, ts, args.allow_negative_gain)[1])
    if rig.y_unit != "V" or rig.u_min != -rig.u_max or abs(args.u_limit) > rig.u_max:
        raise InputError(f"{args.model}: autotune drives ±{abs(args.u_limit):g} V with the speed in tacho volts (the "
                         f"CE110); this model's rig has its output in {rig.y_unit} and its input in [{rig.u_min:g}, "
                         f"{rig.u_max:g}] {rig.u_unit}: tune it with identify, design, simulate and run")


def run(args) -> int:
    from servotune.autotune import AutotuneSettings
    from servotune.commands.loop_options import check_range
    from servotune.kernel.errors import InputError
    from servotune.kernel.model_file import load_plant

    check_rig_arguments(args, AutotuneSettings.sample_time_s)  # the rig options' own messages first
    settings = _settings(args)
    ts = settings.sample_time_s
    check_range("--seed", args.seed, 0, 2**63 - 1, integer=True)
    if args.backend == "sim":
        if not args.model:
            raise InputError("--backend sim needs --model PLANT.json (the plant to simulate)")
        noise = 0.5 if args.noise is None else args.noise
        check_range("--noise", noise, 0.0, 2000.0)
        truth, _ = load_plant(args.model, ts, args.allow_negative_gain)  # a physical motor runs as itself
        _check_model_rig(args, ts)

        def factory(i: int):
            from servotune.runtime.backends import SimBackend

            return SimBackend(truth, ts, noise_rpm=noise, seed=args.seed + i)
    else:
        if args.noise is not None:
            raise InputError("--noise applies to the sim backend only")
        if args.model:
            raise InputError("--model names the simulated plant; the rig needs none")

        def factory(i: int):  # noqa: ARG001 - one fresh card session per rig step
            return daq_backend(args, ts)
    out = Path(args.out)
    _check_out(out)
    priority = realtime_priority(args)
    from servotune.outputs import output_folder_lock

    if out.parent != out and not out.parent.exists():
        out.parent.mkdir(parents=True, exist_ok=True)
    lock = output_folder_lock(out)  # a second autotune into this folder gets an error line
    try:
        _check_out(out)  # again under the lock: another autotune may have filled it meanwhile
        out.mkdir(parents=True, exist_ok=True)
        return _tune(args, factory, settings, out, priority)
    finally:
        lock.release()


def _designer(name: str):
    from servotune.autotune import design_pid, design_pidnn

    return {"pid": design_pid, "pidnn": design_pidnn}[name]  # "pid" is also the library's default


def _driven_line(what: str, value: float) -> str:
    what = " ".join(what.split())  # one line, whatever the driver's message held
    return (f"error: {what}: the output may still be driven at {value:g} V. Switch off the CE110 drive now, then "
            "run 'servotune zero --backend daq' before another run\n")


def _tune(args, factory, settings, out: Path, priority) -> int:
    from servotune.autotune import RigStepFailed, autotune
    from servotune.autotune_report import write_report, write_stop_report
    from servotune.runtime.timing import WindowsTimerResolution

    def progress(text: str) -> None:
        sys.stderr.write(f"progress: {text}\n")
        sys.stderr.flush()

    steps: list = []
    try:
        with priority, WindowsTimerResolution():
            # The default designer (the 2-DOF PID over the envelope) is the library's own default.
            extra = {} if args.design == "pid" else {"designer": _designer(args.design)}
            result = autotune(factory, settings, out, progress=progress, rig_steps=steps, **extra)
    except KeyboardInterrupt as exc:  # between rig steps (a run or a design stops on its own)
        from servotune.interrupts import interrupt_signal

        write_stop_report(out, "interrupted between rig steps", steps, interrupt_signal(exc))
        raise
    except RigStepFailed as exc:
        from servotune.autotune import _signal_number

        signum = _signal_number(exc.result)
        write_stop_report(out, str(exc), exc.steps, signum)
        if exc.output_may_be_v is not None:
            sys.stderr.write(_driven_line(f"{exc} (the final 0 V write FAILED; logs in {out})", exc.output_may_be_v))
            return 1
        sys.stderr.write(f"error: {exc} (0 V written; logs and report in {out})\n")
        return 128 + signum if signum else 1
    write_report(result, out)
    if args.json:
        from servotune.kernel.jsonfile import json_safe

        sys.stdout.write(json.dumps(json_safe(result.to_dict()), indent=2, allow_nan=False) + "\n")
    else:
        for it in result.iterations:
            sys.stdout.write(f"run {it.index} ({it.design.stage}): overshoot {it.overshoot_percent:.3g} %, "
                             f"worst settling ratio {it.settling_ratio:.3g} (noise-separated; the log as it is: "
                             f"{it.raw_overshoot_percent:.3g} %, {it.raw_settling_ratio:.3g}): {it.outcome}\n")
        sys.stdout.write(f"stopped: {result.stopped}\n")
        if result.final_index:
            sys.stdout.write(f"final controller: {out / 'controller.json'} (run {result.final_index})\n")
        sys.stdout.write(f"report: {out / 'report.md'}\n")
    if result.output_may_be_v is not None:
        sys.stderr.write(_driven_line(f"stopped: {result.stopped}; see {out / 'report.md'}", result.output_may_be_v))
        return 1
    if result.signal_number:
        sys.stderr.write(f"error: stopped by a signal ({result.stopped}); the output is at 0 V\n")
        return 128 + result.signal_number
    if result.final_index is None:
        sys.stderr.write(f"error: no controller ran safely ({result.stopped}); see {out / 'report.md'}\n")
        return 1
    return 0
