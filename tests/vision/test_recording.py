"""Recording folders: what the writer leaves (everything or nothing), and one clear error per malformed case,
naming the file and the row."""

import shutil

import cv2
import numpy as np
import pytest

from mpc_needle.errors import ParameterError
from mpc_needle.vision.camera import default_rig
from mpc_needle.vision.recording import RecordingWriter, load_recording
from mpc_needle.vision.rig_file import save_rig

RIG = default_rig()


@pytest.fixture
def recording(tmp_path):
    """Four frames of grey images, a straight insertion at 5 mm/s, the true rig as calibration."""
    cal = save_rig(RIG, tmp_path / "cal.yml", rms_px=0.1)
    w = RecordingWriter(tmp_path / "rec", cal, needle="chiba-22g", tissue="gelatin-phantom", frame_rate_hz=30.0)
    img = np.full((480, 640), 128, np.uint8)
    for k in range(4):
        w.add(k / 30, img, img, np.array([0.0, 0.0, -0.126 + 5e-3 * k / 30]), np.eye(3))
    return w.close()


def test_a_written_recording_loads_as_written(recording):
    rec = load_recording(recording)
    assert len(rec) == 4 and rec.needle == "chiba-22g" and rec.frame_rate_hz == 30.0
    np.testing.assert_array_equal(rec.times_s, np.arange(4) / 30)  # written with repr: exact
    np.testing.assert_array_equal(rec.positions_m[:, 2], -0.126 + 5e-3 * np.arange(4) / 30)
    np.testing.assert_allclose(rec.rotations, np.broadcast_to(np.eye(3), (4, 3, 3)), atol=1e-15)
    front, side = rec.images(2)
    assert front.shape == (480, 640) and front.dtype == np.uint8
    np.testing.assert_array_equal(rec.surface_normal, [0.0, 0.0, 1.0])
    assert rec.calibration_rms_px == 0.1


def test_an_aborted_recording_leaves_nothing(tmp_path):
    cal = save_rig(RIG, tmp_path / "cal.yml")
    w = RecordingWriter(tmp_path / "rec", cal, needle="chiba-22g", tissue="gelatin-phantom", frame_rate_hz=30.0)
    w.add(0.0, np.zeros((480, 640), np.uint8), np.zeros((480, 640), np.uint8), np.zeros(3), np.eye(3))
    w.abort()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cal.yml"]
    with pytest.raises(ParameterError, match="does not exist yet"):
        RecordingWriter(tmp_path, cal, needle="chiba-22g", tissue="gelatin-phantom", frame_rate_hz=30.0)


def _edit(path, old, new):
    path.write_text(path.read_text().replace(old, new, 1))


@pytest.mark.parametrize("fault, where, words", [
    ("missing image", "frames.csv row 3", "an existing image file"),
    ("repeated time", "frames.csv row 5", "strictly increasing"),
    ("unsorted time", "frames.csv row 4", "strictly increasing"),
    ("nan pose", "poses.csv row 4", "a finite number"),
    ("wrong image size", "frames.csv row 5", "the calibration's image size 640x480 px"),
    ("colour image", "frames.csv row 2", "8-bit grey"),
    ("unknown key", "recording.toml", "only known keys"),
    ("unreadable calibration", "calibration.yml", "readable"),
    ("pose time", "poses.csv row 3", "capture time"),
    ("not a unit quaternion", "poses.csv row 2", "unit quaternion"),
])
def test_each_malformed_recording_gives_one_error_naming_file_and_row(recording, fault, where, words):
    frames, poses = recording / "frames.csv", recording / "poses.csv"
    if fault == "missing image":
        (recording / "images" / "000001_side.png").unlink()
    elif fault == "repeated time":
        _edit(frames, "0.1,", "0.06666666666666667,")
    elif fault == "unsorted time":
        _edit(frames, "0.03333333333333333,", "0.2,")
    elif fault == "nan pose":
        lines = poses.read_text().splitlines()
        cols = lines[3].split(",")
        cols[1] = "nan"
        lines[3] = ",".join(cols)
        poses.write_text("\n".join(lines) + "\n")
    elif fault == "wrong image size":
        cv2.imwrite(str(recording / "images" / "000003_front.png"), np.zeros((240, 320), np.uint8))
    elif fault == "colour image":
        cv2.imwrite(str(recording / "images" / "000000_front.png"), np.zeros((480, 640, 3), np.uint8))
    elif fault == "unknown key":
        (recording / "recording.toml").write_text((recording / "recording.toml").read_text() + "exposure_s = 0.01\n")
    elif fault == "unreadable calibration":
        (recording / "calibration.yml").write_text("%YAML 1.2\n---\nK1: [unclosed\n")
    elif fault == "pose time":
        _edit(poses, "0.03333333333333333,", "0.034,")
    elif fault == "not a unit quaternion":
        lines = poses.read_text().splitlines()
        lines[1] = lines[1][: lines[1].rindex(",")] + ",2.0"
        poses.write_text("\n".join(lines) + "\n")
    with pytest.raises(ParameterError) as err:
        load_recording(recording)
    message = str(err.value)
    assert where in message and words in message, message
    assert "\n" not in message.strip()


def test_a_missing_folder_or_table(tmp_path, recording):
    with pytest.raises(ParameterError, match="an existing recording folder"):
        load_recording(tmp_path / "nowhere")
    copy = tmp_path / "copy"
    shutil.copytree(recording, copy)
    (copy / "poses.csv").unlink()
    with pytest.raises(ParameterError, match="poses.csv"):
        load_recording(copy)
