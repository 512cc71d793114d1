"""The reachable set of a learning PIDNN: the least last-repetition IAE any fixed 9-weight network reaches.

Run from the repository root::

    python3 bench/learning_bound.py                 # the 8 corner plants, 4 starts each
    python3 bench/learning_bound.py --quick --starts 2   # 4 plants, for a first look
    python3 bench/learning_bound.py --plant 1.1352,0.354,0.04225   # one plant (K, T, L)

Why. A learning rule that settles to fixed weights inside its guard rails ends, on a repeated
profile, as *some* fixed network inside the guard box. So the least IAE of the last repetition
over every fixed network in the box bounds what any such rule can reach, whatever its gradient,
rate or model. The issue's target (>= 30 % below frozen) is unreachable inside the guard rails
on a plant where this least IAE / frozen is above 0.70. The same least IAE with the weights free
(``servotune.design.search``'s WEIGHT_LO … WEIGHT_HI) says whether a wider box would help.
``bench/learning.py``'s LP floor (any held input in ±10 V) bounds every controller.

What is minimised. The bench's profile (``bench/learning.py``'s ``repeated_profile``) without
noise, and its IAE (Σ|r − y|·Ts over the last 15 s repetition). For fixed weights every repetition
after the first is the same: the loop is periodic once the 0 → 200 RPM step has settled, so the
state 5 s after a step to 200 RPM repeats. Hence the NLP simulates only the first step and one
repetition, 0 → 200 (5 s), 200 → 400 (5 s), 400 → 200 (10 s), and takes the IAE from t = 5 s on
(the 5 s hold that opens a repetition is the end of the previous repetition's down step). Each
run checks this numerically: the NLP's own loop at hard saturations against
``simulate_closed_loop`` over 5 repetitions (column "chk").

How. The closed loop is the design NLP's (``servotune.design._casadi``'s one-sample step: the
kernel's ``pidnn_forward``, the actuator clip and the exact ZOH plant recursion) unrolled by
``mapaccum``; |e| is smoothed as sqrt(e² + δ²) and the saturations by ε, and IPOPT solves a
continuation (ε, δ) → (1e-7, 1e-5 V) from each start, warm-starting each stage from the last. The
variables are the 8 free weights (the I row tied, w_yI = −w_rI, as the learning rules keep it) in
coordinates relative to the design, w = w0 + max(|w0|, 1e-3)·d. Box (a) is the learning guard
box, |d| <= 0.5 (``LearningSettings`` defaults); (b) the design's weight bounds. Starts: the
frozen weights, the weights the Gauss–Newton rule of ``servotune.runtime.learning`` ends with
after ``--learned-reps`` noise-free repetitions through the true plant (so the bound is at least
as good as what the rule found), seeded uniform draws in box (a), and for (b) box (a)'s best answer.
IPOPT finds local minima: the printed minimum is the least over these starts, not a certificate
of the global one.
Every answer is re-simulated on the exact hard-saturation loop by ``simulate_closed_loop``
over 5 repetitions: that IAE, not the NLP's, is the one printed.

Printed per plant and box: frozen IAE [V·s] (no noise), least exact IAE / frozen over converged
starts, the starts that converged of those run, IPOPT's statuses, the weights at a box face of
the best answer (``lo``/``hi`` and the weight's name), and the LP floor / frozen; below, the exact
IAE along the segment from the rule's learned weights to box (a)'s best answer (flat then
falling: the rule stopped in another local minimum).
"""

from __future__ import annotations

import argparse
import sys
import time
from collections import Counter
from dataclasses import dataclass

import casadi as ca
import numpy as np
from learning import REP_S, TS, corner_plants, iae_floor, last_repetition, repeated_profile

from servotune.design.optimise import optimise_pidnn
from servotune.design.reachability import CONVERGED, N_WEIGHTS, closed_loop_step
from servotune.design.search import WEIGHT_HI, WEIGHT_LO
from servotune.kernel.model import PAPER_MODEL, FopdtModel
from servotune.kernel.pidnn import PidnnController
from servotune.kernel.plant import delayed_inputs, discretise, fopdt_next
from servotune.kernel.simulate import simulate_closed_loop
from servotune.runtime.controllers import LearningSettings
from servotune.runtime.learning import ModelLearningPidnn

