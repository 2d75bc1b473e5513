"""A simulated run saved as a recording and replayed gives the live run's estimates; the replay never reads the
truth saved beside the recording."""

import json

import numpy as np
import pytest

from mpc_needle.cli import main
from mpc_needle.errors import ParameterError
from mpc_needle.experiments.replay import replay_recording
from mpc_needle.experiments.tracking import run_tracking
from mpc_needle.experiments.tracking_settings import TrackingSettings

SETTINGS = TrackingSettings(seed=1, insertion_depth_m=0.02, tracker_kind="images")


@pytest.fixture(scope="module")
def live_and_replay(tracking_functions, tmp_path_factory):
    root = tmp_path_factory.mktemp("rec") / "run"
    live = run_tracking(SETTINGS, functions=tracking_functions, save_recording=root)
    truth = root.with_name(root.name + ".truth.npz")
    assert truth.is_file()
    truth.rename(root.with_name("elsewhere.npz"))  # out of the replay's reach
    return live, replay_recording(root, SETTINGS, functions=tracking_functions), root


def test_the_replay_tracks_the_same_points_and_gives_the_same_estimates(live_and_replay):
    """The images are lossless PNG and the calibration file is the one the live tracker read, so the tracker sees
    the same input.  Only the odometry differs: the rotation goes through a quaternion (a few ulps), which moves
    the models by round-off.  Tolerance 1e-9 m, a millionth of the 1 mm scale of the errors; measured: the tracked
    points and every case error agree bitwise (this insertion is along a world axis, so the quaternion is exact)."""
    live, replay, _ = live_and_replay
    a, b = live.recording, replay.recording
    assert len(a.points_m) == len(b.points_m)
    for pa, pb, sa, sb in zip(a.points_m, b.points_m, a.arc_lengths_m, b.arc_lengths_m):
        np.testing.assert_allclose(pb, pa, rtol=0, atol=1e-9)
        np.testing.assert_array_equal(sb, sa)
    np.testing.assert_allclose(b.measured_tips_m, a.measured_tips_m, rtol=0, atol=1e-9)
    assert set(replay.runs) == set(live.runs)
    for key, run in live.runs.items():
        other = replay.runs[key]
        np.testing.assert_allclose(other.position_error_m, run.position_error_m, rtol=0, atol=1e-9)
        np.testing.assert_allclose(other.prediction_error_m, run.prediction_error_m, rtol=0, atol=1e-9)


def test_the_replay_knows_no_truth(live_and_replay):
    _, replay, _ = live_and_replay
    assert replay.phantom is None and np.all(np.isnan(replay.recording.true_tips_m))
    summary = replay.summary()
    assert summary["cases"]["5"]["30"]["position_error_true_mm"] is None
    assert summary["tracker"]["detection_rate"] == 1.0 and "tip_error_mm" not in summary["tracker"]


def test_track_recording_cli(live_and_replay, capsys):
    _, replay, root = live_and_replay
    assert main(["track", "--recording", str(root), "--rates", "30,1", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["cases"]["5"]["30"]["position_error_mm"] == replay.summary()["cases"]["5"]["30"]["position_error_mm"]
    assert main(["track", "--recording", str(root / "missing")]) == 2
    assert "recording" in capsys.readouterr().err


def test_saving_a_recording_needs_the_image_tracker(tracking_functions, tmp_path):
    with pytest.raises(ParameterError, match="save_recording"):
        run_tracking(TrackingSettings(insertion_depth_m=0.02), functions=tracking_functions,
                     save_recording=tmp_path / "r")
    assert not (tmp_path / "r").exists()
