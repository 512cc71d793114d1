"""The model file ``servotune identify -o`` writes and ``design``/``simulate``/``run`` read.

Schema ``servotune.model/2`` (``/1`` files still load: they are CE110 records): a JSON object
with ``K``, ``T`` [s], ``L`` [s] (the FOPDT model) and
whatever else the identification reported (``offset``, ``fit_percent``, ``std``, ``ci95``,
``method``, ``n_samples``, ``warnings`` …). Only the model keys are needed to load it; the
uncertainty (``ci95``) is read by robust design when present. ``/2`` adds ``rig``
(``servotune.kernel.rig``): the actuator range and the sensor's unit, in which K is stated
(``units.K``); a file without it is a CE110's.

``kind`` says which plant the file holds: ``fopdt`` (also when the key is absent: the FOPDT, or
with ``structure`` p2d a P2D) or ``ce110-motor``, a physical CE110 (:mod:`servotune.kernel.motor`)
whose parameters are the object ``motor``. A motor file's ``K``, ``T``, ``L`` are its small-signal
FOPDT (``small_signal_fopdt``), what the model-based stages (design, validate) use; the stages
that simulate (``simulate``, ``run --backend sim``, ``experiment``, ``autotune --backend sim``) run
the motor itself (:func:`load_plant`).
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable

from servotune.kernel.errors import InputError
from servotune.kernel.jsonfile import read_json, write_json
from servotune.kernel.kinds import plant_kind_named, plant_kind_of
from servotune.kernel.model import FopdtModel, P2dModel, check_plausible
from servotune.kernel.motor import Ce110Motor
from servotune.kernel.rig import CE110, Rig, rig_from_dict

MODEL_SCHEMA = "servotune.model/2"
OLD_MODEL_SCHEMAS = ("servotune.model/1",)  # read as CE110 files (no ``rig``)
# ``structure``: p1d (FOPDT, also when the key is absent) or p2d (two lags; then ``K``, ``T``, ``L``
# hold its FOPDT equivalent by the half rule, and ``p2d`` the model itself: see servotune.sysid.identify_p2d).
STRUCTURES = ("p1d", "p2d")


def load_model_file(path: str | os.PathLike, sample_time_s: float = 0.01, allow_negative_gain: bool = False,
                    warn: Callable[[str], object] | None = None) -> tuple[FopdtModel, dict]:
    """Read a model file: the model, and the whole validated object (for ``ci95`` etc.).

    The model must be plausible for a controller sampled at ``sample_time_s``
    (``servotune.kernel.model.check_plausible``); its warnings are passed to ``warn`` when given.

    Parameters
    ----------
    path : path-like
        The model file (schema ``servotune.model/1``).
    sample_time_s : float
        Sample time of the controller the model is for [s]; the plausibility limits scale with it.
    allow_negative_gain : bool
        Accept K < 0 (a reverse-acting plant) without an error.
    warn : callable, optional
        Called with each plausibility warning, prefixed with the path.

    Returns
    -------
    model : FopdtModel
        The FOPDT model.
    data : dict
        The whole validated object (``ci95``, ``structure``, ``p2d``, provenance).

    Raises
    ------
    InputError
        A missing or malformed file, an implausible model, or a bad ``structure``/``ci95``.
    """
    data = _read_model_json(path)
    try:
        rig_from_dict(data.get("rig"))
    except ValueError as exc:
        raise InputError(f"{path}: {exc}") from None
    kind = plant_kind_named(data.get("kind", "fopdt"), str(path))  # servotune.kernel.kinds
    if kind.name != "fopdt":
        data = {**data, **_small_signal(path, data, kind)}
    try:
        model = FopdtModel.from_dict(data)
        for text in check_plausible(model, sample_time_s, allow_negative_gain):
            if warn is not None:
                warn(f"{path}: {text}")
    except ValueError as exc:
        raise InputError(f"{path}: {exc}") from None
    structure = data.get("structure", "p1d")  # files from before P2D have no structure: FOPDT
    if structure not in STRUCTURES:
        raise InputError(f"{path}: 'structure' must be one of {', '.join(STRUCTURES)}, got {structure!r}")
    if structure == "p2d":
        try:
            P2dModel.from_dict(data.get("p2d") or {})
        except ValueError as exc:
            raise InputError(f"{path}: 'p2d': {exc}") from None
    ci = data.get("ci95")
    if ci is not None:
        if not isinstance(ci, dict) or any(k in ci and not _is_interval(ci[k]) for k in ("K", "T", "L")):
            raise InputError(f"{path}: 'ci95' must map K, T, L to [low, high] pairs")
    return model, data


def _read_model_json(path: str | os.PathLike) -> dict:
    """The object of a ``/2`` file, or of an older one (which has no ``rig``: a CE110's)."""
    try:
        return read_json(path, MODEL_SCHEMA)
    except InputError as exc:
        old = next((schema for schema in OLD_MODEL_SCHEMAS if f"schema is {schema!r}" in str(exc)), None)
        if old is None:
            raise
    data = read_json(path, old)
    if "rig" in data:
        raise InputError(f"{path}: a {old} file has no 'rig'; write it as {MODEL_SCHEMA}")
    return data


def model_rig(data: dict) -> Rig:
    """The rig of a loaded model-file object (``load_model_file``'s ``data``): CE110 if it has none.

    Parameters
    ----------
    data : dict
        The validated object.

    Returns
    -------
    Rig
    """
    return rig_from_dict(data.get("rig")) if data.get("rig") is not None else CE110


def _is_interval(value) -> bool:
    return (isinstance(value, (list, tuple)) and len(value) == 2
            and all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in value)
            and value[0] <= value[1])


