"""Figures of the controller comparison (paper Fig. 5 per configuration).

Every function takes ``ax=`` and returns its figure; none calls ``plt.show()``.  Lengths in mm.
"""

from __future__ import annotations

from collections.abc import Sequence

import matplotlib
import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure

from ..experiments.comparison import ComparisonResult, config_key
from .axes import figure_axes

__all__ = ["plot_fig5", "plot_scenario_summary"]


def plot_fig5(result: ComparisonResult, motion: str, ax: Axes | Sequence[Axes] | None = None,
              scenario: str = "") -> Figure:
    """Paper Fig. 5 as small multiples: one panel per configuration of ``motion`` (of ``scenario`` in a suite),
    every seed.

    Each panel draws, against the tip depth, the distance from the target to the tip axis of the model
    (solid) and as measured (thin, same colour), one colour per seed; its title gives the configuration and
    its targeting error (mean ± std over the seeds, mm).  The panels share their axes; the vertical range
    is that of the model curves (the measured axis is noisy near the surface, where a small error of the
    measured direction moves the axis far at the target's depth: paper Section III-C).

    ``ax``: one axes per configuration (sorted by controller, UKF, rate) or None.  Returns the figure.
    """
    panels: dict = {}
    for key, ser in sorted(result.series.items(), key=lambda kv: tuple(map(str, kv[0]))):
        if key[:2] == (scenario, motion):
            panels.setdefault(tuple(key[2:5]), []).append((key[5], ser))
    if not panels:
        raise ValueError(f"no Fig. 5 series for motion {motion!r}" + (f" of scenario {scenario!r}" if scenario else ""))
    errors: dict = {}
    for t in result.trials:
        if "error" not in t and config_key(t)[:2] == (scenario, motion):
            errors.setdefault(config_key(t)[2:], []).append(t["targeting_error_mm"])
    keys = sorted(panels, key=lambda k: (k[0], not k[1], -float(k[2])))
    cols = min(4, len(keys))
    rows = -(-len(keys) // cols)
    fig, axes = figure_axes(ax, len(keys) if ax is not None else rows * cols, (3.2 * cols, 2.6 * rows + 0.4),
                            shape=(rows, cols))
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
    name = f"{scenario}, " if scenario else ""
    if ax is None:
        for a in axes[len(keys):]:  # the grid's unused panels
            a.set_visible(False)
    fig.suptitle(f"Fig. 5, {name}{motion} motion: distance from the target to the tip axis (solid: model; thin: "
                 "measured; one colour per seed)", fontsize="medium")
    return fig


def plot_scenario_summary(result: ComparisonResult, scenario: str,
                          ax: Axes | Sequence[Axes] | None = None) -> Figure:
    """A scenario of a suite at a glance: targeting error (mean ± std over the seeds, and every seed as a dot)
    and success rate (< 1 mm), per controller, for each UKF setting and imaging rate.

    ``ax``: two axes (error, success) or None.  Returns the figure.
    """
    configs = [c for c in result.configurations if c.get("scenario", "") == scenario]
    if not configs:
        raise ValueError(f"no configurations of scenario {scenario!r}")
    fig, (a_err, a_ok) = figure_axes(ax, 2, (10.0, 3.6))
    cases = sorted({(c["ukf"], c["rate_hz"]) for c in configs}, key=lambda k: (not k[0], -float(k[1])))
    controllers = sorted({c["controller"] for c in configs})
    width = 0.8 / len(controllers)
    errors: dict = {}
    for t in result.trials:
        if "error" not in t and config_key(t)[0] == scenario:
            errors.setdefault(config_key(t)[2:], []).append(t["targeting_error_mm"])
    for j, ctrl in enumerate(controllers):
        x = np.arange(len(cases)) + (j - (len(controllers) - 1) / 2) * width
        by = {(c["ukf"], c["rate_hz"]): c for c in configs if c["controller"] == ctrl}
        mean = [by[k]["targeting_error_mm"]["mean"] if k in by else np.nan for k in cases]
        std = [by[k]["targeting_error_mm"]["std"] if k in by else np.nan for k in cases]
        bars = a_err.bar(x, mean, width, yerr=std, capsize=3, alpha=0.7, label=ctrl)
        for xi, k in zip(x, cases):
            e = errors.get((ctrl, *k), [])
            a_err.plot(np.full(len(e), xi), e, ".", ms=3, color="k", alpha=0.5)
        a_ok.bar(x, [100 * by[k]["success_rate"] if k in by else np.nan for k in cases], width,
                 color=bars.patches[0].get_facecolor(), label=ctrl)
    labels = [f"UKF {'on' if u else 'off'}\n{float(r):g} Hz" for u, r in cases]
    for a in (a_err, a_ok):
        a.set_xticks(np.arange(len(cases)), labels, fontsize="small")
        a.grid(True, axis="y", alpha=0.3)
        a.legend(fontsize="small")
    a_err.axhline(1.0, color="0.4", lw=0.8, ls="--")
    a_err.set_ylabel("targeting error (mm)")
    a_ok.set_ylabel("success < 1 mm (%)")
    a_ok.set_ylim(0, 105)
    fig.suptitle(f"{scenario}: targeting error (mean ± std, dots: seeds) and success rate", fontsize="medium")
    return fig
