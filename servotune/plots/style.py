"""The shared look of every servotune figure."""

from __future__ import annotations

import io
import os

from servotune.kernel.errors import InputError
from servotune.kernel.jsonfile import write_atomic

# One palette for the whole project, so a controller has the same colour in every figure.
COLORS = {
    "data": "#7f7f7f",
    "model": "#d62728",
    "setpoint": "#000000",
    "band": "#2ca02c",
    "limit": "#9467bd",
    "kuhn": "#1f77b4",
    "pid111": "#ff7f0e",
    "pidnn": "#d62728",
    "pidnn-init": "#e377c2",
    "pid-path": "#8c564b",
    "u": "#17becf",
}
FIGSIZE = (9.0, 6.0)
DPI = 110


def pyplot():
    """matplotlib.pyplot with a headless backend and the project's rc settings."""
    import matplotlib

    if "MPLBACKEND" not in os.environ:
        matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    plt.rcParams.update({
        "axes.grid": True,
        "grid.alpha": 0.3,
        "axes.spines.top": False,
        "axes.spines.right": False,
        "font.size": 9,
        "legend.fontsize": 8,
        "legend.frameon": False,
        "lines.linewidth": 1.4,
    })
    return plt


def require_png(path: str | os.PathLike) -> None:
    """Refuse a plot path that does not end in .png (``InputError``): the commands call it before
    any work, :func:`save_figure` again before writing.

    Parameters
    ----------
    path : str or path-like
        The plot's file name.
    """
    if not str(path).lower().endswith(".png"):
        raise InputError(f"{path}: plots are written as PNG; give a file name ending in .png")


def save_figure(fig, path: str | os.PathLike) -> None:
    """Save ``fig`` as PNG atomically (an existing file is replaced only by a complete one)."""
    try:
        require_png(path)
        buf = io.BytesIO()
        fig.savefig(buf, format="png", dpi=DPI, bbox_inches="tight")
    finally:
        pyplot().close(fig)
    write_atomic(path, buf.getvalue())