NAMES = ("w_rP", "w_yP", "w_rI", "w_yI", "w_rD", "w_yD", "w_P", "w_I", "w_D")
FREE = (0, 1, 2, 4, 5, 6, 7, 8)  # w_yI = −w_rI
# (ε of the saturations, δ of |e|): wide first, so that gradients pass saturated neurons and the
# kinks of |e|; the last stage is close to the hard loop (IPOPT may stop there at its iteration
# limit in a flat valley: the status says so, and every stage's answer is judged on the hard loop).
CONTINUATION = ((1e-3, 1e-3), (1e-4, 3e-4), (1e-5, 1e-4), (1e-7, 1e-5))
IPOPT = {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes", "ipopt.tol": 1e-8,
         "ipopt.acceptable_tol": 1e-5, "ipopt.max_iter": 600, "ipopt.hessian_approximation": "exact",
         "ipopt.mu_strategy": "adaptive", "expand": True}
N_FIRST = int(round(5.0 / TS))  # the 0 → 200 RPM step, before the repetition the IAE is taken over
N_REP = int(round(REP_S / TS))
BENCH_REPS = 5


def reference_v() -> np.ndarray:
    """r of the simulated stretch: 0 → 200 RPM at 0 s, 400 at 5 s, 200 at 10 s, to 20 s [V]."""
    return np.concatenate([np.full(N_FIRST, 1.0), np.full(N_FIRST, 2.0), np.full(2 * N_FIRST, 1.0)])


@dataclass(frozen=True)
class BoundNlp:
    """The NLP for one whole-sample delay: plant, design weights and box are parameters."""

    solver: ca.Function
    iae: ca.Function  # (w, eps, delta, plant) -> smoothed IAE of the repetition [V·s]
    delay_samples: int


def build_nlp(delay_samples: int, network: PidnnController) -> BoundNlp:
    """Unroll the loop (``mapaccum`` of the design NLP's one-sample step) and build the IPOPT solver."""
    step = closed_loop_step(delay_samples)
    n = N_FIRST + N_REP
    loop = step.mapaccum("loop", n)
    d = ca.MX.sym("d", len(FREE))
    w0 = ca.MX.sym("w0", N_WEIGHTS)
    scale = ca.MX.sym("scale", N_WEIGHTS)
    eps = ca.MX.sym("eps")
    delta = ca.MX.sym("delta")
    plant = ca.MX.sym("plant", 3)
    parts = []
    for j in range(N_WEIGHTS):
        parts.append(-parts[2] if j == 3 else w0[j] + scale[j] * d[FREE.index(j)])
    w = ca.vertcat(*parts)
    limits = ca.DM([network.y_scale_v, network.u_scale_v, network.u_min_v, network.u_max_v])
    r = reference_v()
    # From rest: y = 0, no past input, the I neuron and D neuron's memory at 0.
    x0 = ca.DM.zeros(delay_samples + 2 + 3)
    _, y, _ = loop(x0, ca.DM(r).T, ca.DM.zeros(1, n), w, plant, limits, eps)
    e = r[N_FIRST:] - y[N_FIRST:].T
    iae = ca.sum1(ca.sqrt(e ** 2 + delta ** 2) - delta) * TS
    p = ca.vertcat(w0, scale, eps, delta, plant)
    solver = ca.nlpsol(f"learning_bound_d{delay_samples}", "ipopt", {"x": d, "p": p, "f": iae}, IPOPT)
    wsym = ca.MX.sym("w", N_WEIGHTS)
    _, yw, _ = loop(x0, ca.DM(r).T, ca.DM.zeros(1, n), wsym, plant, limits, eps)
    ew = r[N_FIRST:] - yw[N_FIRST:].T
    iae_f = ca.Function("iae", [wsym, eps, delta, plant], [ca.sum1(ca.sqrt(ew ** 2 + delta ** 2) - delta) * TS])
    return BoundNlp(solver, iae_f, delay_samples)


