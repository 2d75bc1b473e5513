"""The closed loop takes the faults of the tracking experiment: latency, dropouts, outliers, NaN/inf, false detections.

Every fault of :class:`~mpc_needle.sim.faults.TrackingFaults` reaches the
estimator through the same :class:`~mpc_needle.sim.camera_feed.CameraFeed`,
:class:`~mpc_needle.sim.frames.FrameQueue` and measurement timeline as in the
tracking experiment.  Short runs: reactive control, manual motion, 4 cm deep,
2 mm off the axis (about 20 s of simulated time each).
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from mpc_needle.experiments.targeting import run_targeting, unreachable_reason
from mpc_needle.experiments.targeting_settings import TargetingSettings
from mpc_needle.sim.faults import faults_from_names

BASE = TargetingSettings(controller="reactive", motion="manual", seed=0, target_depth_m=0.04, target_lateral_m=0.002)


def _run(tracking_functions, names: str, rate_hz: float):
    return run_targeting(replace(BASE, rate_hz=rate_hz, faults=faults_from_names(names)), functions=tracking_functions)


@pytest.fixture(scope="module")
def clean(tracking_functions):
    return _run(tracking_functions, "none", 30.0)


def test_latency_reorders_frames_and_the_timeline_rewinds(tracking_functions, clean):
    r = _run(tracking_functions, "latency", 30.0)
    tl = r.summary()["faults"]["timeline"]
    images = len(r.series["times_s"])  # 30 Hz images: one per control period
    # every image arrives (100-300 ms < the 0.5 s window), none twice; at 30 Hz (33 ms apart) a 100-300 ms
    # uniform latency makes about half the frames overtake an earlier one, so the filter rewinds often
    assert tl["received"] == tl["applied"] and tl["dropped_late"] == tl["dropped_duplicate"] == 0
    assert images - 10 <= tl["received"] <= images  # the last frames are still in flight when the run ends
    assert 0.3 * images < tl["rewinds"] < 0.7 * images
    assert 0.25 <= tl["max_delay_s"] <= 0.3
    # the late frames are applied with the model of their capture, so the target is still reached: the
    # error grows by at most the tissue motion over the latency (manual moves of 2-6 mm over 0.8-3 s,
    # at most ~7 mm/s, times 0.3 s is 2 mm; in practice the filter's smoothing takes most of it)
    assert r.reached and r.targeting_error_m < clean.targeting_error_m + 1e-3
    assert r.motion["limits_respected"]


def test_at_1_hz_latency_delays_but_cannot_reorder(tracking_functions):
    tl = _run(tracking_functions, "latency", 1.0).summary()["faults"]["timeline"]
    assert tl["rewinds"] == 0 and 0.1 <= tl["max_delay_s"] <= 0.3  # images 1 s apart, latency < 0.3 s


def test_every_fault_reaches_the_estimator_in_closed_loop(tracking_functions):
    r = _run(tracking_functions, "all", 30.0)
    s = r.summary()
    log, tl = s["faults"]["estimator_log"], s["faults"]["timeline"]
    assert log["rejected_nonfinite"] > 0  # NaN/inf coordinates dropped
    assert log["rejected_range"] > 0  # false detections beyond the tip (arc length > L)
    assert log["rejected_gate"] > 0  # outlier bursts and points above the surface gated
    assert tl["rewinds"] > 0  # latency
    # dropouts: 5 s every 8 s, the first at 8 s, so about 5 / 8 of the run after 8 s has frames without points
    t = r.series["times_s"]
    in_dropout = np.mean([(x >= 8.0 and x % 8.0 < 5.0) for x in t])
    assert in_dropout > 0.25
    # the loop goes on safely: within the robot's limits, no crash, finite estimates, and an end the run
    # defines (with every fault at once the estimate's jumps can hold the controller at the stretch bound:
    # then it ends as unreachable with the robot brought to rest, which is the safe outcome)
    assert s["limits_respected"] and s["nonfinite_commands"] == 0
    assert np.all(np.isfinite(r.series["estimated_offsets_m"]))
    assert r.end_reason == "target depth reached" or (r.end_reason == unreachable_reason(BASE.max_stretch_m)
                                                      # at rest: ruckig ends a stop within ~1e-16 of zero
                                                      and np.abs(r.series["base_velocity"][-1]).max() < 1e-12)


def test_faulty_closed_loop_runs_are_deterministic(tracking_functions):
    a, b = (_run(tracking_functions, "all", 1.0) for _ in range(2))
    for key in ("true_tips_m", "model_tips_m", "command", "estimated_offsets_m"):
        np.testing.assert_array_equal(a.series[key], b.series[key])


def test_faults_draw_from_their_own_stream(tracking_functions, clean):
    """The faults corrupt what the estimator receives and draw from their own random stream: the phantom's
    motion and the cameras' noise of a seed are the same with and without them."""
    r = _run(tracking_functions, "all", 30.0)
    n = min(len(r.series["times_s"]), len(clean.series["times_s"]))
    np.testing.assert_array_equal(r.series["true_offsets_m"][:n], clean.series["true_offsets_m"][:n])
    # the first period is filmed before any command differs: the same measured tip to the bit
    np.testing.assert_array_equal(r.series["measured_tips_m"][0], clean.series["measured_tips_m"][0])
