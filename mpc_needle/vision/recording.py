"""Recordings of a stereo set-up: what a lab saves of an insertion, and what the tracker can replay.

A recording is a folder:

``calibration.yml``
    The stereo calibration (:mod:`mpc_needle.vision.rig_file`).
``frames.csv``
    ``capture_s,left,right``: capture time (s, strictly increasing) and the two image files (front and side
    camera), relative to the folder.
``poses.csv``
    ``t_s,x_m,y_m,z_m,qx,qy,qz,qw``: the needle base pose from the robot's odometry, position (m) and rotation
    as a unit quaternion (scalar last, as ``scipy.spatial.transform.Rotation``), one row per frame, at the
    frames' capture times.
``recording.toml``
    ``needle`` and ``tissue`` (names of shipped parameter files or paths), ``frame_rate_hz``, optionally
    ``notes``, ``surface_point_m`` and ``surface_normal`` (the tissue surface in the calibrated world frame;
    default the plane z = 0, normal +z).
the PNG images
    8-bit grey, all of the calibration's image size.

:func:`load_recording` checks all of it and reports the first fault as one :class:`ParameterError` naming the
file and the row.  :class:`RecordingWriter` writes into a temporary folder renamed into place when closed, so
an interrupted write leaves nothing half-written behind.
"""

from __future__ import annotations

import csv
import math
import shutil
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from ..errors import ParameterError
from ..io.schema import Field, Table, load_toml
from ..model.params import load_needle
from .camera import StereoRig
from .rig_file import load_rig

__all__ = ["ImageRecording", "PointRecording", "RecordingWriter", "load_points", "load_recording",
           "read_poses", "read_recording_meta", "RECORDING_SCHEMA"]

FRAMES_HEADER = ["capture_s", "left", "right"]
POSES_HEADER = ["t_s", "x_m", "y_m", "z_m", "qx", "qy", "qz", "qw"]

#: The keys of ``recording.toml``.
RECORDING_SCHEMA = Table("", (
    Field("needle", "str", required=True, doc="needle parameter file (shipped name or .toml path)"),
    Field("tissue", "str", required=True, doc="tissue parameter file (shipped name or .toml path)"),
    Field("frame_rate_hz", "float", required=True, minimum=1.0, maximum=1000.0, unit="Hz", doc="camera frame rate"),
    Field("notes", "str", doc="free text"),
    Field("surface_point_m", "array", item="float", length=3, unit="m", doc="a point of the tissue surface"),
    Field("surface_normal", "array", item="float", length=3, doc="the surface normal, into the tissue"),
))


