"""Figure of an identification: data against the model, and the residuals."""

from __future__ import annotations

import os

import numpy as np

from servotune.plots.style import COLORS, FIGSIZE, pyplot, save_figure


def plot_fit(record, result, path: str | os.PathLike, y_unit: str = "V", u_unit: str = "V") -> None:
    """Write a PNG: input, measured and modelled output, residuals (in the record's units).

    Parameters
    ----------
    record : servotune.sysid.csvload.StepRecord
        The data.
    result : servotune.sysid.identify.IdentificationResult
        The identified model (its ``fitted_v`` is drawn).
    path : path-like
        PNG file, written atomically.
    y_unit, u_unit : str
        The output's and the input's unit (the CE110's volts by default).
    """
    plt = pyplot()
    fig, (ax_y, ax_e, ax_u) = plt.subplots(3, 1, figsize=FIGSIZE, sharex=True,
                                           gridspec_kw={"height_ratios": [3, 1.2, 1.2]})
    t = record.t_s
    m = result.model
    fitted = result.fitted_v if result.fitted_v is not None else np.full_like(t, np.nan)
    ax_y.plot(t, record.y_v, color=COLORS["data"], lw=0.8, label="measured")
    ax_y.plot(t, fitted, color=COLORS["model"],
              label=f"model K={m.gain:.4g}, T={m.time_constant_s:.4g} s, L={1000 * m.dead_time_s:.3g} ms "
                    f"(fit {result.fit_percent:.1f} %)")
    ax_y.set_ylabel(f"output [{y_unit}]")
    ax_y.set_title(f"{record.source}: {result.method} identification")
    ax_y.legend(loc="best")
    ax_e.plot(t, record.y_v - fitted, color=COLORS["data"], lw=0.6)
    ax_e.axhline(0.0, color=COLORS["model"], lw=0.8)
    ax_e.set_ylabel(f"residual [{y_unit}]")
    ax_u.step(t, record.u_v, where="post", color=COLORS["u"])
    ax_u.set_ylabel(f"input [{u_unit}]")
    ax_u.set_xlabel("time [s]")
    if result.warnings:
        fig.text(0.01, 0.005, "warnings: " + "; ".join(w[:90] for w in result.warnings), fontsize=7,
                 color="#b00000", va="bottom")
    fig.tight_layout()
    save_figure(fig, path)
