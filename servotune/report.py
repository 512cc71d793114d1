"""The pipeline's Markdown report: a pure function of the ``servotune.pipeline/1`` object.

``render_report(summary)`` reads like the notebooks' summary: the model with its 95 % intervals
and fit, the gains and weights, the metrics table against the physical limit (settling ratio)
and against the paper's Table 2 (``servotune.design.reproduce``'s numbers and reasons), the figures, links
to every exported file, and the warnings. ``write_report`` writes it atomically.
"""

from __future__ import annotations

import os

from servotune.kernel.jsonfile import write_atomic

# The design targets of issue 3 for the optimised PIDNN on the nominal model; the report states
# whether they were met, with the measured value, rather than assuming it.
TARGET_OVERSHOOT_PERCENT = 0.5
TARGET_SETTLING_RATIO = 1.3  # kept for scripts; the target is now a sample from the held-input limit
TARGET_SSE_RPM = 0.5
TARGET_RECOVERY_S = 0.3
# With --robust: over the model set, on the 200 RPM step.
TARGET_ROBUST_OVERSHOOT_PERCENT = 5.0
TARGET_ROBUST_SETTLING_RATIO = 4.0

_ORDER = ("kuhn", "pid111", "pidnn_init", "pidnn_opt", "pidnn_robust", "pid_robust", "pid_path")
_CASE_LABELS = {"step": "200 RPM", "accelerate": "accelerate", "decelerate": "decelerate"}


def _f(x, digits: int = 3, unit: str = "") -> str:
    """A number for a table cell; '—' for undefined (None)."""
    if x is None:
        return "—"
    if isinstance(x, float) and abs(x) >= 1e4:
        return f"{x:.3e}{unit}"
    return f"{x:.{digits}g}{unit}"


def units(summary: dict) -> dict:
    """How the summary states an output quantity (its rig; the CE110 when it has none).

    Parameters
    ----------
    summary : dict
        The ``servotune.pipeline/1`` object.

    Returns
    -------
    dict
        ``sfx`` (the key suffix: ``_rpm``, or ``_y`` in the rig's unit), ``y`` (its unit: RPM
        at the tacho's 200 RPM/V, or the rig's), ``per_rpm`` (that unit per design-frame RPM, for
        the figures the design layer keeps in its frame), ``step`` (the scenario step, "200 RPM"
        on the CE110), ``K``, ``u`` and ``offset`` (the units of K, of the command and of the
        model's output offset).
    """
    rig = summary.get("rig") or {}
    unit = (rig.get("sensor") or {}).get("unit", "V")
    base = {"K": rig.get("K_unit", "V/V"), "u": (rig.get("actuator") or {}).get("unit", "V"), "offset": unit}
    if unit == "V":
        return {**base, "sfx": "_rpm", "y": "RPM", "per_rpm": 1.0, "step": "200 RPM"}
    step = float(rig.get("step", 1.0))
    return {**base, "sfx": "_y", "y": unit, "per_rpm": step / 200.0, "step": f"{step:g} {unit}"}


def _table(header: list[str], rows: list[list[str]], align: str | None = None) -> list[str]:
    align = align or "l" + "r" * (len(header) - 1)
    sep = ["---:" if a == "r" else "---" for a in align]
    # A "|" inside a cell (|y|, |e|) would end the cell.
    lines = ["| " + " | ".join(h.replace("|", "\\|") for h in header) + " |", "| " + " | ".join(sep) + " |"]
    lines += ["| " + " | ".join(c.replace("|", "\\|") for c in r) + " |" for r in rows]
    return lines


def _metrics_of(summary: dict, key: str) -> dict:
    if key == "pid111":
        return summary["pid111"]["metrics"]
    return summary["controllers"][key]["metrics"]


def _label(summary: dict, key: str) -> str:
    return summary["pid111"]["label"] if key == "pid111" else summary["controllers"][key]["label"]


