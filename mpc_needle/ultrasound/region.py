"""The search region of one volume from the model's prediction: a tube around the predicted needle.

The predicted needle points and their covariances (the estimator's uncertainty propagated to the points,
:meth:`~mpc_needle.estimation.ukf.TissueMotionEstimator.point_distribution`) set a tube: at each point its radius
is ``k_sigma`` standard deviations of the point's largest uncertainty across the needle, plus a margin (the
needle's own echo, and its motion during a sweep); it reaches beyond the predicted tip by ``k_sigma`` of the
tip's uncertainty along the needle plus the margin.  The detector searches the voxels of the tube only, in the
box that holds it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import check_range, prediction_arrays
from .volume import Volume

__all__ = ["SearchTube", "search_tube"]


@dataclass(frozen=True, eq=False)
class SearchTube:
    """Where to search a volume.

    Attributes
    ----------
    box : tuple of slice
        The voxel box holding the tube, as indices of ``Volume.data`` (elevation, lateral, depth).
    mask : ndarray of bool
        The tube's voxels within the box (the box's shape).
    centre_m : ndarray, shape (m, 3)
        The tube's centreline, world, m: the predicted needle, extended beyond the tip.
    radius_m : ndarray, shape (m,)
        Its radius at each centreline point, m.
    fraction : float
        Share of the volume's voxels in the tube.
    """

    box: tuple[slice, slice, slice]
    mask: np.ndarray
    centre_m: np.ndarray
    radius_m: np.ndarray
    fraction: float


def search_tube(volume: Volume, mean_points_m: np.ndarray, covariances_m2: np.ndarray, *, k_sigma: float = 3.0,
                margin_m: float = 1.5e-3) -> SearchTube | None:
    """The tube of ``volume`` around the predicted needle; None if it misses the volume.

    Parameters
    ----------
    volume : Volume
    mean_points_m : ndarray, shape (m, 3)
        Predicted needle points from the base side to the tip, world, m (m >= 2).
    covariances_m2 : ndarray, shape (m, 3, 3)
        Their covariances, m².
    k_sigma : float
        Radius in standard deviations.
    margin_m : float
        Added to the radius and to the reach beyond the tip, m.
    """
    check_range("k_sigma", k_sigma, 0.0, 20.0, "ultrasound search region")
    check_range("margin_m", margin_m, 0.0, 0.05, "ultrasound search region", unit="m")
    mean, cov = prediction_arrays(mean_points_m, covariances_m2, "ultrasound search region")
    t = np.gradient(mean, axis=0)
    t /= np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-12)
    P = np.eye(3)[None] - t[:, :, None] * t[:, None, :]  # projector across the needle
    across = np.linalg.eigvalsh(P @ cov @ P)[:, -1]
    radius = k_sigma * np.sqrt(np.maximum(across, 0.0)) + margin_m
    along = float(t[-1] @ cov[-1] @ t[-1])
    reach = k_sigma * np.sqrt(max(along, 0.0)) + margin_m
    centre = np.vstack([mean, mean[-1] + reach * t[-1]])
    radius = np.append(radius, radius[-1])
    # the box: the centreline's voxels, widened by the largest radius
    idx = volume.index(centre)
    pad = radius.max() / volume.spacing_m
    lo = np.floor(idx.min(axis=0) - pad).astype(int)
    hi = np.ceil(idx.max(axis=0) + pad).astype(int) + 1
    shape = np.array(volume.shape_ijk)
    lo, hi = np.maximum(lo, 0), np.minimum(hi, shape)
    if np.any(hi - lo < 2):
        return None
    box = (slice(lo[2], hi[2]), slice(lo[1], hi[1]), slice(lo[0], hi[0]))
    # each voxel against the centreline point at its abscissa along the needle's axis (the needle is monotone
    # along it): inside if within the radius there
    gi, gj, gk = (np.arange(a, b) for a, b in zip(lo, hi))
    K, J, Ii = np.meshgrid(gk, gj, gi, indexing="ij")
    pts = volume.world(np.stack([Ii, J, K], axis=-1).reshape(-1, 3))
    axis = centre[-1] - centre[0]
    axis /= max(np.linalg.norm(axis), 1e-12)
    uc = (centre - centre[0]) @ axis
    if np.any(np.diff(uc) <= 0):
        order = np.argsort(uc)  # a needle bent back on itself: keep its points in order of abscissa
        uc, centre, radius = uc[order], centre[order], radius[order]
    u = (pts - centre[0]) @ axis
    c = np.column_stack([np.interp(u, uc, centre[:, d]) for d in range(3)])
    r = np.interp(u, uc, radius)
    inside = (u >= uc[0] - radius[0]) & (u <= uc[-1]) & (np.einsum("ni,ni->n", pts - c, pts - c) <= r * r)
    mask = inside.reshape(K.shape)
    if not mask.any():
        return None
    return SearchTube(box, mask, centre, radius, float(mask.sum() / volume.data.size))
