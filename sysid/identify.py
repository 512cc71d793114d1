"""Identification of an FOPDT model from one record: the result type and the one function.

``identify(t, u, y)`` runs the default output-error fit (``servotune.sysid.fit``) or one of the classical
single-step methods (``servotune.sysid.classical``), computes the fit % and residual statistics on the whole
record, the parameter uncertainty, and the "fitted but not trusted" warnings
(``servotune.sysid.diagnostics``). ``IdentificationResult.to_dict()`` is the JSON object of the
``servotune identify`` contract, and ``write``/``read`` go through the model file.

Uncertainty: for ``lsq`` the Gauss approximation σ²(JᵀJ)⁻¹ of the output-error fit (what MATLAB's
``procest`` reports); the classical methods have no covariance of their own, so their spread is
estimated by re-running the method on the fitted model's output plus resampled residuals
(a residual bootstrap, fixed seed, ``BOOTSTRAP_REPLICAS`` replicas).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field, replace

import numpy as np

from servotune.kernel.errors import InputError
from servotune.kernel.model import FopdtModel
from servotune.kernel.model_file import load_model_file, write_model_file
from servotune.kernel.rig import ACTUATOR_LIMIT, CE110, Rig, rig_for_record, with_step_from_model
from servotune.sysid import diagnostics
from servotune.sysid.classical import METHODS as CLASSICAL
from servotune.sysid.fit import fit_fopdt
from servotune.sysid.p2d import fit_p2d, second_lag_report, second_lag_warning
from servotune.sysid.response import fopdt_response
from servotune.sysid.ripple import residual_ripple
from servotune.sysid.static_curve import dead_band_start

METHODS = ("lsq", "smith", "sk", "tangent", "area")
# The P2D check runs when the FOPDT residuals are this correlated (white noise: lag-1 ≈ 0 and the
# low-frequency ratio ≈ 1); below, a second lag too small to leave slow residuals is not tested.
SECOND_LAG_LAG1 = 0.3
SECOND_LAG_LOW_FREQUENCY = 2.5
BOOTSTRAP_REPLICAS = 60
_Z95 = 1.959963984540054
_KEYS = ("K", "T", "L", "offset")


@dataclass(frozen=True)
class IdentificationResult:
    """An identified FOPDT model with its uncertainty and how well it explains the data.

    Attributes
    ----------
    model : FopdtModel
        K [V/V], T [s], L [s].
    offset_v : float
        Output offset [V]: ŷ = offset + K·h(t − L).
    std : dict
        Standard deviations of ``K``, ``T`` [s], ``L`` [s], ``offset`` [V] (None if unknown).
    ci95 : dict
        95 % intervals ``[low, high]`` for the same keys (absent if unknown).
    fit_percent : float
        100·(1 − ‖y − ŷ‖/‖y − ȳ‖), MATLAB ``compare``.
    method : str
        One of ``METHODS``.
    n_samples : int
        Samples used.
    warnings : tuple of str
        Why the model might not be trusted (empty when nothing was found).
    residuals : dict
        ``mean_v``, ``std_v``, ``rms_v``, ``max_abs_v``, ``autocorrelation_lag1``.
    uncertainty : str
        How ``std``/``ci95`` were obtained.
    extra : dict
        Anything else for the report (search bounds, sample time, source file …).
    fitted_v : numpy.ndarray or None
        The model output at every sample (for plots; not written to files).
    """

    model: FopdtModel
    offset_v: float
    std: dict
    ci95: dict
    fit_percent: float
    method: str
    n_samples: int
    warnings: tuple = ()
    residuals: dict = field(default_factory=dict)
    uncertainty: str = "gauss"
    extra: dict = field(default_factory=dict)
    fitted_v: np.ndarray | None = field(default=None, compare=False, repr=False)

    def to_dict(self) -> dict:
        """The JSON object of ``servotune identify --json`` (and of the model file, less schema)."""
        out = {
            **self.model.to_dict(),
            "offset": self.offset_v,
            "fit_percent": self.fit_percent,
            "std": dict(self.std),
            "ci95": {k: list(v) for k, v in self.ci95.items()},
            "method": self.method,
            "n_samples": self.n_samples,
            "warnings": list(self.warnings),
            "units": {"K": "V/V", "T": "s", "L": "s", "offset": "V"},
            "uncertainty": self.uncertainty,
            "residuals": dict(self.residuals),
        }
        out.update({k: v for k, v in self.extra.items() if k not in out})
        return out

    @classmethod
    def from_dict(cls, data: dict) -> IdentificationResult:
        """Rebuild from ``to_dict()`` output (or a model file's object)."""
        try:
            model = FopdtModel.from_dict(data)
        except ValueError as exc:
            raise InputError(str(exc)) from None
        known = {"K", "T", "L", "offset", "fit_percent", "std", "ci95", "method", "n_samples", "warnings",
                 "units", "uncertainty", "residuals", "schema"}
        return cls(
            model=model,
            offset_v=float(data.get("offset", 0.0) or 0.0),
            std=dict(data.get("std") or {}),
            ci95={k: tuple(v) for k, v in (data.get("ci95") or {}).items()},
            fit_percent=float(data["fit_percent"]) if data.get("fit_percent") is not None else float("nan"),
            method=str(data.get("method", "unknown")),
            n_samples=int(data.get("n_samples", 0) or 0),
            warnings=tuple(data.get("warnings") or ()),
            residuals=dict(data.get("residuals") or {}),
            uncertainty=str(data.get("uncertainty", "unknown")),
            extra={k: v for k, v in data.items() if k not in known},
        )

    def write(self, path: str | os.PathLike) -> None:
        """Write as a ``servotune.model/1`` file, atomically."""
        write_model_file(path, self.to_dict())

    @classmethod
    def read(cls, path: str | os.PathLike) -> IdentificationResult:
        """Read a model file written by ``write``."""
        return cls.from_dict(load_model_file(path)[1])


def fit_percent(y_v: np.ndarray, fitted_v: np.ndarray) -> float:
    """MATLAB ``compare``: 100·(1 − ‖y − ŷ‖/‖y − ȳ‖)."""
    centred = y_v - np.mean(y_v)
    scale = float(np.max(np.abs(centred)))  # scaled norms: no underflow for 1e-300 V data
    if scale == 0.0 or not np.isfinite(scale):
        return float("nan")
    spread = float(np.linalg.norm(centred / scale))
    return 100.0 * (1.0 - float(np.linalg.norm((y_v - fitted_v) / scale)) / spread)


def residual_stats(residual_v: np.ndarray) -> dict:
    """Mean, std, RMS, max |e| [V], lag-1 autocorrelation, and the low-frequency variance ratio.

    ``low_frequency_variance_ratio`` is m·var(means of m = 10 consecutive residuals)/var(e): about 1
    for white residuals, ≫ 1 when slow errors dominate (the factor by which white-noise standard
    deviations understate the spread of averages), NaN for fewer than 50 samples.
    """
    e = np.asarray(residual_v, float)
    centred = e - e.mean()
    denom = float(centred @ centred)
    lag1 = float(centred[1:] @ centred[:-1]) / denom if denom > 0 else 0.0
    m = 10
    ratio = float("nan")
    if e.size >= 5 * m and denom > 0:
        blocks = centred[: e.size // m * m].reshape(-1, m).mean(axis=1)
        ratio = float(m * np.var(blocks) / np.var(centred))
    return {"mean_v": float(e.mean()), "std_v": float(e.std(ddof=1)) if e.size > 1 else 0.0,
            "rms_v": float(np.sqrt(np.mean(e * e))), "max_abs_v": float(np.max(np.abs(e))),
            "autocorrelation_lag1": lag1, "low_frequency_variance_ratio": ratio}


def _interval(value: float, std: float | None, lower: float | None = None) -> tuple | None:
    if std is None or not math.isfinite(std):
        return None
    lo, hi = value - _Z95 * std, value + _Z95 * std
    if lower is not None:
        lo = max(lo, lower)  # T > 0 and L >= 0 are physical bounds
    return (float(lo), float(hi))


def _classical(method: str, t, u, y, seed: int):

    estimate = CLASSICAL[method](t, u, y)
    p = np.array([estimate.gain, estimate.time_constant_s, estimate.dead_time_s, estimate.offset_v])
    fitted = fopdt_response(t, u, p[0], p[1], p[2], offset_v=p[3])
    residual = y - fitted
    rng = np.random.default_rng(seed)
    replicas = []
    for _ in range(BOOTSTRAP_REPLICAS):
        y_star = fitted + rng.choice(residual, size=residual.size, replace=True)
        try:
            e = CLASSICAL[method](t, u, y_star)
        except InputError:
            continue  # a resample the method cannot read counts as lost, not as an error
        replicas.append([e.gain, e.time_constant_s, e.dead_time_s, e.offset_v])
    if len(replicas) >= BOOTSTRAP_REPLICAS // 2:
        reps = np.array(replicas)
        std: dict[str, float | None] = {k: float(v) for k, v in zip(_KEYS, reps.std(axis=0, ddof=1))}
        q = np.percentile(reps, [2.5, 97.5], axis=0)
        ci = {k: (float(q[0, i]), float(q[1, i])) for i, k in enumerate(_KEYS)}
        outside = [k for i, k in enumerate(_KEYS[:3]) if not q[0, i] <= p[i] <= q[1, i]]
        if outside:
            estimate = replace(estimate, notes=estimate.notes + (
                f"{method}: the estimate of {', '.join(outside)} lies outside its own bootstrap 95 % "
                "interval: the method is biased by the noise on this record; prefer --method lsq",))
    else:
        std = dict.fromkeys(_KEYS)
        ci = {}
    return p, fitted, std, ci, list(estimate.notes), f"residual bootstrap ({len(replicas)} replicas)", {}


def _lsq(t, u, y, dead_time_max_s, initial_state):

    bounds = None if dead_time_max_s is None else (0.0, float(dead_time_max_s))
    fit = fit_fopdt(t, u, y, dead_time_bounds_s=bounds, initial_state=initial_state)
    p = np.array([fit.gain, fit.time_constant_s, fit.dead_time_s, fit.offset_v])
    std = {k: (v if math.isfinite(v) else None) for k, v in fit.std.items()}
    ci = {}
    for k, value, lower in zip(_KEYS, p, (None, 0.0, 0.0, None)):
        interval = _interval(float(value), std[k], lower)
        if interval is not None:
            ci[k] = interval
    notes = [w for w in (diagnostics.at_bound(fit.dead_time_s, fit.dead_time_bounds_s, "L"),
                         diagnostics.at_bound(fit.time_constant_s, fit.time_constant_bounds_s, "T"))
             if w]
    extra: dict[str, object] = {
        "search_bounds": {"T": list(fit.time_constant_bounds_s), "L": list(fit.dead_time_bounds_s)},
        "initial_state": fit.initial_state}
    if fit.initial_state == "free":
        extra["initial_deviation_v"] = fit.initial_deviation_v
    return p, fit.fitted_v, std, ci, notes, "gauss (output-error Jacobian)", extra


def _second_lag(t, u, y, model, residuals, extra, dead_time_max_s) -> str | None:

    with np.errstate(all="ignore"):
        fit = fit_p2d(t, u, y, model, dead_time_max_s, refine_all=False)
    report = second_lag_report(int(t.size), residuals["rms_v"] ** 2 * t.size, float(np.median(np.diff(t))), fit)
    extra["second_lag"] = report
    return second_lag_warning(report, fit)


def identify(t_s, u_v, y_v, method: str = "lsq", converter_range_v: float = 10.0,
             dead_time_max_s: float | None = None, seed: int = 0,
             initial_state: str = "auto", check_second_lag: bool = True) -> IdentificationResult:
    """Identify K, T, L (and the output offset) of an FOPDT model from one record.

    Parameters
    ----------
    t_s : array_like
        Increasing sample times [s].
    u_v : array_like
        Input [V], held from each sample to the next; the plant is taken as settled on u[0].
    y_v : array_like
        Output [V] (tacho volts).
    method : {"lsq", "smith", "sk", "tangent", "area"}
        ``lsq`` (default) is the output-error fit on the whole record; the others read the largest
        single step.
    converter_range_v : float
        The analog input range [±V] for the clipping check (the PCIe-6321: 10 V).
    dead_time_max_s : float, optional
        Upper search bound for L [s] (default 30 % of the record).
    seed : int
        Seed of the bootstrap of the classical methods.
    initial_state : {"auto", "settled", "free"}
        ``lsq`` only: whether the plant was settled on u[0] before the record (``settled``), on
        an unknown input (``free``, e.g. a closed-loop log from rest), or decide from the evidence
        (``auto``: free only when it explains the data overwhelmingly better).
    check_second_lag : bool
        ``lsq`` from a settled start: when the residuals are correlated, fit a P2D model too
        (``servotune.sysid.p2d``) and warn if its second lag is significant.

    Returns
    -------
    IdentificationResult

    Raises
    ------
    InputError
        Unknown method, unusable data, or a fit that gives no valid model.
    """
    t, u, y = _checked_record(t_s, u_v, y_v, method, dead_time_max_s, initial_state)
    t, u, y, period, periodic_note = _one_period(t, u, y)
    # Floating-point exceptions on extreme data end as non-finite numbers, which are refused
    # below with a clear message, rather than as warnings printed over the CLI's output.
    with np.errstate(all="ignore"):
        if method == "lsq":
            p, fitted, std, ci, notes, how, extra = _lsq(t, u, y, dead_time_max_s, initial_state)
        else:
            p, fitted, std, ci, notes, how, extra = _classical(method, t, u, y, seed)
        fp = fit_percent(y, fitted)
        residuals = residual_stats(y - fitted)
    if not np.all(np.isfinite(p)) or p[0] == 0.0 or p[1] <= 0.0 or p[2] < 0.0 or not np.all(np.isfinite(fitted)):
        raise InputError(f"{method}: the data give no valid FOPDT model (K = {p[0]:.4g}, T = {p[1]:.4g} s, "
                         f"L = {p[2]:.4g} s); the output does not respond to the input like a lag")
    model = FopdtModel(float(p[0]), float(p[1]), float(p[2]))
    warnings = list(notes) + ([periodic_note] if periodic_note else [])
    if period is not None:
        extra = {**extra, "periodic": {"period_samples": int(period), "period_s": float(t[-1] - t[0] + (t[1] - t[0])),
                                       "fitted_samples": int(t.size)}}
    warnings += _record_warnings(t, u, y, model, fp, std, residuals, converter_range_v)
    extra = {**extra, "sample_time_s": float(np.median(np.diff(t)))}
    ripple = residual_ripple(t, u, y - fitted)  # the white-noise σ with a periodic ripple taken out
    if ripple is not None:
        extra["noise"] = ripple
    # A second lag leaves slow, correlated residuals; white ones need no P2D fit to rule it out.
    if (check_second_lag and method == "lsq" and extra.get("initial_state") == "settled"
            and (residuals["autocorrelation_lag1"] > SECOND_LAG_LAG1
                 or residuals["low_frequency_variance_ratio"] > SECOND_LAG_LOW_FREQUENCY)):
        w = _second_lag(t, u, y, model, residuals, extra, dead_time_max_s)
        if w:
            warnings.append(w)
    return IdentificationResult(
        model=model, offset_v=float(p[3]), std=std, ci95=ci, fit_percent=fp, method=method,
        n_samples=int(t.size), warnings=tuple(warnings), residuals=residuals,
        uncertainty=how, extra=extra, fitted_v=fitted,
    )


def _checked_record(t_s, u_v, y_v, method: str, dead_time_max_s: float | None,
                    initial_state: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The record as float arrays, and the options, refused (``InputError``) when unusable."""
    if method not in METHODS:
        raise InputError(f"unknown method {method!r}; choose one of {', '.join(METHODS)}")
    t = np.asarray(t_s, float)
    u = np.asarray(u_v, float)
    y = np.asarray(y_v, float)
    if not (t.ndim == 1 and t.shape == u.shape == y.shape):
        raise InputError("t, u and y must be 1-D and of the same length")
    if t.size < 20:
        raise InputError(f"{t.size} samples; need at least 20")
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(u)) and np.all(np.isfinite(y))):
        raise InputError("the data contain NaN or infinite values")
    if np.any(np.diff(t) <= 0):
        raise InputError("time must increase strictly")
    if np.all(u == u[0]):
        raise InputError("the input never changes")
    if np.all(y == y[0]):
        raise InputError("the output is constant")
    if dead_time_max_s is not None and not (math.isfinite(dead_time_max_s) and dead_time_max_s > 0):
        raise InputError(f"the delay bound must be a positive number of seconds, got {dead_time_max_s!r}")
    if initial_state not in ("auto", "settled", "free"):
        raise InputError(f"unknown initial state {initial_state!r}; choose auto, settled or free")
    return t, u, y


def _one_period(t: np.ndarray, u: np.ndarray, y: np.ndarray):
    """(t, u, y, period, note): the first period of a record whose input repeats (period None otherwise)."""
    period = input_period(u)
    periodic_note = None
    if period is not None:
        # A record tiled from one test: a delay can lock onto a whole number of periods (the same
        # input, later), so one period from the settled start is fitted.
        n_periods = u.size // period
        periodic_note = (f"the input repeats every {period} samples ({t[period] - t[0]:.4g} s, {n_periods} periods): "
                         "a delay equal to a number of periods fits such a record as well as the true one; "
                         "fitted on the first period only")
        t, u, y = t[:period], u[:period], y[:period]
    biggest = max(float(np.max(np.abs(t))), float(np.max(np.abs(u))), float(np.max(np.abs(y))))
    if biggest > 1e150:
        raise InputError(f"values up to {biggest:.3g} are beyond any time, voltage or speed; check the columns")
    return t, u, y, period, periodic_note


def _record_warnings(t, u, y, model: FopdtModel, fp: float, std: dict, residuals: dict,
                     converter_range_v: float) -> list[str]:
    """The diagnostics of the record and the fit (``servotune.sysid.diagnostics``), those that apply."""
    found = (diagnostics.clipped_output(y, converter_range_v),
             diagnostics.flat_plateau(t, y),
             diagnostics.negative_gain(model),
             diagnostics.unsettled_record(t, u, model),
             diagnostics.poor_fit(fp),
             dead_band_start(t, u, y),
             diagnostics.unidentifiable(std),
             diagnostics.correlated_residuals(residuals["low_frequency_variance_ratio"],
                                              residuals["rms_v"], float(np.std(y))))
    return [w for w in found if w]


# A swapped-columns check only when one assignment fits this much better (percentage points).
SWAPPED_FIT_MARGIN = 10.0


def record_rig(record, u_range: tuple[float, float] | None = None, y_unit: str | None = None) -> tuple[Rig, list]:
    """The rig a step record comes from, and notes: CE110 unless its units or range say otherwise.

    Parameters
    ----------
    record : StepRecord
        As read (``servotune.sysid.records.read_step_record``); its ``y_unit``/``u_unit`` say
        what the file stated.
    u_range : (float, float), optional
        ``--u-range``; default: the CE110's ±10 V when the input stays inside it, 0–100 % for a
        percentage, else the record's own span (with a note).
    y_unit : str, optional
        ``--y-units``: the output's unit when the file does not state it.

    Returns
    -------
    (Rig, list of str)

    Raises
    ------
    InputError
        ``--y-units`` contradicting the unit the file states.
    """
    notes = []
    stated = record.y_unit
    if y_unit is not None and stated != "V" and y_unit != stated:
        raise InputError(f"{record.source}: --y-units {y_unit} but the file states the output in {stated}")
    unit = stated if stated != "V" else (y_unit or "V")
    u = record.u_v
    if u_range is None:
        if record.u_unit == "%":
            u_range = (0.0, 100.0)
        elif float(np.min(u)) >= CE110.u_min and float(np.max(u)) <= CE110.u_max:
            u_range = (CE110.u_min, CE110.u_max)
        else:
            peak = float(np.max(np.abs(u)))
            if peak > ACTUATOR_LIMIT:
                raise InputError(f"{record.source}: the input reaches {peak:.4g} {record.u_unit}, beyond any "
                                 f"actuator (±{ACTUATOR_LIMIT:g}); check its unit (mV for V?)")
            lo, hi = math.floor(min(0.0, float(np.min(u)))), math.ceil(float(np.max(u)))
            u_range = (float(lo), float(hi) if hi > lo else float(lo + 1))
            notes.append(f"input reaches {np.min(u):.4g} … {np.max(u):.4g} {record.u_unit}, beyond the CE110's ±10 V: "
                         f"actuator range taken as [{u_range[0]:g}, {u_range[1]:g}] {record.u_unit}; give the real "
                         "one with --u-range MIN MAX")
    else:
        outside = int(np.count_nonzero((u < u_range[0] - 1e-9) | (u > u_range[1] + 1e-9)))
        if outside:
            notes.append(f"the input is outside --u-range [{u_range[0]:g}, {u_range[1]:g}] at {outside} samples")
    if unit == "V" and record.u_unit == "V" and tuple(u_range) == (CE110.u_min, CE110.u_max):
        return CE110, notes
    if unit == "V":
        return CE110.with_overrides(u_range=(float(u_range[0]), float(u_range[1]))), notes
    return rig_for_record(unit, u_range[0], u_range[1], record.u_unit), notes


def report_units(rig: Rig) -> dict:
    """The ``units`` object of an identification report on ``rig``: K in output per input unit."""
    return {"K": rig.k_unit, "T": "s", "L": "s", "offset": rig.y_unit, "u": rig.u_unit, "y": rig.y_unit}


def finish_rig(rig: Rig, gain: float) -> Rig:
    """The rig with its design scenario step set from the identified K (CE110: unchanged)."""
    return with_step_from_model(rig, gain) if rig.y_unit != "V" else rig


def swapped_columns_warning(t_s, u, y, fit: float, method: str = "lsq") -> str | None:
    """A note when input and output taken by position fit far better the other way round.

    Parameters
    ----------
    t_s, u, y : numpy.ndarray
        The record as assigned.
    fit : float
        The fit % of that assignment.
    method : str
        The identification method.

    Returns
    -------
    str or None
    """
    try:
        swapped = identify(t_s, y, u, method=method, converter_range_v=0.0, check_second_lag=False)
    except InputError:
        return None
    if math.isfinite(swapped.fit_percent) and swapped.fit_percent > fit + SWAPPED_FIT_MARGIN:
        return (f"the input and output were taken by position, and the other way round fits far better "
                f"({swapped.fit_percent:.1f} % against {fit:.1f} %): the columns are probably swapped; "
                "choose them with --input/--output")
    return None


MIN_PERIODS = 2


def input_period(u_v) -> int | None:
    """The repeat period of a tiled input, in samples (None when it does not repeat).

    The input must repeat exactly, at least ``MIN_PERIODS`` whole times, with at least two
    changes per period (a step up and back): a single step, a staircase or a noisy input does not.

    Parameters
    ----------
    u_v : array_like
        The input samples.

    Returns
    -------
    int or None
    """
    u = np.asarray(u_v, dtype=float)
    changes = np.flatnonzero(np.diff(u) != 0.0) + 1
    if changes.size < 2 * MIN_PERIODS or changes.size > u.size // 4:
        return None
    gaps = np.diff(changes)
    for m in range(2, min(64, gaps.size // (MIN_PERIODS - 1)) + 1):
        period = int(changes[m] - changes[0])
        if period <= 0 or u.size < MIN_PERIODS * period:
            break
        if np.array_equal(u[period:], u[:-period]):
            return period
    return None
