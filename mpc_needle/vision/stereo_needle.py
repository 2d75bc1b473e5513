"""The needle in 3-D from its two detected centrelines: matched by epipolar geometry, triangulated, resampled.

For points along the front view's centreline, the epipolar line of each in the side image (from the
calibrated relative pose, in undistorted normalised coordinates) crosses the side centreline once: the
needle runs along the image columns, the epipolar lines across them.  The matched pairs are triangulated
(:mod:`mpc_needle.vision.triangulation`).  The tip is triangulated twice, the front tip against the side
centreline and the side tip against the front one (each extended a little beyond its own tip), and the two
are averaged.  From the tip the 3-D curve is resampled every ``spacing_m`` of arc length, down to the entry
point, where the curve meets the tissue surface the calibration places; the arc lengths from the base are
the needle's known length minus the distance from the tip.  Nothing here reads the plant.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import check_range
from .camera import StereoRig
from .needle_detector import Detection
from .smoothing import savgol_smooth
from .triangulation import triangulate_normalised, triangulation_covariance

__all__ = ["TrackedNeedle", "reconstruct_needle"]

#: Columns between matched samples of the front centreline, px (1 mm at the needle).
MATCH_STEP_PX = 4.0
#: Columns between the vertices of the side centreline the epipolar lines are intersected with, px.
SIDE_STEP_PX = 2.0
#: Window of the triangulated curve's smoothing (Savitzky-Golay, cubic), samples of MATCH_STEP_PX.
CURVE_SMOOTH_SAMPLES = 7
#: How far each centreline is extended beyond its tip to match the other view's tip, px.
TIP_EXTENSION_PX = 25.0


@dataclass(frozen=True, eq=False)
class TrackedNeedle:
    """The tracked needle of one stereo frame.

    Attributes
    ----------
    points_m : ndarray, shape (k, 3)
        Points every ``spacing_m`` of arc length from the tip (first) to the entry point, world, m.
    arc_lengths_m : ndarray, shape (k,)
        Their arc lengths from the base, m (the needle's length minus the distance from the tip).
    covariances_m2 : ndarray, shape (k, 3, 3)
        Each point's covariance from the triangulation and the tip's position along the needle, m².
    tip_m : ndarray, shape (3,)
        The tip, m.
    entry_m : ndarray, shape (3,) or None
        Where the tracked needle meets the tissue surface (None if the curve does not reach it), m.
    curve_m : ndarray, shape (n, 3)
        The triangulated centreline from its start to the tip, m.
    """

    points_m: np.ndarray
    arc_lengths_m: np.ndarray
    covariances_m2: np.ndarray
    tip_m: np.ndarray
    entry_m: np.ndarray | None
    curve_m: np.ndarray


def _epipolar_match(E: np.ndarray, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For normalised points ``a`` (n, 2) of the first view, where their epipolar lines (E x_a) cross the
    polyline ``b`` (m, 2) of the second: (matched points (n, 2), found mask (n,)).  A polyline of fewer than two
    points has no segment to cross: nothing is found."""
    if len(b) < 2:
        return np.zeros((len(a), 2)), np.zeros(len(a), bool)
    xa = np.column_stack([a, np.ones(len(a))])
    xb = np.column_stack([b, np.ones(len(b))])
    g = (xa @ E.T) @ xb.T  # (n, m): signed distance (up to scale) of each polyline vertex from each line
    s = np.signbit(g)
    cross = s[:, 1:] != s[:, :-1]
    found = cross.any(axis=1)
    j = np.argmax(cross, axis=1)
    i = np.arange(len(a))
    g0, g1 = g[i, j], g[i, j + 1]
    with np.errstate(invalid="ignore", divide="ignore"):
        t = np.where(found, g0 / (g0 - g1), 0.0)
    return b[j] + t[:, None] * (b[j + 1] - b[j]), found


def _skew(t: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -t[2], t[1]], [t[2], 0.0, -t[0]], [-t[1], t[0], 0.0]])


