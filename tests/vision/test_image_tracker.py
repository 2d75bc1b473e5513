"""The image pipeline on rendered frames of the phantom: the tracked tip and points against the plant's truth,
the search region against the full frame, and the fallback when the prediction is wrong.

The frames are rendered with the true cameras from the plant's needle; the tracker sees only the images and the
lab calibration (seed 0).  References: the plant's true tip and its points at the tracked arc lengths.
"""

import numpy as np
import pytest

from mpc_needle.errors import ParameterError
from mpc_needle.sim.lab_calibration import lab_calibration
from mpc_needle.sim.phantom import Phantom, PhantomSettings
from mpc_needle.sim.renderer import GelRenderer, RenderSettings
from mpc_needle.vision.camera import default_rig
from mpc_needle.vision.image_tracker import ImageTracker
from mpc_needle.vision.needle_detector import detect_full_frame

RIG = default_rig()
DEPTHS_M = (0.02, 0.05, 0.08, 0.10)


@pytest.fixture(scope="module")
def frames(tracking_functions):
    """(plant state, rendered front and side images, truth) at four depths of a straight insertion, seed 3."""
    plant = Phantom(PhantomSettings(motion="manual", duration_s=20.0), seed=3, functions=tracking_functions[1])
    p0, R = plant.initial_pose()
    L = plant.needle.length_m
    renderer = GelRenderer(RIG, 0)
    out = []
    for depth in DEPTHS_M:
        plant.step(depth / 5e-3, p0 + depth * R[:, 2], R)
        s = np.linspace(0.0, L, int(round(L / 5e-4)) + 1)
        front, side = renderer.render(plant.model.points(s), plant.needle.outer_diameter_m)
        out.append((depth, front, side, plant.model.state.tip.copy(), plant.model.snapshot()))
    return plant, out


@pytest.fixture(scope="module")
def tracker(frames):
    plant, _ = frames
    rig = lab_calibration(RIG, 0).rig
    return ImageTracker(rig, plant.needle.length_m, plant.model.surface_point, plant.model.surface_normal)


def _truth(plant, snapshot, arcs):
    plant.model.restore(snapshot)
    return plant.model.points(arcs)


def test_full_frame_tracking_matches_the_plant(frames, tracker):
    """Without a prediction.  Tip within 0.3 mm (the issue's median target; measured 0.07-0.15 mm).  Points
    within 0.2 mm of the plant's needle laterally, and within 0.4 mm of the plant's points at the same arc length:
    the plant's spline parameter is the axial coordinate of a small-deflection beam, so its curve is longer than
    its parameter by ½∫w'² (0.2 % for a 7 mm deflection), which a tracker measuring along the curve sees as an
    arc-length shift growing from the tip (measured up to 0.29 mm at 10 cm)."""
    plant, shots = frames
    for depth, front, side, tip, snap in shots:
        res = tracker.track(front, side)
        n = res.needle
        assert res.fallbacks == 0 and res.searched_fraction == 1.0
        assert np.linalg.norm(n.tip_m - tip) < 3e-4, depth
        # every 5 mm from the tip to the entry: the tracked insertion is the depth to within the tip's error, so a
        # depth that is a multiple of 5 mm may lose its last point
        assert len(n.points_m) in (round(depth / 5e-3), round(depth / 5e-3) + 1)
        np.testing.assert_allclose(n.arc_lengths_m, plant.needle.length_m - 5e-3 * np.arange(len(n.points_m)),
                                   rtol=0, atol=1e-15)
        truth = _truth(plant, snap, n.arc_lengths_m)
        assert np.linalg.norm(n.points_m - truth, axis=1).max() < 4e-4, depth
        dense = _truth(plant, snap, np.linspace(0.0, plant.needle.length_m, 25201))
        lateral = np.min(np.linalg.norm(n.points_m[:, None, :] - dense[None, :, :], axis=2), axis=1)
        assert lateral.max() < 2e-4, depth
        # the entry point: where the tracked needle meets the calibrated surface z = 0, within 0.3 mm of the
        # plant's needle there
        assert n.entry_m is not None and abs(n.entry_m[2]) < 1e-12
        assert np.min(np.linalg.norm(dense - n.entry_m, axis=1)) < 3e-4


