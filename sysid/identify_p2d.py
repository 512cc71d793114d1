"""``identify --structure p2d``: the P2D model of a record, reported next to its FOPDT fit.

The FOPDT identification (``servotune.sysid.identify``) runs first: its checks (clipping, unsettled record
…) apply to the P2D as well, and its model starts the P2D search. The report is a model-file
object whose ``K``, ``T``, ``L`` are the P2D's FOPDT equivalent by the half rule (what every
design method and the simulator read; ``P2dModel.to_fopdt``), with ``structure: "p2d"`` and the
P2D itself, its uncertainty and the second-lag statistics under ``p2d``.
"""

from __future__ import annotations

import math

import numpy as np

from servotune.kernel.errors import InputError
from servotune.sysid import diagnostics
from servotune.sysid.identify import fit_percent, identify, residual_stats
from servotune.sysid.p2d import fit_p2d, second_lag_report

_Z95 = 1.959963984540054
HALF_RULE = ("FOPDT equivalent by Skogestad's half rule: T = T1 + T2/2, L = L + T2/2 (keeps K and "
             "Kuhn's TΣ = T1 + T2 + L)")


def identify_p2d(t_s, u_v, y_v, converter_range_v: float = 10.0, dead_time_max_s: float | None = None,
                 initial_state: str = "settled") -> tuple[dict, np.ndarray]:
    """Identify K, T1, T2, L (and the offset) of a P2D model; returns ``(report, fitted_v)``.

    Parameters
    ----------
    t_s, u_v, y_v : array_like
        The record (as ``servotune.sysid.identify.identify``); the plant is settled on u[0] before it.
    converter_range_v, dead_time_max_s : float
        As ``servotune.sysid.identify.identify``.
    initial_state : {"settled", "auto"}
        The P2D fit assumes a settled start; ``auto`` is accepted only when the FOPDT fit also
        finds the plant settled.

    Returns
    -------
    report : dict
        The model-file object (``structure``, FOPDT-equivalent ``K``/``T``/``L``, ``p2d`` …).
    fitted_v : numpy.ndarray
        The P2D model output at every sample.

    Raises
    ------
    InputError
        As ``identify``, and for a record that did not start settled.
    """
    if initial_state == "free":
        raise InputError("--structure p2d fits a record that starts settled; --initial free is for p1d only")
    fopdt = identify(t_s, u_v, y_v, method="lsq", converter_range_v=converter_range_v,
                     dead_time_max_s=dead_time_max_s, initial_state=initial_state, check_second_lag=False)
    if fopdt.extra.get("initial_state") == "free":
        raise InputError("the record does not start settled (the FOPDT fit needs a free initial state); "
                         "--structure p2d needs an open-loop step from rest or a settled operating point")
    t, u, y = (np.asarray(a, float) for a in (t_s, u_v, y_v))
    with np.errstate(all="ignore"):
        fit = fit_p2d(t, u, y, fopdt.model, dead_time_max_s)
    m = fit.model
    equivalent = m.to_fopdt()
    ssr_fopdt = float(fopdt.residuals["rms_v"]) ** 2 * fopdt.n_samples
    lag = second_lag_report(fopdt.n_samples, ssr_fopdt, float(fopdt.extra["sample_time_s"]), fit)
    fp = fit_percent(y, fit.fitted_v)
    residuals = residual_stats(y - fit.fitted_v)
    ci = {}
    for key, value, lower in (("K", m.gain, None), ("T1", m.lag1_s, 0.0), ("T2", m.lag2_s, 0.0),
                              ("L", m.dead_time_s, 0.0), ("offset", fit.offset_v, None)):
        s = fit.std.get(key)
        if s is not None and math.isfinite(s):
            lo = value - _Z95 * s
            ci[key] = [max(lo, lower) if lower is not None else lo, value + _Z95 * s]
    # The FOPDT's checks of the data (clipping, unsettled …) hold; those of its fit are redone.
    notes = [w for w in fopdt.warnings if not w.startswith(("poor fit", "residuals have"))]
    for w in (diagnostics.poor_fit(fp),
              diagnostics.correlated_residuals(residuals["low_frequency_variance_ratio"], residuals["rms_v"],
                                               float(np.std(y)))):
        if w:
            notes.append(w)
    if not lag["significant"]:
        notes.append(f"the second lag is not significant (likelihood-ratio statistic {lag['statistic']:.1f}, "
                     f"squared residuals {100 * lag['ssr_reduction']:.0f} % lower than the FOPDT's): "
                     "the FOPDT (p1d) model is enough for this record")
    if fit.equal_lags:
        notes.append("the two lags are equal within what the data tell apart: fitted with T1 = T2")
    notes.append("design and validate use the " + HALF_RULE + "; simulate and the sim backend run the P2D itself")
    report = {
        "structure": "p2d", **equivalent.to_dict(), "offset": fit.offset_v, "fit_percent": fp,
        "std": {"K": fit.std.get("K"), "offset": fit.std.get("offset")},
        "method": "lsq", "n_samples": int(t.size), "warnings": notes,
        "units": {"K": "V/V", "T": "s", "L": "s", "offset": "V", "T1": "s", "T2": "s"},
        "uncertainty": "gauss (output-error Jacobian)", "residuals": residuals,
        "p2d": {**m.to_dict(), "std": dict(fit.std), "ci95": ci, "second_lag": lag, "fopdt_equivalent": HALF_RULE},
        "fopdt_fit": {**fopdt.model.to_dict(), "offset": fopdt.offset_v, "fit_percent": fopdt.fit_percent},
        "sample_time_s": fopdt.extra.get("sample_time_s"),
    }
    return report, fit.fitted_v
