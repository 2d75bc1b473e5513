"""Figures of targeting runs (paper Fig. 5 and the robot motion).

Every function takes ``ax=`` and returns its figure; none calls ``plt.show()``.
Lengths in mm, times in s.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure

from ..errors import ParameterError
from ..experiments.targeting_result import TargetingResult
from ..model.robot_params import AXES
from .axes import figure_axes


def _label(r: TargetingResult) -> str:
    s = r.settings
    return f"{s.controller}, UKF {'on' if s.ukf else 'off'}, {s.rate_hz:g} Hz"


def plot_axis_distance(results: Sequence[TargetingResult], ax: Axes | None = None) -> Figure:
    """Paper Fig. 5: distance between the tip axis and the target versus tip depth, measured and model."""
    fig, (a,) = figure_axes(ax, 1, (7.0, 4.0))
    for i, r in enumerate(results):
        colour = f"C{i}"
        depth = r.series["depth_m"] * 1e3
        a.plot(depth, r.series["axis_distance_measured_m"] * 1e3, color=colour, lw=0.6, alpha=0.5,
               label=f"{_label(r)}: measured")
        a.plot(depth, r.series["axis_distance_model_m"] * 1e3, color=colour, lw=1.5, label=f"{_label(r)}: model")
    a.set_xlabel("tip depth (mm)")
    a.set_ylabel("distance tip axis – target (mm)")
    a.set_ylim(bottom=0.0)
    a.grid(True, alpha=0.3)
    a.legend(fontsize="x-small")
    a.set_title("transversal distance to the target (Fig. 5)")
    return fig


def plot_paths(result: TargetingResult, ax: Sequence[Axes] | None = None) -> Figure:
    """True, model and measured tip paths and the target, front (y-z) and side (x-z) views."""
    fig, axes = figure_axes(ax, 2, (9.0, 4.5))
    s = result.series
    g = result.target_m * 1e3
    for a, c, name in ((axes[0], 1, "y"), (axes[1], 0, "x")):
        a.plot(s["true_tips_m"][:, c] * 1e3, s["true_tips_m"][:, 2] * 1e3, color="0.2", lw=1.5, label="tip (truth)")
        a.plot(s["model_tips_m"][:, c] * 1e3, s["model_tips_m"][:, 2] * 1e3, color="tab:red", lw=1, label="tip (model)")
        a.plot(s["measured_tips_m"][:, c] * 1e3, s["measured_tips_m"][:, 2] * 1e3, ".", color="tab:blue", ms=1,
               alpha=0.4, label="tip (measured)")
        a.plot(s["base_positions_m"][:, c] * 1e3, s["true_tips_m"][:, 2] * 1e3, color="tab:green", lw=0.8,
               ls="--", label="base lateral position (vs tip depth)")
        a.plot([g[c]], [g[2]], "x", color="k", ms=10, mew=2, label="target")
        a.set_xlabel(f"{name} (mm)")
        a.set_ylabel("z (mm)")
        a.invert_yaxis()
        a.grid(True, alpha=0.3)
        a.set_title(f"{'front' if c == 1 else 'side'} view")
    axes[0].legend(fontsize="x-small")
    return fig


def plot_robot_velocity(result: TargetingResult, ax: Sequence[Axes] | None = None) -> Figure:
    """Base velocity (ruckig output, sampled per control period) and command, with the velocity limits."""
    fig, axes = figure_axes(ax, 2, (9.0, 5.0), shape=(2, 1))
    s = result.series
    t = s["times_s"]
    vmax = np.array(result.motion["max_velocity"])
    for a, idx, unit, scale in ((axes[0], range(3), "mm/s", 1e3), (axes[1], range(3, 6), "rad/s", 1.0)):
        for i in idx:
            line, = a.plot(t, s["base_velocity"][:, i] * scale, lw=1, label=AXES[i])
            a.plot(t, s["command"][:, i] * scale, lw=0.6, ls=":", color=line.get_color())
            a.axhline(vmax[i] * scale, color=line.get_color(), ls="--", lw=0.6)
            a.axhline(-vmax[i] * scale, color=line.get_color(), ls="--", lw=0.6)
        a.set_ylabel(f"base velocity ({unit})")
        a.grid(True, alpha=0.3)
        a.legend(fontsize="x-small", ncol=3)
    axes[0].set_title("robot velocity (solid: ruckig output, dotted: command, dashed: limits)")
    axes[1].set_xlabel("time (s)")
    return fig


def animate_targeting(result: TargetingResult, path: str, fps: int = 8, every: int = 15) -> str:
    """Save a GIF of the insertion: needle, rest cut path, target and tissue displacement, in two views.

    One frame every ``every`` control periods, played at ``fps`` frames/s (Pillow writer).  Returns the path.
    """
    from matplotlib.animation import FuncAnimation, PillowWriter

    s = result.series
    pts = s["needle_points_m"] * 1e3
    g = result.target_m * 1e3
    times = s["times_s"]
    cuts = result.cut_paths
    fig = Figure(figsize=(8.0, 5.0), layout="constrained")
    axes = fig.subplots(1, 2)
    lo = np.minimum(pts[..., :2].min(axis=(0, 1)), g[:2]) - 2.0
    hi = np.maximum(pts[..., :2].max(axis=(0, 1)), g[:2]) + 2.0
    artists = []
    for a, c, name in ((axes[0], 1, "y"), (axes[1], 0, "x")):
        needle, = a.plot([], [], color="0.2", lw=2, label="needle")
        cut, = a.plot([], [], color="tab:green", lw=1, ls="--", label="rest cut path")
        a.plot([g[c]], [g[2]], "x", color="tab:red", ms=10, mew=2, label="target")
        a.axhline(0.0, color="tab:brown", lw=0.8)
        a.set_xlim(lo[c], hi[c])
        a.set_ylim(g[2] + 10.0, -130.0)
        a.set_xlabel(f"{name} (mm)")
        a.set_ylabel("z (mm)")
        a.set_title(f"{'front' if c == 1 else 'side'} view")
        a.grid(True, alpha=0.3)
        artists.append((needle, cut, c))
    axes[0].legend(fontsize="x-small", loc="lower left")
    text = fig.suptitle("")
    frames = list(range(0, len(times), every))
    if frames[-1] != len(times) - 1:
        frames.append(len(times) - 1)

    def draw(i: int):
        cut_pts = None
        for t_c, p in cuts:
            if t_c <= times[i] + 1e-9:
                cut_pts = p
        off = s["true_offsets_m"][i] * 1e3
        for needle, cut, c in artists:
            needle.set_data(pts[i, :, c], pts[i, :, 2])
            if cut_pts is not None and len(cut_pts):
                cut.set_data(cut_pts[:, c] * 1e3, cut_pts[:, 2] * 1e3)
        text.set_text(f"t = {times[i]:.1f} s, depth {s['depth_m'][i] * 1e3:.1f} mm, tissue moved "
                      f"({off[0]:+.1f}, {off[1]:+.1f}) mm")
        return [a for n, cu, _ in artists for a in (n, cu)] + [text]

    anim = FuncAnimation(fig, draw, frames=frames, blit=False)
    anim.save(path, writer=PillowWriter(fps=fps))
    return path


def plot_breathing_following(results: Sequence[TargetingResult], ax: Sequence[Axes] | None = None) -> Figure:
    """Lateral positions over time along the breath's main direction: the tissue's translation at the tip, the
    target, the tip and the needle base, one panel per run (e.g. the two controllers on one seed).

    The breath's direction is the principal axis of the first run's true tissue translation in the surface plane
    (x-y).  The target, tip and base are drawn relative to the target's position at the start, so that a tip that
    reaches the target ends on its line; the tissue's translation at the tip is drawn as a displacement from its
    start.  In mm.  A controller that compensates the motion shows its base following the tissue.

    Parameters
    ----------
    results : sequence of TargetingResult
        The runs, one panel each (at least one).
    ax : sequence of Axes, optional
        One axes per run.

    Returns
    -------
    Figure
    """
    if not results:
        raise ParameterError("results", 0, "at least one targeting run", "breathing figure")
    fig, axes = figure_axes(ax, len(results), (9.0, 2.8 * len(results)), shape=(len(results), 1))
    off = results[0].series["true_offsets_m"][:, :2]
    centred = off - off.mean(axis=0)
    _, _, vt = np.linalg.svd(centred, full_matrices=False)
    u = np.r_[vt[0], 0.0]  # the breath's main lateral direction
    for a, r in zip(axes, results):
        s = r.series
        t = s["times_s"]
        rows = [("tissue at the tip", s["true_offsets_m"], "0.6", "-"),
                ("target", s["true_targets_m"] if "true_targets_m" in s else np.broadcast_to(r.target_m, (len(t), 3)),
                 "k", ":"),
                ("tip", s["true_tips_m"], "tab:red", "-"),
                ("base", s["base_positions_m"], "tab:green", "--")]
        origin = np.asarray(rows[1][1], float)[0]  # the target at the start
        for i, (name, xyz, color, ls) in enumerate(rows):
            xyz = np.asarray(xyz, float)
            lat = (xyz - (xyz[0] if i == 0 else origin)) @ u
            a.plot(t, lat * 1e3, color=color, ls=ls, lw=1.2, label=name)
        a.set_ylabel("lateral (mm)")
        a.set_title(f"{_label(r)}: targeting error {r.targeting_error_m * 1e3:.2f} mm", fontsize="small")
        a.grid(True, alpha=0.3)
    axes[-1].set_xlabel("time (s)")
    axes[0].legend(fontsize="x-small", ncol=4)
    return fig
