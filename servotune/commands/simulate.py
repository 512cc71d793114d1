"""``servotune simulate``: a controller file in closed loop with a model file, over a scenario.

Contract (other tools and tests rely on it)::

    servotune simulate MODEL.json CTRL.json [--scenario step|profile|load] [--load V] [--noise RPM]
                       [--seed N] [--plot F.png] [--zoom S] [--json]

``--json`` prints one object: ``scenario``, ``model`` (K, T, L), ``method``, ``kind``,
``sample_time_s``, ``u_min_v``, ``u_max_v``, ``noise_rpm``, ``load_v`` and ``segments`` (the
segment metrics of ``servotune.design.metrics``: ``overshoot_percent``, ``settling_time_s``,
``steady_state_error_rpm``, ``bound_settling_time_s``, ``settling_ratio`` …). The simulation
follows ``servotune.kernel.simulate`` (the order the runtime's simulated backend uses too), from rest, with
the controller file's actuator range.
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
    p.add_argument("--load", metavar="V", type=real(-10.0, 10.0, unit="V"), default=None,
                   help="input-referred load step of the load scenario [V, added to the motor input] (default 0.3)")
    p.add_argument("--noise", metavar="RPM", type=real(*NOISE_RANGE_RPM, unit="RPM"), default=0.0,
                   help="white measurement noise, standard deviation [RPM] (default 0)")
    p.add_argument("--seed", metavar="N", type=seed(), default=None, help="noise seed (with --noise; default 0)")
    p.add_argument("--allow-negative-gain", action="store_true",
                   help="accept a model with K < 0 (reverse-acting plant)")
    p.add_argument("--plot", metavar="F.png", help="write the response figure")
    p.add_argument("--zoom", metavar="S", type=real(*ZOOM_RANGE_S, lo_open=True, unit="s"), default=None,
                   help="with --plot: also show the first S seconds after each event")
    p.add_argument("--json", action="store_true", help="print the result as one JSON object")
    p.set_defaults(func=run)


def run(args) -> int:
    from servotune.design.metrics import response_metrics
    from servotune.kernel.controller_file import load_controller_file
    from servotune.kernel.errors import InputError
    from servotune.kernel.model_file import load_plant, plant_kind
    from servotune.kernel.scenarios import DEFAULT_LOAD_V, make_scenario
    from servotune.kernel.simulate import simulate_closed_loop

    if not (math.isfinite(args.noise) and args.noise >= 0.0):
        raise InputError(f"--noise must be a number >= 0, got {args.noise:g}")
    if args.load is not None and not math.isfinite(args.load):
        raise InputError("--load must be a finite number")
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
    from servotune.outputs import guard_outputs

    guard_outputs([args.model, args.controller], [args.plot])
    ctrl, data = load_controller_file(args.controller)
    from servotune.runtime.compensation import compensated_from_file

    ctrl = compensated_from_file(ctrl, data, args.controller)  # a dead-band compensation is simulated too
    # The plant simulated is the file's own (a physical motor, a P2D); the bounds and metrics use its FOPDT.
    plant, model = load_plant(args.model, ctrl.sample_time_s, args.allow_negative_gain,
                              warn=lambda text: sys.stderr.write(f"warning: {text}\n"))
    load_v = DEFAULT_LOAD_V if args.load is None else args.load
    scenario = make_scenario(args.scenario, load_v=load_v)
    res = simulate_closed_loop(ctrl, plant, scenario, u_min_v=ctrl.u_min_v, u_max_v=ctrl.u_max_v,
                               noise_rpm=args.noise, seed=args.seed or 0)
    segments = response_metrics(res, scenario, model, ctrl.u_min_v, ctrl.u_max_v)
    out = {
        "scenario": args.scenario, "model": model.to_dict(), "plant": plant_kind(plant),
        "method": data.get("method"),
        "kind": data.get("kind"), "sample_time_s": ctrl.sample_time_s, "u_min_v": ctrl.u_min_v,
        "u_max_v": ctrl.u_max_v, "noise_rpm": args.noise, "compensation": data.get("compensation"),
        "load_v": load_v if args.scenario == "load" else 0.0,
        "segments": [m.to_dict() for m in segments],
    }
    if data.get("model") and data["model"] != model.to_dict():
        out["note"] = (f"the controller was designed for K {data['model'].get('K')}, T {data['model'].get('T')}, "
                       f"L {data['model'].get('L')}, not this model")
    if args.plot:
        from servotune.plots.response import Trace, save_response_figure

        key = {"pid": "kuhn", "pidnn": "pidnn"}.get(str(data.get("kind")), "")
        save_response_figure(
            args.plot,
            [Trace(str(data.get("method")), res.t_s, res.r_v, res.y_v, res.u_v, key)],
            segments,
            title=f"{data.get('method')} on K {model.gain:g}, T {model.time_constant_s:g} s, "
            f"L {model.dead_time_s:g} s — scenario {args.scenario}",
            u_min_v=ctrl.u_min_v,
            u_max_v=ctrl.u_max_v,
            zoom_s=args.zoom,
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
                       "metrics": {args.scenario: out["segments"]}}))
    return 0


def _gains(data: dict) -> dict:
    from servotune.kernel.kinds import kind_named

    keys = ("rule", *kind_named(data.get("kind")).file_keys)  # the file was validated: its kind is registered
    return {k: data[k] for k in keys if k in data}

