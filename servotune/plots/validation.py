"""Figure of ``servotune validate``: measured run against the model's closed-loop prediction and
the open-loop replay of the measured command."""

from __future__ import annotations

import os

from servotune.kernel.model import RPM_PER_VOLT
from servotune.plots.style import COLORS, FIGSIZE, pyplot, save_figure


def plot_validation(result, path: str | os.PathLike, title: str = "", y_scale: float = RPM_PER_VOLT,
                    y_label: str = "speed [RPM]") -> None:
    """Write a PNG: speed [RPM] (set-point, measured, predicted, replay) and command [V].

    Parameters
    ----------
    result : servotune.design.validation.ValidationResult
        The comparison.
    path : path-like
        PNG file, written atomically.
    title : str
        Figure title (the log's name).
    y_scale : float
        Output units per volt of the result's signals (the CE110 tacho: 200 RPM).
    y_label : str
        The output axis' label.
    """
    plt = pyplot()
    fig, (ax_y, ax_u) = plt.subplots(2, 1, figsize=FIGSIZE, sharex=True, gridspec_kw={"height_ratios": [3, 2]})
    t = result.t_s
    ax_y.step(t, result.r_v * y_scale, where="post", color=COLORS["setpoint"], lw=0.8, label="set-point")
    ax_y.plot(t, result.y_v * y_scale, color=COLORS["data"], lw=1.2, label="measured")
    ax_y.plot(t, result.y_predicted_v * y_scale, color=COLORS["model"], lw=1.0, ls="--",
              label=f"predicted, closed loop (fit {result.fit_percent['speed']:.1f} %)")
    ax_y.plot(t, result.y_replay_v * y_scale, color=COLORS["kuhn"], lw=0.8, ls=":",
              label=f"model fed the measured command (fit {result.fit_percent['speed_open_loop']:.1f} %)")
    ax_y.set_ylabel(y_label)
    ax_y.set_title(title or "measured against predicted")
    ax_y.legend(loc="best", fontsize=8)
    ax_u.step(t, result.u_v, where="post", color=COLORS["u"], lw=1.0, label="measured")
    ax_u.step(t, result.u_predicted_v, where="post", color=COLORS["model"], lw=0.8, ls="--",
              label=f"predicted (fit {result.fit_percent['command']:.1f} %)")
    ax_u.set_ylabel("command [V]")
    ax_u.set_xlabel("time [s]")
    ax_u.legend(loc="best", fontsize=8)
    if result.warnings:
        fig.text(0.01, 0.005, "warnings: " + "; ".join(w[:80] for w in result.warnings[:3]), fontsize=7,
                 color="#b00000", va="bottom")
    fig.tight_layout()
    save_figure(fig, path)
