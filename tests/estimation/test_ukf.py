"""Unscented Kalman filter on the tissue translation (paper eqs. 9-13)."""

import numpy as np
import pytest

from mpc_needle import run_steps
from mpc_needle.errors import ParameterError
from mpc_needle.estimation.settings import EstimatorSettings
from mpc_needle.estimation.ukf import TissueMotionEstimator

SIGMA = 2.5e-4


def _setup(make_chiba, offset):
    """Estimator model and a 'truth' model (same needle) whose cut path is translated by ``offset``."""
    est_model = make_chiba()
    run_steps(est_model, "insert:0.06")
    truth = np.asarray(offset, float)
    arcs_all = est_model.state.free_length_m + np.arange(0.0, est_model.state.inserted_length_m + 1e-9, 5e-3)[::-1]
    arcs_all = np.sort(np.r_[est_model.needle.length_m, arcs_all[arcs_all < est_model.needle.length_m - 1e-9]])
    true_pts = est_model.points_at(arcs_all, tissue_offset=truth)
    return est_model, true_pts, arcs_all


def test_converges_to_constant_offset_and_more_points_help(make_chiba):
    offset = [1.5e-3, -1.0e-3, 0.0]
    errors = {}
    for k in (2, 12):
        model, true_pts, arcs = _setup(make_chiba, offset)
        est = TissueMotionEstimator(model, EstimatorSettings(initial_std_m=3e-3))
        rng = np.random.default_rng(5)
        errs = []
        for _ in range(60):
            sel = np.arange(len(arcs))[-k:]
            noisy = true_pts[sel] + rng.normal(0, SIGMA, (len(sel), 3))
            est.step(noisy, arcs[sel])
            errs.append(np.linalg.norm(est.offset[:2] - np.array(offset[:2])))
        errors[k] = float(np.mean(errs[-20:]))
    # with 12 points the estimate sits well within the 0.25 mm measurement noise, and
    # more points give a smaller error (the sensitivity of the points to x adds up)
    assert errors[12] < 1e-4
    assert errors[12] < errors[2]


def test_variable_number_of_points_and_predict_only(make_chiba):
    offset = [1e-3, 5e-4, 0.0]
    model, true_pts, arcs = _setup(make_chiba, offset)
    est = TissueMotionEstimator(model)
    rng = np.random.default_rng(0)
    for frame in range(60):
        k = frame % 5  # 0..4 points, different arc lengths every frame
        sel = rng.choice(len(arcs), size=k, replace=False)
        rep = est.step(true_pts[sel] + rng.normal(0, SIGMA, (k, 3)), arcs[sel])
        assert rep.used == k
    # consistent with the filter's own uncertainty (3 sigma), and below the 0.25 mm point noise
    err = np.linalg.norm(est.offset[:2] - offset[:2])
    assert err < 3 * np.sqrt(np.trace(est.covariance[:2, :2]))
    assert err < 2.5e-4
    P = est.covariance
    before = P.trace()
    est.step(None, None)  # predict only: the covariance grows by Q
    assert est.covariance.trace() == pytest.approx(before + 2 * est.settings.process_variance_m2, rel=1e-9)


def test_nan_and_outliers_rejected(make_chiba):
    offset = [5e-4, 0.0, 0.0]
    model, true_pts, arcs = _setup(make_chiba, offset)
    est = TissueMotionEstimator(model)
    rng = np.random.default_rng(2)
    for _ in range(30):
        est.step(true_pts + rng.normal(0, SIGMA, true_pts.shape), arcs)
    good = est.offset.copy()
    pts = true_pts.copy()
    pts[0] = np.nan
    pts[3, 0] += 0.05  # 5 cm off
    rep = est.step(pts, arcs)
    assert rep.rejected_nonfinite == 1 and rep.rejected_gate == 1 and rep.used == len(arcs) - 2
    assert np.linalg.norm(est.offset - good) < 1e-4
    assert est.log.rejected_gate == 1 and est.log.rejected_nonfinite == 1


def test_covariance_stays_spd_over_10000_random_steps(make_chiba):
    """Seeded loop of predict/update steps with random point sets and noise scales."""
    model, true_pts, arcs = _setup(make_chiba, [0.0, 0.0, 0.0])
    est = TissueMotionEstimator(model, EstimatorSettings(process_variance_m2=1e-10))
    rng = np.random.default_rng(11)
    # the full filter (predict, sigma-point solves, gain, update, repair) with 0-3 random
    # points per step and noise from 0.1 to 10 times the nominal sigma
    for i in range(10_000):
        k = int(rng.integers(0, 4))
        sel = rng.choice(len(arcs), size=k, replace=False)
        est.step(true_pts[sel] + rng.normal(0, SIGMA * rng.uniform(0.1, 10), (k, 3)), arcs[sel])
        P = est.covariance
        assert np.array_equal(P, P.T)
        assert np.linalg.eigvalsh(P).min() > 0


