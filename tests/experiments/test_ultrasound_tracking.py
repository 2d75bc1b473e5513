"""The tracking experiment under simulated 3-D ultrasound, ``track --tracker ultrasound`` and its replay."""

import json

import numpy as np
import pytest

from mpc_needle.cli import main
from mpc_needle.experiments.replay import replay_ultrasound
from mpc_needle.experiments.tracking import run_tracking
from mpc_needle.experiments.tracking_settings import TrackingSettings
from mpc_needle.sim.phantom import PhantomSettings

KEYS = ("tip_error_median_mm", "tip_error_p95_mm", "gross_failure_rate")


@pytest.fixture(scope="module")
def run_and_recording(tmp_path_factory, tracking_functions):
    """A 4 cm insertion in breathing tissue, seed 7, saved as a recording (about 5 s)."""
    root = tmp_path_factory.mktemp("us") / "rec"
    s = TrackingSettings(seed=7, rates_hz=(2.0,), tracker_kind="ultrasound", insertion_depth_m=0.04,
                         phantom=PhantomSettings(motion="breathing"))
    return run_tracking(s, cases=(1, 5), functions=tracking_functions, save_recording=root), root


def test_volumes_reach_the_estimator_at_their_capture_with_their_covariances(run_and_recording):
    res, _ = run_and_recording
    rec = res.recording
    fps, rate = res.settings.frame_rate_hz, 2.0
    with_points = [k for k, a in enumerate(rec.arc_lengths_m) if len(a)]
    assert with_points and all(k % int(fps / rate) == 0 for k in with_points)  # volume captures only
    for k in with_points:
        # each arrives after half a sweep and the probe's latency (0.1 s), and carries a covariance per point
        assert rec.arrivals_s[k] - rec.times_s[k] == pytest.approx(0.25 + 0.1, abs=1e-9)
        assert rec.covariances_m2[k].shape == (len(rec.arc_lengths_m[k]), 3, 3)
    u = res.tracker
    assert u["kind"] == "ultrasound" and u["volumes"] > 0
    assert all(k in u and k + "_full" in u for k in KEYS)
    # the region: tip within 1 mm in most volumes (4 cm of needle, seed 7); a small part of the volume searched
    assert u["tip_error_median_mm"] < 1.0 and u["searched_fraction"] < 0.1
    assert res.summary()["ultrasound"] == u


def test_the_saved_recording_replays_to_the_same_detections(run_and_recording):
    res, root = run_and_recording
    again = replay_ultrasound(root, cases=(1, 5))
    live, replayed = res.recording, again.recording
    caps = [k for k, a in enumerate(live.arc_lengths_m) if len(a)]
    both = [k for k in caps if len(replayed.arc_lengths_m[k])]
    assert len(both) >= 0.9 * len(caps)
    # the same volumes, the same detector; the prediction that sets the region (and RANSAC's draws) differ a
    # little: the tips agree to a voxel
    d = [np.linalg.norm(live.points_m[k][0] - replayed.points_m[k][0]) for k in both]
    assert np.median(d) < 5e-4
    assert again.tracker["kind"] == "ultrasound" and again.tracker["volumes"] == len(list((root / "volumes").iterdir()))


def test_track_ultrasound_json_reports_the_region_and_the_whole_volume(capsys, tracking_functions):
    assert main(["track", "--tracker", "ultrasound", "--depth", "0.03", "--json", "--quiet"]) == 0
    out = json.loads(capsys.readouterr().out)
    u = out["ultrasound"]
    for k in KEYS:
        assert k in u and k + "_full" in u
    assert list(out["cases"]["1"]) == ["2"]  # the cases run at the volume rate


def test_a_targeting_run_under_ultrasound_reports_its_detector(tracking_functions):
    from mpc_needle.experiments.targeting import run_targeting
    from mpc_needle.experiments.targeting_settings import TargetingSettings

    run = run_targeting(TargetingSettings(tracker_kind="ultrasound", rate_hz=2.0, motion="still", controller="reactive",
                                          target_depth_m=0.03, target_lateral_m=0.001, seed=1))
    u = run.summary()["ultrasound"]
    assert u["volumes"] > 0 and u["volumes_full"] == 0  # the baseline is not run inside a closed loop
    assert run.end_reason == "target depth reached"


def test_a_volume_rate_too_slow_for_the_delay_bound_and_camera_faults_are_refused_by_field():
    from mpc_needle.errors import ParameterError
    from mpc_needle.experiments.targeting_settings import TargetingSettings
    from mpc_needle.experiments.tracking_settings import TrackingSettings
    from mpc_needle.sim.faults import faults_from_names

    with pytest.raises(ParameterError, match="rate_hz"):  # half a 1 s sweep + 0.1 s > max_delay_s = 0.5 s
        TargetingSettings(tracker_kind="ultrasound", rate_hz=1.0)
    dropouts = faults_from_names("dropouts")  # camera faults are refused, not silently dropped
    with pytest.raises(ParameterError, match="faults"):
        TargetingSettings(tracker_kind="ultrasound", rate_hz=2.0, faults=dropouts)
    with pytest.raises(ParameterError, match="faults"):
        TrackingSettings(tracker_kind="ultrasound", faults=dropouts)


def test_the_volume_figure_draws_three_slices(run_and_recording):
    import matplotlib.pyplot as plt

    from mpc_needle.plotting.ultrasound import plot_volume

    res, _ = run_and_recording
    fig, axes = plt.subplots(3, 1)
    assert plot_volume(res.ultrasound_frame, ax=axes) is fig
    assert all(a.images for a in axes)
    plt.close(fig)


def test_track_animates_the_volumes(tmp_path, tracking_functions):
    from PIL import Image

    gif = tmp_path / "us.gif"
    assert main(["track", "--tracker", "ultrasound", "--depth", "0.02", "--animate", str(gif), "--quiet"]) == 0
    with Image.open(gif) as im:
        assert im.n_frames >= 5  # one per volume of the 4 s insertion at 2 Hz


def test_the_suite_takes_a_pattern_and_a_sweep_a_tracker():
    import argparse
    from pathlib import Path

    from mpc_needle.cli import _suite
    from mpc_needle.experiments.sweep_spec import load_sweep

    root = Path(__file__).resolve().parents[2]
    args = argparse.Namespace(suite=str(root / "sims/scenarios/us-*.toml"), tracker=None, motion_model=None,
                              robot=None, plant=None)
    assert sorted(s.scenario for s in _suite(args)) == ["us-free-breathing", "us-paper-targeting"]
    assert all(s.tracker_kind == "ultrasound" and s.rate_hz == 2.0 for s in _suite(args))
    spec = load_sweep(root / "sims/sweep-smoke.toml").with_tracker("ultrasound")
    assert {t.settings.tracker_kind for t in spec.trials()} == {"ultrasound"}
