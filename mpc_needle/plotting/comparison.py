"""Figures of the controller comparison (paper Fig. 5 per configuration).

Every function takes ``ax=`` and returns its figure; none calls ``plt.show()``.  Lengths in mm.
"""

from __future__ import annotations

from matplotlib.axes import Axes
from matplotlib.figure import Figure

from ..experiments.comparison import ComparisonResult
from .axes import figure_axes

__all__ = ["plot_fig5"]


def plot_fig5(result: ComparisonResult, motion: str, ax: Axes | None = None) -> Figure:
    """Paper Fig. 5 per configuration (seed 0): model tip-axis distance to the target versus depth.

    ``ax``: one matplotlib axes or None.  Returns the figure.
    """
    fig, (ax,) = figure_axes(ax, 1, (8.0, 4.5))
    for (m, c, u, r), ser in sorted(result.series.items()):
        if m != motion:
            continue
        label = f"{c}, UKF {'on' if u else 'off'}, {r:g} Hz"
        line, = ax.plot(ser["depth_m"] * 1e3, ser["axis_distance_model_m"] * 1e3, lw=1.2, label=f"{label} (model)")
        ax.plot(ser["depth_m"] * 1e3, ser["axis_distance_measured_m"] * 1e3, lw=0.4, alpha=0.35,
                color=line.get_color())
    ax.set_xlabel("tip depth (mm)")
    ax.set_ylabel("distance tip axis – target (mm)")
    ax.set_ylim(0.0, 10.0)
    ax.set_title(f"transversal distance to the target, {motion} motion, seed 0 (thin: measured)")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize="x-small", ncol=2)
    return fig
