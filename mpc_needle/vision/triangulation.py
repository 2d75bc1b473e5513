"""3-D points from matched pixels of the two views, with their covariance.

The pixels are undistorted (``cv2.undistortPoints``) and triangulated
linearly (``cv2.triangulatePoints``) in world coordinates.  The covariance
of each point is the first-order propagation of an isotropic pixel error
σ_px through the two projections: Σ = σ_px² (JᵀJ)⁻¹ with J the 4 x 3
Jacobian of the stacked pixels (u_f, v_f, u_s, v_s) with respect to the
point.  With the default rig (orthogonal views, 0.25 mm per pixel) a point's
lateral coordinates each come from one view and its depth from both, so
Σ ≈ diag(1, 1, 1/2) (0.25 mm σ_px)².
"""

from __future__ import annotations

import cv2
import numpy as np

from ..errors import ParameterError
from .camera import StereoRig

__all__ = ["triangulate", "triangulate_normalised", "triangulation_covariance"]


def _pixels(name: str, uv: np.ndarray) -> np.ndarray:
    a = np.asarray(uv, float)
    if a.ndim != 2 or a.shape[1] != 2:
        raise ParameterError(name, a.shape, "pixels of shape (n, 2)", "triangulation")
    return a


def triangulate(rig: StereoRig, uv_front: np.ndarray, uv_side: np.ndarray) -> np.ndarray:
    """World points (n, 3), m, seen at pixels ``uv_front`` and ``uv_side`` (each (n, 2), matched row by row)."""
    a, b = _pixels("uv_front", uv_front), _pixels("uv_side", uv_side)
    if len(a) != len(b):
        raise ParameterError("uv_side", len(b), f"as many pixels as uv_front ({len(a)})", "triangulation")
    return triangulate_normalised(rig, rig.front.normalised(a), rig.side.normalised(b))


def triangulate_normalised(rig: StereoRig, na: np.ndarray, nb: np.ndarray) -> np.ndarray:
    """World points (n, 3), m, from undistorted normalised image coordinates (x/z, y/z) of the two views."""
    if len(na) != len(nb):
        raise ParameterError("nb", len(nb), f"as many points as na ({len(na)})", "triangulation")
    if len(na) == 0:
        return np.zeros((0, 3))
    Pa = np.hstack([rig.front.R, rig.front.t[:, None]])
    Pb = np.hstack([rig.side.R, rig.side.t[:, None]])
    X = cv2.triangulatePoints(Pa, Pb, np.ascontiguousarray(np.asarray(na, float).T),
                              np.ascontiguousarray(np.asarray(nb, float).T))
    return (X[:3] / X[3]).T


def triangulation_covariance(rig: StereoRig, points_m: np.ndarray, pixel_std_px: float) -> np.ndarray:
    """Covariance (n, 3, 3), m², of points triangulated from pixels with an isotropic error ``pixel_std_px``."""
    p = np.asarray(points_m, float).reshape(-1, 3)
    J = np.concatenate([rig.front.project_jacobian(p), rig.side.project_jacobian(p)], axis=1)  # (n, 4, 3)
    return pixel_std_px ** 2 * np.linalg.inv(np.einsum("nki,nkj->nij", J, J))
