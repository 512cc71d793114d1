"""The autotune's report: ``report.md``, ``autotune.png`` and ``autotune.json`` from an :class:`AutotuneResult`."""

from __future__ import annotations

import json
import math
from pathlib import Path

from servotune.autotune import PARAMETERS, AutotuneResult
from servotune.kernel.model import RPM_PER_VOLT

REPORT_FILES = ("report.md", "autotune.png", "autotune.json")
ZOOM_S = 0.4  # the response panels: the first 0.4 s after each set-point change (a few × the limit)


def _fmt(x, digits: int = 4) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "–"
    return f"{x:.{digits}g}"


def _interval(lo_hi) -> str:
    return f"[{lo_hi[0]:.4g}, {lo_hi[1]:.4g}]"


def _open_loop_lines(result: AutotuneResult) -> list[str]:
    """The report's open-loop identification: the probe, the step experiment and its model."""
    ident = result.step_identification
    lines = ["## Open-loop identification", "",
             f"Probe (`probe.csv`): K {result.probe_model.gain:.4g}, T {result.probe_model.time_constant_s:.4g} s, "
             f"L {result.probe_model.dead_time_s:.4g} s. Step experiment (`step.csv`, `model_step.json`): "
             f"fit {_fmt(ident.get('fit_percent'), 3)} %.", "",
             "| | estimate | 95 % interval |", "|---|---|---|"]
    for p in PARAMETERS:
        ci = (ident.get("ci95") or {}).get(p)
        lines.append(f"| {p} | {ident[p]:.5g} | {_interval(ci) if ci else '–'} |")
    plan, structure = ident.get("step_experiment"), ident.get("structure")
    if plan:
        lines += ["", f"The step experiment: {plan['from_v']:.4g} V held from rest, then {plan['steps']} step(s) "
                  f"between it and {plan['to_v']:.4g} V, {plan['at_s']:.3g} s each; identified from "
                  f"{plan['fit_from_s']:.3g} s."]
    if structure:
        lines += [f"A second lag is significant (likelihood-ratio statistic {ident['second_lag']['statistic']:.0f}): "
                  f"the structure model P2D K {structure['K']:.4g}, T1 {structure['T1']:.4g} s, T2 "
                  f"{structure['T2']:.4g} s, L {structure['L']:.4g} s verifies every design and predicts its "
                  "overshoot."]
    return lines


def _envelope_lines(result: AutotuneResult) -> list[str]:
    """The envelope each design was verified on (its design set's centre), when there is one."""
    rows = [(it, it.design.predicted["envelope"]) for it in result.iterations if "envelope" in it.design.predicted]
    if not rows:
        return []
    aim = rows[0][1].get("design_targets") or {}
    out = ["", "The operating envelope on each design set's centre at the nominal targets (2 % overshoot, "
           "settled by max(2 × the held-input limit, 0.3 s)): required by the verification. The designs aim at "
           f"{_fmt(aim.get('overshoot_percent'), 3)} % and {_fmt(aim.get('limit_ratio'), 3)} × the limit, "
           f"{_fmt(aim.get('settle_floor_s'), 3)} s (a margin for the plant off the centre).", "",
           "| run | holds | worst overshoot % | settling / allowed | sse / allowed | steps missed |",
           "|---|---|---|---|---|---|"]
    for it, env in rows:
        out.append(f"| {it.index} | {'yes' if env['ok'] else 'no'} | {_fmt(env['overshoot_percent'], 3)} | "
                   f"{_fmt(env['settle_over_allowed'], 3)} | {_fmt(env['sse_over_allowed'], 3)} | "
                   f"{env['misses']} of {env['steps']} |")
    return out


