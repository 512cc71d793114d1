"""``servotune simulate``: a controller file in closed loop with a model file, over a scenario.

Contract (other tools and tests rely on it)::

    servotune simulate MODEL.json CTRL.json [--scenario step|profile|load | --reference REF.csv |
                       --steps FROM:TO,...] [--load V] [--noise RPM] [--seed N] [--plot F.png] [--zoom S] [--json]

``--json`` prints one object: ``scenario``, ``model`` (K, T, L), ``method``, ``kind``,
``sample_time_s``, ``u_min_v``, ``u_max_v``, ``noise_rpm``, ``load_v`` and ``segments`` (the
segment metrics of ``servotune.design.metrics``: ``overshoot_percent``, ``settling_time_s``,
``steady_state_error_rpm``, ``bound_settling_time_s``, ``settling_ratio`` …), ``margins`` (gain and
phase margin, Ms, Mt of the small-signal loop on this model, ``servotune.design.margins``) and, with
``--steps``, ``steps``: each step from the steady state at its FROM, with the held-input limit and
the envelope's nominal targets (``servotune.design.envelope``). The simulation
follows ``servotune.kernel.simulate`` (the order the runtime's simulated backend uses too), from rest, with
the controller file's actuator range. On a rig other than the CE110 (the model file's ``rig``) the
scenario runs in the design frame of ``servotune.design.on_rig`` and the segments are given with
``*_y`` keys in the rig's output unit (``y_unit``); ``--noise`` is then in that unit too.
"""

from __future__ import annotations

import json
import math
import sys

from servotune.arg_types import real, seed

NOISE_RANGE_RPM = (0.0, 2000.0)  # up to the tacho's full scale
ZOOM_RANGE_S = (0.0, 60.0)  # open at 0; the scenarios last 15 s


def register(subparsers) -> None:
    from servotune.kernel.scenarios import SCENARIO_NAMES

    p = subparsers.add_parser("simulate", help="simulate a controller file on a model file over a scenario",
                              description=__doc__.splitlines()[0])
    p.add_argument("model", metavar="MODEL.json", help="model file (servotune identify -o)")
    p.add_argument("controller", metavar="CTRL.json", help="controller file (servotune design -o)")
    p.add_argument("--scenario", choices=SCENARIO_NAMES, default="step",
                   help="step: 0 → 200 RPM; profile: 200, 400 at 5 s, 200 at 10 s; load: 200 RPM "
                        "and a load step at 10 s (default step)")
    p.add_argument("--reference", metavar="REF.csv", default=None,
                   help="simulate this set-point file instead of a scenario (columns t and r or r_rpm, "
                        "as servotune run --reference)")
    p.add_argument("--steps", metavar="FROM:TO,...", default=None,
                   help="simulate each step FROM:TO [RPM] from the steady state at FROM, judged against the "
                        "envelope's targets (e.g. 0:50,50:800,800:790)")
    p.add_argument("--duration", metavar="S", type=real(0.05, 3600.0, unit="s"), default=None,
                   help="with --reference: how long to run [s] (default: the last row's t + 3 s)")
    p.add_argument("--load", metavar="V", type=real(-10.0, 10.0, unit="V"), default=None,
                   help="input-referred load step of the load scenario [V, added to the motor input] (default 0.3)")
    p.add_argument("--noise", metavar="RPM", type=real(*NOISE_RANGE_RPM, unit="RPM"), default=0.0,
                   help="white measurement noise, standard deviation [RPM; on another rig, its output unit] "
                        "(default 0)")
    p.add_argument("--seed", metavar="N", type=seed(), default=None, help="noise seed (with --noise; default 0)")
    p.add_argument("--allow-negative-gain", action="store_true",
                   help="accept a model with K < 0 (reverse-acting plant)")
    p.add_argument("--plot", metavar="F.png", help="write the response figure")
    p.add_argument("--zoom", metavar="S", type=real(*ZOOM_RANGE_S, lo_open=True, unit="s"), default=None,
                   help="with --plot: also show the first S seconds after each event")
    p.add_argument("--json", action="store_true", help="print the result as one JSON object")
    p.set_defaults(func=run)


