"""The rig options several commands share: ``--u-range MIN MAX`` and ``--y-units UNIT``.

Not a sub-command (``servotune.cli`` registers only the modules it lists). The rig itself is
``servotune.kernel.rig``: these options override the fields of the one a model file carries.
"""

from __future__ import annotations

import argparse

from servotune.arg_types import real
from servotune.kernel.rig import ACTUATOR_LIMIT, Rig, sensor_unit


def _y_unit(text: str) -> str:
    try:
        return sensor_unit(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def add_rig_options(p, y_units: bool = True) -> None:
    """``--u-range MIN MAX`` (and ``--y-units UNIT`` unless ``y_units`` is False) on parser ``p``.

    Parameters
    ----------
    p : argparse.ArgumentParser
        The sub-command's parser.
    y_units : bool
        Also add ``--y-units``.
    """
    p.add_argument("--u-range", nargs=2, metavar=("MIN", "MAX"),
                   type=real(-ACTUATOR_LIMIT, ACTUATOR_LIMIT), default=None,
                   help="actuator range in its unit (V, or %% for a duty cycle or heater; default: the model "
                        "file's rig, the CE110's -10 10 V)")
    if y_units:
        p.add_argument("--y-units", metavar="UNIT", type=_y_unit, default=None,
                       help="the output's unit: V (converter volts), rpm, rad/s, degC, %% (default: from the "
                            "record's units row or names, else tacho volts)")


def rig_from_args(base: Rig, args) -> Rig:
    """``base`` with the command line's overrides; ``InputError`` for an empty range.

    Parameters
    ----------
    base : Rig
        The rig of the model file (or the CE110).
    args : argparse.Namespace
        Parsed options (``u_range``, ``y_units`` where the command has them).

    Returns
    -------
    Rig
    """
    from servotune.kernel.errors import InputError

    u_range = getattr(args, "u_range", None)
    if u_range is not None and not u_range[0] < u_range[1]:
        raise InputError(f"--u-range: MIN ({u_range[0]:g}) must be below MAX ({u_range[1]:g})")
    try:
        return base.with_overrides(u_range=tuple(u_range) if u_range is not None else None,
                                   y_unit=getattr(args, "y_units", None))
    except ValueError as exc:
        raise InputError(str(exc)) from None
