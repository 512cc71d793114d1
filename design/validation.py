"""A measured closed-loop run held against the model: what the model predicts, and where it differs.

Two predictions from one log (time, set-point r, command u, speed y):

* **closed loop** — the controller re-simulated on the model with the measured set-point
  (``servotune.kernel.simulate.simulate_closed_loop``: the same controller step and the same exact sampled
  plant as ``servotune run --backend sim``), from the measured initial speed;
* **open-loop replay** — the measured command fed to the model alone (``servotune.kernel.plant.simulate``),
  a check of the model that does not depend on the controller.

Per set-point step (``servotune.design.metrics`` definitions): overshoot, rise and settling time, IAE and
peak command, measured next to predicted; over the whole run the fit % (MATLAB ``compare``) of
the speed and of the command. Disagreements beyond ``THRESHOLDS`` give warnings with the likely
causes, which the open-loop replay helps tell apart: a gain ratio (least-squares scale of the
replayed response onto the measured one), a delay shift (the whole-sample shift of the replay
that fits best), and commands at the actuator limits.

On a real run (issue 22) the prediction starts from the measured state: when the log starts
settled at its first set-point, that set-point is the initial condition (not a step from 0), the
replay is in deviation variables from the measured command, and the command that holds the first
speed is held against the model's own, offset included (``offset_v``). A P2D model is simulated
as a P2D (``p2d``), not as its half-rule FOPDT. The controller is the one the file holds, with
its anti-windup scheme.

Each cause is checked against the others before it is named (``diagnose_replay``): the measured
command is replayed on the model with one change at a time — K, L, T, a second lag, a dead band
— each fitted to the log, and a change is named only when it alone explains most of the misfit,
clearly better than the next; a gain change only when re-identifying K from the log agrees. An
offset is read from the holding command of a settled start, after what the named change explains.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from servotune.design.metrics import segment_metrics
from servotune.kernel.contract import RangedController
from servotune.kernel.errors import InputError
from servotune.kernel.model import RPM_PER_VOLT, FopdtModel, P2dModel
from servotune.kernel.saturation import clip
from servotune.kernel.scenarios import Scenario
from servotune.kernel.simulate import simulate_closed_loop

# Measured and predicted disagree "beyond the model's accuracy" when any of these is exceeded.
THRESHOLDS = {
    "overshoot_points": 5.0,      # |overshoot measured − predicted| [percentage points]
    "time_relative": 0.25,        # |rise/settling measured − predicted| / predicted
    "iae_relative": 0.25,         # |IAE measured − predicted| / predicted
    "fit_percent": 90.0,          # fit % of the speed (closed loop and open-loop replay) below this
    "command_fit_percent": 75.0,  # fit % of the command below this (it carries the noise, hence lower)
    "gain_ratio": 0.05,           # |gain ratio − 1|
    "delay_shift_samples": 2,     # |best shift of the replay| in samples
}
_COMPARED = ("overshoot_percent", "rise_time_s", "settling_time_s", "iae", "peak_abs_u_v")
_MAX_SHIFT_SAMPLES = 20
MAX_STEPS = 20  # more set-point changes than this: a trajectory, reported by fit % only


@dataclass(frozen=True)
class _MeasuredReference:
    """The measured set-point in the shape ``simulate_closed_loop`` reads a scenario in."""

    t_s: np.ndarray
    r_v: np.ndarray

    def time_s(self, sample_time_s: float) -> np.ndarray:
        return self.t_s

    def reference_v(self, sample_time_s: float) -> np.ndarray:
        return self.r_v

    def load_v(self, sample_time_s: float) -> np.ndarray:
        return np.zeros_like(self.r_v)


@dataclass(frozen=True)
class ValidationResult:
    """Measured run versus model prediction.

    Attributes
    ----------
    t_s, r_v, u_v, y_v : numpy.ndarray
        The measured run (tacho volts for r and y, volts for u).
    u_predicted_v, y_predicted_v : numpy.ndarray
        The closed-loop re-simulation on the model.
    y_replay_v : numpy.ndarray
        The model's response to the measured command (open-loop replay).
    fit_percent : dict
        ``speed`` and ``command`` (closed loop), ``speed_open_loop`` (replay).
    steps : list of dict
        Per set-point step: ``name``, ``start_s``, ``measured``, ``predicted`` and ``difference``
        (measured − predicted) of each compared metric.
    gain_ratio : float
        Least-squares factor g with y − y0 ≈ g·(y_replay − y0): the plant's gain over the model's.
    delay_shift_s : float
        Shift of the replay (whole samples, ± 20) that fits the measured speed best; > 0: the
        plant responds later than the model.
    saturated_fraction : float
        Share of samples where the measured command sits at the controller's limits.
    warnings : tuple of str
        Disagreements beyond ``THRESHOLDS`` and their likely causes.
    thresholds : dict
        ``THRESHOLDS`` as applied.
    causes : tuple of str
        The causes named (``gain``, ``delay``, ``time_constant``, ``second_lag``, ``dead_band``,
        ``offset``, ``ripple``, ``structure``, ``saturation``, ``clamp``, ``controller``), empty
        when the run agrees.
    diagnosis : dict
        Per candidate change: the fitted value and the share of the replay's misfit it explains.
    initial : dict
        How the prediction started: ``settled`` (at the first set-point), the holding commands.
    """

    t_s: np.ndarray
    r_v: np.ndarray
    u_v: np.ndarray
    y_v: np.ndarray
    u_predicted_v: np.ndarray
    y_predicted_v: np.ndarray
    y_replay_v: np.ndarray
    fit_percent: dict
    steps: list
    gain_ratio: float
    delay_shift_s: float
    saturated_fraction: float
    warnings: tuple = ()
    thresholds: dict = field(default_factory=lambda: dict(THRESHOLDS))
    causes: tuple = ()
    diagnosis: dict = field(default_factory=dict)
    initial: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        """The JSON object of ``servotune validate --json`` (without the signals)."""
        err = self.y_v - self.y_predicted_v
        return {"n_samples": int(self.t_s.size), "fit_percent": dict(self.fit_percent), "steps": list(self.steps),
                "max_abs_speed_error_rpm": float(np.max(np.abs(err)) * RPM_PER_VOLT),
                "max_abs_command_error_v": float(np.max(np.abs(self.u_v - self.u_predicted_v))),
                "gain_ratio": self.gain_ratio, "delay_shift_s": self.delay_shift_s,
                "saturated_fraction": self.saturated_fraction, "thresholds": dict(self.thresholds),
                "causes": list(self.causes), "diagnosis": dict(self.diagnosis), "initial": dict(self.initial),
                "warnings": list(self.warnings)}


def validate_run(controller: RangedController, model: FopdtModel, t_s, r_v, u_v, y_v,
                 u_limit_v: float | None = None, offset_v: float = 0.0,
                 p2d: P2dModel | None = None, y_per_v: float = 1.0, y_unit: str = "V",
                 u_unit: str = "V") -> ValidationResult:
    """Compare a measured closed-loop run with the model's prediction.

    Parameters
    ----------
    controller : object on the step contract of ``servotune.kernel.contract``
        The controller that ran (its Ts, actuator range and anti-windup are used).
    model : FopdtModel
        The model to check (the FOPDT keys of the file).
    t_s : array_like
        Sample instants [s], uniform at the controller's Ts.
    r_v, u_v, y_v : array_like
        Set-point [tacho V], command [V] and speed [tacho V] at those instants.
    u_limit_v : float, optional
        The run's output clamp ±V (``servotune run --u-limit``), narrowing the controller's
        actuator range in the prediction as it did on the run.
    offset_v : float
        The model's output offset (``offset`` of the model file): y = offset + K·u in steady state.
    p2d : P2dModel, optional
        The model's P2D, simulated as it is (the FOPDT keys are then only its summary).
    y_per_v, y_unit, u_unit : float, str, str
        For the messages only: output units per volt of the signals given (a rig's design frame,
        ``servotune.design.on_rig``), and the names of the output's and the command's units.

    Returns
    -------
    ValidationResult

    Raises
    ------
    ValueError
        Arrays of different lengths, fewer than 10 samples, non-finite values, or a time base
        that is not uniform at the controller's sample time.
    """
    t, r, u, y = _checked_log(t_s, r_v, u_v, y_v, offset_v, float(controller.sample_time_s))
    ts = float(controller.sample_time_s)
    lo, hi = _actuator_range(controller, u_limit_v)
    plant = _PlantSpec.of(model, p2d)
    sigma = noise_sigma(y)
    start = initial_condition(r, u, y, sigma)
    y0 = float(start["y_before_v"])
    # The command that holds y0 in the model (its offset included), which the prediction starts from.
    u_model_hold = (y0 - offset_v) / model.gain
    if p2d is None and offset_v == 0.0:
        # Settled at the first measured speed before the log starts (0: from rest, as `servotune run`).
        sim = simulate_closed_loop(controller, model, _MeasuredReference(t, r), u_min_v=lo, u_max_v=hi,
                                   initial_output_v=y0)
        y_pred, u_pred = sim.y_v, sim.u_v
    else:
        y_pred, u_pred = _closed_loop(controller, plant.sampled(ts), r, y0, u_model_hold, lo, hi)
    u_hold = start["u_before_v"] if start["u_before_v"] is not None else u_model_hold
    replay = replay_response(plant, ts, u, u_hold, y0)

    from servotune.sysid.identify import fit_percent

    fits = {"speed": fit_percent(y, y_pred), "command": fit_percent(u, u_pred),
            "speed_open_loop": fit_percent(y, replay)}
    steps = _step_table(t, r, u, y, u_pred, y_pred, model, lo, hi, start["settled"])
    dy, dr = y - y0, replay - y0
    gain_ratio = float(dy @ dr / (dr @ dr)) if dr @ dr > 0 else float("nan")
    shift = _best_shift(y, replay)
    saturated, sat_predicted = _saturated_fraction(u, lo, hi), _saturated_fraction(u_pred, lo, hi)
    clamp = _flat_extreme(u, u_pred)
    diag = diagnose_replay(t, u, y, plant, u_hold, sigma, y0)
    units = _Units(y_per_v, y_unit, u_unit)
    findings = _named_findings(diag, t, u, y, plant, start, offset_v, u_hold, diag["noise_sigma"], units)
    start = {**start, "u_model_hold_v": u_model_hold, "noise_sigma": sigma}
    warnings, causes = _warnings(fits, steps, gain_ratio, shift * ts, saturated, sat_predicted, ts, clamp, findings,
                                 units, replay_ok=not diag["significant"])
    return ValidationResult(t, r, u, y, u_pred, y_pred, replay, fits, steps, gain_ratio, shift * ts,
                            saturated, tuple(warnings), causes=tuple(causes), diagnosis=diag, initial=start)


def _checked_log(t_s, r_v, u_v, y_v, offset_v: float, ts: float):
    """(t, r, u, y) as float arrays, refused (``ValueError``) unless one uniform sample per control cycle."""
    t, r, u, y = (np.asarray(a, dtype=float) for a in (t_s, r_v, u_v, y_v))
    if not (t.ndim == 1 and t.shape == r.shape == u.shape == y.shape):
        raise ValueError("time, set-point, command and speed must be 1-D and of one length")
    if t.size < 10:
        raise ValueError(f"{t.size} samples; need at least 10")
    if not all(np.all(np.isfinite(a)) for a in (t, r, u, y)):
        raise ValueError("the log has non-finite values (a sensor fault?); cut the run before them")
    if not math.isfinite(offset_v):
        raise ValueError(f"the model's offset must be finite, got {offset_v!r}")
    dt = np.diff(t)
    if np.max(np.abs(dt - ts)) > 0.01 * ts:
        raise ValueError(f"the log's time step ({np.median(dt):.6g} s, from {dt.min():.6g} to {dt.max():.6g}) is "
                         f"not the controller's Ts = {ts:g} s; validate needs one sample per control cycle")
    return t, r, u, y


def _actuator_range(controller: RangedController, u_limit_v: float | None) -> tuple[float, float]:
    """The controller's actuator range, narrowed by the run's output clamp ±``u_limit_v``."""
    lo, hi = controller.u_min_v, controller.u_max_v
    if u_limit_v is not None:
        if not u_limit_v > 0:
            raise ValueError(f"the output clamp must be > 0 V, got {u_limit_v}")
        lo, hi = max(lo, -u_limit_v), min(hi, u_limit_v)
    return lo, hi


def _saturated_fraction(u: np.ndarray, lo: float, hi: float) -> float:
    """The share of samples at either actuator limit (within 0.1 % of the range)."""
    span = max(hi - lo, 1e-12)
    return float(np.mean((u <= lo + 1e-3 * span) | (u >= hi - 1e-3 * span)))


# --- plants as they are: FOPDT or P2D, sampled exactly ------------------------------------------

@dataclass(frozen=True)
class _PlantSpec:
    """K·e^(−Ls)/((1 + T1·s)(1 + T2·s)); T2 = 0 for an FOPDT."""

    gain: float
    lag1_s: float
    lag2_s: float
    dead_time_s: float

    @classmethod
    def of(cls, model: FopdtModel, p2d: P2dModel | None) -> _PlantSpec:
        if p2d is not None:
            return cls(p2d.gain, p2d.lag1_s, p2d.lag2_s, p2d.dead_time_s)
        return cls(model.gain, model.time_constant_s, 0.0, model.dead_time_s)

    def sampled(self, ts: float) -> _Sampled:
        return _sample(self, ts)

    def name(self) -> str:
        return "P2D" if self.lag2_s > 0 else "FOPDT"


@dataclass(frozen=True)
class _Sampled:
    phi: np.ndarray
    g_new: np.ndarray
    g_old: np.ndarray
    c: np.ndarray
    delay_samples: int
    gain: float


def _lag_maps(a: float, b: float, k: float, h: float) -> tuple[np.ndarray, np.ndarray]:
    """(e^(A·h), ∫₀ʰ e^(Aτ)dτ·B) in closed form for x1' = a(K·u − x1), x2' = b(x1 − x2); b = 0: first order."""
    ea = math.exp(-a * h)
    if b == 0.0:
        return np.array([[ea]]), np.array([k * (1.0 - ea)])
    if abs(b - a) < 1e-9 * max(a, b):
        b = b * (1.0 + 1e-6)  # equal lags: the closed form's limit, approached
    eb = math.exp(-b * h)
    phi = np.array([[ea, 0.0], [b * (ea - eb) / (b - a), eb]])
    gamma = np.array([k * (1.0 - ea), k * (1.0 - (b * ea - a * eb) / (b - a))])
    return phi, gamma


def _sample(plant: _PlantSpec, ts: float) -> _Sampled:
    """Exact sampling of the plant under a held input, for a real-valued delay L = (d + f)·Ts."""
    k, t1, t2 = plant.gain, plant.lag1_s, plant.lag2_s
    a, b = 1.0 / t1, (1.0 / t2 if t2 > 0 else 0.0)
    c = np.array([0.0, 1.0]) if t2 > 0 else np.array([1.0])
    d = int(math.floor(plant.dead_time_s / ts + 1e-9))
    f = plant.dead_time_s / ts - d
    f = 0.0 if f < 1e-9 else f
    phi, g_full = _lag_maps(a, b, k, ts)
    phi_rest, g_new = _lag_maps(a, b, k, (1.0 - f) * ts)
    g_old = phi_rest @ _lag_maps(a, b, k, f * ts)[1] if f > 0 else np.zeros_like(g_full)
    return _Sampled(phi, g_new, g_old, c, d, k)


def _response(sp: _Sampled, v: np.ndarray) -> np.ndarray:
    """Output deviation at the sample instants for the input deviation ``v`` (0 before the start)."""
    n, d = v.size, sp.delay_samples
    ext = np.concatenate([np.zeros(d + 1), v])
    if sp.phi.shape == (1, 1):
        from scipy.signal import lfilter

        # y[k+1] = φ·y[k] + g_new·v[k−d] + g_old·v[k−d−1]: one filter over the shifted input
        drive = sp.g_new[0] * ext[1:n + 1] + sp.g_old[0] * ext[:n]
        out = lfilter([0.0, 1.0], [1.0, -sp.phi[0, 0]], drive)
        return out
    from scipy.signal import lfilter, ss2tf

    # y = (Hn(z) + z⁻¹·Ho(z))·v[k−d], Hn and Ho the transfer functions of the state-space through
    # g_new and g_old: one filter, not a Python loop over the samples.
    num_n, den = ss2tf(sp.phi, sp.g_new.reshape(-1, 1), sp.c.reshape(1, -1), np.zeros((1, 1)))
    num_o, _ = ss2tf(sp.phi, sp.g_old.reshape(-1, 1), sp.c.reshape(1, -1), np.zeros((1, 1)))
    b = np.r_[num_n[0], 0.0] + np.r_[0.0, num_o[0]]
    return lfilter(b, den, ext[1:n + 1])


def dead_zone(u: np.ndarray, width: float) -> np.ndarray:
    """The command past a symmetric dead band: sign(u)·max(|u| − width, 0).

    Parameters
    ----------
    u : array_like
        Command.
    width : float
        Half-width of the band, >= 0, in the command's unit.

    Returns
    -------
    numpy.ndarray
    """
    u = np.asarray(u, dtype=float)
    return np.sign(u) * np.maximum(np.abs(u) - width, 0.0)


def replay_response(plant: _PlantSpec, ts: float, u: np.ndarray, u_hold: float, y0: float,
                    dead_band: float = 0.0) -> np.ndarray:
    """The plant fed the measured command, in deviation from the settled state (u_hold, y0)."""
    v = dead_zone(u, dead_band) - float(dead_zone(np.array([u_hold]), dead_band)[0]) if dead_band > 0 else u - u_hold
    return y0 + _response(plant.sampled(ts), np.asarray(v, dtype=float))


def _closed_loop(controller: RangedController, sp: _Sampled, r: np.ndarray, y0: float, u0: float, lo: float,
                 hi: float) -> tuple[np.ndarray, np.ndarray]:
    """The controller on the sampled plant (any order), started settled at (u0, y0), in the order
    of ``servotune.kernel.simulate``: read y, step the controller, clip, advance the plant."""
    n, d = r.size, sp.delay_samples
    hist = [u0] * (d + 2)  # u[k−d−1] … u[k]
    x = np.linalg.solve(np.eye(sp.phi.shape[0]) - sp.phi, (sp.g_new + sp.g_old) * u0)  # settled at u0
    y_base = y0 - float(sp.c @ x)  # the output offset that puts the settled state at y0
    state = controller.initial_state(y0, y0, u0)
    ys, us = np.empty(n), np.empty(n)
    for k in range(n):
        yk = float(sp.c @ x) + y_base
        ys[k] = yk
        uk, state = controller.step(state, float(r[k]), yk)
        uk = float(clip(float(uk), lo, hi))
        us[k] = uk
        hist.append(uk)
        hist.pop(0)
        x = sp.phi @ x + sp.g_new * hist[-1 - d] + sp.g_old * hist[-2 - d]
    return ys, us


# --- the measured state, the noise, and which change explains the log -----------------------------

def noise_sigma(y: np.ndarray) -> float:
    """Standard deviation of white measurement noise, from the second differences (robust: MAD).

    A smooth response has second differences near zero; white noise of σ gives var(Δ²y) = 6σ².

    Parameters
    ----------
    y : numpy.ndarray
        Measured output.

    Returns
    -------
    float
    """
    d2 = np.diff(np.asarray(y, dtype=float), 2)
    if d2.size < 3:
        return 0.0
    return float(1.4826 * np.median(np.abs(d2 - np.median(d2))) / math.sqrt(6.0))


def initial_condition(r: np.ndarray, u: np.ndarray, y: np.ndarray, sigma: float) -> dict:
    """How the log starts: ``settled`` at its first set-point (then that is the initial condition
    and the first command held it), or not (a step from there, as a run from rest).

    Parameters
    ----------
    r, u, y : numpy.ndarray
        Set-point, command and output.
    sigma : float
        Noise standard deviation of y.

    Returns
    -------
    dict
        ``settled`` (bool), ``u_before_v`` (the command before the log, or None when unknown),
        ``y_before_v`` (the output it held), ``from_rest`` (bool).
    """
    r0, y0 = float(r[0]), float(y[0])
    scale = max(float(np.max(np.abs(y))), float(np.max(np.abs(r))), 1e-12)
    tol = 0.02 * abs(r0) + 4.0 * sigma + 1e-9 * scale
    changes = np.flatnonzero(r != r0)
    # The stretch held at the first set-point (up to its first change), averaged: one noisy sample
    # is no estimate of the state the plant was in.
    n_hold = int(min(changes[0] if changes.size else r.size, 200))
    settled = bool(n_hold >= 5 and r0 != 0.0 and abs(float(np.mean(y[:n_hold])) - r0) <= tol
                   and abs(y0 - r0) <= tol + 4.0 * sigma)
    from_rest = bool(not settled and abs(y0) <= 4.0 * sigma + 1e-9 * scale)
    u_before = float(np.mean(u[:n_hold])) if settled else (0.0 if from_rest else None)
    y_before = float(np.mean(y[:n_hold])) if settled else y0
    return {"settled": settled, "from_rest": from_rest, "u_before_v": u_before, "y_before_v": y_before}


# A named change must explain this share of the replay's squared misfit, and beat the next by this factor.
EXPLAINED_MIN = 0.6
CLEARLY_BETTER = 1.5
MISFIT_NOISE_FACTOR = 3.0  # the replay's RMS misfit below 3 σ of the noise: nothing to explain
MISFIT_FLOOR = 2e-3        # … or below 0.2 % of the output's span (rounding, quantisation)
SIGNIFICANT_DROP = 100.0  # a change must lower the squared misfit by 100 σ² (white noise: about 1)
MATERIAL = {"gain": 0.03, "time_constant": 0.05, "delay_samples": 0.5, "delay_relative": 0.1,
            "second_lag_samples": 1.0, "dead_band_relative": 0.01}
RIPPLE_SHARE = 0.5      # a ripple: one sinusoid holds half the replay's misfit at 10 standard errors of
RIPPLE_SE_FACTOR = 10.0  # amplitude, or a quarter at 20 (white noise's best sinusoid: about 4)
CANDIDATES = ("gain", "delay", "time_constant", "second_lag", "dead_band", "ripple")


def diagnose_replay(t: np.ndarray, u: np.ndarray, y: np.ndarray, plant: _PlantSpec, u_hold: float,
                    sigma: float, y0: float | None = None) -> dict:
    """Fit each one-parameter change of the model to the replay of the measured command.

    The changes: K, L, T scaled, a second lag, a dead band at zero command, and a ripple (one
    sinusoid on the measurement, :func:`periodic_component`), whose second differences would
    otherwise pass for noise.

    Parameters
    ----------
    t, u, y : numpy.ndarray
        The log's time, command and output.
    plant : _PlantSpec
        The model.
    u_hold : float
        The command before the log (the replay's settled start).
    sigma : float
        Noise standard deviation.
    y0 : float, optional
        The output the plant was settled at (default the first sample).

    Returns
    -------
    dict
        ``misfit_rms`` of the model as it is, ``significant`` (beyond noise and floor), and per
        candidate ``value`` (the fitted change) and ``explained`` (share of the squared misfit
        removed); ``best`` and ``clear`` when one change stands out.
    """
    ts = float(np.median(np.diff(t)))
    y0 = float(y[0]) if y0 is None else float(y0)
    span = float(np.ptp(y)) or 1.0

    def sse(p: _PlantSpec, band: float = 0.0) -> float:
        e = y - replay_response(p, ts, u, u_hold, y0, band)
        return float(e @ e)

    base = sse(plant)
    n = y.size
    rms0 = math.sqrt(base / n)
    e0 = y - replay_response(plant, ts, u, u_hold, y0)
    ripple = _ripple(e0, y, ts, sigma, span)
    sigma = ripple["sigma"]
    out: dict = {"misfit_rms": rms0, "noise_sigma": sigma,
                 "significant": bool((rms0 > MISFIT_NOISE_FACTOR * sigma and rms0 > MISFIT_FLOOR * span)
                                     or ripple["seen"])}
    if not out["significant"] and rms0 <= MISFIT_FLOOR * span:
        return out
    cand = _candidates(plant, ts, u, y, u_hold, y0, sse)
    e_r = e0 - ripple["fit"]
    cand["ripple"] = (ripple["frequency_hz"], float(e_r @ e_r))
    out["ripple_amplitude"] = ripple["amplitude"]
    # Shares of the misfit beyond the noise (n·σ²): a change that leaves only noise explains all of it.
    floor = n * sigma * sigma
    excess = max(base - floor, 1e-12 * base, 1e-300)
    out["candidates"] = {name: {"value": value, "explained": (base - c) / excess} for name, (value, c) in cand.items()}
    # A change too small to matter is not named, however well it fits (an identification's own error).
    u_span = float(np.max(np.abs(u))) or 1.0
    material = {name: _material(name, value, plant, ts, u_span) for name, (value, _) in cand.items()}
    significant_drop = SIGNIFICANT_DROP * sigma * sigma
    material["ripple"] = bool(ripple["seen"] or (base - cand["ripple"][1] > significant_drop
                                                 and ripple["amplitude"] > RIPPLE_SE_FACTOR * ripple["se"]
                                                 and ripple["amplitude"] > 0.5 * MISFIT_FLOOR * span))
    if not out["significant"]:
        out["significant"] = any(material[c] and base - cand[c][1] > max(significant_drop, 0.5 * excess)
                                 for c in cand)
    if not out["significant"]:
        del out["candidates"]
        return out
    return _best_candidate(out, cand, material, base, floor, excess, significant_drop)


def _ripple(e0: np.ndarray, y: np.ndarray, ts: float, sigma: float, span: float) -> dict:
    """The sinusoid in the replay's misfit ``e0``, the noise σ with it removed, and whether it is seen."""
    ripple_f, ripple_amp, ripple_fit = periodic_component(e0, ts)
    # A ripple's second differences pass for noise: σ is read again with the sinusoid removed.
    sigma_wo = noise_sigma(y - ripple_fit)
    if sigma_wo < 0.7 * sigma:
        sigma = sigma_wo
    centred = e0 - e0.mean()
    ripple_share = 1.0 - float((centred - ripple_fit) @ (centred - ripple_fit)) / max(float(centred @ centred), 1e-300)
    # A sinusoid is told from white noise far below 3 σ of RMS: its amplitude's standard error is σ·√(2/n).
    se = sigma * math.sqrt(2.0 / y.size)
    seen = bool((ripple_share >= RIPPLE_SHARE and ripple_amp > RIPPLE_SE_FACTOR * se
                 or ripple_share >= 0.5 * RIPPLE_SHARE and ripple_amp > 2 * RIPPLE_SE_FACTOR * se)
                and ripple_amp > 0.5 * MISFIT_FLOOR * span)
    return {"frequency_hz": ripple_f, "amplitude": ripple_amp, "fit": ripple_fit, "sigma": sigma, "se": se,
            "seen": seen}


def _fit1(fun, lo: float, hi: float, log: bool = False) -> tuple[float, float]:
    """(argument, cost) of the least ``fun`` on [lo, hi]: a 25-point grid, then a bounded search."""
    from scipy.optimize import minimize_scalar

    grid = np.geomspace(lo, hi, 25) if log else np.linspace(lo, hi, 25)
    costs = [fun(g) for g in grid]
    i = int(np.argmin(costs))
    a, b = grid[max(i - 1, 0)], grid[min(i + 1, grid.size - 1)]
    if a == b:
        return float(grid[i]), float(costs[i])
    res = minimize_scalar(fun, bounds=(a, b), method="bounded", options={"xatol": 1e-6 * max(abs(b), 1e-9)})
    return (float(res.x), float(res.fun)) if res.fun <= costs[i] else (float(grid[i]), float(costs[i]))


def _candidates(plant: _PlantSpec, ts: float, u: np.ndarray, y: np.ndarray, u_hold: float, y0: float,
                sse) -> dict:
    """name → (the fitted change, the squared misfit left) for each one-change model but the ripple."""
    v = replay_response(plant, ts, u, u_hold, 0.0)  # deviation response, linear in K
    g = float((y - y0) @ v / (v @ v)) if v @ v > 0 else 1.0
    e = y - y0 - g * v
    cand = {"gain": (g, float(e @ e))}
    cand["delay"] = _fit1(lambda dl: sse(replace(plant, dead_time_s=max(plant.dead_time_s + dl, 0.0))),
                          -plant.dead_time_s, max(0.5 * plant.lag1_s, 20 * ts))

    def scaled_lag(factor: float) -> float:
        t1 = plant.lag1_s * factor
        return sse(replace(plant, lag1_s=max(t1, plant.lag2_s), lag2_s=min(plant.lag2_s, t1)))
    cand["time_constant"] = _fit1(scaled_lag, 0.33, 3.0, log=True)
    if plant.lag2_s == 0.0:
        def lag(t2: float) -> float:
            t1, t2b = max(plant.lag1_s, t2), min(plant.lag1_s, t2)
            return sse(replace(plant, lag1_s=t1, lag2_s=t2b))
        cand["second_lag"] = _fit1(lag, ts / 4, plant.lag1_s, log=True)
    u_span = float(np.max(np.abs(u))) or 1.0
    cand["dead_band"] = _fit1(lambda b: sse(plant, b), 0.0, 0.5 * u_span)
    return cand


def _best_candidate(out: dict, cand: dict, material: dict, base: float, floor: float, excess: float,
                    significant_drop: float) -> dict:
    """``out`` with the best material change (``best``) and whether it stands out (``clear``)."""
    order = sorted(cand, key=lambda k: cand[k][1])
    best = next((c for c in order if material[c]), None)
    if best is None:
        out["best"], out["clear"] = order[0], False
        return out
    second = next(c for c in order if c != best)
    out["best"] = best
    gap = cand[second][1] - cand[best][1]
    # Clearly better: the next leaves half again what the best leaves beyond the noise, and the
    # difference is far beyond what noise alone would make.
    out["clear"] = bool((base - cand[best][1]) / excess >= EXPLAINED_MIN
                        and gap >= (CLEARLY_BETTER - 1.0) * max(cand[best][1] - floor, 0.0)
                        and gap >= significant_drop)
    return out


@dataclass(frozen=True)
class _Units:
    """How the messages state output values: units per volt of the signals, and the unit names."""

    y_per_v: float = 1.0
    y_unit: str = "V"
    u_unit: str = "V"

    def k_text(self, k: float) -> str:
        return f"{k * self.y_per_v:.4g}" + ("" if self.y_unit == "V" else f" {self.y_unit}/{self.u_unit}")

    def y_text(self, y: float) -> str:
        return f"{y * self.y_per_v:.4g}" + ("" if self.y_unit == "V" else f" {self.y_unit}")


def _material(name: str, value: float, plant: _PlantSpec, ts: float, u_span: float) -> bool:
    """Whether a fitted change is large enough to name (``MATERIAL``)."""
    if name == "gain":
        return abs(value - 1.0) >= MATERIAL["gain"]
    if name == "time_constant":
        return abs(value - 1.0) >= MATERIAL["time_constant"]
    if name == "delay":
        return abs(value) >= max(MATERIAL["delay_samples"] * ts, MATERIAL["delay_relative"] * plant.dead_time_s)
    if name == "second_lag":
        return value >= MATERIAL["second_lag_samples"] * ts
    if name == "dead_band":
        return value >= MATERIAL["dead_band_relative"] * u_span
    return True


def periodic_component(e: np.ndarray, ts: float) -> tuple[float, float, np.ndarray]:
    """The one sinusoid that fits ``e`` best: (frequency [Hz], amplitude, its samples).

    The periodogram's highest peak above the two lowest bins (slow trends are not a ripple), then
    the frequency refined within ± one bin by least squares on sine, cosine and a constant.

    Parameters
    ----------
    e : numpy.ndarray
        A residual.
    ts : float
        Its sample time [s].

    Returns
    -------
    (float, float, numpy.ndarray)
    """
    n = e.size
    centred = e - e.mean()
    spectrum = np.abs(np.fft.rfft(centred))
    if spectrum.size < 5:
        return 0.0, 0.0, np.zeros_like(e)
    k = 2 + int(np.argmax(spectrum[2:]))
    tk = np.arange(n) * ts
    best = (0.0, 0.0, np.zeros_like(e), float(centred @ centred))
    for f in np.linspace((k - 1) / (n * ts), (k + 1) / (n * ts), 41):
        basis = np.column_stack([np.sin(2 * np.pi * f * tk), np.cos(2 * np.pi * f * tk), np.ones(n)])
        coef = np.linalg.lstsq(basis, e, rcond=None)[0]
        fit = basis[:, :2] @ coef[:2]
        rest = centred - fit
        cost = float(rest @ rest)
        if cost < best[3]:
            best = (float(f), float(np.hypot(coef[0], coef[1])), fit, cost)
    return best[0], best[1], best[2]


def _named_findings(diag: dict, t, u, y, plant: _PlantSpec, start: dict, offset_v: float, u_hold: float,
                    sigma: float, units: _Units = _Units()) -> list:
    """(cause, text) for each change the evidence names, checked against the others."""
    found = []
    best = diag.get("best") if diag.get("significant") else None
    cands = diag.get("candidates", {})
    k = plant.gain
    unit = units.u_unit
    static_explained = 0.0  # the part of the holding command's offset the named change accounts for
    if best is not None and not diag.get("clear"):
        top = sorted(cands, key=lambda c: -cands[c]["explained"])[:2]
        found.append(("structure", "model structure: no single change of the model explains the replay (best "
                      + ", ".join(f"{c.replace('_', ' ')} {100 * cands[c]['explained']:.0f} %" for c in top)
                      + " of the misfit); compare 'servotune identify --structure p2d' on a step and record a "
                        "staircase ('servotune experiment staircase') for a dead band"))
    elif best == "gain":
        g = cands["gain"]["value"]
        confirmed, k_id = _gain_confirmed(t, u, y, start, u_hold, k, g)
        if confirmed:
            found.append(("gain", f"the plant's gain looks {g:.3g}× the model's (least-squares scale of the model fed "
                                  f"the measured command onto the measured speed; re-identifying from the log gives "
                                  f"K = {units.k_text(k_id)}): re-identify K"))
            static_explained = (g - 1.0) * k * u_hold
        else:
            found.append(("structure", f"the replay scales best by {g:.3g}×, but re-identifying from the log gives K = "
                          f"{units.k_text(k_id)} against the model's {units.k_text(k)}: not a gain change; model "
                          "structure (compare 'servotune identify --structure p2d')"))
    elif best == "delay":
        dl = cands["delay"]["value"]
        found.append(("delay", f"the measured speed is {'later' if dl > 0 else 'earlier'} than the model's by about "
                               f"{1000 * abs(dl):.0f} ms: {'more' if dl > 0 else 'less'} delay than modelled "
                               "(or a filter in the measurement)"))
    elif best == "time_constant":
        f = cands["time_constant"]["value"]
        found.append(("time_constant", f"the plant's lag looks {f:.3g}× the model's (T = {plant.lag1_s * f:.4g} s "
                                       f"against {plant.lag1_s:.4g} s): re-identify T"))
    elif best == "second_lag":
        t2 = cands["second_lag"]["value"]
        found.append(("second_lag", f"a second lag of about {1000 * t2:.3g} ms that the model lacks (a tacho or "
                                    "sensor filter?): identify with --structure p2d"))
    elif best == "ripple":
        f = cands["ripple"]["value"]
        amp = diag.get("ripple_amplitude", 0.0)
        found.append(("ripple", f"a periodic component of about ±{units.y_text(amp)} at {f:.3g} Hz in the measured "
                                "output (ripple: a commutator, an encoder, mains), not a model error: estimate and "
                                "remove it rather than read it as noise; the model is otherwise consistent"))
    elif best == "dead_band":
        b = cands["dead_band"]["value"]
        found.append(("dead_band", f"a dead band of about ±{b:.3g} {unit} at zero command (the plant does not move "
                                   "inside it): record a staircase ('servotune experiment staircase') and "
                                   "compensate it"))
        static_explained = k * (float(dead_zone(np.array([u_hold]), b)[0]) - u_hold)
    if start.get("settled"):
        # The plant holds y0 with the measured command; the model needs (y0 − offset)/K.
        y0 = float(start["y_before_v"])
        delta = y0 - (offset_v + k * u_hold) - static_explained
        tol = max(4.0 * sigma, 5e-3 * max(abs(y0), float(np.ptp(y))))
        if abs(delta) > tol and not any(c == "gain" for c, _ in found):
            du = delta / k
            found.append(("offset", f"the plant holds {units.y_text(y0)} with a command of {u_hold:.4g} {unit} where "
                                    f"the model needs {(y0 - offset_v) / k:.4g} {unit}: it needs {abs(du):.3g} {unit} "
                                    f"{'less' if du * k > 0 else 'more'} command than the model, an offset at the "
                                    "input (a drive offset, friction at this operating point, or a load such as a "
                                    "brake): compensate it, or "
                                    "re-identify at this operating point"))
    return found


def _gain_confirmed(t, u, y, start: dict, u_hold: float, k: float, g: float) -> tuple[bool, float]:
    """Re-identify K from the log (output-error FOPDT with its own T, L and offset) and say whether
    it agrees with the replay's gain ratio ``g``: moved from the model's K the same way, by at
    least half as much."""
    from servotune.sysid.identify import identify

    ts = float(np.median(np.diff(t)))
    # The log's settled start as one sample before it, so the fit starts from the state the plant was in.
    tt = np.concatenate([[t[0] - ts], t])
    uu = np.concatenate([[u_hold], u])
    yy = np.concatenate([[start.get("y_before_v", y[0])], y])
    try:
        with np.errstate(all="ignore"):
            k_id = identify(tt, uu, yy, converter_range_v=0.0, initial_state="settled",
                            check_second_lag=False).model.gain
    except InputError:
        return False, float("nan")
    ratio = k_id / k
    return bool((ratio - 1.0) * (g - 1.0) > 0 and abs(ratio - 1.0) >= 0.5 * abs(g - 1.0)), float(k_id)


@dataclass(frozen=True)
class _FromInitial(Scenario):
    """A measured schedule whose first set-point is the initial condition: its first segment (the
    level held from the start) is not a step and is dropped."""

    def segments(self) -> list:
        return super().segments()[1:]


def _setpoint_steps(r: np.ndarray, sample_time_s: float, settled: bool = False) -> Scenario | None:
    """The measured set-point as a Scenario of steps (None: no change, or a trajectory).

    ``settled``: the log starts settled at r[0], which is then the initial level, not a step from 0."""
    prev = np.concatenate([[r[0] if settled else 0.0], r[:-1]])
    changes = np.flatnonzero(r != prev)
    if changes.size == 0 or changes.size > MAX_STEPS:
        return None
    events = tuple((float(k * sample_time_s), float(r[k] * RPM_PER_VOLT)) for k in changes)
    if settled:
        return _FromInitial("measured", r.size * sample_time_s, ((0.0, float(r[0] * RPM_PER_VOLT)),) + events)
    return Scenario("measured", r.size * sample_time_s, events)


def _step_table(t, r, u, y, u_pred, y_pred, model, lo, hi, settled: bool = False) -> list:
    ts = float(np.median(np.diff(t)))
    scenario = _setpoint_steps(r, ts, settled)
    if scenario is None:
        return []
    tt = t - t[0]  # the scenario's time axis starts at the first sample
    measured = segment_metrics(tt, r, y, u, scenario, model, lo, hi)
    predicted = segment_metrics(tt, r, y_pred, u_pred, scenario, model, lo, hi)
    table = []
    for m, p in zip(measured, predicted):
        if m.kind != "setpoint":
            continue
        md, pd = m.to_dict(), p.to_dict()
        meas = {k: md[k] for k in _COMPARED}
        pred = {k: pd[k] for k in _COMPARED}
        diff = {k: (meas[k] - pred[k]) if meas[k] is not None and pred[k] is not None else None for k in _COMPARED}
        table.append({"name": m.name, "start_s": float(m.start_s + t[0]), "from_rpm": m.from_rpm,
                      "to_rpm": m.to_rpm, "measured": meas, "predicted": pred, "difference": diff})
    return table


def _best_shift(y: np.ndarray, replay: np.ndarray) -> int:
    """Whole-sample shift s of the replay minimising Σ(y[k] − replay[k − s])² over the overlap."""
    n = y.size
    best, best_cost = 0, None
    # From the smallest shifts outwards, so that a tie goes to the smaller one.
    for s in sorted(range(-_MAX_SHIFT_SAMPLES, _MAX_SHIFT_SAMPLES + 1), key=abs):
        if abs(s) >= n // 2:
            continue
        a, b = (y[s:], replay[: n - s]) if s >= 0 else (y[: n + s], replay[-s:])
        cost = float(np.mean((a - b) ** 2))
        if best_cost is None or cost < best_cost:
            best, best_cost = s, cost
    return best


def _flat_extreme(u: np.ndarray, u_pred: np.ndarray) -> tuple[float, int, float] | None:
    """A clamp the controller file does not know: the measured command exactly at its own extreme
    at two samples or more (a computed command does not repeat a float; a clipped one does) while
    the prediction goes beyond it. Returns (level [V], samples, predicted peak) or None."""
    span = float(np.max(u) - np.min(u))
    if span <= 0:
        return None
    for level, beyond in ((float(np.max(u)), u_pred > np.max(u) + 1e-6 * span),
                          (float(np.min(u)), u_pred < np.min(u) - 1e-6 * span)):
        flat = int(np.count_nonzero(np.abs(u - level) <= 1e-9 * span))
        if flat >= 2 and np.any(beyond):
            peak = float(np.max(u_pred) if level == np.max(u) else np.min(u_pred))
            return level, flat, peak
    return None


def _warnings(fits, steps, gain_ratio, shift_s, saturated, sat_predicted, sample_time_s, clamp=None,
              findings=None, units: _Units = _Units(), replay_ok: bool = False) -> tuple[list, list]:
    th = THRESHOLDS
    found = []
    for step in steps:
        d, p = step["difference"], step["predicted"]
        where = f"{step['name']} at {step['start_s']:.3g} s"
        if d["overshoot_percent"] is not None and abs(d["overshoot_percent"]) > th["overshoot_points"]:
            found.append(f"{where}: overshoot {step['measured']['overshoot_percent']:.1f} % measured, "
                         f"{p['overshoot_percent']:.1f} % predicted (differs by more than "
                         f"{th['overshoot_points']:g} points)")
        for key, label in (("rise_time_s", "rise time"), ("settling_time_s", "settling time")):
            if d[key] is not None and p[key] and abs(d[key]) > th["time_relative"] * p[key]:
                found.append(f"{where}: {label} {step['measured'][key]:.3g} s measured, {p[key]:.3g} s predicted "
                             f"(differs by more than {100 * th['time_relative']:g} %)")
        if d["iae"] is not None and p["iae"] and abs(d["iae"]) > th["iae_relative"] * p["iae"]:
            iae_unit = "" if units.y_unit == "V" else f" {units.y_unit}·s"
            found.append(f"{where}: IAE {step['measured']['iae'] * units.y_per_v:.3g}{iae_unit} measured, "
                         f"{p['iae'] * units.y_per_v:.3g}{iae_unit} predicted "
                         f"(differs by more than {100 * th['iae_relative']:g} %)")
    if fits["speed"] < th["fit_percent"]:
        found.append(f"speed fit {fits['speed']:.1f} % (closed loop) is below {th['fit_percent']:g} %")
    if fits["command"] < th["command_fit_percent"]:
        found.append(f"command fit {fits['command']:.1f} % (closed loop) is below {th['command_fit_percent']:g} %")
    if fits["speed_open_loop"] < th["fit_percent"]:
        found.append(f"the model replaying the measured command fits the speed at {fits['speed_open_loop']:.1f} % "
                     f"(below {th['fit_percent']:g} %): the model itself is off, whatever the controller")
    # The model's findings come from diagnose_replay: each change checked against the others.
    model_findings = list(findings or [])
    if clamp is not None:
        model_findings.append(("clamp", f"the measured command sits at exactly {clamp[0]:.4g} V at {clamp[1]} samples "
                                        f"while the prediction reaches {clamp[2]:.4g} V: a clamp or actuator limit the "
                                        "controller file does not have (a run's --u-limit? then pass it to validate) "
                                        "or amplifier saturation"))
    if saturated > sat_predicted + 0.01 and replay_ok and clamp is None:
        # The model replays the command as measured: it is the controller that held the limit longer.
        model_findings.append(("controller", f"the command sits at its limits {100 * saturated:.0f} % of the time "
                                             f"against {100 * sat_predicted:.0f} % predicted while the model replays "
                                             "the measured command well: the controller that ran differs from the "
                                             "file (its anti-windup scheme, its gains or its limits)"))
    elif saturated > sat_predicted + 0.01:
        model_findings.append(("saturation", f"the command sits at its limits {100 * saturated:.0f} % of the time "
                                             f"against {100 * sat_predicted:.0f} % predicted: unmodelled saturation "
                                             "or a larger load"))
    if not found and not model_findings:
        return [], []
    if model_findings:
        return found + ["likely cause: " + m for _, m in model_findings], [c for c, _ in model_findings]
    if fits["speed_open_loop"] >= th["fit_percent"] and fits["speed"] < th["fit_percent"]:
        cause = ("controller", "the model replays the measured command well: the controller that ran may differ "
                               "from the controller file (gains, Ts, anti-windup) or the set-point was not the one "
                               "logged")
    else:
        cause = ("structure", "model structure (a second lag, friction or a nonlinearity the FOPDT lacks); compare "
                              "'servotune identify --structure p2d' on an open-loop step")
    return found + ["likely cause: " + cause[1]], [cause[0]]
