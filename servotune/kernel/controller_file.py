"""Controller files: what ``design`` exports and ``simulate``/``run`` load (numpy only).

Schema ``servotune.controller/1``. Common keys: ``kind`` ("pid" or "pidnn", or another kind
registered in ``servotune.kernel.kinds``, which holds each kind's own keys), ``method``,
``sample_time_s``, ``u_min_v``, ``u_max_v``, ``model`` (K, T, L it was designed for), optional
``metrics`` and ``notes``.

- ``kind = "pid"``: ``form`` ("parallel" or "ideal"), ``Kp``, ``Ki``, ``Kd`` in that form
  (parallel: u = Kp·e + Ki·∫e + Kd·de/dt; ideal: u = Kp·(e + Ki·∫e + Kd·de/dt)), and optionally
  ``setpoint_weight_p``, ``setpoint_weight_d``, ``derivative_filter_n``, ``anti_windup``.
- ``kind = "pidnn"``: ``input_weights`` (3 rows P, I, D of [w_r, w_y]), ``output_weights`` (3),
  ``y_scale_v``, ``u_scale_v``.
"""

from __future__ import annotations

import os
from typing import Any

from servotune.kernel.contract import Controller, RangedController
from servotune.kernel.errors import InputError
from servotune.kernel.jsonfile import JsonObject, read_json, write_json
from servotune.kernel.kinds import MAGNITUDE_MAX, Common, kind_named, kind_of
from servotune.kernel.kinds import file_number as _number
from servotune.kernel.model import FopdtModel, check_plausible

CONTROLLER_SCHEMA = "servotune.controller/1"
# Ts a controller may have: from 0.5 ms (the fastest loop an NI card paced by a PC holds) to 0.5 s
# (the step scenario still has 30 samples). ``servotune design --ts`` takes the same range.
SAMPLE_TIME_RANGE_S = (5e-4, 0.5)
__all__ = ["CONTROLLER_SCHEMA", "MAGNITUDE_MAX", "SAMPLE_TIME_RANGE_S", "controller_from_dict",
           "controller_to_dict", "load_controller_file", "write_controller_file"]


def controller_from_dict(data: dict, where: str = "controller") -> RangedController:
    """Build the controller a controller-file object describes, validating it.

    Parameters
    ----------
    data : dict
        The controller-file object (without or with ``schema``).
    where : str
        The file or object named in error messages.

    Returns
    -------
    RangedController
        An object of the class of the registered kind ``data["kind"]`` (``servotune.kernel.kinds``).
    """
    kind = kind_named(data.get("kind"), where)
    ts = _number(data, "sample_time_s", where)
    if not SAMPLE_TIME_RANGE_S[0] <= ts <= SAMPLE_TIME_RANGE_S[1]:
        raise InputError(f"{where}: 'sample_time_s' = {ts:g} s is outside [{SAMPLE_TIME_RANGE_S[0]:g}, "
                         f"{SAMPLE_TIME_RANGE_S[1]:g}] s; design the controller again with 'servotune design --ts'")
    u_min = _number(data, "u_min_v", where, -10.0)
    u_max = _number(data, "u_max_v", where, 10.0)
    if "model" in data:  # the plant it was designed for, which `run` simulates by default
        model = data["model"]
        if not isinstance(model, dict):
            raise InputError(f"{where}: 'model' must be an object with K, T, L")
        try:
            check_plausible(FopdtModel.from_dict(model), ts, allow_negative_gain=True)
        except ValueError as exc:
            raise InputError(f"{where}: 'model': {exc}") from None
    try:
        return kind.from_dict(data, where, Common(ts, u_min, u_max))
    except ValueError as exc:
        if isinstance(exc, InputError):
            raise
        raise InputError(f"{where}: {exc}") from None


def controller_to_dict(controller: Controller, method: str, model: FopdtModel | None = None,
                       form: str = "parallel", **extra: Any) -> dict:
    """The controller-file object for ``controller`` (without the ``schema`` key).

    Parameters
    ----------
    controller : Controller
        A controller of a registered kind (``TypeError`` otherwise).
    method : str
        The design method's name.
    model : FopdtModel, optional
        The model it was designed for.
    form : {"parallel", "ideal"}
        The form its gains are written in (kinds with gains only).
    **extra
        Further keys (metrics, notes ...), written last.

    Returns
    -------
    dict
    """
    kind = kind_of(controller)
    out: JsonObject = {"method": method, "sample_time_s": controller.sample_time_s,
                           "u_min_v": controller.u_min_v, "u_max_v": controller.u_max_v}  # type: ignore[attr-defined]
    out.update(kind.to_dict(controller, form))
    if model is not None:
        out["model"] = model.to_dict()
    out.update(extra)
    return out


def load_controller_file(path: str | os.PathLike) -> tuple[RangedController, dict]:
    """Read and validate a controller file.

    Parameters
    ----------
    path : str or path-like
        A file of schema ``servotune.controller/1``.

    Returns
    -------
    controller : RangedController
    data : dict
        The whole object.
    """
    data = read_json(path, CONTROLLER_SCHEMA)
    return controller_from_dict(data, str(path)), data


def write_controller_file(path: str | os.PathLike, data: dict) -> None:
    """Validate ``data`` by building its controller, then write it atomically.

    Parameters
    ----------
    path : str or path-like
        The file to write.
    data : dict
        The controller-file object (``controller_to_dict``).
    """
    controller_from_dict(data, str(path))
    write_json(path, data, CONTROLLER_SCHEMA)