def exact_iae(network: PidnnController, weights: np.ndarray, plant: FopdtModel) -> float:
    """Last-repetition IAE [V·s] of fixed ``weights`` on the hard-saturation loop, noise-free, as the bench."""
    res = simulate_closed_loop(network.with_weights(weights), plant, repeated_profile(BENCH_REPS))
    return last_repetition(res, BENCH_REPS, plant)[0]


@dataclass(frozen=True)
class StartResult:
    weights: np.ndarray
    statuses: tuple
    converged: bool
    iae_exact: float


def solve_from(nlp: BoundNlp, network: PidnnController, plant: FopdtModel, start: np.ndarray,
               lbd: np.ndarray, ubd: np.ndarray) -> StartResult:
    """The continuation from ``start`` (nine weights) inside lbd <= d <= ubd.

    Returns the answer of the stage whose weights have the least exact IAE (the smoothing of the
    earlier stages moves their optimum a little, so the last stage is not always the best on
    the hard loop), with every stage's IPOPT status.
    """
    w0 = network.weights
    scale = np.maximum(np.abs(w0), LearningSettings().bound_floor)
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
    assert best is not None
    return StartResult(best[1], tuple(statuses), statuses[-1] in CONVERGED, best[0])


def learned_weights(network: PidnnController, plant: FopdtModel, reps: int) -> np.ndarray:
    """The weights the Gauss–Newton rule ends with after ``reps`` noise-free repetitions on ``plant``,
    its sensitivities through the plant itself (a start that is in the guard box by construction)."""
    learner = ModelLearningPidnn(network, plant, LearningSettings(rate=1.0, error_band_v=0.0),
                                 step_rule="gauss-newton")
    sc = repeated_profile(reps)
    r = sc.reference_v(TS)
    p = discretise(plant, TS)
    # The loop of servotune.kernel.simulate, kept here for the learner's last state.
    hist = [0.0] * p.buffer_length
    y, state = 0.0, learner.initial_state()
    for r_k in r.tolist():
        u, state = learner.step(state, r_k, y)
        hist = hist[1:] + [u]
        y = fopdt_next(p.a, p.b_new, p.b_old, y, *delayed_inputs(hist, p.delay_samples))
    return np.asarray(state.weights, dtype=float)