def test_the_predicted_region_gives_the_full_frame_result_from_a_few_percent_of_the_pixels(frames, tracker):
    """A prediction 0.3 mm off with σ = 0.3 mm: the needle is found inside the region, no fallback, from under
    5 % of the pixels, and the tracked points agree with the full-frame ones to 0.05 mm: the same columns bar the
    ends, where the two searches locate the tip a fraction of a pixel apart (measured 0.026 mm, along the
    needle)."""
    plant, shots = frames
    for depth, front, side, tip, snap in shots:
        L = plant.needle.length_m
        arcs = np.r_[np.arange(L - depth - 0.01, L, 2e-3), L]
        pred = _truth(plant, snap, arcs) + [3e-4, -2e-4, 1e-4]
        res = tracker.track(front, side, (pred, np.tile(np.eye(3) * 9e-8, (len(arcs), 1, 1))))
        full = tracker.track(front, side)
        assert res.fallbacks == 0 and res.searched_fraction < 0.05, depth
        assert np.abs(res.needle.points_m - full.needle.points_m).max() < 5e-5, depth


def test_a_wrong_prediction_falls_back_to_the_full_frame_and_still_tracks(frames, tracker):
    """The prediction 8 mm off sideways with σ = 0.3 mm: the region misses the needle in both views, the
    tracker says so (two fallbacks) and finds it in the full frames."""
    plant, shots = frames
    depth, front, side, tip, snap = shots[-1]
    L = plant.needle.length_m
    arcs = np.r_[np.arange(L - depth - 0.01, L, 2e-3), L]
    pred = _truth(plant, snap, arcs) + [8e-3, 8e-3, 0.0]
    res = tracker.track(front, side, (pred, np.tile(np.eye(3) * 9e-8, (len(arcs), 1, 1))))
    assert res.fallbacks == 2
    assert np.linalg.norm(res.needle.tip_m - tip) < 3e-4


def test_an_image_without_a_needle_is_not_tracked():
    renderer = GelRenderer(RIG, 0)
    # a needle entirely outside the view (20 cm to the side): nothing to find
    pts = np.column_stack([np.zeros(50), np.full(50, 0.2), np.linspace(-0.1, 0.02, 50)])
    front, _ = renderer.render(pts, 7e-4)
    assert detect_full_frame(front) is None


def test_rendering_is_reproducible_and_settings_are_checked():
    pts = np.column_stack([np.zeros(50), np.zeros(50), np.linspace(-0.1, 0.02, 50)])
    a = GelRenderer(RIG, 4).render(pts, 7e-4)
    b = GelRenderer(RIG, 4).render(pts, 7e-4)
    assert all(np.array_equal(x, y) for x, y in zip(a, b))
    c = GelRenderer(RIG, 5).render(pts, 7e-4)
    assert not np.array_equal(a[0], c[0])
    with pytest.raises(ParameterError, match="blur_px"):
        RenderSettings(blur_px=0.0)
    with pytest.raises(ParameterError, match="diameter_m"):
        GelRenderer(RIG, 4).render(pts, 0.5)


def test_a_needle_tilted_beyond_60_degrees_is_undrawable_and_says_so():
    """The renderer draws the needle's image as v(u), within 60° of the image columns: a straight needle 3 cm long
    tilted 70° from the insertion axis toward y (the front camera sees it 70° from its columns: slope tan 70° =
    2.75) raises UndrawableNeedle, a ParameterError naming the needle points, which the pipeline tells from bad
    input; the same needle at 50° is drawn."""
    from mpc_needle.sim.renderer import UndrawableNeedle

    def needle(deg: float) -> np.ndarray:
        t = np.radians(deg)
        return np.array([0.0, -0.01, 0.0]) + np.linspace(0.0, 0.03, 60)[:, None] * np.array([0.0, np.sin(t),
                                                                                               np.cos(t)])

    with pytest.raises(UndrawableNeedle, match="needle points"):
        GelRenderer(RIG, 0).render(needle(70.0), 7e-4)
    assert issubclass(UndrawableNeedle, ParameterError)
    front, side = GelRenderer(RIG, 0).render(needle(50.0), 7e-4)
    assert front.shape == (RIG.front.height_px, RIG.front.width_px)
