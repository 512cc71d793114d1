"""Search spaces: the PIDNN's nine weights and the 2-DOF PID's four gains, as the search sees them.

Random candidates around the Kuhn mapping, the maps to and from the unconstrained parameters
the CMA-ES works on, and the clamped 2-DOF PID family (numpy only).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import numpy as np

from servotune.design import cmaes
from servotune.design.kuhn import kuhn_pid
from servotune.design.rules import amigo_pid
from servotune.kernel.model import FopdtModel
from servotune.kernel.pidnn import PidnnController, integral_need, rest_nets

CMA_POPSIZE = 32  # a batch of 32 costs the vectorised loop little more than the textbook 10
CMA_STOP = 0.95  # the CMA-ES stops once every window is inside 95 % of its band from its target on


_PIDNN_FREE = (0, 1, 2, 4, 5, 6, 7, 8)
_PIDNN_FREE_SCALE = 0.01


def pidnn_from_free(x: np.ndarray) -> np.ndarray:
    x = np.atleast_2d(x)
    w = np.empty((x.shape[0], 9))
    w[:, _PIDNN_FREE] = _PIDNN_FREE_SCALE * np.sinh(x)
    w[:, 3] = -w[:, 2]
    return w


def pidnn_to_free(weights: np.ndarray) -> np.ndarray:
    return np.arcsinh(np.asarray(weights, dtype=float)[list(_PIDNN_FREE)] / _PIDNN_FREE_SCALE)


def _cma_search(objective: Callable[[np.ndarray], np.ndarray], to_params: Callable, from_params: Callable,
                starts: Sequence[np.ndarray], generations: int, rng: np.random.Generator,
                sigma0: float = 0.5, popsize: int = CMA_POPSIZE) -> list[tuple[np.ndarray, float, int]]:
    """CMA-ES from each start (in lockstep) on ``objective`` of the parameters; (weights, value,
    evaluations) of each run. All runs stop once one of them is ≤ CMA_STOP (every target met
    with a margin; IPOPT and the polish, which also rank by ITAE, take it from there)."""
    results = cmaes.minimise(lambda x: objective(from_params(x)), [to_params(p) for p in starts], sigma0,
                             generations, rng, popsize=popsize, f_stop=CMA_STOP, stop_all=True)
    return [(from_params(r.x)[0], r.f, r.evaluations) for r in results]


# The clamped 2-DOF PID family: a network that is a linear 2-DOF PID (P and D neurons saturating
# only at the full input span) whose I neuron saturates at (1 + 0.05·|x5|) × what it must hold at
# the most demanding rest point, i.e. the integral clamped just above the largest steady state.
# In 8 weights the CMA-ES rarely finds this corner on the integer-delay plant (one of four batches
# of 32-64 starts); in these 6 parameters 4 and 7 of 16 starts found it with the two seeds tried.
# Parameters, relative to the plant:
# (log Kp·K, b, log(Kp/(Ki·TΣ)), log(Kd/(Kp·TΣ)), c, x5).
_CLAMPED_PID_STARTS = 16
_CLAMPED_PID_PRESEARCH = 4000


def clamped_pid_weights(x: np.ndarray, model: FopdtModel, holds: tuple, limits: tuple,
                         sample_time_s: float) -> np.ndarray:
    x = np.atleast_2d(x)
    span = limits[3] - limits[2]
    kp = np.exp(x[:, 0]) / model.gain
    ki = kp / (model.t_sum_s * np.exp(x[:, 2]))
    kd = kp * model.t_sum_s * np.exp(x[:, 3])
    full = np.full(x.shape[0], span)
    w = _interpretable_to_weights(kp, x[:, 1], full, ki, full, kd, x[:, 4], full, limits, sample_time_s)
    need = np.zeros(x.shape[0])
    cols = w.T
    for r_v, u_v in holds:
        need = np.maximum(need, np.abs(integral_need(cols, rest_nets(cols, r_v, limits[0])[0], u_v / limits[1])))
    o_i = np.maximum(need, 1e-3) * (1.0 + 0.05 * np.abs(x[:, 5]))
    w[:, 2:4] *= (w[:, 7] / o_i)[:, None]  # the same integral gain in the linear region
    w[:, 7] = o_i
    return w


def _clamped_pid_search(viol_fn: Callable, model: FopdtModel, holds: tuple, limits: tuple,
                        sample_time_s: float, generations: int, rng: np.random.Generator):
    """Pre-search and CMA-ES over the clamped 2-DOF PID family: [(weights, value, start value)]
    of the best two distinct runs, and how many loop sets were simulated in all."""
    n = _CLAMPED_PID_PRESEARCH
    x = np.column_stack([np.log(rng.uniform(0.5, 30.0, n)), rng.uniform(0.5, 1.3, n),
                         np.log(rng.uniform(0.02, 4.0, n)), np.log(rng.uniform(0.002, 0.4, n)),
                         rng.uniform(-1.0, 3.0, n), rng.uniform(-1.0, 1.0, n)])
    to_w = lambda p: clamped_pid_weights(p, model, holds, limits, sample_time_s)  # noqa: E731
    v0 = viol_fn(to_w(x))
    order = np.argsort(v0)[:_CLAMPED_PID_STARTS]
    res = cmaes.minimise(lambda p: viol_fn(to_w(p)), [x[i] for i in order], 0.3, generations, rng,
                         popsize=CMA_POPSIZE, f_stop=CMA_STOP, stop_all=True)
    weights = to_w(np.array([r.x for r in res]))
    best = _distinct_best(np.array([r.f for r in res]), weights, 2)
    return ([(weights[j], res[j].f, float(v0[order[j]])) for j in best],
            n + sum(r.evaluations for r in res))


# ---------------------------------------------------------------------------------------------
# Candidate generation around the Kuhn mapping


def kuhn_gains(model: FopdtModel) -> tuple[float, float, float]:
    """Kuhn's T-sum PID "normal" in parallel form (:func:`servotune.design.kuhn.kuhn_pid`).

    Parameters
    ----------
    model : FopdtModel
        The plant.

    Returns
    -------
    tuple of 3 floats
        Kp, Ki [1/s], Kd [s].
    """
    g = kuhn_pid(model)
    return g.kp, g.ki, g.kd


def _interpretable_to_weights(kp, b, sat_p, ki, sat_i, kd, c, sat_d, limits, sample_time_s):
    """Nine weights from PID-like gains and each term's saturation level [V] (see module doc of pidnn)."""
    y_scale, u_scale = limits[0], limits[1]
    g = y_scale / u_scale
    o_p, o_i, o_d = sat_p / u_scale, sat_i / u_scale, sat_d / u_scale
    return np.column_stack([
        kp * b * g / o_p, -kp * g / o_p,
        ki * sample_time_s * g / o_i, -ki * sample_time_s * g / o_i,
        kd / sample_time_s * c * g / o_d, -kd / sample_time_s * g / o_d,
        o_p, o_i, o_d,
    ])