def target_check(summary: dict) -> list[dict]:
    """Each issue-3 target of the optimised PIDNN: measured value and whether met.

    Nominal design: overshoot, settling ratio and steady-state error on every set-point segment
    and the load recovery, on the identified model. Robust design (``--robust``): the worst
    overshoot and worst settling ratio over the model set on the 200 RPM step.
    """
    if summary["settings"].get("robust"):
        return _robust_target_check(summary)
    targets = {t["event"]: t for t in ((summary["controllers"]["pidnn_opt"].get("optimisation") or {})
                                       .get("targets") or []) if t.get("model_index", 0) == 0}
    ts = summary["settings"]["sample_time_s"]
    out = []
    for scenario, segs in _metrics_of(summary, "pidnn_opt").items():
        for m in segs:
            where = f"{scenario}/{m['name']}"
            if m["kind"] == "load":
                rec = m.get("recovery_time_s")
                out.append({"segment": where, "target": f"load recovery ≤ {TARGET_RECOVERY_S:g} s",
                            "value": rec, "met": rec is not None and rec <= TARGET_RECOVERY_S})
                continue
            out.append(
                {
                    "segment": where,
                    "target": f"overshoot ≤ {TARGET_OVERSHOOT_PERCENT:g} %",
                    "value": m["overshoot_percent"],
                    "met": m["overshoot_percent"] is not None and m["overshoot_percent"] <= TARGET_OVERSHOOT_PERCENT,
                }
            )
            t = targets.get(m["name"])
            settled = m["settling_time_s"]
            if t and t.get("target_sample") is not None:
                # max(⌊1.3·k*⌋, k* + 2) samples, k* the held-input limit (servotune.design.zoh_limit).
                value = None if settled is None else round(settled / ts)
                out.append({"segment": where, "target": f"settled by sample {t['target_sample']} "
                                                        f"(k* {t['limit_samples']})",
                            "value": value, "met": value is not None and value <= t["target_sample"]})
            else:
                ratio = m["settling_ratio"]
                out.append({"segment": where, "target": f"settling ratio ≤ {TARGET_SETTLING_RATIO:g}",
                            "value": ratio, "met": ratio is not None and ratio <= TARGET_SETTLING_RATIO})
            # 0.5 RPM of the CE110's tacho, the same share of the scenario step on another rig
            u = units(summary)
            sse, allowed = m["steady_state_error" + u["sfx"]], TARGET_SSE_RPM * u["per_rpm"]
            out.append({"segment": where, "target": f"|steady-state error| < {allowed:g} {u['y']}",
                        "value": sse, "met": sse is not None and abs(sse) < allowed})
    return out


def _robust_target_check(summary: dict) -> list[dict]:
    opt = summary["controllers"]["pidnn_opt"].get("optimisation") or {}
    worst = ((opt.get("verification") or {}).get("worst") or {}).get("step")
    where = f"step over {len(opt.get('model_set', []))} models"
    if worst is None:
        return [{"segment": where, "target": "worst case verified", "value": None, "met": False}]
    settled = worst["unsettled_models"] == 0
    return [
        {"segment": where, "target": f"worst overshoot ≤ {TARGET_ROBUST_OVERSHOOT_PERCENT:g} %",
         "value": worst["overshoot_percent"], "met": worst["overshoot_percent"] <= TARGET_ROBUST_OVERSHOOT_PERCENT},
        {"segment": where, "target": f"worst settling ratio ≤ {TARGET_ROBUST_SETTLING_RATIO:g}",
         "value": worst["settling_ratio"] if settled else None,
         "met": settled and worst["settling_ratio"] <= TARGET_ROBUST_SETTLING_RATIO},
    ]


def warnings(summary: dict) -> list[str]:
    """Everything a user should read before trusting the controllers."""
    out = [f"identification: {w}" for w in summary["identification"].get("warnings", [])]
    unsettled = [name for name, ok in summary["pid111"]["settles"].items() if not ok]
    # The paper's hand-picked PID (1,1,1) is the CE110's; on another rig it is only a row of the
    # tables (drawn where it settles), not something to warn about.
    if unsettled and not summary.get("rig"):
        out.append(f"PID (1,1,1) does not settle on this model in scenario(s) {', '.join(unsettled)} "
                   "(with the dead time and N = 100 it cycles against the actuator limits); it is left "
                   "out of those figures, its numbers stay in the tables")
    missed = [c for c in target_check(summary) if not c["met"]]
    for c in missed:
        out.append(f"optimised PIDNN misses the target {c['target']} on {c['segment']}: measured {_f(c['value'], 3)}")
    rec = summary.get("recommended")
    if rec and rec["worst_overshoot_percent_default_grid"] > TARGET_ROBUST_OVERSHOOT_PERCENT:
        out.append(f"the recommended controller overshoots {rec['worst_overshoot_percent_default_grid']:.3g} % on the "
                   f"worst model of the K ±20/T ±20/L ±30 % grid (target ≤ {TARGET_ROBUST_OVERSHOOT_PERCENT:g} %)")
    return out


