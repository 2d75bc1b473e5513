"""The UKF under injected faults: dropouts, outlier bursts, NaN/inf coordinates, false detections,
near-singular covariances, a failed square root, and its bounded log (issue 6)."""

import math

import numpy as np
import pytest

from mpc_needle.estimation.settings import EstimatorSettings
from mpc_needle.estimation.ukf import LOG_MESSAGES, TissueMotionEstimator

from .helpers import SIGMA, inserted_model, noisy_frame


def _spd(P):
    return np.allclose(P, P.T, rtol=0, atol=0) and np.all(np.linalg.eigvalsh(P) > 0)


def test_five_second_dropout_predicts_then_recovers(make_chiba):
    model, arcs = inserted_model(make_chiba)
    est = TissueMotionEstimator(model)
    rng = np.random.default_rng(1)
    for _ in range(60):
        est.step(noisy_frame(model, arcs, [0, 0, 0], rng), arcs)
    std_before = math.sqrt(np.max(np.linalg.eigvalsh(est.offset_covariance())))
    for _ in range(150):  # 5 s without a point, while the tissue moves by 2 mm
        rep = est.step(np.zeros((0, 3)), np.zeros(0))
        assert rep.used == 0 and _spd(est.P)
    std_after = math.sqrt(np.max(np.linalg.eigvalsh(est.offset_covariance())))
    # the random walk's variance grows by 150 sigma_w^2: std from ~0.05 mm to ~1.2 mm
    assert std_after > 10 * std_before
    moved = np.array([2e-3, -1e-3, 0.0])
    errs = []
    for _ in range(30):
        est.step(noisy_frame(model, arcs, moved, rng), arcs)
        errs.append(np.linalg.norm(est.offset[:2] - moved[:2]))
    # the first frame after the dropout is within the widened gate and pulls the estimate
    # most of the way; after 1 s it is within the 0.25 mm measurement noise
    assert errs[0] < 0.5e-3 and errs[-1] < SIGMA
    assert est.log.rejected_gate == 0 and est.log.repair_count == 0


@pytest.mark.parametrize("depth", ["0.06", "0.006"])  # 13 points, and 2 points (early insertion)
def test_outlier_bursts_are_gated_not_followed(make_chiba, depth):
    model, arcs = inserted_model(make_chiba, depth)
    clean = TissueMotionEstimator(model, EstimatorSettings())
    model2, _ = inserted_model(make_chiba, depth)
    faulty = TissueMotionEstimator(model2, EstimatorSettings())
    rng, bad = np.random.default_rng(2), np.random.default_rng(7)
    offset = np.array([1e-3, 0.5e-3, 0.0])
    worst_clean = worst = 0.0
    gated = 0
    for k in range(150):
        pts = noisy_frame(model, arcs, offset, rng)
        clean.step(pts, arcs)
        if 30 <= k < 90:  # a 2 s burst: 20 % of the points (at least one) displaced by 1-5 cm
            pts = pts.copy()
            sel = bad.random(len(pts)) < 0.2
            sel[bad.integers(len(pts))] = True
            d = bad.normal(size=(int(sel.sum()), 3))
            pts[sel] += d / np.linalg.norm(d, axis=1)[:, None] * bad.uniform(0.01, 0.05, (int(sel.sum()), 1))
        rep = faulty.step(pts, arcs)
        gated += rep.rejected_gate
        assert not rep.gate_bypassed
        if k >= 30:
            worst = max(worst, float(np.linalg.norm(faulty.offset[:2] - offset[:2])))
            worst_clean = max(worst_clean, float(np.linalg.norm(clean.offset[:2] - offset[:2])))
    # every outlier (1-5 cm) is gated (60 burst frames, at least one each), so the
    # faulty filter stays at the clean one's sub-millimetre level: its worst error is
    # under 2 sigma_n and under 1.5 x the clean filter's (dropping a fifth of the points
    # raises the estimate's std by 1/sqrt(0.8) = 1.12; the max over 120 frames varies more)
    assert gated >= 60
    assert worst < 2 * SIGMA and worst < 1.5 * worst_clean, (worst, worst_clean)


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_coordinates_are_dropped(make_chiba, bad):
    model, arcs = inserted_model(make_chiba)
    est = TissueMotionEstimator(model)
    pts = noisy_frame(model, arcs, [0, 0, 0], np.random.default_rng(0))
    pts[3, 1] = bad
    rep = est.step(pts, arcs)
    assert rep.rejected_nonfinite == 1 and rep.used == len(arcs) - 1
    assert np.all(np.isfinite(est.offset)) and _spd(est.P)


