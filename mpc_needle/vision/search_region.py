"""The search region of one image from the model's prediction: the predicted needle with its uncertainty.

The predicted needle points and their covariances (the estimator's uncertainty propagated to the points, e.g.
:meth:`~mpc_needle.estimation.ukf.TissueMotionEstimator.point_distribution`) are projected into the image;
each point's pixel covariance is J Σ Jᵀ (J the projection's Jacobian).  The band follows the projected
centreline, ``k_sigma`` standard deviations across it plus a margin for the needle's own width and the
detector's window, and reaches beyond the predicted tip by ``k_sigma`` of the tip's uncertainty along the
needle (plus the margin); so does its other end.
"""

from __future__ import annotations

import numpy as np

from ..errors import check_range, prediction_arrays
from .camera import PinholeCamera
from .needle_detector import SearchBand

__all__ = ["search_band"]


def search_band(camera: PinholeCamera, mean_points_m: np.ndarray, covariances_m2: np.ndarray, *,
                k_sigma: float = 3.0, margin_px: float = 4.0) -> SearchBand:
    """The band of ``camera``'s image around the predicted needle.

    Parameters
    ----------
    camera : PinholeCamera
        The (calibrated) camera.
    mean_points_m : ndarray, shape (m, 3)
        Predicted needle points from the base side to the tip, world, m.
    covariances_m2 : ndarray, shape (m, 3, 3)
        Their covariances, m².
    k_sigma : float
        Half width of the band in standard deviations.
    margin_px : float
        Added to the half width, and to the reach beyond the tip, px.
    """
    check_range("k_sigma", k_sigma, 0.0, 20.0, "search region")
    check_range("margin_px", margin_px, 0.0, 200.0, "search region", unit="px")
    mean, cov = prediction_arrays(mean_points_m, covariances_m2, "search region")
    uv = camera.project(mean)
    J = camera.project_jacobian(mean)
    C = J @ cov @ np.transpose(J, (0, 2, 1))  # (m, 2, 2) px²
    t = np.gradient(uv, axis=0)
    t /= np.maximum(np.linalg.norm(t, axis=1, keepdims=True), 1e-12)
    n = np.column_stack([-t[:, 1], t[:, 0]])
    sn = np.sqrt(np.maximum(np.einsum("mi,mij,mj->m", n, C, n), 0.0))
    st = np.sqrt(np.maximum(np.einsum("mi,mij,mj->m", t, C, t), 0.0))
    cos = np.maximum(np.abs(t[:, 0]), 0.2)  # a band normal to the curve, measured along the columns
    half = (k_sigma * sn + margin_px) / cos
    # both ends reach k_sigma of their uncertainty along the needle, plus the margin, beyond the prediction
    start = uv[0] - (k_sigma * st[0] + margin_px) * t[0]
    tip_ext = uv[-1] + (k_sigma * st[-1] + margin_px) * t[-1]
    u = np.concatenate(([start[0]], uv[:, 0], [tip_ext[0]]))
    v = np.concatenate(([start[1]], uv[:, 1], [tip_ext[1]]))
    h = np.concatenate(([half[0]], half, [half[-1]]))
    order = np.concatenate(([True], np.diff(u) > 1e-6))  # drop vertices that do not advance along the columns
    return SearchBand(u[order], v[order], h[order])