@dataclass(frozen=True, eq=False)
class ImageRecording:
    """A loaded recording (see the module notes).

    Attributes
    ----------
    root : Path
    rig : StereoRig
        The calibrated cameras.
    calibration_rms_px : float or None
    times_s : ndarray, shape (n,)
        Capture times, s.
    left, right : tuple of Path
        The image files of each frame (front, side).
    positions_m : ndarray, shape (n, 3)
    rotations : ndarray, shape (n, 3, 3)
        Base poses at the capture times.
    needle, tissue : str
    frame_rate_hz : float
    notes : str
    surface_point_m, surface_normal : ndarray, shape (3,)
    """

    root: Path
    rig: StereoRig
    calibration_rms_px: float | None
    times_s: np.ndarray
    left: tuple[Path, ...]
    right: tuple[Path, ...]
    positions_m: np.ndarray
    rotations: np.ndarray
    needle: str
    tissue: str
    frame_rate_hz: float
    notes: str
    surface_point_m: np.ndarray
    surface_normal: np.ndarray

    def __len__(self) -> int:
        return len(self.times_s)

    def images(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """The (front, side) images of frame ``k``, checked (8-bit grey, the calibration's size)."""
        return tuple(_read_image(p, self.rig, "frames.csv", k + 2) for p in (self.left[k], self.right[k]))


def _read_image(path: Path, rig: StereoRig, table: str, row: int) -> np.ndarray:
    if not path.is_file():
        raise ParameterError("image", str(path), "an existing image file", f"{table} row {row}")
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None or img.dtype != np.uint8 or img.ndim != 2:
        raise ParameterError("image", str(path), "an 8-bit grey PNG", f"{table} row {row}")
    w, h = rig.front.size_px
    if img.shape != (h, w):
        raise ParameterError("image", f"{img.shape[1]}x{img.shape[0]} px ({path.name})",
                             f"the calibration's image size {w}x{h} px", f"{table} row {row}")
    return img


_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _check_png(path: Path, rig: StereoRig, where: str) -> None:
    """The image's header: an 8-bit grey PNG of the calibration's size (read without decoding the image)."""
    with path.open("rb") as fh:
        head = fh.read(26)
    if len(head) < 26 or head[:8] != _PNG_SIGNATURE or head[12:16] != b"IHDR":
        raise ParameterError("image", str(path), "a PNG file", where)
    w, h = int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")
    depth, colour = head[24], head[25]
    if depth != 8 or colour != 0:
        raise ParameterError("image", f"{path.name}: bit depth {depth}, colour type {colour}",
                             "an 8-bit grey PNG (bit depth 8, colour type 0)", where)
    cw, ch = rig.front.size_px
    if (w, h) != (cw, ch):
        raise ParameterError("image", f"{w}x{h} px ({path.name})", f"the calibration's image size {cw}x{ch} px",
                             where)


def _rows(path: Path, header: list[str]) -> list[list[str]]:
    if not path.is_file():
        raise ParameterError("file", str(path), "an existing file of the recording", str(path.parent))
    with path.open(newline="") as fh:
        rows = list(csv.reader(fh))
    if not rows or [c.strip() for c in rows[0]] != header:
        raise ParameterError("header", rows[0] if rows else [], ",".join(header), f"{path} row 1")
    body = [r for r in rows[1:] if r]
    for i, r in enumerate(body):
        if len(r) != len(header):
            raise ParameterError("columns", len(r), f"{len(header)} columns", f"{path} row {i + 2}")
    return body


def _number(text: str, field: str, where: str) -> float:
    try:
        x = float(text)
    except ValueError:
        raise ParameterError(field, text, "a number", where) from None
    if not math.isfinite(x):
        raise ParameterError(field, text, "a finite number", where)
    return x


def _times(values: list[float], path: Path) -> np.ndarray:
    t = np.asarray(values, float)
    for i in range(1, len(t)):
        if not t[i] > t[i - 1]:
            raise ParameterError("time", float(t[i]), f"later than the row before ({t[i - 1]:g} s): times strictly "
                                 "increasing, none repeated", f"{path} row {i + 2}")
    return t


def read_poses(root: Path, times: np.ndarray | None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A recording's ``poses.csv``: (times, positions, rotation matrices), checked against the frames' ``times``
    if given."""
    ppath = root / "poses.csv"
    poses = _rows(ppath, POSES_HEADER)
    if not poses:
        raise ParameterError("poses", 0, "at least one pose", str(ppath))
    if times is not None and len(poses) != len(times):
        raise ParameterError("rows", len(poses), f"one pose per frame ({len(times)})", str(ppath))
    vals = np.array([[_number(x, POSES_HEADER[j], f"{ppath} row {i + 2}") for j, x in enumerate(r)]
                     for i, r in enumerate(poses)])
    pt = _times(list(vals[:, 0]), ppath)
    if times is not None:
        bad = np.flatnonzero(np.abs(pt - times) > 1e-9)
        if len(bad):
            raise ParameterError("t_s", float(pt[bad[0]]), f"the frame's capture time {times[bad[0]]:g} s",
                                 f"{ppath} row {bad[0] + 2}")
    q = vals[:, 4:8]
    norms = np.linalg.norm(q, axis=1)
    bad = np.flatnonzero(np.abs(norms - 1.0) > 1e-6)
    if len(bad):
        raise ParameterError("quaternion", q[bad[0]].tolist(), "a unit quaternion (qx, qy, qz, qw)",
                             f"{ppath} row {bad[0] + 2}")
    return pt, vals[:, 1:4], Rotation.from_quat(q / norms[:, None]).as_matrix()


def read_recording_meta(root: Path) -> tuple[dict, np.ndarray, np.ndarray]:
    """A recording's ``recording.toml``: (its keys, the surface point, the unit surface normal)."""
    meta = load_toml(root / "recording.toml", RECORDING_SCHEMA)
    point = np.asarray(meta.get("surface_point_m", [0.0, 0.0, 0.0]), float)
    normal = np.asarray(meta.get("surface_normal", [0.0, 0.0, 1.0]), float)
    if not np.linalg.norm(normal) > 0:
        raise ParameterError("surface_normal", normal.tolist(), "a non-zero vector", str(root / "recording.toml"))
    return meta, point, normal / np.linalg.norm(normal)


def load_recording(root: str | Path) -> ImageRecording:
    """Read and check a recording folder: the tables, the calibration, and every image's header (PNG, 8-bit grey,
    the calibration's size); :meth:`~ImageRecording.images` checks the decoded images again.

    Raises
    ------
    ParameterError
        The first fault found, naming the file and the row.
    """
    root = Path(root)
    if not root.is_dir():
        raise ParameterError("recording", str(root), "an existing recording folder")
    meta, point, normal = read_recording_meta(root)
    rig, rms = load_rig(root / "calibration.yml")
    fpath = root / "frames.csv"
    frames = _rows(fpath, FRAMES_HEADER)
    if not frames:
        raise ParameterError("frames", 0, "at least one frame", str(fpath))
    times = _times([_number(r[0], "capture_s", f"{fpath} row {i + 2}") for i, r in enumerate(frames)], fpath)
    left, right = [], []
    for i, r in enumerate(frames):
        for name, col in ((r[1], left), (r[2], right)):
            p = (root / name.strip()).resolve()
            if not p.is_file():
                raise ParameterError("image", name, "an existing image file", f"{fpath} row {i + 2}")
            _check_png(p, rig, f"{fpath} row {i + 2}")
            col.append(p)
    _, positions, rotations = read_poses(root, times)
    return ImageRecording(root, rig, rms, times, tuple(left), tuple(right), positions, rotations,
                          meta["needle"], meta["tissue"], float(meta["frame_rate_hz"]), meta.get("notes", ""),
                          point, normal)


POINTS_HEADER = ["t_s", "arc_length_m", "x_m", "y_m", "z_m"]


@dataclass(frozen=True, eq=False)
class PointRecording:
    """Needle points tracked by another system, with the odometry of their frames.

    ``FILE.csv`` has the columns ``t_s,arc_length_m,x_m,y_m,z_m``: each row one point (world, m) at a frame's
    time, its arc length from the base (m) or ``tip``.  The frames are the rows of ``poses.csv`` beside it, and
    ``recording.toml`` beside it names the needle and the tissue; a frame with no row has no points.

    Attributes
    ----------
    times_s : ndarray, shape (n,)
    positions_m, rotations : ndarray
        The base poses of the frames.
    points_m, arc_lengths_m : tuple of ndarray
        Each frame's points (k, 3) and their arc lengths (k,), tip first.
    needle, tissue : str
    frame_rate_hz : float
    """

    times_s: np.ndarray
    positions_m: np.ndarray
    rotations: np.ndarray
    points_m: tuple
    arc_lengths_m: tuple
    needle: str
    tissue: str
    frame_rate_hz: float


def load_points(path: str | Path, needle_length_m: float | None = None) -> PointRecording:
    """Read a points file (see :class:`PointRecording`) and the poses and keys beside it.

    ``needle_length_m``: the arc length a ``tip`` row stands for (default: the named needle's length).
    """
    path = Path(path)
    root = path.parent
    meta, _, _ = read_recording_meta(root)
    times, positions, rotations = read_poses(root, None)
    length = needle_length_m if needle_length_m is not None else load_needle(meta["needle"]).length_m
    rows = _rows(path, POINTS_HEADER)
    per_frame: list[list] = [[] for _ in times]
    last_t = -math.inf
    for i, r in enumerate(rows):
        where = f"{path} row {i + 2}"
        t = _number(r[0], "t_s", where)
        if t < last_t:
            raise ParameterError("t_s", t, f"not earlier than the row before ({last_t:g} s): rows in time order",
                                 where)
        last_t = t
        k = int(np.argmin(np.abs(times - t)))
        if abs(times[k] - t) > 1e-9:
            raise ParameterError("t_s", t, "the time of a frame of poses.csv", where)
        arc = length if r[1].strip() == "tip" else _number(r[1], "arc_length_m", where)
        if not 0.0 <= arc <= length + 1e-9:
            raise ParameterError("arc_length_m", arc, f"0 <= arc_length_m <= {length:g} m (the needle) or tip",
                                 where)
        per_frame[k].append([arc, *(_number(x, POINTS_HEADER[j + 2], where) for j, x in enumerate(r[2:]))])
    pts, arcs = [], []
    for f in per_frame:
        a = np.array(sorted(f, key=lambda row: -row[0])).reshape(-1, 4)  # tip first
        pts.append(a[:, 1:])
        arcs.append(a[:, 0])
    return PointRecording(times, positions, rotations, tuple(pts), tuple(arcs), meta["needle"], meta["tissue"],
                          float(meta["frame_rate_hz"]))


class RecordingWriter:
    """Writes a recording frame by frame; :meth:`close` puts it in place, :meth:`abort` leaves nothing.

    Parameters
    ----------
    root : path
        The folder to create (it must not exist).
    calibration_file : path or None
        The calibration to copy (a FileStorage YAML file, copied byte for byte); None for a recording without
        camera images (poses added by :meth:`add_pose`, other files written at :meth:`path`: ultrasound volumes).
    needle, tissue : str
    frame_rate_hz : float
    notes : str
    """

    def __init__(self, root: str | Path, calibration_file: str | Path | None, *, needle: str, tissue: str,
                 frame_rate_hz: float, notes: str = "") -> None:
        self.root = Path(root)
        if self.root.exists():
            raise ParameterError("save_recording", str(self.root), "a folder that does not exist yet")
        self._tmp = self.root.with_name(self.root.name + ".partial")
        if self._tmp.exists():
            shutil.rmtree(self._tmp)
        self._tmp.mkdir(parents=True)
        self._images = calibration_file is not None
        if self._images:
            (self._tmp / "images").mkdir()
            shutil.copyfile(calibration_file, self._tmp / "calibration.yml")
        text = (f'needle = "{needle}"\ntissue = "{tissue}"\nframe_rate_hz = {float(frame_rate_hz)!r}\n'
                f'notes = "{notes}"\n')
        (self._tmp / "recording.toml").write_text(text)
        self._frames, self._poses = [FRAMES_HEADER], [POSES_HEADER]

    def add(self, t_s: float, front: np.ndarray, side: np.ndarray, position_m: np.ndarray,
            rotation: np.ndarray) -> None:
        """One frame: its capture time (s), the two images, the base pose at that time."""
        k = len(self._frames) - 1
        names = [f"images/{k:06d}_front.png", f"images/{k:06d}_side.png"]
        for name, img in zip(names, (front, side)):
            if not cv2.imwrite(str(self._tmp / name), img):
                raise OSError(f"could not write {self._tmp / name}")
        q = Rotation.from_matrix(rotation).as_quat()
        self._frames.append([repr(float(t_s)), *names])
        self._poses.append([repr(float(t_s)), *(repr(float(x)) for x in position_m), *(repr(float(x)) for x in q)])

    def add_pose(self, t_s: float, position_m: np.ndarray, rotation: np.ndarray) -> None:
        """A base pose at time ``t_s`` (s) without images (a recording without cameras)."""
        q = Rotation.from_matrix(rotation).as_quat()
        self._poses.append([repr(float(t_s)), *(repr(float(x)) for x in position_m), *(repr(float(x)) for x in q)])

    def path(self, relative: str) -> Path:
        """Where to write another file of the recording (``relative`` to its folder; parents created)."""
        out = self._tmp / relative
        out.parent.mkdir(parents=True, exist_ok=True)
        return out

    def close(self) -> Path:
        """Write the tables and move the folder into place; returns its path."""
        tables = (("frames.csv", self._frames), ("poses.csv", self._poses)) if self._images else \
            (("poses.csv", self._poses),)
        for name, rows in tables:
            with (self._tmp / name).open("w", newline="") as fh:
                csv.writer(fh).writerows(rows)
        self._tmp.rename(self.root)
        return self.root

    def abort(self) -> None:
        """Remove what was written."""
        shutil.rmtree(self._tmp, ignore_errors=True)
