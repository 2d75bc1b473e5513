"""Ultrasound volumes on disk: MetaImage (``.mha``) or NRRD (``.nrrd``) through SimpleITK, tracked as PLUS does.

A volume file holds the 8-bit voxels with their spacing, and its pose and time in the header fields of the
PLUS toolkit's sequence files, for one frame:

``Seq_Frame0000_ImageToReferenceTransform``
    The 4 x 4 transform (16 numbers, row by row) from the image's physical frame to the reference (the world
    of the robot), in millimetres as PLUS writes it: the probe's pose.
``Seq_Frame0000_Timestamp``
    The volume's capture time, s (the middle of its sweep).
``Seq_Frame0000_ImageStatus``
    ``OK``; a volume with another status (``INVALID``) is skipped by :func:`read_sequence`.

and two optional fields of this package: ``mpc_needle_SliceTimes`` (each slice's time, s; default: every slice
at the timestamp) and ``mpc_needle_ArrivalTime`` (when the volume reached the tracker, s; default: the
timestamp).  The image's own geometry (ITK's spacing, origin and direction, in mm) is applied first, so a file
with an identity transform and its pose in the geometry reads the same.  Voxel index (i, j, k) is (depth,
lateral, elevation), as :class:`~mpc_needle.ultrasound.volume.Volume` stores it.

A recorded sequence is a folder of such files (:func:`read_sequence`), in the order of their timestamps.
Malformed files are refused with a :class:`~mpc_needle.errors.ParameterError` naming the file and the field.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import ParameterError
from .volume import Volume

__all__ = ["read_volume", "write_volume", "read_sequence", "VOLUME_SUFFIXES"]

#: The file types read and written.
VOLUME_SUFFIXES = (".mha", ".nrrd")
TRANSFORM_KEY = "Seq_Frame0000_ImageToReferenceTransform"
TIMESTAMP_KEY = "Seq_Frame0000_Timestamp"
STATUS_KEY = "Seq_Frame0000_ImageStatus"
SLICE_TIMES_KEY = "mpc_needle_SliceTimes"
ARRIVAL_KEY = "mpc_needle_ArrivalTime"


def _sitk():
    import SimpleITK as sitk  # imported on use: a second of start-up the other commands do not need

    return sitk


def _suffix(path: Path) -> None:
    if path.suffix.lower() not in VOLUME_SUFFIXES:
        raise ParameterError("file", str(path), "a volume file named *.mha or *.nrrd", "ultrasound volume")


def write_volume(path: str | Path, volume: Volume) -> Path:
    """Write ``volume`` to ``path`` (``.mha`` or ``.nrrd``): identity image geometry (spacing in mm), its pose in
    the PLUS transform, its times in the header.  Returns the path."""
    sitk = _sitk()
    path = Path(path)
    _suffix(path)
    img = sitk.GetImageFromArray(np.ascontiguousarray(volume.data))
    img.SetSpacing(tuple(float(x) for x in 1e3 * volume.spacing_m))
    T = np.eye(4)
    T[:3, :3] = volume.direction
    T[:3, 3] = 1e3 * volume.origin_m
    img.SetMetaData(TRANSFORM_KEY, " ".join(repr(float(x)) for x in T.ravel()))
    img.SetMetaData(TIMESTAMP_KEY, repr(volume.capture_s))
    img.SetMetaData(STATUS_KEY, "OK")
    img.SetMetaData(SLICE_TIMES_KEY, " ".join(repr(float(t)) for t in volume.slice_times_s))
    img.SetMetaData(ARRIVAL_KEY, repr(volume.arrival_s))
    path.parent.mkdir(parents=True, exist_ok=True)
    sitk.WriteImage(img, str(path), useCompression=True)
    return path


def _numbers(img, key: str, count: int | None, where: str) -> np.ndarray:
    text = img.GetMetaData(key)
    try:
        vals = np.array([float(x) for x in text.split()])
    except ValueError:
        raise ParameterError(key, text[:80], "numbers separated by spaces", where) from None
    if (count is not None and vals.shape != (count,)) or not np.all(np.isfinite(vals)):
        raise ParameterError(key, text[:80], f"{count if count is not None else 'the'} finite numbers", where)
    return vals


def read_volume(path: str | Path) -> Volume:
    """Read a volume file (see the module's documentation); its status is not checked here.

    Raises
    ------
    ParameterError
        The file is missing, not a volume file, not 3-D 8-bit grey, or a header field is malformed (named).
    """
    sitk = _sitk()
    path = Path(path)
    where = str(path)
    _suffix(path)
    if not path.is_file():
        raise ParameterError("file", where, "an existing volume file", "ultrasound volume")
    try:
        img = sitk.ReadImage(where)
    except RuntimeError as exc:
        raise ParameterError("file", where, f"a readable MetaImage or NRRD file ({str(exc).splitlines()[0][:80]})",
                             "ultrasound volume") from None
    if img.GetDimension() != 3 or img.GetNumberOfComponentsPerPixel() != 1:
        raise ParameterError("dimension", (img.GetDimension(), img.GetNumberOfComponentsPerPixel()),
                             "a 3-D image of one component", where)
    if img.GetPixelID() != sitk.sitkUInt8:
        raise ParameterError("ElementType", img.GetPixelIDTypeAsString(), "8-bit unsigned (MET_UCHAR, uint8)", where)
    data = sitk.GetArrayFromImage(img)  # (k, j, i)
    spacing = np.array(img.GetSpacing(), float)
    if not np.all(spacing > 0):
        raise ParameterError("spacing", spacing.tolist(), "voxel sizes > 0 (mm)", where)
    G = np.array(img.GetDirection(), float).reshape(3, 3)
    origin = np.array(img.GetOrigin(), float)
    T = np.eye(4)
    if img.HasMetaDataKey(TRANSFORM_KEY):
        T = _numbers(img, TRANSFORM_KEY, 16, where).reshape(4, 4)
        if not np.allclose(T[3], [0, 0, 0, 1]) or not np.allclose(T[:3, :3].T @ T[:3, :3], np.eye(3), atol=1e-6):
            raise ParameterError(TRANSFORM_KEY, T.ravel().tolist(), "a rigid 4 x 4 transform (rotation, translation in "
                                 "mm, last row 0 0 0 1)", where)
    if not img.HasMetaDataKey(TIMESTAMP_KEY):
        raise ParameterError(TIMESTAMP_KEY, None, "the volume's capture time (s)", where)
    stamp = float(_numbers(img, TIMESTAMP_KEY, 1, where)[0])
    nk = data.shape[0]
    times = np.full(nk, stamp)
    if img.HasMetaDataKey(SLICE_TIMES_KEY):
        times = _numbers(img, SLICE_TIMES_KEY, nk, where)
        if np.any(np.diff(times) < 0) or abs(0.5 * (times[0] + times[-1]) - stamp) > 1e-6:
            raise ParameterError(SLICE_TIMES_KEY, times[[0, -1]].tolist(), f"{nk} non-decreasing slice times whose "
                                 f"middle is the timestamp ({stamp:g} s)", where)
    arrival = float(_numbers(img, ARRIVAL_KEY, 1, where)[0]) if img.HasMetaDataKey(ARRIVAL_KEY) \
        else float(times[-1])
    R = T[:3, :3] @ G
    o = 1e-3 * (T[:3, :3] @ origin + T[:3, 3])
    try:
        return Volume(data.astype(np.uint8), 1e-3 * spacing, o, R, times, arrival)
    except ParameterError as exc:
        raise ParameterError(exc.field, exc.value, exc.allowed, where) from None


def read_sequence(folder: str | Path) -> list[Volume]:
    """The volumes of a recorded sequence folder (its ``*.mha`` and ``*.nrrd`` files), those whose status is
    ``OK`` (or that have none), in the order of their timestamps; timestamps may not repeat."""
    sitk = _sitk()
    folder = Path(folder)
    if not folder.is_dir():
        raise ParameterError("folder", str(folder), "an existing folder of volume files", "ultrasound sequence")
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in VOLUME_SUFFIXES)
    if not files:
        raise ParameterError("folder", str(folder), "a folder holding *.mha or *.nrrd volume files",
                             "ultrasound sequence")
    out = []
    for p in files:
        reader = sitk.ImageFileReader()
        reader.SetFileName(str(p))
        try:
            reader.ReadImageInformation()
        except RuntimeError:
            raise ParameterError("file", str(p), "a readable MetaImage or NRRD file", "ultrasound sequence") from None
        if reader.HasMetaDataKey(STATUS_KEY) and reader.GetMetaData(STATUS_KEY).strip() != "OK":
            continue
        out.append(read_volume(p))
    out.sort(key=lambda v: v.capture_s)
    for a, b in zip(out, out[1:]):
        if not b.capture_s > a.capture_s:
            raise ParameterError(TIMESTAMP_KEY, b.capture_s, f"timestamps that do not repeat ({a.capture_s:g} s twice)",
                                 str(folder))
    return out
