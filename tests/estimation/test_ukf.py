"""Unscented Kalman filter on the tissue translation (paper eqs. 9-13)."""

import numpy as np
import pytest

from mpc_needle import run_steps
from mpc_needle.errors import ParameterError
from mpc_needle.estimation.settings import EstimatorSettings
from mpc_needle.estimation.ukf import TissueMotionEstimator

from .helpers import SIGMA, actual_error_covariance, follow, model_and_plant, model_error, plant_points


def _setup(make_chiba, offset):
    """Estimator model and a 'truth' model (same needle) whose cut path is translated by ``offset``."""
    est_model = make_chiba()
    run_steps(est_model, "insert:0.06")
    truth = np.asarray(offset, float)
    arcs_all = est_model.state.free_length_m + np.arange(0.0, est_model.state.inserted_length_m + 1e-9, 5e-3)[::-1]
    arcs_all = np.sort(np.r_[est_model.needle.length_m, arcs_all[arcs_all < est_model.needle.length_m - 1e-9]])
    true_pts = est_model.points_at(arcs_all, tissue_offset=truth)
    return est_model, true_pts, arcs_all


def test_converges_to_constant_offset_under_model_error_and_more_points_help(make_chiba, tracking_functions):
    """Truth from a plant that is not the filter's model (phantom discretisation, K_T 4500 vs 3202), translated
    by a constant 1.5, -1 mm; 150 frames of its k points nearest the tip with σ_n = 0.25 mm noise, k = 2 and 12.

    Model error: at zero translation the plant's points sit 0.10-0.42 mm off the model's, along y only (the
    stiffer tissue holds the bevel-side deflection differently; largest at the tip).  The filter absorbs it
    into its estimate: the least-squares projection of that mismatch onto the translation is 0.35 mm (k = 2) and
    0.28 mm (k = 12) along y, and at the 1.5 mm translation the plant also follows the tissue with a slightly
    different gain (another 0.01-0.02 mm per axis); ``model_error`` gives both together, the bias, without the
    filter.  Noise: one frame's fit has a standard error of 0.150 (k = 2) and 0.075 mm (k = 12) per axis,
    σ_n/(s̄√k) with s̄ = 1.18 and 0.96 the points' mean displacement per unit translation.
    """
    offset = np.array([1.5e-3, -1.0e-3, 0.0])
    model, plant, arcs = model_and_plant(make_chiba, tracking_functions[1])
    truth = plant_points(plant, arcs, offset)
    settings = EstimatorSettings(initial_std_m=3e-3)
    frames, kept = 150, 100
    scatter = {}
    for k in (2, 12):
        bias, se = model_error(model, truth[:k], arcs[:k], offset)
        # the error std the filter's own gains give with this noise (random walk q = 1e-8 m², a constant truth)
        std = np.sqrt([actual_error_covariance(1.0, settings.process_variance_m2, e ** 2,
                                               settings.initial_std_m ** 2, frames)[0, 0] for e in se])
        model.tissue_offset = np.zeros(3)
        model.refresh()
        est = TissueMotionEstimator(model, settings)
        rng = np.random.default_rng(5)
        errs = []
        for _ in range(frames):
            est.step(truth[:k] + rng.normal(0, SIGMA, (k, 3)), arcs[:k])
            follow(model, est)
            errs.append(est.offset[:2] - offset[:2])
        e = np.array(errs[-kept:])
        # the mean error of the last 100 frames is the bias predicted from the plant-model mismatch, within
        # the std of one frame's error (0.084 mm for k = 2, 0.056 mm for k = 12): successive errors decorrelate
        # within 2 frames (gains 0.48, 0.72), so the mean of 100 has a std below 0.2 of that -- a 5-sigma bound
        # (measured: at most 0.008 and 0.013 mm off the predicted bias, whose norm is 0.36 and 0.28 mm)
        assert np.all(np.abs(e.mean(axis=0) - bias) < std), (k, e.mean(axis=0), bias, std)
        # hence the error itself is within the model error plus the noise bound
        assert np.linalg.norm(e.mean(axis=0)) < np.linalg.norm(bias) + np.linalg.norm(std)
        # the scatter about the bias is the filter's noise: 0.7-1.5 x its predicted std (the rms of 100 frames
        # correlated over 2 has a relative spread of at most 0.13, so 0.7 is 2.4 sigma below; measured 1.0 and
        # 1.1 x).  A filter that weighs the frames wrongly (R off by the number of points: 0.59 x) is outside.
        scatter[k] = np.sqrt(np.mean((e - bias) ** 2, axis=0))
        assert np.all((0.7 * std < scatter[k]) & (scatter[k] < 1.5 * std)), (k, scatter[k], std)
    # more points, less noise in the estimate (predicted 0.056 vs 0.084 mm per axis; measured 0.062 vs 0.085)
    assert np.all(scatter[12] < scatter[2])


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


