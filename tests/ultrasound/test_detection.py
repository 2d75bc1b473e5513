"""Needle detection in simulated volumes against the needle placed there, the region, and the tracker's gate."""

import numpy as np
import pytest

from mpc_needle.errors import ParameterError
from mpc_needle.sim.ultrasound_settings import DistractorSettings
from mpc_needle.ultrasound.detection import DetectorSettings, detect_needle
from mpc_needle.ultrasound.region import search_tube
from mpc_needle.ultrasound.tracker import TrackerSettings, VolumeTracker
from tests.ultrasound.helpers import SURFACE, StraightNeedle, probe

L = 0.126


def _prediction(needle: StraightNeedle, shift=(3e-4, -2e-4, 1e-4), sigma: float = 3e-4):
    """The needle from 1 cm above the surface to the tip every 2 mm, shifted, with an isotropic covariance."""
    arcs = np.append(np.arange(L - needle.model.state.inserted_length_m - 0.01, L, 2e-3), L)
    return needle.points(arcs) + np.asarray(shift), np.tile(np.eye(3) * sigma ** 2, (len(arcs), 1, 1))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_needle_is_found_where_it_is_in_the_region_and_in_the_whole_volume(seed):
    """No distractors: both searches find the tip within 0.5 mm (the detector's target median, at 0.5 mm voxels)
    and the points on the needle within 0.3 mm across it."""
    rng = np.random.default_rng(seed)
    tip = np.array([rng.uniform(-3e-3, 3e-3), rng.uniform(-5e-3, 5e-3), rng.uniform(0.06, 0.09)])
    needle = StraightNeedle(tip, inserted_m=tip[2])
    vol = probe(seed=seed).volume_at(0.0, needle)
    mean, cov = _prediction(needle)
    tube = search_tube(vol, mean, cov, margin_m=2e-3)
    for det in (detect_needle(vol, L, mean[-1] - mean[0], tube), detect_needle(vol, L, [0, 0, 1])):
        assert det.found
        assert np.linalg.norm(det.tip_m - tip) < 5e-4
        across = det.points_m - needle.points(det.arc_lengths_m)
        across -= np.outer(across @ needle.direction, needle.direction)
        assert np.max(np.linalg.norm(across, axis=1)) < 3e-4
        np.testing.assert_allclose(det.arc_lengths_m[0], L, atol=1e-12)
        assert np.all(np.diff(det.arc_lengths_m) < 0)  # tip first
        assert np.all(np.linalg.eigvalsh(det.covariances_m2) > 0)  # positive definite
    assert tube.fraction < 0.05  # the region is a small part of the volume


def test_region_holds_its_centreline_and_nothing_farther_than_its_radius():
    needle = StraightNeedle([0.0, 0.0, 0.07], inserted_m=0.07)
    vol = probe().volume_at(0.0, needle)
    mean, cov = _prediction(needle, shift=(0, 0, 0), sigma=5e-4)
    tube = search_tube(vol, mean, cov, k_sigma=3.0, margin_m=1e-3)
    k, j, i = (np.arange(s.start, s.stop) for s in tube.box)
    K, J, Ii = np.meshgrid(k, j, i, indexing="ij")
    pts = vol.world(np.stack([Ii, J, K], -1).reshape(-1, 3))
    d_axis = np.linalg.norm(pts[:, :2] - mean[-1, :2], axis=1)  # distance from the (straight, along z) needle
    inside = tube.mask.ravel()
    radius = 3 * 5e-4 + 1e-3
    assert np.all(d_axis[inside] <= radius + 1e-9)
    along = (pts[:, 2] > 0.0) & (pts[:, 2] < 0.07)
    assert np.all(inside[along & (d_axis < radius - 1e-9)])


def test_bad_detector_settings_and_inputs_name_the_field():
    with pytest.raises(ParameterError, match="candidate_db"):
        DetectorSettings(candidate_db=-1.0)
    vol = probe().volume_at(0.0, StraightNeedle([0, 0, 0.05], inserted_m=0.05))
    with pytest.raises(ParameterError, match="axis"):
        detect_needle(vol, L, [0.0, 0.0, 0.0])
    with pytest.raises(ParameterError, match="prediction"):
        search_tube(vol, np.zeros((1, 3)), np.zeros((1, 3, 3)))


def test_the_tracker_waits_for_the_needle_and_gates_a_tip_the_prediction_rules_out():
    needle = StraightNeedle([0.0, 0.0, 0.06], inserted_m=0.06)
    vol = probe(distractors=DistractorSettings(vessels=0, interfaces=0, lines=0)).volume_at(0.0, needle)
    tracker = VolumeTracker(TrackerSettings(), L, [0, 0, 1], *SURFACE, np.random.default_rng(0))
    short = StraightNeedle([0.0, 0.0, 0.005], inserted_m=0.005)
    # the predicted needle's length below the surface, to the crossing (its points are 2 mm apart, from 1 cm
    # above the surface)
    assert tracker.inside_m(_prediction(short, shift=(0, 0, 0))[0]) == pytest.approx(0.005, abs=1e-12)
    step = tracker.track(vol, _prediction(short))  # the model has 5 mm in the tissue: not searched yet
    assert not step.searched and not step.detection.found
    step = tracker.track(vol, _prediction(needle))
    assert step.searched and step.detection.found and not step.gated
    # a prediction 6 mm off across the needle, 0.3 mm sure of itself: the region (3σ + 2 mm) still reaches the
    # needle's echo at its edge or not; whatever is found there is 6 mm from the prediction and fails the gate
    step = tracker.track(vol, _prediction(needle, shift=(0.0, 6e-3, 0.0)))
    assert not step.detection.found
    assert tracker.misses == 1 and tracker.margin_m == pytest.approx(2 * TrackerSettings().margin_m)