def _recommended(summary: dict) -> list[str]:
    rec = summary.get("recommended")
    if not rec:
        return []
    label = _label(summary, rec["controller"])
    lines = [
        "## Recommended controller",
        "",
        f"[recommended.json](recommended.json) = **{label}** ({rec['source']}"
        + (
            f", optimised for the worst case over {rec['uncertainty']}"
            if rec.get("uncertainty")
            else ", `--nominal`: the identified model only"
        )
        + "). On the K ±20 %, T ±20 %, L ±30 % grid around the "
        f"identified model its {units(summary)['step']} step overshoots at most "
        f"**{_f(rec['worst_overshoot_percent_default_grid'])} %** "
        f"(target ≤ {TARGET_ROBUST_OVERSHOOT_PERCENT:g} %) with worst settling ratio "
        f"{_f(rec['worst_settling_ratio_default_grid'])}; on the identified model its ratio is "
        f"**{_f(rec['nominal_settling_ratio'])}**, against {_f(rec['nominal_design_nominal_settling_ratio'])} for "
        "the PIDNN optimised for the identified model alone (pidnn_opt.json).",
        "",
    ]
    rows = summary.get("trade_off")
    if rows:
        lines += ["Trade-off (designs over margin m: K, T ±m, L ±1.5·m, so ±20 % is the default grid; ci95 the "
                  "identified intervals; judged on the default grid):", ""]
        lines += _table(["margin", "nominal ratio", "worst ratio", "worst overshoot %"],
                        [[r["margin"], _f(r["nominal_ratio"]), _f(r["worst_ratio"]), _f(r["worst_overshoot_percent"])]
                         for r in rows])
        lines += ["", "![trade-off](tradeoff.png)", ""]
    return lines


def _identification(summary: dict) -> list[str]:
    ident = summary["identification"]
    src = summary["source"]
    std, ci = ident.get("std", {}), ident.get("ci95", {})
    u = units(summary)
    rows = []
    for key, name, unit, scale in (("K", "gain K", u["K"], 1.0), ("T", "time constant T", "s", 1.0),
                                   ("L", "dead time L", "ms", 1000.0), ("offset", "output offset", u["offset"], 1.0)):
        interval = ci.get(key)
        rows.append([name, _f(ident[key] * scale, 4), "—" if interval is None else
                     f"[{interval[0] * scale:.4g}, {interval[1] * scale:.4g}]",
                     _f(None if std.get(key) is None else std[key] * scale, 2), unit])
    res = ident.get("residuals", {})
    lines = ["## 1. Identified model", "",
             f"From `{src['file']}` ({ident['n_samples']} samples; columns "
             f"{', '.join(f'{k} = `{v}`' for k, v in src.get('columns', {}).items())}"
             + (f"; output in RPM, {src['rpm_per_volt']:g} RPM/V" if src.get("rpm_per_volt") else "")
             + f"), method `{ident['method']}`:", "",
             "    G(s) = K·e^(−L·s) / (1 + T·s)        "
             + ("(motor volts → tacho volts; 1 V = 200 RPM)" if u["sfx"] == "_rpm" else
                f"(input [{u['u']}] → output [{u['y']}]; K in {u['K']})"), ""]
    lines += _table(["parameter", "value", "95 % interval", "std", "unit"], rows, "lrrrl")
    lines += [
        "",
        f"Fit **{ident['fit_percent']:.2f} %** (100·(1 − ‖y − ŷ‖/‖y − ȳ‖)); residual RMS "
        + (f"{_f(res.get('rms_v'), 3)} V ({_f(None if res.get('rms_v') is None else res['rms_v'] * 200, 3)} RPM), "
           if u["sfx"] == "_rpm" else f"{_f(res.get('rms_v'), 3)} {u['y']}, ")
        + f"lag-1 autocorrelation {_f(res.get('autocorrelation_lag1'), 2)}. "
        f"Intervals: {ident.get('uncertainty', '?')}.",
        "",
    ]
    classical = summary.get("classical_methods") or {}
    if classical:
        rows = [[f"`{ident['method']}` (default)", f"{ident['K']:.4g}", f"{ident['T']:.4g}", f"{ident['L'] * 1000:.3g}",
                 _interval_ms(ci.get("L")), f"{ident['fit_percent']:.2f}", "—"]]
        for method, r in classical.items():
            if "error" in r:
                rows.append([f"`{method}`", "—", "—", "—", "—", "—", r["error"]])
                continue
            rows.append([f"`{method}`", f"{r['K']:.4g}", f"{r['T']:.4g}", f"{r['L'] * 1000:.3g}",
                         _interval_ms(r["ci95"].get("L")), f"{r['fit_percent']:.2f}",
                         "; ".join(r["warnings"]) or "—"])
        lines += ["The classical single-step methods on the same record (intervals by residual bootstrap):", ""]
        lines += _table(["method", "K", "T [s]", "L [ms]", "L 95 % [ms]", "fit %", "warnings"], rows, "lrrrrrl")
        lines += [""]
    lines += [f"![data, model and residuals]({summary['files']['fit']})", "",
              f"Model file: [{summary['files']['model']}]({summary['files']['model']})", ""]
    return lines


