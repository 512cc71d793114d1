"""Benchmark: the pipeline's controllers over the operating envelope, against the paper-only designs.

Runs ``servotune pipeline`` on the bundled record twice in this process: first with
``--no-envelope`` (the paper's scenarios and the paper's network: the baseline, what the project
shipped before), then with the default envelope (the designs hold every set-point and step of
the envelope, with the I neuron's back-calculation). For each it prints

* per step size from rest (the issue's table): overshoot and the speed reached, on the
  identified model, for the recommended and the nominal PIDNN;
* the envelope check (``servotune.design.envelope``), including seeded random step sizes that
  no test names: on the identified model at the nominal targets and on the 8 corners of the
  K ±20 %, T ±20 %, L ±30 % box at the robust targets: worst overshoot, settling / allowed,
  steady-state error / allowed, steps met;
* the small-signal margins (GM, PM, Ms, Mt) on the model and the worst over the corners;
* the paper's scenarios: the nominal design's worst settling ratio over the 200/400 RPM profile
  and the recommended design's worst ratio on the 27-model grid (the regression check);
* the wall time of each pipeline and their ratio (the envelope's cost), measured in the same run.

    python3 bench/envelope.py [--out DIR] [--random-steps 8] [--seed 0] [--nominal]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from servotune.design.envelope import (
    Envelope,
    EnvelopeTargets,
    box_corners,
    check_envelope,
    simulate_steps,
)
from servotune.design.margins import margins_over
from servotune.kernel.controller_file import load_controller_file
from servotune.kernel.model_file import load_model
from servotune.pipeline import PipelineOptions, run_pipeline

DATA = Path(__file__).resolve().parents[1] / "data" / "ce110_step.csv"
FROM_REST_RPM = (20.0, 50.0, 100.0, 200.0, 400.0, 800.0, 1200.0)


def _run(out: Path, envelope: bool, nominal: bool) -> tuple[float, dict]:
    t0 = time.perf_counter()
    res = run_pipeline(DATA, out, PipelineOptions(envelope=envelope, nominal=nominal))
    return time.perf_counter() - t0, res.summary


def _profile_worst(summary: dict, key: str) -> float:
    rows = summary["controllers"][key]["metrics"]["profile"]
    return max(r["settling_ratio"] for r in rows if r["settling_ratio"] is not None)


def _report(name: str, folder: Path, summary: dict, env: Envelope, extra: list[float]) -> None:
    model = load_model(folder / "model.json", 0.01)
    corners = box_corners(model)
    print(f"\n=== {name}")
    keys = [k for k in ("recommended", "pidnn_opt") if (folder / f"{k}.json").exists()]
    for key in keys:
        ctrl, _ = load_controller_file(folder / f"{key}.json")
        steps = simulate_steps(ctrl, model, [(0.0, s) for s in FROM_REST_RPM if s <= env.setpoint_max_rpm + 1e-9]
                               + [(0.0, s) for s in FROM_REST_RPM if s > env.setpoint_max_rpm])
        print(f"{key}: step from rest   " + "  ".join(f"{s.to_rpm:>6g}" for s in steps))
        print(f"{key}: overshoot %      " + "  ".join(f"{s.overshoot_percent:>6.2f}" for s in steps))
        print(f"{key}: final speed RPM  " + "  ".join(f"{s.to_rpm - s.steady_state_error_rpm:>6.1f}" for s in steps))
        sizes = np.arange(10.0, env.step_max_rpm + 1e-9, 10.0)
        top = env.setpoint_max_rpm
        sweep = simulate_steps(ctrl, model, [(0.0, x) for x in sizes] + [(x, 0.0) for x in sizes]
                               + [(top - x, top) for x in sizes] + [(top, top - x) for x in sizes])
        met = sum(r.ok_overshoot and r.ok_settling and r.ok_sse for r in sweep)
        print(f"{key}: nominal sweep every 10 RPM from rest, to rest and at the top: {met} of {len(sweep)} met")
        nom = check_envelope(ctrl, model, env, extra_sizes_rpm=extra).worst()
        rob = check_envelope(ctrl, corners, env, EnvelopeTargets.robust(), extra_sizes_rpm=extra).worst()
        for label, w in (("nominal model", nom), ("8 corners    ", rob)):
            print(f"{key}: envelope {label}: overshoot {w['overshoot_percent']:.2f} %, settling/allowed "
                  f"{w['settle_over_allowed']:.3f}, sse/allowed {w['sse_over_allowed']:.3f}, "
                  f"steps met {w['steps'] - w['misses']} of {w['steps']}")
        try:
            m = margins_over(ctrl, [model, *corners])
            n, wm = m["nominal"], m["worst"]
            print(f"{key}: margins on the model GM {n['gain_margin']:.2f} PM {n['phase_margin_deg']:.1f}° "
                  f"Ms {n['ms']:.2f} Mt {n['mt']:.2f}; worst over the corners GM {wm['gain_margin']:.2f} "
                  f"PM {wm['phase_margin_deg']:.1f}° Ms {wm['ms']:.2f} Mt {wm['mt']:.2f}")
        except (TypeError, ValueError):
            pass
    print(f"paper profile, nominal design worst settling ratio: {_profile_worst(summary, 'pidnn_opt'):.3f} "
          "(target <= 1.5)")
    rec = summary["recommended"]
    print(f"paper step, recommended worst ratio on the 27-grid: {rec['worst_settling_ratio_default_grid']:.3f} "
          f"(target <= 5.0), worst overshoot {rec['worst_overshoot_percent_default_grid']:.2f} %")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", metavar="DIR", default=None, help="keep the two pipeline folders here")
    ap.add_argument("--random-steps", type=int, default=8, help="seeded random step sizes added to the check")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--nominal", action="store_true", help="skip the robust designs (faster)")
    args = ap.parse_args(argv)
    base = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="bench-envelope-"))
    t_base, s_base = _run(base / "paper-only", False, args.nominal)
    t_env, s_env = _run(base / "envelope", True, args.nominal)
    env = Envelope.from_dict(s_env["envelope"]["envelope"])
    rng = np.random.default_rng(args.seed)
    extra = sorted(float(round(x)) for x in np.exp(rng.uniform(np.log(env.step_min_rpm),
                                                               np.log(env.step_max_rpm), args.random_steps)))
    print(f"envelope: {json.dumps(env.to_dict())}")
    print(f"random step sizes [RPM] (seed {args.seed}): {', '.join(f'{x:g}' for x in extra)}")
    _report("baseline: --no-envelope (the paper's scenarios, the paper's network)", base / "paper-only", s_base,
            env, extra)
    _report("envelope design (default)", base / "envelope", s_env, env, extra)
    print(f"\npipeline time: baseline {t_base:.1f} s, envelope {t_env:.1f} s, ratio {t_env / t_base:.2f}")
    print(f"folders: {base}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
