"""CasADi behind one private module: the unrolled PIDNN closed loop and its IPOPT solve.

Nothing else in the project imports casadi. Everything here takes and returns numpy.

The closed loop of one sample is the kernel's, built on CasADi symbols: the forward pass
(:func:`servotune.kernel.pidnn.pidnn_forward`), its rest state
(:func:`servotune.kernel.pidnn.integral_need`), the saturations of
:mod:`servotune.kernel.saturation` and the plant recursion
(:func:`servotune.kernel.plant.fopdt_next`, the exact ZOH discretisation with the fractional
delay), in the simulator's order (``servotune.kernel.simulate``): measure y[k]; the network
computes u[k] from (r[k], y[k]); u[k] is clipped to the actuator range; the plant advances with
u[k] + load[k]. This module only passes casadi's ``fmin``/``fmax``/``sqrt`` in. One step
Function is built per whole-sample delay d (its state holds the last d + 2 inputs) and serves
every window of that delay.

Saturation. Each neuron's sat(x) = clip(x, −1, 1) and the actuator clip are replaced by their
smoothing of width ε (:func:`servotune.kernel.saturation.sat`), which is smooth for ε > 0,
equals sat at ε = 0, and differs from it by at most √ε/2. A hard clip makes the closed-loop
trajectory a non-smooth function of the weights; the smoothed clip keeps the NLP at nine
variables with exact derivatives, and a larger ε early gives gradients through saturated
neurons (the schedule ends at a small ε, and the search judges every answer on the hard loop).

The NLP (:class:`MarginNlp`) is the *margin* (epigraph) problem: minimise s (plus a 1e-4·ITAE
tie-break) subject to |e_k| ≤ s·band from each window's target sample on and the overshoot
bound. It is built once per problem; the start weights, the smoothing ε, the target samples (as
0/1 masks over each window) and the overshoot bound are parameters ``p``, so the search re-solves
it from any start and for any targets without a rebuild. A penalised ITAE aimed below the
targets, the earlier formulation, has an optimum that misses them and never converged; this one
converges, and :mod:`servotune.design.search` still judges every answer on the exact hard-saturation loop.
"""

from __future__ import annotations

import functools
import time
from dataclasses import dataclass

import casadi as ca
import numpy as np

from servotune.design.margins import frequency_grid, pidnn_pid_terms, plant_response, return_difference
from servotune.kernel.pidnn import integral_need, pidnn_forward, rest_nets, state_before
from servotune.kernel.plant import DiscreteFopdt, delayed_inputs, fopdt_next, history_length
from servotune.kernel.saturation import Ops, clip

N_WEIGHTS = 9


CASADI = Ops(ca.fmin, ca.fmax, ca.sqrt)


@functools.cache
def _step_function(delay_samples: int, tracking: bool = False) -> ca.Function:
    """One closed-loop sample: (x, r, load, w, plant, limits, eps) -> (x_next, y, u).

    The kernel's definitions on CasADi symbols: the forward pass
    (:func:`servotune.kernel.pidnn.pidnn_forward`), the actuator clip and the plant recursion
    (:func:`servotune.kernel.plant.fopdt_next`), with the saturations smoothed by ``eps``.

    Parameters
    ----------
    delay_samples : int
        d, the whole samples of the plant's dead time: the state holds its d + 2 last inputs.

    Returns
    -------
    casadi.Function
        ``x`` = [y, h (d + 2), x_I, net_D(k−1)]; ``plant`` = [a, b_new, b_old];
        ``limits`` = [y_scale, u_scale, u_min, u_max].
    """
    n_hist = history_length(delay_samples)
    x = ca.SX.sym("x", n_hist + 3)
    r = ca.SX.sym("r")
    load = ca.SX.sym("load")
    w = ca.SX.sym("w", N_WEIGHTS)
    plant = ca.SX.sym("plant", 3)
    limits = ca.SX.sym("limits", 5 if tracking else 4)
    eps = ca.SX.sym("eps")
    y, hist, x_i_prev, net_d_prev = x[0], x[1 : 1 + n_hist], x[1 + n_hist], x[2 + n_hist]
    y_scale, u_scale, u_min, u_max = limits[0], limits[1], limits[2], limits[3]
    # The I neuron's back-calculation (beta = limits[4]), smoothed by eps like every saturation.
    aw = (limits[4], u_min / u_scale, u_max / u_scale) if tracking else None
    net, hidden, v = pidnn_forward([w[j] for j in range(N_WEIGHTS)], r / y_scale, y / y_scale, x_i_prev,
                                   net_d_prev, eps, CASADI, tracking=aw)
    u = clip(u_scale * v, u_min, u_max, eps, CASADI)
    hist_next = ca.vertcat(hist[1:], u + load)
    h = [hist_next[j] for j in range(n_hist)]
    y_next = fopdt_next(plant[0], plant[1], plant[2], y, *delayed_inputs(h, delay_samples))
    x_next = ca.vertcat(y_next, hist_next, hidden[1], net[2])
    return ca.Function("pidnn_fopdt_step", [x, r, load, w, plant, limits, eps], [x_next, y, u],
                       ["x", "r", "load", "w", "plant", "limits", "eps"], ["x_next", "y", "u"])


