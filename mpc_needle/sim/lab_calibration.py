"""A simulated lab calibration: chessboard views rendered with the true cameras, calibrated with OpenCV.

The tracker then works with the *calibrated* rig, the renderer with the true one, so the calibration's own
errors reach the measurements as they do in a lab.  The poses of the board are drawn per seed: views facing
each camera (tilted up to 30°), views both cameras see (the board turned toward both, 45° from each), and one
registration view at a known world pose (the board on a mount at the insertion point, as a lab would place
it with the robot).  The result is cached per seed and rig in the user cache
(``$MPC_NEEDLE_CACHE/calibration``), as an OpenCV FileStorage YAML file.
"""

from __future__ import annotations

import hashlib
import json
import sys
import tempfile
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from ..errors import check_range
from ..model.codegen.build import cache_dir
from ..vision import calibration as calibration_module
from ..vision import camera as camera_module
from ..vision.calibration import Chessboard, StereoCalibration, calibrate_stereo
from ..vision.camera import PinholeCamera, StereoRig
from ..vision.rig_file import load_rig, save_rig
from .random_streams import stream

__all__ = ["LabCalibrationSettings", "lab_calibration", "render_board"]

#: Version of the simulated calibration procedure (part of the cache key, with the procedure's source).
PROCEDURE_VERSION = 2


@dataclass(frozen=True)
class LabCalibrationSettings:
    """How many chessboard views the simulated lab takes, and what they look like.

    Attributes
    ----------
    board : Chessboard
    views_per_camera : int
        Views facing each camera alone.
    pair_views : int
        Views both cameras see.
    noise_grey : float
        Sensor noise of the board images, grey levels.
    blur_px : float
        Optical blur, px.
    """

    board: Chessboard = Chessboard()
    views_per_camera: int = 12
    pair_views: int = 10
    noise_grey: float = 2.0
    blur_px: float = 0.7

    def __post_init__(self) -> None:
        check_range("views_per_camera", self.views_per_camera, 0, 100, "lab calibration", integer=True)
        check_range("pair_views", self.pair_views, 3, 100, "lab calibration", integer=True)
        check_range("noise_grey", self.noise_grey, 0.0, 30.0, "lab calibration")
        check_range("blur_px", self.blur_px, 0.3, 3.0, "lab calibration", unit="px")


def render_board(cam: PinholeCamera, R_wb: np.ndarray, t_wb: np.ndarray, board: Chessboard,
                 rng: np.random.Generator, noise_grey: float = 2.0, blur_px: float = 0.7) -> np.ndarray:
    """An 8-bit image of ``board`` at world pose (R_wb, t_wb) (board to world; m) through ``cam``.

    Rendered by casting rays through 2 x 2 sub-pixels (distortion included), so the squares' edges are
    anti-aliased; a one-square white margin surrounds the pattern, on a grey background.
    """
    w, h = cam.width_px, cam.height_px
    sub = (np.arange(2 * w) + 0.5) / 2 - 0.5, (np.arange(2 * h) + 0.5) / 2 - 0.5
    uu, vv = np.meshgrid(*sub)
    o, d = cam.rays(np.column_stack([uu.ravel(), vv.ravel()]))
    n = R_wb[:, 2]
    denom = d @ n
    with np.errstate(divide="ignore", invalid="ignore"):
        lam = ((t_wb - o) @ n) / denom
    hit = o + lam[:, None] * d
    local = (hit - t_wb) @ R_wb  # board coordinates, m
    a, b = board.inner_corners
    sq = board.square_m
    i, j = np.floor(local[:, 0] / sq), np.floor(local[:, 1] / sq)
    inside = (lam > 0) & (i >= -1) & (i <= a - 1) & (j >= -1) & (j <= b - 1)
    margin = (lam > 0) & (i >= -2) & (i <= a) & (j >= -2) & (j <= b)
    black = ((i + j) % 2 == 0) & inside
    img = np.full(len(lam), 110.0)
    img[margin] = 225.0
    img[black] = 30.0
    img = img.reshape(2 * h, 2 * w)
    img = cv2.resize(img.astype(np.float32), (w, h), interpolation=cv2.INTER_AREA)
    img = cv2.GaussianBlur(img, (0, 0), blur_px)
    img += rng.normal(0.0, noise_grey, img.shape).astype(np.float32)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