def _interval_ms(interval) -> str:
    return "—" if not interval else f"[{interval[0] * 1000:.3g}, {interval[1] * 1000:.3g}]"


def _robustness(summary: dict) -> list[str]:
    rob = summary.get("robustness")
    if not rob:
        return []
    models = rob["models"]
    spread = ", ".join(f"{k} {min(m[k] for m in models):.4g}…{max(m[k] for m in models):.4g}" for k in ("K", "T", "L"))
    lines = [
        "## 4. Robustness to model error",
        "",
        f"Kuhn and the optimised PIDNN on the {len(models)} models of the grid K ±20 %, T ±20 %, L ±30 % "
        f"around the identified model ({spread}), full scenarios, hard saturation "
        "(`servotune.design.optimise.verify`). Set-point segments: settling ratio and overshoot; load: recovery time.",
        "",
    ]
    rows = []
    for key in rob["controllers"]:
        res = rob["controllers"][key]
        for segment, worst in res["worst"].items():
            nominal = res["nominal"][segment]
            if nominal["kind"] == "load":
                rows.append([segment, _label(summary, key), "—", "—", "—", "—",
                             _f(nominal.get("recovery_time_s")), _f(worst.get("recovery_time_s"))])
            else:
                rows.append([segment, _label(summary, key), _f(nominal["settling_ratio"]), _f(worst["settling_ratio"]),
                             _f(worst["overshoot_percent"]), str(worst["unsettled_models"]), "—", "—"])
    lines += _table(["segment", "controller", "nominal ratio", "worst ratio", "worst overshoot %",
                     "models not settled", "nominal recovery s", "worst recovery s"], rows, "llrrrrrr")
    if not summary["settings"].get("robust"):
        lines += ["", "PIDNN optimised: for the identified model only; PIDNN optimised, robust (the recommended "
                      "controller, unless `--nominal`): for the worst case over the model set of `--uncertainty`."]
    return lines + [""]


def _envelope(summary: dict) -> list[str]:
    env = summary.get("envelope")
    if not env:
        return []
    e, tn, tc = env["envelope"], env["targets"]["nominal"], env["targets"]["corners"]
    u = units(summary)
    sfx, y = u["sfx"], u["y"]
    lines = [
        "## 4b. Over the operating envelope",
        "",
        f"Every step of the envelope — set-points {e['setpoint_min' + sfx]:g}…{e['setpoint_max' + sfx]:g} {y} (the "
        + ("speed" if sfx == "_rpm" else "output, from the model's zero-input output,")
        + " every plant of the robust set holds with 10 % actuator headroom under the largest load), steps "
        f"{e['step_min' + sfx]:g}…{e['step_max' + sfx]:g} {y} up and down, from rest, in motion and at the top — "
        "from the steady state before it (`servotune.design.envelope`). Targets on the identified model: overshoot "
        f"≤ {tn['overshoot_percent']:g} %, settled into ±2 % by max({tn['limit_ratio']:g} × the held-input limit, "
        f"{tn['settle_floor_s']:g} s), steady-state error ≤ {tn['sse_fraction']:.1%} of the set-point + "
        f"{tn['sse' + sfx]:g} {y}; on the 8 corners of the box: {tc['overshoot_percent']:g} %, "
        f"max({tc['limit_ratio']:g} ×, {tc['settle_floor_s']:g} s), the same error. "
        "Each figure is the worst over the steps of that size; “settling/allowed” and “sse/allowed” ≤ 1 meet it.",
        "",
    ]
    rows = []
    for key, res in env["controllers"].items():
        for which in ("nominal", "corners"):
            w = res["worst"][which]
            rows.append([_label(summary, key), "identified model" if which == "nominal" else "8 corners",
                         _f(w["overshoot_percent"]), _f(w["settle_over_allowed"]), _f(w["sse_over_allowed"]),
                         f"{w['steps'] - w['misses']} of {w['steps']}"])
    lines += _table(["controller", "plants", "worst overshoot %", "settling/allowed", "sse/allowed", "steps met"],
                    rows, "llrrrr")
    lines += ["", "By step size on the identified model (worst over directions and positions):", ""]
    rows = []
    for key, res in env["controllers"].items():
        for r in res["nominal"]:
            rows.append([_label(summary, key), f"{r['step' + sfx]:g}", _f(r["overshoot_percent"]),
                         _f(r.get("worst_settling_s")), _f(r.get("settle_by_s")), _f(r["sse_over_allowed"]),
                         "yes" if r["ok"] else "no"])
    lines += _table(["controller", f"step {y}", "overshoot %", "settling s", "allowed s", "sse/allowed", "met"],
                    rows, "lrrrrrl")
    lines += ["", "Small-signal loop (every neuron linear; python-control, `servotune.design.margins`): gain "
                  "margin, phase margin, sensitivity peak Ms and complementary peak Mt, on the identified model and "
                  "the worst over the 8 corners:", ""]
    rows = []
    for key, res in env["controllers"].items():
        m = res.get("margins")
        if not m:
            continue
        n, w = m["nominal"], m["worst"]
        rows.append([_label(summary, key), _f(n["gain_margin"]), _f(n["phase_margin_deg"]), _f(n["ms"]), _f(n["mt"]),
                     _f(w["gain_margin"]), _f(w["phase_margin_deg"]), _f(w["ms"]), _f(w["mt"])])
    lines += _table(["controller", "GM", "PM °", "Ms", "Mt", "worst GM", "worst PM °", "worst Ms", "worst Mt"],
                    rows, "lrrrrrrrr")
    if env.get("figure"):
        lines += ["", f"![the envelope against step size]({env['figure']})"]
    return lines + [""]