def _check_args(args) -> None:
    """Refuse option combinations that do not make sense, each with one line naming the option."""
    from servotune.kernel.errors import InputError

    if not (math.isfinite(args.noise) and args.noise >= 0.0):
        raise InputError(f"--noise must be a number >= 0, got {args.noise:g}")
    if args.load is not None and not math.isfinite(args.load):
        raise InputError("--load must be a finite number")
    if args.reference is not None and args.steps is not None:
        raise InputError("give --reference or --steps, not both")
    if (args.reference is not None or args.steps is not None) and args.scenario != "step":
        raise InputError("--scenario cannot be combined with --reference or --steps")
    if args.duration is not None and args.reference is None:
        raise InputError("--duration applies to --reference only")
    if args.steps is not None and (args.plot or args.noise or args.load is not None):
        raise InputError("--steps reports figures per step; --plot, --noise and --load apply to a scenario "
                         "or a --reference run")
    if args.load is not None and args.scenario != "load":
        raise InputError("--load applies to --scenario load only")
    if args.plot:
        from servotune.plots.style import require_png

        require_png(args.plot)
    if args.zoom is not None and not (math.isfinite(args.zoom) and args.zoom > 0.0):
        raise InputError("--zoom must be a number of seconds > 0")
    if args.seed is not None and not args.noise:
        raise InputError("--seed sets the noise: give --noise RPM with it")
    if args.zoom is not None and not args.plot:
        raise InputError("--zoom applies to the figure: give --plot F.png with it")


def _load(args):
    """The controller (compensated as its file says), the model and its rig, and what is simulated:
    the file's own plant on a CE110 (a physical motor, a P2D), or the design frame on another rig."""
    from servotune.design.on_rig import controller_in_frame
    from servotune.kernel.controller_file import load_controller_file
    from servotune.kernel.errors import InputError
    from servotune.kernel.model_file import load_model_file, load_plant, model_rig
    from servotune.kernel.rig import rig_from_dict
    from servotune.runtime.compensation import compensated_from_file

    ctrl, data = load_controller_file(args.controller)
    ctrl = compensated_from_file(ctrl, data, args.controller)  # a dead-band compensation is simulated too
    model, model_data = load_model_file(args.model, ctrl.sample_time_s, args.allow_negative_gain,
                                        warn=lambda text: sys.stderr.write(f"warning: {text}\n"))
    rig = model_rig(model_data)
    ctrl_rig = _controller_rig(data, args.controller, rig_from_dict)
    if ctrl_rig is not None and ctrl_rig.y_unit != rig.y_unit:
        raise InputError(f"{args.controller} acts on an output in {ctrl_rig.y_unit}, the model {args.model} "
                         f"is in {rig.y_unit}: design the controller for this model")
    if rig.y_unit == "V":
        # The plant simulated is the file's own (a physical motor, a P2D); the bounds and metrics use its FOPDT.
        plant, _ = load_plant(args.model, ctrl.sample_time_s, args.allow_negative_gain)
        frame_model, frame_ctrl = model, ctrl
    else:  # another rig: simulated in the design frame (servotune.design.on_rig)
        frame_model = rig.to_design(model)
        plant, frame_ctrl = frame_model, controller_in_frame(ctrl, rig)
    return ctrl, data, model, rig, plant, frame_model, frame_ctrl


