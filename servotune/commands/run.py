"""``servotune run``: run a controller file on the simulated plant or on the CE110 through NI-DAQmx.

Numpy only on this path: nothing from scipy, python-control, CasADi, pandas or matplotlib is
imported (``tests/runtime/test_light_imports.py`` checks it in a fresh interpreter).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # for annotations only: the command imports the runtime when it runs
    from servotune.runtime.backends import Backend

EXIT_CODES = {"completed": 0}  # every other ending is 1, a signal 128 + its number
# The longest run the command accepts.
MAX_DURATION_S = 24 * 3600.0
# Stale hardware-timed reads in a row that end a run given --max-late 0.
STALE_READS_WITHOUT_LIMIT = 25


def add_rig_arguments(parser: argparse.ArgumentParser) -> None:
    """Options shared by ``run`` and ``experiment``: safety limits, pacing and the card's channels."""
    safety = parser.add_argument_group("safety")
    safety.add_argument("--u-limit", type=float, default=10.0, metavar="V",
                        help="clamp the command to ±V (default 10; narrowed to the controller's range and --ao-range)")
    safety.add_argument("--slew", type=float, default=None, metavar="V_PER_S",
                        help="largest |du/dt| of the command (default: no limit)")
    safety.add_argument("--max-late", type=int, default=5, metavar="N",
                        help="stop with 0 V after N consecutive late cycles, or (daq) N stale reads in a row "
                             "(0: never for late cycles, 25 stale reads; default 5)")
    safety.add_argument("--noise-band", type=float, default=None, metavar="V",
                        help="half-width of the band in which the reading counts as not moving, for the "
                             "'sensor not responding' check (default: from the first 25 readings)")
    safety.add_argument("--no-follow-check", action="store_true",
                        help="do not check the reading against the model's prediction from the commands (the "
                             "'reading does not follow the command' stop); the noise-band checks stay")
    safety.add_argument("--rt-priority", type=int, default=0, metavar="P",
                        help="run the loop under SCHED_FIFO priority P (Linux, needs CAP_SYS_NICE; default 0: off)")
    parser.add_argument("--allow-negative-gain", action="store_true",
                        help="accept a --model with K < 0 (a reverse-acting plant)")
    daq = parser.add_argument_group("daq backend (NI PCIe-6321)")
    daq.add_argument("--pacing", choices=("hardware", "software"), default=None,
                     help="daq: pace the loop by the card's AI sample clock (hardware, the default) or by the PC "
                          "(software)")
    daq.add_argument("--watchdog", type=float, default=None, metavar="S",
                     help="daq, with --watchdog-line: the card drops the drive's enable line after S s without a "
                          "cycle (0: off; default 0.25, or two samples at a longer Ts)")
    daq.add_argument("--watchdog-line", default=None, metavar="DevN/portP/lineL",
                     help="daq: the digital line wired to the drive's enable input (high = enabled), held high "
                          "during the run; the X Series watchdog acts on digital lines only, so without one no "
                          "watchdog is armed")
    daq.add_argument("--ai-channel", default="Dev1/ai0", help="tacho input channel (default Dev1/ai0)")
    daq.add_argument("--ao-channel", default="Dev1/ao0", help="motor drive output channel (default Dev1/ao0)")
    daq.add_argument("--ai-range", type=float, nargs=2, default=(-10.0, 10.0), metavar=("MIN", "MAX"),
                     help="AI range in V (default -10 10)")
    daq.add_argument("--ao-range", type=float, nargs=2, default=(-10.0, 10.0), metavar=("MIN", "MAX"),
                     help="AO range in V (default -10 10); part of the clamp")
    daq.add_argument("--terminal-config", default="RSE", choices=("RSE", "NRSE", "DIFF", "DEFAULT"),
                     help="AI terminal configuration (default RSE)")


