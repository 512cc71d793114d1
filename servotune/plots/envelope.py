"""The operating-envelope figure: overshoot, settling over the time allowed, and steady-state error
over the error allowed, against step size, for each controller on the nominal model and on the
corners of the robust box (``servotune.design.envelope``)."""

from __future__ import annotations

import math
import os

from servotune.plots.style import COLORS, FIGSIZE, pyplot, save_figure

_FIGURES = (("overshoot_percent", "overshoot [%]", "overshoot_percent"),
            ("settle_over_allowed", "settling / allowed", "settle"),
            ("sse_over_allowed", "|steady-state error| / allowed", "sse"))


def save_envelope_figure(path: str | os.PathLike, rows: dict, targets: dict, unit: str = "RPM") -> None:
    """Write the figure of :func:`servotune.pipeline.envelope_summary`'s ``by_size`` rows.

    Parameters
    ----------
    path : str or path-like
        A ``.png`` file.
    rows : dict
        {controller label: {"nominal": by_size rows, "corners": by_size rows or None, "key": colour key}}.
    targets : dict
        {"nominal": overshoot target [%], "corners": overshoot target [%]}.
    unit : str
        The step size's unit: RPM on the CE110 (rows keyed ``step_rpm``), the rig's output unit
        elsewhere (``step_y``).
    """
    plt = pyplot()
    fig, axes = plt.subplots(3, 1, figsize=(FIGSIZE[0], FIGSIZE[1] * 1.2), sharex=True)
    for label, data in rows.items():
        color = COLORS.get(data.get("key", ""), None)
        for which, style in (("nominal", "-o"), ("corners", "--s")):
            r = data.get(which)
            if not r:
                continue
            x = [row["step_rpm"] if "step_rpm" in row else row["step_y"] for row in r]
            for ax, (field, _, _) in zip(axes, _FIGURES):
                y = [min(row[field], 1e3) if math.isfinite(row[field]) else 1e3 for row in r]
                ax.plot(x, y, style, color=color, markersize=3,
                        label=f"{label} ({'nominal model' if which == 'nominal' else '8 corners, worst'})")
    axes[0].axhline(targets["nominal"], color=COLORS["band"], lw=0.8, ls="-")
    axes[0].axhline(targets["corners"], color=COLORS["band"], lw=0.8, ls="--")
    for ax, (_, ylabel, _) in zip(axes, _FIGURES):
        ax.set_ylabel(ylabel)
        ax.set_xscale("log")
        ax.set_yscale("symlog", linthresh=1.0)
    for ax in axes[1:]:
        ax.axhline(1.0, color=COLORS["band"], lw=0.8)
    axes[-1].set_xlabel(f"step size [{unit}] (worst over directions, from rest, in motion, at the top)")
    axes[0].legend(loc="upper right", ncol=1)
    axes[0].set_title("Operating envelope: each figure at or below its target line meets it")
    save_figure(fig, path)
