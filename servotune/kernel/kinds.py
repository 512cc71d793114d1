"""The controller kinds a controller file can hold, and the plant kinds a model file can: one entry per kind.

A kind is the ``kind`` key of a controller file (``"pid"``, ``"pidnn"``). Its ``ControllerKind``
entry says, in one place, how the kind is written to and read from a file, which variables it
exports to MATLAB, how it is inverted for a reverse-acting plant, how its scaling is described and
whether its weights can be learned. Every site that used to ask ``isinstance(controller, ...)``
asks the registry instead (``kind_of``, ``kind_named``, ``is_learnable``), so a third controller
kind is added by one ``register_kind`` call here.

Numpy only, like the rest of the kernel.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Generic, Protocol, TypeGuard, TypeVar

import numpy as np

from servotune.kernel.contract import Controller, RangedController
from servotune.kernel.errors import InputError
from servotune.kernel.model import FopdtModel
from servotune.kernel.motor import MOTOR_KIND, Ce110Motor, small_signal_fopdt
from servotune.kernel.path_pid import PATH_TAPS_MAX, PathPidController
from servotune.kernel.pid import ANTI_WINDUP, FORMS, PidController
from servotune.kernel.pidnn import ANTI_WINDUP as PIDNN_ANTI_WINDUP
from servotune.kernel.pidnn import PidnnController

__all__ = ["FOPDT_PLANT", "MAGNITUDE_MAX", "MOTOR_PLANT", "PID", "PIDNN", "PID_PATH", "Common", "ControllerKind",
           "PlantKind", "file_number", "is_learnable", "kind_named", "kind_names", "kind_of", "plant_kind_named",
           "plant_kind_names", "plant_kind_of", "register_kind", "register_plant_kind", "unregister_kind"]

_C = TypeVar("_C", bound=RangedController)  # a kind's controller class
_P = TypeVar("_P")  # a plant kind's model class

# Gains, weights and scales beyond this are a corrupt file, and would overflow a simulation.
MAGNITUDE_MAX = 1e9


def file_number(data: dict, key: str, where: str, default: float | None = None) -> float:
    """The finite JSON number ``data[key]`` (``default`` when absent), or ``InputError``.

    Parameters
    ----------
    data : dict
        A controller-file object.
    key : str
        The key to read.
    where : str
        The file or object named in the error message.
    default : float, optional
        The value of an absent key; without one, an absent key is an error.

    Returns
    -------
    float
        The value, of magnitude at most ``MAGNITUDE_MAX``.
    """
    if key not in data:
        if default is not None:
            return default
        raise InputError(f"{where}: missing '{key}'")
    value = data[key]
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise InputError(f"{where}: '{key}' must be a JSON number, got {value!r} ({type(value).__name__})")
    if not (math.isfinite(float(value)) and abs(value) <= MAGNITUDE_MAX):
        raise InputError(f"{where}: '{key}' = {value!r} is not a finite number of magnitude <= {MAGNITUDE_MAX:g}")
    return float(value)


@dataclass(frozen=True)
class Common:
    """The keys every controller file has, already validated: Ts [s] and the actuator range [V]."""

    sample_time_s: float
    u_min_v: float
    u_max_v: float


@dataclass(frozen=True)
class ControllerKind(Generic[_C]):
    """Everything the file formats, the design layer and the runtime need to know about one kind.

    Attributes
    ----------
    name : str
        The file's ``kind`` value.
    type : type
        The controller class (it follows the step contract of ``servotune.kernel.contract``).
    from_dict : callable
        ``from_dict(data, where, common) -> controller``: the kind's own keys of a controller-file
        object, validated (``InputError`` naming ``where``); ``common`` holds Ts and the range.
    to_dict : callable
        ``to_dict(controller, form) -> dict``: the kind's own keys (``kind`` included).
    file_keys : tuple of str
        The keys ``to_dict`` writes, so that a copy of a file can drop exactly them.
    parameters_key : str
        The name under which ``parameters`` are reported (``gains``, ``weights``).
    parameters : callable
        ``parameters(controller) -> dict``: the tuned values, for reports.
    mat_variables : callable
        ``mat_variables(controller, data) -> dict``: the kind's MATLAB variables
        (``servotune.design.export_mat``); ``data`` is the controller-file object.
    inverted : callable
        ``inverted(controller, u_min_v, u_max_v) -> controller``: the controller u = −u' on the
        range [u_min_v, u_max_v] (``servotune.design.reverse_acting``).
    scaling_note : callable
        ``scaling_note(controller) -> dict``: the units and scales of its inputs and output.
    learnable : bool
        True when its weights can be learned online or optimised (it has ``weights`` and
        ``with_weights``): what ``servotune run --learn`` and the PIDNN optimiser accept.
    has_form : bool
        True when its gains can be written in the parallel or the ideal form.
    """

    name: str
    type: type[_C]
    from_dict: Callable[[dict, str, Common], _C]
    to_dict: Callable[[_C, str], dict]
    file_keys: tuple[str, ...]
    parameters_key: str
    parameters: Callable[[_C], dict]
    mat_variables: Callable[[_C, dict], dict]
    inverted: Callable[[_C, float, float], _C]
    scaling_note: Callable[[_C], dict]
    learnable: bool = False
    has_form: bool = False


_KINDS: dict[str, ControllerKind] = {}


def register_kind(kind: ControllerKind[_C]) -> ControllerKind[_C]:
    """Add ``kind`` to the registry (a name or a class registered twice is an error).

    Parameters
    ----------
    kind : ControllerKind
        The new kind.

    Returns
    -------
    ControllerKind
        ``kind``, so that a module can keep it under a name.
    """
    if kind.name in _KINDS:
        raise ValueError(f"controller kind {kind.name!r} is registered already")
    if any(k.type is kind.type for k in _KINDS.values()):
        raise ValueError(f"{kind.type.__name__} is registered already")
    _KINDS[kind.name] = kind
    return kind


def unregister_kind(name: str) -> None:
    """Remove the kind ``name`` (for tests that register a kind of their own).

    Parameters
    ----------
    name : str
        A registered kind's name.
    """
    del _KINDS[name]


def kind_names() -> tuple[str, ...]:
    """The registered kinds' names, in registration order.

    Returns
    -------
    tuple of str
    """
    return tuple(_KINDS)


def kind_named(name: object, where: str = "controller") -> ControllerKind:
    """The kind called ``name`` (a controller file's ``kind``), or ``InputError``.

    Parameters
    ----------
    name : object
        The ``kind`` value read from a file (any JSON value).
    where : str
        The file or object named in the error message.

    Returns
    -------
    ControllerKind
    """
    if not isinstance(name, str) or name not in _KINDS:
        raise InputError(f"{where}: 'kind' must be one of {kind_names()}, got {name!r}")
    return _KINDS[name]


def kind_of(controller: Controller) -> ControllerKind:
    """The kind of ``controller`` (its exact class), or ``TypeError`` for a class not registered.

    Parameters
    ----------
    controller : Controller
        A controller of a registered class.

    Returns
    -------
    ControllerKind
    """
    for kind in _KINDS.values():
        if type(controller) is kind.type:
            return kind
    raise TypeError(f"{type(controller).__name__} is not a registered controller kind")


class Learnable(Protocol):
    """What the controllers of a learnable kind have: their weights as one vector."""

    @property
    def weights(self) -> np.ndarray: ...


def is_learnable(controller: object) -> TypeGuard[Learnable]:
    """True when ``controller``'s kind can learn its weights (False for anything else).

    Parameters
    ----------
    controller : object
        Anything; objects of no registered kind are not learnable.

    Returns
    -------
    bool
        A type guard: True narrows ``controller`` to :class:`Learnable`.
    """
    try:
        return kind_of(controller).learnable  # type: ignore[arg-type]
    except TypeError:
        return False


# --- PID ---------------------------------------------------------------------------------------

def _pid_from_dict(data: dict, where: str, common: Common) -> PidController:
    form = data.get("form", "parallel")
    if form not in FORMS:
        raise InputError(f"{where}: 'form' must be one of {FORMS}, got {form!r}")
    kp, ki, kd = (file_number(data, k, where) for k in ("Kp", "Ki", "Kd"))
    anti_windup = data.get("anti_windup", "conditional")
    if anti_windup not in ANTI_WINDUP:
        raise InputError(f"{where}: 'anti_windup' must be one of {ANTI_WINDUP}")
    n = data.get("derivative_filter_n")
    extra = dict(
        sample_time_s=common.sample_time_s, u_min_v=common.u_min_v, u_max_v=common.u_max_v,
        setpoint_weight_p=file_number(data, "setpoint_weight_p", where, 1.0),
        setpoint_weight_d=file_number(data, "setpoint_weight_d", where, 1.0),
        derivative_filter_n=None if n is None else file_number(data, "derivative_filter_n", where),
        anti_windup=anti_windup,
        tracking_gain_per_s=(None if data.get("tracking_gain_per_s") is None
                             else file_number(data, "tracking_gain_per_s", where)),
        setpoint_filter_s=file_number(data, "setpoint_filter_s", where, 0.0),
        setpoint_lead=file_number(data, "setpoint_lead", where, 1.0),
    )
    if form == "ideal":
        return PidController.from_ideal(kp, ki, kd, **extra)
    return PidController(kp, ki, kd, **extra)


def _pid_to_dict(controller: PidController, form: str) -> dict:
    if form not in FORMS:
        raise ValueError(f"form must be one of {FORMS}")
    kp, ki, kd = (controller.ideal_gains() if form == "ideal"
                  else (controller.kp, controller.ki_per_s, controller.kd_s))
    out = dict(kind="pid", form=form, Kp=kp, Ki=ki, Kd=kd,
               setpoint_weight_p=controller.setpoint_weight_p,
               setpoint_weight_d=controller.setpoint_weight_d,
               derivative_filter_n=controller.derivative_filter_n,
               anti_windup=controller.anti_windup)
    if controller.anti_windup == "back-calculation":  # only then: the other schemes' files stay as they were
        out["tracking_gain_per_s"] = controller.tracking_gain()
    if controller.setpoint_filter_s > 0.0:  # only then, as above
        out["setpoint_filter_s"] = controller.setpoint_filter_s
        out["setpoint_lead"] = controller.setpoint_lead
    return out


def _pid_parameters(controller: PidController) -> dict:
    return {"Kp": controller.kp, "Ki": controller.ki_per_s, "Kd": controller.kd_s,
            "setpoint_weight_p": controller.setpoint_weight_p,
            "setpoint_weight_d": controller.setpoint_weight_d, "anti_windup": controller.anti_windup}


def _pid_mat(controller: PidController, data: dict) -> dict:
    form = data.get("form", "parallel")
    p, i, d = (controller.ideal_gains() if form == "ideal"
               else (controller.kp, controller.ki_per_s, controller.kd_s))
    return dict(Kp=controller.kp, Ki=controller.ki_per_s, Kd=controller.kd_s, form=form,
                b=controller.setpoint_weight_p, c=controller.setpoint_weight_d,
                N=float(controller.derivative_filter_n or 0.0), P=p, I=i, D=d,
                Tf=controller.setpoint_filter_s, a=controller.setpoint_lead)


def _pid_inverted(controller: PidController, u_min_v: float, u_max_v: float) -> PidController:
    return dataclasses.replace(controller, kp=-controller.kp, ki_per_s=-controller.ki_per_s,
                               kd_s=-controller.kd_s, u_min_v=u_min_v, u_max_v=u_max_v)


def _pid_scaling(controller: PidController) -> dict:
    return {"r_y": "tacho volts (1 V = 200 RPM)", "u": "volts"}


PID = register_kind(ControllerKind(
    name="pid", type=PidController, from_dict=_pid_from_dict, to_dict=_pid_to_dict,
    file_keys=("kind", "form", "Kp", "Ki", "Kd", "setpoint_weight_p", "setpoint_weight_d",
               "derivative_filter_n", "anti_windup", "tracking_gain_per_s"),
    parameters_key="gains", parameters=_pid_parameters, mat_variables=_pid_mat, inverted=_pid_inverted,
    scaling_note=_pid_scaling, learnable=False, has_form=True))


# --- PIDNN -------------------------------------------------------------------------------------

def _pidnn_from_dict(data: dict, where: str, common: Common) -> PidnnController:
    w_in = data.get("input_weights")
    w_out = data.get("output_weights")
    if not (isinstance(w_in, list) and len(w_in) == 3 and all(isinstance(row, list) and len(row) == 2 for row in w_in)):
        raise InputError(f"{where}: 'input_weights' must be 3 rows of [w_r, w_y]")
    if not (isinstance(w_out, list) and len(w_out) == 3):
        raise InputError(f"{where}: 'output_weights' must be a list of 3 numbers")
    for value in [v for row in w_in for v in row] + list(w_out):
        if (isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(float(value))
                or abs(value) > MAGNITUDE_MAX):
            raise InputError(f"{where}: weights must be finite JSON numbers of magnitude <= "
                             f"{MAGNITUDE_MAX:g}, got {value!r}")
    anti_windup = data.get("anti_windup", "clamp")
    if anti_windup not in PIDNN_ANTI_WINDUP:
        raise InputError(f"{where}: 'anti_windup' must be one of {', '.join(PIDNN_ANTI_WINDUP)}, got {anti_windup!r}")
    beta = file_number(data, "tracking_gain", where, 0.0)
    if (anti_windup == "back-calculation") != (beta != 0.0) or not 0.0 <= beta <= 1.0:
        raise InputError(f"{where}: 'tracking_gain' must be in (0, 1] with back-calculation and absent with "
                         f"'clamp', got {beta!r}")
    return PidnnController(
        tuple(tuple(row) for row in w_in), tuple(w_out), common.sample_time_s,
        file_number(data, "y_scale_v", where, 10.0), file_number(data, "u_scale_v", where, 10.0),
        common.u_min_v, common.u_max_v, anti_windup, beta,
    )


def _pidnn_to_dict(controller: PidnnController, form: str) -> dict:
    out = dict(kind="pidnn", input_weights=[list(row) for row in controller.input_weights],
               output_weights=list(controller.output_weights),
               y_scale_v=controller.y_scale_v, u_scale_v=controller.u_scale_v)
    if controller.anti_windup != "clamp":  # the paper's network keeps the files it always had
        out.update(anti_windup=controller.anti_windup, tracking_gain=controller.tracking_gain)
    return out


def _pidnn_parameters(controller: PidnnController) -> dict:
    return {"input_weights": [list(r) for r in controller.input_weights],
            "output_weights": list(controller.output_weights)}


def _pidnn_mat(controller: PidnnController, data: dict) -> dict:
    return dict(W=np.asarray(controller.input_weights, dtype=float),
                w_out=np.asarray(controller.output_weights, dtype=float).reshape(1, 3),
                y_scale=float(controller.y_scale_v), u_scale=float(controller.u_scale_v), form="pidnn")


def _pidnn_inverted(controller: PidnnController, u_min_v: float, u_max_v: float) -> PidnnController:
    # Negating the output weights negates v, hence u = clip(u_scale·v): the hidden layer is unchanged.
    w_out = tuple(float(w) for w in -np.asarray(controller.output_weights, dtype=float))
    return dataclasses.replace(controller, output_weights=w_out, u_min_v=u_min_v, u_max_v=u_max_v)


def _pidnn_scaling(controller: PidnnController) -> dict:
    return {"y_scale_v": controller.y_scale_v, "u_scale_v": controller.u_scale_v,
            "inputs": "r_n = r/y_scale_v, y_n = y/y_scale_v (tacho volts; 1 V = 200 RPM)",
            "output": "u = clip(u_scale_v·v, u_min_v, u_max_v)"}


PIDNN = register_kind(ControllerKind(
    name="pidnn", type=PidnnController, from_dict=_pidnn_from_dict, to_dict=_pidnn_to_dict,
    file_keys=("kind", "input_weights", "output_weights", "y_scale_v", "u_scale_v", "anti_windup", "tracking_gain"),
    parameters_key="weights", parameters=_pidnn_parameters, mat_variables=_pidnn_mat,
    inverted=_pidnn_inverted, scaling_note=_pidnn_scaling, learnable=True, has_form=False))


# --- PID with a designed set-point path and a reference governor ---------------------------------

def _number_list(data: dict, key: str, where: str, min_length: int) -> tuple[float, ...]:
    values = data.get(key, [] if min_length == 0 else None)
    if not (isinstance(values, list) and min_length <= len(values) <= PATH_TAPS_MAX):
        raise InputError(f"{where}: '{key}' must be a list of {min_length}..{PATH_TAPS_MAX} numbers")
    for value in values:
        if (isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(float(value))
                or abs(value) > MAGNITUDE_MAX):
            raise InputError(f"{where}: '{key}' must hold finite JSON numbers of magnitude <= {MAGNITUDE_MAX:g}, "
                             f"got {value!r}")
    return tuple(float(v) for v in values)


def _path_from_dict(data: dict, where: str, common: Common) -> PathPidController:
    kt = file_number(data, "tracking_gain_per_s", where)
    limit = file_number(data, "governor_limit_v", where, min(abs(common.u_min_v), abs(common.u_max_v)))
    if kt < 0.0 or limit <= 0.0:
        raise InputError(f"{where}: 'tracking_gain_per_s' must be >= 0 and 'governor_limit_v' > 0")
    return PathPidController(file_number(data, "Kp", where), file_number(data, "Ki", where),
                             file_number(data, "Kd", where), kt, _number_list(data, "path_taps", where, 1),
                             _number_list(data, "governor_response_v", where, 0), limit, common.sample_time_s,
                             common.u_min_v, common.u_max_v)


def _path_to_dict(controller: PathPidController, form: str) -> dict:
    return dict(kind="pid-path", Kp=controller.kp, Ki=controller.ki_per_s, Kd=controller.kd_s,
                tracking_gain_per_s=controller.tracking_gain_per_s, path_taps=list(controller.path_taps),
                governor_response_v=list(controller.governor_response_v),
                governor_limit_v=controller.governor_limit_v)


def _path_parameters(controller: PathPidController) -> dict:
    return {"Kp": controller.kp, "Ki": controller.ki_per_s, "Kd": controller.kd_s,
            "tracking_gain_per_s": controller.tracking_gain_per_s, "path_taps": len(controller.path_taps),
            "governor_limit_v": controller.governor_limit_v}


def _path_mat(controller: PathPidController, data: dict) -> dict:
    return dict(Kp=controller.kp, Ki=controller.ki_per_s, Kd=controller.kd_s, Kt=controller.tracking_gain_per_s,
                h=np.asarray(controller.path_taps, dtype=float).reshape(1, -1),
                U=np.asarray(controller.governor_response_v, dtype=float).reshape(1, -1),
                u_gov=controller.governor_limit_v, form="pid-path")


def _path_inverted(controller: PathPidController, u_min_v: float, u_max_v: float) -> PathPidController:
    # u = −u': every term of the law changes sign, the prediction of the command with it.
    return dataclasses.replace(controller.scaled(-1.0), tracking_gain_per_s=controller.tracking_gain_per_s,
                               u_min_v=u_min_v, u_max_v=u_max_v)


def _path_scaling(controller: PathPidController) -> dict:
    return {"r_y": "tacho volts (1 V = 200 RPM)", "u": "volts",
            "path_taps": "V of command per V of governed set-point, one per sample",
            "governor_response_v": "the nominal loop's command per V of set-point step, one per sample"}


PID_PATH = register_kind(ControllerKind(
    name="pid-path", type=PathPidController, from_dict=_path_from_dict, to_dict=_path_to_dict,
    file_keys=("kind", "Kp", "Ki", "Kd", "tracking_gain_per_s", "path_taps", "governor_response_v",
               "governor_limit_v"),
    parameters_key="gains", parameters=_path_parameters, mat_variables=_path_mat, inverted=_path_inverted,
    scaling_note=_path_scaling, learnable=False, has_form=False))


# --- Plant kinds ---------------------------------------------------------------------------------
# A model file's ``kind`` (absent: fopdt) says which plant it holds. Each entry says how the plant
# is read from the file's object and what its small-signal FOPDT is (the model the model-based
# stages use), so a new plant kind is one register_plant_kind call.


@dataclass(frozen=True)
class PlantKind(Generic[_P]):
    """A plant a model file can hold.

    Attributes
    ----------
    name : str
        The file's ``kind`` value.
    type : type
        The plant model's class.
    from_dict : callable
        ``from_dict(data) -> plant``: the plant from the file's whole object (``ValueError`` if
        invalid).
    small_signal : callable
        ``small_signal(plant) -> FopdtModel``: the FOPDT the model-based stages use.
    """

    name: str
    type: type[_P]
    from_dict: Callable[[dict], _P]
    small_signal: Callable[[_P], FopdtModel]


_PLANT_KINDS: dict[str, PlantKind] = {}


def register_plant_kind(kind: PlantKind[_P]) -> PlantKind[_P]:
    """Add ``kind`` to the plant registry (a name registered twice is an error).

    Parameters
    ----------
    kind : PlantKind

    Returns
    -------
    PlantKind
    """
    if kind.name in _PLANT_KINDS:
        raise ValueError(f"plant kind {kind.name!r} is registered already")
    _PLANT_KINDS[kind.name] = kind
    return kind


def plant_kind_names() -> tuple[str, ...]:
    """The registered plant kinds' names, in registration order.

    Returns
    -------
    tuple of str
    """
    return tuple(_PLANT_KINDS)


def plant_kind_named(name: object, where: str = "model") -> PlantKind:
    """The plant kind called ``name`` (a model file's ``kind``), or ``InputError``.

    Parameters
    ----------
    name : object
        The ``kind`` value read from a file.
    where : str
        The file named in the error message.

    Returns
    -------
    PlantKind
    """
    if not isinstance(name, str) or name not in _PLANT_KINDS:
        raise InputError(f"{where}: 'kind' must be one of {', '.join(plant_kind_names())}, got {name!r}")
    return _PLANT_KINDS[name]


def plant_kind_of(plant: object) -> PlantKind:
    """The kind of a plant model (its exact class), or ``TypeError``.

    Parameters
    ----------
    plant : object
        A plant model of a registered class.

    Returns
    -------
    PlantKind
    """
    for kind in _PLANT_KINDS.values():
        if type(plant) is kind.type:
            return kind
    raise TypeError(f"{type(plant).__name__} is not a registered plant kind")


FOPDT_PLANT = register_plant_kind(PlantKind("fopdt", FopdtModel, FopdtModel.from_dict, lambda model: model))
def _motor_from_file(data: dict) -> Ce110Motor:
    return Ce110Motor.from_dict(data.get("motor"))  # type: ignore[arg-type]


MOTOR_PLANT = register_plant_kind(PlantKind(MOTOR_KIND, Ce110Motor, _motor_from_file, small_signal_fopdt))
