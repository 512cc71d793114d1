"""Closed-loop response figures: speed in RPM with set-point, ±2 % band and the physical limit,
and the control signal with its limits; several controllers on one figure like the paper's
Fig. 4–6. Every figure goes through ``servotune.plots.style``."""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from servotune.plots.style import COLORS, FIGSIZE, pyplot, save_figure

_FALLBACK = ("#8c564b", "#bcbd22", "#7f7f7f", "#17becf", "#2ca02c")


@dataclass(frozen=True)
class Trace:
    """One controller's run: ``label`` for the legend, ``key`` for its colour in ``COLORS``."""

    label: str
    t_s: np.ndarray
    r_v: np.ndarray
    y_v: np.ndarray
    u_v: np.ndarray
    key: str = ""
    linestyle: str | tuple = "-"


def response_figure(traces: Sequence[Trace], segments: Sequence = (), title: str = "",
                    u_min_v: float = -10.0, u_max_v: float = 10.0, rpm_per_volt: float = 200.0,
                    zoom_s: float | None = None, y_label: str = "speed [RPM]", u_label: str = "u [V]"):
    """A figure with the speed (top) and the control signal (bottom) of every trace.

    Parameters
    ----------
    traces : sequence of Trace
        Runs on one time base (the first trace's set-point is drawn).
    segments : sequence of servotune.design.metrics.SegmentMetrics
        For each set-point segment: the ±2 % band after the step and a marker at the sampled
        physical limit (the earliest instant any controller could be settled).
    zoom_s : float, optional
        Show only this long after each segment start in extra columns (for the fast responses
        the 5 s panels flatten); None for the whole record.
    y_label, u_label : str
        Axis labels of the output (drawn times ``rpm_per_volt``: on another rig, its unit per
        design-frame volt) and of the command.
    """
    plt = pyplot()
    if not traces:
        raise ValueError("nothing to plot")
    windows = [(None, None)]
    if zoom_s is not None and segments:
        windows = [(seg.start_s, seg.start_s + zoom_s) for seg in segments]
    fig, axes = plt.subplots(2, len(windows), figsize=(FIGSIZE[0] * max(1, 0.55 * len(windows)), FIGSIZE[1]),
                             sharex="col", squeeze=False, gridspec_kw={"height_ratios": [2, 1]})
    ref = traces[0]
    t_end = ref.t_s[-1] + (ref.t_s[1] - ref.t_s[0])
    for col, (lo, hi) in enumerate(windows):
        ax_y, ax_u = axes[0, col], axes[1, col]
        # Draw only the samples a zoomed panel shows (one beyond each edge): the full record in
        # every panel costs seconds of rendering for nothing.
        keep = (slice(None) if lo is None else
                slice(max(int(np.searchsorted(ref.t_s, lo)) - 1, 0), int(np.searchsorted(ref.t_s, hi)) + 2))
        ax_y.step(ref.t_s[keep], ref.r_v[keep] * rpm_per_volt, where="post", color=COLORS["setpoint"], lw=1.0,
                  ls="--", label="set-point")
        for seg in segments:
            _band_and_limit(ax_y, seg, t_end, label=(seg is segments[0]))
        for i, tr in enumerate(traces):
            color = COLORS.get(tr.key, _FALLBACK[i % len(_FALLBACK)])
            ax_y.plot(tr.t_s[keep], tr.y_v[keep] * rpm_per_volt, color=color, ls=tr.linestyle, label=tr.label)
            ax_u.step(tr.t_s[keep], tr.u_v[keep], where="post", color=color, lw=1.0, ls=tr.linestyle,
                      label=tr.label)
        for lim in (u_min_v, u_max_v):
            ax_u.axhline(lim, color=COLORS["limit"], lw=0.8, ls=":")
        ax_u.set_ylim(u_min_v - 0.1 * (u_max_v - u_min_v), u_max_v + 0.1 * (u_max_v - u_min_v))
        if lo is not None:
            ax_y.set_xlim(lo, hi)
            sel = (ref.t_s >= lo) & (ref.t_s <= hi)
            vals = np.concatenate([tr.y_v[sel] for tr in traces] + [ref.r_v[sel]]) * rpm_per_volt
            pad = 0.1 * max(np.ptp(vals), 1.0)
            ax_y.set_ylim(vals.min() - pad, vals.max() + pad)
            ax_y.set_title(segments[col].name)
        ax_y.set_ylabel(y_label if col == 0 else "")
        ax_u.set_ylabel(u_label if col == 0 else "")
        ax_u.set_xlabel("t [s]")
    axes[0, 0].legend(loc="lower right")
    axes[1, 0].plot([], [], color=COLORS["limit"], ls=":", label="actuator limits")
    axes[1, 0].legend(loc="upper right")
    if title:
        fig.suptitle(title)
    return fig


def _band_and_limit(ax, seg, t_end: float, label: bool) -> None:
    band = getattr(seg, "band_rpm", None)
    if band is None:
        return
    ax.fill_between([seg.start_s, min(seg.end_s, t_end)], seg.to_rpm - band, seg.to_rpm + band,
                    color=COLORS["band"], alpha=0.15, lw=0, label="±2 % band" if label else None)
    bound = seg.bound_settling_time_s
    if bound is not None:
        ax.axvline(seg.start_s + bound, color=COLORS["limit"], lw=1.0, ls="-.",
                   label="physical limit (sampled)" if label else None)


def save_response_figure(path: str | os.PathLike, traces: Sequence[Trace], segments: Sequence = (),
                         **kwargs) -> None:
    """:func:`response_figure` written as PNG, atomically."""
    save_figure(response_figure(traces, segments, **kwargs), path)