def _weights_table(data: dict) -> list[str]:
    rows = []
    for name, (w_r, w_y), w_out in zip(("P", "I", "D"), data["input_weights"], data["output_weights"]):
        rows.append([name, f"{w_r:.5g}", f"{w_y:.5g}", f"{w_out:.5g}"])
    return _table(["neuron", "w from r", "w from y", "output weight"], rows)


def _path_pid_lines(d: dict) -> list[str]:
    """The path PID's paragraph and table (``servotune.design.path_design``)."""
    ver = d.get("verification", {})
    lines = ["", f"**{d['label']}** — [{d['file']}]({d['file']}), [{d['mat']}]({d['mat']}); "
                 "u = Kp·(−y) + Ki·∫(g − y) + Kd·d(−y)/dt + Σ h_j·g[k−j] with back-calculation at Kt; "
                 f"h a {len(d['path_taps'])}-tap set-point path designed by an LP over the robust set "
                 f"(the paper step by R = {d['path_design']['level']:g} × its limit on every model, "
                 "the envelope's smallest step on the model and the corners), and g the set-point a "
                 "reference governor moves towards r as fast as the nominal loop's predicted command "
                 f"stays within ±{d['governor_limit_v']:g}:", ""]
    return lines + _table(["Kp", "Ki [1/s]", "Kd [s]", "Kt [1/s]", "LP ε*", "paper step, worst ratio", "verified"],
                          [[f"{d[k]:.5g}" for k in ("Kp", "Ki", "Kd", "tracking_gain_per_s")]
                           + [f"{d['path_design']['violation']:+.4f}", _f(ver.get("worst_paper_ratio")),
                              "yes" if ver.get("ok") else "no"]])


