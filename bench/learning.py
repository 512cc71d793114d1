"""Online learning on the 8 corner plants: frozen weights vs Shu's rule vs the model-based rule.

Run from the repository root::

    python3 bench/learning.py                 # 5 repetitions of the profile, 1 RPM noise
    python3 bench/learning.py --reps 3 --quick   # 4 plants, for a first look
    python3 bench/learning.py --sensitivity identified   # the rule's model from a closed-loop fit
    python3 bench/learning.py --step-rule nlms    # the per-batch NLMS step instead of Gauss-Newton
    python3 bench/learning.py --plants random     # 3 seeded random plants the rule was not tuned on

The network is ``servotune.design.optimise.optimise_pidnn`` on the paper's model (computed once, in this
run). Each corner plant (K ±20 %, T ±20 %, L ±30 % around the paper's model) runs the profile
scenario (200 → 400 → 200 RPM) repeated ``--reps`` times after the first 0 → 200 RPM step, with
white measurement noise, three ways: frozen weights, Shu's sign-Jacobian rule
(``servotune.runtime.controllers.LearningPidnn``, default settings) and the model-based rule
(``servotune.runtime.learning.ModelLearningPidnn``, IAE loss, no dead band; by default its
Gauss–Newton step at each set-point change, rate 1, trust radius 0.1, damping 0.3). The model-based
rule's sensitivities run through the paper's model (``--sensitivity design``: what the network
was designed for, wrong by the corner's error) or through the model identified from the frozen
network's first repetition by ``servotune.sysid.closed_loop.fit_closed_loop`` (``--sensitivity identified``).

Printed per plant: IAE of the last repetition [V·s] for each, the ratio to frozen, and the worst
settling ratio of the last repetition's two steps against that plant's limit
(``servotune.design.metrics``: settling time / first sample at or after the time-optimal bound of
``servotune.design.bounds``) together with the sampled loop's own limit of ``servotune.design.zoh_limit``, and the
IAE floor: the least IAE any bounded held input reaches on the repetition's two steps (a linear
program, ``servotune.design.learning_bound.iae_floor``), floor / frozen, the most any learning could take off, and the
model rule's updates / fall-backs. What any fixed network inside the guard box (or with free
weights) can reach is ``bench/learning_bound.py``'s. Target
(issue 14): model-based IAE >= 30 % below frozen on every plant where the frozen network
settles at > 1.5x its limit, and never more than 2 % worse on any plant.
"""

from __future__ import annotations

import argparse
import sys
import time

import numpy as np

from servotune.design.bounds import sampled_bound_s, setpoint_step_bound_s
from servotune.design.learning_bound import REP_S, TS, corner_plants, iae_floor, last_repetition, repeated_profile
from servotune.design.optimise import optimise_pidnn
from servotune.design.zoh_limit import zoh_settling_limit
from servotune.kernel.model import PAPER_MODEL, RPM_PER_VOLT, FopdtModel
from servotune.kernel.simulate import simulate_closed_loop
from servotune.runtime.controllers import LearningPidnn, LearningSettings
from servotune.runtime.learning import ModelLearningPidnn
from servotune.sysid.closed_loop import fit_closed_loop


