"""The one axes helper of every figure: draw on the caller's axes, or on a new figure's.

Every plotting function of the package takes ``ax=`` (an axes, a sequence of
axes, or None) and returns its :class:`~matplotlib.figure.Figure`; none calls
``plt.show()`` or touches pyplot's global state.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure

__all__ = ["figure_axes"]


def figure_axes(ax: Axes | Sequence[Axes] | None, count: int, figsize: tuple[float, float],
                shape: tuple[int, int] | None = None) -> tuple[Figure, list[Axes]]:
    """The figure and ``count`` axes to draw on.

    Parameters
    ----------
    ax : Axes, sequence of Axes, or None
        The caller's axes (exactly ``count`` of them), or None for a new figure.
    count : int
        Number of axes the figure needs.
    figsize : (float, float)
        Size of a new figure, inches.
    shape : (int, int), optional
        Rows and columns of a new figure's axes (default one row).

    Returns
    -------
    (Figure, list of Axes)
    """
    if ax is None:
        fig = Figure(figsize=figsize, layout="constrained")
        rows, cols = shape or (1, count)
        return fig, list(np.ravel(fig.subplots(rows, cols, squeeze=False)))
    axes = list(np.ravel(ax)) if isinstance(ax, (list, tuple, np.ndarray)) else [ax]
    if len(axes) != count:
        raise ValueError(f"expected {count} axes, got {len(axes)}")
    return axes[0].figure, axes


def animate(frames: Sequence, path: str, draw, count: int, figsize: tuple[float, float], fps: int) -> str:
    """Save a GIF (Pillow writer) of ``frames``, each drawn by ``draw(frame, ax=axes)`` on ``count`` stacked axes
    of one figure; returns the path."""
    from matplotlib.animation import FuncAnimation, PillowWriter

    if not frames:
        raise ValueError("no frames to animate")
    fig = Figure(figsize=figsize, layout="constrained")
    axes = list(fig.subplots(count, 1))

    def one(i: int):
        for a in axes:
            a.clear()
        draw(frames[i], ax=axes)
        return []

    FuncAnimation(fig, one, frames=len(frames), blit=False).save(path, writer=PillowWriter(fps=fps))
    return path
