"""``servotune run``: run a controller file on the simulated plant or on the CE110 through NI-DAQmx.

Numpy only on this path: nothing from scipy, python-control, CasADi, pandas or matplotlib is
imported (``tests/runtime/test_light_imports.py`` checks it in a fresh interpreter).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

from servotune.commands.rig_options import add_rig_options, rig_from_args
from servotune.kernel.rig import CE110, Rig, metrics_in_rig_units, rig_from_dict

if TYPE_CHECKING:  # for annotations only: the command imports the runtime when it runs
    from servotune.kernel.contract import Controller, RangedController
    from servotune.kernel.model import FopdtModel, P2dModel
    from servotune.kernel.motor import Ce110Motor
    from servotune.run_setup import RunSignals
    from servotune.runtime.backends import Backend
    from servotune.runtime.options import RigOptions

EXIT_CODES = {"completed": 0}  # every other ending is 1, a signal 128 + its number
# The longest run the command accepts.
MAX_DURATION_S = 24 * 3600.0


def add_rig_arguments(parser: argparse.ArgumentParser, u_limit_default: float | None = 10.0) -> None:
    """Options shared by ``run``, ``experiment`` and ``autotune``: safety limits, pacing and the card's channels.

    Parameters
    ----------
    parser : argparse.ArgumentParser
        The sub-command's parser.
    u_limit_default : float or None
        The default of ``--u-limit`` (None: the rig's actuator range, as ``run`` reads it from the
        controller file).
    """
    safety = parser.add_argument_group("safety")
    default = ("the rig's actuator range (the controller file's; the CE110's 10 V)" if u_limit_default is None
               else f"{u_limit_default:g}")
    safety.add_argument("--u-limit", type=float, default=u_limit_default, metavar="V",
                        help=f"clamp the command to ±V (default {default}; narrowed to the controller's range and "
                             "--ao-range)")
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


def check_rig_arguments(args, sample_time_s: float, rig: Rig = CE110) -> None:
    """Range checks of every numeric rig option, before anything is opened (``InputError``).

    ``--u-limit`` may reach the rig's actuator range (10 V on the CE110), ``--noise-band`` ten
    design steps of its sensor (10 tacho V on the CE110).
    """
    from servotune.commands.loop_options import check_range
    from servotune.kernel.errors import InputError

    check_range("--u-limit", args.u_limit, 0.0, max(abs(rig.u_min), abs(rig.u_max)), lo_open=True)
    check_range("--slew", args.slew, 0.0, None, lo_open=True)
    check_range("--max-late", args.max_late, 0, 10**6, integer=True)
    check_range("--noise-band", args.noise_band, 0.0, 10.0 * rig.design_scale(), lo_open=True)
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


def rig_options(args, rig: Rig = CE110) -> RigOptions:
    """The runtime's ``RigOptions`` from the parsed options, built once (``InputError`` if they make no sense).

    Parameters
    ----------
    args : argparse.Namespace
        The options of :func:`add_rig_arguments` (after :func:`check_rig_arguments`).
    rig : Rig
        The rig the run drives (the controller file's; the CE110 by default).

    Returns
    -------
    RigOptions
    """
    from servotune.kernel.errors import InputError
    from servotune.runtime.options import RigOptions

    try:
        return RigOptions(rig, None if args.u_limit is None else abs(args.u_limit), args.slew, max(0, args.max_late),
                          args.noise_band, not getattr(args, "no_follow_check", False), args.rt_priority,
                          args.pacing, args.watchdog, args.watchdog_line, args.ai_channel, args.ao_channel,
                          tuple(args.ai_range), tuple(args.ao_range), args.terminal_config)
    except ValueError as exc:
        raise InputError(f"safety options: {exc}") from None


def safety_limits(args):
    """``SafetyLimits`` from the parsed options (``InputError`` if they make no sense)."""
    from servotune.kernel.errors import InputError

    options = rig_options(args)
    try:
        return options.safety_limits()
    except ValueError as exc:
        raise InputError(f"safety options: {exc}") from None


def daq_backend(args, sample_time_s: float, rig: Rig = CE110) -> Backend:
    """The DAQ backend from the parsed options."""
    from servotune.kernel.errors import InputError

    options = rig_options(args, rig)
    try:
        return options.daq_backend(sample_time_s)
    except ValueError as exc:
        raise InputError(f"daq options: {exc}") from None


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
          "steady_state_error_y", "peak_deviation_y", "recovery_time_s", "iae")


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
    p.add_argument("--noise", type=float, default=0.0, metavar="RPM",
                   help="sensor noise std [RPM; on another rig, its output unit] (sim only)")
    p.add_argument("--seed", type=int, default=0, help="seed of the sensor noise (sim)")
    p.add_argument("-o", "--output", metavar="LOG.csv", help="log file (default run-<date>-<time>.csv)")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    add_rig_arguments(p, u_limit_default=None)
    add_rig_options(p)
    p.set_defaults(func=handle)


@dataclass(frozen=True)
class RunPlan:
    """Everything a run needs, validated before anything moves (:func:`_plan`).

    Attributes
    ----------
    controller : Controller
        As the file gives it (its range and Ts).
    data : dict
        The controller-file object.
    controller_run : Controller
        What runs: ``controller`` with online learning or its dead-band compensation, as asked.
    rig : Rig
        The rig driven: the controller file's (else ``--model``'s, else the CE110), with
        ``--u-range`` / ``--y-units`` applied.
    options : RigOptions
        The rig options, built once.
    model : FopdtModel or None
        ``--model``'s FOPDT, else the one the controller was designed for [the rig's units].
    model_source : str or None
        Where ``model`` comes from (``--model``'s path, or ``"controller file"``).
    plant : object or None
        What the sim backend simulates (the model file's own plant: a motor, a P2D; else ``model``).
    follow_model : FopdtModel or None
        The follow check's model (None with ``--no-follow-check``).
    signals : RunSignals
        The set-point [the rig's output unit] and the load of every sample.
    offset_y : float
        The output at rest under 0 command: ``--model``'s identified offset for a sensor in its
        own unit (a heater's ambient), else 0 (a tacho in converter volts runs from rest at 0 V).
    """

    controller: RangedController
    data: dict
    controller_run: Controller
    rig: Rig
    options: RigOptions
    model: FopdtModel | None
    model_source: str | None
    plant: FopdtModel | P2dModel | Ce110Motor | None
    follow_model: FopdtModel | None
    signals: RunSignals
    offset_y: float = 0.0


def _check_run_arguments(args) -> None:
    """The run's own options (noise, seed, load, learning), before any file is read."""
    from servotune.commands.loop_options import check_range
    from servotune.kernel.errors import InputError

    check_range("--noise", args.noise, 0.0, 2000.0)
    check_range("--seed", args.seed, 0, 2**63 - 1, integer=True)
    check_range("--load", args.load, -10.0, 10.0)
    check_range("--learning-rate", args.learning_rate, 0.0, 1e3, lo_open=True)
    if args.learning_rate is not None and not args.learn:
        raise InputError("--learning-rate applies to online learning only; add --learn")
    if args.learning_rule is not None and not args.learn:
        raise InputError("--learning-rule applies to online learning only; add --learn")


def _plan(args) -> RunPlan:
    """Everything a run needs, validated before anything moves."""
    from servotune.run_setup import designed_model, run_signals
    from servotune.runtime.controllers import load_controller

    _check_run_arguments(args)
    controller, data = load_controller(args.controller)
    ts = controller.sample_time_s
    file_rig = _controller_rig(data, args.controller)
    check_rig_arguments(args, ts, rig_from_args(file_rig or CE110, args))
    if args.duration is not None:
        check_duration(args.duration, ts)
    plant, model, model_source, model_data = _plant_and_model(args, data, ts)
    model_rig = None if model_data is None else _model_rig(model_data)
    rig = _run_rig(args, file_rig, model_rig)
    if file_rig is None and model_rig is not None:  # an older controller file: --model's rig
        check_rig_arguments(args, ts, rig)
    _check_backend_arguments(args, model)
    # The offset is simulated for a sensor in its own unit (a heater's ambient); a tacho in converter
    # volts runs from rest at 0 V, as the CE110's always has.
    offset = 0.0 if rig.output_in_converter_volts or model_data is None else _model_offset(model_data)
    signals = run_signals(ts, args.scenario, args.load, args.duration, args.reference, check_duration, rig, offset)
    follow_model = None if args.no_follow_check else (designed_model(data, args.controller) or model)
    return RunPlan(controller, data, _controller_to_run(controller, data, args), rig, rig_options(args, rig), model,
                   model_source, model if plant is None else plant, follow_model, signals, offset)


def _model_rig(model_data: dict) -> Rig:
    from servotune.kernel.model_file import model_rig

    return model_rig(model_data)


def _model_offset(model_data: dict) -> float:
    """A model file's identified offset (the output at 0 command), 0 when it gives none."""
    value = model_data.get("offset")
    if isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value):
        return float(value)
    return 0.0


def _controller_rig(data: dict, where: str) -> Rig | None:
    """The rig a controller file records, or None (a file written before the key existed)."""
    from servotune.kernel.errors import InputError

    if data.get("rig") is None:
        return None
    try:
        return rig_from_dict(data["rig"])
    except ValueError as exc:
        raise InputError(f"{where}: {exc}") from None


def _plant_and_model(args, data: dict, ts: float):
    """(sim plant or None, FOPDT model or None, its source, ``--model``'s file object or None)."""
    from servotune.kernel.model_file import load_model_file, load_plant
    from servotune.run_setup import designed_model

    if args.model:
        designed_negative = isinstance(data.get("model"), dict) and isinstance(data["model"].get("K"), (int, float)) \
            and data["model"]["K"] < 0  # a controller designed for a reverse-acting plant
        allow = args.allow_negative_gain or designed_negative
        plant, model = load_plant(args.model, ts, allow, warn=lambda text: sys.stderr.write(f"warning: {text}\n"))
        return plant, model, args.model, load_model_file(args.model, ts, allow)[1]
    designed = designed_model(data, args.controller)
    return None, designed, None if designed is None else "controller file", None


def _run_rig(args, file_rig: Rig | None, model_rig: Rig | None) -> Rig:
    """The rig the run drives, with the command line's overrides; ``InputError`` where they disagree."""
    from servotune.kernel.errors import InputError

    if file_rig is not None and model_rig is not None and model_rig.y_unit != file_rig.y_unit:
        raise InputError(f"{args.controller} acts on an output in {file_rig.y_unit}, the model {args.model} is in "
                         f"{model_rig.y_unit}: design the controller for this model")
    rig = rig_from_args(file_rig or model_rig or CE110, args)
    if file_rig is not None and rig.y_unit != file_rig.y_unit:
        raise InputError(f"--y-units {rig.y_unit}: {args.controller} was designed for an output in {file_rig.y_unit} "
                         "(its gains act on that unit); design a controller for this rig")
    return rig


def _check_backend_arguments(args, model: FopdtModel | None) -> None:
    from servotune.kernel.errors import InputError

    if args.backend == "sim":
        if model is None:
            raise InputError(f"{args.controller} does not say which model it was designed for; give --model MODEL.json")
        return
    if args.noise:
        raise InputError("--noise applies to the sim backend only")
    if args.load is not None:
        raise InputError("--load applies to the sim backend only; on the rig set the load on the CE110")


def _controller_to_run(controller, data: dict, args):
    """The controller with online learning (``--learn``) or the file's dead-band compensation."""
    from servotune.kernel.errors import InputError
    from servotune.run_setup import learning_controller

    controller_run = (learning_controller(controller, data, args.controller, args.learning_rule, args.learning_rate)
                      if args.learn else controller)
    if data.get("compensation") is not None:
        from servotune.runtime.compensation import compensated_from_file

        if args.learn:
            raise InputError(f"{args.controller} has a dead-band compensation; online learning does not take one")
        controller_run = compensated_from_file(controller, data, args.controller)  # (no learning, above)
    return controller_run


def _clamp(plan: RunPlan, args):
    """The run's ``SafetyLimits``: the clamp is the intersection of the rig's actuator range (or
    ``--u-limit``), the controller's range and the AO range; a set-point it cannot hold is refused here,
    before any output is written."""
    from servotune.kernel.errors import InputError
    from servotune.runtime.safety import check_setpoints_holdable, effective_clamp

    daq = args.backend == "daq"
    ctrl, rig = plan.controller_run, plan.rig
    try:
        clamp = effective_clamp(plan.options.safety_limits(daq),
                                (getattr(ctrl, "u_min_v", -10.0), getattr(ctrl, "u_max_v", 10.0)),
                                tuple(args.ao_range) if daq else None)
        if plan.model is not None:
            check_setpoints_holdable(plan.signals.reference_v - plan.offset_y, plan.model.gain, clamp.u_min_v,
                                     clamp.u_max_v, rig.y_unit, rig.u_unit)
    except ValueError as exc:
        raise InputError(str(exc)) from None
    return clamp


def _log_path(args) -> str:
    """The log to write, checked (and every input protected from being written over)."""
    from servotune.outputs import guard_outputs
    from servotune.runtime.log import check_log_path

    log_path = args.output or default_log_path("run")
    check_log_path(log_path)
    guard_outputs([args.controller, args.model, args.reference], [log_path])
    return log_path


def _say_before(plan: RunPlan, args, log_path: str) -> None:
    """What the user should know before the loop starts, said once everything is validated."""
    if not args.output:
        sys.stderr.write(f"run: logging to {log_path}\n")
    model = plan.model
    if args.backend == "sim" and plan.model_source == "controller file" and model is not None:
        unit = "" if plan.rig.is_ce110 else f" {plan.rig.k_unit}"
        sys.stderr.write(f"run: simulating the model the controller was designed for "
                         f"(K={model.gain:g}{unit}, T={model.time_constant_s:g} s, L={model.dead_time_s:g} s); "
                         "give --model to use another\n")
    if args.backend == "sim" and not plan.rig.output_in_converter_volts and plan.model_source == "controller file":
        sys.stderr.write("run: the controller file gives no offset (the output at 0 command): the simulated plant "
                         "starts from 0; give --model MODEL.json to simulate the model file's offset\n")
    if args.backend == "daq" and model is None:
        sys.stderr.write("run: the controller file names no model, so set-points were not checked against the "
                         "clamp; give --model MODEL.json to check them\n")
    sys.stderr.flush()


def _backend(plan: RunPlan, args) -> tuple[Backend, bool]:
    """The backend and whether the loop is paced in real time (the card always is)."""
    from servotune.kernel.errors import InputError
    from servotune.runtime.backends import SimBackend

    ts = plan.controller.sample_time_s
    if args.backend == "sim":
        # --noise is in RPM on the CE110's tacho, in the output's own unit on another rig.
        noise = {"noise_rpm": args.noise} if plan.rig.output_in_converter_volts else {"noise_y": args.noise}
        # plan.plant is None only without a model, which _check_backend_arguments refuses on the sim backend
        return SimBackend(plan.plant, ts, load_v=plan.signals.load_v, seed=args.seed,  # type: ignore[arg-type]
                          offset_y=plan.offset_y, **noise), args.realtime
    try:
        return plan.options.daq_backend(ts), True  # the card has no virtual time: its clock (or the PC) paces it
    except ValueError as exc:
        raise InputError(f"daq options: {exc}") from None


def _execute(plan: RunPlan, backend: Backend, realtime: bool, clamp, log_path: str):
    """The loop under the output folder's lock, real-time priority and the timer resolution: (result, notes)."""
    from servotune.kernel.errors import InputError
    from servotune.outputs import output_folder_lock
    from servotune.runtime.log import check_log_path
    from servotune.runtime.loop import LoopSettings, run
    from servotune.runtime.timing import WindowsTimerResolution

    priority, timer = plan.options.realtime_priority(), WindowsTimerResolution()
    ts = plan.controller.sample_time_s
    lock = output_folder_lock(log_path, "log")  # a second run onto this log gets an error line
    try:
        check_log_path(log_path)  # again under the lock: a crash log may have appeared meanwhile
        with priority, timer:
            result = run(plan.controller_run, backend, plan.signals.reference_v, LoopSettings(ts, realtime), clamp,
                         log_path, model=plan.follow_model, y_offset=plan.offset_y)
    except ValueError as exc:  # e.g. the controller's range does not fit the clamp
        if isinstance(exc, InputError):
            raise
        raise InputError(str(exc)) from None
    finally:
        lock.release()
    return result, {"priority": priority.note, "timer": timer.note}


def handle(args) -> int:
    plan = _plan(args)
    clamp = _clamp(plan, args)
    log_path = _log_path(args)
    _say_before(plan, args, log_path)
    backend, realtime = _backend(plan, args)
    result, notes = _execute(plan, backend, realtime, clamp, log_path)
    summary = _summary(plan, args, result, clamp, notes, backend)
    return finish(result, summary, args.json, "run")


def _summary(plan: RunPlan, args, result, clamp, notes: dict, backend: Backend) -> dict:
    """The run's JSON-ready account: what ran, on what, how it ended, its segment metrics."""
    model, data = plan.model, plan.data
    scenario = plan.signals.scenario
    summary = {"controller": args.controller, "kind": data.get("kind"), "method": data.get("method"),
               "compensation": data.get("compensation"),
               "backend": args.backend, "log": str(result.log_path if result.log_path is not None else ""),
               "model": None if model is None else {**model.to_dict(), "source": plan.model_source},
               "scenario": None if scenario is None else scenario.name, **notes,
               "clamp_v": [clamp.u_min_v, clamp.u_max_v],
               "follow_check": ("off (--no-follow-check)" if args.no_follow_check else
                                None if plan.follow_model is None else plan.follow_model.to_dict()),
               "watchdog": getattr(backend, "watchdog_note", None), **result.summary()}
    if not plan.rig.is_ce110:  # the CE110's summary is as it always was
        summary["rig"] = plan.rig.to_dict()
        summary["units"] = {"r": plan.rig.y_unit, "y": plan.rig.y_unit, "u": plan.rig.u_unit, "K": plan.rig.k_unit}
    summary["segments"] = _metrics(result, plan)
    if args.learn and result.final_state is not None:  # a learning wrapper (either rule)
        summary["learning"] = _learning_summary(plan.controller_run, result.final_state)
    return summary


def _learning_summary(learner, final_state) -> dict:
    import numpy as np

    lo, hi = learner.weight_bounds
    w = np.array(final_state.weights)
    return {
        "rule": learner.settings.rule,
        "step_rule": getattr(learner, "step_rule", None),  # the model rule's step (None: Shu's)
        "updates": final_state.updates,
        "fallbacks": final_state.fallbacks,
        "active_at_end": final_state.active,
        "initial_weights": learner.initial_weights.tolist(),
        "final_weights": w.tolist(),
        "lower_bounds": lo.tolist(),
        "upper_bounds": hi.tolist(),
        "within_bounds": bool(np.all((w >= lo) & (w <= hi))),
    }


def _metrics(result, plan: RunPlan):
    """Segment metrics of ``servotune.design.metrics`` for the control rows (the ``segments`` of ``servotune
    simulate --json``), or None without a scenario or a model. On another rig they are computed in the
    design frame (``Rig.design_scale``) and given in the rig's unit (``*_y`` keys)."""
    scenario, model, controller, rig = plan.signals.scenario, plan.model, plan.controller, plan.rig
    if scenario is None or model is None or result.n_cycles < 2:
        return None
    from servotune.design.metrics import segment_metrics

    rows = result.control_rows()
    scale, offset = rig.design_scale(), plan.offset_y
    r, y = (result.r_v[rows] - offset) / scale, (result.y_v[rows] - offset) / scale  # the design frame, from rest
    metrics = segment_metrics(result.t_s[rows], r, y, result.u_v[rows], scenario, rig.to_design(model),
                              controller.u_min_v, controller.u_max_v)
    return metrics_in_rig_units([m.to_dict() for m in metrics], rig)
