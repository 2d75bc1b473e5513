"""The search region from the estimator's prediction contains the true needle when the filter is consistent, and
the estimator's point distribution is the unscented transform it claims to be."""

import numpy as np
import pytest

from mpc_needle.errors import ParameterError
from mpc_needle.estimation.settings import EstimatorSettings
from mpc_needle.estimation.ukf import TissueMotionEstimator
from mpc_needle.vision.camera import default_rig
from mpc_needle.vision.needle_detector import SearchBand
from mpc_needle.vision.search_region import search_band

from ..estimation.helpers import inserted_model

RIG = default_rig()


@pytest.fixture(scope="module")
def predicted(chiba, gelatin, chiba_functions):
    """A 6 cm insertion, a filter whose translation estimate is (0.4, -0.3) mm with σ = 0.6 and 0.9 mm, and the
    needle from 1 cm above the surface to the tip every 2 mm."""
    from mpc_needle import NeedleModel
    model, _ = inserted_model(lambda: NeedleModel(chiba, gelatin, functions=chiba_functions), "0.06")
    est = TissueMotionEstimator(model, EstimatorSettings())
    x = np.array([4e-4, -3e-4])
    P = np.array([[0.6e-3 ** 2, 0.2e-6], [0.2e-6, 0.9e-3 ** 2]])
    est.set_state(x, P)
    L = model.needle.length_m
    arcs = np.r_[np.arange(L - 0.07, L, 2e-3), L]
    return model, est, x, P, arcs


def test_point_distribution_is_the_linearised_propagation_of_P(predicted):
    """Against G P Gᵀ, G the points' sensitivity to the translation by central differences (h = 10 µm): the map
    is nearly linear over the ±1 mm the sigma points span, so the unscented and the linearised covariances agree
    to 2 % of the largest entry (measured 0.1 %); the mean to 2 µm.  The sensitivity is not 1 everywhere: the
    points above the surface barely follow the tissue (the needle is clamped at the base)."""
    model, est, x, P, arcs = predicted
    mean, cov = est.point_distribution(arcs)
    at = lambda off: model.points_for_offsets(arcs, np.r_[off, 0.0][None, :])[0]  # noqa: E731
    np.testing.assert_allclose(mean, at(x), rtol=0, atol=2e-6)
    h = 1e-5
    G = np.stack([(at(x + h * e) - at(x - h * e)) / (2 * h) for e in np.eye(2)], axis=2)  # (k, 3, 2)
    ref = G @ P @ np.transpose(G, (0, 2, 1))
    assert G[-1, 1, 1] > 0.9 and G[0, 1, 1] < 0.5  # the tip follows the tissue; the shaft above it hardly
    np.testing.assert_allclose(cov, ref, rtol=0, atol=0.02 * np.abs(ref).max())
    # looking ahead adds the random walk's variance for that time: q dt / dt_filter per axis
    _, later = est.point_distribution(arcs, ahead_s=0.5)
    q = EstimatorSettings().process_variance_m2 * 0.5 / est.dt
    grown = G @ (P + q * np.eye(2)) @ np.transpose(G, (0, 2, 1))
    np.testing.assert_allclose(later, grown, rtol=0, atol=0.02 * np.abs(grown).max())
    with pytest.raises(ParameterError, match="ahead_s"):
        est.point_distribution(arcs, ahead_s=-1.0)


@pytest.mark.parametrize("camera", ["front", "side"])
def test_the_region_holds_the_true_needle_in_997_of_1000_consistent_frames(predicted, camera):
    """True translations drawn from the filter's own N(x, P) (a consistent filter, by construction): the whole true
    needle, every point from 1 cm above the surface to the tip, lies in the 3σ region in at least 99.7 % of 3000
    frames.  Without the margin the 3σ band alone would miss 0.27 % of draws along its worst direction; the 4 px
    margin (1 mm) for the needle's width makes misses rarer still (measured: none)."""
    model, est, x, P, arcs = predicted
    cam = getattr(RIG, camera)
    band = search_band(cam, *est.point_distribution(arcs))
    rng = np.random.default_rng(7)
    offsets = rng.multivariate_normal(x, P, 3000)
    inside = 0
    for off in offsets:
        uv = cam.project(model.points_for_offsets(arcs, np.r_[off, 0.0][None, :])[0])
        inside += bool(np.all(band.contains(uv[:, 0], uv[:, 1])))
    assert inside / len(offsets) >= 0.997
    # and it is a region, not the image: a few percent of the image's pixels (measured 2.6 %)
    assert band.area_px(cam.width_px, cam.height_px) < 0.06 * cam.width_px * cam.height_px


def test_a_region_three_times_too_narrow_misses_the_needle_often(predicted):
    """The check above can fail: with P / 9 in the prediction (the filter overconfident by 3x) the region misses
    the true needle in far more than 0.3 % of frames."""
    model, est, x, P, arcs = predicted
    mean, cov = est.point_distribution(arcs)
    band = search_band(RIG.side, mean, cov / 9.0, margin_px=0.0)
    rng = np.random.default_rng(7)
    missed = 0
    for off in rng.multivariate_normal(x, P, 1000):
        uv = RIG.side.project(model.points_for_offsets(arcs, np.r_[off, 0.0][None, :])[0])
        missed += not np.all(band.contains(uv[:, 0], uv[:, 1]))
    assert missed > 100  # a 1σ band: about a third of the draws fall outside along the worst direction


def test_band_errors_name_the_field():
    with pytest.raises(ParameterError, match="u_px"):
        SearchBand([3.0, 2.0], [1.0, 1.0], [1.0, 1.0])
    with pytest.raises(ParameterError, match="search band"):
        SearchBand([1.0], [1.0], [1.0])
    with pytest.raises(ParameterError, match="prediction"):
        search_band(RIG.front, np.zeros((1, 3)), np.zeros((1, 3, 3)))


def test_an_epipolar_match_against_a_single_point_finds_nothing():
    """A centreline of fewer than two points (a needle barely in view) has no segment an epipolar line can cross:
    nothing is matched, and the frame is rejected, not a crash (found in the scenario suite, lateral-8mm seed 218)."""
    from mpc_needle.vision.stereo_needle import _epipolar_match

    E = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    a = np.array([[0.1, 0.2], [0.3, 0.1]])
    for b in (np.zeros((0, 2)), np.array([[0.2, 0.2]])):
        pts, found = _epipolar_match(E, a, b)
        assert pts.shape == (2, 2) and not found.any()
    pts, found = _epipolar_match(E, a, np.array([[-1.0, -1.0], [1.0, 1.0]]))  # a segment: both lines cross it
    assert found.all()