def test_step_length_scales_the_random_walk(make_chiba):
    model, _, _ = _setup(make_chiba, [0.0, 0.0, 0.0])
    est = TissueMotionEstimator(model, dt=1 / 30)
    before = est.covariance.trace()
    est.step(None, None, dt=2 / 30)  # two frames' worth of σ_w² per axis
    assert est.covariance.trace() == pytest.approx(before + 4 * est.settings.process_variance_m2, rel=1e-9)
    with pytest.raises(ParameterError, match="dt"):
        est.step(None, None, dt=0.0)


def test_periodic_model_predicts_a_sinusoid_better_than_the_random_walk(make_chiba):
    """Truth: a 0.27 Hz, 2 mm lateral oscillation (the filter starts at 0.22 Hz); 1 Hz images
    for 40 s, then predict 0.5 s ahead at each image of the last 20 s."""
    model, _, arcs = _setup(make_chiba, [0.0, 0.0, 0.0])
    f, amp = 0.27, 2e-3
    errors = {}
    for name in ("random-walk", "periodic"):
        est = TissueMotionEstimator(model, EstimatorSettings(motion_model=name, process_variance_m2=3e-7,
                                                             frequency_hz=0.22), dt=1.0)
        rng = np.random.default_rng(1)
        errs = []
        for k in range(40):
            truth = np.array([amp * np.sin(2 * np.pi * f * k), 0.5 * amp * np.sin(2 * np.pi * f * k), 0.0])
            pts = est.model.points_at(arcs, tissue_offset=truth)
            est.step(pts + rng.normal(0, SIGMA, pts.shape), arcs)
            ahead = np.array([amp * np.sin(2 * np.pi * f * (k + 0.5)), 0.5 * amp * np.sin(2 * np.pi * f * (k + 0.5))])
            if k >= 20:
                errs.append(np.linalg.norm(est.offset_after(0.5)[:2] - ahead))
        errors[name] = float(np.mean(errs))
    # the random walk predicts "no change" (mean error ~ the motion in 0.5 s, about 2 mm here);
    # the oscillator, once locked, predicts within a fraction of that
    assert errors["periodic"] < 0.5 * errors["random-walk"]
    # the frequency is learned: from 0.22 Hz (19 % off) to within 5 % of 0.27 Hz
    assert est.ukf.x[6] / (2 * np.pi) == pytest.approx(f, rel=0.05)


def test_constant_velocity_model_extrapolates(make_chiba):
    model, _, arcs = _setup(make_chiba, [0.0, 0.0, 0.0])
    est = TissueMotionEstimator(model, EstimatorSettings(motion_model="constant-velocity"), dt=1 / 30)
    rng = np.random.default_rng(2)
    v = np.array([2e-3, -1e-3, 0.0])  # m/s
    for k in range(90):
        truth = v * k / 30
        pts = est.model.points_at(arcs, tissue_offset=truth)
        est.step(pts + rng.normal(0, SIGMA, pts.shape), arcs)
    # after 3 s the velocity is known to a fraction of itself: 1 s ahead lands within 1 mm
    assert np.linalg.norm(est.offset_after(1.0)[:2] - (v * (89 / 30 + 1.0))[:2]) < 1e-3
    assert np.linalg.norm(est.ukf.x[2:] - v[:2]) < 0.5 * np.linalg.norm(v)


def test_fast_motion_bypasses_the_gate_instead_of_locking_out(make_chiba):
    offset = np.zeros(3)
    model, _, arcs = _setup(make_chiba, offset)
    est = TissueMotionEstimator(model)
    rng = np.random.default_rng(4)
    for _ in range(20):
        pts = model.points_at(arcs, tissue_offset=offset)
        est.step(pts + rng.normal(0, SIGMA, pts.shape), arcs)
    jump = np.array([4e-3, 0.0, 0.0])  # 4 mm in one frame: every point is far beyond the gate
    reports = []
    for _ in range(30):
        pts = est.model.points_at(arcs, tissue_offset=jump)
        reports.append(est.step(pts + rng.normal(0, SIGMA, pts.shape), arcs))
    assert reports[0].gate_bypassed
    assert any("gate bypassed" in r for r in est.log.repairs)
    # followed within the measurement noise after a second at 30 Hz
    assert np.linalg.norm(est.offset - jump) < 2.5e-4


def test_non_finite_state_is_recovered_not_raised(make_chiba):
    model, true_pts, arcs = _setup(make_chiba, [0.0, 0.0, 0.0])
    est = TissueMotionEstimator(model)
    est.ukf.x = np.array([np.nan, 0.0])
    est.ukf.P = np.full((2, 2), np.inf)
    rep = est.step(true_pts, arcs)
    assert rep.repaired and np.all(np.isfinite(est.offset))
    assert any("non-finite state" in r for r in est.log.repairs)
    assert np.linalg.norm(est.offset) < 1e-3
