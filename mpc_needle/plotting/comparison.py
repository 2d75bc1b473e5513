"""Figures of the controller comparison (paper Fig. 5 per configuration).

Every function takes ``ax=`` and returns its figure; none calls ``plt.show()``.  Lengths in mm.
"""

from __future__ import annotations

from collections.abc import Sequence

import matplotlib
import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure

from ..experiments.comparison import ComparisonResult
from .axes import figure_axes

__all__ = ["plot_fig5"]


def plot_fig5(result: ComparisonResult, motion: str, ax: Axes | Sequence[Axes] | None = None) -> Figure:
    """Paper Fig. 5 as small multiples: one panel per configuration of ``motion``, every seed.

    Each panel draws, against the tip depth, the distance from the target to the tip axis of the model
    (solid) and as measured (thin, same colour), one colour per seed; its title gives the configuration and
    its targeting error (mean ± std over the seeds, mm).  The panels share their axes; the vertical range
    is that of the model curves (the measured axis is noisy near the surface, where a small error of the
    measured direction moves the axis far at the target's depth: paper Section III-C).

    ``ax``: one axes per configuration (sorted by controller, UKF, rate) or None.  Returns the figure.
    """
    panels: dict = {}
    for key, ser in sorted(result.series.items(), key=lambda kv: tuple(map(str, kv[0]))):
        if key[0] == motion:
            panels.setdefault(tuple(key[1:4]), []).append((key[4] if len(key) > 4 else 0, ser))
    if not panels:
        raise ValueError(f"no Fig. 5 series for motion {motion!r}")
    errors: dict = {}
    for t in result.trials:
        if "error" not in t and t["motion"] == motion:
            errors.setdefault((t["controller"], t["ukf"], t["rate_hz"]), []).append(t["targeting_error_mm"])
    keys = sorted(panels, key=lambda k: (k[0], not k[1], -float(k[2])))
    cols = min(4, len(keys))
    rows = -(-len(keys) // cols)
    fig, axes = figure_axes(ax, len(keys), (3.2 * cols, 2.6 * rows + 0.4), shape=(rows, cols))
    top = max(float(np.max(ser["axis_distance_model_m"])) for k in keys for _, ser in panels[k]) * 1e3
    colours = matplotlib.colormaps["viridis"]
    for a, key in zip(axes, keys):
        curves = panels[key]
        for i, (_, ser) in enumerate(curves):
            c = colours(i / max(1, len(curves) - 1) * 0.9)
            depth = ser["depth_m"] * 1e3
            a.plot(depth, ser["axis_distance_measured_m"] * 1e3, lw=0.4, alpha=0.45, color=c)
            a.plot(depth, ser["axis_distance_model_m"] * 1e3, lw=1.1, color=c)
        e = np.array(errors.get(key, [np.nan]))
        a.set_title(f"{key[0]}, UKF {'on' if key[1] else 'off'}, {float(key[2]):g} Hz\n"
                    f"error {np.mean(e):.2f} ± {np.std(e):.2f} mm ({len(curves)} seeds)", fontsize="small")
        a.set_ylim(0.0, 1.1 * top)
        a.grid(True, alpha=0.3)
        a.set_xlabel("tip depth (mm)", fontsize="small")
        a.set_ylabel("tip axis – target (mm)", fontsize="small")
    fig.suptitle(f"Fig. 5, {motion} motion: distance from the target to the tip axis (solid: model; thin: "
                 "measured; one colour per seed)", fontsize="medium")
    return fig