# ---------------------------------------------------------------------------------------------
# The margin (epigraph) NLP, built once per problem

# Free weights of the network: w_I,y = −w_I,r is imposed by construction (integral action on e).
FREE = (0, 1, 2, 4, 5, 6, 7, 8)
# ITAE only orders solutions of equal margin: it must not trade a sample of settling for comfort.
ITAE_WEIGHT = 1e-4
# IPOPT, warm-started inside a trust box: exact Hessian (9 variables), a small initial barrier and
# bound push so that a warm start is not thrown back to the middle of the box.
MARGIN_IPOPT: dict[str, bool | int | float | str] = {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes",
                "ipopt.hessian_approximation": "exact", "ipopt.tol": 1e-6,
                "ipopt.acceptable_tol": 1e-4, "ipopt.acceptable_iter": 5, "ipopt.max_iter": 150,
                "ipopt.mu_init": 1e-4, "ipopt.bound_push": 1e-6, "ipopt.bound_frac": 1e-6,
                "ipopt.warm_start_init_point": "yes", "expand": True}
CONVERGED = ("Solve_Succeeded", "Solved_To_Acceptable_Level")
INTERRUPTED = ("User_Requested_Stop", "NonIpopt_Exception_Thrown")


@dataclass(frozen=True)
class MarginWindow:
    """One window of the margin NLP: from rest at (r0, load0), r → r1 and load → load1 at k = 0.

    ``scale_v`` normalises e (|Δr|, or K·|Δload|); ``band`` is the settling half-width in those
    units; ``overshoot`` says whether the window's overshoot is constrained.
    """

    r0_v: float
    r1_v: float
    load0_v: float
    load1_v: float
    n_samples: int
    plant: DiscreteFopdt
    gain: float
    scale_v: float
    band: float
    overshoot: bool
    model_index: int = 0
    overshoot_scale: float = 1.0  # the problem's overshoot target over this window's own
    tail_band: float = 0.0  # > 0: |e| <= s·tail_band from sample tail_k on (the steady-state error)
    tail_k: int = 0


def _integral_rest(u_v, r_v, w, y_scale: float, u_scale: float, eps):
    """The I neuron's output z that holds ``u_v`` at rest with r = y = ``r_v`` (before its saturation)."""
    return integral_need(w, rest_nets(w, r_v, y_scale)[0], u_v / u_scale, eps, CASADI) / w[7]


def _window_rows(win: MarginWindow, w, limits, eps):
    """y and u of one window unrolled from its rest state, and that state's I neuron z (symbolic in
    ``w`` and ``eps``). SX unrolled: the expanded graph is what the exact Hessian needs."""
    p = win.plant
    y_scale, u_scale = float(limits[0]), float(limits[1])
    u_in0 = win.r0_v / win.gain
    z = _integral_rest(u_in0 - win.load0_v, win.r0_v, w, y_scale, u_scale, eps)
    start = state_before(rest_nets(w, win.r0_v, y_scale), z)
    x = ca.vertcat(win.r0_v, ca.DM.ones(p.buffer_length) * u_in0, start.x_i, start.net_d_prev)
    tracking = len(limits) > 4 and bool(limits[4])
    step = _step_function(p.delay_samples, tracking)
    plant, lim = ca.DM([p.a, p.b_new, p.b_old]), ca.DM(list(limits[:5] if tracking else limits[:4]))
    ys, us = [], []
    for _ in range(win.n_samples):
        x, y, u = step(x, win.r1_v, win.load1_v, w, plant, lim, eps)
        ys.append(y)
        us.append(u)
    return ca.vertcat(*ys), ca.vertcat(*us), z