def envelope_starts(model: FopdtModel, sample_time_s: float, limits: tuple) -> np.ndarray:
    """Starts for an envelope design: the AMIGO PID (Åström & Hägglund), a 2-DOF PID fast enough
    for the envelope's small steps, mapped onto the network with its P and I paths spanning twice
    the actuator range (so the I path holds the top speed whatever the set-point weight) and a
    few set-point weights b on P and c on D. Small steps decide b and c; the back-calculation
    anti-windup lets the I path be this wide without winding up on the large steps."""
    g = amigo_pid(model).to_parallel()
    kp, ki, kd = g.kp, g.ki, g.kd
    span = limits[3] - limits[2]
    b, c = (np.array(v) for v in zip(*[(b, c) for b in (0.3, 0.5, 0.7) for c in (0.0, 0.05)]))
    one = np.ones(b.size)
    return _interpretable_to_weights(kp * one, b, 2.0 * span * one, ki * one, 2.0 * span * one, kd * one, c,
                                     span * one, limits, sample_time_s)


def _random_pidnn(model: FopdtModel, n: int, sample_time_s: float, limits: tuple,
                  rng: np.random.Generator, wide: bool = False) -> np.ndarray:
    """``n`` random weight sets (row 0: the Kuhn mapping), log-uniform around PID-like gains.

    Ranges are relative to the plant (K, TΣ) so that the same search serves any model.
    ``wide`` (an envelope design): set-point weights below 1 too, neuron ranges up to twice the
    actuator range, and the :func:`envelope_starts` rows after the Kuhn mapping.
    """
    span = limits[3] - limits[2]
    if wide:
        starts = envelope_starts(model, sample_time_s, limits)
        rest = _random_pidnn(model, n - starts.shape[0], sample_time_s, limits, rng)
        m = rest.shape[0] - 1
        kp = np.exp(rng.uniform(math.log(0.5), math.log(40.0), m)) / abs(model.gain) * np.sign(model.gain)
        ki = kp / (model.t_sum_s * np.exp(rng.uniform(math.log(0.05), math.log(2.0), m)))
        kd = kp * model.t_sum_s * np.exp(rng.uniform(math.log(0.01), math.log(0.4), m))
        sats = np.exp(rng.uniform(math.log(0.25), math.log(2.0), (3, m))) * span
        w = _interpretable_to_weights(kp, rng.uniform(0.2, 1.2, m), sats[0], ki, sats[1], kd,
                                      rng.uniform(-0.1, 0.5, m), sats[2], limits, sample_time_s)
        half = m // 2  # half the narrow space (the paper's designs), half the wide one
        return np.vstack([rest[:1], starts, rest[1:1 + half], w[half:]])

    def lu(lo, hi, size):
        return np.exp(rng.uniform(math.log(lo), math.log(hi), size))

    m = n - 1
    kp = lu(0.5, 40.0, m) / abs(model.gain) * np.sign(model.gain)
    feedforward = rng.uniform(0.0, 1.5, m)  # 1: P term alone holds the nominal set-point
    b = 1.0 + feedforward / (model.gain * kp)
    sat_p = lu(0.05, 1.5, m) * span
    ki = kp / (model.t_sum_s * lu(0.02, 4.0, m))
    sat_i = lu(0.025, 0.75, m) * span
    kd = kp * model.t_sum_s * lu(0.002, 0.4, m)
    c = np.where(rng.uniform(size=m) < 0.8, lu(0.1, 300.0, m), rng.uniform(-1.0, 1.0, m))
    sat_d = lu(0.015, 1.5, m) * span
    w = _interpretable_to_weights(kp, b, sat_p, ki, sat_i, kd, c, sat_d, limits, sample_time_s)
    kuhn = PidnnController.from_pid(*kuhn_gains(model), sample_time_s=sample_time_s, y_scale_v=limits[0],
                                    u_scale_v=limits[1], u_min_v=limits[2], u_max_v=limits[3]).weights
    return np.vstack([kuhn, w])


