"""Closed-loop identification of an FOPDT plant with a known controller (indirect output-error).

A closed-loop log holds the set-point r, the command u and the measurement y of a loop run by a
controller we know exactly (its controller file). The *direct* output-error fit
(:func:`servotune.sysid.fit.fit_fopdt` on u and y) treats u as noise-free and independent of the output
noise; in closed loop it is neither: the controller turns the measurement noise into input, and
the fit then explains part of the noise by the plant, which biases K, T and L
(``tests/sysid/test_closed_loop.py`` shows it on T).

The *indirect* output-error method used here avoids this. For a candidate model θ = (K, T, L),
the known controller is run in closed loop with the exact ZOH discretisation of the model
(:mod:`servotune.kernel.plant`, fractional delay included) from the recorded set-point alone, and θ
minimises Σ (y[k] − ŷ[k; θ])²/s_y² + Σ (u[k] − û[k; θ])²/s_u² (the command too, by default: the
output of a high-gain loop hardly depends on the plant, the command that holds it does). The
simulated loop sees no noise, and r does not depend on the noise, so at the true θ the
residuals are the noise as the loop passes it on (S(θ₀)·v in y, −C·S(θ₀)·v in u, S the
sensitivity function), uncorrelated with the regressors ∂ŷ/∂θ, ∂û/∂θ (functions of r only):
the estimate is consistent whatever the noise's colour, for a loop that stays linear around
its noise-free path. Saturation that clips the noise (heavy noise through a large D gain)
breaks that, and with it the consistency. The price: the residual is coloured (S v),
so the Gauss approximation σ²·(JᵀJ)⁻¹ is not the right covariance (S removes the noise at low
frequency, where K shows, so it overstates σ_K; and saturation passes noise unfiltered). The
covariance reported is the sandwich (JᵀJ)⁻¹·E[Jᵀe eᵀJ]·(JᵀJ)⁻¹, its middle term from white
noise run through the identified loop (see ``_covariances``); ``gauss_covariance`` keeps
σ²·(JᵀJ)⁻¹ for comparison. Measurement noise is assumed white.

The Jacobian is by central finite differences of the simulated loop; the model output is
continuous in L (the fractional delay), so L is real-valued throughout. The search starts from
the direct fit (biased, but close) and refines by Levenberg–Marquardt.

An input offset (the Hammerstein stage): a DC motor's dead band and drive offset make its moving
speed K·(u + d) with d the negative of the dead band's edge, not K·u. An FOPDT without d,
fitted to a loop that runs in one direction, explains the missing d by a lower K (10 % low on the
issue's motor, with intervals of ±0.2 %). ``input_offset="auto"`` (the default) therefore also
fits θ = (K, T, L, d), d a constant input-referred load, and keeps it when the evidence is
overwhelming (the cost's likelihood-ratio statistic above ``INPUT_OFFSET_EVIDENCE``): a plant
without an offset keeps the three-parameter fit.

The loop order is that of :mod:`servotune.kernel.simulate` and of the runtime: at sample k the controller
reads y[k], outputs u[k] (clipped to its actuator range), and the plant holds u[k] for one
sample. The log must start from rest (y = 0, u = 0) with the controller in its initial state,
as ``servotune run`` logs do.

Missed samples. A paced run that falls behind skips sample instants (``servotune.runtime.loop``): the
log has no row for them, its ``t`` jumps by a multiple of Ts, the controller did not step and the
output held the last command. The simulated loop does the same: it runs on the whole grid of
instants, steps the controller only at the recorded ones and holds the command over the others,
and is compared with the log at the recorded instants only. No uniform grid is needed.
"""

from __future__ import annotations

import collections
import math
from dataclasses import dataclass

import numpy as np

from servotune.kernel.contract import RangedController
from servotune.kernel.model import FopdtModel
from servotune.kernel.plant import delayed_inputs, discretise, fopdt_next
from servotune.kernel.simulate import run_single_loop

PARAMETERS = ("K", "T", "L")
# χ²₁: the input offset is kept when N·ln(cost without / cost with) exceeds this (as the second
# lag of servotune.sysid.p2d: overwhelming evidence, the residuals being coloured).
INPUT_OFFSET_EVIDENCE = 25.0
INPUT_OFFSET_RANGE_V = 5.0
# Two-sided 95 % quantile of the normal distribution (the Gauss approximation's intervals).
Z95 = 1.959963984540054