def test_periodic_model_predicts_a_sinusoid_better_than_the_random_walk(make_chiba, tracking_functions):
    """Truth: the plant (not the filter's model) translated by a 0.27 Hz oscillation of 2 mm in x and 1 mm in y
    (the filter starts at 0.22 Hz); 1 Hz images of its 13 tracked points for 40 s, and at each image of the
    last 20 s a prediction 0.5 s ahead, compared with the true translation then.

    References, from the truth and the plant-model mismatch only (``model_error``, 0.28 mm along y at these
    translations): a filter that has the motion right predicts the future translation plus its bias b(ahead);
    the random walk, whose 1 Hz gain is 0.98 (σ_w² = 3e-7 m² against a 0.074 mm standard error per image),
    predicts its present estimate x(t) + b(x(t)), so its error is the motion in 0.5 s seen through that bias.
    """
    model, plant, arcs = model_and_plant(make_chiba, tracking_functions[1])
    f, amp = 0.27, 2e-3

    def truth_at(t):
        return np.array([amp, 0.5 * amp, 0.0]) * np.sin(2 * np.pi * f * t)

    errors, expected = {}, {}
    for name in ("random-walk", "periodic"):
        model.tissue_offset = np.zeros(3)
        model.refresh()
        est = TissueMotionEstimator(model, EstimatorSettings(motion_model=name, process_variance_m2=3e-7,
                                                             frequency_hz=0.22), dt=1.0)
        rng = np.random.default_rng(1)
        errs, refs = [], []
        for k in range(40):
            pts = plant_points(plant, arcs, truth_at(k))
            est.step(pts + rng.normal(0, SIGMA, pts.shape), arcs)
            follow(model, est)
            if k >= 20:
                ahead = truth_at(k + 0.5)
                if name == "periodic":
                    bias, se = model_error(model, plant_points(plant, arcs, ahead), arcs, ahead)
                    refs.append(np.linalg.norm(bias))
                else:
                    bias, se = model_error(model, pts, arcs, truth_at(k))
                    refs.append(np.linalg.norm(truth_at(k)[:2] + bias - ahead[:2]))
                errs.append(np.linalg.norm(est.offset_after(0.5)[:2] - ahead[:2]))
        errors[name], expected[name] = float(np.mean(errs)), float(np.mean(refs))
        # each mean error is its reference (1.24 mm for the random walk, 0.28 mm for the oscillator) within
        # √2 x the 0.074 mm per-axis standard error of one image: the noise of a 2-D error whose norm is
        # averaged over 20 images (measured: 1.234 vs 1.238 mm, 0.297 vs 0.279 mm)
        assert abs(errors[name] - expected[name]) < np.sqrt(2) * se.max(), (name, errors[name], expected[name])
    # so the oscillator, once locked, predicts within a quarter of the random walk's error (0.24 here)
    assert errors["periodic"] < 0.5 * errors["random-walk"]
    # the frequency is learned from 0.22 Hz (19 % off) to within 1 % of 0.27 Hz: one image fixes the
    # oscillation's phase to SE/amplitude = 0.074/2.24 = 0.03 rad, so 20 s of images fix f to about
    # 0.03 / (2π 20 s) = 3e-4 Hz (0.1 %); measured 0.04 % off
    assert est.x[6] / (2 * np.pi) == pytest.approx(f, rel=0.01)