def _controllers(summary: dict) -> list[str]:
    s = summary["settings"]
    c = summary["controllers"]
    k = c["kuhn"]
    u = units(summary)
    lines = ["## 2. Controllers", "",
             f"All at Ts = {s['sample_time_s'] * 1000:g} ms with u in [{s['u_min_v']:g}, {s['u_max_v']:g}] {u['u']}"
             + ("." if u["sfx"] == "_rpm" else f"; the gains act on the output in {u['y']}."), "",
             f"**{k['label']}** — {k.get('rule', 'Kuhn T-sum')}, {k['form']} form "
             "u = Kp·e + Ki·∫e + Kd·de/dt:", ""]
    lines += _table(["", "Kp", "Ki [1/s]", "Kd [s]", "files"],
                    [["Kuhn", f"{k['Kp']:.5g}", f"{k['Ki']:.5g}", f"{k['Kd']:.5g}",
                      f"[{k['file']}]({k['file']}), [{k['mat']}]({k['mat']})"],
                     ["PID (1,1,1)", "1", "1", "1", "the paper's hand-picked PID; parallel, derivative "
                      f"filter N = {summary['pid111']['derivative_filter_n']:g} (Simulink's default)"]])
    if "pid_robust" in c:
        d = c["pid_robust"]
        lines += ["", f"**{d['label']}** — [{d['file']}]({d['file']}), [{d['mat']}]({d['mat']}); "
                      "u = Kp·(b·r_f − y) + Ki·∫(r_f − y) + Kd·d(c·r_f − y)/dt with back-calculation at Kt, "
                      "r_f the set-point through (1 + a·Tf·s)/(1 + Tf·s):", ""]
        lines += _table(["Kp", "Ki [1/s]", "Kd [s]", "b", "c", "Kt [1/s]", "Tf [s]", "a"],
                        [[f"{d[k]:.5g}" for k in ("Kp", "Ki", "Kd", "setpoint_weight_p", "setpoint_weight_d",
                                                  "tracking_gain_per_s")]
                         + [f"{d.get('setpoint_filter_s', 0.0):.4g}", f"{d.get('setpoint_lead', 1.0):.4g}"]])
    if "pid_path" in c:
        lines += _path_pid_lines(c["pid_path"])
    for key in [k for k in ("pidnn_init", "pidnn_opt", "pidnn_robust") if k in c]:
        d = c[key]
        lines += ["", f"**{d['label']}** — [{d['file']}]({d['file']}), [{d['mat']}]({d['mat']}); "
                      f"inputs scaled by 1/{d['y_scale_v']:g} {'V' if u['sfx'] == '_rpm' else u['y']}, output by "
                      f"{d['u_scale_v']:g} {u['u']}; every hidden "
                      "neuron saturates at ±1:", ""]
        lines += _weights_table(d)
        if key == "pidnn_init":
            lines += ["", "Equal to the discrete Kuhn PID while no neuron saturates, so its curves lie on "
                          "Kuhn's until a neuron saturates."]
        opt = d.get("optimisation")
        if opt:
            n_models = len(opt.get("model_set", []))
            cma = f"CMA-ES {_f(opt.get('cma_time_s'), 3)} s, " if opt.get("cma_time_s") else ""
            lines += [
                "",
                "Optimised by CasADi/IPOPT ("
                f"{'robust: worst case over ' + str(n_models) + ' models' if opt.get('robust') else 'nominal model'}) "
                f"from the {opt.get('start')} start, {opt.get('candidates')} weight sets simulated in the "
                f"pre-search{' and the CMA-ES stage' if cma else ''}: "
                f"{cma}IPOPT {_f(opt.get('solve_time_s'), 3)} s, total {_f(opt.get('total_time_s'), 3)} s, "
                f"status {opt.get('status')} (the metrics below are from the exact re-simulation "
                "with hard saturations, whatever IPOPT's status).",
            ]
            worst = (opt.get("verification") or {}).get("worst") or {}
            if opt.get("robust") and worst:
                rows = []
                for name, w in worst.items():
                    # A load segment is judged by its recovery time (its ratio is undefined where
                    # the feedback-only limit is 0), a set-point segment by overshoot and ratio.
                    load = name == "load"
                    rows.append([name, "—" if load else _f(w.get("overshoot_percent")),
                                 "—" if load else _f(w.get("settling_ratio")),
                                 _f(None if w.get("abs_steady_state_error_rpm") is None else
                                    w["abs_steady_state_error_rpm"] * u["per_rpm"], 2),
                                 _f(w.get("recovery_time_s")) if load else "—",
                                 "—" if load else str(w.get("unsettled_models", 0))])
                models = opt.get("model_set", [])
                spread = (
                    {k: (min(m[k] for m in models), max(m[k] for m in models)) for k in ("K", "T", "L")}
                    if models
                    else {}
                )
                lines += ["", "Worst case over the model set (exact re-simulation; "
                              + ", ".join(f"{k} {lo:.4g}…{hi:.4g}" for k, (lo, hi) in spread.items()) + "):", ""]
                lines += _table(["segment", "worst overshoot %", "worst settling ratio", f"worst |sse| {u['y']}",
                                 "worst recovery s", "models not settled"], rows)
    return lines + [""]


