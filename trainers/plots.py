"""Figures, each drawn from a run's saved files (so any figure can be redrawn without rerunning).

The core here is shared by every trainer; each trainer's own figures follow in a section of their own.
Every figure is a PNG written atomically (a temporary file, then ``os.replace``).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

LABELS = {"none": "no filter", "pf": "particle filter", "kf": "Kalman filter"}


def pyplot():
    """``matplotlib.pyplot`` on the headless Agg backend."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig, path: Path | str, dpi: int = 110) -> None:
    """Save ``fig`` as a PNG at ``path`` atomically and close it."""
    path = Path(path)
    tmp = path.with_name(f".{path.stem}.{os.getpid()}.tmp.png")
    try:
        fig.tight_layout()
        fig.savefig(tmp, dpi=dpi)
        os.replace(tmp, path)
    finally:
        pyplot().close(fig)
        if tmp.exists():
            tmp.unlink()


def mean_band(ax, x, curves, label: str, alpha: float = 0.2):
    """The mean over runs of ``curves [R, T]`` as a line, with the min..max band over runs when R > 1."""
    curves = np.atleast_2d(np.asarray(curves, dtype=np.float64))
    (line,) = ax.plot(x, curves.mean(0), lw=1.2, label=label)
    if curves.shape[0] > 1:
        ax.fill_between(x, curves.min(0), curves.max(0), color=line.get_color(), alpha=alpha)
    return line
