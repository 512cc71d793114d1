"""Benchmark of the optimised designs against the physical limit, all measured in this run.

On the paper's model (K 0.946, T 0.4425 s, L 0.0325 s), ±10 V, Ts 10 ms:

1. ``pidnn-opt`` nominal (``design.optimise.optimise_pidnn``): wall time against the 10 s target,
   and per segment the overshoot, settling time, sampled limit and settling ratio (targets:
   overshoot <= 0.5 %, ratio <= 1.3 on step/accelerate/decelerate, |sse| < 0.5 RPM, load
   recovery <= 0.3 s).
2. The Kuhn T-sum PID (parallel form, ``design.pid`` with its default conditional integration)
   and the 2-DOF PID of ``optimise_pid`` on the same scenarios, for comparison.
3. ``--robust`` (``optimise_pidnn(robust=True)``) over the 3×3×3 grid (K ±20 %, T ±20 %,
   L ±30 %): wall time against 60 s, worst overshoot (target <= 5 %) and worst settling ratio
   (target <= 4) on the 200 RPM step, and the nominal ratio.
4. The baseline: a 2-DOF PID (set-point weight b, derivative on measurement c = 0, conditional
   integration) tuned by the global search + exact polish of ``optimise_pid`` for the same grid.

Every number is from the exact (hard-saturation) simulation of ``design.simulate`` scored by
``design.metrics`` on the full 5 s / 15 s scenarios, never from an optimiser's objective. Ratios
are printed against the limit and against the baseline measured in the same run.

    python3 bench/design_opt.py [--skip-robust] [--plants] [--robust-cma N] [--json OUT.json]

``--plants`` also runs the nominal design on the other standard test plants.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from design.kuhn import kuhn_pid  # noqa: E402
from design.optimise import optimise_pid, optimise_pidnn, robust_model_set, verify  # noqa: E402
from design.pid import PidController  # noqa: E402
from sysid.model import PAPER_MODEL  # noqa: E402

SEGMENTS = ("step", "accelerate", "decelerate")
OTHER_PLANTS = {  # tests/conftest.py STANDARD_PLANTS without the paper's
    "fast-lag": (1.5, 0.15, 0.02),
    "slow-lag": (0.6, 0.9, 0.06),
    "integer-delay": (1.0, 0.4, 0.03),
    "no-delay": (2.0, 0.3, 0.0),
}


def _fmt(x, spec=".3g"):
    return "—" if x is None else format(x, spec)


def _segment_table(title: str, nominal: dict) -> list[str]:
    lines = [title, f"  {'segment':<11} {'overshoot %':>11} {'settling s':>10} {'limit s':>8} {'ratio':>6} "
                    f"{'sse RPM':>8} {'recovery s':>10}"]
    for name in (*SEGMENTS, "load"):
        s = nominal.get(name)
        if s is None:
            continue
        lines.append(f"  {name:<11} {_fmt(s['overshoot_percent'], '.3f'):>11} {_fmt(s['settling_time_s']):>10} "
                     f"{_fmt(s['bound_settling_time_s']):>8} {_fmt(s['settling_ratio'], '.3f'):>6} "
                     f"{s['steady_state_error_rpm']:>8.3f} {_fmt(s.get('recovery_time_s')):>10}")
    return lines


def _nominal_verdict(nominal: dict) -> tuple[bool, list[str]]:
    misses = []
    for name in SEGMENTS:
        s = nominal[name]
        if s["overshoot_percent"] > 0.5:
            misses.append(f"{name} overshoot {s['overshoot_percent']:.3f} % > 0.5 %")
        if s["settling_ratio"] is None or s["settling_ratio"] > 1.3:
            misses.append(f"{name} settling ratio {_fmt(s['settling_ratio'], '.3f')} > 1.3")
        if abs(s["steady_state_error_rpm"]) >= 0.5:
            misses.append(f"{name} sse {s['steady_state_error_rpm']:.3f} RPM")
    rec = nominal["load"].get("recovery_time_s")
    if rec is None or rec > 0.3:
        misses.append(f"load recovery {_fmt(rec)} s > 0.3 s")
    if abs(nominal["load"]["steady_state_error_rpm"]) >= 0.5:
        misses.append(f"load sse {nominal['load']['steady_state_error_rpm']:.3f} RPM")
    return not misses, misses


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--skip-robust", action="store_true", help="only the nominal designs")
    ap.add_argument("--plants", action="store_true", help="also the nominal design on the other test plants")
    ap.add_argument("--json", help="write every measured number to this file")
    ap.add_argument("--robust-cma", type=int, default=0, metavar="N",
                    help="also the robust design with N CMA-ES generations per round (off by default there)")
    args = ap.parse_args(argv)
    out: dict = {"model": PAPER_MODEL.to_dict()}
    model = PAPER_MODEL

    print("== nominal, paper model, ±10 V, Ts 10 ms")
    t = time.perf_counter()
    nn = optimise_pidnn(model)
    nn_wall = time.perf_counter() - t
    nn_nom = nn.verification.nominal()
    ok, misses = _nominal_verdict(nn_nom)
    print(f"pidnn-opt: {nn_wall:.2f} s wall (CMA-ES {nn.cma_time_s:.2f} s, IPOPT {nn.solve_time_s:.2f} s, pre-search {nn.presearch_time_s:.2f} s, "
          f"{nn.iterations} iterations, {nn.status}, start {nn.start}); target < 10 s: ratio {nn_wall / 10.0:.2f}")
    print("\n".join(_segment_table("pidnn-opt (verified, full scenarios)", nn_nom)))
    print("  targets met" if ok else "  targets missed: " + "; ".join(misses))

    g = kuhn_pid(model)
    kuhn = PidController(g.kp, g.ki, g.kd)
    kuhn_nom = verify(kuhn, [model]).nominal()
    print("\n".join(_segment_table(f"Kuhn PID (parallel Kp {g.kp:.4f}, Ki {g.ki:.4f}, Kd {g.kd:.5f})", kuhn_nom)))

    t = time.perf_counter()
    pid = optimise_pid(model)
    pid_wall = time.perf_counter() - t
    pid_nom = pid.verification.nominal()
    c = pid.controller
    print("\n".join(_segment_table(f"2-DOF PID search ({pid_wall:.2f} s; Kp {c.kp:.3f}, Ki {c.ki_per_s:.3f}, "
                                   f"Kd {c.kd_s:.4f}, b {c.setpoint_weight_p:.3f}, c 0)", pid_nom)))
    worst = {name: max(d[n]["settling_ratio"] or float("inf") for n in SEGMENTS)
             for name, d in (("pidnn-opt", nn_nom), ("kuhn", kuhn_nom), ("pid-2dof", pid_nom))}
    print(f"worst settling ratio over step/accelerate/decelerate: pidnn-opt {worst['pidnn-opt']:.3f}, "
          f"2-DOF PID {worst['pid-2dof']:.3f}, Kuhn {worst['kuhn']:.3f}; "
          f"Kuhn/pidnn-opt {worst['kuhn'] / worst['pidnn-opt']:.1f}x, 2-DOF PID/pidnn-opt "
          f"{worst['pid-2dof'] / worst['pidnn-opt']:.2f}x")
    out["nominal"] = {"pidnn_opt": {"wall_s": nn_wall, "result": nn.to_dict(), "targets_met": ok, "misses": misses},
                      "kuhn": kuhn_nom, "pid_2dof": {"wall_s": pid_wall, "result": pid.to_dict()},
                      "worst_ratio": worst}

    if not args.skip_robust:
        print("\n== robust, 3×3×3 grid (K ±20 %, T ±20 %, L ±30 %)")
        models = robust_model_set(model)
        t = time.perf_counter()
        rb = optimise_pidnn(model, robust=True)
        rb_wall = time.perf_counter() - t
        w = rb.verification.worst()["step"]
        n = rb.verification.nominal()["step"]
        print(f"pidnn-opt --robust: {rb_wall:.2f} s wall (IPOPT {rb.solve_time_s:.2f} s, start {rb.start}); "
              f"target < 60 s: ratio {rb_wall / 60.0:.2f}")
        print(f"  200 RPM step over {len(models)} models: "
              f"worst overshoot {w['overshoot_percent']:.2f} % (target <= 5), "
              f"worst settling ratio {w['settling_ratio']:.3f} (target <= 4), unsettled {w['unsettled_models']}; "
              f"nominal ratio {n['settling_ratio']:.3f}, nominal overshoot {n['overshoot_percent']:.2f} %")
        t = time.perf_counter()
        base = optimise_pid(model, robust=True)
        base_wall = time.perf_counter() - t
        bw = base.verification.worst()["step"]
        bn = base.verification.nominal()["step"]
        c = base.controller
        print(f"baseline 2-DOF PID, global search for the grid ({base_wall:.2f} s; Kp {c.kp:.3f}, Ki {c.ki_per_s:.3f}, "
              f"Kd {c.kd_s:.4f}, b {c.setpoint_weight_p:.3f}): worst overshoot {bw['overshoot_percent']:.2f} %, "
              f"worst ratio {bw['settling_ratio']:.3f}, nominal ratio {bn['settling_ratio']:.3f}")
        if args.robust_cma:
            t = time.perf_counter()
            rc = optimise_pidnn(model, robust=True, cma_generations=args.robust_cma)
            rc_wall = time.perf_counter() - t
            wc = rc.verification.worst()["step"]
            print(f"pidnn-opt --robust with CMA-ES ({args.robust_cma} generations): {rc_wall:.2f} s wall "
                  f"(CMA-ES {rc.cma_time_s:.2f} s, IPOPT {rc.solve_time_s:.2f} s); worst overshoot "
                  f"{wc['overshoot_percent']:.2f} %, worst ratio {wc['settling_ratio']:.3f}; "
                  f"without the stage {w['settling_ratio']:.3f}")
            out["robust_cma"] = {"wall_s": rc_wall, "result": rc.to_dict()}
        kuhn_grid = verify(kuhn, models, models.index(model)).worst()["step"]
        print(f"Kuhn PID on the grid: worst overshoot {kuhn_grid['overshoot_percent']:.2f} %, "
              f"worst ratio {_fmt(kuhn_grid['settling_ratio'], '.3f')}")
        print(f"worst-ratio pidnn-opt/baseline: {w['settling_ratio'] / bw['settling_ratio']:.3f} "
              f"(< 1: the PIDNN is better)")
        out["robust"] = {"pidnn_opt": {"wall_s": rb_wall, "result": rb.to_dict()},
                         "pid_2dof": {"wall_s": base_wall, "result": base.to_dict()}, "kuhn_worst_step": kuhn_grid}

    if args.plants:
        from design.scenarios import make_scenario
        from design.zoh_limit import ratio_target_samples, zoh_settling_limit
        from sysid.model import RPM_PER_VOLT, FopdtModel

        steps_v = {seg.name: (seg.from_rpm / RPM_PER_VOLT, seg.to_rpm / RPM_PER_VOLT)
                   for name in ("step", "profile") for seg in make_scenario(name).segments() if seg.kind != "load"}

        print("\n== nominal on the other test plants")
        out["plants"] = {}
        for name, (k, tau, lag) in OTHER_PLANTS.items():
            m = FopdtModel(k, tau, lag)
            t = time.perf_counter()
            res = optimise_pidnn(m)
            wall = time.perf_counter() - t
            nom = res.verification.nominal()
            ok_p, misses_p = _nominal_verdict(nom)
            print(f"{name} (K {k}, T {tau}, L {lag}): {wall:.2f} s; "
                  + ", ".join(f"{s} {_fmt(nom[s]['settling_ratio'], '.3f')}" for s in SEGMENTS)
                  + f", load recovery {_fmt(nom['load'].get('recovery_time_s'))} s; "
                  + ("targets met" if ok_p else "missed: " + "; ".join(misses_p)))
            # What the sampled loop could do at best (any held input, the step known in advance),
            # next to what the network did, in samples: the ratio 1.3 target, floored to a sample.
            limits = {}
            for s in SEGMENTS:
                r0, r1 = steps_v[s]
                lim = zoh_settling_limit(m, r0, r1, 0.02 * abs(r1 - r0), 0.01).samples
                got = nom[s]["settling_time_s"]
                limits[s] = {"zoh_limit_samples": lim, "target_samples": ratio_target_samples(lim, 1.3),
                             "settled_samples": None if got is None else round(got / 0.01)}
            print("    in samples (held-input limit / 1.3 target / network): "
                  + ", ".join(f"{s} {v['zoh_limit_samples']}/{v['target_samples']}/{v['settled_samples']}"
                              for s, v in limits.items()))
            out["plants"][name] = {"wall_s": wall, "nominal": nom, "targets_met": ok_p, "misses": misses_p,
                                   "samples": limits}

    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
