"""``servotune design``: a controller file from a model file.

Contract (other tools and tests rely on it)::

    servotune design MODEL.json --method kuhn|kuhn-fast|kuhn-pi|simc|amigo|zn|cohen-coon|imc|pidnn|pidnn-opt
                     [--robust [--robust-set grid|ci95]] [--form parallel|ideal] [--paper-table1]
                     [--ts S] [--u-min V] [--u-max V] [--u-range MIN MAX]
                     [--anti-windup conditional|clamp|back-calculation|none]
                     [--load V] [--controller pi|pid] [--lambda S] [--tau-c S]
                     [-o CTRL.json] [--mat CTRL.mat] [--json]

The controller file (schema ``servotune.controller/1``) holds the gains (PID methods: top-level
``Kp``, ``Ki``, ``Kd`` in ``form``; PIDNN methods: the weights and the scaling), the model it was
designed for, Ts, the actuator range, the method and rule, and its simulated metrics on the
``step``, ``profile`` and ``load`` scenarios (``metrics``: scenario → list of segment metrics).
``--json`` prints that object; otherwise a short summary. ``--mat`` writes the same controller
for Simulink (see ``servotune.design.export_mat``). Files are written atomically, and only on success.

The actuator range is the model file's rig (``servotune.kernel.rig``; the CE110's ±10 V), unless
``--u-range`` (or ``--u-min``/``--u-max``) says otherwise; on another rig the gains are for its
output unit and the metrics are in it (``servotune.design.on_rig``).
"""

from __future__ import annotations

import json
import math
import sys

from servotune.commands.loop_options import add_loop_options, check_loop_options
from servotune.commands.rig_options import add_rig_options, rig_from_args
from servotune.design.methods import METHOD_NAMES as METHODS  # the --method choices, registry order
from servotune.kernel.pid import ANTI_WINDUP
from servotune.kernel.rig import CE110


def register(subparsers) -> None:
    p = subparsers.add_parser("design", help="design a PID or PIDNN controller for an FOPDT model",
                              description=__doc__.splitlines()[0])
    p.add_argument("model", metavar="MODEL.json", help="model file written by 'servotune identify -o'")
    p.add_argument("--method", choices=METHODS, default="kuhn",
                   help="tuning rule (default kuhn: Kuhn's T-sum PID, normal); pidnn maps the Kuhn "
                        "PID onto the PID-neuron network; pidnn-opt optimises its weights (CasADi)")
    p.add_argument("--robust", action="store_true",
                   help="pidnn-opt: optimise the worst case over a model set (see --robust-set); pid-path: "
                        "always robust, this picks the set")
    p.add_argument("--robust-set", choices=("grid", "ci95"), default="grid",
                   help="with --robust: grid = K ±20%%, T ±20%%, L ±30%% around the model (default; one "
                        "record's 95%% intervals are far narrower than a rig drifts), ci95 = the model "
                        "file's 95%% intervals")
    p.add_argument("--form", choices=("parallel", "ideal"), default=None,
                   help="PID gains as u = Kp·e + Ki·∫e + Kd·de/dt (parallel, default) or "
                        "u = Kp·(e + Ki·∫e + Kd·de/dt) (ideal; Simulink's 'Ideal')")
    p.add_argument("--allow-negative-gain", action="store_true",
                   help="accept a model with K < 0 (reverse-acting plant): the controller is inverted")
    p.add_argument("--paper-table1", action="store_true",
                   help="kuhn: reproduce the paper's Table 1 (ideal form, TΣ rounded to 0.01 s)")
    p.add_argument("--controller", choices=("pi", "pid"), default=None,
                   help="PI or PID variant of a rule that has both (simc, amigo, zn, cohen-coon, imc, kuhn, "
                        "kuhn-fast; default pid)")
    p.add_argument("--lambda", dest="lambda_s", metavar="S", type=float, default=None,
                   help="imc: closed-loop time constant λ [s] (default max(0.8·L, 0.2·T) for PID, "
                        "max(1.7·L, 0.2·T) for PI: Rivera, Morari & Skogestad 1986)")
    p.add_argument("--tau-c", dest="tau_c_s", metavar="S", type=float, default=None,
                   help="simc: closed-loop time constant τc [s] (default L, Skogestad 2003's tight control)")
    add_loop_options(p)
    p.add_argument("--envelope", metavar="MIN:MAX[,step=A:B][,load=A:B]", default=None,
                   help="pidnn-opt: also hold this operating envelope [output, output, input units: RPM, RPM, V "
                        "on the CE110; the model file's rig's units elsewhere] (MAX may be auto: the whole "
                        "range the design set holds with 10 %% headroom), with the I neuron's "
                        "back-calculation anti-windup")
    add_rig_options(p, y_units=False)
    p.add_argument("--anti-windup", choices=ANTI_WINDUP, default=None,
                   help="PID anti-windup: conditional (default: conditional integration and a clamped integral), "
                        "clamp (the integral clamped only), back-calculation (tracking), none")
    p.add_argument("-o", "--out", metavar="CTRL.json", help="write the controller file")
    p.add_argument("--mat", metavar="CTRL.mat", help="also write the controller as a .mat for Simulink")
    p.add_argument("--json", action="store_true", help="print the controller file as JSON")
    p.set_defaults(func=run)