def _metrics(summary: dict) -> list[str]:
    u = units(summary)
    sfx = u["sfx"]
    lines = ["## 3. Simulated quality against the physical limit", "",
             "From rest, on the identified model, ±2 % band of the step (load: of the set-point). "
             "*limit* is the settling time of the time-optimal bounded-input response sampled at Ts "
             "(no controller can be settled earlier); *ratio* = settling time / limit. For the load "
             "segment the settling columns are the recovery into the band and its feedback-only limit "
             "(0 when the deviation need not leave the band at all, so no ratio).", ""]
    rows = []
    for scenario in ("step", "profile", "load"):
        order = [k for k in _ORDER if k == "pid111" or k in summary["controllers"]]
        per_key = {key: _metrics_of(summary, key).get(scenario, []) for key in order}
        for i in range(max(len(v) for v in per_key.values())):
            for key in order:
                if i >= len(per_key[key]):
                    continue
                m = per_key[key][i]
                load = m["kind"] == "load"
                settle = m.get("recovery_time_s") if load else m["settling_time_s"]
                rows.append([f"{scenario}/{m['name']}", _label(summary, key),
                             "—" if load else _f(m["overshoot_percent"]), _f(settle),
                             _f(m["bound_settling_time_s"]), _f(m["settling_ratio"]),
                             f"{m['steady_state_error' + sfx]:.3f}", _f(m["peak_abs_u_v"]),
                             _f(m.get("peak_deviation" + sfx)) if load else "—"])
    lines += _table(["segment", "controller", "overshoot %", "settling s", "limit s", "ratio",
                     f"sse {u['y']}", f"peak abs u {u['u']}", f"load peak dev {u['y']}"], rows, "llrrrrrrr")
    checks = target_check(summary)
    met = sum(c["met"] for c in checks)
    kind = ("robust design, worst case over the model set" if summary["settings"].get("robust")
            else "nominal design, on the identified model")
    lines += ["", f"Targets for the optimised PIDNN (issue 3; {kind}): **{met} of {len(checks)} met**.", ""]
    by_segment: dict[str, list[dict]] = {}
    for c in checks:
        by_segment.setdefault(c["segment"], []).append(c)
    lines += _table(["segment", "measured against its target", "all met"],
                    [[seg, "; ".join(f"{c['target']}: {_f(c['value'], 3)}" + ("" if c["met"] else " **(missed)**")
                                     for c in cs), "yes" if all(c["met"] for c in cs) else "**no**"]
                     for seg, cs in by_segment.items()], "lll")
    lines += [""]
    for scenario, fig in summary["figures"].items():
        lines += [f"### Scenario `{scenario}`", "",
                  f"Controllers: {', '.join(fig['traces'])}. Top: "
                  + ("speed [RPM]" if sfx == "_rpm" else f"the output [{u['y']}]") + " with the set-point, the ±2 % "
                  "band and the sampled physical limit; bottom: "
                  + ("the motor voltage" if sfx == "_rpm" else f"the command [{u['u']}]")
                  + " with the actuator limits.",
                  "",
                  f"![{scenario}: first {2.5:g} s after each event]({fig['overview']})", "",
                  f"![{scenario}: zoom on the first samples]({fig['zoom']})", ""]
    return lines


def _paper(summary: dict) -> list[str]:
    lines = ["## 5. Against the paper (Tables 1 and 2)", ""]
    paper = summary.get("paper")
    if not paper:
        return lines + ["Not computed.", ""]
    if "skipped" in paper:
        return lines + [f"Skipped: {paper['skipped']}.", ""]
    lines += ["Ours are on the identified model under the paper's set-up (Ts 10 ms, ±10 V, from rest, "
              "2 % band), with `servotune.design.reproduce` — the paper's Kuhn row is its Table 1 (ideal form, TΣ "
              "rounded), its neural PID row is our optimised PIDNN. `servotune reproduce` does the same on "
              "the paper's own model.", "", "Table 1 — PID gains", ""]
    rows = [[r["controller"], " / ".join(f"{v:.4g}" for v in r["paper"]), " / ".join(f"{v:.4g}" for v in r["ours"]),
             r["form"], r["reason"]] for r in paper["table1"]]
    lines += _table(["controller", "paper Kp / Ki / Kd", "ours", "form", "why they differ"], rows, "lllll")
    lines += ["", "Table 2 — simulation quality", ""]
    rows = []
    for r in paper["table2"]:
        rows.append([r["controller"], _CASE_LABELS.get(r["case"], r["case"]),
                     f"{r['paper_overshoot_percent']:g}", _f(r["overshoot_percent"]),
                     f"{r['paper_settling_time_s']:g}", _f(r["settling_time_s"]), _f(r["bound_settling_time_s"]),
                     _f(r["settling_ratio"]), f"{r['paper_steady_state_error']:g}",
                     _f(r["steady_state_error_rpm"], 2), r["reason"]])
    lines += _table(["controller", "case", "overshoot % paper", "ours", "settling s paper", "ours",
                     "limit s", "ratio", "sse paper", "ours RPM", "reason"], rows, "llrrrrrrrrl")
    return lines + [""]


