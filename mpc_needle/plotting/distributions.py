"""Distributions of results: box plots of targeting errors per configuration or grid point.

Every function takes ``ax=`` and returns its figure; none calls ``plt.show()``.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure

from .axes import figure_axes

__all__ = ["plot_error_distribution"]


def plot_error_distribution(groups: Mapping[str, Sequence[float]], ax: Axes | None = None,
                            title: str = "targeting error per configuration") -> Figure:
    """Box plot (with the points) of targeting errors, mm, one box per labelled group."""
    fig, (ax,) = figure_axes(ax, 1, (max(6.0, 0.6 * len(groups) + 2.0), 4.5))
    labels = list(groups)
    data = [np.asarray(groups[k], float) for k in labels]
    ax.boxplot(data, showfliers=False)
    ax.set_xticks(range(1, len(labels) + 1), labels)
    rng = np.random.default_rng(0)  # jitter only
    for i, d in enumerate(data, start=1):
        ax.plot(i + rng.uniform(-0.12, 0.12, len(d)), d, ".", color="tab:blue", ms=3, alpha=0.6)
    ax.axhline(1.0, color="tab:red", ls="--", lw=0.8, label="1 mm (success)")
    ax.set_ylabel("targeting error (mm)")
    ax.set_xlabel("configuration")
    ax.set_title(title)
    ax.tick_params(axis="x", labelrotation=60, labelsize="x-small")
    ax.legend(fontsize="x-small")
    return fig
