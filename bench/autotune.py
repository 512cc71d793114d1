"""Autotune on simulated plants: iterations, time per stage, final settling ratios against each plant's limit.

Run from the repository root::

    python3 bench/autotune.py            # the 8 corner plants and 3 seeded random plants
    python3 bench/autotune.py --quick    # two corners, one random plant, no robust baseline
    python3 bench/autotune.py --setpoints 50,200,400,800 [--corners 0,7]   # the envelope at any set-point

Plants: the 8 corners of K ±20 %, T ±20 %, L ±30 % around the paper's model (K 0.946,
T 0.4425 s, L 0.0325 s), and seeded random plants (K 0.5–2, T 0.1–1 s, L 0.005–0.1 s, seed 14).
Each is simulated by ``servotune.runtime.backends.SimBackend`` with white tacho noise (0.5 RPM unless
``--noise``); ``servotune.autotune.autotune`` sees only the logs. The truth is used here only to
score:

- ``final``: the final controller's *measured* run (its log, noise-separated by
  ``servotune.autotune.run_metrics``) against the plant's own limit: worst settling ratio over the
  profile's three set-point steps, the first step's ratio, their mean, the worst overshoot;
  ``raw``: the same log as it is; ``max os``: the largest raw overshoot of any run of the autotune;
- ``clean``: the final controller re-simulated on the true plant without noise (the same
  profile), which separates the controller from the noise in one log;
- ``cover``: closed-loop identifications whose 95 % intervals hold the true K, T and L, of all;
- baselines measured in the same run, on the same profile and plant, noise-free: the nominal
  PIDNN design for the paper's model (``nominal``) and the robust design over the default
  ±20/20/30 % grid around it (``robust``, the pipeline's recommendation; skipped by --quick).

Targets (issue 14): final ratio <= 1.5 against the plant's limit, overshoot <= 1 %, <= 5
closed-loop runs, no run above 5 % overshoot (the raw peak). The final ratio and overshoot are
the noise-separated ones of ``run_metrics`` (the log's noise peaks would otherwise read as
overshoot and late band exits); the counts are also printed on the raw log and on the clean
re-simulation, and the separation's error against the clean one.
"""

from __future__ import annotations

import argparse
import math
import tempfile
import time

import numpy as np

from servotune.autotune import AutotuneSettings, autotune, run_metrics
from servotune.design.envelope import Envelope, check_envelope
from servotune.kernel.controller_file import controller_from_dict
from servotune.kernel.model import PAPER_MODEL, FopdtModel
from servotune.runtime.backends import SimBackend

SPREADS = (0.2, 0.2, 0.3)


def corner_plants() -> list[tuple[str, FopdtModel]]:
    """The 8 corners of K ±20 %, T ±20 %, L ±30 % around the paper's model."""
    out = []
    for sk in (-1, 1):
        for st in (-1, 1):
            for sl in (-1, 1):
                name = f"K{'+-'[sk < 0]}T{'+-'[st < 0]}L{'+-'[sl < 0]}"
                out.append((name, FopdtModel(PAPER_MODEL.gain * (1 + sk * SPREADS[0]),
                                             PAPER_MODEL.time_constant_s * (1 + st * SPREADS[1]),
                                             PAPER_MODEL.dead_time_s * (1 + sl * SPREADS[2]))))
    return out