def at_faces(weights: np.ndarray, w0: np.ndarray, lo_w: np.ndarray, hi_w: np.ndarray) -> str:
    """The weights of ``weights`` at a face of the box [lo_w, hi_w] (relative tolerance 1e-4)."""
    scale = np.maximum(np.abs(w0), 1e-3)
    out = []
    for j in FREE:
        if weights[j] - lo_w[j] <= 1e-4 * scale[j]:
            out.append(f"{NAMES[j]} lo")
        elif hi_w[j] - weights[j] <= 1e-4 * scale[j]:
            out.append(f"{NAMES[j]} hi")
    return ", ".join(out) if out else "interior"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--starts", type=int, default=4,
                    help="starts per plant and box: the frozen weights, the learned ones, then random draws")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--learned-reps", type=int, default=15,
                    help="repetitions of the Gauss-Newton rule whose final weights are the second start")
    ap.add_argument("--quick", action="store_true", help="4 of the 8 plants")
    ap.add_argument("--plant", help="one plant K,T,L instead of the corners")
    ap.add_argument("--boxes", default="guard,free", help="comma list of guard (a) and free (b)")
    args = ap.parse_args()
    if args.starts < 2 or args.learned_reps < 1:
        print("error: --starts must be >= 2 and --learned-reps >= 1", file=sys.stderr)
        return 2
    boxes = args.boxes.split(",")
    if not boxes or any(b not in ("guard", "free") for b in boxes):
        print("error: --boxes takes guard and/or free", file=sys.stderr)
        return 2
    if args.plant:
        try:
            k, t, lag = (float(v) for v in args.plant.split(","))
            plants = [(f"K {k:g} T {t:g} L {lag:g}", FopdtModel(k, t, lag))]
        except ValueError as exc:
            print(f"error: --plant must be K,T,L: {exc}", file=sys.stderr)
            return 2
    else:
        plants = corner_plants()[::2] if args.quick else corner_plants()

    t0 = time.perf_counter()
    network = optimise_pidnn(PAPER_MODEL).controller
    w0 = network.weights
    scale = np.maximum(np.abs(w0), LearningSettings().bound_floor)
    half = LearningSettings().bound_fraction
    box_w = {"guard": (w0 - half * scale, w0 + half * scale), "free": (WEIGHT_LO, WEIGHT_HI)}
    rng = np.random.default_rng(args.seed)
    print(f"design for the paper's model: weights {np.round(w0, 5)}")
    print(f"last repetition of {BENCH_REPS} without noise; NLP over the first step + 1 repetition; "
          f"{args.starts} starts per box; continuation (eps, delta) {CONTINUATION}")
    print(f"{'plant':<22}{'box':<6}{'frozen':>8}{'chk':>9}{'best':>8}{'/fz':>7}{'conv':>6}{'floor/fz':>9}"
          "  statuses (last stage)  | weights at the box")
    nlps: dict[int, BoundNlp] = {}
    for name, plant in plants:
        p_plant = discretise(plant, TS)
        nlp = nlps.get(p_plant.delay_samples)
        if nlp is None:
            nlp = nlps[p_plant.delay_samples] = build_nlp(p_plant.delay_samples, network)
        frozen = exact_iae(network, w0, plant)
        # The NLP's loop at (nearly) hard saturations and δ = 0 against the 5-repetition simulation.
        own = float(nlp.iae(w0, 0.0, 0.0, [p_plant.a, p_plant.b_new, p_plant.b_old]))
        floor = iae_floor(plant, 1.0, 2.0) + iae_floor(plant, 2.0, 1.0)
        best_guard = None
        learned = learned_weights(network, plant, args.learned_reps)
        for box in boxes:
            lo_w, hi_w = box_w[box]
            lbd = ((lo_w - w0) / scale)[list(FREE)]
            ubd = ((hi_w - w0) / scale)[list(FREE)]
            starts = [w0.copy(), learned]
            if box == "free" and best_guard is not None:
                starts.append(best_guard)
            while len(starts) < args.starts:
                d = rng.uniform(-half, half, N_WEIGHTS)
                w = w0 + scale * d
                w[3] = -w[2]
                starts.append(w)
            results = [solve_from(nlp, network, plant, s, lbd, ubd) for s in starts]
            ok = [r for r in results if r.converged]
            best = min(ok or results, key=lambda r: r.iae_exact)
            if box == "guard":
                best_guard = best.weights
            counts = Counter(r.statuses[-1] for r in results)
            print(f"{name:<22}{box:<6}{frozen:8.4f}{own / frozen - 1:+9.1e}{best.iae_exact:8.4f}"
                  f"{best.iae_exact / frozen:7.3f}{len(ok):>3}/{len(results):<2}{floor / frozen:9.3f}  "
                  f"{dict(counts)}  | {at_faces(best.weights, w0, lo_w, hi_w)}")
            best_own = float(nlp.iae(best.weights, 0.0, 0.0, [p_plant.a, p_plant.b_new, p_plant.b_old]))
            print(f"{'':<28}NLP loop (hard, δ 0) / simulated for the best: {best_own / best.iae_exact - 1:+.1e}; "
                  f"learned start /fz {exact_iae(network, learned, plant) / frozen:.3f}")
            if box == "guard":
                # Is the rule's answer a separate local minimum? The exact IAE on the segment to the best.
                line = [exact_iae(network, learned + a * (best.weights - learned), plant) / frozen
                        for a in np.linspace(0.0, 1.0, 11)]
                print(f"{'':<28}/fz on the line learned -> best, 11 points: {np.round(line, 4).tolist()}")
            print(f"{'':<28}best weights {np.array2string(best.weights, precision=4, max_line_width=200)}; "
                  f"all starts /fz {[round(r.iae_exact / frozen, 3) for r in results]}")
    print(f"\n({time.perf_counter() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