def _small_signal(path, data: dict, kind) -> dict:
    """The K, T, L of a plant file: its small-signal FOPDT, which stored values must agree with."""
    try:
        plant = kind.from_dict(data)
    except (ValueError, TypeError) as exc:
        raise InputError(f"{path}: {kind.name} plant: {exc}") from None
    small = kind.small_signal(plant).to_dict()
    for key, value in small.items():
        stored = data.get(key)
        if stored is not None and not (isinstance(stored, (int, float)) and abs(stored - value) <= 1e-6 * abs(value)):
            raise InputError(f"{path}: '{key}' = {stored!r} is not the motor's small-signal value {value:.6g}; "
                             "remove it or rewrite the file (servotune motor)")
    return small


def load_plant(path: str | os.PathLike, sample_time_s: float = 0.01, allow_negative_gain: bool = False,
               warn: Callable[[str], object] | None = None) -> tuple[FopdtModel | P2dModel | Ce110Motor, FopdtModel]:
    """The plant a model file describes, to simulate, and its FOPDT (checked as ``load_model_file`` does).

    Parameters
    ----------
    path : path-like
        The model file.
    sample_time_s : float
        Sample time of the controller the model is for [s].
    allow_negative_gain : bool
        Accept K < 0.
    warn : callable, optional
        Called with each plausibility warning.

    Returns
    -------
    plant : FopdtModel, P2dModel or Ce110Motor
        The motor of a ``ce110-motor`` file, the P2D of a p2d file, else the FOPDT
        (``servotune.kernel.simulate.as_plant`` samples it).
    model : FopdtModel
        The FOPDT (a motor's small-signal one) for the model-based parts.
    """
    model, data = load_model_file(path, sample_time_s, allow_negative_gain, warn)
    kind = plant_kind_named(data.get("kind", "fopdt"), str(path))
    if kind.name != "fopdt":
        return kind.from_dict(data), model
    if data.get("structure") == "p2d":
        return P2dModel.from_dict(data["p2d"]), model
    return model, model


def plant_kind(plant: FopdtModel | P2dModel | Ce110Motor) -> str:
    """The name of what :func:`load_plant` returned: ``fopdt``, ``p2d`` or ``ce110-motor``.

    Parameters
    ----------
    plant : FopdtModel, P2dModel or Ce110Motor

    Returns
    -------
    str
    """
    return "p2d" if isinstance(plant, P2dModel) else plant_kind_of(plant).name


def write_motor_file(path: str | os.PathLike, motor: Ce110Motor, extra: dict | None = None) -> None:
    """Write ``motor`` as a ``ce110-motor`` model file (its small-signal K, T, L included), atomically.

    Parameters
    ----------
    path : path-like
        The file to write.
    motor : Ce110Motor
        The physical plant.
    extra : dict, optional
        Provenance keys to add (``note``, ``seed`` …).
    """
    kind = plant_kind_of(motor)
    data = {"kind": kind.name, **kind.small_signal(motor).to_dict(), "motor": motor.to_dict(), **(extra or {})}
    write_json(path, data, MODEL_SCHEMA)


def load_p2d_model(path: str | os.PathLike):
    """The ``P2dModel`` of a p2d model file, None for an FOPDT (p1d) file."""
    _, data = load_model_file(path)
    return P2dModel.from_dict(data["p2d"]) if data.get("structure") == "p2d" else None


def load_model(path: str | os.PathLike, sample_time_s: float = 0.01, allow_negative_gain: bool = False,
               warn: Callable[[str], object] | None = None) -> FopdtModel:
    """Just the FOPDT model of a model file (checked as ``load_model_file`` does).

    Parameters
    ----------
    path : path-like
        The model file (schema ``servotune.model/1``).
    sample_time_s : float
        Sample time of the controller the model is for [s].
    allow_negative_gain : bool
        Accept K < 0 (a reverse-acting plant) without an error.
    warn : callable, optional
        Called with each plausibility warning.

    Returns
    -------
    FopdtModel
        The model.
    """
    return load_model_file(path, sample_time_s, allow_negative_gain, warn)[0]


def write_model_file(path: str | os.PathLike, report: dict) -> None:
    """Write an identification report (must hold ``K``, ``T``, ``L``) as a model file, atomically.

    A report without ``rig`` is a CE110's, and says so in the file.
    """
    FopdtModel.from_dict(report)  # refuse to write a file we could not read back
    rig_from_dict(report.get("rig"))
    write_json(path, {**report, "rig": report.get("rig") or CE110.to_dict()}, MODEL_SCHEMA)