def _files(summary: dict) -> list[str]:
    lines = ["## 6. Files", ""]
    items = [(summary["files"]["model"], "model file (`servotune.model/1`): `servotune design` reads it")]
    for d in summary["controllers"].values():
        items.append((d["file"], f"{d['label']}: controller file for `servotune simulate` / `servotune run`"))
        items.append((d["mat"], f"{d['label']} for Simulink (scipy.io .mat)"))
    if summary.get("recommended"):
        items.append(("recommended.json", "the controller to deploy (see Recommended controller)"))
    if summary.get("trade_off"):
        items.append(("tradeoff.png", "design margin trade-off"))
    items.append((summary["files"]["fit"], "identification figure"))
    if (summary.get("envelope") or {}).get("figure"):
        items.append((summary["envelope"]["figure"], "the operating envelope against step size"))
    for scenario, fig in summary["figures"].items():
        items.append((fig["overview"], f"responses, scenario {scenario}"))
        items.append((fig["zoom"], f"responses, scenario {scenario}, zoomed on the first {0.4:g} s"))
    items.append((summary["files"]["summary"], "everything in this report as JSON (`servotune.pipeline/1`)"))
    return lines + [f"- [{name}]({name}) — {what}" for name, what in items] + [""]


def _k_unit(summary: dict) -> str:
    """`` rpm/V`` after K on another rig; nothing on the CE110 (its V/V as the paper writes it)."""
    return f" {summary['rig']['K_unit']}" if summary.get("rig") else ""


def render_report(summary: dict) -> str:
    """The report as Markdown (links and images relative to the report's folder)."""
    ident = summary["identification"]
    step = {key: _metrics_of(summary, key)["step"][0] for key in ("kuhn", "pidnn_opt")}
    ws = warnings(summary)
    lines = [
        f"# servotune pipeline — `{summary['source']['file']}`",
        "",
        f"Identified **K = {ident['K']:.4g}{_k_unit(summary)}, T = {ident['T']:.4g} s, "
        f"L = {ident['L'] * 1000:.3g} ms** "
        f"(fit {ident['fit_percent']:.1f} %). On the 0 → {units(summary)['step']} step the Kuhn PID settles in "
        f"**{_f(step['kuhn']['settling_time_s'])} s** ({_f(step['kuhn']['settling_ratio'])}× the physical "
        f"limit of {_f(step['kuhn']['bound_settling_time_s'])} s, "
        f"overshoot {_f(step['kuhn']['overshoot_percent'])} %), "
        f"the optimised PIDNN in **{_f(step['pidnn_opt']['settling_time_s'])} s** "
        f"({_f(step['pidnn_opt']['settling_ratio'])}×, overshoot {_f(step['pidnn_opt']['overshoot_percent'])} %).",
        "",
        f"![step responses]({summary['figures']['step']['overview']})",
        "",
    ]
    lines += [f"**Warnings ({len(ws)}):**" if ws else "**Warnings:** none.", ""] + [f"- {w}" for w in ws] + [""]
    lines += (
        _recommended(summary)
        + _identification(summary)
        + _controllers(summary)
        + _metrics(summary)
        + _robustness(summary)
        + _envelope(summary)
        + _paper(summary)
        + _files(summary)
    )
    t = summary.get("timing", {})
    if t:
        lines += [
            f"Run time {t.get('total_s', 0):.1f} s "
            f"(of which design {sum(v for k, v in t.items() if k.startswith('design_')):.1f} s).",
            "",
        ]
    return "\n".join(lines)


def write_report(path: str | os.PathLike, summary: dict) -> None:
    """:func:`render_report` written atomically as UTF-8."""
    write_atomic(path, render_report(summary).encode("utf-8"))


def short_summary(summary: dict) -> str:
    """A few lines for the terminal: the model and the step settling against the limit."""
    ident = summary["identification"]
    lines = [
        f"model K {ident['K']:.4g}{_k_unit(summary)}, T {ident['T']:.4g} s, L {ident['L'] * 1000:.3g} ms "
        f"(fit {ident['fit_percent']:.1f} %)"
    ]
    for key in ("kuhn", "pidnn_opt"):
        m = _metrics_of(summary, key)["step"][0]
        lines.append(f"{_label(summary, key)}: {units(summary)['step']} step settles in {_f(m['settling_time_s'])} s "
                     f"= {_f(m['settling_ratio'])}× the limit {_f(m['bound_settling_time_s'])} s, "
                     f"overshoot {_f(m['overshoot_percent'])} %")
    rec = summary.get("recommended")
    if rec:
        lines.append(
            f"recommended: {rec['file']} = {rec['source']}; worst overshoot on the K±20/T±20/L±30 % grid "
            f"{_f(rec['worst_overshoot_percent_default_grid'])} %, nominal settling ratio "
            f"{_f(rec['nominal_settling_ratio'])} (nominal design {_f(rec['nominal_design_nominal_settling_ratio'])})"
        )
    return "\n".join(lines) + "\n"
