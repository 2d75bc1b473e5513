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


def _write_points_folder(folder, live):
    """The points and odometry of a live point-tracker run, as another tracking system would hand them over."""
    import csv

    from scipy.spatial.transform import Rotation

    rec = live.recording
    folder.mkdir()
    (folder / "recording.toml").write_text('needle = "chiba-22g"\ntissue = "gelatin-phantom"\nframe_rate_hz = 30.0\n')
    q = Rotation.from_matrix(rec.base_rotation).as_quat()
    with (folder / "poses.csv").open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["t_s", "x_m", "y_m", "z_m", "qx", "qy", "qz", "qw"])
        for t, p in zip(rec.times_s, rec.base_positions_m):
            w.writerow([repr(float(t)), *map(repr, map(float, p)), *map(repr, map(float, q))])
    L = 0.126
    with (folder / "points.csv").open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["t_s", "arc_length_m", "x_m", "y_m", "z_m"])
        for t, pts, arcs in zip(rec.times_s, rec.points_m, rec.arc_lengths_m):
            for p, s in zip(pts, arcs):
                w.writerow([repr(float(t)), "tip" if s == L else repr(float(s)), *map(repr, map(float, p))])
    return folder / "points.csv"


def test_points_from_another_tracker_give_the_live_point_tracker_run(tracking_functions, tmp_path):
    """A point-tracker run's frames (no latency) written as a points file with its odometry: the cases on it are
    the live run's, bitwise (every number written with repr, the rotation the identity)."""
    from mpc_needle.experiments.replay import replay_points

    s = TrackingSettings(seed=4, insertion_depth_m=0.02)
    live = run_tracking(s, functions=tracking_functions)
    path = _write_points_folder(tmp_path / "points", live)
    replay = replay_points(path, s, functions=tracking_functions)
    for key, run in live.runs.items():
        np.testing.assert_array_equal(replay.runs[key].position_error_m, run.position_error_m)
        np.testing.assert_array_equal(replay.runs[key].prediction_error_m, run.prediction_error_m)
    assert replay.summary()["tracker"]["kind"] == "points"


@pytest.mark.parametrize("edit, where, words", [
    (lambda rows: rows.insert(3, rows.pop(5)), "row 5", "rows in time order"),  # row 4 is now the later one
    (lambda rows: rows.__setitem__(2, rows[2].replace(rows[2].split(",")[0], "0.01", 1)), "row 3",
     "the time of a frame"),
    (lambda rows: rows.__setitem__(2, ",".join([rows[2].split(",")[0], "0.5", *rows[2].split(",")[2:]])),
     "row 3", "arc_length_m <= 0.126 m"),
    (lambda rows: rows.__setitem__(4, ",".join([*rows[4].split(",")[:2], "nan", *rows[4].split(",")[3:]])),
     "row 5", "a finite number"),
])
def test_a_malformed_points_file_names_the_row(tracking_functions, tmp_path, edit, where, words):
    from mpc_needle.experiments.replay import replay_points

    live = run_tracking(TrackingSettings(seed=4, insertion_depth_m=0.02, rates_hz=(30.0,)), cases=(1,),
                        functions=tracking_functions)
    path = _write_points_folder(tmp_path / "points", live)
    rows = path.read_text().splitlines()
    edit(rows)
    path.write_text("\n".join(rows) + "\n")
    with pytest.raises(ParameterError) as err:
        replay_points(path, functions=tracking_functions)
    assert f"points.csv {where}" in str(err.value) and words in str(err.value), str(err.value)
