"""The plant's tissue motion as a displacement field of depth and time (non-rigid motion).

The motion profile gives the lateral translation a(t) of the tissue at its surface.  The field carries a rest
point x (tissue at rest, world frame at t = 0) to

    x' = s₀ + R(t) (x − s₀) + (1 + g·(x − s₀)·n) a(t) + w φ(t) n,

with s₀ the surface point and n its normal: the lateral amplitude varies with depth by the gradient g, the
tissue turns by R(t) (about n and about a lateral axis through s₀) and moves along n.  The rotation angles and
the axial displacement follow φ(t) = ‖a(t)‖ / max ‖a‖, in step with the lateral motion (a breathing organ turns
and slides as it moves).  The map is affine, x' = M(t) x + b(t); with g, the angles and w zero it is the
translation x + a(t) of the ideal phantom.
"""

from __future__ import annotations

import numpy as np

from ..model.geometry import exp_so3
from .motion_profiles import MotionProfile
from .plant_draw import PlantDraw

__all__ = ["TissueField"]


class TissueField:
    """Displacement field of the plant's tissue.

    Parameters
    ----------
    profile : MotionProfile
        The lateral translation a(t) at the surface, m.
    draw : PlantDraw
        The drawn gradient, rotations and axial motion.
    surface_point_m, surface_normal : array_like, shape (3,)
        s₀ and n (unit), world at rest.
    """

    def __init__(self, profile: MotionProfile, draw: PlantDraw, surface_point_m, surface_normal) -> None:
        self.profile = profile
        self.s0 = np.asarray(surface_point_m, float)
        self.n = np.asarray(surface_normal, float) / np.linalg.norm(surface_normal)
        self.g = float(draw.depth_gradient_per_m)
        axis = np.asarray(draw.lateral_axis, float)
        axis = axis - (axis @ self.n) * self.n
        self.lateral_axis = axis / np.linalg.norm(axis)
        self.rot_n, self.rot_l, self.axial = draw.rotation_normal_rad, draw.rotation_lateral_rad, draw.axial_m
        mags = np.linalg.norm(profile.offsets_m, axis=1)
        self._amax = float(mags.max()) if len(mags) else 0.0

    def phase(self, t_s: float) -> float:
        """φ(t) = ‖a(t)‖ / max ‖a‖ at time ``t_s`` (s): in [0, 1], 0 for still tissue."""
        return self._phase_of(self.profile.at(t_s))

    def _phase_of(self, a: np.ndarray) -> float:
        """φ of the lateral translation ``a`` (m)."""
        if self._amax <= 0.0:
            return 0.0
        return float(np.linalg.norm(a)) / self._amax

    def affine(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        """The map x' = M x + b at time ``t_s`` (s).

        Returns
        -------
        M : ndarray, shape (3, 3)
            Rotation plus the depth gradient's shear (dimensionless).
        b : ndarray, shape (3,)
            Translation, m.
        """
        a = self.profile.at(t_s)
        phi = self._phase_of(a)
        R = exp_so3(self.rot_n * phi * self.n) @ exp_so3(self.rot_l * phi * self.lateral_axis)
        M = R + self.g * np.outer(a, self.n)
        b = self.s0 - R @ self.s0 + a + self.axial * phi * self.n - self.g * a * (self.n @ self.s0)
        return M, b

    def displace(self, rest_m: np.ndarray, t_s: float) -> np.ndarray:
        """Rest points (..., 3) at time ``t_s``, m."""
        M, b = self.affine(t_s)
        return np.asarray(rest_m, float) @ M.T + b