def run(args) -> int:
    from servotune.design.metrics import response_metrics
    from servotune.kernel.model_file import plant_kind
    from servotune.kernel.scenarios import DEFAULT_LOAD_V, make_scenario
    from servotune.kernel.simulate import simulate_closed_loop

    _check_args(args)
    from servotune.outputs import guard_outputs

    guard_outputs([args.model, args.controller, args.reference], [args.plot])
    from servotune.kernel.model import RPM_PER_VOLT
    from servotune.kernel.rig import metrics_in_rig_units

    ctrl, data, model, rig, plant, frame_model, frame_ctrl = _load(args)
    scale = rig.design_scale()
    if args.steps is not None:
        return _run_steps(args, frame_ctrl, data, frame_model, plant)
    load_v = DEFAULT_LOAD_V if args.load is None else args.load
    if args.reference is not None:
        scenario = _reference_signals(args.reference, ctrl.sample_time_s, args.duration)
        args.scenario = "reference"
    else:
        scenario = make_scenario(args.scenario, load_v=load_v)
    noise_frame_rpm = args.noise if rig.y_unit == "V" else args.noise / scale * RPM_PER_VOLT
    res = simulate_closed_loop(frame_ctrl, plant, scenario, u_min_v=ctrl.u_min_v, u_max_v=ctrl.u_max_v,
                               noise_rpm=noise_frame_rpm, seed=args.seed or 0)
    segments = response_metrics(res, scenario, frame_model, ctrl.u_min_v, ctrl.u_max_v)
    out = {
        "scenario": args.scenario, "model": model.to_dict(), "plant": plant_kind(plant),
        "method": data.get("method"),
        "kind": data.get("kind"), "sample_time_s": ctrl.sample_time_s, "u_min_v": ctrl.u_min_v,
        "u_max_v": ctrl.u_max_v, "noise_rpm": args.noise, "compensation": data.get("compensation"),
        "load_v": load_v if args.scenario == "load" else 0.0,
        "segments": metrics_in_rig_units([m.to_dict() for m in segments], rig),
        "margins": _margins(frame_ctrl, frame_model),
    }
    if rig.y_unit != "V":
        out["units"] = {"K": rig.k_unit, "y": rig.y_unit, "u": rig.u_unit, "noise": rig.y_unit}
        out["rig"] = rig.to_dict()
    if data.get("model") and data["model"] != model.to_dict():
        out["note"] = (f"the controller was designed for K {data['model'].get('K')}, T {data['model'].get('T')}, "
                       f"L {data['model'].get('L')}, not this model")
    if args.plot:
        from servotune.plots.response import Trace, save_response_figure

        key = {"pid": "kuhn", "pidnn": "pidnn"}.get(str(data.get("kind")), "")
        if rig.y_unit != "V":  # the figure in the rig's unit: the frame's RPM are scale/200 of it
            import dataclasses

            per = scale / RPM_PER_VOLT
            segments = [dataclasses.replace(m, **{f: getattr(m, f) * per for f in ("from_rpm", "to_rpm", "band_rpm")
                                                  if getattr(m, f, None) is not None}) for m in segments]
        save_response_figure(
            args.plot,
            [Trace(str(data.get("method")), res.t_s, res.r_v, res.y_v, res.u_v, key)],
            segments,
            title=f"{data.get('method')} on K {model.gain:g}, T {model.time_constant_s:g} s, "
            f"L {model.dead_time_s:g} s — scenario {args.scenario}",
            u_min_v=ctrl.u_min_v,
            u_max_v=ctrl.u_max_v,
            zoom_s=args.zoom,
            **({} if rig.y_unit == "V" else {"rpm_per_volt": scale, "y_label": f"{rig.y_quantity} [{rig.y_unit}]",
                                              "u_label": f"u [{rig.u_unit}]"}),
        )
    if args.json:
        from servotune.kernel.jsonfile import json_safe  # the same NaN/inf → null rule as the files

        print(json.dumps(json_safe(out), indent=2, allow_nan=False))
    else:
        from servotune.commands.design import summary

        if "note" in out:
            print(f"note: {out['note']}")
        print(summary({"method": out["method"], "model": out["model"], "sample_time_s": out["sample_time_s"],
                       "u_min_v": out["u_min_v"], "u_max_v": out["u_max_v"], **_gains(data),
                       **({"rig": out["rig"]} if "rig" in out else {}),
                       "metrics": {args.scenario: out["segments"]}}))
    return 0


def _margins(ctrl, model) -> dict | None:
    from servotune.design.margins import loop_margins

    if model.gain <= 0.0:
        return None
    try:
        return loop_margins(ctrl, model).to_dict()
    except (TypeError, ValueError):
        return None  # a controller kind without a small-signal form, or a delay beyond the margins' limit