def check_rig_arguments(args, sample_time_s: float) -> None:
    """Range checks of every numeric rig option, before anything is opened (``InputError``)."""
    from servotune.commands.loop_options import check_range
    from servotune.kernel.errors import InputError

    check_range("--u-limit", args.u_limit, 0.0, 10.0, lo_open=True)
    check_range("--slew", args.slew, 0.0, None, lo_open=True)
    check_range("--max-late", args.max_late, 0, 10**6, integer=True)
    check_range("--noise-band", args.noise_band, 0.0, 10.0, lo_open=True)
    check_range("--rt-priority", args.rt_priority, 0, 99, integer=True)
    check_range("--watchdog", args.watchdog, 0.0, 60.0)
    # The watchdog is the card's: its default must not refuse a simulated run at a long Ts.
    if args.backend == "daq" and args.watchdog and args.watchdog < 2 * sample_time_s:
        raise InputError(f"--watchdog must be 0 (off) or at least two samples ({2 * sample_time_s:g} s), "
                         f"got {args.watchdog:g}")
    for option in ("--ai-range", "--ao-range"):
        lo, hi = getattr(args, option[2:].replace("-", "_"))
        check_range(f"{option} MIN", lo, -10.0, 10.0)
        check_range(f"{option} MAX", hi, -10.0, 10.0)
        if not lo < hi:
            raise InputError(f"{option}: MIN ({lo:g}) must be below MAX ({hi:g})")
    if not args.ao_range[0] < 0.0 < args.ao_range[1]:
        raise InputError("--ao-range must contain 0 V strictly inside it (0 V is the safe output)")
    if args.backend == "sim" and args.pacing == "hardware":
        raise InputError("--pacing hardware needs the card's sample clock (--backend daq)")


def check_duration(duration_s: float, sample_time_s: float) -> None:
    """Refuse a run too short, too long, or whose record would not fit in memory (``InputError``)."""
    from servotune.commands.loop_options import check_range
    from servotune.kernel.errors import InputError
    from servotune.runtime.loop import MAX_RECORD_BYTES, record_bytes

    check_range("--duration", duration_s, 0.0, MAX_DURATION_S, lo_open=True)
    if not duration_s > 2 * sample_time_s:
        raise InputError(f"--duration must be longer than two samples ({2 * sample_time_s:g} s)")
    n = int(round(duration_s / sample_time_s))
    if record_bytes(n) > MAX_RECORD_BYTES:
        raise InputError(f"--duration {duration_s:g} s is {n} samples at Ts = {sample_time_s:g} s, whose record "
                         f"needs {record_bytes(n) / 1e9:.3g} GB (the most is {MAX_RECORD_BYTES / 1e9:.3g} GB)")


def safety_limits(args):
    """``SafetyLimits`` from the parsed options (``InputError`` if they make no sense)."""
    from servotune.kernel.errors import InputError
    from servotune.runtime.safety import SafetyLimits

    try:
        return SafetyLimits(-abs(args.u_limit), abs(args.u_limit), args.slew,
                            max_consecutive_late=max(0, args.max_late) or None, noise_band_v=args.noise_band)
    except ValueError as exc:
        raise InputError(f"safety options: {exc}") from None


def daq_backend(args, sample_time_s: float) -> Backend:
    """The DAQ backend from the parsed options."""
    from servotune.kernel.errors import InputError
    from servotune.runtime.daq_backend import DaqBackend, DaqConfig

    try:
        config = DaqConfig(args.ai_channel, args.ao_channel, args.ai_range[0], args.ai_range[1],
                           args.ao_range[0], args.ao_range[1], args.terminal_config,
                           pacing=args.pacing or "hardware", sample_time_s=sample_time_s,
                           # Default: 0.25 s, or two samples at a longer Ts.
                           watchdog_s=(max(0.25, 2 * sample_time_s) if args.watchdog is None
                                       else (args.watchdog or None)),
                           # --max-late also bounds the stale reads in a row; 0 ("never") still
                           # stops after a quarter second without a usable sample.
                           max_stale_reads=max(4, args.max_late) if args.max_late else STALE_READS_WITHOUT_LIMIT,
                           watchdog_line=args.watchdog_line)
    except ValueError as exc:
        raise InputError(f"daq options: {exc}") from None
    return DaqBackend(config)


def realtime_priority(args):
    """The ``RealtimePriority`` context of ``--rt-priority`` (``InputError`` if out of range)."""
    from servotune.kernel.errors import InputError
    from servotune.runtime.loop import RealtimePriority

    try:
        return RealtimePriority(args.rt_priority)
    except ValueError as exc:
        raise InputError(f"--rt-priority: {exc}") from None


def default_log_path(kind: str) -> str:
    return f"{kind}-{time.strftime('%Y%m%d-%H%M%S')}.csv"