def _random_pid(model: FopdtModel, n: int, rng: np.random.Generator) -> np.ndarray:
    """``n`` random (Kp, Ki, Kd, b) of the 2-DOF PID, row 0 the Kuhn gains with b = 1."""
    def lu(lo, hi, size):
        return np.exp(rng.uniform(math.log(lo), math.log(hi), size))

    m = n - 1
    kp = lu(0.3, 40.0, m) / model.gain
    ki = kp / (model.t_sum_s * lu(0.02, 4.0, m))
    kd = kp * model.t_sum_s * lu(1e-3, 0.4, m)
    b = 1.0 + rng.uniform(-0.5, 1.5, m) / (model.gain * kp)
    kuhn = np.array([[*kuhn_gains(model), 1.0]])
    return np.vstack([kuhn, np.column_stack([kp, ki, kd, b])])


def random_pid_bc(model: FopdtModel, n: int, sample_time_s: float, rng: np.random.Generator) -> np.ndarray:
    """``n`` random (Kp, Ki, Kd, b, c, Kt, Tf, a) of the envelope's 2-DOF PID.

    Back-calculation at Kt behind a lead-lag set-point filter (Tf, a). Row 0 is the AMIGO PID
    with b = 0.5, c = 0, Kt·Ts = 0.1 and no filter (a = 1); row 1 the feasibility study's point
    of issue 19; the rest are log-uniform around them, wider on the fast side: the envelope's
    0.3 s floor on small steps asks for a loop several times faster than AMIGO's, and the
    set-point weights and filter keep its small steps from overshooting on the slow corners.
    """
    def lu(lo, hi, size):
        return np.exp(rng.uniform(math.log(lo), math.log(hi), size))

    g = amigo_pid(model).to_parallel()
    m = n - 2
    kp = lu(0.5, 15.0, m) / model.gain
    ki = kp / (model.t_sum_s * lu(0.1, 2.0, m))
    kd = kp * model.t_sum_s * lu(3e-3, 0.2, m)
    b = rng.uniform(0.1, 1.0, m)
    c = rng.uniform(0.0, 0.6, m) * (rng.uniform(size=m) < 0.5)
    kt = lu(0.01, 0.5, m) / sample_time_s
    tf = lu(0.01, 0.6, m) * model.t_sum_s
    a = np.where(rng.uniform(size=m) < 0.25, 1.0, rng.uniform(0.0, 2.0, m))
    first = [g.kp, g.ki, g.kd, 0.5, 0.0, 0.1 / sample_time_s, 0.1 * model.t_sum_s, 1.0]
    # The feasibility study's point on the CE110 (Kp 8.40, Ki 49.1 1/s, Kd 0.142 s, b 0.51,
    # c 0.017, Kt·Ts 0.09, no filter), relative to K and TΣ: a start, judged like any other.
    kp_s = 7.95 / model.gain
    study = [kp_s, kp_s / (0.36 * model.t_sum_s), kp_s * 0.0355 * model.t_sum_s, 0.51, 0.017,
             0.09 / sample_time_s, 0.1 * model.t_sum_s, 1.0]
    rows = np.column_stack([kp, ki, kd, b, c, kt, tf, a])
    return np.vstack([np.array([first, study]), rows])[:n]


