"""Stereo calibration files: OpenCV FileStorage YAML, as ``cv2.stereoCalibrate`` users keep them.

Keys (matrices as OpenCV ``!!opencv-matrix`` nodes):

``image_width``, ``image_height``
    Image size, px (both cameras).
``K1``, ``D1``
    Front camera intrinsics (px) and distortion (k1 k2 p1 p2 k3).  ``M1`` is accepted for ``K1``
    (OpenCV's stereo sample writes that name).
``K2``, ``D2``
    The same for the side camera (``M2`` accepted).
``R``, ``T``
    Rotation and translation (m) from front-camera to side-camera coordinates, as ``cv2.stereoCalibrate``
    returns them.
``R_world``, ``T_world``
    Rotation and translation (m) from world to front-camera coordinates: the registration of the rig to the
    world frame (the tissue surface at z = 0, the insertion along +z).
``rms_px`` (optional)
    The calibration's RMS reprojection error, px.

Distortion vectors with 4, 5, 8, 12 or 14 entries load; entries beyond k3 must be zero (the model here has five).
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from ..errors import ParameterError
from .camera import PinholeCamera, StereoRig

__all__ = ["load_rig", "save_rig"]

_REQUIRED = ("image_width", "image_height", "K1", "D1", "K2", "D2", "R", "T", "R_world", "T_world")
_ALIASES = {"K1": ("K1", "M1"), "K2": ("K2", "M2")}


def save_rig(rig: StereoRig, path: str | Path, rms_px: float | None = None) -> Path:
    """Write ``rig`` to ``path`` (FileStorage YAML); returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".part.yml")
    fs = cv2.FileStorage(str(tmp), cv2.FILE_STORAGE_WRITE)
    try:
        fs.write("image_width", int(rig.front.width_px))
        fs.write("image_height", int(rig.front.height_px))
        R, T = rig.relative_pose()
        for name, value in (("K1", rig.front.K), ("D1", rig.front.dist.reshape(1, 5)), ("K2", rig.side.K),
                            ("D2", rig.side.dist.reshape(1, 5)), ("R", R), ("T", T.reshape(3, 1)),
                            ("R_world", rig.front.R), ("T_world", rig.front.t.reshape(3, 1))):
            fs.write(name, np.ascontiguousarray(value, dtype=np.float64))
        if rms_px is not None:
            fs.write("rms_px", float(rms_px))
    finally:
        fs.release()
    tmp.replace(path)
    return path


def _node(fs, path: Path, key: str):
    for name in _ALIASES.get(key, (key,)):
        node = fs.getNode(name)
        if not node.empty():
            return node
    raise ParameterError(key, None, "present (a stereo calibration needs " + ", ".join(_REQUIRED) + ")", str(path))


def _mat(fs, path: Path, key: str, shape: tuple[int, int]) -> np.ndarray:
    node = _node(fs, path, key)
    m = node.mat()
    if m is None:
        raise ParameterError(key, node.type(), "an OpenCV matrix", str(path))
    m = np.asarray(m, float)
    if key in ("D1", "D2"):
        d = m.ravel()
        if d.size not in (4, 5, 8, 12, 14) or np.any(d[5:] != 0):
            raise ParameterError(key, d.tolist(), "4 or 5 coefficients k1 k2 p1 p2 [k3] (higher ones zero)",
                                 str(path))
        return np.r_[d[:5], np.zeros(5 - min(d.size, 5))]
    if m.size != shape[0] * shape[1]:
        raise ParameterError(key, m.shape, f"a {shape[0]}x{shape[1]} matrix", str(path))
    if not np.all(np.isfinite(m)):
        raise ParameterError(key, m.tolist(), "finite values", str(path))
    return m.reshape(shape)


def load_rig(path: str | Path) -> tuple[StereoRig, float | None]:
    """Read a stereo calibration file; returns the rig and its RMS reprojection error (px) if stored.

    Raises
    ------
    ParameterError
        If the file is missing or unreadable, a key is missing, or a value has the wrong shape or is not
        finite; the message names the file and the key.
    """
    path = Path(path)
    if not path.is_file():
        raise ParameterError("calibration", str(path), "an existing OpenCV FileStorage YAML file")
    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except (cv2.error, SystemError) as exc:  # a parse error surfaces as either, depending on the binding
        msg = (getattr(exc, "err", None) or str(exc.__cause__ or exc)).strip()
        raise ParameterError("calibration", str(path), f"a readable OpenCV FileStorage file ({msg})") from None
    if not fs.isOpened():
        raise ParameterError("calibration", str(path), "a readable OpenCV FileStorage file")
    try:
        size = []
        for key in ("image_width", "image_height"):
            value = _node(fs, path, key).real()
            if not (value == int(value) and 16 <= value <= 16384):
                raise ParameterError(key, value, f"integer 16 <= {key} <= 16384 px", str(path))
            size.append(int(value))
        K1, K2 = _mat(fs, path, "K1", (3, 3)), _mat(fs, path, "K2", (3, 3))
        D1, D2 = _mat(fs, path, "D1", (1, 5)), _mat(fs, path, "D2", (1, 5))
        R, T = _mat(fs, path, "R", (3, 3)), _mat(fs, path, "T", (3, 1)).ravel()
        Rw, Tw = _mat(fs, path, "R_world", (3, 3)), _mat(fs, path, "T_world", (3, 1)).ravel()
        rms_node = fs.getNode("rms_px")
        rms = None if rms_node.empty() else float(rms_node.real())
    finally:
        fs.release()
    try:
        front = PinholeCamera(K1, D1, Rw, Tw, *size)
        side = PinholeCamera(K2, D2, R @ Rw, R @ Tw + T, *size)
    except ParameterError as exc:
        raise ParameterError(exc.field, exc.value, exc.allowed, str(path)) from None
    return StereoRig(front, side), rms
