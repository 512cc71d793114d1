"""The P2D model K·e^(−Ls)/((1 + T1·s)(1 + T2·s)) (MATLAB ``procest`` 'P2D'): response, fit, and
the FOPDT it stands for in design.

Response: two real lags in series are, by partial fractions, (T1·h_T1 − T2·h_T2)/(T1 − T2) with
h_T the unit first-order lag of ``servotune.sysid.response`` driven by the same held input — exact on any
time grid and any real delay. When the lags are nearly equal that difference cancels, and its
limit h_T + T·∂h/∂T (at the mean lag, from the same recursion's derivative) is used instead.

Fit: output error, K and the offset by linear least squares for each (T1, T2, L) (variable
projection), (T1, T2, L) by ``scipy.optimize.least_squares`` from starts spread around the FOPDT
fit (a P2D with the same TΣ = T1 + T2 + L). When the lags are equal, T1 − T2 is determined only
at second order (the response depends on T1 + T2 at first order), so the noise alone splits them;
an equal-lag fit (T1 = T2) is therefore made too and kept unless the free split explains the data
significantly better (likelihood ratio > ``SPLIT_EVIDENCE``).

Design: every tuning rule here takes an FOPDT. ``P2dModel.to_fopdt`` gives Skogestad's half rule
(T = T1 + T2/2, L' = L + T2/2): it keeps Kuhn's T-sum TΣ = T1 + T2 + L, so Kuhn's rules see the
P2D's own TΣ, and the other rules an FOPDT with the same TΣ.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from servotune.kernel.model import FopdtModel, P2dModel
from servotune.sysid.response import HeldInput, lag_at_changes, read_lag

# χ²₁ statistics: the equal-lag fit is kept unless splitting the lags lowers N·ln(SSR) by this
# much; a second lag counts as significant against the FOPDT above ``SECOND_LAG_EVIDENCE``
# (as ``servotune.sysid.fit``'s free initial state: overwhelming evidence, since slow residual errors such
# as ripple make white-noise statistics optimistic).
SPLIT_EVIDENCE = 10.83
SECOND_LAG_EVIDENCE = 25.0
_NEAR_EQUAL = 1e-4


def unit_p2d_response(held: HeldInput, t_s: np.ndarray, lag1_s: float, lag2_s: float,
                      dead_time_s: float) -> np.ndarray:
    """Unit-gain two-lag response to the held input at ``t_s`` (settled on the first value)."""
    s = np.asarray(t_s, dtype=float) - dead_time_s
    mean = 0.5 * (lag1_s + lag2_s)
    if abs(lag1_s - lag2_s) <= _NEAR_EQUAL * mean:
        reading = read_lag(lag_at_changes(held, mean, with_derivative=True), s)
        if reading.dh_dT is None:  # with_derivative=True always provides it
            raise RuntimeError("lag reading without its derivative")
        return reading.h + mean * reading.dh_dT
    h1 = read_lag(lag_at_changes(held, lag1_s), s).h
    h2 = read_lag(lag_at_changes(held, lag2_s), s).h
    return (lag1_s * h1 - lag2_s * h2) / (lag1_s - lag2_s)


def p2d_response(t_s, u_v, model: P2dModel, offset_v: float = 0.0) -> np.ndarray:
    """offset + K·(two lags)(t − L) driven by the held input, at the input's time stamps."""
    held = HeldInput.from_samples(t_s, u_v)
    return offset_v + model.gain * unit_p2d_response(held, np.asarray(t_s, float), model.lag1_s,
                                                     model.lag2_s, model.dead_time_s)


@dataclass(frozen=True)
class P2dFit:
    """The least-squares P2D fit.

    Attributes
    ----------
    model : P2dModel
    offset_v : float
        Output offset [V].
    std : dict
        Standard deviations of ``K``, ``T1``, ``T2``, ``L``, ``offset`` (Gauss approximation;
        with equal lags ``T1`` and ``T2`` share the std of the common lag).
    fitted_v, residual_v : numpy.ndarray
    equal_lags : bool
        The equal-lag fit was kept (the split was not significant).
    split_statistic : float
        N·ln(SSR_equal/SSR_free).
    """

    model: P2dModel
    offset_v: float
    std: dict
    fitted_v: np.ndarray = field(repr=False)
    residual_v: np.ndarray = field(repr=False)
    equal_lags: bool
    split_statistic: float

    @property
    def ssr(self) -> float:
        return float(self.residual_v @ self.residual_v)