def _check_args(args) -> None:
    from servotune.design.methods import METHODS as REGISTRY
    from servotune.kernel.errors import InputError
    from servotune.kernel.kinds import kind_named

    check_loop_options(args)
    if args.paper_table1 and args.method != "kuhn":
        raise InputError("--paper-table1 applies to --method kuhn only")
    # pid-path is robust by construction (its path is designed over a model set): --robust only
    # chooses the set, with --robust-set.
    if args.robust and args.method not in ("pidnn-opt", "pid-path"):
        raise InputError("--robust applies to --method pidnn-opt and pid-path only")
    if args.envelope is not None and args.method not in ("pidnn-opt", "pid-path"):
        raise InputError("--envelope applies to --method pidnn-opt and pid-path only (every design's file "
                         "reports the default envelope's check)")
    if args.robust_set != "grid" and not args.robust:
        raise InputError("--robust-set applies with --robust only")
    if args.form is not None and not kind_named(REGISTRY[args.method].kind).has_form:
        raise InputError("--form applies to PID methods; a PIDNN has weights, not a form")
    if args.anti_windup is not None and REGISTRY[args.method].kind != "pid":
        # The PIDNN's I neuron: its own saturation ("clamp", the paper's network) or back-calculation
        # (servotune.kernel.pidnn), which an envelope design always uses.
        if args.method != "pidnn-opt" or args.anti_windup not in ("clamp", "back-calculation"):
            raise InputError(f"--anti-windup for a PIDNN is clamp or back-calculation, with --method pidnn-opt; "
                             f"--method {args.method} with {args.anti_windup} is not a choice")
        if args.anti_windup == "clamp" and args.envelope is not None:
            raise InputError("--envelope designs use the I neuron's back-calculation; --anti-windup clamp is "
                             "the paper's network, designed for its scenarios only")
    _check_rule_flags(args)
    if args.out and not args.out.lower().endswith(".json"):
        raise InputError(f"{args.out}: give the controller file a name ending in .json")
    if args.mat and not args.mat.lower().endswith(".mat"):
        raise InputError(f"{args.mat}: give a file name ending in .mat")


def _check_rule_flags(args) -> None:
    """Refuse the rule options the chosen method does not have, naming the option."""
    from servotune.design.methods import METHODS as REGISTRY
    from servotune.kernel.errors import InputError

    takes = REGISTRY[args.method].option_names()
    if args.controller is not None and "controller" not in takes:
        having = [m for m, spec in REGISTRY.items() if "controller" in spec.option_names()]
        raise InputError(f"--controller applies to {', '.join(having)}; not to --method {args.method}")
    if args.controller == "pi" and args.paper_table1:
        raise InputError("--paper-table1 is the paper's PID; it has no --controller pi")
    for option, name in (("--lambda", "lambda_s"), ("--tau-c", "tau_c_s")):
        value = getattr(args, name)
        if value is not None and name not in takes:
            owner = next(m for m, spec in REGISTRY.items() if name in spec.option_names())
            raise InputError(f"{option} applies to --method {owner} only")
        if value is not None and not (math.isfinite(value) and value > 0):
            raise InputError(f"{option} must be a positive number of seconds, got {value:g}")