def _return_difference_sq(model, w, sample_time_s: float, u_scale: float, y_scale: float):
    """|1 + C·G|² on :func:`servotune.design.margins.frequency_grid`, symbolic in the weights."""
    omega = frequency_grid(sample_time_s)
    gw = plant_response(model, sample_time_s, omega)
    p, i, d = pidnn_pid_terms(w, u_scale, y_scale)
    re, im = return_difference(p, i, d, ca.DM(gw.real), ca.DM(gw.imag), ca.DM(np.cos(omega * sample_time_s)),
                               ca.DM(np.sin(omega * sample_time_s)))
    return re * re + im * im


def simulate_window(win: MarginWindow, weights: np.ndarray, limits: np.ndarray,
                    eps: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """The NLP's own window loop evaluated numerically (y, u rows); for cross-checks of it."""
    w = ca.SX.sym("w", N_WEIGHTS)
    e = ca.SX.sym("eps")
    y, u, _ = _window_rows(win, w, np.asarray(limits, dtype=float), e)
    y_v, u_v = ca.Function("window", [w, e], [y, u])(np.asarray(weights, dtype=float), eps)
    return np.asarray(y_v).ravel(), np.asarray(u_v).ravel()


@dataclass(frozen=True)
class MarginSolve:
    """One IPOPT solve of the margin NLP (numpy)."""

    weights: np.ndarray
    margin: float  # s at the solution (smoothed loop)
    objective: float
    iterations: int
    status: str
    solve_time_s: float

    @property
    def converged(self) -> bool:
        return self.status in CONVERGED


class MarginNlp:
    """minimise s + 1e-4·ITAE over the nine weights and s ≥ 0 subject to

    * −s·band ≤ e_k ≤ s·band for every window and every sample k with mask 1 (the samples from
      the window's target sample on: ``masks`` is a parameter, so targets move without a rebuild),
    * overshoot ≤ a·s + b for windows with ``overshoot`` ((a, b) = (target, 0) nominally: the
      margin also covers overshoot; (0, hard limit) robustly),
    * every rest state the scenarios visit inside the I neuron's range (|z| ≤ 0.98),

    with w = w0 + scale ⊙ d, d inside a trust box, and the saturations smoothed by ``eps``. The
    start w0, its scale, eps, the masks and (a, b) are all parameters ``p``: the solver is built
    once per problem and re-solved from any start.
    """

    def __init__(self, windows: list[MarginWindow], limits, sample_time_s: float, holds: tuple = (),
                 ms_bounds: tuple = ()) -> None:
        self.windows = list(windows)
        self.limits = np.asarray(limits, dtype=float)
        self.n_mask = sum(w.n_samples for w in self.windows)
        t0 = time.perf_counter()
        d = ca.SX.sym("d", len(FREE))
        s = ca.SX.sym("s")
        w0 = ca.SX.sym("w0", N_WEIGHTS)
        wscale = ca.SX.sym("wscale", N_WEIGHTS)
        eps = ca.SX.sym("eps")
        masks = ca.SX.sym("masks", self.n_mask)
        over_ab = ca.SX.sym("over_ab", 2)
        parts: list[ca.SX] = []
        for j in range(N_WEIGHTS):
            # w_yI is not free: −w_rI, so the I neuron integrates the error (FREE skips index 3).
            parts.append(-parts[2] if j == 3 else w0[j] + wscale[j] * d[FREE.index(j)])
        w = ca.vertcat(*parts)
        g, self.lbg, self.ubg = [], [], []
        itae_total = 0
        offset = 0
        y_scale, u_scale = float(self.limits[0]), float(self.limits[1])
        for win in self.windows:
            n = win.n_samples
            y, _u, z = _window_rows(win, w, self.limits, eps)
            e = (win.r1_v - y) / win.scale_v
            m = masks[offset:offset + n]
            offset += n
            g += [m * e - s * win.band, -m * e - s * win.band]
            self.lbg += [-np.inf] * (2 * n)
            self.ubg += [0.0] * (2 * n)
            if win.tail_band > 0.0:
                tail = e[win.tail_k:]
                g += [tail - s * win.tail_band, -tail - s * win.tail_band]
                self.lbg += [-np.inf] * (2 * (n - win.tail_k))
                self.ubg += [0.0] * (2 * (n - win.tail_k))
            if win.overshoot:
                direction = 1.0 if win.r1_v >= win.r0_v else -1.0
                g.append(direction * (y - win.r1_v) / win.scale_v * win.overshoot_scale - over_ab[0] * s - over_ab[1])
                self.lbg += [-np.inf] * n
                self.ubg += [0.0] * n
            g.append(z)
            self.lbg.append(-0.98)
            self.ubg.append(0.98)
            t = ca.DM(np.arange(n) * sample_time_s)
            itae_total = itae_total + ca.sum1(t * ca.sqrt(e ** 2 + 1e-8)) * sample_time_s
        for r_v, u_v in holds:
            g.append(_integral_rest(u_v, r_v, w, y_scale, u_scale, eps))
            self.lbg.append(-0.98)
            self.ubg.append(0.98)
        # The small-signal loop's sensitivity peak: |1 + L(e^{jωTs})| >= 1/Ms on a grid, per model.
        for model, ms_max in ms_bounds:
            g.append(_return_difference_sq(model, w, sample_time_s, u_scale, y_scale))
            n_grid = g[-1].shape[0]
            self.lbg += [1.0 / ms_max ** 2] * n_grid
            self.ubg += [np.inf] * n_grid
        p = ca.vertcat(w0, wscale, eps, masks, over_ab)
        f = s + ITAE_WEIGHT * itae_total / len(self.windows)
        x = ca.vertcat(d, s)
        nlp = {"x": x, "p": p, "f": f, "g": ca.vertcat(*g)}
        self._solver = ca.nlpsol("pidnn_margin", "ipopt", nlp, MARGIN_IPOPT)
        self._weights = ca.Function("weights", [d, w0, wscale], [w])
        self.build_time_s = time.perf_counter() - t0

    def masks_from(self, target_k: list[int | None]) -> np.ndarray:
        """The mask parameter: 1 from each window's target sample on (a None target: no samples)."""
        out = []
        for win, k in zip(self.windows, target_k):
            m = np.zeros(win.n_samples)
            if k is not None:
                m[min(k, win.n_samples - 1):] = 1.0
            out.append(m)
        return np.concatenate(out)

    def solve(self, start: np.ndarray, masks: np.ndarray, over_ab: tuple, eps: float,
              margin0: float, trust: float = 0.3, weight_bounds: tuple = (None, None)) -> MarginSolve:
        """One warm solve from ``start`` (nine weights) with ``margin0`` as s's start.

        Raises KeyboardInterrupt if IPOPT stopped because an interrupt reached its callbacks.
        """
        start = np.asarray(start, dtype=float).copy()
        start[3] = -start[2]
        scale = np.maximum(np.abs(start), 0.05)
        lo_w, hi_w = weight_bounds
        lbd = np.full(len(FREE), -trust)
        ubd = np.full(len(FREE), trust)
        for i, j in enumerate(FREE):
            if lo_w is not None and np.isfinite(lo_w[j]):
                lbd[i] = max(lbd[i], (lo_w[j] - start[j]) / scale[j])
            if hi_w is not None and np.isfinite(hi_w[j]):
                ubd[i] = min(ubd[i], (hi_w[j] - start[j]) / scale[j])
        ubd = np.maximum(ubd, lbd)
        p = np.concatenate([start, scale, [eps], masks, over_ab])
        x0 = np.concatenate([np.clip(np.zeros(len(FREE)), lbd, ubd), [max(margin0, 1e-6)]])
        lbx, ubx = np.concatenate([lbd, [0.0]]), np.concatenate([ubd, [np.inf]])
        t0 = time.perf_counter()
        sol = self._solver(x0=x0, p=p, lbx=lbx, ubx=ubx, lbg=self.lbg, ubg=self.ubg)
        stats = self._solver.stats()
        status = str(stats.get("return_status", "unknown"))
        if status in INTERRUPTED:
            raise KeyboardInterrupt(f"IPOPT stopped: {status}")
        x = np.asarray(sol["x"], dtype=float).ravel()
        weights = np.asarray(self._weights(x[:len(FREE)], start, scale), dtype=float).ravel()
        return MarginSolve(weights, float(x[len(FREE)]), float(sol["f"]), int(stats.get("iter_count", 0)), status,
                           time.perf_counter() - t0)