def random_plants(n: int = 3, seed: int = 2026) -> list[tuple[str, FopdtModel]]:
    """n seeded random plants: K 0.5–2, T 0.1–1 s, L 0.005–0.1 s (plants the rule was not tuned on)."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        k, t, lag = rng.uniform(0.5, 2.0), rng.uniform(0.1, 1.0), rng.uniform(0.005, 0.1)
        out.append((f"rnd{i} K{k:.2f} T{t:.2f} L{lag:.3f}", FopdtModel(float(k), float(t), float(lag))))
    return out


class _LastState:
    """The learner, keeping the state of its last step (updates and fall-backs, for the table)."""

    def __init__(self, learner) -> None:
        self.learner, self.last = learner, None
        self.sample_time_s = learner.sample_time_s

    def initial_state(self, r=0.0, y=0.0, u=0.0):
        return self.learner.initial_state(r, y, u)

    def step(self, state, r, y):
        u, self.last = self.learner.step(state, r, y)
        return u, self.last


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--noise", type=float, default=1.0, help="measurement noise [RPM]")
    ap.add_argument("--rate", type=float, default=None,
                    help="the model rule's step: NLMS rate (default 0.5) or Gauss-Newton fraction (default 1)")
    ap.add_argument("--sensitivity", choices=("design", "identified"), default="design")
    ap.add_argument("--quick", action="store_true", help="4 of the 8 plants")
    ap.add_argument("--segment-guard", action="store_true", help="the model rule's segment trust region")
    ap.add_argument("--loss", choices=("iae", "ise", "itse"), default="iae", help="the model rule's loss")
    ap.add_argument("--step-rule", choices=("nlms", "gauss-newton"), default="gauss-newton",
                    help="the model rule's step: NLMS per batch, or Gauss-Newton per set-point change")
    ap.add_argument("--trust", type=float, default=0.1, help="Gauss-Newton trust radius (relative weights)")
    ap.add_argument("--damping", type=float, default=0.3, help="Gauss-Newton Marquardt damping")
    ap.add_argument("--bound-fraction", type=float, default=LearningSettings().bound_fraction,
                    help="half-width of the model rule's weight box, relative to each weight")
    ap.add_argument("--plants", choices=("corners", "random", "both"), default="corners",
                    help="the 8 corners, 3 seeded random plants (K 0.5-2, T 0.1-1 s, L 0.005-0.1 s), or both")
    ap.add_argument("--only", type=int, default=None, help="run only the plant of this index (development)")
    args = ap.parse_args()
    if args.rate is None:
        args.rate = 0.5 if args.step_rule == "nlms" else 1.0
    if args.reps < 2 or args.noise < 0 or args.rate < 0 or args.trust <= 0 or args.damping < 0 \
            or args.bound_fraction < 0:
        print("error: --reps must be >= 2 and --noise, --rate, --damping, --bound-fraction >= 0, --trust > 0",
              file=sys.stderr)
        return 2

    t0 = time.perf_counter()
    network = optimise_pidnn(PAPER_MODEL).controller
    print(f"design for the paper's model: {time.perf_counter() - t0:.1f} s; weights {np.round(network.weights, 5)}")
    sc = repeated_profile(args.reps)
    plants = corner_plants()[::2] if args.quick else corner_plants()
    if args.plants != "corners":
        plants = (plants if args.plants == "both" else []) + random_plants()
    if args.only is not None:
        plants = plants[args.only:args.only + 1]
    header = (f"{'plant':<26}{'limit ms':>9}{'zoh ms':>8}{'floor':>8}{'frozen IAE':>11}{'ratio':>7}"
              f"{'shu IAE':>9}{'/fz':>7}{'model IAE':>10}{'/fz':>7}{'ratio':>7}{'fl/fz':>8}{'up/fb':>7}  model used")
    rule = (f"{args.step_rule}, rate {args.rate:g}" + (f", trust {args.trust:g}, damping {args.damping:g}"
                                                      if args.step_rule == "gauss-newton" else "")
            + f", box ±{args.bound_fraction:g}")
    print(f"\nlast of {args.reps} repetitions, noise {args.noise:g} RPM, model rule: {rule}")
    print(header)
    verdicts = []
    for i, (name, plant) in enumerate(plants):
        seed = 100 + i
        frozen = simulate_closed_loop(network, plant, sc, noise_rpm=args.noise, seed=seed)
        shu = simulate_closed_loop(LearningPidnn(network, LearningSettings()), plant, sc,
                                   noise_rpm=args.noise, seed=seed)
        if args.sensitivity == "identified":
            n_rep = int(round(REP_S / TS))
            noise = args.noise / RPM_PER_VOLT * np.random.default_rng(seed).standard_normal(frozen.t_s.size)
            fit = fit_closed_loop(frozen.t_s[:n_rep], frozen.r_v[:n_rep], frozen.y_v[:n_rep] + noise[:n_rep],
                                  network, u_v=frozen.u_v[:n_rep], noise_draws=8)
            used = fit.model
        else:
            used = PAPER_MODEL
        settings = LearningSettings(rate=args.rate, error_band_v=0.0, bound_fraction=args.bound_fraction)
        learner = ModelLearningPidnn(network, used, settings, loss=args.loss, segment_guard=args.segment_guard,
                                     step_rule=args.step_rule, damping=args.damping, trust_radius=args.trust)
        recorder = _LastState(learner)
        model = simulate_closed_loop(recorder, plant, sc, noise_rpm=args.noise, seed=seed)
        fz_iae, fz_ratio = last_repetition(frozen, plant)
        sh_iae, _ = last_repetition(shu, plant)
        md_iae, md_ratio = last_repetition(model, plant)
        # The limits of the 200 → 400 RPM step (±2 % band): continuous input, first sample after
        # it, and the sampled loop's own (servotune.design.zoh_limit).
        bound = sampled_bound_s(setpoint_step_bound_s(plant, 1.0, 2.0, 0.02), TS)
        up = zoh_settling_limit(plant, 1.0, 2.0, 0.02, TS)
        floor = iae_floor(plant, 1.0, 2.0) + iae_floor(plant, 2.0, 1.0)
        fmt = lambda x: "  none" if x is None else f"{x:7.2f}"  # noqa: E731
        print(f"{name:<26}{1000 * bound:9.0f}{1000 * up.time_s:8.0f}{floor:8.4f}{fz_iae:11.4f}{fmt(fz_ratio)}"
              f"{sh_iae:9.4f}{sh_iae / fz_iae:7.3f}{md_iae:10.4f}{md_iae / fz_iae:7.3f}{fmt(md_ratio)}"
              f"{floor / fz_iae:8.3f}{recorder.last.updates:5d}/{recorder.last.fallbacks}"
              f"  K {used.gain:.3f} T {used.time_constant_s:.3f} L {used.dead_time_s:.4f}")
        needs = fz_ratio is None or fz_ratio > 1.5
        verdicts.append((name, needs, md_iae / fz_iae))
    ok_gain = all(r <= 0.7 for _, needs, r in verdicts if needs)
    ok_harm = all(r <= 1.02 for _, _, r in verdicts)
    print(f"\ntarget >= 30 % below frozen where frozen > 1.5x limit: {'met' if ok_gain else 'NOT met'}; "
          f"never > 2 % worse: {'met' if ok_harm else 'NOT met'}  ({time.perf_counter() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
