"""Calibration files: OpenCV FileStorage YAML round trip, OpenCV's own key names, and one clear error per fault."""

import cv2
import numpy as np
import pytest

from mpc_needle.errors import ParameterError
from mpc_needle.vision.camera import default_rig
from mpc_needle.vision.rig_file import load_rig, save_rig

RIG = default_rig()


def _same(a, b, atol=0.0):
    for ca, cb in zip(a.cameras, b.cameras):
        for name in ("K", "dist", "R", "t"):
            np.testing.assert_allclose(getattr(ca, name), getattr(cb, name), rtol=0, atol=atol)
        assert ca.size_px == cb.size_px


def test_round_trip(tmp_path):
    path = save_rig(RIG, tmp_path / "calibration.yml", rms_px=0.123)
    rig, rms = load_rig(path)
    # FileStorage writes doubles with 17 significant digits, so K, dist, R_world, T_world come back exactly;
    # the side camera is recomposed from R, T: a few ulps of 0.4 m (1e-15 m, 1e-15 in R)
    _same(rig, RIG, atol=1e-15)
    assert rms == 0.123
    assert not list(tmp_path.glob("*.part*"))  # written whole, then renamed


def _write(path, **nodes):
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    for key, value in nodes.items():
        fs.write(key, value)
    fs.release()
    return path


def _nodes(rig=RIG):
    R, T = rig.relative_pose()
    return {"image_width": 640, "image_height": 480, "K1": rig.front.K, "D1": rig.front.dist[None, :],
            "K2": rig.side.K, "D2": rig.side.dist[None, :], "R": R, "T": T[:, None], "R_world": rig.front.R,
            "T_world": rig.front.t[:, None]}


def test_a_stereo_calibrate_users_file_with_opencv_names_loads(tmp_path):
    """OpenCV's stereo sample names the intrinsics M1/M2 and may keep 8 distortion terms (zero beyond k3)."""
    nodes = _nodes()
    nodes["M1"], nodes["M2"] = nodes.pop("K1"), nodes.pop("K2")
    nodes["D1"] = np.r_[RIG.front.dist, 0.0, 0.0, 0.0][None, :]
    nodes["D2"] = RIG.side.dist[:4][None, :] if RIG.side.dist[4] == 0 else nodes["D2"]
    rig, rms = load_rig(_write(tmp_path / "c.yml", **nodes))
    _same(rig, RIG, atol=1e-15)
    assert rms is None


@pytest.mark.parametrize("key", ["image_width", "K1", "D2", "R", "T", "R_world", "T_world"])
def test_a_missing_key_is_named_with_the_file(tmp_path, key):
    nodes = _nodes()
    del nodes[key]
    path = _write(tmp_path / "c.yml", **nodes)
    with pytest.raises(ParameterError, match=rf"{path}.*invalid {key} ") as err:
        load_rig(path)
    assert err.value.field == key


@pytest.mark.parametrize("key, value, allowed", [
    ("K1", np.eye(2), "3x3"),
    ("T", np.array([[0.0], [np.nan], [0.0]]), "finite"),
    ("D1", np.array([[0.1, 0.0, 0.0, 0.0, 0.0, 0.2, 0.0, 0.0]]), "higher ones zero"),
    ("image_height", 4, "16 <= image_height"),
    ("R_world", np.diag([1.0, 1.0, -1.0]), "rotation"),
])
def test_a_bad_value_is_named_with_the_file_and_the_allowed_range(tmp_path, key, value, allowed):
    nodes = _nodes()
    nodes[key] = value
    path = _write(tmp_path / "c.yml", **nodes)
    with pytest.raises(ParameterError, match=str(path)) as err:
        load_rig(path)
    assert allowed in str(err.value)


def test_missing_and_unreadable_files(tmp_path):
    with pytest.raises(ParameterError, match="calibration.*existing"):
        load_rig(tmp_path / "none.yml")
    bad = tmp_path / "bad.yml"
    bad.write_text("%YAML 1.2\n---\nK1: [unclosed\n")
    with pytest.raises(ParameterError, match="readable"):
        load_rig(bad)
