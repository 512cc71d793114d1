# ---
# jupyter:
#   jupytext:
#     formats: py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
#   kernelspec:
#     display_name: Python 3
#     language: python
#     name: python3
# ---

# %% [markdown]
# # 5 · Autotune on a simulated corner plant
#
# The autotune (`servotune.autotune`) tunes a controller on a rig it knows only through the logs of
# the runs it makes. This notebook runs the library's default, the paper's scenarios and the PIDNN;
# `servotune autotune` designs for the whole operating envelope (`AutotuneSettings(envelope=True)`)
# and, by default, the 2-DOF PID the pipeline recommends (`--design pidnn` keeps the network):
#
# 1. a short **probe** step, then a **step experiment** from rest to the input that holds the
#    set-point, identified with 95 % intervals;
# 2. a **robust design** over those intervals widened by a margin for unmodelled change
#    (K ±10 %, T ±10 %, L ±20 %), verified in simulation on the box's centre and corners;
# 3. a **closed-loop run** over the profile (200 → 400 → 200 RPM), re-identified from its log with
#    the known controller (`servotune.sysid.closed_loop`);
# 4. the model set **narrowed** to the new intervals and a **redesign**, while the measured settling
#    ratio improves; an unsafe run would roll back to the last verified controller.
#
# The plant here is the corner K +20 %, T −20 %, L +30 % of the paper's model, with 0.5 RPM tacho
# noise; the tool never sees it. To keep the notebook short the robust design runs on a reduced
# budget (1 000 pre-search candidates and one outer-loop level instead of 20 000 and six; at
# most three runs); the command's defaults are what `bench/autotune.py` measures.

# %%
import tempfile
from pathlib import Path

try:
    import servotune.runtime  # noqa: F401
except ImportError as exc:  # sysid/, design/, runtime/ are servotune.* only once installed
    raise ImportError("servotune is not installed: run `pip install -e .` in the repository first") from exc

import pandas as pd
from IPython.display import Image, Markdown, display

from servotune.autotune import AutotuneSettings, autotune, run_metrics
from servotune.autotune_report import write_report
from servotune.kernel.model import PAPER_MODEL, RPM_PER_VOLT, FopdtModel
from servotune.plots.style import pyplot, save_figure
from servotune.runtime.backends import SimBackend

OUT = Path(tempfile.mkdtemp(prefix="servotune-nb05-"))
TRUTH = FopdtModel(PAPER_MODEL.gain * 1.2, PAPER_MODEL.time_constant_s * 0.8, PAPER_MODEL.dead_time_s * 1.3)
settings = AutotuneSettings(robust_candidates=1000, robust_tighten_steps=1, max_iterations=3,
                            closed_loop_noise_draws=16)


def backend(i):
    # The i-th rig step gets a fresh simulated rig (from rest) with its own noise stream.
    return SimBackend(TRUTH, settings.sample_time_s, noise_rpm=0.5, seed=500 + i)


result = autotune(backend, settings, OUT, progress=lambda text: print(text) if "level" not in text else None)
print("stopped:", result.stopped, "| final controller: run", result.final_index)

# %% [markdown]
# ## Each iteration
#
# The design set each run was built for, what the simulation predicted over it, the plant the
# run's log identifies (closed loop, 95 % intervals), and the measured metrics against that
# plant's physical limit: noise-separated by the closed-loop fit (never below what the log shows
# beyond 4.5 σ of the noise), and raw, the log as it is, whose noise peaks read as overshoot.

# %%
rows = []
for it in result.iterations:
    m = it.fit_model
    rows.append({"run": it.index, "design": it.design.stage,
                 "set K": "[{:.3f}, {:.3f}]".format(*it.design.box.intervals["K"]),
                 "set L s": "[{:.4f}, {:.4f}]".format(*it.design.box.intervals["L"]),
                 "predicted os %": round(it.design.predicted["centre_overshoot_percent"], 2),
                 "closed-loop K": round(m.gain, 4), "T s": round(m.time_constant_s, 4), "L s": round(m.dead_time_s, 5),
                 "measured os %": round(it.overshoot_percent, 2), "mean ratio": round(it.mean_ratio, 2),
                 "worst ratio": round(it.settling_ratio, 2), "raw os %": round(it.raw_overshoot_percent, 2),
                 "raw worst ratio": round(it.raw_settling_ratio, 2), "outcome": it.outcome,
                 "design s": round(it.design.time_s, 1)})
pd.DataFrame(rows).set_index("run")

# %% [markdown]
# The same runs scored against the **true** plant's limit (which only this notebook knows): the
# autotune's own ratios used the identified plant, and the two agree because the closed-loop
# estimates are close to the truth.

# %%
truth_rows = []
for it in result.iterations:
    m = run_metrics(it.signals, TRUTH, settings, it.fitted_y)  # noise-separated, as the autotune measures
    truth_rows.append(
        {
            "run": it.index,
            "first-step ratio": m.first_ratio,
            "mean ratio": round(m.mean_ratio, 3),
            "worst ratio": round(m.worst_ratio, 3),
            "overshoot %": round(m.overshoot_percent, 2),
            "truth in the 95 % intervals": all(
                lo <= v <= hi
                for (lo, hi), v in zip(it.fit_ci95.values(), (TRUTH.gain, TRUTH.time_constant_s, TRUTH.dead_time_s))
            ),
        }
    )
pd.DataFrame(truth_rows).set_index("run")

# %% [markdown]
# ## The report's figure
#
# Top: each run after every set-point change, with the ±2 % band and the limit of the last
# identified plant. Bottom: the step experiment's and each closed-loop estimate with its 95 %
# interval; the shaded boxes are the model sets the runs were designed for (the first one wide,
# the narrowed ones far smaller).

# %%
write_report(result, OUT)
display(Image(filename=str(OUT / "autotune.png")))

# %% [markdown]
# ## The whole first run against the final one

# %%
plt = pyplot()
fig, ax = plt.subplots(figsize=(9, 3.5))
for it in (result.iterations[0], next(i for i in result.iterations if i.index == result.final_index)):
    t, r, y, u = it.signals
    ax.plot(t, y * RPM_PER_VOLT, label=f"run {it.index} ({it.design.stage})")
ax.plot(t, r * RPM_PER_VOLT, "k", lw=0.8, label="set-point")
ax.set_xlabel("t [s]")
ax.set_ylabel("speed [RPM]")
ax.legend()
save_figure(fig, OUT / "runs.png")
display(Image(filename=str(OUT / "runs.png")))

# %% [markdown]
# The report the command writes next to the logs and controller files (`OUT/report.md`):

# %%
print(sorted(p.name for p in OUT.iterdir()))
display(Markdown((OUT / "report.md").read_text().split("## Iterations")[0]))