def random_plants(n: int, seed: int = 14) -> list[tuple[str, FopdtModel]]:
    """K 0.5–2, T 0.1–1 s, L 0.005–0.1 s, log-uniform, seeded."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        k, t, lag = (float(np.exp(rng.uniform(np.log(a), np.log(b)))) for a, b in ((0.5, 2.0), (0.1, 1.0),
                                                                                   (0.005, 0.1)))
        out.append((f"random{i}", FopdtModel(k, t, lag)))
    return out


def clean_metrics(controller, truth: FopdtModel, settings: AutotuneSettings) -> tuple:
    """(worst ratio, first-step ratio, worst overshoot %) of ``controller`` on ``truth``, noise-free."""
    from servotune.kernel.simulate import simulate_closed_loop

    u = settings.u_limit_v
    resp = simulate_closed_loop(controller, truth, settings.profile(), u_min_v=-u, u_max_v=u)
    m = run_metrics((resp.t_s, resp.r_v, resp.y_v, resp.u_v), truth, settings)
    return m.worst_ratio, m.first_ratio, m.overshoot_percent, m.mean_ratio


def covered(it, truth: FopdtModel) -> bool:
    values = {"K": truth.gain, "T": truth.time_constant_s, "L": truth.dead_time_s}
    return bool(it.fit_ci95) and all(lo <= values[p] <= hi for p, (lo, hi) in it.fit_ci95.items())


def bench_plant(name: str, truth: FopdtModel, settings: AutotuneSettings, noise_rpm: float, seed: int,
                baselines: dict) -> dict:
    with tempfile.TemporaryDirectory() as folder:
        t0 = time.perf_counter()
        result = autotune(lambda i: SimBackend(truth, settings.sample_time_s, noise_rpm=noise_rpm, seed=seed + i),
                          settings, folder)
        wall = time.perf_counter() - t0
    its = result.iterations
    final = next((it for it in its if it.index == result.final_index), None)
    row = {"plant": name, "truth": truth, "runs": len(its), "final_run": result.final_index,
           "stages": "/".join(it.design.stage.split(" ")[0][0] for it in its), "stopped": result.stopped,
           # Every run's logged peak as it is (noise included): the safety reading.
           "max_os": max((it.raw_overshoot_percent for it in its if math.isfinite(it.raw_overshoot_percent)),
                         default=math.nan),
           "cover": (sum(covered(it, truth) for it in its), sum(1 for it in its if it.fit_model is not None)),
           "times": result.times_s, "wall_s": wall,
           "run_s": sum(it.times_s.get("run_s", 0.0) for it in its),
           "identify_s": sum(it.times_s.get("identify_s", 0.0) for it in its)}
    if final is not None:
        m = run_metrics(final.signals, truth, settings, final.fitted_y)
        row.update(ratio=m.worst_ratio, first=m.first_ratio, os=m.overshoot_percent, mean=m.mean_ratio,
                   raw_ratio=m.raw_worst_ratio, raw_os=m.raw_overshoot_percent, noise=m.noise_rpm)
        row["clean"] = clean_metrics(final.design.controller, truth, settings)
    for key, ctrl in baselines.items():
        row[key] = clean_metrics(ctrl, truth, settings)
    return row


def _f(x, fmt="{:.2f}") -> str:
    return "–" if x is None or (isinstance(x, float) and not math.isfinite(x)) else fmt.format(x)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--noise", type=float, default=0.5, help="tacho noise std [RPM] (default 0.5)")
    parser.add_argument("--random", type=int, default=3, help="seeded random plants (default 3)")
    parser.add_argument("--setpoints", default=None, metavar="RPM,...",
                        help="autotune at each set-point (e.g. 50,200,400,800) as 'servotune autotune' does (envelope "
                             "designs) on the corner plants, and check the envelope on each plant")
    parser.add_argument("--corners", default=None, metavar="I,...",
                        help="with --setpoints: only these corners (0-7, in the order K-T-L- … K+T+L+)")
    args = parser.parse_args()
    if args.setpoints:
        setpoint_envelopes([float(v) for v in args.setpoints.split(",")], args.noise,
                           None if args.corners is None else [int(v) for v in args.corners.split(",")])
        return
    settings = AutotuneSettings()
    plants = corner_plants()
    plants = plants[:1] + plants[-1:] if args.quick else plants
    plants += random_plants(1 if args.quick else args.random)

    from servotune.design.optimise import optimise_pidnn

    t0 = time.perf_counter()
    baselines = {"nominal": optimise_pidnn(PAPER_MODEL).controller}
    t_nominal = time.perf_counter() - t0
    t_robust = math.nan
    if not args.quick:
        t0 = time.perf_counter()
        baselines["robust"] = optimise_pidnn(PAPER_MODEL, robust=True).controller
        t_robust = time.perf_counter() - t0
    print(f"baselines for the paper's model: nominal design {t_nominal:.1f} s, robust ±20/20/30 % design "
          f"{_f(t_robust, '{:.1f}')} s; sim noise {args.noise:g} RPM; profile {settings.setpoint_rpm:g} → "
          f"{2 * settings.setpoint_rpm:g} → {settings.setpoint_rpm:g} RPM\n", flush=True)

    rows = []
    for i, (name, truth) in enumerate(plants):
        rows.append(bench_plant(name, truth, settings, args.noise, 1000 * (i + 1), baselines))
        r = rows[-1]
        print(f"  {name}: {r['runs']} runs, {r['wall_s']:.0f} s, stopped: {r['stopped']}", flush=True)

    print("\nfinal = the final controller's measured run against the plant's own limit, noise-separated "
          "(servotune.autotune.run_metrics with the closed-loop fit; ratio: worst of the 3 steps / first step / "
          "mean; os: worst overshoot %); raw = the same log as it is, noise included; σ = the residual's noise "
          "[RPM]; max os = the largest raw overshoot of any run; clean = the final controller on the true plant "
          "without noise (what the separation should find); nominal/robust = the paper-model designs on this "
          "plant, noise-free (worst ratio / os %)\n")
    head = (f"{'plant':10} {'K':>6} {'T s':>6} {'L s':>7} | {'runs':>4} {'final':>5} {'stages':>9} | "
            f"{'ratio':>5} {'first':>5} {'mean':>5} {'os %':>5} | {'raw':>5} {'r os':>5} {'σ':>4} {'max os':>6} | "
            f"{'clean':>5} {'c os':>5} | "
            f"{'cover':>5} | {'nominal':>11} | {'robust':>11} | {'exp s':>5} {'design s':>8} {'runs s':>6} "
            f"{'ident s':>7} {'total':>6}")
    print(head)
    print("-" * len(head))
    for r in rows:
        m = r["truth"]
        design_s = sum(v for k, v in r["times"].items() if k.startswith("design_"))
        cells = [f"{r['plant']:10} {m.gain:6.3f} {m.time_constant_s:6.3f} {m.dead_time_s:7.4f} |",
                 f"{r['runs']:4d} {str(r['final_run']):>5} {r['stages']:>9} |",
                 f"{_f(r.get('ratio')):>5} {_f(r.get('first')):>5} {_f(r.get('mean')):>5} {_f(r.get('os')):>5} |",
                 f"{_f(r.get('raw_ratio')):>5} {_f(r.get('raw_os')):>5} {_f(r.get('noise')):>4} {_f(r['max_os']):>6} |",
                 f"{_f(r.get('clean', (None,))[0]):>5} {_f(r.get('clean', (None, None, None))[2]):>5} |",
                 f"{r['cover'][0]}/{r['cover'][1]:<3} |"]
        for key in ("nominal", "robust"):
            v = r.get(key)
            cells.append(f"{(_f(v[0]) + ' / ' + _f(v[2])) if v else '–':>11} |")
        cells.append(f"{r['times'].get('experiments_s', 0):5.1f} {design_s:8.1f} {r['run_s']:6.1f} "
                     f"{r['identify_s']:7.1f} {r['times'].get('total_s', 0):6.1f}")
        print(" ".join(cells))
    corners = [r for r in rows if not r["plant"].startswith("random")]
    ok = [r for r in corners if r.get("ratio") is not None and r["ratio"] <= 1.5 and r["os"] <= 1.0
          and r["runs"] <= 5 and r["max_os"] <= 5.0]
    print(f"\ncorner plants meeting every target (worst ratio <= 1.5, os <= 1 %, <= 5 runs, no run > 5 %): "
          f"{len(ok)}/{len(corners)}")
    first_ok = [r for r in corners if r.get("first") is not None and r["first"] <= 1.5 and r["os"] <= 1.0
                and r["max_os"] <= 5.0]
    print(f"the same with the first step's ratio instead of the worst step's: {len(first_ok)}/{len(corners)}")
    mean_ok = [r for r in corners if r.get("mean") is not None and r["mean"] <= 1.5 and r["os"] <= 1.0
               and r["max_os"] <= 5.0]
    print(f"the same with the mean ratio over the three steps: {len(mean_ok)}/{len(corners)}")
    raw_ok = [r for r in corners if r.get("raw_ratio") is not None and r["raw_ratio"] <= 1.5 and r["raw_os"] <= 1.0
              and r["runs"] <= 5 and r["max_os"] <= 5.0]
    print(f"the same on the logged output as it is (noise included): {len(raw_ok)}/{len(corners)}")
    clean_ok = [r for r in corners if r.get("clean") and r["clean"][0] <= 1.5 and r["clean"][2] <= 1.0
                and r["runs"] <= 5 and r["max_os"] <= 5.0]
    print(f"the same on the final controller re-simulated on the true plant without noise: "
          f"{len(clean_ok)}/{len(corners)}")
    sep = [(r["ratio"] - r["clean"][0], r["os"] - r["clean"][2]) for r in rows if r.get("clean")
           and r.get("ratio") is not None and math.isfinite(r["ratio"])]
    if sep:
        print(f"noise separation against the truth, noise-separated − clean over all plants: worst ratio "
              f"{min(d[0] for d in sep):+.2f} … {max(d[0] for d in sep):+.2f}, overshoot "
              f"{min(d[1] for d in sep):+.2f} … {max(d[1] for d in sep):+.2f} percentage points")
    n_cov = sum(r["cover"][0] for r in rows)
    n_fit = sum(r["cover"][1] for r in rows)
    print(f"closed-loop 95 % intervals holding the truth (K, T and L at once): {n_cov}/{n_fit}")


def setpoint_envelopes(setpoints: list[float], noise_rpm: float, corners: list[int] | None) -> None:
    """Autotune each corner plant at each set-point with the envelope designs of ``servotune autotune``:
    whether a controller is written, and whether it holds its design's envelope on the true plant."""
    plants = corner_plants()
    chosen = [plants[i] for i in corners] if corners is not None else plants
    print(f"set-points {', '.join(f'{v:g}' for v in setpoints)} RPM on {len(chosen)} corner plant(s), sim noise "
          f"{noise_rpm:g} RPM; envelope designs (AutotuneSettings.envelope), the check on each true plant "
          "(servotune.design.envelope.check_envelope at the nominal targets)\n", flush=True)
    written = held = total = 0
    worst_os, worst_settle, t_start = (0.0, ""), (0.0, ""), time.perf_counter()
    for sp in setpoints:
        settings = AutotuneSettings(setpoint_rpm=sp, envelope=True)
        for j, (name, truth) in enumerate(chosen):
            total += 1
            with tempfile.TemporaryDirectory() as folder:
                t0 = time.perf_counter()
                base = int(1000 * (j + 1) + sp)
                result = autotune(lambda i, m=truth, b=base: SimBackend(m, 0.01, noise_rpm=noise_rpm, seed=b + i),
                                  settings, folder)
                wall = time.perf_counter() - t0
            design_s = sum(v for k, v in result.times_s.items() if k.startswith("design_"))
            if result.final_index is None:
                print(f"  {sp:5g} RPM {name}: no controller ({result.stopped}); {wall:.0f} s "
                      f"(designs {design_s:.0f} s)", flush=True)
                continue
            written += 1
            data = result.final_data
            controller = controller_from_dict(data)
            env = Envelope.from_dict(data["envelope"])
            check = check_envelope(controller, truth, env)
            worst = check.worst()
            held += check.ok
            case = f"{sp:g} RPM {name}"
            worst_os = max(worst_os, (worst["overshoot_percent"], case))
            worst_settle = max(worst_settle, (worst["settle_over_allowed"], case))
            print(f"  {sp:5g} RPM {name}: controller written (run {result.final_index} of {len(result.iterations)}); "
                  f"envelope 0-{env.setpoint_max_rpm:g} RPM on the true plant: {'holds' if check.ok else 'misses'} "
                  f"({worst['misses']} of {worst['steps']} steps miss; worst overshoot "
                  f"{worst['overshoot_percent']:.2f} %, settling/allowed {worst['settle_over_allowed']:.2f}, "
                  f"sse/allowed {worst['sse_over_allowed']:.2f}); "
                  f"{wall:.0f} s (designs {design_s:.0f} s)", flush=True)
    print(f"\ncontroller written: {written} of {total}; the envelope held on its own plant: {held} of {total}")
    if written:
        print(f"worst on the true plants: overshoot {worst_os[0]:.2f} % ({worst_os[1]}; target 2 %), settling/allowed "
              f"{worst_settle[0]:.2f} ({worst_settle[1]}; target 1); the designs aim at "
              f"{AutotuneSettings().envelope_design_overshoot_percent:g} % and "
              f"{AutotuneSettings().envelope_design_settle_fraction:g} of the allowance")
    print(f"wall time {time.perf_counter() - t_start:.0f} s")


if __name__ == "__main__":
    main()
