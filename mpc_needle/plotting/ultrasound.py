"""One 3-D ultrasound volume: three orthogonal slices through the detected tip, with the detected needle, the
predicted search region and the true needle drawn over them."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure

from ..sim.ultrasound_feed import UltrasoundFrame
from .axes import animate, figure_axes

__all__ = ["animate_volumes", "plot_volume"]

#: The three slices: (title, the array axis held fixed, the volume's (depth, lateral, elevation) axes as (x, y))
_VIEWS = (("along the beam and the needle (elevation fixed)", 0, (1, 0)),
          ("across the beam (depth fixed)", 2, (1, 2)),
          ("across the needle (lateral fixed)", 1, (2, 0)))
_NAMES = ("depth", "lateral", "elevation")


def plot_volume(frame: UltrasoundFrame, ax: Sequence[Axes] | None = None) -> Figure:
    """Three orthogonal slices of ``frame``'s volume through its detected tip (the true tip if none was found):
    the detected points and tip, the predicted region's centreline and edges (projected), and the true needle at
    the volume's capture time.  Axes in mm from the volume's first voxel.

    ``ax``: three axes or None.  Returns the figure.
    """
    fig, axes = figure_axes(ax, 3, (12.0, 9.0), shape=(3, 1))
    vol, det = frame.volume, frame.detection
    h = 1e3 * vol.spacing_m
    centre = det.tip_m if det.found else (frame.true_m[-1] if len(frame.true_m) else vol.world(
        0.5 * (np.array(vol.shape_ijk) - 1)))
    c = np.clip(np.round(vol.index(centre)).astype(int), 0, np.array(vol.shape_ijk) - 1)
    for a, (title, fixed, (xa, ya)) in zip(axes, _VIEWS):
        ijk_axis = {0: 2, 1: 1, 2: 0}[fixed]  # array axis -> (depth, lateral, elevation) index held fixed
        img = np.take(vol.data, c[ijk_axis], axis=fixed)  # 2-D, its axes the other two array axes in order
        rows_axis, cols_axis = [ax_ for ax_ in (2, 1, 0) if ax_ != ijk_axis]  # ijk of the array's remaining axes
        # show with x = ijk axis xa, y = ijk axis ya
        if (rows_axis, cols_axis) != (ya, xa):
            img = img.T
        extent = (-0.5 * h[xa], (img.shape[1] - 0.5) * h[xa], (img.shape[0] - 0.5) * h[ya], -0.5 * h[ya])
        a.imshow(img, cmap="gray", vmin=0, vmax=255, extent=extent, aspect="equal", interpolation="nearest")

        def draw(points, *args, **kw):
            if points is None or len(points) == 0:
                return
            q = vol.index(np.asarray(points, float).reshape(-1, 3)) * h
            a.plot(q[:, xa], q[:, ya], *args, **kw)

        draw(frame.true_m, "-", color="tab:green", lw=1.0, label="true needle")
        if frame.region_centre_m is not None:
            draw(frame.region_centre_m, "--", color="tab:orange", lw=0.8, label="predicted region (centre)")
            q = vol.index(frame.region_centre_m) * h
            r = 1e3 * frame.region_radius_m
            for sign in (-1, 1):
                a.plot(q[:, xa], q[:, ya] + sign * r, ":", color="tab:orange", lw=0.8)
        if det.found:
            draw(det.points_m, "o", mfc="none", color="yellow", ms=4, label="detected points")
            draw(det.tip_m, "x", color="tab:red", ms=8, label="detected tip")
        a.set_xlim(extent[0], extent[1])
        a.set_ylim(extent[2], extent[3])
        a.set_xlabel(f"{_NAMES[xa]} (mm)")
        a.set_ylabel(f"{_NAMES[ya]} (mm)")
        a.set_title(f"volume {frame.index}: {title}", fontsize=9)
    axes[0].legend(loc="upper right", fontsize=7)
    return fig


def animate_volumes(frames: Sequence[UltrasoundFrame], path: str, fps: int = 2) -> str:
    """Save a GIF of tracked volumes, each drawn as :func:`plot_volume` (Pillow writer, one frame per volume at
    the probe's 2 Hz by default); returns the path."""
    return animate(frames, path, plot_volume, 3, (12.0, 9.0), fps)
