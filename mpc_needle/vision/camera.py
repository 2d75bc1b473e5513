"""Pinhole cameras in OpenCV's model, and the stereo rig of the paper's set-up.

A world point X (m) is seen by a camera at the pixel

    x_c = R X + t,   (x', y') = (x_c / z_c, y_c / z_c),   distorted by k1 k2 p1 p2 k3,   (u, v) = K (x'', y'', 1),

which is what ``cv2.projectPoints`` computes.  R, t map world to camera
coordinates; the camera looks along its +z axis, u grows along its +x axis
and v along its +y axis (image rows downward).

The default rig (:func:`default_rig`) films the needle as in the paper: a
*front* camera looking along world +x (it sees y and z) and a *side* camera
looking along world +y (it sees x and z), each 0.40 m from the insertion
axis with a 1600 px focal length, so that a pixel spans 0.25 mm at the
needle.  Image columns run along the insertion depth z: the 640 columns
cover z from -50 to +110 mm (surface at z = 0), the 480 rows ±60 mm
laterally.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..errors import ParameterError, check_range

__all__ = ["PinholeCamera", "StereoRig", "default_rig", "look_at"]

#: Default image size, px (width, height).
IMAGE_SIZE_PX = (640, 480)
#: Distance of the default cameras from the insertion axis, m.
CAMERA_DISTANCE_M = 0.40
#: Default focal length, px: 0.40 m / 1600 px = 0.25 mm per pixel at the needle.
FOCAL_PX = 1600.0
#: Depth z at the centre of the default views, m (the views cover z from -50 to 110 mm).
VIEW_CENTRE_Z_M = 0.03


def _matrix(name: str, value, shape: tuple[int, ...]) -> np.ndarray:
    a = np.array(value, dtype=float)
    if a.shape != shape:
        raise ParameterError(name, a.shape, f"an array of shape {shape}", "camera")
    if not np.all(np.isfinite(a)):
        raise ParameterError(name, value, "finite values", "camera")
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class PinholeCamera:
    """One calibrated camera (OpenCV's pinhole model with radial-tangential distortion).

    Attributes
    ----------
    K : ndarray, shape (3, 3)
        Intrinsic matrix [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], px.
    dist : ndarray, shape (5,)
        Distortion coefficients (k1, k2, p1, p2, k3), dimensionless.
    R : ndarray, shape (3, 3)
        Rotation from world to camera coordinates.
    t : ndarray, shape (3,)
        Translation from world to camera coordinates, m.
    width_px, height_px : int
        Image size, px.

    Examples
    --------
    A camera 0.5 m in front of the origin, looking along +z, with an 800 px focal length: a point 1 cm to the
    side lands 800 × 0.01 / 0.5 = 16 px from the principal point, and its ray passes through it.

    >>> import numpy as np
    >>> from mpc_needle.vision.camera import PinholeCamera
    >>> cam = PinholeCamera(K=np.array([[800.0, 0.0, 320.0], [0.0, 800.0, 240.0], [0.0, 0.0, 1.0]]),
    ...                     dist=np.zeros(5), R=np.eye(3), t=np.array([0.0, 0.0, 0.5]))
    >>> cam.project([[0.01, 0.0, 0.0]]).round(6)
    array([[336., 240.]])
    >>> origin, direction = cam.rays([[336.0, 240.0]])
    >>> (origin + 0.5 / direction[0, 2] * direction[0]).round(9) + 0.0  # the ray at the point's depth (no -0.)
    array([0.01, 0.  , 0.  ])
    """

    K: np.ndarray
    dist: np.ndarray
    R: np.ndarray
    t: np.ndarray
    width_px: int = IMAGE_SIZE_PX[0]
    height_px: int = IMAGE_SIZE_PX[1]

    def __post_init__(self) -> None:
        K = _matrix("K", self.K, (3, 3))
        if not (K[0, 0] > 0 and K[1, 1] > 0 and K[0, 1] == 0 and np.array_equal(K[2], [0.0, 0.0, 1.0])
                and K[1, 0] == 0):
            raise ParameterError("K", self.K, "[[fx, 0, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0 (px)", "camera")
        R = _matrix("R", self.R, (3, 3))
        if not (np.allclose(R @ R.T, np.eye(3), atol=1e-9) and np.linalg.det(R) > 0):
            raise ParameterError("R", self.R, "a rotation matrix (orthonormal, det +1)", "camera")
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "dist", _matrix("dist", np.ravel(self.dist), (5,)))
        object.__setattr__(self, "R", R)
        object.__setattr__(self, "t", _matrix("t", np.ravel(self.t), (3,)))
        for name in ("width_px", "height_px"):
            check_range(name, getattr(self, name), 16, 16384, "camera", unit="px", integer=True)
        object.__setattr__(self, "_rvec", cv2.Rodrigues(R)[0])

    # ------------------------------------------------------------------ geometry
    @property
    def centre_m(self) -> np.ndarray:
        """Optical centre in world coordinates, m."""
        return -self.R.T @ self.t

    @property
    def size_px(self) -> tuple[int, int]:
        """(width, height), px."""
        return self.width_px, self.height_px

    def to_camera(self, points_m: np.ndarray) -> np.ndarray:
        """World points (n, 3), m, in camera coordinates (n, 3), m."""
        return np.asarray(points_m, float).reshape(-1, 3) @ self.R.T + self.t

    def project(self, points_m: np.ndarray) -> np.ndarray:
        """Pixels (n, 2) of world points (n, 3), m, distortion included (``cv2.projectPoints``).

        Raises
        ------
        ValueError
            If a point is not in front of the camera.
        """
        p = np.ascontiguousarray(np.asarray(points_m, float).reshape(-1, 3))
        if len(p) == 0:
            return np.zeros((0, 2))
        if np.any(self.to_camera(p)[:, 2] <= 0):
            raise ValueError("a point is behind the camera")
        uv, _ = cv2.projectPoints(p, self._rvec, self.t, self.K, self.dist)
        return uv.reshape(-1, 2)

    def project_jacobian(self, points_m: np.ndarray) -> np.ndarray:
        """d(u, v)/dX of :meth:`project` at world points (n, 3): (n, 2, 3), px/m."""
        p = np.ascontiguousarray(np.asarray(points_m, float).reshape(-1, 3))
        _, J = cv2.projectPoints(p, self._rvec, self.t, self.K, self.dist)
        # columns 3:6 are d(uv)/dt; a world displacement dX moves the camera point by R dX
        return J[:, 3:6].reshape(-1, 2, 3) @ self.R

    def normalised(self, pixels: np.ndarray) -> np.ndarray:
        """Undistorted normalised image coordinates (x', y') of pixels (n, 2) (``cv2.undistortPoints``)."""
        px = np.ascontiguousarray(np.asarray(pixels, float).reshape(-1, 1, 2))
        if len(px) == 0:
            return np.zeros((0, 2))
        return cv2.undistortPoints(px, self.K, self.dist).reshape(-1, 2)

    def rays(self, pixels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World rays through pixels (n, 2): (origin (3,), unit directions (n, 3))."""
        xy = self.normalised(pixels)
        d = np.column_stack([xy, np.ones(len(xy))]) @ self.R  # camera direction to world: Rᵀ d
        return self.centre_m, d / np.linalg.norm(d, axis=1, keepdims=True)

    def pixel_size_m(self, point_m: np.ndarray) -> float:
        """Size of one pixel at a world point, m (its depth over the mean focal length)."""
        z = float(self.to_camera(point_m)[0, 2])
        return z / float(0.5 * (self.K[0, 0] + self.K[1, 1]))

    def contains(self, pixels: np.ndarray, margin_px: float = 0.0) -> np.ndarray:
        """Whether pixels (n, 2) lie in the image, at least ``margin_px`` from its border."""
        uv = np.asarray(pixels, float).reshape(-1, 2)
        return ((uv[:, 0] >= margin_px) & (uv[:, 0] <= self.width_px - 1 - margin_px)
                & (uv[:, 1] >= margin_px) & (uv[:, 1] <= self.height_px - 1 - margin_px))


@dataclass(frozen=True, eq=False)
class StereoRig:
    """The two cameras filming the needle: ``front`` (looking along world +x) and ``side`` (along +y)."""

    front: PinholeCamera
    side: PinholeCamera

    def __post_init__(self) -> None:
        for name in ("front", "side"):
            if not isinstance(getattr(self, name), PinholeCamera):
                raise ParameterError(name, getattr(self, name), "a PinholeCamera", "stereo rig")

    @property
    def cameras(self) -> tuple[PinholeCamera, PinholeCamera]:
        return self.front, self.side

    def relative_pose(self) -> tuple[np.ndarray, np.ndarray]:
        """(R, T) from front-camera to side-camera coordinates (``cv2.stereoCalibrate``'s convention), m."""
        R = self.side.R @ self.front.R.T
        return R, self.side.t - R @ self.front.t


def look_at(centre_m: np.ndarray, forward: np.ndarray, right: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(R, t) of a camera at ``centre_m`` (m) looking along ``forward`` with image columns along ``right``."""
    z = np.asarray(forward, float)
    z = z / np.linalg.norm(z)
    x = np.asarray(right, float) - (np.asarray(right, float) @ z) * z
    x = x / np.linalg.norm(x)
    R = np.vstack([x, np.cross(z, x), z])
    return R, -R @ np.asarray(centre_m, float)


def default_rig() -> StereoRig:
    """The true cameras of the simulated set-up (see the module notes).

    The two cameras differ slightly, as real ones do: focal lengths 1598-1606 px, principal points up to 4 px
    off the image centre, barrel distortion k1 = -0.10 and -0.12, tangential terms below 1e-3.
    """
    w, h = IMAGE_SIZE_PX
    centre = np.array([0.0, 0.0, VIEW_CENTRE_Z_M])
    depth = np.array([0.0, 0.0, 1.0])
    front_R, front_t = look_at(centre - [CAMERA_DISTANCE_M, 0.0, 0.0], [1.0, 0.0, 0.0], depth)
    side_R, side_t = look_at(centre - [0.0, CAMERA_DISTANCE_M, 0.0], [0.0, 1.0, 0.0], depth)
    front = PinholeCamera(np.array([[FOCAL_PX + 2.0, 0.0, w / 2 + 3.5], [0.0, FOCAL_PX - 2.0, h / 2 - 2.8],
                                    [0.0, 0.0, 1.0]]),
                          np.array([-0.12, 0.09, 4e-4, -3e-4, 0.0]), front_R, front_t, w, h)
    side = PinholeCamera(np.array([[FOCAL_PX - 1.0, 0.0, w / 2 - 1.9], [0.0, FOCAL_PX + 6.0, h / 2 + 2.6],
                                   [0.0, 0.0, 1.0]]),
                         np.array([-0.10, 0.07, -2e-4, 5e-4, 0.0]), side_R, side_t, w, h)
    return StereoRig(front, side)
