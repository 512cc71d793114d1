"""Benchmark of the staged PIDNN search against the physical limit and the baselines, all measured in this run.

Sections (Ts 10 ms, ±10 V, every number from the exact hard-saturation simulation of
``servotune.kernel.simulate`` scored by ``servotune.design.metrics`` on the full 5 s / 15 s scenarios, never from an
optimiser's objective):

1. ``nominal``: ``optimise_pidnn`` on the paper's model (K 0.946, T 0.4425 s, L 0.0325 s): wall
   time against the 10 s target, per segment overshoot, settling, the held-input limit k*, the
   target sample max(⌊1.3·k*⌋, k* + 2) and the settling ratio (against the sampled continuous
   bound); the Kuhn PID and the 2-DOF PID of ``optimise_pid`` beside it.
2. ``ablation``: each stage of the default stage list switched off in turn (and the CMA-ES
   stage added), on the paper's model and the first ``--ablation-plants`` held-out plants: worst
   ratio, margin, targets met, time.
3. ``heldout``: 12 plants drawn with seed 2026 from K 0.5–2, T 0.1–1 s, L 0.005–0.1 s (the
   draw of tests/design/test_heldout.py): targets met per plant, design time.
4. ``robust``: ``optimise_pidnn(robust=True)`` over the 3×3×3 grid (K ±20 %, T ±20 %, L ±30 %)
   against < 60 s, worst overshoot (≤ 5 %), worst settling ratio (≤ 4.65), the binding plants,
   and the 2-DOF PID optimised by the same stages in the same run; ``--robust-seeds N`` adds
   the PIDNN's result for seeds 1..N.

The share of designs whose returned candidate comes from a converged IPOPT solve is printed last.

    python3 bench/design_opt.py [--sections nominal,ablation,heldout,robust] [--ablation-plants N]
                                [--robust-seeds N] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time
from pathlib import Path

import numpy as np

from servotune.design.kuhn import kuhn_pid
from servotune.design.optimise import optimise_pid, optimise_pidnn, robust_model_set, verify
from servotune.design.reachability import CONVERGED
from servotune.design.search import STAGES_NOMINAL, SearchSettings
from servotune.design.zoh_limit import zoh_settling_limit
from servotune.kernel.model import PAPER_MODEL, FopdtModel
from servotune.kernel.pid import PidController

SEGMENTS = ("step", "accelerate", "decelerate")
STEPS_V = {"step": (0.0, 1.0), "accelerate": (1.0, 2.0), "decelerate": (2.0, 1.0)}
TS = 0.01
HELDOUT_SEED = 2026
SECTIONS = ("nominal", "ablation", "heldout", "robust")


def heldout_plants(n: int = 12, seed: int = HELDOUT_SEED) -> list[FopdtModel]:
    """The held-out draw (the same as tests/design/test_heldout.py)."""
    rng = np.random.default_rng(seed)
    return [FopdtModel(float(rng.uniform(0.5, 2.0)), float(rng.uniform(0.1, 1.0)), float(rng.uniform(0.005, 0.1)))
            for _ in range(n)]


def _fmt(x, spec=".3g"):
    return "—" if x is None or (isinstance(x, float) and not math.isfinite(x)) else format(x, spec)


def _targets(model: FopdtModel) -> dict:
    out = {}
    for name, (r0, r1) in STEPS_V.items():
        k = zoh_settling_limit(model, r0, r1, 0.02 * abs(r1 - r0), TS).samples
        out[name] = (k, max(math.floor(1.3 * k), k + 2))
    return out


def verdict(model: FopdtModel, nominal: dict) -> tuple[bool, list[str]]:
    """Nominal targets on the verified metrics: overshoot ≤ 0.5 %, settled by the target sample,
    |sse| < 0.5 RPM; load recovery ≤ 0.3 s where L ≤ 50 ms and T ≤ 0.5 s."""
    misses = []
    for name, (k, target) in _targets(model).items():
        s = nominal[name]
        if s["overshoot_percent"] > 0.5:
            misses.append(f"{name} overshoot {s['overshoot_percent']:.3f} %")
        settled = s["settling_time_s"]
        if settled is None or round(settled / TS) > target:
            misses.append(f"{name} settles at sample {_fmt(None if settled is None else round(settled / TS))} "
                          f"(k* {k}, target {target})")
        if abs(s["steady_state_error_rpm"]) >= 0.5:
            misses.append(f"{name} sse {s['steady_state_error_rpm']:.3f} RPM")
    rec = nominal["load"].get("recovery_time_s")
    if model.dead_time_s <= 0.05 and model.time_constant_s <= 0.5 and (rec is None or rec > 0.3 + 1e-9):
        misses.append(f"load recovery {_fmt(rec)} s")
    if abs(nominal["load"]["steady_state_error_rpm"]) >= 0.5:
        misses.append(f"load sse {nominal['load']['steady_state_error_rpm']:.3f} RPM")
    return not misses, misses


def _segment_table(title: str, model: FopdtModel, nominal: dict) -> list[str]:
    targets = _targets(model)
    lines = [title, f"  {'segment':<11} {'overshoot %':>11} {'settled':>7} {'k*':>4} {'target':>6} {'bound':>5} "
                    f"{'ratio':>6} {'sse RPM':>8} {'recovery s':>10}"]
    for name in (*SEGMENTS, "load"):
        s = nominal.get(name)
        if s is None:
            continue
        k, target = targets.get(name, (None, None))
        settled = s["settling_time_s"]
        bound = s["bound_settling_time_s"]
        lines.append(f"  {name:<11} {_fmt(s['overshoot_percent'], '.3f'):>11} "
                     f"{_fmt(None if settled is None else round(settled / TS), 'd'):>7} {_fmt(k, 'd'):>4} "
                     f"{_fmt(target, 'd'):>6} {_fmt(None if bound is None else round(bound / TS), 'd'):>5} "
                     f"{_fmt(s['settling_ratio'], '.3f'):>6} {s['steady_state_error_rpm']:>8.3f} "
                     f"{_fmt(s.get('recovery_time_s')):>10}")
    return lines


def _worst_ratio(nominal: dict) -> float:
    return max(nominal[n]["settling_ratio"] or math.inf for n in SEGMENTS)


class _Tally:
    """Which designs returned a candidate from a converged IPOPT solve."""

    def __init__(self) -> None:
        self.rows: list[tuple[str, str]] = []

    def add(self, label: str, result) -> None:
        self.rows.append((label, result.status))

    def line(self) -> str:
        n = len(self.rows)
        ok = sum(s in CONVERGED for _, s in self.rows)
        others = [f"{lbl}: {s}" for lbl, s in self.rows if s not in CONVERGED]
        tail = f"; others: {'; '.join(others)}" if others else ""
        return (f"IPOPT status of the returned candidate: {ok}/{n} converged "
                f"({100.0 * ok / max(n, 1):.0f} %; target >= 90 %)" + tail)


def section_nominal(out: dict, tally: _Tally) -> None:
    model = PAPER_MODEL
    print("== nominal, paper model")
    t = time.perf_counter()
    nn = optimise_pidnn(model)
    nn_wall = time.perf_counter() - t
    tally.add("nominal paper", nn)
    nom = nn.verification.nominal()
    ok, misses = verdict(model, nom)
    times = ", ".join(f"{k} {v:.2f} s" for k, v in nn.stage_times_s.items())
    print(f"pidnn-opt: {nn_wall:.2f} s wall ({times}); returned {nn.start}, IPOPT {nn.status}, objective "
          f"{_fmt(nn.objective, '.5g')}; target < 10 s: ratio {nn_wall / 10.0:.2f}")
    print("\n".join(_segment_table("pidnn-opt (verified, full scenarios; samples from each event)", model, nom)))
    print("  targets met" if ok else "  targets missed: " + "; ".join(misses))
    g = kuhn_pid(model)
    kuhn_nom = verify(PidController(g.kp, g.ki, g.kd), [model]).nominal()
    print("\n".join(_segment_table(f"Kuhn PID (Kp {g.kp:.4f}, Ki {g.ki:.4f}, Kd {g.kd:.5f})", model, kuhn_nom)))
    t = time.perf_counter()
    pid = optimise_pid(model)
    pid_wall = time.perf_counter() - t
    pid_nom = pid.verification.nominal()
    c = pid.controller
    print("\n".join(_segment_table(f"2-DOF PID, same stages without IPOPT ({pid_wall:.2f} s; Kp {c.kp:.3f}, Ki "
                                   f"{c.ki_per_s:.3f}, Kd {c.kd_s:.4f}, b {c.setpoint_weight_p:.3f})", model, pid_nom)))
    w_nn, w_pid, w_kuhn = _worst_ratio(nom), _worst_ratio(pid_nom), _worst_ratio(kuhn_nom)
    print(f"worst settling ratio: pidnn-opt {w_nn:.3f}, 2-DOF PID {w_pid:.3f}, Kuhn {w_kuhn:.3f}; "
          f"2-DOF PID/pidnn-opt {w_pid / w_nn:.2f}x, Kuhn/pidnn-opt {w_kuhn / w_nn:.1f}x")
    out["nominal"] = {"pidnn_opt": {"wall_s": nn_wall, "result": nn.to_dict(), "targets_met": ok, "misses": misses},
                      "pid_2dof": {"wall_s": pid_wall, "result": pid.to_dict()}, "kuhn": kuhn_nom}


ABLATION = {
    "default": STAGES_NOMINAL,
    "no ipopt": ("presearch", "tighten", "polish"),
    "+ tighten": STAGES_NOMINAL + ("tighten",),
    "+ polish": STAGES_NOMINAL + ("polish",),
    "+ cma": ("presearch", "cma", "ipopt"),
}


def section_ablation(out: dict, n_plants: int, tally: _Tally) -> None:
    plants = [("paper", PAPER_MODEL)] + [(f"held-out #{i + 1}", m) for i, m in enumerate(heldout_plants()[:n_plants])]
    print(f"\n== ablation (stage off -> result and time), {len(plants)} plant(s)")
    print(f"  {'stages':<11} {'plant':<12} {'met':>4} {'margin':>7} {'worst ratio':>11} {'time s':>7}  returned")
    out["ablation"] = {}
    for label, stages in ABLATION.items():
        rows = []
        for name, m in plants:
            t = time.perf_counter()
            r = optimise_pidnn(m, settings=SearchSettings(stages=stages))
            wall = time.perf_counter() - t
            if label == "default":
                tally.add(f"ablation {name}", r)
            ok, _ = verdict(m, r.verification.nominal())
            rows.append({"plant": name, "met": ok, "margin": r.polish[0], "worst_ratio": _worst_ratio(
                r.verification.nominal()), "wall_s": wall, "returned": r.start, "status": r.status})
            print(f"  {label:<11} {name:<12} {'yes' if ok else 'no':>4} {r.polish[0]:>7.3f} "
                  f"{_fmt(rows[-1]['worst_ratio'], '.3f'):>11} {wall:>7.2f}  {r.start} ({r.status})")
        met = sum(r["met"] for r in rows)
        print(f"  {label:<11} {'all':<12} {met:>4}/{len(rows)} met, {sum(r['wall_s'] for r in rows):.1f} s in all")
        out["ablation"][label] = rows


def section_heldout(out: dict, tally: _Tally) -> None:
    plants = heldout_plants()
    print(f"\n== held-out plants (seed {HELDOUT_SEED}: K 0.5-2, T 0.1-1 s, L 0.005-0.1 s)")
    rows = []
    for i, m in enumerate(plants):
        t = time.perf_counter()
        r = optimise_pidnn(m)
        wall = time.perf_counter() - t
        tally.add(f"held-out #{i + 1}", r)
        nom = r.verification.nominal()
        ok, misses = verdict(m, nom)
        samples = {t_["event"]: (t_["limit_samples"], t_["target_sample"], t_["settled_sample"]) for t_ in r.targets}
        print(f"#{i + 1:<2} K {m.gain:.3f} T {m.time_constant_s:.3f} L {m.dead_time_s:.3f}: {wall:5.1f} s, margin "
              f"{r.polish[0]:.3f}, {r.status}; k*/target/settled "
              + ", ".join(f"{s} {v[0]}/{v[1]}/{_fmt(v[2], 'd')}" for s, v in samples.items() if s != "load")
              + f", load recovery {_fmt(nom['load'].get('recovery_time_s'))} s; "
              + ("met" if ok else "MISSED: " + "; ".join(misses)))
        rows.append({"model": m.to_dict(), "wall_s": wall, "met": ok, "misses": misses, "margin": r.polish[0],
                     "status": r.status, "targets": list(r.targets)})
    n_ok = sum(r["met"] for r in rows)
    print(f"held-out: {n_ok}/{len(rows)} meet every target; design time max {max(r['wall_s'] for r in rows):.1f} s, "
          f"median {float(np.median([r['wall_s'] for r in rows])):.1f} s (target <= 10 s each)")
    out["heldout"] = rows


def _binding(result, worst: dict) -> list[str]:
    """The models whose step is at the worst ratio or within 0.05 % of the worst overshoot."""
    names = []
    for m, segs in zip(result.verification.models, result.verification.segments):
        s = next(x for x in segs["step"] if x["name"] == "step")
        tags = []
        if s["settling_ratio"] is not None and s["settling_ratio"] >= worst["settling_ratio"] - 1e-9:
            tags.append(f"settling {s['settling_ratio']:.3f}")
        if s["overshoot_percent"] >= worst["overshoot_percent"] - 0.05:
            tags.append(f"overshoot {s['overshoot_percent']:.2f} %")
        if tags:
            names.append(f"K {m.gain:.4g} T {m.time_constant_s:.4g} L {m.dead_time_s:.4g} ({', '.join(tags)})")
    return names


def section_robust(out: dict, tally: _Tally, extra_seeds: int = 0) -> None:
    model = PAPER_MODEL
    models = robust_model_set(model)
    print(f"\n== robust, {len(models)}-plant grid (K ±20 %, T ±20 %, L ±30 %) around the paper's model")
    out["robust"] = {}
    for label, fn in (("pidnn-opt 2-3-1", optimise_pidnn), ("2-DOF PID", optimise_pid)):
        t = time.perf_counter()
        r = fn(model, robust=True)
        wall = time.perf_counter() - t
        if fn is optimise_pidnn:
            tally.add("robust", r)
        w = r.verification.worst()["step"]
        n = r.verification.nominal()["step"]
        times = ", ".join(f"{k} {v:.1f} s" for k, v in r.stage_times_s.items())
        print(f"{label}: {wall:.1f} s wall ({times}; target < 60 s: ratio {wall / 60.0:.2f}); returned {r.start}, "
              f"{r.status}")
        print(f"  200 RPM step: worst overshoot {w['overshoot_percent']:.2f} % (target <= 5), worst settling ratio "
              f"{_fmt(w['settling_ratio'], '.3f')} (target <= 4.65), unsettled {w['unsettled_models']}; nominal ratio "
              f"{_fmt(n['settling_ratio'], '.3f')}, nominal overshoot {n['overshoot_percent']:.2f} %")
        binding = _binding(r, w)
        print("  binding plants: " + "; ".join(binding))
        out["robust"][label] = {"wall_s": wall, "result": r.to_dict(), "binding": binding}
    # The search is seeded; other seeds show how much the default's result owes to its start.
    for seed in range(1, extra_seeds + 1):
        t = time.perf_counter()
        r = optimise_pidnn(model, robust=True, seed=seed)
        wall = time.perf_counter() - t
        w = r.verification.worst()["step"]
        print(f"pidnn-opt 2-3-1, seed {seed}: worst settling ratio {_fmt(w['settling_ratio'], '.3f')}, worst overshoot "
              f"{w['overshoot_percent']:.2f} %, {r.status}, {wall:.1f} s")
        out["robust"][f"pidnn-opt 2-3-1 seed {seed}"] = {"wall_s": wall, "result": r.to_dict()}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--sections", default=",".join(SECTIONS), help=f"comma-separated, from {', '.join(SECTIONS)}")
    ap.add_argument("--ablation-plants", type=int, default=2, metavar="N",
                    help="held-out plants in the ablation besides the paper's model (default 2)")
    ap.add_argument("--robust-seeds", type=int, default=0, metavar="N",
                    help="robust section: also design with seeds 1..N (default 0)")
    ap.add_argument("--json", help="write every measured number to this file")
    args = ap.parse_args(argv)
    sections = [s.strip() for s in args.sections.split(",") if s.strip()]
    unknown = [s for s in sections if s not in SECTIONS]
    if unknown:
        ap.error(f"unknown section(s) {unknown}")
    out: dict = {"load_average_1_5_15": list(os.getloadavg())}
    # Wall times depend on what else runs: the load is printed so that a reader can judge them.
    print(f"load average at start {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores")
    tally = _Tally()
    if "nominal" in sections:
        section_nominal(out, tally)
    if "ablation" in sections:
        section_ablation(out, args.ablation_plants, tally)
    if "heldout" in sections:
        section_heldout(out, tally)
    if "robust" in sections:
        section_robust(out, tally, args.robust_seeds)
    print("\n" + tally.line())
    print(f"load average at end {os.getloadavg()[0]:.2f} (1 min), {os.getloadavg()[1]:.2f} (5 min)")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=2, default=str))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