def _board_facing(normal: np.ndarray, angles_rad: np.ndarray, board: Chessboard,
                  centre: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A board pose (R_wb, t_wb) with its face toward ``normal`` (unit, world), turned by the rotation vector
    ``angles_rad`` (two tilts and a spin, in the board frame), its centre at ``centre`` (m)."""
    z = -np.asarray(normal, float)  # the board's +z points away from the camera(s)
    x = np.cross([0.0, 0.0, 1.0], z)
    if np.linalg.norm(x) < 1e-9:
        x = np.array([1.0, 0.0, 0.0])
    x /= np.linalg.norm(x)
    R0 = np.column_stack([x, np.cross(z, x), z])
    R = R0 @ Rotation.from_rotvec(angles_rad).as_matrix()
    a, b = board.inner_corners
    mid = R @ (np.array([a - 1, b - 1, 0.0]) * board.square_m / 2)
    return R, centre - mid


def _angles(rng: np.random.Generator, tilt_deg: float) -> np.ndarray:
    """Two tilts within ±``tilt_deg`` and a spin within ±20°, rad."""
    return np.radians(np.r_[rng.uniform(-1, 1, 2) * tilt_deg, rng.uniform(-1, 1) * 20.0])


def _rig_key(rig: StereoRig, seed: int, settings: LabCalibrationSettings) -> str:
    sources = [Path(m.__file__).read_bytes() for m in (calibration_module, camera_module, sys.modules[__name__])]
    data = {"version": PROCEDURE_VERSION, "source": hashlib.sha256(b"".join(sources)).hexdigest(),
            "seed": int(seed), "settings": asdict(settings),
            "cameras": [[c.K.tolist(), c.dist.tolist(), c.R.tolist(), c.t.tolist(), c.width_px, c.height_px]
                        for c in rig.cameras], "opencv": cv2.__version__}
    return hashlib.sha256(json.dumps(data, sort_keys=True).encode()).hexdigest()[:20]


def lab_calibration(rig: StereoRig, seed: int, settings: LabCalibrationSettings | None = None, *,
                    use_cache: bool = True) -> StereoCalibration:
    """Calibrate ``rig`` (the true cameras) as a lab would, from rendered chessboard views; cached per seed.

    Returns
    -------
    StereoCalibration
        The calibrated rig, what the tracker uses; ``views_used`` is (0, 0, 0) when read from the cache.
    """
    s = settings or LabCalibrationSettings()
    path = Path(cache_dir()) / "calibration" / f"{_rig_key(rig, seed, s)}.yml"
    if use_cache and path.is_file():
        cached, rms = load_rig(path)
        return StereoCalibration(cached, float(rms), (float("nan"), float("nan")), (0, 0, 0), path)
    result = _calibrate(rig, seed, s)
    # the rig as read back from its file, so that a recording made with it (which copies the file) replays with
    # the very same numbers
    if use_cache:
        try:
            save_rig(result.rig, path, result.rms_px)
        except OSError:  # a read-only cache: calibrate again next time, keep this one in a private folder
            path = Path(tempfile.mkdtemp(prefix="mpc-needle-calibration-")) / "calibration.yml"
            save_rig(result.rig, path, result.rms_px)
    else:
        path = Path(tempfile.mkdtemp(prefix="mpc-needle-calibration-")) / "calibration.yml"
        save_rig(result.rig, path, result.rms_px)
    loaded, _ = load_rig(path)
    return StereoCalibration(loaded, result.rms_px, result.camera_rms_px, result.views_used, path)


def _calibrate(rig: StereoRig, seed: int, s: LabCalibrationSettings) -> StereoCalibration:
    """Render the views of seed ``seed`` and calibrate from them."""
    rng = stream("calibration", seed)
    board = s.board
    centre = np.array([0.0, 0.0, 0.03])
    front_views, side_views, pairs = [], [], []
    for cam, views in ((rig.front, front_views), (rig.side, side_views)):
        for _ in range(s.views_per_camera):
            c = centre + rng.uniform(-1, 1, 3) * [0.02, 0.02, 0.04]
            R, t = _board_facing(-cam.R[2], _angles(rng, 30.0), board, c)
            views.append(render_board(cam, R, t, board, rng, s.noise_grey, s.blur_px))
    both = -(rig.front.R[2] + rig.side.R[2])
    both /= np.linalg.norm(both)
    for _ in range(s.pair_views):
        c = centre + rng.uniform(-1, 1, 3) * [0.01, 0.01, 0.03]
        R, t = _board_facing(both, _angles(rng, 12.0), board, c)
        pairs.append(tuple(render_board(cam, R, t, board, rng, s.noise_grey, s.blur_px) for cam in rig.cameras))
    # the registration mount: the board turned toward both cameras, its centre on the axis 3 cm deep
    R_reg, t_reg = _board_facing(both, np.zeros(3), board, centre)
    reg = [render_board(cam, R_reg, t_reg, board, rng, s.noise_grey, s.blur_px) for cam in rig.cameras]
    return calibrate_stereo(board, front_views, side_views, pairs, (reg[0], reg[1], R_reg, t_reg))
