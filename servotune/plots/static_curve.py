"""Figure of a staircase record and its static curve (dead band, offset, gain)."""

from __future__ import annotations

import os

import numpy as np

from servotune.plots.style import COLORS, pyplot, save_figure


def plot_static_curve(t_s, u_v, y_v, curve, path: str | os.PathLike, title: str = "") -> None:
    """Write a PNG: the staircase over time, and the settled speed against the command with the fit.

    Parameters
    ----------
    t_s, u_v, y_v : array_like
        The record: time [s], command [V], output [tacho V].
    curve : servotune.sysid.static_curve.StaticCurve
        The fit (its levels are drawn as points, its branches as lines).
    path : path-like
        PNG file, written atomically.
    title : str
        Figure title.
    """
    plt = pyplot()
    fig, (ax_t, ax_c) = plt.subplots(1, 2, figsize=(12.0, 5.0), gridspec_kw={"width_ratios": [1.6, 1.0]})
    t, u, y = (np.asarray(a, dtype=float) for a in (t_s, u_v, y_v))
    ax_t.plot(t, y, color=COLORS["data"], lw=0.6, label="speed y [tacho V]")
    ax_t.step(t, u, where="post", color=COLORS["u"], lw=1.0, label="command u [V]")
    ax_t.set_xlabel("time [s]")
    ax_t.set_ylabel("[V]")
    ax_t.legend(loc="upper right")
    ax_t.set_title(title or "staircase record")
    moving = [lv for lv in curve.levels if lv.moving and lv.settled]
    other = [lv for lv in curve.levels if not (lv.moving and lv.settled)]
    ax_c.plot([lv.u_v for lv in moving], [lv.y_v for lv in moving], "o", color=COLORS["kuhn"], ms=4,
              label="settled, moving")
    if other:
        ax_c.plot([lv.u_v for lv in other], [lv.y_v for lv in other], "x", color=COLORS["limit"], ms=5,
                  label="stuck or unsettled")
    grid = np.linspace(min(u.min(), -0.5), max(u.max(), 0.5), 801)
    ax_c.plot(grid, curve.speed_v(grid), color=COLORS["model"], lw=1.0, label=f"fit K = {curve.gain:.4g}")
    if curve.zero_up_v is not None and curve.zero_down_v is not None:
        ax_c.axvspan(curve.zero_down_v, curve.zero_up_v, color=COLORS["band"], alpha=0.15,
                     label=f"dead band [{curve.zero_down_v:+.3f}, {curve.zero_up_v:+.3f}] V, "
                           f"offset {1000 * curve.offset_v:+.1f} mV")
    ax_c.axhline(0.0, color="k", lw=0.5)
    ax_c.axvline(0.0, color="k", lw=0.5)
    ax_c.set_xlabel("command u [V]")
    ax_c.set_ylabel("settled speed y [tacho V]")
    ax_c.set_title("static curve")
    ax_c.legend(loc="upper left")
    fig.tight_layout()
    save_figure(fig, path)
