"""Design, simulation and validation on any rig: the CE110's code, in the rig's units.

The design layer's scenarios and metrics speak the CE110's tacho (1 V = 200 RPM; steps of
200 and 400 RPM). A rig in RPM, rad/s, °C or % is designed in a frame where one tacho volt is
``Rig.design_scale()`` of its own units (its ``step_y``), and the result is brought back:

* the model: K divided by the scale going in (``Rig.to_design``);
* the controller: the same law on the rig's output, its gains divided by the scale
  (``servotune.kernel.rig.controller_scaled``; exact for the PID and the PIDNN's input scale);
* the metrics: every ``*_rpm`` of the frame as ``*_y`` in the rig's unit
  (``servotune.kernel.rig.metrics_in_rig_units``).

The CE110 is the identity: its files and figures are those of ``design_controller_file``.
"""

from __future__ import annotations

from typing import TypeVar

from servotune.design.envelope import envelope_in_rig_units
from servotune.design.methods import DesignLoop, MethodOptions, Progress, design_controller_file
from servotune.kernel.controller_file import controller_from_dict, controller_to_dict
from servotune.kernel.model import FopdtModel
from servotune.kernel.rig import CE110, Rig, controller_scaled, metrics_in_rig_units

_C = TypeVar("_C")  # a controller class

__all__ = ["controller_in_frame", "design_on_rig"]


def design_on_rig(model: FopdtModel, rig: Rig, method: str, loop: DesignLoop | None = None,
                  options: MethodOptions | None = None, form: str | None = None,
                  progress: Progress = None) -> dict:
    """``design_controller_file`` for a model in ``rig``'s units; the file in those units.

    Parameters
    ----------
    model : FopdtModel
        K in ``rig.k_unit``, T and L [s].
    rig : Rig
        The rig (its actuator range is ``loop``'s, which the caller sets).
    method : str
        A design method (``servotune.design.methods.METHODS``).
    loop : DesignLoop, optional
        Ts, actuator range, load and anti-windup; default: the rig's range at Ts = 10 ms.
    options : MethodOptions, optional
        The method's options.
    form : {"parallel", "ideal"}, optional
        Form of the PID gains.
    progress : callable, optional
        Progress lines.

    Returns
    -------
    dict
        The controller-file object: gains for the rig's output unit, ``model`` in its units,
        ``metrics`` with ``*_y`` keys in ``rig.y_unit``, and ``rig`` (none of which changes for
        the CE110, which gets no ``rig`` key: its files stay as they were).
    """
    scale = rig.design_scale()
    loop = DesignLoop(u_min_v=rig.u_min, u_max_v=rig.u_max) if loop is None else loop
    data = design_controller_file(rig.to_design(model), method, loop, options, form, progress)
    if rig == CE110:
        return data
    if scale != 1.0:
        frame = controller_from_dict(data, "the designed controller")
        native = controller_scaled(frame, 1.0 / scale)
        data = {**data, **controller_to_dict(native, data["method"], model, form=data.get("form") or "parallel")}
        data["metrics"] = {name: metrics_in_rig_units(segs, rig) for name, segs in data.get("metrics", {}).items()}
        data["scaling"] = {"r_y": rig.y_unit, "u": rig.u_unit}
        data["design_frame"] = {"y_per_frame_volt": scale, "y_unit": rig.y_unit,
                                "note": f"designed on the CE110 scenarios with 1 V (200 RPM) = {scale:g} {rig.y_unit}; "
                                        f"gains act on the output in {rig.y_unit}"}
    for key in ("envelope", "envelope_check"):  # in the rig's unit, as the metrics
        if key in data:
            data[key] = envelope_in_rig_units(data[key], rig)
    data["rig"] = rig.to_dict()
    return data


def controller_in_frame(controller: _C, rig: Rig) -> _C:
    """A controller of a file in ``rig``'s units as the design frame's (gains times the scale).

    Parameters
    ----------
    controller : object on the step contract
        As loaded from the controller file.
    rig : Rig
        Its rig.

    Returns
    -------
    object
    """
    return controller_scaled(controller, rig.design_scale())
