"""The exact (hard-saturation) loops in numpy, vectorised over candidate controllers, and the judgement.

``pidnn_batch`` and ``pid_batch`` run one window for many candidates at once, built from the
kernel's single definitions on arrays over candidates: the PIDNN's forward pass and rest state
(:mod:`servotune.kernel.pidnn`), the PID law (:func:`servotune.kernel.pid.pid_law`), the
saturations (:mod:`servotune.kernel.saturation`) and the plant recursion
(:func:`servotune.kernel.plant.fopdt_next`); the tests check both against the step contract.
``violations`` is the one judgement every stage of the search is held to:
per window, the largest |e| / band from the window's target sample on, overshoot / its target,
and a load segment's |sse| / 0.45 RPM; ≤ 1 exactly when every target is met.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace

import numpy as np

from servotune.design.windows import WindowSpec, can_rest
from servotune.kernel.model import RPM_PER_VOLT
from servotune.kernel.pid import PidState, pid_law, pid_start, setpoint_filter
from servotune.kernel.pidnn import integral_need, pidnn_forward, rest_nets, state_before
from servotune.kernel.plant import delayed_inputs, fopdt_next
from servotune.kernel.saturation import clip

# The judgement's aim for the steady-state error of a load segment (servotune.design.metrics: mean of r − y
# over the last 10 % of the segment), a little under the 0.5 RPM target.
SSE_AIM_V = 0.45 / RPM_PER_VOLT


# Up to this many candidates one loop over all windows beats a loop per window (CMA-ES's
# generations, the polish); above it the arrays are long enough that numpy's per-call cost no
# longer dominates, and the per-window loop is faster (measured: 64 candidates 6.7× faster fused,
# 2000 candidates 2.3× slower).
FUSED_MAX_CANDIDATES = 256


def _tracking(limits: tuple) -> tuple | None:
    """The I neuron's back-calculation of a problem's ``limits`` (a fifth entry beta > 0), or None."""
    if len(limits) < 5 or not limits[4]:
        return None
    return (float(limits[4]), limits[2] / limits[1], limits[3] / limits[1])


def pidnn_batch(weights: np.ndarray, win: WindowSpec, limits: tuple, n_samples: int | None = None):
    """y, u (n_cand, N) of the PIDNN loop over one window, and which candidates can rest at its start.

    The kernel's forward pass and plant recursion, as ``PidnnController.step`` +
    ``servotune.kernel.plant.step`` run them (the tests check it).
    """
    y_scale, u_scale, u_min, u_max = limits[:4]
    tracking = _tracking(limits)
    w = np.asarray(weights, dtype=float)
    cols = np.ascontiguousarray(w.T)  # cols[j]: weight j of every candidate
    n_cand = w.shape[0]
    ev = win.event
    n = win.n_samples if n_samples is None else n_samples
    plant = win.plant
    u_in0 = ev.r0_v / win.gain
    r1_n = ev.r1_v / y_scale
    with np.errstate(divide="ignore", invalid="ignore"):
        nets = rest_nets(cols, ev.r0_v, y_scale)
        z = integral_need(cols, nets[0], (u_in0 - ev.load0_v) / u_scale) / cols[7]
    feasible = np.abs(z) <= 1.0
    x_i, net_d_prev = state_before(nets, np.where(feasible, z, 0.0))
    y = np.full(n_cand, ev.r0_v)
    hist = [np.full(n_cand, u_in0) for _ in range(plant.buffer_length)]
    y_out = np.empty((n_cand, n))
    u_out = np.empty((n_cand, n))
    for k in range(n):
        y_out[:, k] = y
        net, hidden, v = pidnn_forward(cols, r1_n, y / y_scale, x_i, net_d_prev, tracking=tracking)
        x_i, net_d_prev = hidden[1], net[2]
        u = clip(u_scale * v, u_min, u_max)
        u_out[:, k] = u
        hist = hist[1:] + [u + ev.load1_v]
        y = fopdt_next(plant.a, plant.b_new, plant.b_old, y, *delayed_inputs(hist, plant.delay_samples))
    return y_out, u_out, feasible


def pid_batch(gains: np.ndarray, win: WindowSpec, limits: tuple, sample_time_s: float):
    """y, u of the 2-DOF PID over one window, and which candidates can rest at its start: the
    one-window case of :func:`pid_batch_many`.

    Rows of ``gains`` are (Kp, Ki, Kd, b): c = 0 and conditional integration (the comparison
    family); or (Kp, Ki, Kd, b, c, Kt, Tf, a): back-calculation at Kt [1/s] behind the lead-lag
    set-point filter (Tf [s], a) (the envelope family, :data:`servotune.design.search.PID_BC_SPACE`).
    """
    return pid_batch_many(gains, [win], limits, sample_time_s)[0]


def pid_batch_many(gains: np.ndarray, windows: Sequence[WindowSpec], limits: tuple, sample_time_s: float,
                   chunk_rows: int = 200_000) -> list:
    """The kernel's PID law (``pid_law``) over candidates and many windows at once: the (window,
    candidate) pairs are the rows of one loop of max(n_samples) steps, each row with its own
    plant, delay and step (the per-step cost of numpy is the call, not the row: one loop instead
    of one per window). Rows of ``gains`` as :func:`pid_batch`.

    Returns, per window, (y, u, feasible): outputs and commands (n_cand, n_samples) and which
    candidates can rest at the window's start (the integral's clamp may leave it short).
    """
    _, _, u_min, u_max = limits[:4]
    g = np.asarray(gains, dtype=float)
    n_cand, n_win = g.shape[0], len(windows)
    # Rows grouped by the plant's whole-sample delay, so each group reads its delayed inputs as a
    # slice of the ring buffer (a gather per sample costs more than the loop it saves).
    order = sorted(range(n_win), key=lambda j: windows[j].plant.delay_samples)
    if order != list(range(n_win)):
        done = pid_batch_many(g, [windows[j] for j in order], limits, sample_time_s, chunk_rows)
        back_to = {j: i for i, j in enumerate(order)}
        return [done[back_to[j]] for j in range(n_win)]
    per_chunk = max(1, chunk_rows // max(1, n_win))
    if n_cand > per_chunk:  # bounded memory: y is (rows, samples)
        parts = [pid_batch_many(g[i:i + per_chunk], windows, limits, sample_time_s, chunk_rows)
                 for i in range(0, n_cand, per_chunk)]
        return [(np.vstack([p[j][0] for p in parts]), np.vstack([p[j][1] for p in parts]),
                 np.concatenate([p[j][2] for p in parts])) for j in range(n_win)]
    col = lambda k: np.tile(g[:, k], n_win)  # noqa: E731 (row = window-major, candidate-minor)
    per_win = lambda f: np.repeat(np.array([f(w) for w in windows], dtype=float), n_cand)  # noqa: E731
    kp, ki, kd, b = col(0), col(1), col(2), col(3)
    back = g.shape[1] >= 6
    c, kt = (col(4), col(5)) if back else (0.0, 0.0)
    filtered = g.shape[1] >= 8
    tf, lead = (col(6), col(7)) if filtered else (0.0, 1.0)
    scheme = "back-calculation" if back else "conditional"
    a, b_new, b_old = (per_win(lambda w, k=k: getattr(w.plant, k)) for k in ("a", "b_new", "b_old"))
    d = per_win(lambda w: w.plant.delay_samples).astype(int)
    r0, r1 = per_win(lambda w: w.event.r0_v), per_win(lambda w: w.event.r1_v)
    load0, load1 = per_win(lambda w: w.event.load0_v), per_win(lambda w: w.event.load1_v)
    u_in0 = r0 / per_win(lambda w: w.gain)
    u0 = u_in0 - load0
    state = pid_start(kp, ki, b, c, sample_time_s, u_min, u_max, scheme, r0, r0, u0)
    feasible = np.abs(u0 - kp * (b - 1.0) * r0 - state.integral_v) < 1e-9
    n = max(w.n_samples for w in windows)
    h = int(d.max()) + 2
    groups = [(int(dv), slice(int(np.searchsorted(d, dv)), int(np.searchsorted(d, dv, side="right"))))
              for dv in np.unique(d)]
    buf = np.tile(u_in0, (h, 1))  # ring buffer of the plant's inputs; the newest at ``head``
    head = 0
    y = r0.copy()
    lag = r0.copy()
    y_out = np.empty((r0.size, n))
    u_out = np.empty((r0.size, n))
    for k in range(n):
        y_out[:, k] = y
        r = r1
        if filtered:
            lag, r = setpoint_filter(tf, lead, sample_time_s, lag, r1)
        u, integral, e_d, d_term = pid_law(kp, ki, kd, b, c, sample_time_s, 0.0, u_min, u_max, scheme, state, r, y,
                                           tracking_gain_per_s=kt)
        state = PidState(integral, e_d, d_term)
        u_out[:, k] = u
        head = (head + 1) % h
        buf[head] = u + load1
        y_next = np.empty_like(y)
        for dv, sl in groups:
            y_next[sl] = fopdt_next(a[sl], b_new[sl], b_old[sl], y[sl], buf[(head - dv) % h, sl],
                                    buf[(head - dv - 1) % h, sl])
        y = y_next
    out = []
    for j, w in enumerate(windows):
        sl = slice(j * n_cand, (j + 1) * n_cand)
        out.append((y_out[sl, :w.n_samples], u_out[sl, :w.n_samples], feasible[sl]))
    return out


def window_score(y: np.ndarray, feasible: np.ndarray, win: WindowSpec,
                  sample_time_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Settling time [samples] into the 2 % band (inf if not settled by the end), overshoot, ITAE."""
    ev = win.event
    e = (ev.r1_v - y) / win.scale_v
    outside = np.abs(e) > win.band * (1.0 + 1e-12)
    n = y.shape[1]
    last_out = np.where(outside.any(axis=1), n - np.argmax(outside[:, ::-1], axis=1), 0)
    # Not settled by the window's end: past the end by how far the last samples still are from
    # the band (finite, so that the polish can climb out of it); cannot rest at the start: inf.
    tail = np.max(np.abs(e[:, -max(1, n // 10):]), axis=1) / win.band
    settle = np.where(outside[:, -1], n * (1.0 + tail), last_out.astype(float))
    settle = np.where(feasible, settle, np.inf)
    if ev.r0_v != ev.r1_v:
        direction = 1.0 if ev.r1_v > ev.r0_v else -1.0
        over = np.maximum(0.0, np.max(direction * (y - ev.r1_v), axis=1)) / win.scale_v
    else:
        over = np.zeros(y.shape[0])
    itae = np.sum(np.arange(n) * sample_time_s * np.abs(e), axis=1) * sample_time_s
    return settle, over, itae


def _tail_error_v(y: np.ndarray, win: WindowSpec) -> np.ndarray:
    """|mean of r − y| over the last 10 % of ``y`` [V], as servotune.design.metrics measures sse
    (``y`` must span the whole segment for this to be the segment's sse)."""
    n_tail = max(1, int(math.ceil(0.1 * y.shape[1])))
    return np.abs(np.mean(win.event.r1_v - y[:, -n_tail:], axis=1))


@dataclass(frozen=True)
class Judged:
    """The judgement of a batch of candidates, each field one entry per candidate.

    ``margin`` ≤ 1 exactly when every window meets its target (see the module docstring);
    ``per_window`` the (candidates, windows) margins; ``settle_k`` the sample each window settles
    at (inf: not settled in the window, or cannot rest at its start); ``itae`` summed over windows.
    """

    margin: np.ndarray
    per_window: np.ndarray
    settle_k: np.ndarray
    itae: np.ndarray
    other: np.ndarray  # (candidates, windows): overshoot / target and |sse| / aim, the non-settling parts


def judge(batch: Callable, candidates: np.ndarray, windows, holds: tuple, limits: tuple,
          sample_time_s: float = 0.01, sse_all: bool = False, many: Callable | None = None) -> Judged:
    """The exact-loop judgement of ``candidates`` on ``windows`` (hard saturations everywhere).

    A window's sse run (``sse_samples`` > 0) is long, so it is done only for candidates whose
    margin is already < 1.5 (``sse_all``: for every candidate); the others are out of the running.
    ``many`` (candidates, windows) -> per window what ``batch`` gives, all windows in one loop
    (:func:`pid_batch_many`); None: ``batch`` window by window.
    """
    fused = many(candidates, list(windows)) if many is not None and len(candidates) <= FUSED_MAX_CANDIDATES else None
    n = candidates.shape[0]
    per = np.zeros((n, len(windows)))
    settle = np.zeros((n, len(windows)))
    other = np.zeros((n, len(windows)))
    itae = np.zeros(n)
    for j, win in enumerate(windows):
        y, _, feasible = fused[j] if fused is not None else batch(candidates, win)
        excess = np.abs(win.event.r1_v - y) / (win.scale_v * win.band)
        start = win.target_k if win.target_k is not None else y.shape[1] - 1
        v = np.max(excess[:, min(start, y.shape[1] - 1):], axis=1)
        if win.overshoot_target is not None:
            direction = 1.0 if win.event.r1_v > win.event.r0_v else -1.0
            over = np.maximum(0.0, np.max(direction * (y - win.event.r1_v), axis=1)) / win.scale_v
            v = np.maximum(v, over / win.overshoot_target)
            other[:, j] = over / win.overshoot_target
        if win.tail_band > 0.0:
            tail = np.max(np.abs(win.event.r1_v - y[:, win.tail_k:]), axis=1) / (win.scale_v * win.tail_band)
            v = np.maximum(v, tail)
            other[:, j] = np.maximum(other[:, j], tail)
        per[:, j] = np.where(feasible, v, 1e3)
        outside = excess > 1.0 + 1e-12
        last_out = np.where(outside.any(axis=1), y.shape[1] - np.argmax(outside[:, ::-1], axis=1), 0)
        settle[:, j] = np.where(feasible & ~outside[:, -1], last_out, np.inf)
        itae += np.sum(np.arange(y.shape[1]) * sample_time_s * excess * win.band, axis=1) * sample_time_s
    alive = np.arange(n) if sse_all else np.flatnonzero(np.max(per, axis=1) < 1.5)
    for j, win in enumerate(windows):
        if win.sse_samples and alive.size:
            y_long, _, _ = batch(candidates[alive], replace(win, n_samples=win.sse_samples))
            sse = _tail_error_v(y_long, win) / SSE_AIM_V
            per[alive, j] = np.maximum(per[alive, j], sse)
            other[alive, j] = np.maximum(other[alive, j], sse)
    per = np.where(np.isfinite(per), per, 1e3)
    rest = can_rest(candidates, holds, limits)
    per = np.where(rest[:, None], per, 1e3)
    settle = np.where(rest[:, None], settle, np.inf)
    other = np.where(np.isfinite(other), other, 1e3)
    return Judged(np.max(per, axis=1), per, settle, itae, other)


def violations(batch: Callable, candidates: np.ndarray, windows: list[WindowSpec], holds: tuple = (),
                limits: tuple = (10.0, 10.0, -10.0, 10.0), per_window: bool = False) -> np.ndarray:
    """The margin of :func:`judge` alone (``per_window``: the (candidates, windows) array, the
    sse run then for every candidate)."""
    j = judge(batch, candidates, windows, holds, limits, sse_all=per_window)
    return j.per_window if per_window else j.margin
