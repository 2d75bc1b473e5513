"""Stereo calibration from chessboard images, as in a lab (OpenCV's calibration functions).

1. Each camera alone: the corners of every view it sees (``cv2.findChessboardCorners``, refined by
   ``cv2.cornerSubPix``), then ``cv2.calibrateCamera`` for K and (k1, k2, p1, p2); k3 is held at zero,
   as usual for a field of view this narrow.
2. The pair: views both cameras see, ``cv2.stereoCalibrate`` with the intrinsics fixed, for (R, T).
3. The world: one view of a board at a known world pose (the registration target on the phantom); its
   corners triangulated by the pair and fitted rigidly to their known positions place the rig in the world
   frame, and with it the tissue surface.

The functions take images and board geometry only: a user's own chessboard images calibrate the same way.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from ..errors import ParameterError, check_range
from .camera import PinholeCamera, StereoRig
from .triangulation import triangulate

__all__ = ["Chessboard", "StereoCalibration", "calibrate_stereo", "find_corners"]

_SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 60, 1e-4)


@dataclass(frozen=True)
class Chessboard:
    """A calibration chessboard.

    Attributes
    ----------
    inner_corners : tuple of int
        Inner corners per row and per column (OpenCV's ``patternSize``); one odd and one even, so that the
        corner order is unambiguous.
    square_m : float
        Side of a square, m.
    """

    inner_corners: tuple[int, int] = (9, 6)
    square_m: float = 0.008

    def __post_init__(self) -> None:
        a, b = self.inner_corners
        for name, n in (("inner_corners[0]", a), ("inner_corners[1]", b)):
            check_range(name, n, 3, 40, "chessboard", integer=True)
        if (a + b) % 2 == 0:
            raise ParameterError("inner_corners", self.inner_corners, "one odd and one even count", "chessboard")
        check_range("square_m", self.square_m, 1e-3, 0.1, "chessboard", unit="m")

    def object_points(self) -> np.ndarray:
        """Corner positions in the board frame (n, 3), m, in OpenCV's detection order (rows of the first count)."""
        a, b = self.inner_corners
        jj, ii = np.mgrid[0:b, 0:a]
        return np.column_stack([ii.ravel(), jj.ravel(), np.zeros(a * b)]) * self.square_m


def find_corners(image: np.ndarray, board: Chessboard) -> np.ndarray | None:
    """Sub-pixel inner corners (n, 2), px, of ``board`` in an 8-bit grey image, or None if not found."""
    img = np.asarray(image)
    if img.ndim != 2 or img.dtype != np.uint8:
        raise ParameterError("image", f"{img.dtype} {img.shape}", "an 8-bit grey image (h, w)", "calibration")
    ok, corners = cv2.findChessboardCorners(img, board.inner_corners,
                                            flags=cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE)
    if not ok:
        return None
    corners = cv2.cornerSubPix(img, corners, (5, 5), (-1, -1), _SUBPIX_CRITERIA)
    return corners.reshape(-1, 2).astype(float)


@dataclass(frozen=True, eq=False)
class StereoCalibration:
    """The result of :func:`calibrate_stereo`.

    Attributes
    ----------
    rig : StereoRig
        The calibrated cameras, registered to the world frame.
    rms_px : float
        RMS reprojection error of the stereo calibration, px.
    camera_rms_px : tuple of float
        RMS reprojection error of each camera's own calibration (front, side), px.
    views_used : tuple of int
        Views whose corners were found (front, side, both).
    file : Path or None
        The calibration file ``rig`` was read from, if it was saved.
    """

    rig: StereoRig
    rms_px: float
    camera_rms_px: tuple[float, float]
    views_used: tuple[int, int, int]
    file: Path | None = None


def _calibrate_one(obj: np.ndarray, corners: list[np.ndarray], size: tuple[int, int], name: str):
    if len(corners) < 4:
        raise ParameterError(f"{name} views", len(corners), "at least 4 views with the board found", "calibration")
    flags = cv2.CALIB_FIX_K3
    rms, K, D, _, _ = cv2.calibrateCamera([obj.astype(np.float32)] * len(corners),
                                          [c.astype(np.float32).reshape(-1, 1, 2) for c in corners], size, None, None,
                                          flags=flags)
    return float(rms), K, D.ravel()


def calibrate_stereo(board: Chessboard, front_views: list[np.ndarray], side_views: list[np.ndarray],
                     pair_views: list[tuple[np.ndarray, np.ndarray]],
                     registration: tuple[np.ndarray, np.ndarray, np.ndarray]) -> StereoCalibration:
    """Calibrate the rig from chessboard images.

    Parameters
    ----------
    board : Chessboard
    front_views, side_views : list of ndarray
        Images of the board seen by one camera (the intrinsics), 8-bit grey.
    pair_views : list of (ndarray, ndarray)
        (front, side) images of the board seen by both at once (the relative pose).
    registration : (ndarray, ndarray, ndarray, ndarray)
        (front image, side image, R_world_board (3, 3), t_world_board (3,) m): the board at a known world
        pose, seen by both cameras.

    Returns
    -------
    StereoCalibration

    Raises
    ------
    ParameterError
        If too few views show the board, or the registration board is not found.
    """
    obj = board.object_points()
    h, w = np.asarray(front_views[0] if front_views else pair_views[0][0]).shape
    size = (w, h)
    fronts = [c for c in (find_corners(v, board) for v in front_views) if c is not None]
    sides = [c for c in (find_corners(v, board) for v in side_views) if c is not None]
    pairs = []
    for f, s in pair_views:
        cf, cs = find_corners(f, board), find_corners(s, board)
        if cf is not None and cs is not None:
            pairs.append((cf, cs))
    # the pair views also calibrate each camera's intrinsics
    rms1, K1, D1 = _calibrate_one(obj, fronts + [p[0] for p in pairs], size, "front")
    rms2, K2, D2 = _calibrate_one(obj, sides + [p[1] for p in pairs], size, "side")
    if len(pairs) < 3:
        raise ParameterError("pair views", len(pairs), "at least 3 views with the board found by both cameras",
                             "calibration")
    o32 = [obj.astype(np.float32)] * len(pairs)
    rms, K1, D1, K2, D2, R, T, _, _ = cv2.stereoCalibrate(
        o32, [p[0].astype(np.float32).reshape(-1, 1, 2) for p in pairs],
        [p[1].astype(np.float32).reshape(-1, 1, 2) for p in pairs], K1, D1, K2, D2, size,
        flags=cv2.CALIB_FIX_INTRINSIC)
    front_img, side_img, R_wb, t_wb = registration
    corners = find_corners(front_img, board), find_corners(side_img, board)
    if corners[0] is None or corners[1] is None:
        raise ParameterError("registration", "board not found", "the registration board visible to both cameras",
                             "calibration")
    # the registration board's corners triangulated in front-camera coordinates, then the rigid motion that
    # takes their known world positions there (least squares over all corners, both views)
    T = T.ravel()
    local = StereoRig(PinholeCamera(K1, D1.ravel(), np.eye(3), np.zeros(3), w, h),
                      PinholeCamera(K2, D2.ravel(), R, T, w, h))
    seen = triangulate(local, corners[0], corners[1])
    world = obj @ np.asarray(R_wb, float).T + np.asarray(t_wb, float).ravel()
    rot, _ = Rotation.align_vectors(seen - seen.mean(axis=0), world - world.mean(axis=0))
    R_front = rot.as_matrix()
    t_front = seen.mean(axis=0) - R_front @ world.mean(axis=0)
    front = PinholeCamera(K1, D1.ravel(), R_front, t_front, w, h)
    side = PinholeCamera(K2, D2.ravel(), R @ R_front, R @ t_front + T, w, h)
    return StereoCalibration(StereoRig(front, side), float(rms), (rms1, rms2),
                             (len(fronts), len(sides), len(pairs)))
