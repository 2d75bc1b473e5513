"""Volume files: a written volume reads back the same; the PLUS transform is applied; malformed files are refused
by file and field."""

import numpy as np
import pytest
import SimpleITK as sitk

from mpc_needle.errors import ParameterError
from mpc_needle.ultrasound.volume_file import read_sequence, read_volume, write_volume
from tests.ultrasound.helpers import StraightNeedle, probe


@pytest.fixture(scope="module")
def volume():
    p = probe(seed=4)
    return p.volume_at(1.5, StraightNeedle([0.0, 0.002, 0.07], inserted_m=0.07))


@pytest.mark.parametrize("suffix", [".mha", ".nrrd"])
def test_a_written_volume_reads_back_the_same(tmp_path, volume, suffix):
    back = read_volume(write_volume(tmp_path / f"v{suffix}", volume))
    assert np.array_equal(back.data, volume.data)
    # stored in mm and as decimal text (repr): back to m within rounding
    for name in ("spacing_m", "origin_m", "direction", "slice_times_s"):
        np.testing.assert_allclose(getattr(back, name), getattr(volume, name), rtol=1e-12, atol=1e-15)
    assert back.arrival_s == pytest.approx(volume.arrival_s, abs=1e-12)
    ijk = np.array([[3.0, 40.0, 20.0]])
    np.testing.assert_allclose(back.world(ijk), volume.world(ijk), rtol=0, atol=1e-12)


def _plus_file(path, data, spacing_mm, transform, stamp, status="OK", geometry=None, pixel=None):
    img = sitk.GetImageFromArray(data if pixel is None else data.astype(pixel))
    img.SetSpacing(spacing_mm)
    if geometry is not None:
        img.SetOrigin(geometry[0])
        img.SetDirection(geometry[1])
    if transform is not None:
        img.SetMetaData("Seq_Frame0000_ImageToReferenceTransform", " ".join(str(x) for x in np.ravel(transform)))
    if stamp is not None:
        img.SetMetaData("Seq_Frame0000_Timestamp", str(stamp))
    img.SetMetaData("Seq_Frame0000_ImageStatus", status)
    sitk.WriteImage(img, str(path))
    return path


def test_the_plus_transform_places_the_image_in_the_world(tmp_path):
    """PLUS writes the probe's pose as ImageToReference, in mm, after the image's own geometry."""
    data = np.zeros((3, 4, 5), np.uint8)
    R = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, [10.0, 20.0, 30.0]
    v = read_volume(_plus_file(tmp_path / "a.mha", data, (0.5, 0.5, 0.5), T, 2.0,
                               geometry=((1.0, 0.0, 0.0), (1, 0, 0, 0, 1, 0, 0, 0, 1))))
    # voxel (i, j, k) -> T (origin + spacing * index), in mm, then m
    ijk = np.array([2.0, 3.0, 1.0])
    expected = 1e-3 * (R @ (np.array([1.0, 0.0, 0.0]) + 0.5 * ijk) + T[:3, 3])
    np.testing.assert_allclose(v.world(ijk), expected, atol=1e-15)
    # the header's "2.0" parsed: exact (no slice times or arrival given: every slice and the arrival at it)
    assert v.capture_s == 2.0 and np.all(v.slice_times_s == 2.0) and v.arrival_s == 2.0


@pytest.mark.parametrize("case, field", [
    ("suffix", "file"), ("missing", "file"), ("float", "ElementType"), ("stamp", "Seq_Frame0000_Timestamp"),
    ("shear", "Seq_Frame0000_ImageToReferenceTransform"), ("text", "Seq_Frame0000_Timestamp")])
def test_malformed_files_are_refused_by_file_and_field(tmp_path, case, field):
    data = np.zeros((3, 4, 5), np.uint8)
    path = tmp_path / "bad.mha"
    if case == "suffix":
        path = tmp_path / "bad.png"
    elif case == "float":
        _plus_file(path, data, (1, 1, 1), np.eye(4), 1.0, pixel=np.float32)
    elif case == "stamp":
        _plus_file(path, data, (1, 1, 1), np.eye(4), None)
    elif case == "shear":
        T = np.eye(4)
        T[0, 1] = 0.5
        _plus_file(path, data, (1, 1, 1), T, 1.0)
    elif case == "text":
        _plus_file(path, data, (1, 1, 1), np.eye(4), "soon")
    with pytest.raises(ParameterError, match=field) as err:
        read_volume(path)
    assert str(path) in str(err.value)


def test_a_sequence_is_read_in_time_order_skipping_invalid_frames(tmp_path):
    data = np.zeros((3, 4, 5), np.uint8)
    for name, stamp, status in (("b.mha", 1.0, "OK"), ("a.mha", 2.0, "OK"), ("c.nrrd", 0.5, "INVALID")):
        _plus_file(tmp_path / name, data, (1, 1, 1), np.eye(4), stamp, status)
    vols = read_sequence(tmp_path)
    assert [v.capture_s for v in vols] == [1.0, 2.0]
    _plus_file(tmp_path / "d.mha", data, (1, 1, 1), np.eye(4), 2.0)
    with pytest.raises(ParameterError, match="Timestamp"):
        read_sequence(tmp_path)
    with pytest.raises(ParameterError, match="folder"):
        read_sequence(tmp_path / "none")
