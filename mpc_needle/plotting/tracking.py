"""Figures of the tracking experiment (paper Figs. 3 and 4).

Every function takes ``ax=`` and returns its figure; none calls ``plt.show()``.
Lengths in mm, times in s.
"""

from __future__ import annotations

from collections.abc import Sequence

from matplotlib.axes import Axes
from matplotlib.figure import Figure

from ..experiments.tracking_result import CASES, TrackingResult, rate_key
from .axes import figure_axes

#: Case colours of the paper's figures.
CASE_COLOURS = {1: "black", 2: "tab:green", 3: "tab:blue", 4: "tab:red", 5: "goldenrod"}


def plot_tracking_errors(result: TrackingResult, ax: Sequence[Axes] | None = None) -> Figure:
    """Paper Fig. 3: tissue motion and its estimate, then error vs time per case and rate.

    ``ax``: 1 + 2 × (number of rates) axes, or None.  Panel 1: true phantom
    translation (x, y) and the UKF estimates (cases 4, 5); then, per rate,
    the tip position error and the 1 cm prediction error of every case.
    """
    rates = result.settings.rates_hz
    n = 1 + 2 * len(rates)
    fig, axes = figure_axes(ax, n, shape=(n, 1), figsize=(9.0, 2.4 * n))
    rec = result.recording
    t = rec.times_s
    a = axes[0]
    for i, name, ls in ((0, "x", "-"), (1, "y", "--")):
        a.plot(t, rec.true_offsets_m[:, i] * 1e3, color="0.3", ls=ls, lw=2, label=f"phantom {name}")
        for case in (4, 5):
            for r in rates:
                run = result.runs.get((case, r))
                if run is not None:
                    a.plot(t, run.offsets_m[:, i] * 1e3, color=CASE_COLOURS[case], ls=ls, lw=1,
                           alpha=0.9 if r == rates[0] else 0.5,
                           label=f"case {case} {rate_key(r)} Hz {name}")
    a.set_ylabel("translation (mm)")
    a.set_title("(a) phantom translation and UKF estimate")
    a.legend(fontsize="x-small", ncol=4, loc="best")
    for j, r in enumerate(rates):
        for k, (field, what) in enumerate((("position", "tip position error"),
                                          ("prediction", "1 cm prediction error"))):
            a = axes[1 + 2 * j + k]
            for case in CASES:
                run = result.runs.get((case, r))
                if run is None:
                    continue
                if field == "position":
                    a.plot(t, run.position_error_m * 1e3, color=CASE_COLOURS[case], lw=1, label=f"case {case}")
                else:
                    a.plot(t[run.prediction_frames], run.prediction_error_m * 1e3, color=CASE_COLOURS[case], lw=1,
                           label=f"case {case}")
            a.set_ylabel("error (mm)")
            a.set_title(f"({chr(ord('b') + 2 * j + k)}) {what}, images at {rate_key(r)} Hz")
            a.grid(True, alpha=0.3)
            a.legend(fontsize="x-small", ncol=5, loc="upper left")
    axes[-1].set_xlabel("time (s)")
    return fig


def plot_cut_paths(result: TrackingResult, rate_hz: float | None = None, ax: Sequence[Axes] | None = None) -> Figure:
    """Paper Fig. 4: rest cut paths of cases 2-5 at the snapshot instants, front (y-z) and side (x-z) views.

    ``ax``: 2 × (number of instants) axes (front row, side row), or None.
    The plant's needle (grey) and its rest cut path (dotted) are the truth.
    """
    r = result.settings.rates_hz[0] if rate_hz is None else rate_hz
    rec = result.recording
    frames = rec.snapshot_frames
    m = len(frames)
    fig, axes = figure_axes(ax, 2 * m, (3.2 * m, 6.0), shape=(2, m))
    for col, k in enumerate(frames):
        for row, (c, name) in enumerate(((1, "y"), (0, "x"))):
            a = axes[row * m + col]
            needle = rec.true_needles_m[col] * 1e3
            a.plot(needle[:, c], needle[:, 2], color="0.6", lw=3, label="needle (truth)")
            true_cut = rec.true_cut_paths_m[col] * 1e3
            if len(true_cut):
                a.plot(true_cut[:, c], true_cut[:, 2], color="0.2", ls=":", lw=1.5, label="cut path (truth)")
            for case in (2, 3, 4, 5):
                run = result.runs.get((case, r))
                if run is None or len(run.cut_paths_m[col]) == 0:
                    continue
                cut = run.cut_paths_m[col] * 1e3
                a.plot(cut[:, c], cut[:, 2], color=CASE_COLOURS[case], lw=1.2, label=f"case {case}")
            a.set_xlabel(f"{name} (mm)")
            a.set_ylabel("z (mm)")
            a.invert_yaxis()
            view = "front" if row == 0 else "side"
            a.set_title(f"{view} view, t = {rec.times_s[k]:.1f} s", fontsize="small")
            a.grid(True, alpha=0.3)
    axes[0].legend(fontsize="x-small", loc="best")
    return fig