def finish(result, summary: dict, as_json: bool, what: str) -> int:
    """Print the summary, say on stderr how an abnormal end happened, return the exit status.

    A failed final 0 V write is exit status 1 whatever else happened, with a line that says
    the output may still be driven and what to do.
    """
    print_summary(summary, as_json)
    if not result.safe_stop_ok:
        sys.stderr.write(f"error: the final 0 V write FAILED: the output may still be driven at about "
                         f"{result.u_v[-1]:g} V. Switch off the CE110 drive now, then run 'servotune zero --backend "
                         f"daq' (and check the card in NI MAX) before another run. ({result.reason})\n")
    if result.error:
        sys.stderr.write(f"error: the {what} stopped on an exception ({_stop_note(result)}):\n{result.error}")
    elif result.ended != "completed":
        sys.stderr.write(f"error: {result.reason} ({_stop_note(result)})\n")
    if not result.safe_stop_ok:
        return 1
    if result.log_error:  # 0 V was written, but the log the user asked for is not complete
        sys.stderr.write(f"error: {result.log_error}\n")
        return 2
    if result.ended == "signal":
        import signal

        for sig in signal.Signals:
            if sig.name in result.reason.split("stopped by signal ", 1)[-1].split(",")[0].split():
                return 128 + int(sig)
        return 130
    return EXIT_CODES.get(result.ended, 1)


def _stop_note(result) -> str:
    log = "log NOT complete" if result.log_error else "log complete"
    return f"0 V written, {log}" if result.safe_stop_ok else f"0 V NOT confirmed, {log}"


def print_summary(summary: dict, as_json: bool) -> None:
    """The summary on stdout: indented JSON, or a few readable lines."""
    from servotune.kernel.jsonfile import json_safe

    if as_json:
        sys.stdout.write(json.dumps(json_safe(summary), indent=2, allow_nan=False) + "\n")
        return
    timing = summary["timing"]
    if summary.get("safe_stop_ok", True):
        last = f"last write: {summary['final_write_v']:g} V"
    else:
        last = f"last write: FAILED, the output may still be at {summary['output_may_be_v']:g} V"
    lines = [f"ended: {summary['ended']} ({summary['reason']})",
             f"cycles: {summary['cycles']} at Ts = {summary['sample_time_s'] * 1e3:g} ms ({summary.get('pacing')} "
             f"pacing), late cycles: {summary['late_cycles']}, missed samples: {summary.get('missed_samples', 0)}, "
             f"{last}"]
    for label in ("lateness_ms", "compute_ms"):
        p = timing.get(label)
        if p:
            lines.append(f"{label[:-3]}: p50 {p['p50']:.3f} ms, p99 {p['p99']:.3f} ms, max {p['max']:.3f} ms")
    for m in summary.get("segments") or []:
        lines.append("  " + ", ".join(f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}"
                                      for k, v in m.items() if v is not None and k in _SHOWN))
    for ev in summary.get("events", []):
        lines.append(f"event at {ev['t_s']:.3f} s: {ev['message']}")
    for key in ("priority", "watchdog", "timer"):
        if summary.get(key):
            lines.append(f"{key}: {summary[key]}")
    if "follow_check" in summary:
        m = summary["follow_check"]
        if isinstance(m, dict):
            lines.append(f"follow check: on the model K {m['K']:g}, T {m['T']:g} s, L {m['L']:g} s")
        else:
            lines.append(f"follow check: {m or 'off (no model: the noise-band checks only)'}")
    if summary.get("log"):
        lines.append(f"log: {summary['log']}")
    sys.stdout.write("\n".join(lines) + "\n")


_SHOWN = ("name", "overshoot_percent", "settling_time_s", "steady_state_error_rpm", "peak_deviation_rpm",
          "recovery_time_s", "iae")


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "run", help="run a controller file on the simulated plant or the CE110 (NI-DAQmx)",
        description="Run a controller file in closed loop on the sim backend (the FOPDT plant of a model "
                    "file) or on the rig through NI-DAQmx; writes a CSV log (t, r, y, u, timing).")
    p.add_argument("controller", metavar="CTRL.json", help="controller file from 'servotune design'")
    p.add_argument("--backend", choices=("sim", "daq"), required=True)
    p.add_argument("--model", metavar="MODEL.json",
                   help="plant of the sim backend (default: the model the controller was designed for)")
    ref = p.add_mutually_exclusive_group()
    ref.add_argument("--scenario", choices=("step", "profile", "load"), default=None,
                     help="the paper's scenarios (default step)")
    ref.add_argument("--reference", metavar="REF.csv", help="set-point file with columns t and r (or r_rpm)")
    p.add_argument("--duration", type=float, metavar="S", help="run length (default: the scenario's)")
    p.add_argument("--realtime", action="store_true", help="pace the sim backend in real time (daq always is)")
    p.add_argument("--learn", action="store_true", help="PIDNN online learning (Shu's rule) with guard rails")
    p.add_argument("--learning-rate", type=float, default=None, metavar="RATE", help="learning rate (default 0.02)")
    p.add_argument("--learning-rule", choices=("shu", "model", "model-gn"), default=None,
                   help="with --learn: Shu's sign-Jacobian rule (shu, default) or the gradient through the model "
                        "the controller was designed for (runtime/learning.py): a normalised step every 10 "
                        "samples (model) or a Gauss-Newton step at each set-point change (model-gn)")
    p.add_argument("--load", type=float, metavar="V", help="load step of --scenario load [V] (sim only; default 0.3)")
    p.add_argument("--noise", type=float, default=0.0, metavar="RPM", help="sensor noise std [RPM] (sim only)")
    p.add_argument("--seed", type=int, default=0, help="seed of the sensor noise (sim)")
    p.add_argument("-o", "--output", metavar="LOG.csv", help="log file (default run-<date>-<time>.csv)")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    add_rig_arguments(p)
    p.set_defaults(func=handle)