def test_points_beyond_the_tip_and_outside_the_tissue_are_rejected(make_chiba):
    model, arcs = inserted_model(make_chiba)
    est = TissueMotionEstimator(model)
    rng = np.random.default_rng(3)
    for _ in range(30):
        est.step(noisy_frame(model, arcs, [0, 0, 0], rng), arcs)
    pts = noisy_frame(model, arcs, [0, 0, 0], rng)
    L = model.needle.length_m
    tip_dir = model.state.tip_direction
    beyond = pts[0] + 5e-3 * tip_dir  # reported 5 mm beyond the tip
    air = pts[-1] - 0.015 * model.surface_normal  # a point of the inserted part reported 15 mm in the air
    pts2 = np.vstack([pts, beyond, air])
    arcs2 = np.r_[arcs, L + 5e-3, arcs[-1]]
    x0, P0 = est.state()
    est.step(pts, arcs)
    clean = est.offset
    est.set_state(x0, P0)
    rep = est.step(pts2, arcs2)
    assert rep.rejected_range == 1 and rep.rejected_gate == 1 and rep.used == len(arcs)
    # the two false detections change nothing: the same update as without them, to round-off
    assert np.allclose(est.offset, clean, rtol=0, atol=1e-12)


def test_near_singular_innovation_covariance_is_regularised(make_chiba):
    model, arcs = inserted_model(make_chiba)
    # sigma_n = 1 nm against a 1 mm prior: cond(S) ~ 1e12, and duplicated points make
    # H P H^T rank 2 in 3k dimensions
    est = TissueMotionEstimator(model, EstimatorSettings(measurement_std_m=1e-9))
    pts = model.points_at(arcs, tissue_offset=np.array([5e-4, 0.0, 0.0]))
    dup_pts, dup_arcs = np.vstack([pts, pts]), np.r_[arcs, arcs]
    rep = est.step(dup_pts, dup_arcs)
    assert rep.regularised and est.log.regularisations == 1
    assert any("near-singular" in m for m in est.log.repairs)
    assert _spd(est.P) and np.all(np.isfinite(est.offset))
    assert np.linalg.norm(est.offset[:2] - [5e-4, 0.0]) < 1e-5  # noiseless data: exact to 10 um
    for _ in range(20):
        est.step(dup_pts, dup_arcs)
    assert _spd(est.P)


def test_failed_sigma_point_square_root_is_repaired_and_logged(make_chiba):
    model, arcs = inserted_model(make_chiba)
    est = TissueMotionEstimator(model)
    est.P = np.array([[1e-6, 2e-6], [2e-6, 1e-6]])  # indefinite: eigenvalues 3e-6 and -1e-6
    rep = est.step(noisy_frame(model, arcs, [0, 0, 0], np.random.default_rng(0)), arcs)
    assert any("square root failed" in m for m in est.log.repairs)
    assert est.log.repair_count >= 1 and rep.used == len(arcs)
    assert _spd(est.P) and np.all(np.isfinite(est.offset))


def test_log_keeps_counters_and_a_bounded_number_of_messages(make_chiba):
    model, arcs = inserted_model(make_chiba)
    est = TissueMotionEstimator(model)
    for _ in range(LOG_MESSAGES + 50):
        est.P = np.array([[1e-6, 2e-6], [2e-6, 1e-6]])
        est.step(np.zeros((0, 3)), np.zeros(0))
    assert est.log.repair_count >= LOG_MESSAGES + 50
    assert len(est.log.repairs) == LOG_MESSAGES
