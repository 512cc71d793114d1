"""Output-error fit of an FOPDT model (K, T, L, output offset) to held-input data.

The model output is ŷ(t) = offset + K·h(t − L; T), with h the unit-gain lag driven by the recorded,
zero-order-held input (exact, see ``servotune.sysid.response``). K and the offset enter linearly, so for a
given (T, L) they follow from a two-column least-squares problem (variable projection), and the
search is over (T, L) only:

1. a coarse grid: log-spaced T times uniform L in [0, L_max], vectorised over L, on a subset of the
   samples that keeps the informative part of every large step (dense just after each change,
   sparser later) — cheap even for 10^5 samples;
2. a fine grid around the best coarse point, sub-sample in L;
3. a bounded least-squares refinement of all four parameters on every sample, with the analytic
   Jacobian (dŷ/dL = −K·h'(t − L), dŷ/dT by a second recursion), from the best fine point and from
   the runner-up coarse local minimum when it is competitive.

Initial state: an open-loop step test starts settled on u[0]; a closed-loop log that starts from
rest does not (u[0] is the controller's first output, y[0] is at rest). With ``initial_state=
"free"`` the plant is taken as settled on an unknown constant input before the record, which adds
one linear term c·e^(−(t − L − t0)/T). On a single-step record that term has a twin solution —
"settled on another input, the input does nothing (K = 0), delay = the time of the step" — that
fits as well; the data cannot rule it out, so the search does: (T, L) points where the input
explains less than 10 % of the output variance are not candidates, nor refined solutions where it
explains less than half. ``"auto"`` (default) keeps the free term only on overwhelming evidence
(likelihood-ratio statistic > 25).

The cost as a function of L has local minima (kinks where t − L crosses a sample instant, and a
T–L trade-off that noise makes multi-modal); the exhaustive L grid in step 1 is what keeps the
refinement out of them. The covariance is the Gauss approximation σ²·(JᵀJ)⁻¹ with
σ² = SSR/(N − 4), as MATLAB's ``procest``/``getcov`` report for an output-error model.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from servotune.sysid.response import HeldInput, LagReading, lag_at_changes, read_lag

PARAMETERS = ("K", "T", "L", "offset")

_COARSE_T = 28
_COARSE_L = 72
_POINTS_PER_CHANGE = 40
_CHANGES_KEPT = 24
_UNIFORM_POINTS = 300
# With a free initial state, the input-driven part K·h must explain at least this share of the
# output's variance at a grid point for it to count (see _projected_cost).
_MIN_INPUT_SHARE = 0.1
# ... and of the final refined solution (the K ≈ 0 twin explains ≈ 0 %; a real closed-loop log,
# where the input drives the output, far more than half).
_MIN_FINAL_INPUT_SHARE = 0.5
# ``auto`` takes the free initial state only on overwhelming evidence: the likelihood-ratio
# statistic N·ln(SSR_settled/SSR_free) above this (χ²₁ tail ≈ 6e-7). A false pick costs K several
# standard deviations on a single step (c and K are strongly correlated over a short pre-step
# window), a missed small deviation only a small bias; closed-loop logs from rest score in the
# thousands. BIC's threshold ln N (≈ 5) picked it on white-noise single steps.
_FREE_EVIDENCE = 25.0
# ``auto`` does not even refine the free variant when the coarse grid shows it lowering the cost
# by less than this fraction (a closed-loop log from rest: by a factor of several).
_FREE_GRID_GAIN = 0.02


@dataclass(frozen=True)
class OutputErrorFit:
    """The least-squares FOPDT fit and what is needed to judge it.

    Attributes
    ----------
    gain, time_constant_s, dead_time_s, offset_v : float
        K [V/V], T [s], L [s], output offset [V] (ŷ = offset + K·h(t − L)).
    covariance : numpy.ndarray
        4×4 Gauss-approximation covariance of (K, T, L, offset).
    fitted_v : numpy.ndarray
        Model output ŷ at every sample [V].
    residual_v : numpy.ndarray
        y − ŷ [V].
    dead_time_bounds_s, time_constant_bounds_s : tuple of float
        The search bounds that were used.
    n_starts : int
        How many refinements were run.
    initial_state : str
        ``settled`` (on u[0] before the record) or ``free`` (on an unknown input).
    initial_deviation_v : float
        For ``free``: c = K·(u_before − u[0]) [V], the initial output deviation from settled on u[0].
    input_share : float
        var(K·h)/var(y), the share of the output the input-driven part explains.
    """

    gain: float
    time_constant_s: float
    dead_time_s: float
    offset_v: float
    covariance: np.ndarray
    fitted_v: np.ndarray
    residual_v: np.ndarray
    dead_time_bounds_s: tuple
    time_constant_bounds_s: tuple
    n_starts: int
    initial_state: str = "settled"
    initial_deviation_v: float = 0.0
    input_share: float = float("nan")

    @property
    def std(self) -> dict:
        """Standard deviations of K, T [s], L [s], offset [V] (and ``initial`` [V] when free)."""
        d = np.diag(self.covariance)
        names = PARAMETERS + ("initial",)
        return {name: float(np.sqrt(v)) if v >= 0 else float("nan") for name, v in zip(names, d)}


def default_bounds(t_s: np.ndarray) -> tuple[tuple[float, float], tuple[float, float]]:
    """Search bounds for (T, L) from the record alone.

    T from a fifth of the median sample interval (faster lags are invisible) to 20 record lengths;
    L from 0 to 30 % of the record (a delay longer than that leaves too little response to fit).
    """
    span = float(t_s[-1] - t_s[0])
    dt = float(np.median(np.diff(t_s)))
    return (0.2 * dt, 20.0 * span), (0.0, 0.3 * span)


def _informative_subset(t: np.ndarray, held: HeldInput) -> np.ndarray:
    """Indices of the samples the grid search uses (all of them for short records)."""
    n = t.size
    if n <= 2 * (_UNIFORM_POINTS + _CHANGES_KEPT * _POINTS_PER_CHANGE // 4):
        return np.arange(n)
    picks = [np.linspace(0, n - 1, _UNIFORM_POINTS).astype(np.int64)]
    change_idx = np.searchsorted(t, held.change_time_s[1:])
    if change_idx.size:
        steps = np.abs(np.diff(held.value_v))
        kept = np.sort(change_idx[np.argsort(-steps, kind="stable")[:_CHANGES_KEPT]])
        ends = np.append(change_idx, n)
        for start in kept:
            # Dense just after the change (where L shows), geometric later (where T shows).
            end = ends[np.searchsorted(change_idx, start, side="right")]
            length = max(int(end - start), 1)
            offs = np.unique(np.geomspace(1, length, _POINTS_PER_CHANGE).astype(np.int64)) - 1
            picks.append(start + offs)
            picks.append(np.arange(max(start - 3, 0), start))
    return np.unique(np.concatenate(picks))


def _initial_column(s: np.ndarray, t0: float, time_constant_s: float) -> np.ndarray:
    """Response to a pre-record deviation: 1 before t0 (delayed time s), then e^(−(s − t0)/T)."""
    return np.exp(-np.maximum(s - t0, 0.0) / time_constant_s)


def _projected_cost(g: np.ndarray, y: np.ndarray, phi: np.ndarray | None = None) -> np.ndarray:
    """Residual sum of squares after the best linear part, for each row of ``g`` (vectorised).

    The linear part is K·g + offset, plus c·phi when the initial state is free.
    """
    gm = g - g.mean(axis=-1, keepdims=True)
    ym = y - y.mean()
    syy = ym @ ym
    sgg = np.einsum("...i,...i->...", gm, gm)
    sgy = gm @ ym
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        if phi is None:
            reduction = np.where(sgg > 1e-300, sgy * sgy / sgg, 0.0)
        else:
            pm = phi - phi.mean(axis=-1, keepdims=True)
            spp = np.einsum("...i,...i->...", pm, pm)
            sgp = np.einsum("...i,...i->...", gm, pm)
            spy = pm @ ym
            det = sgg * spp - sgp * sgp
            ok = det > 1e-12 * np.maximum(sgg * spp, 1e-300)
            a = np.where(ok, (spp * sgy - sgp * spy) / np.where(ok, det, 1.0), 0.0)
            b = np.where(ok, (sgg * spy - sgp * sgy) / np.where(ok, det, 1.0), 0.0)
            two = a * sgy + b * spy
            one = np.where(sgg > 1e-300, sgy * sgy / sgg, 0.0)
            reduction = np.where(ok, two, one)
            # A point where the input explains almost none of the output is the "K = 0, the
            # initial deviation does it all" twin of a step record, not a plant: excluded.
            input_share = np.where(ok, a * a * sgg, 0.0) / max(syy, 1e-300)
            return np.where(input_share >= _MIN_INPUT_SHARE, np.maximum(syy - reduction, 0.0), np.inf)
    return np.maximum(syy - reduction, 0.0)


def _linear_part(columns: list[np.ndarray], y: np.ndarray) -> np.ndarray:
    a = np.column_stack(columns + [np.ones_like(y)])
    coef, *_ = np.linalg.lstsq(a, y, rcond=None)
    return coef


def _grid(held, t_sub, y_sub, t_values, l_values, variants: tuple) -> dict:
    """Projected cost over T × L for each variant (False: settled, True: free initial state).

    Both variants share the lag and its reading, the expensive part.
    """
    cost = {v: np.empty((t_values.size, l_values.size)) for v in variants}
    s = t_sub[None, :] - l_values[:, None]
    t0 = float(held.change_time_s[0])
    for i, tc in enumerate(t_values):
        g = read_lag(lag_at_changes(held, tc), s).h
        for v in variants:
            cost[v][i] = _projected_cost(g, y_sub, _initial_column(s, t0, tc) if v else None)
    return cost


def _local_minima(cost: np.ndarray) -> list[tuple[int, int]]:
    """Grid points no neighbour (8-connected) beats, best first."""
    padded = np.pad(cost, 1, constant_values=np.inf)
    centre = padded[1:-1, 1:-1]
    is_min = np.ones_like(cost, dtype=bool)
    for di in (-1, 0, 1):
        for dj in (-1, 0, 1):
            if di or dj:
                is_min &= centre <= padded[1 + di:padded.shape[0] - 1 + di, 1 + dj:padded.shape[1] - 1 + dj]
    idx = np.argwhere(is_min)
    order = np.argsort(cost[is_min], kind="stable")
    return [(int(idx[k][0]), int(idx[k][1])) for k in order]


class _Model:
    """ŷ and its Jacobian for p = (K, T, L, offset[, c]), caching the lag per (T, L).

    With a free initial state, ŷ gains c·φ(t − L): the plant was settled on an unknown constant
    input before the record (c = K·(u_before − u[0]), 0 when it was settled on u[0]).
    """

    def __init__(self, held: HeldInput, t: np.ndarray, free_initial: bool):
        self.held = held
        self.t = t
        self.free = free_initial
        self.t0 = float(held.change_time_s[0])
        self._key: tuple[float, float] | None = None  # (T, L) of the cached reading
        self._reading: tuple[LagReading, np.ndarray, np.ndarray] | None = None

    @property
    def n_params(self) -> int:
        return 5 if self.free else 4

    def reading(self, p) -> tuple[LagReading, np.ndarray, np.ndarray]:
        key = (float(p[1]), float(p[2]))
        if key != self._key or self._reading is None:
            lag = lag_at_changes(self.held, key[0], with_derivative=True)
            s = self.t - key[1]
            self._reading = (read_lag(lag, s), _initial_column(s, self.t0, key[0]), np.maximum(s - self.t0, 0.0))
            self._key = key
        return self._reading

    def predict(self, p) -> np.ndarray:
        r, phi, _ = self.reading(p)
        y = p[3] + p[0] * r.h
        return y + p[4] * phi if self.free else y

    def jacobian(self, p) -> np.ndarray:
        r, phi, since = self.reading(p)
        jac = np.empty((self.t.size, self.n_params))
        jac[:, 0] = r.h
        jac[:, 1] = p[0] * r.dh_dT
        jac[:, 2] = -p[0] * (r.u_active - r.h) / p[1]
        jac[:, 3] = 1.0
        if self.free:
            jac[:, 1] += p[4] * phi * since / (p[1] * p[1])
            jac[:, 2] += p[4] * phi * (since > 0) / p[1]
            jac[:, 4] = phi
        return jac


INITIAL_STATES = ("settled", "free", "auto")


def fit_fopdt(t_s, u_v, y_v, time_constant_bounds_s=None, dead_time_bounds_s=None,
              initial_state: str = "auto") -> OutputErrorFit:
    """Least-squares output-error fit of K, T, L and the output offset.

    Parameters
    ----------
    t_s : array_like
        Increasing sample times [s] (jitter and gaps allowed).
    u_v : array_like
        Input [V], held from each sample to the next.
    y_v : array_like
        Measured output [V] at the same times.
    time_constant_bounds_s, dead_time_bounds_s : (float, float), optional
        Search bounds for T and L [s]; defaults from ``default_bounds``.
    initial_state : {"auto", "settled", "free"}
        ``settled``: the plant was settled on u[0] before the record (an open-loop step test).
        ``free``: it was settled on an unknown input (one more linear parameter; a closed-loop
        log that starts from rest has u[0] != 0 but y[0] at rest). ``auto`` fits both and keeps
        ``free`` only on overwhelming evidence (N·ln(SSR_settled/SSR_free) > 25, and the input
        explaining at least half of the output).

    Returns
    -------
    OutputErrorFit
    """
    if initial_state not in INITIAL_STATES:
        raise ValueError(f"initial_state must be one of {INITIAL_STATES}, got {initial_state!r}")
    t = np.asarray(t_s, dtype=float)
    u = np.asarray(u_v, dtype=float)
    y = np.asarray(y_v, dtype=float)
    default_t, default_l = default_bounds(t)
    t_bounds = tuple(time_constant_bounds_s or default_t)
    l_bounds = tuple(dead_time_bounds_s or default_l)

    # Work in units of the record (time in median samples from the start, input and output by
    # their largest deviation), so that tolerances, grids and overflow limits do not depend on
    # whether the data are in seconds or nanoseconds, volts or 1e300s. Mapped back exactly below.
    t0, ts = float(t[0]), float(np.median(np.diff(t)))
    u0, su = float(u[0]), float(np.max(np.abs(u - u[0])))
    yc = float(np.median(y))
    sy = float(np.max(np.abs(y - yc)))
    if not (ts > 0 and su > 0 and sy > 0 and np.isfinite([ts, su, sy]).all()):
        raise ValueError("time must increase and input and output must vary (finitely)")
    tn, un, yn = (t - t0) / ts, (u - u0) / su, (y - yc) / sy
    held = HeldInput.from_samples(tn, un)
    tb = (t_bounds[0] / ts, t_bounds[1] / ts)
    lb = (l_bounds[0] / ts, l_bounds[1] / ts)

    # The free variant always has the settled one beside it: its solution is one more start.
    fits = _search(held, tn, yn, tb, lb, (False,) if initial_state == "settled" else (False, True),
                   skip_free_if_no_gain=initial_state == "auto")
    if initial_state == "auto":
        settled, free = fits[False], fits[True]
        if free is None:
            return _to_physical(settled, ts, u0, su, yc, sy, t_bounds, l_bounds)
        ssr_s = float(settled.residual_v @ settled.residual_v)
        ssr_f = float(free.residual_v @ free.residual_v)
        n = t.size
        prefer_free = (free.input_share >= _MIN_FINAL_INPUT_SHARE and ssr_f > 0
                       and n * np.log(max(ssr_s, 1e-300) / ssr_f) > max(np.log(n), _FREE_EVIDENCE))
        chosen = free if prefer_free else settled
    else:
        chosen = fits[initial_state == "free"]
    return _to_physical(chosen, ts, u0, su, yc, sy, t_bounds, l_bounds)


def _to_physical(fit: OutputErrorFit, ts, u0, su, yc, sy, t_bounds, l_bounds) -> OutputErrorFit:
    """Undo the normalisation: y = yc + sy·ŷn with ŷn = off + Kn·hn + c·φ and hn = (h − u0)/su."""
    gain = fit.gain * sy / su
    offset = yc + sy * fit.offset_v - gain * u0
    n = fit.covariance.shape[0]
    jac = np.zeros((n, n))  # d(physical)/d(normalised), parameter order K, T, L, offset[, c]
    jac[0, 0] = sy / su
    jac[1, 1] = ts
    jac[2, 2] = ts
    jac[3, 3] = sy
    jac[3, 0] = -u0 * sy / su
    if n == 5:
        jac[4, 4] = sy
    return OutputErrorFit(
        gain=gain, time_constant_s=fit.time_constant_s * ts, dead_time_s=fit.dead_time_s * ts,
        offset_v=offset, covariance=jac @ fit.covariance @ jac.T,
        fitted_v=yc + sy * fit.fitted_v, residual_v=sy * fit.residual_v,
        dead_time_bounds_s=(float(l_bounds[0]), float(l_bounds[1])),
        time_constant_bounds_s=(float(t_bounds[0]), float(t_bounds[1])),
        n_starts=fit.n_starts, initial_state=fit.initial_state,
        initial_deviation_v=sy * fit.initial_deviation_v, input_share=fit.input_share,
    )


def _search(held, t, y, t_bounds, l_bounds, variants: tuple, skip_free_if_no_gain: bool = False) -> dict:
    """Coarse grid (shared by the variants), fine grid and refinement for each variant.

    With ``skip_free_if_no_gain``, the free variant is not refined (``None``) when on the coarse
    grid it lowers the cost by less than ``_FREE_GRID_GAIN``: then the settled model is already
    right, and the refinement would only cost time.
    """
    sub = _informative_subset(t, held)
    t_sub, y_sub = t[sub], y[sub]
    span = float(t[-1] - t[0])
    dt = float(np.median(np.diff(t)))
    t_grid = np.geomspace(max(t_bounds[0], 1e-3 * span), min(t_bounds[1], span), _COARSE_T)
    l_grid = np.linspace(l_bounds[0], l_bounds[1], _COARSE_L)
    coarse_all = _grid(held, t_sub, y_sub, t_grid, l_grid, variants)
    fits: dict[bool, OutputErrorFit | None] = {}
    for variant in variants:
        coarse = coarse_all[variant]
        if (variant and skip_free_if_no_gain
                and np.min(coarse) >= (1.0 - _FREE_GRID_GAIN) * np.min(coarse_all[False])):
            fits[variant] = None
            continue
        minima = _local_minima(coarse)

        def fine_start(i: int, j: int, variant: bool = variant) -> tuple[float, float]:
            t_fine = np.geomspace(t_grid[max(i - 1, 0)], t_grid[min(i + 1, t_grid.size - 1)], 11)
            lo, hi = l_grid[max(j - 1, 0)], l_grid[min(j + 1, l_grid.size - 1)]
            l_fine = np.linspace(lo, hi, int(min(max((hi - lo) / (0.25 * dt), 9), 81)))
            cost = _grid(held, t_sub, y_sub, t_fine, l_fine, (variant,))[variant]
            a, b = np.unravel_index(np.argmin(cost), cost.shape)
            return float(t_fine[a]), float(l_fine[b])

        starts = [minima[0]]
        best_cost = coarse[minima[0]]
        for cand in minima[1:]:
            if coarse[cand] <= 1.5 * best_cost and abs(cand[1] - minima[0][1]) > 2:
                starts.append(cand)
                break
        candidates = [fine_start(i, j) for i, j in starts]
        settled = fits.get(False)
        if variant and settled is not None:
            candidates.append((settled.time_constant_s, settled.dead_time_s))
        fits[variant] = _refine(held, t, y, t_bounds, l_bounds, variant, candidates, len(candidates))
    return fits


def _refine(held, t, y, t_bounds, l_bounds, free_initial: bool, starts: list, n_starts: int) -> OutputErrorFit:
    """Levenberg–Marquardt on every sample from each (T, L) start; the best one wins.

    With a free initial state, only solutions whose input-driven part explains at least
    ``_MIN_FINAL_INPUT_SHARE`` of the output variance are eligible (the refinement can slide
    from a grid point into the K ≈ 0 twin); if none is, the best is returned and its
    ``input_share`` tells.
    """
    model = _Model(held, t, free_initial)
    extra = [np.inf] if free_initial else []
    lower = np.array([-np.inf, t_bounds[0], l_bounds[0], -np.inf] + [-x for x in extra])
    upper = np.array([np.inf, t_bounds[1], l_bounds[1], np.inf] + extra)
    best: tuple[np.ndarray, float] | None = None
    best_share = -1.0
    for tc, lc in starts:
        s = t - lc
        columns = [read_lag(lag_at_changes(held, tc), s).h]
        if free_initial:
            columns.append(_initial_column(s, model.t0, tc))
        coef = _linear_part(columns, y)
        p0 = np.array([coef[0], tc, lc, coef[-1]] + ([coef[1]] if free_initial else []))
        p0 = np.clip(p0, lower, upper)
        # Keep the start strictly inside the bounds.
        p0[1] = min(max(p0[1], t_bounds[0] * (1 + 1e-9)), t_bounds[1] * (1 - 1e-9))
        p0[2] = min(max(p0[2], l_bounds[0] + 1e-12), l_bounds[1] - 1e-12)
        sol = _levenberg_marquardt(model, y, p0, lower, upper)
        share = _input_share(model, sol[0], y)
        eligible = not free_initial or share >= _MIN_FINAL_INPUT_SHARE
        best_eligible = not free_initial or best_share >= _MIN_FINAL_INPUT_SHARE
        if best is None or (eligible and not best_eligible) or (eligible == best_eligible and sol[1] < best[1]):
            best, best_share = sol, share
    if best is None:
        raise ValueError("no start to refine from")
    p = best[0]
    fitted = model.predict(p)
    residual = y - fitted
    return OutputErrorFit(
        gain=float(p[0]), time_constant_s=float(p[1]), dead_time_s=float(p[2]), offset_v=float(p[3]),
        covariance=_gauss_covariance(model.jacobian(p), residual),
        fitted_v=fitted, residual_v=residual,
        dead_time_bounds_s=(float(l_bounds[0]), float(l_bounds[1])),
        time_constant_bounds_s=(float(t_bounds[0]), float(t_bounds[1])),
        n_starts=n_starts,
        initial_state="free" if free_initial else "settled",
        initial_deviation_v=float(p[4]) if free_initial else 0.0,
        input_share=float(best_share),
    )


def _input_share(model: _Model, p: np.ndarray, y: np.ndarray) -> float:
    """var(K·h)/var(y): how much of the output the input-driven part explains."""
    kh = p[0] * model.reading(p)[0].h
    vy = float(np.var(y))
    return float(np.var(kh)) / vy if vy > 0 else 0.0


def _levenberg_marquardt(model: _Model, y: np.ndarray, p0: np.ndarray, lower: np.ndarray,
                         upper: np.ndarray, max_iter: int = 60) -> tuple[np.ndarray, float]:
    """Bounded Levenberg–Marquardt on the 4×4 (5×5) normal equations; returns (p, SSR).

    scipy's trust-region solvers factor the N×4 Jacobian at every iteration, which dominates for
    10^5 samples; with four parameters the normal equations are cheap and well enough conditioned
    after column scaling. Bounds are kept by projecting each trial step onto the box.
    """
    p = p0.astype(float).copy()
    r = model.predict(p) - y
    cost = float(r @ r)
    lam = 1e-3
    for _ in range(max_iter):
        jac = model.jacobian(p)
        scale = np.sqrt(np.einsum("ij,ij->j", jac, jac))
        scale[scale == 0] = 1.0
        js = jac / scale
        h = js.T @ js
        g = js.T @ r
        improved = False
        while lam < 1e12:
            try:
                step = -np.linalg.solve(h + lam * np.diag(np.diag(h) + 1e-12), g) / scale
            except np.linalg.LinAlgError:
                lam *= 10.0
                continue
            trial = np.clip(p + step, lower, upper)
            r_trial = model.predict(trial) - y
            c_trial = float(r_trial @ r_trial)
            if np.isfinite(c_trial) and c_trial <= cost:
                # Far below the noise: parameters move by < 1e-8 relative at this point.
                converged = cost - c_trial <= 1e-10 * max(cost, 1e-300) or np.all(
                    np.abs(trial - p) <= 1e-8 * (np.abs(p) + 1e-12))
                p, r, cost = trial, r_trial, c_trial
                lam = max(lam / 5.0, 1e-9)
                improved = True
                break
            lam *= 4.0
        if not improved or converged:
            break
    return p, cost


def _gauss_covariance(jac: np.ndarray, residual: np.ndarray) -> np.ndarray:
    """σ²·(JᵀJ)⁻¹ with σ² = SSR/(N − p); NaN where the information matrix is singular."""
    n, p = jac.shape
    if n <= p:
        return np.full((p, p), np.nan)
    sigma2 = float(residual @ residual) / (n - p)
    scale = np.sqrt(np.einsum("ij,ij->j", jac, jac))
    if np.any(scale == 0) or not np.all(np.isfinite(scale)):
        return np.full((p, p), np.nan)
    js = jac / scale
    info = js.T @ js
    if np.linalg.cond(info) > 1e14:
        return np.full((p, p), np.nan)
    return sigma2 * np.linalg.inv(info) / np.outer(scale, scale)