def _plan(args):
    """Everything a run needs, validated before anything moves: (controller, data, model, ...)."""
    from servotune.commands.loop_options import check_range
    from servotune.kernel.errors import InputError
    from servotune.kernel.model_file import load_plant
    from servotune.run_setup import designed_model, learning_controller, run_signals
    from servotune.runtime.controllers import load_controller

    check_range("--noise", args.noise, 0.0, 2000.0)
    check_range("--seed", args.seed, 0, 2**63 - 1, integer=True)
    check_range("--load", args.load, -10.0, 10.0)
    check_range("--learning-rate", args.learning_rate, 0.0, 1e3, lo_open=True)
    if args.learning_rate is not None and not args.learn:
        raise InputError("--learning-rate applies to online learning only; add --learn")
    if args.learning_rule is not None and not args.learn:
        raise InputError("--learning-rule applies to online learning only; add --learn")
    controller, data = load_controller(args.controller)
    ts = controller.sample_time_s
    check_rig_arguments(args, ts)
    if args.duration is not None:
        check_duration(args.duration, ts)
    model, model_source = None, None
    plant = None  # the file's own plant (a physical motor, a P2D) for the sim backend
    if args.model:
        designed_negative = isinstance(data.get("model"), dict) and isinstance(data["model"].get("K"), (int, float)) \
            and data["model"]["K"] < 0  # a controller designed for a reverse-acting plant
        plant, model = load_plant(args.model, ts, args.allow_negative_gain or designed_negative,
                                  warn=lambda text: sys.stderr.write(f"warning: {text}\n"))
        model_source = args.model
    else:
        model = designed_model(data, args.controller)
        model_source = None if model is None else "controller file"
    if args.backend == "sim":
        if model is None:
            raise InputError(f"{args.controller} does not say which model it was designed for; give --model MODEL.json")
    else:
        if args.noise:
            raise InputError("--noise applies to the sim backend only")
        if args.load is not None:
            raise InputError("--load applies to the sim backend only; on the rig set the load on the CE110")
    signals = run_signals(ts, args.scenario, args.load, args.duration, args.reference, check_duration)
    controller_run = (learning_controller(controller, data, args.controller, args.learning_rule, args.learning_rate)
                      if args.learn else controller)
    if data.get("compensation") is not None:
        from servotune.runtime.compensation import compensated_from_file

        if args.learn:
            raise InputError(f"{args.controller} has a dead-band compensation; online learning does not take one")
        controller_run = compensated_from_file(controller_run, data, args.controller)
    return (controller, data, controller_run, model, model_source, signals.scenario, signals.reference_v,
            signals.load_v, model if plant is None else plant)