@dataclass(frozen=True)
class ClosedLoopFit:
    """The indirect output-error estimate of K, T, L from a closed-loop log.

    Attributes
    ----------
    model : FopdtModel
        The estimate.
    covariance : numpy.ndarray, shape (3, 3)
        Covariance of (K [V/V], T [s], L [s]): sandwich estimate, see the module docstring.
    gauss_covariance : numpy.ndarray, shape (3, 3)
        σ²·(JᵀJ)⁻¹, the white-residual covariance, for comparison.
    fitted_v, residual_v : numpy.ndarray
        Simulated closed-loop output at the estimate and y − fitted [V].
    start : FopdtModel
        The start of the refinement (the direct fit, or the given one).
    iterations : int
        Levenberg–Marquardt iterations run.
    noise_draws : int
        Noise sequences simulated for the covariance.
    used_input : bool
        Whether the logged command was fitted too (see ``fit_closed_loop``).
    input_offset_v : float
        d, the fitted input offset [V] (0 when not fitted or not kept).
    input_offset_std_v : float or None
        Its standard deviation (None when not kept).
    input_offset_statistic : float or None
        N·ln(cost without d / cost with d), None when the offset was not tried.
    """

    model: FopdtModel
    covariance: np.ndarray
    gauss_covariance: np.ndarray
    fitted_v: np.ndarray
    residual_v: np.ndarray
    start: FopdtModel
    iterations: int
    noise_draws: int
    used_input: bool = False
    input_offset_v: float = 0.0
    input_offset_std_v: float | None = None
    input_offset_statistic: float | None = None

    @property
    def std(self) -> dict:
        """Standard deviations of K, T [s] and L [s]."""
        d = np.diag(self.covariance)
        return {name: float(math.sqrt(v)) if v >= 0 else float("nan") for name, v in zip(PARAMETERS, d)}

    @property
    def ci95(self) -> dict:
        """95 % intervals (estimate ± 1.96 σ) of K, T [s] and L [s]."""
        values = (self.model.gain, self.model.time_constant_s, self.model.dead_time_s)
        return {name: (v - Z95 * self.std[name], v + Z95 * self.std[name]) for name, v in zip(PARAMETERS, values)}

    @property
    def fit_percent(self) -> float:
        """100·(1 − ‖y − ŷ‖/‖y − mean y‖), as MATLAB ``compare``."""
        y = self.fitted_v + self.residual_v
        den = float(np.linalg.norm(y - np.mean(y)))
        return 100.0 * (1.0 - float(np.linalg.norm(self.residual_v)) / den) if den > 0 else float("nan")