def test_constant_velocity_model_extrapolates(make_chiba, tracking_functions):
    """Truth: the plant (not the filter's model) translated at 2, -1 mm/s; 3 s of its 13 points at 30 Hz, then
    the translation predicted 1 s ahead, on 8 noise seeds.

    Reference: with an affine h the UKF is a linear Kalman filter on each axis's one-frame fit (standard
    error 0.074 mm).  The prediction's mean is the future translation plus the bias b(x) the plant-model
    mismatch gives the fit there (``model_error``: the plant follows the tissue with a gain 1 % off the
    model's, so the velocity is biased by 1 % too, and 0.25 mm along y); its noise is what the filter's gains
    (white acceleration 5e-5 m²/s³) make of the measurement noise when the truth does not accelerate
    (``actual_error_covariance``; 0.7 mm per axis 1 s ahead, 0.6 mm/s on the velocity -- the filter's own P
    says 2.1 mm/s, the acceleration it allows but that does not happen).
    """
    model, plant, arcs = model_and_plant(make_chiba, tracking_functions[1])
    s = EstimatorSettings(motion_model="constant-velocity")
    dt, frames, seeds = 1 / 30, 90, 8
    v = np.array([2e-3, -1e-3, 0.0])  # m/s
    t_end = (frames - 1) * dt
    future = v * (t_end + 1.0)
    bias, se = model_error(model, plant_points(plant, arcs, future), arcs, future)
    F = np.array([[1.0, dt], [0.0, 1.0]])
    Q = s.acceleration_psd_m2_s3 * np.array([[dt ** 3 / 3, dt ** 2 / 2], [dt ** 2 / 2, dt]]) + np.diag(
        [s.process_variance_m2, 0.0])
    P = [actual_error_covariance(F, Q, e ** 2, np.eye(2) * s.initial_std_m ** 2, frames) for e in se]
    ahead = np.array([1.0, 1.0])  # 1 s ahead: position error + 1 s x velocity error
    pred_std = np.sqrt([ahead @ Pa @ ahead for Pa in P])
    miss = []
    for seed in range(seeds):
        model.tissue_offset = np.zeros(3)
        model.refresh()
        est = TissueMotionEstimator(model, s, dt=dt)
        rng = np.random.default_rng(seed)
        for k in range(frames):
            pts = plant_points(plant, arcs, v * k * dt)
            est.step(pts + rng.normal(0, SIGMA, pts.shape), arcs)
            follow(model, est)
        miss.append(est.offset_after(1.0)[:2] - future[:2] - bias)
    miss = np.array(miss)
    # the mean over the seeds is the predicted one within 3 standard errors of a mean of 8 (0.75 mm per axis;
    # measured 0.27, 0.24 mm) -- without the extrapolation it would be 2 and 1 mm off
    assert np.all(np.abs(miss.mean(axis=0)) < 3 * pred_std / np.sqrt(seeds)), (miss.mean(axis=0), pred_std)
    # and the spread is the predicted noise: the rms of 8 draws per axis lies within 0.5-1.6 of the std
    # (chi-square with 8 dof, beyond 99 % either side; measured 0.9-1.0)
    rms = np.sqrt(np.mean(miss ** 2, axis=0))
    assert np.all((0.5 * pred_std < rms) & (rms < 1.6 * pred_std)), (rms, pred_std)