def _reference_signals(path: str, sample_time_s: float, duration_s: float | None):
    from servotune.kernel.errors import InputError
    from servotune.runtime.reference import load_reference, reference_scenario, sample_reference

    t, r = load_reference(path)
    duration = float(t[-1]) + 3.0 if duration_s is None else duration_s
    r_k = sample_reference(t, r, sample_time_s, duration)
    scenario = reference_scenario(r_k, sample_time_s)
    if scenario is None:
        raise InputError(f"{path}: more than 20 set-point changes; simulate takes a set of steps "
                         "(use servotune run --backend sim for a trajectory)")
    return scenario


def _run_steps(args, ctrl, data: dict, model, plant=None) -> int:
    from servotune.design.envelope import EnvelopeTargets, parse_steps, simulate_steps
    from servotune.kernel.errors import InputError
    from servotune.kernel.model import RPM_PER_VOLT

    steps = parse_steps(args.steps)
    for a, b in steps:
        for v in (a, b):
            if not ctrl.u_min_v <= v / RPM_PER_VOLT / model.gain <= ctrl.u_max_v:
                raise InputError(f"--steps: {v:g} RPM cannot be held with u in [{ctrl.u_min_v:g}, {ctrl.u_max_v:g}] V "
                                 f"on this model (K {model.gain:g})")
    targets = EnvelopeTargets()
    results = simulate_steps(ctrl, model, steps, targets, plant=plant)
    rows = [{"from_rpm": s.from_rpm, "to_rpm": s.to_rpm, "overshoot_percent": s.overshoot_percent,
             "settling_time_s": s.settling_time_s, "held_input_limit_s": s.limit_s, "settle_by_s": s.settle_by_s,
             "steady_state_error_rpm": s.steady_state_error_rpm, "sse_allowed_rpm": s.sse_allowed_rpm,
             "ok": s.ok} for s in results]
    out = {"steps": rows, "targets": {"overshoot_percent": targets.overshoot_percent,
                                      "settle_by": f"max({targets.limit_ratio:g} x held-input limit, "
                                                   f"{targets.settle_floor_s:g} s)",
                                      "steady_state_error": f"{targets.sse_fraction:.1%} of the set-point + "
                                                            f"{targets.sse_rpm:g} RPM"},
           "model": model.to_dict(), "method": data.get("method"), "kind": data.get("kind"),
           "margins": _margins(ctrl, model)}
    if args.json:
        from servotune.kernel.jsonfile import json_safe

        print(json.dumps(json_safe(out), indent=2, allow_nan=False))
        return 0
    print(f"{data.get('method')} on K {model.gain:g}, T {model.time_constant_s:g} s, L {model.dead_time_s:g} s")
    print(f"{'step [RPM]':>16} {'overshoot':>10} {'settling':>9} {'allowed':>8} {'sse [RPM]':>10} {'allowed':>8}  ok")
    for s in results:
        settle = "never" if s.settling_time_s is None else f"{s.settling_time_s:.2f} s"
        allowed = "-" if s.settle_by_s is None else f"{s.settle_by_s:.2f} s"
        print(f"{s.from_rpm:>7g} → {s.to_rpm:<6g} {s.overshoot_percent:>9.2f}% {settle:>9} {allowed:>8} "
              f"{s.steady_state_error_rpm:>10.2f} {s.sse_allowed_rpm:>8.2f}  {'yes' if s.ok else 'NO'}")
    m = out["margins"]
    if m:
        print(f"margins: GM {m['gain_margin']:.2f} ({m['gain_margin_db']:.1f} dB), PM {m['phase_margin_deg']:.1f}°, "
              f"Ms {m['ms']:.2f}, Mt {m['mt']:.2f}")
    return 0


def _controller_rig(data: dict, where: str, parse):
    """The rig a controller file names (None: a CE110 file, which has none)."""
    from servotune.kernel.errors import InputError

    if data.get("rig") is None:
        return None
    try:
        return parse(data["rig"])
    except ValueError as exc:
        raise InputError(f"{where}: {exc}") from None


def _gains(data: dict) -> dict:
    from servotune.kernel.kinds import kind_named

    keys = ("rule", *kind_named(data.get("kind")).file_keys)  # the file was validated: its kind is registered
    return {k: data[k] for k in keys if k in data}

