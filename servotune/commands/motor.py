"""``servotune motor``: write a physical CE110 plant (a ``ce110-motor`` model file) to simulate.

Contract::

    servotune motor -o MOTOR.json [--seed N] [--set NAME=VALUE ...] [--json]

Without ``--seed`` the file holds the default motor (``servotune.kernel.motor.DEFAULT_MOTOR``: the
paper's K, T, L while moving, with friction, a drive offset, a tacho filter and ripple); with it, a
seeded random motor (``random_motor``: friction 0–0.4 V, offset ±50 mV, tacho filter 0–30 ms,
ripple 0–2 %). ``--set`` overrides single parameters (``--set coulomb_friction_v=0.3``). The file
is loadable wherever a model file is: ``simulate``, ``run --backend sim``, ``experiment``,
``autotune --backend sim`` simulate the motor itself; ``design`` and ``validate`` use its
small-signal FOPDT (``K``, ``T``, ``L`` in the file).
"""

from __future__ import annotations

import json

from servotune.arg_types import seed


def register(subparsers) -> None:
    p = subparsers.add_parser("motor", help="write a physical CE110 plant (a ce110-motor model file)",
                              description=__doc__.splitlines()[0])
    p.add_argument("-o", "--output", required=True, metavar="MOTOR.json", help="the model file to write")
    p.add_argument("--seed", type=seed(), default=None, metavar="N",
                   help="a seeded random motor (friction, offset, tacho filter, ripple) instead of the default")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="NAME=VALUE",
                   help="override one parameter (repeatable), e.g. --set tacho_filter_s=0.02")
    p.add_argument("--json", action="store_true", help="print the file's content")
    p.set_defaults(func=run)


def run(args) -> int:
    import dataclasses

    from servotune.kernel.errors import InputError
    from servotune.kernel.model_file import write_motor_file
    from servotune.kernel.motor import DEFAULT_MOTOR, Ce110Motor, random_motor, small_signal_fopdt
    from servotune.outputs import guard_outputs

    motor = DEFAULT_MOTOR if args.seed is None else random_motor(args.seed)
    values = motor.to_dict()
    for item in args.overrides:
        name, sep, text = item.partition("=")
        if not sep or name not in values:
            raise InputError(f"--set {item!r}: give NAME=VALUE with NAME one of {', '.join(sorted(values))}")
        try:
            values[name] = int(text) if isinstance(values[name], int) else float(text)
        except ValueError:
            raise InputError(f"--set {item!r}: {text!r} is not a number") from None
    try:
        motor = Ce110Motor.from_dict(values) if args.overrides else dataclasses.replace(motor)
    except ValueError as exc:
        raise InputError(f"--set: {exc}") from None
    guard_outputs([], [args.output])
    extra = {"note": "a simulated physical CE110 (servotune motor)",
             "seed": args.seed, "overrides": list(args.overrides)}
    write_motor_file(args.output, motor, extra)
    small = small_signal_fopdt(motor)
    if args.json:
        print(json.dumps({"kind": "ce110-motor", **small.to_dict(), "motor": motor.to_dict(), **extra}, indent=2))
    else:
        low, high = motor.dead_band_v()
        print(f"motor: wrote {args.output}: small-signal K {small.gain:.4g}, T {small.time_constant_s:.4g} s, "
              f"L {small.dead_time_s:.4g} s; dead band [{low:+.3f}, {high:+.3f}] V, breakaway "
              f"±{motor.static_friction_v:.3f} V, tacho filter {motor.tacho_filter_s * 1e3:.1f} ms, "
              f"ripple {motor.ripple_fraction * 100:.2f} % at {motor.ripple_pulses_per_rev} pulses/rev")
    return 0
