"""The simulated lab calibration against the true cameras, triangulation against exact projections, and the
triangulation covariance against Monte Carlo."""

import numpy as np
import pytest

from mpc_needle.errors import ParameterError
from mpc_needle.sim.lab_calibration import LabCalibrationSettings, lab_calibration
from mpc_needle.vision.calibration import Chessboard
from mpc_needle.vision.camera import default_rig
from mpc_needle.vision.triangulation import triangulate, triangulation_covariance

RIG = default_rig()
#: The needle's workspace: laterally ±1 cm, from 4 cm above the surface to 10.5 cm deep, m.
_rng = np.random.default_rng(11)
WORKSPACE = np.column_stack([_rng.uniform(-0.01, 0.01, 400), _rng.uniform(-0.01, 0.01, 400),
                             _rng.uniform(-0.04, 0.105, 400)])


@pytest.fixture(scope="module")
def calibration():
    """Seed 0's lab calibration (rendered boards, OpenCV calibration; about 15 s, then cached)."""
    return lab_calibration(RIG, 0)


def test_calibration_recovers_the_true_intrinsics_within_one_percent(calibration):
    assert calibration.rms_px < 0.3  # corner noise of 2 grey levels and 0.7 px blur: measured 0.11 px
    for true, cal in zip(RIG.cameras, calibration.rig.cameras):
        f_true, f_cal = np.diag(true.K)[:2], np.diag(cal.K)[:2]
        # the bound: 1 % on each focal length (measured at most 0.15 %)
        np.testing.assert_allclose(f_cal, f_true, rtol=0.01)
        # the principal point within 1 % of the focal length, i.e. 16 px (measured at most 2.4 px)
        np.testing.assert_allclose(cal.K[:2, 2], true.K[:2, 2], rtol=0, atol=0.01 * f_true.mean())


def test_cached_calibration_is_the_same_rig(calibration):
    again = lab_calibration(RIG, 0)
    assert again.views_used == (0, 0, 0)  # read from the cache, not recalibrated
    for a, b in zip(calibration.rig.cameras, again.rig.cameras):
        for name in ("K", "dist", "R", "t"):
            np.testing.assert_allclose(getattr(a, name), getattr(b, name), rtol=0, atol=1e-15)
    assert again.rms_px == calibration.rms_px


def test_true_rig_triangulates_exact_projections_exactly():
    X = triangulate(RIG, RIG.front.project(WORKSPACE), RIG.side.project(WORKSPACE))
    # undistortion is iterative (1e-13 in normalised coordinates, measured), times 0.4 m: 1e-12 m allowed
    np.testing.assert_allclose(X, WORKSPACE, rtol=0, atol=1e-12)


def test_calibrated_rig_triangulates_noise_free_points_within_0_05_mm(calibration):
    """The pixels of exact projections through the true cameras, triangulated with the calibrated ones: what the
    calibration's own errors cost a noise-free tracker (measured: median 0.025, max 0.044 mm over the workspace)."""
    X = triangulate(calibration.rig, RIG.front.project(WORKSPACE), RIG.side.project(WORKSPACE))
    assert np.linalg.norm(X - WORKSPACE, axis=1).max() < 5e-5


def test_triangulation_covariance_is_the_monte_carlo_one():
    """Pixels with isotropic noise σ = 0.5 px: 4000 draws at three points; the sample covariance's diagonal
    within 10 % (its relative standard error is √(2/n) = 2.2 %, so 4.5 σ), the off-diagonal within 0.1 of the
    diagonal's scale."""
    rng = np.random.default_rng(3)
    sigma = 0.5
    for X in WORKSPACE[:3]:
        a, b = RIG.front.project(X), RIG.side.project(X)
        n = 4000
        draws = triangulate(RIG, a + rng.normal(0, sigma, (n, 2)), b + rng.normal(0, sigma, (n, 2)))
        C = np.cov(draws.T)
        P = triangulation_covariance(RIG, X, sigma)[0]
        np.testing.assert_allclose(np.diag(C), np.diag(P), rtol=0.1)
        scale = np.sqrt(np.outer(np.diag(P), np.diag(P)))
        assert np.all(np.abs(C - P) <= 0.1 * scale)
        # orthogonal views, 0.25 mm per pixel: x and y each from one view, z from both (1/√2)
        np.testing.assert_allclose(np.sqrt(np.diag(P)), sigma * 2.5e-4 * np.array([1, 1, 2 ** -0.5]), rtol=0.05)


def test_bad_board_and_settings_name_the_field():
    with pytest.raises(ParameterError, match="inner_corners"):
        Chessboard((8, 6))
    with pytest.raises(ParameterError, match="square_m"):
        Chessboard((9, 6), 0.5)
    with pytest.raises(ParameterError, match="pair_views"):
        LabCalibrationSettings(pair_views=2)
