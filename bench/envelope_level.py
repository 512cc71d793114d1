"""Benchmark (evidence): how low the paper's 27-grid settling ratio can go for a controller that holds the envelope.

Issue 19 asks for two things of the recommended robust design at once: every step of the
operating envelope on the corners of the K ±20 %, T ±20 %, L ±30 % box (overshoot ≤ 5 %, settled
by max(5 × the held-input limit, 0.6 s)) with the nominal model's steps at ≤ 2 % and 0.3 s, and
the paper's 0 → 200 RPM step on the 27-model grid settled by 5 × its held-input bound (the
regression check, 4.625 before the envelope).

For the envelope's 2-DOF PID family (``servotune.design.search.PID_BC_SPACE``: back-calculation,
set-point weights, lead-lag set-point filter) this script puts the paper step's targets at a
fixed ratio level R on top of the envelope's and searches (pre-search, CMA-ES from several
starts, polish) for the smallest exact margin (≤ 1: every target met). For each level it prints
the margin reached and the windows that bind at the best point found, with what binds there
(settling or overshoot / steady state). It also prints the linear-regime argument on the
recommended point: a 200 RPM step is small enough that nothing saturates on the slow corner, so
it settles exactly as a 10 RPM step does, and the envelope's own 0.6 s floor on those small steps
is ≥ 5 × the 200 RPM step's bound.

    python3 bench/envelope_level.py [--levels 7,6,5.5,5] [--candidates 8000] [--starts 6] [--generations 300]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np

from servotune.design.envelope import build_envelope, held_input_limit_s, simulate_steps
from servotune.design.exact_loop import judge
from servotune.design.optimise import robust_model_set
from servotune.design.problem import build_problem
from servotune.design.search import PID_BC_SPACE, SearchSettings, run_search
from servotune.kernel.pid import PidController
from servotune.kernel.scenarios import DEFAULT_LOAD_V
from servotune.sysid.identify import identify
from servotune.sysid.records import read_step_record

DATA = Path(__file__).resolve().parents[1] / "data" / "ce110_step.csv"
TS, LIMITS = 0.01, (10.0, 10.0, -10.0, 10.0)


def _relative(m, nominal) -> str:
    return "/".join(f"{k}{(getattr(m, a) / getattr(nominal, a) - 1) * 100:+.0f}%"
                    for k, a in (("K", "gain"), ("T", "time_constant_s"), ("L", "dead_time_s")))


def _binding(problem, params: np.ndarray, nominal, top: int) -> list[str]:
    j = judge(lambda c, w: PID_BC_SPACE.batch(c, w, problem), params[None, :], problem.windows, (),
              problem.limits, TS)
    order = np.argsort(-j.per_window[0])[:top]
    out = []
    for k in order:
        w = problem.windows[k]
        part = "overshoot/sse" if j.other[0, k] >= j.per_window[0, k] - 1e-12 else "settling"
        where = _relative(problem.models[w.model_index], nominal)
        out.append(f"    {j.per_window[0, k]:.3f}  {w.event.name:<28} {where:<18} binds on {part}")
    return out


def _controller(g: np.ndarray) -> PidController:
    return PidController(float(g[0]), float(g[1]), float(g[2]), TS, -10.0, 10.0, setpoint_weight_p=float(g[3]),
                         setpoint_weight_d=float(g[4]), anti_windup="back-calculation",
                         tracking_gain_per_s=float(g[5]), setpoint_filter_s=float(g[6]), setpoint_lead=float(g[7]))


def _linear_argument(params: np.ndarray, models, nominal) -> None:
    """On the grid model where the point's 200 RPM step has its worst ratio: the 10 and 200 RPM
    steps settle alike (nothing saturates), and the envelope allows small steps there 0.6 s."""
    ctrl = _controller(params)
    rows = []
    for m in models:
        small, paper = simulate_steps(ctrl, m, [(0.0, 10.0), (0.0, 200.0)])
        bound = held_input_limit_s(m, 0.0, 200.0, TS, -10.0, 10.0)
        rows.append((paper.settling_time_s / bound, m, small, paper, bound))
    ratio, m, small, paper, bound = max(rows, key=lambda r: r[0])
    print(f"\nlinear regime on the grid model of the worst 200 RPM ratio ({_relative(m, nominal)}), "
          "envelope-feasible point:")
    print(f"  0 -> 10 RPM settles in {small.settling_time_s:.2f} s with {small.overshoot_percent:.2f} % overshoot, "
          f"0 -> 200 RPM in {paper.settling_time_s:.2f} s with {paper.overshoot_percent:.2f} % "
          "(alike: nothing saturates, the same response scaled)")
    allowed = max(5.0 * held_input_limit_s(m, 0.0, 10.0, TS, -10.0, 10.0), 0.6)
    print(f"  0 -> 200 RPM held-input limit {bound:.2f} s: ratio {ratio:.2f}; the envelope allows this "
          f"model's small steps {allowed:.2f} s, i.e. ratio {allowed / bound:.2f} on the same response, "
          "where the 27-grid check asks 5.0")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--levels", default="7,6,5.5,5", help="ratio levels R of the paper step's targets")
    ap.add_argument("--candidates", type=int, default=8000)
    ap.add_argument("--starts", type=int, default=6)
    ap.add_argument("--generations", type=int, default=300)
    ap.add_argument("--top", type=int, default=6, help="binding windows printed per level")
    args = ap.parse_args(argv)
    rec = read_step_record(str(DATA))
    nominal = identify(rec.t_s, rec.u_v, rec.y_v).model
    models = robust_model_set(nominal, None, None)
    env = build_envelope(None, models, 10.0)
    base = build_problem(models, models.index(nominal), TS, LIMITS, DEFAULT_LOAD_V, True, env, dense=True)
    settings = SearchSettings(stages=("presearch", "cma", "polish"), candidates=args.candidates, starts=args.starts,
                              cma_generations=args.generations)
    first = None
    for level in [None] + [float(x) for x in args.levels.split(",")]:
        problem = base if level is None else base.at_level(level)
        t0 = time.perf_counter()
        res = run_search(problem, PID_BC_SPACE, settings)
        label = "the envelope alone (paper step at its own robust targets)" if level is None else f"R = {level:g}"
        best = res.best
        print(f"\n{label}: best exact margin {best.margin:.3f} ({'met' if best.margin <= 1.0 else 'NOT met'}), "
              f"paper-grid level reached {best.worst_ratio:.3f}, {time.perf_counter() - t0:.1f} s")
        print("  binding windows (violation, window, model, part):")
        print("\n".join(_binding(problem, best.params, nominal, args.top)))
        if first is None:
            first = best.params
    _linear_argument(first, models, nominal)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