def test_fast_motion_bypasses_the_gate_instead_of_locking_out(make_chiba, tracking_functions):
    """Truth: the plant (not the filter's model) at rest for 20 frames, then translated 4 mm in one frame,
    30 more frames; 13 points, σ_n = 0.25 mm.

    Reference: after the jump the estimate settles at the translation plus the bias the plant-model mismatch
    gives there (``model_error``: 0.03, 0.28 mm), with the noise that the random walk's gains make of the
    0.074 mm per-axis standard error of one frame (``actual_error_covariance``: 0.055 mm).
    """
    model, plant, arcs = model_and_plant(make_chiba, tracking_functions[1])
    s = EstimatorSettings()
    est = TissueMotionEstimator(model, s)
    rng = np.random.default_rng(4)
    rest = plant_points(plant, arcs, np.zeros(3))
    still = []
    for _ in range(20):
        still.append(est.step(rest + rng.normal(0, SIGMA, rest.shape), arcs))
        follow(model, est)
    # the mismatch (up to 0.42 mm, coherent along the needle) is absorbed, not gated
    assert sum(r.rejected_gate for r in still) == 0 and not any(r.gate_bypassed for r in still)
    jump = np.array([4e-3, 0.0, 0.0])  # 4 mm in one frame: every point is far beyond the gate
    truth = plant_points(plant, arcs, jump)
    bias, se = model_error(model, truth, arcs, jump)
    std = np.sqrt([actual_error_covariance(1.0, s.process_variance_m2, e ** 2, s.process_variance_m2, 1000)[0, 0]
                   for e in se])
    errs, reports = [], []
    for _ in range(30):
        reports.append(est.step(truth + rng.normal(0, SIGMA, truth.shape), arcs))
        follow(model, est)
        errs.append(est.offset[:2] - jump[:2] - bias)
    assert reports[0].gate_bypassed and reports[0].used == len(arcs)
    assert any("gate bypassed" in r for r in est.log.repairs)
    # followed after a second at 30 Hz: each of the last 10 frames within 4 std of the reference per axis
    # (0.22 mm; measured at most 0.1 mm), and the mean of the last 10 within 1 std (a mean over 10 frames
    # correlated over 2 has a std of 0.4 of one frame's)
    e = np.array(errs[-10:])
    assert np.all(np.abs(e) < 4 * std), (e, std)
    assert np.all(np.abs(e.mean(axis=0)) < std), (e.mean(axis=0), std)


def test_non_finite_state_is_recovered_not_raised(make_chiba):
    model, true_pts, arcs = _setup(make_chiba, [0.0, 0.0, 0.0])
    est = TissueMotionEstimator(model)
    est.x = np.array([np.nan, 0.0])
    est.P = np.full((2, 2), np.inf)
    rep = est.step(true_pts, arcs)
    assert rep.repaired and np.all(np.isfinite(est.offset))
    assert any("non-finite state" in r for r in est.log.repairs)
    assert np.linalg.norm(est.offset) < 1e-3


def test_per_point_covariances_weigh_the_update_as_the_filters_own_noise_does(make_chiba):
    """A tracker's covariances (an ultrasound detector's): σ² I for every point gives the update of the filter's
    own isotropic noise to rounding; a point made 100x less certain moves the estimate less; bad ones are
    refused by field before the filter changes."""
    offset = [1e-3, -5e-4, 0.0]
    model, true_pts, arcs = _setup(make_chiba, offset)
    rng = np.random.default_rng(4)
    frames = [true_pts + rng.normal(0, SIGMA, true_pts.shape) for _ in range(5)]
    a, b = TissueMotionEstimator(model), TissueMotionEstimator(model)
    iso = np.tile(np.eye(3) * SIGMA ** 2, (len(arcs), 1, 1))
    for f in frames:
        a.step(f, arcs)
        b.step(f, arcs, covariances_m2=iso)
    # the same R, built as a block diagonal instead of a scaled identity: equal to the last bits
    np.testing.assert_allclose(b.offset, a.offset, rtol=0, atol=1e-15)
    np.testing.assert_allclose(b.covariance, a.covariance, rtol=1e-12, atol=1e-24)
    c = TissueMotionEstimator(model)
    c.step(frames[0], arcs, covariances_m2=iso * 1e4)
    d = TissueMotionEstimator(model)
    d.step(frames[0], arcs, covariances_m2=iso)
    assert np.linalg.norm(c.offset) < np.linalg.norm(d.offset)  # from zero towards the offset: less far
    x0 = c.offset
    for bad in (iso[:-1], iso * np.nan, -iso):
        with pytest.raises(ParameterError, match="covariances_m2"):
            c.step(frames[1], arcs, covariances_m2=bad)
    np.testing.assert_array_equal(c.offset, x0)