def _project(g: np.ndarray, y: np.ndarray) -> tuple[float, float, np.ndarray]:
    a = np.column_stack([g, np.ones_like(g)])
    coef, *_ = np.linalg.lstsq(a, y, rcond=None)
    return float(coef[0]), float(coef[1]), a @ coef


def fit_p2d(t_s, u_v, y_v, start: FopdtModel, dead_time_max_s: float | None = None,
            refine_all: bool = True) -> P2dFit:
    """Least-squares P2D fit of K, T1, T2, L and the output offset.

    Parameters
    ----------
    t_s, u_v, y_v : array_like
        Increasing times [s], held input [V], output [V]; the plant settled on u[0] before.
    start : FopdtModel
        The FOPDT fit of the same record (the starts keep its TΣ).
    dead_time_max_s : float, optional
        Upper bound of L [s] (default 30 % of the record).
    refine_all : bool
        Long records are searched on the informative subset of ``servotune.sysid.fit`` (dense after each
        input change); with ``refine_all`` the best solution is then refined on every sample,
        without it (a quick check: fewer starts) it is only evaluated there.

    Returns
    -------
    P2dFit
    """
    from scipy.optimize import least_squares

    t = np.asarray(t_s, float)
    u = np.asarray(u_v, float)
    y = np.asarray(y_v, float)
    held = HeldInput.from_samples(t, u)
    from servotune.sysid.fit import _informative_subset

    sub = _informative_subset(t, held)
    span = float(t[-1] - t[0])
    dt = float(np.median(np.diff(t)))
    t_lo, t_hi = 0.05 * dt, 20.0 * span
    l_hi = 0.3 * span if dead_time_max_s is None else float(dead_time_max_s)

    def residual(p, equal: bool, idx) -> np.ndarray:
        t1, t2, lag = (p[0], p[0], p[1]) if equal else (p[0], p[1], p[2])
        return y[idx] - _project(unit_p2d_response(held, t[idx], t1, t2, lag), y[idx])[2]

    # The quick check needs the cost to a few per cent, not the parameters to 1e-10.
    tol = 1e-10 if refine_all else 1e-5

    def solve(p0, equal: bool, idx=sub, max_nfev: int = 400 if refine_all else 25):
        lower = [t_lo, 0.0] if equal else [t_lo, t_lo, 0.0]
        upper = [t_hi, l_hi] if equal else [t_hi, t_hi, l_hi]
        p0 = np.clip(np.asarray(p0, float), np.array(lower) * (1 + 1e-9) + 1e-12, np.array(upper) * (1 - 1e-9))
        sol = least_squares(residual, p0, args=(equal, idx), bounds=(lower, upper), x_scale=np.maximum(p0, dt),
                            diff_step=1e-6, xtol=tol, ftol=tol * 1e-2, gtol=tol * 1e-2, max_nfev=max_nfev)
        return sol.x, float(sol.fun @ sol.fun)

    t_sum = start.t_sum_s
    # Equal lags with the FOPDT's TΣ = 2·T + L, for a few splits of TΣ between lag and delay.
    equal_starts = [[max(0.5 * (t_sum - lag), 2 * t_lo), lag]
                    for lag in (min(start.dead_time_s, l_hi), 0.5 * min(start.dead_time_s, l_hi), 0.0)]
    if not refine_all:
        equal_starts = equal_starts[:1]  # a quick check: one start per variant beyond the split
    eq = min((solve(p, True) for p in equal_starts), key=lambda s: s[1])
    free_starts = [[eq[0][0] * 1.3, eq[0][0] * 0.7, eq[0][1]]]
    for rho in (0.5, 0.2, 0.05) if refine_all else (0.2,):
        t1 = start.time_constant_s / (1.0 + 0.5 * rho)
        free_starts.append([t1, rho * t1, max(start.dead_time_s - 0.5 * rho * t1, 0.0)])
    free = min((solve(p, False) for p in free_starts), key=lambda s: s[1])
    n = sub.size
    split = n * math.log(max(eq[1], 1e-300) / max(free[1], 1e-300)) if free[1] > 0 else float("inf")
    equal = split <= SPLIT_EVIDENCE
    if refine_all and sub.size < t.size:
        everything = np.arange(t.size)
        eq, free = (solve(eq[0], True, everything, 60), free) if equal else (eq, solve(free[0], False, everything, 60))
    if equal:
        t1 = t2 = float(eq[0][0])
        lag = float(eq[0][1])
    else:
        t1, t2 = sorted((float(free[0][0]), float(free[0][1])), reverse=True)
        lag = float(free[0][2])
    g = unit_p2d_response(held, t, t1, t2, lag)
    gain, offset, fitted = _project(g, y)
    model = P2dModel(gain, t1, t2, lag)
    std = (_gauss_std(held, t, y, model, offset, equal) if refine_all
           else dict.fromkeys(("K", "T1", "T2", "L", "offset")))
    return P2dFit(model, offset, std, fitted, y - fitted, equal, float(split))