def pid_bc_from_free(x: np.ndarray) -> np.ndarray:
    """(log Kp, log Ki, log Kd, b, c, log Kt, log Tf, a) -> (Kp, Ki, Kd, b, c, Kt, Tf, a)."""
    x = np.atleast_2d(x)
    return np.column_stack([np.exp(x[:, :3]), x[:, 3:5], np.exp(x[:, 5:7]), x[:, 7]])


def pid_bc_to_free(gains: np.ndarray) -> np.ndarray:
    """Inverse of :func:`pid_bc_from_free` for one parameter vector."""
    g = np.asarray(gains, dtype=float)
    return np.concatenate([np.log(np.abs(g[:3]) + 1e-12), g[3:5], np.log(np.abs(g[5:7]) + 1e-12), g[7:8]])


def _pid_from_free(x: np.ndarray) -> np.ndarray:
    """(log Kp, log Ki, log Kd, b) -> (Kp, Ki, Kd, b): the gains stay positive."""
    x = np.atleast_2d(x)
    return np.column_stack([np.exp(x[:, :3]), x[:, 3]])


def _pid_to_free(gains: np.ndarray) -> np.ndarray:
    g = np.asarray(gains, dtype=float)
    return np.concatenate([np.log(np.abs(g[:3]) + 1e-12), g[3:4]])



def _distinct_best(scores: np.ndarray, candidates: np.ndarray, k: int) -> list[int]:
    """Indices of the ``k`` best candidates, skipping near-duplicates of ones already taken."""
    order = np.argsort(scores)
    picked: list[int] = []
    for i in order:
        if not np.isfinite(scores[i]):
            break
        if all(np.max(np.abs(candidates[i] - candidates[j]) / (np.abs(candidates[j]) + 1e-3)) > 0.2 for j in picked):
            picked.append(int(i))
        if len(picked) == k:
            break
    return picked