def handle(args) -> int:
    from servotune.kernel.errors import InputError
    from servotune.run_setup import designed_model
    from servotune.runtime.backends import SimBackend
    from servotune.runtime.log import check_log_path
    from servotune.runtime.loop import LoopSettings, run
    from servotune.runtime.safety import check_setpoints_holdable, effective_clamp
    from servotune.runtime.timing import WindowsTimerResolution

    controller, data, controller_run, model, model_source, scenario, reference, load, plant = _plan(args)
    # The follow check's model: the one the controller was designed for, else --model.
    follow_model = None if args.no_follow_check else (designed_model(data, args.controller) or model)
    limits = safety_limits(args)
    priority = realtime_priority(args)
    ts = controller.sample_time_s
    ao_range = tuple(args.ao_range) if args.backend == "daq" else None
    try:
        # The clamp is the intersection of --u-limit, the controller's range and the AO range;
        # a set-point it cannot hold is refused here, before any output is written.
        clamp = effective_clamp(
            limits, (getattr(controller_run, "u_min_v", -10.0), getattr(controller_run, "u_max_v", 10.0)), ao_range
        )
        if model is not None:
            check_setpoints_holdable(reference, model.gain, clamp.u_min_v, clamp.u_max_v)
    except ValueError as exc:
        raise InputError(str(exc)) from None
    log_path = args.output or default_log_path("run")
    check_log_path(log_path)
    from servotune.outputs import guard_outputs

    guard_outputs([args.controller, args.model, args.reference], [log_path])
    if not args.output:
        sys.stderr.write(f"run: logging to {log_path}\n")
    if args.backend == "sim" and model_source == "controller file":
        # Said once everything is validated, just before the loop starts.
        sys.stderr.write(f"run: simulating the model the controller was designed for "
                         f"(K={model.gain:g}, T={model.time_constant_s:g} s, L={model.dead_time_s:g} s); "
                         "give --model to use another\n")
    if args.backend == "daq" and model is None:
        sys.stderr.write("run: the controller file names no model, so set-points were not checked against the "
                         "clamp; give --model MODEL.json to check them\n")
    sys.stderr.flush()
    backend: Backend
    if args.backend == "sim":
        backend = SimBackend(plant, ts, load_v=load, noise_rpm=args.noise, seed=args.seed)
        realtime = args.realtime
    else:
        backend = daq_backend(args, ts)
        realtime = True  # the card has no virtual time: its sample clock (or the PC) paces it
    timer = WindowsTimerResolution()
    from servotune.outputs import output_folder_lock

    lock = output_folder_lock(log_path, "log")  # a second run onto this log gets an error line
    try:
        check_log_path(log_path)  # again under the lock: a crash log may have appeared meanwhile
        with priority, timer:
            result = run(controller_run, backend, reference, LoopSettings(ts, realtime), clamp, log_path,
                         model=follow_model)
    except ValueError as exc:  # e.g. the controller's range does not fit the clamp
        if isinstance(exc, InputError):
            raise
        raise InputError(str(exc)) from None
    finally:
        lock.release()

    summary = {"controller": args.controller, "kind": data.get("kind"), "method": data.get("method"),
               "compensation": data.get("compensation"),
               "backend": args.backend, "log": str(log_path),
               "model": None if model is None else {**model.to_dict(), "source": model_source},
               "scenario": None if scenario is None else scenario.name, "priority": priority.note,
               "clamp_v": [clamp.u_min_v, clamp.u_max_v], "timer": timer.note,
               "follow_check": ("off (--no-follow-check)" if args.no_follow_check else
                                None if follow_model is None else follow_model.to_dict()),
               "watchdog": getattr(backend, "watchdog_note", None), **result.summary()}
    summary["segments"] = _metrics(result, scenario, model, controller)
    if args.learn and result.final_state is not None:  # a learning wrapper (either rule)
        import numpy as np

        lo, hi = controller_run.weight_bounds
        w = np.array(result.final_state.weights)
        summary["learning"] = {
            "rule": controller_run.settings.rule,
            "step_rule": getattr(controller_run, "step_rule", None),  # the model rule's step (None: Shu's)
            "updates": result.final_state.updates,
            "fallbacks": result.final_state.fallbacks,
            "active_at_end": result.final_state.active,
            "initial_weights": controller_run.initial_weights.tolist(),
            "final_weights": w.tolist(),
            "lower_bounds": lo.tolist(),
            "upper_bounds": hi.tolist(),
            "within_bounds": bool(np.all((w >= lo) & (w <= hi))),
        }
    return finish(result, summary, args.json, "run")


def _metrics(result, scenario, model, controller):
    """Segment metrics of ``servotune.design.metrics`` for the control rows (the ``segments`` of ``servotune
    simulate --json``), or None without a scenario or a model."""
    if scenario is None or model is None or result.n_cycles < 2:
        return None
    from servotune.design.metrics import segment_metrics

    rows = result.control_rows()
    metrics = segment_metrics(result.t_s[rows], result.r_v[rows], result.y_v[rows], result.u_v[rows], scenario,
                              model, controller.u_min_v, controller.u_max_v)
    return [m.to_dict() for m in metrics]