def _gauss_std(held, t, y, model: P2dModel, offset: float, equal: bool) -> dict:
    """σ·sqrt(diag((JᵀJ)⁻¹)) with a central-difference Jacobian in (K, T1[, T2], L, offset)."""
    names = ["K", "T1", "L", "offset"] if equal else ["K", "T1", "T2", "L", "offset"]

    def predict(p):
        if equal:
            k, t1, lag, off = p
            t2 = t1
        else:
            k, t1, t2, lag, off = p
        return off + k * unit_p2d_response(held, t, t1, t2, lag)

    p = np.array([model.gain, model.lag1_s, model.dead_time_s, offset] if equal
                 else [model.gain, model.lag1_s, model.lag2_s, model.dead_time_s, offset])
    residual = y - predict(p)
    jac = np.empty((t.size, p.size))
    for i in range(p.size):
        h = 1e-6 * max(abs(p[i]), 1e-3 * model.lag2_s)
        if names[i] == "L" and p[i] - h < 0:
            up, dn = p.copy(), p.copy()
            up[i] += h
            jac[:, i] = (predict(up) - predict(p)) / h
            continue
        up, dn = p.copy(), p.copy()
        up[i] += h
        dn[i] -= h
        jac[:, i] = (predict(up) - predict(dn)) / (2 * h)
    n, m = jac.shape
    out = {k: None for k in ("K", "T1", "T2", "L", "offset")}
    if n <= m:
        return out
    sigma2 = float(residual @ residual) / (n - m)
    scale = np.sqrt(np.einsum("ij,ij->j", jac, jac))
    if np.any(scale == 0):
        return out
    info = (jac / scale).T @ (jac / scale)
    if np.linalg.cond(info) > 1e14:
        return out
    cov = sigma2 * np.linalg.inv(info) / np.outer(scale, scale)
    std = dict(zip(names, np.sqrt(np.maximum(np.diag(cov), 0.0)).tolist()))
    if equal:
        std["T2"] = std["T1"]
    return {k: std.get(k) for k in out}


def second_lag_statistic(n_samples: int, ssr_fopdt: float, ssr_p2d: float) -> float:
    """N·ln(SSR_FOPDT/SSR_P2D): the likelihood-ratio statistic of the second lag (χ²₁ under FOPDT)."""
    if ssr_p2d <= 0:
        return float("inf")
    return n_samples * math.log(max(ssr_fopdt, 1e-300) / ssr_p2d)


def second_lag_report(n_samples: int, ssr_fopdt: float, sample_time_s: float, fit: P2dFit) -> dict:
    """How much better the P2D explains the record than the FOPDT, and whether that is significant.

    Significant: likelihood-ratio statistic above ``SECOND_LAG_EVIDENCE``, squared residuals at
    least 10 % lower, and a second lag of at least half a sample (a shorter one is delay).
    """
    stat = second_lag_statistic(n_samples, ssr_fopdt, fit.ssr)
    reduction = 1.0 - fit.ssr / ssr_fopdt if ssr_fopdt > 0 else 0.0
    significant = bool(stat > SECOND_LAG_EVIDENCE and reduction >= 0.1 and fit.model.lag2_s >= 0.5 * sample_time_s)
    return {"statistic": stat, "ssr_reduction": reduction, "significant": significant,
            "threshold": SECOND_LAG_EVIDENCE, "equal_lags": fit.equal_lags, "split_statistic": fit.split_statistic}


def second_lag_warning(report: dict, fit: P2dFit) -> str | None:
    """The warning an FOPDT fit carries when a second lag is significant."""
    if not report["significant"]:
        return None
    m = fit.model
    return (f"the residuals show a second lag: a P2D model (T1 = {m.lag1_s:.4g} s, T2 = {m.lag2_s:.4g} s, "
            f"L = {1000 * m.dead_time_s:.3g} ms) lowers the squared residuals by {100 * report['ssr_reduction']:.0f} % "
            f"(likelihood-ratio statistic {report['statistic']:.0f} > {report['threshold']:g}); identify with "
            "--structure p2d")