def report_text(result: AutotuneResult) -> str:
    """The Markdown report (every number from ``result``)."""
    s = result.settings
    top = 2 * s.setpoint_rpm if s.profile_top_rpm is None else s.profile_top_rpm
    lines = ["# servotune autotune", "",
             f"Set-point {s.setpoint_rpm:g} RPM (profile {s.setpoint_rpm:g} → {top:g} → "
             f"{s.setpoint_rpm:g} RPM, {s.segment_s:g} s each), band ±{s.band_percent:g} %, clamp "
             f"±{s.u_limit_v:g} V, overshoot ceiling {s.overshoot_ceiling_percent:g} %, at most "
             f"{s.max_iterations} closed-loop runs.", "",
             f"**Stopped:** {result.stopped or '–'}. ",
             *([f"**The output may still be driven at {result.output_may_be_v:g} V: a final 0 V write failed. "
                "Switch the CE110 drive off and run `servotune zero --backend daq`.**", ""]
               if result.output_may_be_v is not None else []),
             (f"**Final controller:** iteration {result.final_index} (`controller.json`)." if result.final_index
              else "**No controller ran safely: no `controller.json` was written.**"), "",
             *_open_loop_lines(result)]
    lines += [
        "",
        "## Iterations",
        "",
        "Each run's metrics are measured on its log against the physical limit (`servotune.design.bounds`) of the "
        "plant identified from that log (closed loop, `servotune.sysid.closed_loop`: the indirect output-error fit "
        "with the known controller). Ratio = settling time / limit over the set-point steps (the mean is "
        "what the autotune compares from run to run); "
        "'predicted' is the verification in simulation over the design's model set (its centre and "
        "eight corners); 'predicted overshoot' the centre's, or the structure model's when there is one. "
        "Overshoot and ratios are noise-separated (`servotune.autotune.run_metrics`: the "
        "closed-loop fit's output, never below what the log shows beyond 4.5 σ of its residual); 'raw' is "
        "the log as it is, noise included, and σ the residual's noise. The overshoot ceiling is held on "
        "the raw peak.",
        "",
        "| run | design | design set (K; T s; L s) | predicted worst overshoot % / ratio | predicted overshoot % "
        "| closed-loop K, T s, L s (95 %) | measured overshoot % | first-step ratio | mean ratio | worst ratio | "
        "raw overshoot % / worst ratio | σ RPM | outcome |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for it in result.iterations:
        box = "; ".join(_interval(it.design.box.intervals[p]) for p in PARAMETERS)
        pred = it.design.predicted
        fit = "–" if it.fit_model is None else ", ".join(
            f"{v:.4g} {_interval(it.fit_ci95[p])}" for p, v in
            zip(PARAMETERS, (it.fit_model.gain, it.fit_model.time_constant_s, it.fit_model.dead_time_s)))
        lines.append(f"| {it.index} | {it.design.stage} | {box} | {_fmt(pred['worst_overshoot_percent'], 3)} / "
                     f"{_fmt(pred['worst_settling_ratio'], 3)} | {_fmt(pred.get('predicted_overshoot_percent'), 3)} | "
                     f"{fit} | {_fmt(it.overshoot_percent, 3)} | "
                     f"{_fmt(it.step_ratio, 3)} | {_fmt(it.mean_ratio, 3)} | {_fmt(it.settling_ratio, 3)} | "
                     f"{_fmt(it.raw_overshoot_percent, 3)} / {_fmt(it.raw_settling_ratio, 3)} | "
                     f"{_fmt(it.noise_rpm, 2)} | {it.outcome} |")
    lines += _envelope_lines(result)
    lines += ["", "Per segment (the log as it is):", "",
              "| run | segment | overshoot % | settling s | limit s | ratio |", "|---|---|---|---|---|---|"]
    for it in result.iterations:
        for seg in it.segments:
            if seg["kind"] != "setpoint":
                continue
            lines.append(f"| {it.index} | {seg['name']} {seg['from_rpm']:g}→{seg['to_rpm']:g} RPM | "
                         f"{_fmt(seg['overshoot_percent'], 3)} | {_fmt(seg['settling_time_s'], 3)} | "
                         f"{_fmt(seg['bound_settling_time_s'], 3)} | {_fmt(seg['settling_ratio'], 3)} |")
    lines += ["", "Controllers (`iterN_controller.json`, PIDNN weights):", ""]
    for it in result.iterations:
        d = it.design.data
        w = [round(v, 4) for row in d.get("input_weights", []) for v in row] + \
            [round(v, 4) for v in d.get("output_weights", [])]
        lines.append(f"- run {it.index} ({it.design.stage}, designed in {it.design.time_s:.1f} s): {w}")
    lines += rig_step_lines(result.rig_steps, result.output_may_be_v)
    lines += ["", "## Time per stage", "", "| stage | s |", "|---|---|"]
    lines += [f"| {k} | {v:.2f} |" for k, v in result.times_s.items()]
    lines += ["", "![autotune](autotune.png)", ""]
    return "\n".join(lines)


def rig_step_lines(steps, output_may_be_v: float | None) -> list:
    """The report's "Rig steps" section: how each rig step ended and whether its final 0 V write succeeded."""
    lines = ["", "## Rig steps", "", "| step | log | ended | final write |", "|---|---|---|---|"]
    for r in steps:
        write = "0 V" if r["safe_stop_ok"] else f"**FAILED: the output may still be at {r['output_may_be_v']:g} V**"
        lines.append(f"| {r['step']} | `{r['log']}` | {r['ended']} | {write} |")
    if output_may_be_v is not None:
        lines += ["", "The tuning stopped at the failed write: no rest or further step was run while the output "
                      "may be driven."]
    return lines


def write_stop_report(out_dir, stopped: str, steps, signal_number: int | None = None) -> tuple:
    """Write ``report.md`` and ``autotune.json`` for an autotune that stopped before any design ran.

    Parameters
    ----------
    out_dir : path-like
        The autotune's folder.
    stopped : str
        Why it stopped (a rig step that failed, an interrupt between rig steps).
    steps : sequence of dict
        The ``rig_step_record`` of every rig step run.
    signal_number : int, optional
        The signal that stopped it.

    Returns
    -------
    tuple of str
        The files written.
    """
    from servotune.autotune import AUTOTUNE_SCHEMA
    from servotune.kernel.jsonfile import json_safe, write_atomic

    out = Path(out_dir)
    steps = [dict(r) for r in steps]
    failed = next((r for r in steps if not r["safe_stop_ok"]), None)
    driven = None if failed is None else failed["output_may_be_v"]
    summary = {"schema": AUTOTUNE_SCHEMA, "stopped": stopped, "signal_number": signal_number, "rig_steps": steps,
               "output_may_be_v": driven, "iterations": [], "final_iteration": None}
    lines = ["# servotune autotune", "", f"**Stopped:** {stopped}.", "",
             "**No controller was designed: no `controller.json` was written.**", ""]
    if failed is not None:
        lines += [f"**The output may still be driven at {driven:g} V: the {failed['step']}'s final 0 V write "
                  "failed. Switch the CE110 drive off and run `servotune zero --backend daq`.**", ""]
    lines += rig_step_lines(steps, driven)
    write_atomic(out / "autotune.json", json.dumps(json_safe(summary), indent=2, allow_nan=False) + "\n")
    write_atomic(out / "report.md", "\n".join(lines) + "\n")
    return ("report.md", "autotune.json")


def figure(result: AutotuneResult):
    """Top: each run's response after every set-point change; bottom: the estimates with intervals."""
    from servotune.plots.style import pyplot

    plt = pyplot()
    segs = result.settings.profile().segments()
    fig, axes = plt.subplots(2, len(segs), figsize=(11.0, 6.5), squeeze=False)
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for j, seg in enumerate(segs):
        ax = axes[0, j]
        for n, it in enumerate(result.iterations):
            if not it.signals:
                continue
            t, r, y, _u = it.signals
            sel = (t >= seg.start_s) & (t <= seg.start_s + ZOOM_S)
            ax.plot(t[sel] - seg.start_s, y[sel] * RPM_PER_VOLT, color=colours[n % len(colours)],
                    label=f"run {it.index} ({it.design.stage})" + (" final" if it.index == result.final_index else ""))
            limit = next((s["bound_settling_time_s"] for s in it.segments if s["name"] == seg.name), None)
            if limit is not None and n == len(result.iterations) - 1:
                ax.axvline(limit, color="#9467bd", ls=":", lw=1.0, label="limit (last identified plant)")
        band = result.settings.band_fraction * abs(seg.step_rpm)
        ax.axhspan(seg.to_rpm - band, seg.to_rpm + band, color="#2ca02c", alpha=0.15)
        ax.axhline(seg.to_rpm, color="k", lw=0.8)
        ax.set_title(f"{seg.name}: {seg.from_rpm:g} → {seg.to_rpm:g} RPM")
        ax.set_xlabel("time after the change [s]")
        if j == 0:
            ax.set_ylabel("speed [RPM]")
            if ax.get_legend_handles_labels()[0]:
                ax.legend(loc="lower right")
    ident = result.step_identification
    for j, p in enumerate(PARAMETERS):
        ax = axes[1, j] if j < axes.shape[1] else None
        if ax is None:
            break
        xs, vals, los, his, labels = [], [], [], [], []
        ci = (ident.get("ci95") or {}).get(p)
        xs.append(0)
        vals.append(ident[p])
        los.append(ci[0] if ci else ident[p])
        his.append(ci[1] if ci else ident[p])
        labels.append("step")
        for it in result.iterations:
            if it.fit_model is None:
                continue
            v = dict(zip(PARAMETERS, (it.fit_model.gain, it.fit_model.time_constant_s, it.fit_model.dead_time_s)))[p]
            xs.append(it.index)
            vals.append(v)
            los.append(it.fit_ci95[p][0])
            his.append(it.fit_ci95[p][1])
            labels.append(f"run {it.index}")
        import numpy as np

        vals_a = np.array(vals)
        ax.errorbar(xs, vals_a, yerr=[vals_a - np.array(los), np.array(his) - vals_a], fmt="o", capsize=3)
        for it in result.iterations:
            lo, hi = it.design.box.intervals[p]
            ax.fill_between([it.index - 0.4, it.index + 0.4], lo, hi, color="#d62728", alpha=0.12)
        ax.set_xticks(xs, labels)
        ax.set_title(f"{p} [{dict(K='V/V', T='s', L='s')[p]}]: estimate ± 95 %")
    fig.suptitle("top: measured runs; bottom: step and closed-loop estimates with 95 % intervals, "
                 "shaded: the model set run i was designed for", fontsize=9)
    fig.tight_layout()
    return fig


def write_report(result: AutotuneResult, out_dir) -> tuple:
    """Write ``report.md``, ``autotune.png`` and ``autotune.json`` into ``out_dir`` (atomically)."""
    from servotune.kernel.jsonfile import json_safe, write_atomic
    from servotune.plots.style import save_figure

    out = Path(out_dir)
    save_figure(figure(result), out / "autotune.png")
    write_atomic(out / "autotune.json", json.dumps(json_safe(result.to_dict()), indent=2, allow_nan=False) + "\n")
    write_atomic(out / "report.md", report_text(result))
    return REPORT_FILES
