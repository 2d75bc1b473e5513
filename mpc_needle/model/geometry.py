"""Poses, rotations and the tissue-surface geometry (numpy side).

Conventions
-----------
* World frame: the tissue surface is a plane (by default z = 0, tissue at
  z > 0); lengths in metres.
* A base pose is a position p_b (m) and a rotation R_b whose third column is
  the shaft direction d_b at the holder.
* L_free is the distance from the base to the surface plane measured along
  the base axis d_b, clamped to [0, L]; L_ins = L - L_free.  The point
  p_b + L_free d_b is the insertion point, l = 0.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.spatial.transform import Rotation

from ..errors import ParameterError

#: Tolerance on RᵀR = I for a base rotation.
ROTATION_TOL = 1e-6

#: The identity (read only: exp_so3 adds to it, never into it).
_I3 = np.eye(3)
_I3.setflags(write=False)


def rot_z(angle_rad: float) -> np.ndarray:
    """Rotation matrix about z by ``angle_rad``."""
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def frame_with_z(axis: np.ndarray) -> np.ndarray:
    """A rotation whose third column is the unit vector ``axis`` (minimal rotation from e_z)."""
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    rot, _ = Rotation.align_vectors([a], [[0.0, 0.0, 1.0]])
    return rot.as_matrix()


def skew(w: np.ndarray) -> np.ndarray:
    """Cross-product matrix [w]×."""
    x, y, z = np.asarray(w, float).tolist()
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def norm3(v: np.ndarray) -> float:
    """‖v‖ of a float vector, as :func:`numpy.linalg.norm` computes it (the square root of v·v), without its
    overhead."""
    return math.sqrt(v.dot(v))


def exp_so3(w: np.ndarray) -> np.ndarray:
    """Rotation exp([w]×) by Rodrigues' formula (w in rad)."""
    w = np.asarray(w, float)
    theta = norm3(w)
    K = skew(w)
    if theta < 1e-9:
        return _I3 + K + 0.5 * K @ K
    return _I3 + math.sin(theta) / theta * K + (1 - math.cos(theta)) / theta ** 2 * K @ K


def screw_poses(position: np.ndarray, rotation: np.ndarray, plan: np.ndarray, dt_s: np.ndarray) -> np.ndarray:
    """Base poses after each step of a plan of screws (v, ω) held for ``dt_s`` (N,) each, world frame.

    Row k is the position (m) and the row-major rotation after step k, shape (N, 12): p + Σ v dt and
    exp([ω dt]×) R step by step (a rotation repeated from the step before is not recomputed).
    """
    u = np.asarray(plan, dtype=float).reshape(-1, 6)
    dt = np.asarray(dt_s, dtype=float)
    poses = np.empty((len(u), 12))
    poses[:, :3] = np.asarray(position, float) + np.cumsum(u[:, :3] * dt[:, None], axis=0)
    R = np.asarray(rotation, float)
    step, last = None, None
    for k in range(len(u)):
        w = u[k, 3:] * dt[k]
        if last is None or not (w == last).all():
            step, last = exp_so3(w), w
        R = step @ R
        poses[k, 3:] = R.reshape(9)
    return poses


def rotate(R: np.ndarray, v: np.ndarray) -> np.ndarray:
    """R v for a 3 × 3 matrix, summed in a fixed order (the compiled kernel's, whatever BLAS numpy uses)."""
    return R[:, 0] * v[0] + R[:, 1] * v[1] + R[:, 2] * v[2]


def dot3(a: np.ndarray, b: np.ndarray) -> float:
    """a · b of two 3-vectors, summed in a fixed order (see :func:`rotate`)."""
    return float(a[0] * b[0] + a[1] * b[1] + a[2] * b[2])


def check_pose(position: np.ndarray, rotation: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Validate a base pose and return it as float arrays."""
    p = np.array(position, dtype=float)
    R = np.array(rotation, dtype=float)
    if p.shape != (3,) or not math.isfinite(p.sum()):
        raise ParameterError("base_position", position, "3 finite numbers (m)")
    if R.shape != (3, 3) or not math.isfinite(R.sum()):
        raise ParameterError("base_rotation", rotation, "a finite 3x3 rotation matrix")
    err = R.T @ R
    err[_DIAG] -= 1.0
    (a, b, c), (d, e, f), (g, h, i) = R.tolist()
    det = a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g)
    if abs(err).max() > ROTATION_TOL or det < 0:
        raise ParameterError("base_rotation", "non-orthonormal matrix", f"RᵀR = I within {ROTATION_TOL}, det R = +1")
    return p, R


_DIAG = (np.arange(3), np.arange(3))


def axis_distance_to_surface(position: np.ndarray, direction: np.ndarray, surface_point: np.ndarray,
                             surface_normal: np.ndarray) -> float:
    """Signed distance (m) from the base to the surface plane along the base axis."""
    cos = dot3(surface_normal, direction)
    if not cos > 1e-3:
        raise ParameterError("base_rotation", f"shaft·normal = {cos:.3g}",
                             "shaft pointing into the tissue (cosine to the surface normal > 1e-3)")
    return dot3(surface_normal, surface_point - position) / cos


def log_so3(R: np.ndarray) -> np.ndarray:
    """Rotation vector w (rad) with exp([w]×) = R, for rotations by less than π."""
    c = max(-1.0, min(1.0, 0.5 * (float(np.trace(R)) - 1.0)))
    theta = math.acos(c)
    v = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if theta < 1e-6:
        return 0.5 * v  # sin θ / θ → 1
    if math.pi - theta < 1e-6:
        raise ParameterError("base_rotation", "a half-turn between two poses", "rotations by less than 180° per update")
    return theta / (2.0 * math.sin(theta)) * v


def interpolate_poses(p0: np.ndarray, R0: np.ndarray, p1: np.ndarray, R1: np.ndarray,
                      count: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """``count`` poses from just after (p0, R0) to (p1, R1): linear position, geodesic (slerp) rotation."""
    fractions = np.arange(1, count + 1) / count
    if np.array_equal(R0, R1):  # pure translation (the common case)
        return [(p0 + f * (p1 - p0), R1) for f in fractions]
    w = log_so3(R1 @ R0.T)
    out = [(p0 + f * (p1 - p0), exp_so3(f * w) @ R0) for f in fractions[:-1]]
    return out + [(p1, R1)]
