"""One stereo frame of the image tracker: what it searched, what it found, and the model it searched around."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure

from ..sim.image_pipeline import StereoFrame
from .axes import animate, figure_axes

__all__ = ["animate_stereo_frames", "plot_stereo_frame"]


def plot_stereo_frame(frame: StereoFrame, ax: Sequence[Axes] | None = None) -> Figure:
    """Both images of ``frame`` with the search regions (dashed, their edges), the detected centrelines and tips,
    the model's predicted needle and the tracked 3-D points, both reprojected with the calibrated cameras.

    ``ax``: two axes (front, side) or None.  Returns the figure.
    """
    fig, axes = figure_axes(ax, 2, (10.0, 6.0), shape=(2, 1))
    res = frame.result
    for a, img, cam, band, det, name in zip(axes, (frame.front, frame.side), frame.rig.cameras, res.bands,
                                            res.detections, ("front", "side")):
        a.imshow(img, cmap="gray", vmin=0, vmax=255, interpolation="nearest")
        if band is not None:
            for sign, label in ((-1, "search region"), (1, None)):
                a.plot(band.u_px, band.v_px + sign * band.half_width_px, "--", color="tab:orange", lw=0.8,
                       label=label)
        if frame.predicted_m is not None:
            uv = cam.project(frame.predicted_m)
            a.plot(uv[:, 0], uv[:, 1], ".", color="tab:blue", ms=2, label="model (predicted)")
        if det is not None:
            a.plot(det.u_px, det.v_px, "-", color="tab:green", lw=0.8, label="detected centreline")
            a.plot(*det.tip_px, "x", color="tab:red", ms=6, label="detected tip")
        if res.needle is not None:
            uv = cam.project(res.needle.points_m)
            a.plot(uv[:, 0], uv[:, 1], "o", mfc="none", color="yellow", ms=4, label="tracked points (every 5 mm)")
        a.set_xlim(0, cam.width_px - 1)
        a.set_ylim(cam.height_px - 1, 0)
        a.set_xlabel("u (px)")
        a.set_ylabel("v (px)")
        a.set_title(f"{name} camera, frame {frame.index}")
    axes[0].legend(fontsize="x-small", loc="upper right", ncol=3)
    # the needle is a thin line across a 640 px image: show the rows around the search region
    if res.bands[0] is not None:
        for a, band in zip(axes, res.bands):
            if band is not None:
                lo = float(np.min(band.v_px - band.half_width_px)) - 40
                hi = float(np.max(band.v_px + band.half_width_px)) + 40
                a.set_ylim(hi, lo)
    return fig


def animate_stereo_frames(frames: Sequence[StereoFrame], path: str, fps: int = 8) -> str:
    """Save a GIF of tracked stereo frames, each drawn as :func:`plot_stereo_frame` (Pillow writer); returns the
    path."""
    return animate(frames, path, plot_stereo_frame, 2, (10.0, 6.0), fps)