def reconstruct_needle(rig: StereoRig, front: Detection, side: Detection, length_m: float,
                       surface_point_m: np.ndarray, surface_normal: np.ndarray, spacing_m: float = 5e-3,
                       pixel_std_px: float = 0.2, tip_std_m: float = 1e-4) -> TrackedNeedle | None:
    """The 3-D needle of one stereo frame, or None if the two centrelines do not overlap.

    Parameters
    ----------
    rig : StereoRig
        The calibrated cameras.
    front, side : Detection
        The needle detected in each image.
    length_m : float
        The needle's length, m.
    surface_point_m, surface_normal : array_like, shape (3,)
        The tissue surface (normal into the tissue), world, m.
    spacing_m : float
        Arc length between returned points, m.
    pixel_std_px : float
        Standard deviation of a centreline pixel, px (for the covariance).
    tip_std_m : float
        Standard deviation of the tip along the needle, m: every point's distance from the tip inherits it.
    """
    check_range("length_m", length_m, 1e-3, 2.0, "stereo needle", unit="m")
    check_range("spacing_m", spacing_m, 1e-4, 0.05, "stereo needle", unit="m")
    R, T = rig.relative_pose()
    E = _skew(T) @ R
    # each centreline extended past both its ends, undistorted once
    fe, se = front.centreline(MATCH_STEP_PX, TIP_EXTENSION_PX), side.centreline(SIDE_STEP_PX, TIP_EXTENSION_PX)
    fn_e, sn_e = rig.front.normalised(fe), rig.side.normalised(se)
    fn = fn_e[(fe[:, 0] >= front.u_px[0]) & (fe[:, 0] <= front.tip_px[0])]
    tip_fn, tip_sn = rig.front.normalised(front.tip_px[None, :]), rig.side.normalised(side.tip_px[None, :])
    # the front centreline and the front tip against the side centreline; the side tip against the front one
    matched, ok = _epipolar_match(E, np.vstack([fn, tip_fn]), sn_e)
    tip_s, ok_s = _epipolar_match(E.T, tip_sn, fn_e)
    if ok[:-1].sum() < 2 or not (ok[-1] or ok_s[0]):
        return None
    a = np.vstack([fn[ok[:-1]], tip_fn[ok[-1:]], tip_s[ok_s]])
    b = np.vstack([matched[:-1][ok[:-1]], matched[-1:][ok[-1:]], tip_sn[ok_s]])
    X = triangulate_normalised(rig, a, b)
    n_curve = int(ok[:-1].sum())
    curve, tips = X[:n_curve], X[n_curve:]
    if len(curve) >= CURVE_SMOOTH_SAMPLES:
        # the centrelines' pixel noise makes the triangulated curve wiggle by a few hundredths of a millimetre:
        # smoothed over ~7 mm, so that the distances along it are the needle's, not the wiggle's
        curve = savgol_smooth(curve, CURVE_SMOOTH_SAMPLES, 3)
    tip = np.mean(tips, axis=0)
    # the curve behind the tip, ordered from the tip backward
    n = np.asarray(surface_normal, float)
    n = n / np.linalg.norm(n)
    axis = curve[-1] - curve[0]
    behind = curve[(curve - tip) @ axis < 0][::-1]
    path = np.vstack([tip, behind])
    seg = np.linalg.norm(np.diff(path, axis=0), axis=1)
    dist = np.concatenate(([0.0], np.cumsum(seg)))
    depth = (path - np.asarray(surface_point_m, float)) @ n  # > 0 in the tissue
    entry, d_entry = None, dist[-1]
    out = np.flatnonzero(depth <= 0)
    if len(out):
        k = out[0]
        if k > 0:
            t = depth[k - 1] / (depth[k - 1] - depth[k])
            entry = path[k - 1] + t * (path[k] - path[k - 1])
            d_entry = dist[k - 1] + t * seg[k - 1]
        else:
            entry, d_entry = path[0], 0.0
    count = int(np.floor(d_entry / spacing_m + 1e-9)) + 1
    d = spacing_m * np.arange(count)
    pts = np.column_stack([np.interp(d, dist, path[:, i]) for i in range(3)])
    tangent = np.gradient(pts, axis=0) if len(pts) > 1 else (path[min(1, len(path) - 1)] - path[0])[None, :]
    tangent = tangent / np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-12)
    cov = triangulation_covariance(rig, pts, pixel_std_px) + tip_std_m ** 2 * np.einsum("ni,nj->nij", tangent,
                                                                                         tangent)
    return TrackedNeedle(pts, length_m - d, cov, tip, entry, curve)

