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

import numpy as np

from servotune.design.learning_bound import (
    BENCH_REPS,
    CONTINUATION,
    FREE,
    TS,
    LearningBoundNlp,
    at_faces,
    corner_plants,
    exact_iae,
    iae_floor,
    repeated_profile,
    solve_from,
)
from servotune.design.optimise import optimise_pidnn
from servotune.design.reachability import N_WEIGHTS
from servotune.design.search import WEIGHT_HI, WEIGHT_LO
from servotune.kernel.model import PAPER_MODEL, FopdtModel
from servotune.kernel.pidnn import PidnnController
from servotune.kernel.plant import delayed_inputs, discretise, fopdt_next
from servotune.runtime.controllers import LearningSettings
from servotune.runtime.learning import ModelLearningPidnn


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
    nlps: dict[int, LearningBoundNlp] = {}
    for name, plant in plants:
        p_plant = discretise(plant, TS)
        nlp = nlps.get(p_plant.delay_samples)
        if nlp is None:
            nlp = nlps[p_plant.delay_samples] = LearningBoundNlp.build(p_plant.delay_samples, network)
        frozen = exact_iae(network, w0, plant)
        # The NLP's loop at (nearly) hard saturations and δ = 0 against the 5-repetition simulation.
        own = nlp.nlp_iae(w0, plant)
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
            results = [solve_from(nlp, network, plant, s, scale, lbd, ubd) for s in starts]
            ok = [r for r in results if r.converged]
            best = min(ok or results, key=lambda r: r.iae_exact)
            if box == "guard":
                best_guard = best.weights
            counts = Counter(r.statuses[-1] for r in results)
            print(f"{name:<22}{box:<6}{frozen:8.4f}{own / frozen - 1:+9.1e}{best.iae_exact:8.4f}"
                  f"{best.iae_exact / frozen:7.3f}{len(ok):>3}/{len(results):<2}{floor / frozen:9.3f}  "
                  f"{dict(counts)}  | {at_faces(best.weights, w0, lo_w, hi_w)}")
            best_own = nlp.nlp_iae(best.weights, plant)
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
