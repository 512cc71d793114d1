"""What ``servotune run`` sets up before the loop starts: the plant model, the set-point and the
learning wrapper, each validated (``InputError``) before anything moves.

Numpy only, like the rest of the rig path (``tests/runtime/test_light_imports.py``).
"""

from __future__ import annotations

import os
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from servotune.kernel.contract import Controller
from servotune.kernel.errors import InputError
from servotune.kernel.model import FopdtModel
from servotune.kernel.rig import CE110, Rig
from servotune.kernel.scenarios import Scenario

if TYPE_CHECKING:  # the runtime is imported where it runs (learning_controller)
    from servotune.runtime.controllers import LearningPidnn
    from servotune.runtime.learning import ModelLearningPidnn

__all__ = ["RunSignals", "designed_model", "learning_controller", "run_signals"]

SETPOINT_LIMIT_V = 10.0  # the tacho's full scale (2000 RPM): a set-point there cannot be measured


@dataclass(frozen=True)
class RunSignals:
    """The set-point and load of a run, one value per sample.

    Attributes
    ----------
    scenario : Scenario or None
        The scenario (a set-point file's own one for a reference file; None when that file has
        too many changes to be one, see ``servotune.runtime.reference.reference_scenario``).
    reference_v : ndarray
        Set-point per sample [tacho V].
    load_v : ndarray
        Input-referred load per sample [V] (one zero for a reference file).
    """

    scenario: Scenario | None
    reference_v: np.ndarray
    load_v: np.ndarray


def designed_model(data: dict, where: str) -> FopdtModel | None:
    """The model a controller file says it was designed for, or None when it names none.

    Parameters
    ----------
    data : dict
        The controller-file object.
    where : str
        The file named in the error message.

    Returns
    -------
    FopdtModel or None
    """
    if not isinstance(data.get("model"), dict):
        return None
    try:
        return FopdtModel.from_dict(data["model"])
    except ValueError as exc:
        raise InputError(f"{where}: 'model': {exc}") from None


def run_signals(sample_time_s: float, scenario: str | None = None, load_v: float | None = None,
                duration_s: float | None = None, reference_file: str | os.PathLike | None = None,
                check_duration: Callable[[float, float], None] | None = None, rig: Rig = CE110,
                offset_y: float = 0.0) -> RunSignals:
    """The set-point (and load) of a run: a named scenario, cut to ``duration_s``, or a set-point file.

    The set-point is in the rig's output unit: a scenario's design-frame step times
    :meth:`Rig.design_scale` (1 on the CE110, whose set-points are tacho volts) from the rest
    level ``offset_y``; a set-point file's values are taken as they are. The scenario itself stays
    in the design frame (from rest at 0), for the metrics.

    Parameters
    ----------
    sample_time_s : float
        Ts of the loop [s].
    scenario : str, optional
        A scenario name (default ``step``); not with ``reference_file``.
    load_v : float, optional
        Load step of the ``load`` scenario [V].
    duration_s : float, optional
        Run length [s]; None: the scenario's, or the set-point file's last time + Ts.
    reference_file : str or path-like, optional
        A set-point file with columns t and r (or r_rpm).
    check_duration : callable, optional
        ``check_duration(duration_s, sample_time_s)`` refuses a length (``InputError``).
    rig : Rig
        The rig the run drives (the CE110 by default).
    offset_y : float
        The plant's output at rest under 0 command [the rig's output unit] (a model's offset).

    Returns
    -------
    RunSignals
    """
    from servotune.kernel.scenarios import make_scenario
    from servotune.runtime.reference import load_reference, reference_scenario, sample_reference

    load = np.zeros(1)
    if reference_file:
        if load_v is not None:
            raise InputError("--load sets the load step of --scenario load; it does not apply to --reference")
        t_ref, r_ref = load_reference(reference_file, rig.rpm_per_y, "tacho V" if rig.y_unit == "V" else rig.y_unit)
        duration = duration_s if duration_s is not None else float(t_ref[-1]) + sample_time_s
        if check_duration is not None:
            check_duration(duration, sample_time_s)
        reference = sample_reference(t_ref, r_ref, sample_time_s, duration)
        sc = reference_scenario((reference - offset_y) / rig.design_scale(), sample_time_s)
    else:
        name = scenario or "step"
        if load_v is not None and name != "load":
            raise InputError("--load sets the load step of --scenario load")
        try:
            sc = make_scenario(name, **({} if load_v is None else {"load_v": load_v}))
            if duration_s is not None:  # the set-point and load changes before the end, no later ones
                d = duration_s
                sc = Scenario(sc.name, d, tuple(c for c in sc.setpoints_rpm if c[0] < d),
                              tuple(c for c in sc.loads_v if c[0] < d))
        except ValueError as exc:
            raise InputError(f"scenario: {exc}") from None
        reference = sc.reference_v(sample_time_s) * rig.design_scale() + offset_y
        load = sc.load_v(sample_time_s)
    _check_setpoint_range(reference, rig)
    return RunSignals(sc, reference, load)


def _check_setpoint_range(reference: np.ndarray, rig: Rig) -> None:
    """Refuse a set-point the sensor cannot read: the tacho's full scale, or the rig's sensor range."""
    if rig.output_in_converter_volts:
        if np.any(np.abs(reference) >= SETPOINT_LIMIT_V):
            raise InputError("the set-point reaches the tacho's 10 V (2000 RPM) full scale")
        return
    lo = -np.inf if rig.y_min is None else rig.y_min
    hi = np.inf if rig.y_max is None else rig.y_max
    outside = (reference <= lo) | (reference >= hi)
    if np.any(outside):
        r = float(reference[np.argmax(outside)])
        raise InputError(f"the set-point {r:g} {rig.y_unit} reaches the sensor's range [{lo:g}, {hi:g}] {rig.y_unit}")


def learning_controller(controller: Controller, data: dict, where: str, rule: str | None = None,
                        rate: float | None = None) -> LearningPidnn | ModelLearningPidnn:
    """``controller`` wrapped for online learning by ``rule`` (``shu`` or ``model``).

    The model rule learns through what the tool knows of the plant: the model the controller was
    designed for (the file's), never the simulated truth of the sim backend.

    Parameters
    ----------
    controller : Controller
        A learnable controller (a PIDNN; ``InputError`` otherwise).
    data : dict
        Its controller-file object.
    where : str
        The controller file, for messages.
    rule : {"shu", "model", "model-gn"}, optional
        The learning rule (default ``shu``); ``model-gn`` is the model rule with its Gauss–Newton
        step at each set-point change (``LearningSettings.model_step_rule``).
    rate : float, optional
        The learning rate; None: the rule's default.

    Returns
    -------
    Controller
        The learning wrapper.
    """
    from servotune.runtime.controllers import LearningSettings, with_learning

    options: dict = {"rule": "model", "model_step_rule": "gauss-newton"} if rule == "model-gn" else {
        "rule": rule or "shu"}
    if rate is not None:
        options["rate"] = rate
    try:
        settings = LearningSettings(**options)
    except ValueError as exc:
        raise InputError(f"--learning-rate: {exc}") from None
    design = None
    if settings.rule == "model":
        design = designed_model(data, where)
        if design is None:
            raise InputError(f"{where} does not say which model it was designed for; "
                             "--learning-rule model needs it")
    return with_learning(controller, settings, design)