def simulate_loop(controller: RangedController, model: FopdtModel, r_v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Noise-free closed loop of ``controller`` and ``model`` from rest over the set-point ``r_v``.

    Parameters
    ----------
    controller : object on the step contract
        ``initial_state(r, y, u)``, ``step(state, r, y) -> (u, state)``, ``sample_time_s``,
        ``u_min_v``, ``u_max_v``.
    model : FopdtModel
        The plant, discretised exactly at the controller's sample time.
    r_v : array_like, shape (n,)
        Set-point at each sample [tacho V].

    Returns
    -------
    (y_v, u_v) : numpy.ndarray, numpy.ndarray
        Output at each sample before the controller reads it, and the clipped command [V].
    """
    r = np.asarray(r_v, dtype=float)
    return _loop(controller, model, r, None)


def sample_grid(t_s, sample_time_s: float) -> np.ndarray | None:
    """The instant index of every logged row (t / Ts from the first), or None if no instant is missing.

    Parameters
    ----------
    t_s : array_like, shape (n,)
        The logged sample instants [s].
    sample_time_s : float
        Ts [s].

    Returns
    -------
    numpy.ndarray of int, or None
        Strictly increasing indices from 0; None when they are 0, 1, …, n − 1.

    Raises
    ------
    ValueError
        If an instant is off the grid of Ts or the instants do not increase.
    """
    t = np.asarray(t_s, dtype=float)
    steps = (t - t[0]) / sample_time_s
    index = np.rint(steps)
    if not np.all(np.abs(steps - index) <= 1e-3) or np.any(np.diff(index) < 1):
        raise ValueError(f"the log's instants must lie on the controller's grid of Ts = {sample_time_s:g} s and "
                         "increase (a missed sample is a jump of a whole number of samples)")
    index = index.astype(np.int64)
    return None if index[-1] == index.size - 1 else index


def _loop(controller: RangedController, model: FopdtModel, r: np.ndarray, noise_v: np.ndarray | None,
          offset_v: float = 0.0, grid: np.ndarray | None = None):
    """(measured output y + v, clipped command u) when the controller reads y + v; ``offset_v`` is a
    constant input offset (the Hammerstein stage: a dead band's intercept), added like a load.

    With ``grid`` (the instant of each row, ``sample_grid``), the loop runs on every instant and
    the controller steps only at the rows' instants, holding its command over the others.
    """
    if grid is not None:
        return _held_loop(controller, model, r, noise_v, grid, offset_v)
    plant = discretise(model, controller.sample_time_s)
    y_out = np.empty(r.size)
    u_out = np.empty(r.size)
    # The simulator's own single-plant loop, from rest; the input offset is a constant load.
    run_single_loop(controller, plant, r, np.full(r.size, float(offset_v)), noise_v, float(controller.u_min_v),
                    float(controller.u_max_v), 0.0, 0.0, y_out, u_out)
    return (y_out if noise_v is None else y_out + noise_v), u_out


def _held_loop(controller: RangedController, model: FopdtModel, r: np.ndarray, noise_v: np.ndarray | None,
               grid: np.ndarray, offset_v: float = 0.0):
    plant = discretise(model, controller.sample_time_s)
    d = plant.delay_samples
    a, b_new, b_old = plant.a, plant.b_new, plant.b_old
    hist = collections.deque([0.0] * plant.buffer_length, maxlen=plant.buffer_length)
    noise = [0.0] * r.size if noise_v is None else np.asarray(noise_v, dtype=float).tolist()
    lo, hi = float(controller.u_min_v), float(controller.u_max_v)
    rows = grid.tolist()
    y_out = np.empty(r.size)
    u_out = np.empty(r.size)
    y, u = 0.0, 0.0
    state = controller.initial_state(0.0, 0.0, 0.0)
    i = 0
    for k in range(rows[-1] + 1):
        if k == rows[i]:  # a recorded instant: the controller read y and stepped
            y_out[i] = y
            u_step, state = controller.step(state, float(r[i]), y + noise[i])
            u = min(max(float(u_step), lo), hi)
            u_out[i] = u
            i += 1
        hist.append(u + offset_v)  # a missed instant holds the last command
        y = fopdt_next(a, b_new, b_old, y, *delayed_inputs(hist, d))
    return (y_out if noise_v is None else y_out + noise_v), u_out


def _theta(model: FopdtModel) -> np.ndarray:
    return np.array([model.gain, model.time_constant_s, model.dead_time_s])


def _model(theta: np.ndarray) -> FopdtModel:
    return FopdtModel(float(theta[0]), float(theta[1]), float(theta[2]))


def _offset(theta: np.ndarray) -> float:
    return float(theta[3]) if theta.size > 3 else 0.0


def _jacobian(signals, theta: np.ndarray, lower: np.ndarray, upper: np.ndarray, ts: float) -> np.ndarray:
    """Central differences of the simulated (weighted, stacked) signals; one-sided at a bound."""
    cols = []
    for i in range(theta.size):
        # Steps well below the parameters' standard deviations but far above rounding: relative
        # for K and T, a hundredth of a sample for L (the output is piecewise smooth in L), 0.1 mV
        # for the input offset.
        h = 1e-4 * abs(theta[i]) if i < 2 else (1e-2 * ts if i == 2 else 1e-4)
        hi_t, lo_t = theta.copy(), theta.copy()
        hi_t[i] = min(theta[i] + h, upper[i])
        lo_t[i] = max(theta[i] - h, lower[i])
        cols.append((signals(hi_t) - signals(lo_t)) / (hi_t[i] - lo_t[i]))
    return np.column_stack(cols)


def _covariances(controller: RangedController, model: FopdtModel, r: np.ndarray, jac: np.ndarray, residual: np.ndarray,
                 weights: tuple, noise_draws: int, seed: int, offset_v: float = 0.0,
                 grid: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(closed-loop, Gauss) covariances of the weighted least-squares estimate; NaN if singular.

    At the truth the residual is the measurement noise as the loop passes it to the measured
    output (S·v for a linear loop) and to the command (−C·S·v); through saturations, whatever
    the loop makes of it. The covariance of the estimate is (JᵀJ)⁻¹·E[Jᵀe eᵀJ]·(JᵀJ)⁻¹ (the
    sandwich), and the middle term is estimated by running the identified loop with
    ``noise_draws`` white noise sequences (a parametric bootstrap of the score, not of the fit:
    one simulation per draw, no refits). The white noise's variance is then scaled so that the
    simulated output residual's variance equals the measured one.
    """
    n_all, p = jac.shape
    n = r.size
    nan = np.full((p, p), np.nan)
    if n <= p or noise_draws < 2:
        return nan, nan
    try:
        inv = np.linalg.inv(jac.T @ jac)
    except np.linalg.LinAlgError:
        return nan, nan
    gauss = float(residual @ residual) / (n_all - p) * inv
    w_y, w_u = weights
    res_y = residual[:n] / w_y  # back to volts
    sigma2_y = float(res_y @ res_y) / (n - p)
    clean_y, clean_u = _loop(controller, model, r, None, offset_v, grid)
    rng = np.random.default_rng(seed)
    # Of the measured residual's size, so the loop stays as near its noise-free path as it did.
    sigma_trial = math.sqrt(sigma2_y) if sigma2_y > 0 else 1e-6
    scores = np.empty((noise_draws, p))
    power = 0.0
    for i in range(noise_draws):
        meas, u = _loop(controller, model, r, sigma_trial * rng.standard_normal(n), offset_v, grid)
        e = w_y * (meas - clean_y)
        if w_u is not None:
            e = np.concatenate([e, w_u * (u - clean_u)])
        scores[i] = jac.T @ e
        power += float((meas - clean_y) @ (meas - clean_y)) / n
    power /= noise_draws
    if power <= 0.0:
        return nan, gauss
    meat = (scores.T @ scores) / noise_draws * (sigma2_y * n / (n - p) / power)
    return inv @ meat @ inv, gauss


def fit_closed_loop(t_s, r_v, y_v, controller: RangedController, u_v=None, start: FopdtModel | None = None,
                    noise_draws: int = 64, seed: int = 0, max_iter: int = 30,
                    use_input: bool = True, input_offset: str = "auto") -> ClosedLoopFit:
    """Identify K, T, L from a closed-loop log of a known controller (indirect output-error).

    Parameters
    ----------
    t_s : array_like, shape (n,)
        Sample instants [s] on the controller's grid of Ts: uniform, or with the jumps of missed
        samples (the controller held its command over them; see the module doc).
    r_v, y_v : array_like, shape (n,)
        Set-point and measured output [tacho V]; the loop starts from rest.
    controller : object on the step contract
        The controller that ran the loop (e.g. from its controller file).
    u_v : array_like, shape (n,), optional
        The logged command [V]: the start (the direct fit on (u, y)) and, with ``use_input``, a
        second fitted signal.
    start : FopdtModel, optional
        Start of the refinement instead of the direct fit (e.g. the model of the design).
    noise_draws : int
        White-noise sequences run through the identified loop for the covariance (see
        ``_covariances``); its relative error is about sqrt(2/noise_draws) in variance.
    seed : int
        Seed of those draws (the result is reproducible).
    max_iter : int
        Levenberg–Marquardt iterations at most.
    use_input : bool
        Fit the simulated command to ``u_v`` as well as the output to ``y_v``. In closed loop
        the output alone says little about K and T separately (a high-gain loop's response
        hardly depends on the plant); the command that holds each set-point says K directly.
    input_offset : {"auto", "on", "off"}
        Fit a constant input offset d too (see the module docstring): ``auto`` keeps it on
        overwhelming evidence only.

    Returns
    -------
    ClosedLoopFit

    Raises
    ------
    ValueError
        Arrays of different lengths, instants off the controller's grid of Ts, a set-point that
        stays at 0 (rest), or neither ``u_v`` nor ``start`` given.
    """
    t, r, y = _checked_closed_loop_log(t_s, r_v, y_v)
    ts = float(controller.sample_time_s)
    grid = sample_grid(t, ts)
    if not np.any(r != 0.0):
        # The loop starts from rest: a set-point that stays at 0 leaves it there, unexcited.
        raise ValueError("the set-point stays at 0: the log does not excite the loop")
    if start is None:
        if u_v is None:
            raise ValueError("give the logged input u_v (for the start) or a start model")
        start = _direct_start(t, np.asarray(u_v, dtype=float), y, grid, ts)
    if input_offset not in ("auto", "on", "off"):
        raise ValueError(f"input_offset must be auto, on or off, got {input_offset!r}")
    span = float(t[-1] - t[0])
    lower = np.array([-np.inf, 0.1 * ts, 0.0, -INPUT_OFFSET_RANGE_V])
    upper = np.array([np.inf, 20.0 * span, 0.3 * span, INPUT_OFFSET_RANGE_V])
    theta = np.clip(_theta(start), lower[:3], upper[:3])
    theta[1] = max(theta[1], 0.1 * ts)
    u_meas = None if u_v is None else np.asarray(u_v, dtype=float)
    if u_meas is not None and u_meas.shape != y.shape:
        raise ValueError("u must have the length of t, r and y")
    use_u = use_input and u_meas is not None

    signals, data, w_y, w_u = _weighted(controller, r, y, u_meas if use_u else None, theta, grid)
    theta, res, iterations, statistic = _refine_with_offset(signals, data, theta, lower, upper, ts, max_iter,
                                                            input_offset)
    model = _model(theta)
    n = y.size
    residual_y = res[:n] / w_y
    jac = _jacobian(signals, theta, lower[:theta.size], upper[:theta.size], ts)
    cov, gauss = _covariances(controller, model, r, jac, res, (w_y, w_u), noise_draws, seed, _offset(theta), grid)
    offset_std = None
    if theta.size > 3 and np.isfinite(cov[3, 3]) and cov[3, 3] >= 0:
        offset_std = float(math.sqrt(cov[3, 3]))
    return ClosedLoopFit(model, cov[:3, :3], gauss[:3, :3], y - residual_y, residual_y, start, iterations,
                         noise_draws, use_u, _offset(theta), offset_std, statistic)


def _weighted(controller: RangedController, r: np.ndarray, y: np.ndarray, u_meas: np.ndarray | None, theta: np.ndarray,
              grid: np.ndarray | None):
    """(signals(θ), data, w_y, w_u): the weighted simulated and measured signals of the fit.

    Each signal weighted by the inverse of its residual's RMS at the start, so that y [V] and
    u [V, with the controller's noise gain in it] count by their information, not their units;
    ``u_meas`` None: the output alone (``w_u`` None).
    """
    y0, u0 = _loop(controller, _model(theta), r, None, grid=grid)
    w_y = 1.0 / max(float(np.sqrt(np.mean((y - y0) ** 2))), 1e-12)
    w_u: float | None = None
    data = w_y * y
    if u_meas is not None:
        w_u = 1.0 / max(float(np.sqrt(np.mean((u_meas - u0) ** 2))), 1e-12)
        data = np.concatenate([w_y * y, w_u * u_meas])

    def signals(th: np.ndarray) -> np.ndarray:
        ys, us = _loop(controller, _model(th), r, None, _offset(th), grid)
        return w_y * ys if w_u is None else np.concatenate([w_y * ys, w_u * us])

    return signals, data, w_y, w_u


def _checked_closed_loop_log(t_s, r_v, y_v) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(t, r, y) as float arrays; ``ValueError`` unless 1-D, of one length (≥ 10) and finite."""
    t = np.asarray(t_s, dtype=float)
    r = np.asarray(r_v, dtype=float)
    y = np.asarray(y_v, dtype=float)
    if not (t.ndim == 1 and t.shape == r.shape == y.shape) or t.size < 10:
        raise ValueError("t, r and y must be 1-D arrays of one length (at least 10 samples)")
    if not np.all(np.isfinite(t)) or not np.all(np.isfinite(r)) or not np.all(np.isfinite(y)):
        raise ValueError("t, r and y must be finite")
    return t, r, y


def _direct_start(t: np.ndarray, u: np.ndarray, y: np.ndarray, grid: np.ndarray | None, ts: float) -> FopdtModel:
    """The refinement's start: the direct fit on (u, y).

    The direct fit is biased in closed loop but close: a start for the refinement, which then
    needs no global search over L. The log starts from rest, so the initial state is "free"
    (u[0] != 0 with y[0] at rest).
    """
    from servotune.sysid.fit import fit_fopdt

    t_d, u_d, y_d = t, u, y
    if grid is not None:  # the direct fit needs a uniform record: the command held, y interpolated
        full = np.arange(grid[-1] + 1)
        t_d = t[0] + full * ts
        u_d = u_d[np.searchsorted(grid, full, side="right") - 1]
        y_d = np.interp(full, grid, y)
    direct = fit_fopdt(t_d, u_d, y_d, initial_state="free")
    return FopdtModel(abs(direct.gain) if direct.gain != 0 else 1.0, direct.time_constant_s, direct.dead_time_s)


def _refine_with_offset(signals, data: np.ndarray, theta: np.ndarray, lower: np.ndarray, upper: np.ndarray,
                        ts: float, max_iter: int,
                        input_offset: str) -> tuple[np.ndarray, np.ndarray, int, float | None]:
    """(θ, residual, iterations, the offset's statistic) of the three-parameter fit, the one with an
    input offset, or the offset's kept on overwhelming evidence only (``auto``)."""
    statistic = None
    if input_offset != "on":
        theta, res, cost, iterations = _refine(signals, data, theta, lower[:3], upper[:3], ts, max_iter)
    if input_offset != "off":
        start4 = np.append(theta, 0.0)
        theta4, res4, cost4, it4 = _refine(signals, data, start4, lower, upper, ts, max_iter)
        if input_offset == "on":
            theta, res, cost, iterations = theta4, res4, cost4, it4
        else:
            statistic = float(data.size * math.log(cost / cost4)) if cost4 > 0 else math.inf
            if statistic > INPUT_OFFSET_EVIDENCE:
                theta, res, cost, iterations = theta4, res4, cost4, iterations + it4
    return theta, res, iterations, statistic


def _refine(signals, data: np.ndarray, theta: np.ndarray, lower: np.ndarray, upper: np.ndarray, ts: float,
            max_iter: int) -> tuple[np.ndarray, np.ndarray, float, int]:
    """Levenberg–Marquardt on the weighted residual ``data − signals(θ)``: (θ, residual, cost, iterations)."""
    theta = np.clip(theta, lower, upper)
    res = data - signals(theta)
    cost = float(res @ res)
    lam = 1e-3
    iterations = 0
    for iterations in range(1, max_iter + 1):  # noqa: B007 (the count run is reported after the loop)
        jac = _jacobian(signals, theta, lower, upper, ts)
        scale = np.sqrt(np.einsum("ij,ij->j", jac, jac))
        scale[scale == 0.0] = 1.0
        js = jac / scale
        h = js.T @ js
        g = js.T @ res
        improved = converged = False
        while lam < 1e10:
            step_s = np.linalg.solve(h + lam * np.diag(np.diag(h) + 1e-12), g) / scale
            trial = np.clip(theta + step_s, lower, upper)
            trial[1] = max(trial[1], 0.1 * ts)
            if trial[0] == 0.0:
                lam *= 4.0
                continue
            res_t = data - signals(trial)
            c_t = float(res_t @ res_t)
            if np.isfinite(c_t) and c_t <= cost:
                converged = bool(cost - c_t <= 1e-9 * cost
                                 or np.all(np.abs(trial - theta) <= 1e-7 * (np.abs(theta) + ts)))
                theta, res, cost = trial, res_t, c_t
                lam = max(lam / 5.0, 1e-9)
                improved = True
                break
            lam *= 4.0
        if not improved or converged:
            break
    return theta, res, cost, iterations