def _options(args, model_data: dict, model=None, rig=None):
    """The method's options dataclass from the command line (its models and envelope in ``rig``'s
    design frame, where ``design_on_rig`` designs)."""
    from servotune.design.methods import METHODS as REGISTRY
    from servotune.kernel.errors import InputError

    rig = CE110 if rig is None else rig
    spec = REGISTRY[args.method]
    ci95 = _ci95_in_frame(model_data.get("ci95"), rig)
    if args.robust and args.robust_set == "ci95" and not (isinstance(ci95, dict) and ci95):
        raise InputError(f"--robust-set ci95: {args.model} has no 95 % intervals ('ci95'); identify the model with "
                         "'servotune identify' (which writes them), or use --robust-set grid")
    given = {"controller": args.controller, "lambda_s": args.lambda_s, "tau_c_s": args.tau_c_s,
             "paper_table1": args.paper_table1, "robust": args.robust,
             "ci95": ci95 if args.robust_set == "ci95" else None}
    if args.anti_windup == "back-calculation" and args.method == "pidnn-opt":
        from servotune.design.envelope import TRACKING_GAIN

        given["tracking_gain"] = TRACKING_GAIN
    if args.envelope is not None:
        from servotune.design.envelope import TRACKING_GAIN, build_envelope, parse_envelope
        from servotune.design.windows import robust_model_set

        frame = rig.to_design(model)
        models = robust_model_set(frame, given["ci95"]) if args.robust else [frame]
        unit = "RPM" if rig.is_ce110 else rig.y_unit
        given["envelope"] = build_envelope(parse_envelope(args.envelope, unit), models, rig.u_max, rig, rig.u_min)
        given["tracking_gain"] = TRACKING_GAIN
    return spec.options_type(**{k: v for k, v in given.items() if k in spec.option_names()})


def _ci95_in_frame(ci95, rig):
    """The model file's 95 % intervals with K's in the design frame (``Rig.to_design``)."""
    if not isinstance(ci95, dict) or rig.design_scale() == 1.0 or not isinstance(ci95.get("K"), list):
        return ci95
    return {**ci95, "K": [v / rig.design_scale() if isinstance(v, (int, float)) else v for v in ci95["K"]]}


def run(args) -> int:
    from servotune.kernel.controller_file import write_controller_file
    from servotune.kernel.model_file import load_model_file
    from servotune.outputs import guard_outputs

    _check_args(args)
    guard_outputs([args.model], [args.out, args.mat])
    model, model_data = load_model_file(args.model, args.ts, args.allow_negative_gain,
                                        warn=lambda text: sys.stderr.write(f"warning: {text}\n"))
    if model_data.get("structure") == "p2d":
        # Every rule takes an FOPDT: the file's K, T, L are the P2D's half-rule equivalent (same TΣ).
        sys.stderr.write(f"note: {args.model} is a P2D model (T1 = {model_data['p2d']['T1']:.4g} s, "
                         f"T2 = {model_data['p2d']['T2']:.4g} s); designing on its FOPDT equivalent by the half "
                         f"rule (T = {model.time_constant_s:.4g} s, L = {model.dead_time_s:.4g} s, same "
                         f"TΣ = {model.t_sum_s:.4g} s)\n")

    def progress(text: str) -> None:
        sys.stderr.write(f"progress: {text}\n")
        sys.stderr.flush()

    from servotune.design.methods import METHODS as REGISTRY
    from servotune.design.methods import DesignLoop
    from servotune.design.on_rig import design_on_rig
    from servotune.kernel.model_file import model_rig

    rig = model_rig(model_data)
    if args.u_range is None and (args.u_min, args.u_max) != (-10.0, 10.0):
        args.u_range = [args.u_min, args.u_max]  # --u-min/--u-max given: they set the range
    rig = rig_from_args(rig, args)
    data = design_on_rig(model, rig, args.method,
                         DesignLoop(args.ts, rig.u_min, rig.u_max, args.load,
                                    (args.anti_windup if REGISTRY[args.method].kind == "pid" else None)
                                    or "conditional"),
                         _options(args, model_data, model, rig), args.form, progress)
    if model_data.get("structure") == "p2d":
        data["model_structure"] = {"structure": "p2d", "p2d": {k: model_data["p2d"][k] for k in ("K", "T1", "T2", "L")},
                                   "designed_on": "FOPDT equivalent by the half rule: T = T1 + T2/2, "
                                                  "L = L + T2/2 (Kuhn's TΣ = T1 + T2 + L kept)"}
    # Write the .mat first: if it fails the JSON is not left claiming an export that is missing.
    if args.mat:
        from servotune.design.export_mat import write_mat

        write_mat(args.mat, data)
    if args.out:
        write_controller_file(args.out, data)
    if args.json:
        from servotune.kernel.controller_file import CONTROLLER_SCHEMA
        from servotune.kernel.jsonfile import json_safe  # the same NaN/inf → null rule as the files

        print(json.dumps(json_safe({"schema": CONTROLLER_SCHEMA, **data}), indent=2, allow_nan=False))
    else:
        print(summary(data))
    return 0


