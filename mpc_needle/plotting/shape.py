"""Figures of the needle model: the shape after an insertion (paper Fig. 2) and a K_T fit.

Every function takes ``ax=`` and returns its figure; none calls ``plt.show()``.  Lengths in mm.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure

from ..model.insertion import InsertionRecord
from .axes import figure_axes


def plot_shape(record: InsertionRecord, ax: Sequence[Axes] | None = None, label: str = "") -> Figure:
    """Two orthogonal views of the final needle and rest cut path, and tip deflection versus depth.

    Like the paper's Fig. 2.  ``ax`` is a sequence of three axes (x–z view,
    y–z view, deflection curve) or None for a new figure.  Lengths in mm.
    """
    fig, (ax_xz, ax_yz, ax_d) = figure_axes(ax, 3, (12.0, 4.0))
    pts = record.final_points_m * 1e3
    cut = record.cut_path_m * 1e3
    for a, c, name in ((ax_xz, 0, "x"), (ax_yz, 1, "y")):
        a.plot(pts[:, 2], pts[:, c], color="tab:red", label=f"needle {label}".strip())
        if len(cut):
            a.plot(cut[:, 2], cut[:, c], color="tab:green", lw=1, ls="--", label="rest cut path")
        a.axvline(0.0, color="k", lw=0.8)
        a.set_xlabel("z (mm)")
        a.set_ylabel(f"{name} (mm)")
        a.set_title(f"{name}–z view (surface at z = 0)")
        a.legend(loc="best", fontsize="small")
    ax_d.plot(record.depth_m * 1e3, record.tip_deflection_m * 1e3, marker=".", ms=3, label=label or None)
    ax_d.set_xlabel("tip depth (mm)")
    ax_d.set_ylabel("tip deflection from initial axis (mm)")
    ax_d.set_title("tip deflection")
    ax_d.grid(True, alpha=0.3)
    return fig


def plot_deflection_fit(depth_m: np.ndarray, measured_m: np.ndarray, model_m: np.ndarray,
                        model_depth_m: np.ndarray, ax: Axes | None = None, kt: float | None = None) -> Figure:
    """Measured tip deflection and the fitted model curve (mm)."""
    fig, (a,) = figure_axes(ax, 1, (5.0, 4.0))
    a.plot(depth_m * 1e3, measured_m * 1e3, "o", ms=3, label="measured")
    lab = f"model, K_T = {kt:.0f} N/m²" if kt is not None else "model"
    a.plot(model_depth_m * 1e3, model_m * 1e3, "-", label=lab)
    a.set_xlabel("tip depth (mm)")
    a.set_ylabel("tip deflection (mm)")
    a.legend()
    a.grid(True, alpha=0.3)
    return fig
