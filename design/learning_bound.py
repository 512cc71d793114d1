"""The reachable set of a learning PIDNN: the least last-repetition IAE any fixed 9-weight network reaches.

Why. A learning rule that settles to fixed weights inside its guard rails ends, on a repeated
profile, as *some* fixed network inside the guard box. So the least IAE of the last repetition
over every fixed network in the box bounds what any such rule can reach, whatever its gradient,
rate or model. ``bench/learning_bound.py`` runs it on the corner plants; ``bench/learning.py``'s
targets rest on it. :func:`iae_floor` bounds every controller: the least IAE of any held input.

What is minimised. The repeated profile of :func:`repeated_profile` (0 → 200 RPM, then
200 → 400 → 200 RPM in every 15 s repetition) without noise, and its IAE (Σ|r − y|·Ts over the last
repetition). For fixed weights every repetition after the first is the same: the loop is periodic
once the 0 → 200 RPM step has settled. Hence the NLP simulates only the first step and one
repetition, 0 → 200 (5 s), 200 → 400 (5 s), 400 → 200 (10 s), and takes the IAE from t = 5 s on;
:meth:`LearningBoundNlp.nlp_iae` against :func:`exact_iae` checks this numerically.

How. The design NLP's one-sample closed loop (:func:`servotune.design.reachability.closed_loop_step`:
the kernel's forward pass, the actuator clip and the exact ZOH plant recursion) unrolled by
``mapaccum``; |e| is smoothed as sqrt(e² + δ²) and the saturations by ε, and IPOPT solves a
continuation (ε, δ) → (1e-7, 1e-5 V) from each start, warm-starting each stage from the last. The
variables are the 8 free weights (the I row tied, w_yI = −w_rI, as the learning rules keep it) in
coordinates relative to the design, w = w0 + scale·d. IPOPT finds local minima: the least over
many starts is evidence, not a certificate. Every answer is judged on the exact hard-saturation
loop by :func:`servotune.kernel.simulate.simulate_closed_loop` over 5 repetitions.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from servotune.design.metrics import segment_metrics
from servotune.design.reachability import CONVERGED, N_WEIGHTS, affine_outputs, closed_loop_step
from servotune.kernel.model import PAPER_MODEL, FopdtModel
from servotune.kernel.pidnn import PidnnController
from servotune.kernel.plant import discretise
from servotune.kernel.scenarios import Scenario
from servotune.kernel.simulate import ClosedLoopResponse, simulate_closed_loop

if TYPE_CHECKING:  # CasADi is imported where the NLP is built
    import casadi as ca

__all__ = ["BENCH_REPS", "CONTINUATION", "FREE", "REP_S", "TS", "LearningBoundNlp", "StartResult", "at_faces",
           "corner_plants", "exact_iae", "iae_floor", "last_repetition", "repeated_profile", "solve_from"]

TS = 0.01
REP_S = 15.0
BENCH_REPS = 5
WEIGHT_NAMES = ("w_rP", "w_yP", "w_rI", "w_yI", "w_rD", "w_yD", "w_P", "w_I", "w_D")
FREE = (0, 1, 2, 4, 5, 6, 7, 8)  # w_yI = −w_rI
# (ε of the saturations, δ of |e|): wide first, so that gradients pass saturated neurons and the
# kinks of |e|; the last stage is close to the hard loop (IPOPT may stop there at its iteration
# limit in a flat valley: the status says so, and every stage's answer is judged on the hard loop).
CONTINUATION = ((1e-3, 1e-3), (1e-4, 3e-4), (1e-5, 1e-4), (1e-7, 1e-5))
_IPOPT: dict[str, bool | int | float | str] = {
    "ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes", "ipopt.tol": 1e-8, "ipopt.acceptable_tol": 1e-5,
    "ipopt.max_iter": 600, "ipopt.hessian_approximation": "exact", "ipopt.mu_strategy": "adaptive", "expand": True}
_N_FIRST = int(round(5.0 / TS))  # the 0 → 200 RPM step, before the repetition the IAE is taken over
_N_REP = int(round(REP_S / TS))


def corner_plants(model: FopdtModel = PAPER_MODEL) -> list[tuple[str, FopdtModel]]:
    """The 8 corners of K ±20 %, T ±20 %, L ±30 % around ``model``, each with its name.

    Parameters
    ----------
    model : FopdtModel
        The centre (the paper's model).

    Returns
    -------
    list of (str, FopdtModel)
        ``"K-20% T-20% L-30%"`` … in the order K, T, L (minus before plus).
    """
    out = []
    for a, b, c in itertools.product((0.8, 1.2), (0.8, 1.2), (0.7, 1.3)):
        name = f"K{a - 1:+.0%} T{b - 1:+.0%} L{c - 1:+.0%}"
        out.append((name, FopdtModel(model.gain * a, model.time_constant_s * b, model.dead_time_s * c)))
    return out


def repeated_profile(reps: int) -> Scenario:
    """0 → 200 RPM, then (200 → 400 at +5 s, 400 → 200 at +10 s) in every 15 s repetition.

    Parameters
    ----------
    reps : int
        Repetitions after the first step (the scenario lasts 15 s per repetition).

    Returns
    -------
    Scenario
    """
    changes = [(0.0, 200.0)]
    for i in range(reps):
        changes += [(REP_S * i + 5.0, 400.0), (REP_S * i + 10.0, 200.0)]
    return Scenario(f"profile-x{reps}", REP_S * reps, tuple(changes))


def last_repetition(res: ClosedLoopResponse, plant: FopdtModel) -> tuple[float, float | None]:
    """(IAE [V·s], worst settling ratio of its two steps) of the last 15 s repetition of ``res``.

    Parameters
    ----------
    res : ClosedLoopResponse
        A single-plant simulation of :func:`repeated_profile` (``t_s``, ``r_v``, ``y_v``, ``u_v``).
    plant : FopdtModel
        The plant it ran on (for the settling ratios' limit).

    Returns
    -------
    iae : float
        Σ|r − y|·Ts over the last repetition [V·s].
    worst_ratio : float or None
        The worse settling ratio of its two steps; None if one never settled.
    """
    n_rep = int(round(REP_S / TS))
    sel = slice(res.t_s.size - n_rep, res.t_s.size)
    t = res.t_s[sel] - res.t_s[sel][0]
    e = res.r_v[sel] - res.y_v[sel]
    iae = float(np.sum(np.abs(e)) * TS)
    # The last repetition holds 200 RPM for 5 s, then the two steps; judge the steps only.
    sc = Scenario("rep", REP_S, ((5.0, 400.0), (10.0, 200.0)))
    metrics = segment_metrics(t, res.r_v[sel], res.y_v[sel], res.u_v[sel], sc, plant)
    ratios = [m.settling_ratio for m in metrics if m.to_rpm != 0.0 and m.from_rpm != 0.0]
    settled = [r for r in ratios if r is not None]
    worst = max(settled) if settled and len(settled) == len(ratios) else None
    return iae, worst


def iae_floor(plant: FopdtModel, from_v: float, to_v: float, horizon_s: float = 1.5) -> float:
    """Least IAE [V·s] of any held input in ±10 V for the step from_v → to_v (from rest there).

    A linear program over the inputs (the sampled output is affine in them, exactly:
    :func:`servotune.design.reachability.affine_outputs`): what a controller that knows the plant
    and the step in advance could reach; no feedback controller does better.

    Parameters
    ----------
    plant : FopdtModel
        The plant.
    from_v, to_v : float
        The step's start and end [V].
    horizon_s : float
        The IAE's horizon [s].

    Returns
    -------
    float
    """
    from scipy.optimize import linprog  # scipy only for this bound

    n = int(round(horizon_s / TS))
    a_mat, c = affine_outputs(plant, TS, from_v, n)
    a_mat, c = a_mat[:n], c[:n]
    eye = np.eye(n)
    res = linprog(np.concatenate([np.zeros(n), np.ones(n)]),
                  A_ub=np.block([[a_mat, -eye], [-a_mat, -eye]]),
                  b_ub=np.concatenate([to_v - c, c - to_v]),
                  bounds=[(-10.0, 10.0)] * n + [(0.0, None)] * n, method="highs")
    return float(res.fun) * TS


def _reference_v() -> np.ndarray:
    """r of the simulated stretch: 0 → 200 RPM at 0 s, 400 at 5 s, 200 at 10 s, to 20 s [V]."""
    return np.concatenate([np.full(_N_FIRST, 1.0), np.full(_N_FIRST, 2.0), np.full(2 * _N_FIRST, 1.0)])


@dataclass(frozen=True)
class LearningBoundNlp:
    """The NLP for one whole-sample delay: plant, design weights and box are parameters.

    Build it with :meth:`build`; ``solver`` is the IPOPT ``casadi.Function`` over the free
    relative weights d, ``iae`` the smoothed IAE of the repetition as a function of the nine weights.
    """

    solver: ca.Function
    iae: ca.Function  # (w, eps, delta, plant) -> smoothed IAE of the repetition [V·s]
    delay_samples: int

    @classmethod
    def build(cls, delay_samples: int, network: PidnnController) -> LearningBoundNlp:
        """Unroll the loop (``mapaccum`` of the one-sample step) and build the IPOPT solver.

        Parameters
        ----------
        delay_samples : int
            The plants' whole-sample delay d (one NLP serves every plant with that d).
        network : PidnnController
            The design: its scaling and actuator range (its weights are a parameter).

        Returns
        -------
        LearningBoundNlp
        """
        import casadi as ca  # CasADi only for the NLP

        n = _N_FIRST + _N_REP
        loop = closed_loop_step(delay_samples).mapaccum("loop", n)
        d = ca.MX.sym("d", len(FREE))
        w0 = ca.MX.sym("w0", N_WEIGHTS)
        scale = ca.MX.sym("scale", N_WEIGHTS)
        eps = ca.MX.sym("eps")
        delta = ca.MX.sym("delta")
        plant = ca.MX.sym("plant", 3)
        parts: list[ca.MX] = []
        for j in range(N_WEIGHTS):
            parts.append(-parts[2] if j == 3 else w0[j] + scale[j] * d[FREE.index(j)])
        w = ca.vertcat(*parts)
        limits = ca.DM([network.y_scale_v, network.u_scale_v, network.u_min_v, network.u_max_v])
        r = _reference_v()
        # From rest: y = 0, no past input, the I neuron and D neuron's memory at 0.
        x0 = ca.DM.zeros(delay_samples + 2 + 3)
        _, y, _ = loop(x0, ca.DM(r).T, ca.DM.zeros(1, n), w, plant, limits, eps)
        e = r[_N_FIRST:] - y[_N_FIRST:].T
        iae = ca.sum1(ca.sqrt(e ** 2 + delta ** 2) - delta) * TS
        p = ca.vertcat(w0, scale, eps, delta, plant)
        nlp: dict[str, Any] = {"x": d, "p": p, "f": iae}  # MX: the stubs know only SX here
        solver = ca.nlpsol(f"learning_bound_d{delay_samples}", "ipopt", nlp, _IPOPT)
        wsym = ca.MX.sym("w", N_WEIGHTS)
        _, yw, _ = loop(x0, ca.DM(r).T, ca.DM.zeros(1, n), wsym, plant, limits, eps)
        ew = r[_N_FIRST:] - yw[_N_FIRST:].T
        iae_f = ca.Function("iae", [wsym, eps, delta, plant], [ca.sum1(ca.sqrt(ew ** 2 + delta ** 2) - delta) * TS])
        return cls(solver, iae_f, delay_samples)

    def nlp_iae(self, weights: np.ndarray, plant: FopdtModel, eps: float = 0.0, delta: float = 0.0) -> float:
        """The NLP's own IAE of the repetition for ``weights`` (ε = δ = 0: the hard loop) [V·s].

        Parameters
        ----------
        weights : numpy.ndarray
            The nine weights.
        plant : FopdtModel
            A plant with this NLP's whole-sample delay.
        eps, delta : float
            The smoothing of the saturations and of |e|.

        Returns
        -------
        float
        """
        p = discretise(plant, TS)
        if p.delay_samples != self.delay_samples:
            raise ValueError(f"plant has {p.delay_samples} whole samples of delay, the NLP {self.delay_samples}")
        return float(self.iae(np.asarray(weights, dtype=float), eps, delta, [p.a, p.b_new, p.b_old]))


def exact_iae(network: PidnnController, weights: np.ndarray, plant: FopdtModel, reps: int = BENCH_REPS) -> float:
    """Last-repetition IAE [V·s] of fixed ``weights`` on the hard-saturation loop, noise-free.

    Parameters
    ----------
    network : PidnnController
        The design whose weights are replaced.
    weights : numpy.ndarray
        The nine weights.
    plant : FopdtModel
        The plant.
    reps : int
        Repetitions simulated (the IAE is the last one's).

    Returns
    -------
    float
    """
    res = simulate_closed_loop(network.with_weights(weights), plant, repeated_profile(reps))
    return last_repetition(res, plant)[0]


@dataclass(frozen=True)
class StartResult:
    """One start's answer: the weights of its best stage on the exact loop, every stage's status."""

    weights: np.ndarray
    statuses: tuple[str, ...]
    converged: bool
    iae_exact: float


def solve_from(nlp: LearningBoundNlp, network: PidnnController, plant: FopdtModel, start: np.ndarray,
               scale: np.ndarray, lbd: np.ndarray, ubd: np.ndarray) -> StartResult:
    """The continuation from ``start`` (nine weights) inside lbd ≤ d ≤ ubd.

    Parameters
    ----------
    nlp : LearningBoundNlp
        Built for ``plant``'s whole-sample delay.
    network : PidnnController
        The design: w = w0 + scale·d around its weights w0.
    plant : FopdtModel
        The plant.
    start : numpy.ndarray
        The start's nine weights.
    scale : numpy.ndarray
        The relative coordinates' scale per weight (the learning rule's: max(|w0|, floor)).
    lbd, ubd : numpy.ndarray
        The box of the eight free relative weights (:data:`FREE`).

    Returns
    -------
    StartResult
        The stage whose weights have the least exact IAE (the smoothing of the earlier stages
        moves their optimum a little, so the last stage is not always the best on the hard loop).
    """
    w0 = network.weights
    p_plant = discretise(plant, TS)
    d = np.clip(((np.asarray(start) - w0) / scale)[list(FREE)], lbd, ubd)
    statuses = []
    best: tuple[float, np.ndarray] | None = None
    for eps, delta in CONTINUATION:
        p = np.concatenate([w0, scale, [eps, delta], [p_plant.a, p_plant.b_new, p_plant.b_old]])
        sol = nlp.solver(x0=d, p=p, lbx=lbd, ubx=ubd)
        statuses.append(str(nlp.solver.stats()["return_status"]))
        d = np.asarray(sol["x"], dtype=float).ravel()
        w = w0 + scale * np.insert(d, 3, -d[2])  # d has no entry for w_yI
        w[3] = -w[2]
        iae = exact_iae(network, w, plant)
        if best is None or iae < best[0]:
            best = (iae, w)
    if best is None:
        raise ValueError("CONTINUATION is empty")
    return StartResult(best[1], tuple(statuses), statuses[-1] in CONVERGED, best[0])


def at_faces(weights: np.ndarray, w0: np.ndarray, lo_w: np.ndarray, hi_w: np.ndarray) -> str:
    """The weights of ``weights`` at a face of the box [lo_w, hi_w] (relative tolerance 1e-4).

    Parameters
    ----------
    weights, w0 : numpy.ndarray
        The answer and the design (for the tolerance's scale).
    lo_w, hi_w : numpy.ndarray
        The box.

    Returns
    -------
    str
        ``"w_I hi, w_rI lo"`` …, or ``"interior"``.
    """
    scale = np.maximum(np.abs(w0), 1e-3)
    out = []
    for j in FREE:
        if weights[j] - lo_w[j] <= 1e-4 * scale[j]:
            out.append(f"{WEIGHT_NAMES[j]} lo")
        elif hi_w[j] - weights[j] <= 1e-4 * scale[j]:
            out.append(f"{WEIGHT_NAMES[j]} hi")
    return ", ".join(out) if out else "interior"