def _fmt(x, digits: int = 3) -> str:
    return "—" if x is None else f"{x:.{digits}g}" if abs(x) < 1e4 else f"{x:.3e}"


def summary(data: dict) -> str:
    """A few human lines: gains (or weights) and the simulated metrics per segment.

    Parameters
    ----------
    data : dict
        A controller-file object with ``metrics`` (``servotune.design.methods.design_controller_file``).

    Returns
    -------
    str
    """
    lines = []
    model = data.get("model", {})
    rig = data.get("rig") or {}
    k_unit = rig.get("K_unit", "V/V")
    u_unit = (rig.get("actuator") or {}).get("unit", "V")
    y_unit = (rig.get("sensor") or {}).get("unit", "V")
    lines.append(f"method {data['method']}  (model K {model.get('K', float('nan')):.4g} {k_unit}, "
                 f"T {model.get('T', float('nan')):.4g} s, L {model.get('L', float('nan')):.4g} s; "
                 f"Ts {data['sample_time_s']:g} s, u in [{data['u_min_v']:g}, {data['u_max_v']:g}] {u_unit})")
    if data.get("kind") == "pid":
        lines.append(f"{data['form']} form: Kp {data['Kp']:.5g}  Ki {data['Ki']:.5g}  Kd {data['Kd']:.5g}"
                     + (f"   [{data['rule']}]" if data.get("rule") else ""))
    elif data.get("kind") == "pidnn":
        w = data["input_weights"]
        lines.append("PIDNN weights (rows P, I, D: w_r, w_y): "
                     + "; ".join(f"{a:.5g}, {b:.5g}" for a, b in w)
                     + f"   output: {', '.join(f'{v:.5g}' for v in data['output_weights'])}")
    else:  # a kind of its own (servotune.kernel.kinds): its file keys as they are
        from servotune.kernel.kinds import kind_named

        keys = [k for k in kind_named(data.get("kind")).file_keys if k != "kind" and k in data]
        lines.append(f"{data.get('kind')}: " + "  ".join(f"{k} {data[k]}" for k in keys))
    native = any("steady_state_error_y" in m for segs in data.get("metrics", {}).values() for m in segs)
    unit, suffix = (y_unit, "_y") if native else ("RPM", "_rpm")
    lines.append(f"{'scenario':9} {'segment':11} {'overshoot %':>11} {'settle s':>9} {'limit s':>8} "
                 f"{'ratio':>6} {'sse ' + unit:>8} {'peak dev ' + unit:>12} {'recover s':>9}")
    for scenario, segments in data.get("metrics", {}).items():
        for m in segments:
            lines.append(f"{scenario:9} {m['name']:11} {_fmt(m['overshoot_percent']):>11} "
                         f"{_fmt(m['settling_time_s']):>9} {_fmt(m['bound_settling_time_s']):>8} "
                         f"{_fmt(m['settling_ratio']):>6} {m['steady_state_error' + suffix]:>8.3f} "
                         f"{_fmt(m.get('peak_deviation' + suffix)):>12} {_fmt(m.get('recovery_time_s')):>9}")
    check = data.get("envelope_check")
    if check:  # the envelope in the rig's unit (servotune.design.envelope.envelope_in_rig_units)
        env, worst = check["envelope"], check["worst"]
        sfx, unit = ("_y", env["y_unit"]) if "y_unit" in env else ("_rpm", "RPM")
        lines.append(f"envelope {env['setpoint_min' + sfx]:g}..{env['setpoint_max' + sfx]:g} {unit}, steps "
                     f"{env['step_min' + sfx]:g}..{env['step_max' + sfx]:g} {unit}, loads {env['load_min_v']:g}.."
                     f"{env['load_max_v']:g} {u_unit}: {worst['steps'] - worst['misses']} of {worst['steps']} steps "
                     f"met on the model (worst overshoot {_fmt(worst['overshoot_percent'])} %, settling/allowed "
                     f"{_fmt(worst['settle_over_allowed'])}, sse/allowed {_fmt(worst['sse_over_allowed'])})")
    return "\n".join(lines)
