"""The estimator's UKF against filterpy's ``UnscentedKalmanFilter`` on the same inputs.

The estimator builds its predict and update from filterpy's public pieces (``MerweScaledSigmaPoints``,
``unscented_transform``) and computes the gain from a Cholesky factor of S instead of filterpy's explicit
inverse.  Without gating, repairs or regularisation the two are the same filter; here filterpy's filter, with
the same sigma points, motion model, Q and R and the estimator's model as h(x), is the reference.

Tolerance: the two evaluate the same formulas in a different order (S⁻¹ formed and multiplied, against two
triangular solves with its factor; P - K S Kᵀ against P - Wᵀ W).  Each differs from the exact result by a few
ulps times the condition number of S, which is below 1e3 in these frames (σ_n² = 6.25e-8 m² on its diagonal,
the state's spread of at most a few 1e-6 m² on top).  So the state agrees to 1e-9 of its largest component
(the depth translation of ``random-walk-3d`` is weakly observed and comes out least accurately) and P to 1e-9
of its largest entry: 1e3 × 1e-16, with a margin of 1e4 for the accumulation over the steps.
"""

import numpy as np
import pytest
from filterpy.kalman import UnscentedKalmanFilter

from mpc_needle import run_steps
from mpc_needle.estimation.settings import EstimatorSettings
from mpc_needle.estimation.ukf import TissueMotionEstimator

RTOL = 1e-9


def _reference(est: TissueMotionEstimator) -> UnscentedKalmanFilter:
    """filterpy's filter with the estimator's sigma points, motion model and state."""
    ref = UnscentedKalmanFilter(dim_x=len(est.x), dim_z=3, dt=est.dt, hx=None, fx=est._fx, points=est.points)
    ref.x, ref.P = est.state()
    return ref


def _reference_step(est, ref, pts, arcs, dt):
    ref.Q = est._process_noise(dt)
    ref.predict(dt=dt)
    if len(pts) == 0:
        return

    def hx(x):
        return est.model.points_for_offsets(arcs, est.offset_of(x)[None, :])[0].ravel()

    ref.update(pts.ravel(), R=np.eye(3 * len(pts)) * est.settings.measurement_std_m ** 2, hx=hx)


def _agree(est, ref):
    np.testing.assert_allclose(est.x, ref.x, rtol=RTOL, atol=RTOL * np.max(np.abs(ref.x)))
    np.testing.assert_allclose(est.P, ref.P, rtol=0, atol=RTOL * np.max(np.abs(ref.P)))


@pytest.mark.parametrize("motion_model", ["random-walk", "constant-velocity", "random-walk-3d", "periodic", "harmonic"])
def test_the_estimator_is_filterpys_filter_on_random_frames(make_chiba, motion_model):
    """40 frames of 1-6 points at random arc lengths on the inserted part, noisy around a translation that moves
    1 mm over the run, with random time steps (1/30-1/5 s) and some frames without points (predict only)."""
    model = make_chiba()
    run_steps(model, "insert:0.06")
    est = TissueMotionEstimator(model, EstimatorSettings(motion_model=motion_model, initial_std_m=1e-3))
    ref = _reference(est)
    rng = np.random.default_rng(27)
    L, free = model.needle.length_m, model.state.free_length_m
    for i in range(40):
        dt = float(rng.uniform(1 / 30, 1 / 5))
        k = 0 if i % 7 == 3 else int(rng.integers(1, 7))
        arcs = np.sort(rng.uniform(free, L, k))
        truth = np.array([5e-4 * np.sin(0.3 * i), 2.5e-5 * i, 0.0])
        pts = model.points_at(arcs, tissue_offset=truth) + rng.normal(0.0, 2.5e-4, (k, 3))
        rep = est.step(pts, arcs, dt=dt)
        _reference_step(est, ref, pts, arcs, dt)
        assert rep.used == k and not rep.repaired and not rep.regularised  # the case the two share
        _agree(est, ref)


def test_the_estimator_is_filterpys_filter_on_a_recorded_run(make_chiba):
    """The frames of a tracked insertion as the closed loop gives them: the tip and points every 5 mm of the
    inserted part, 1 Hz, while the base advances 2 mm per frame (the model follows the odometry)."""
    model = make_chiba()
    run_steps(model, "insert:0.04")
    est = TissueMotionEstimator(model, EstimatorSettings(), dt=1.0)
    ref = _reference(est)
    rng = np.random.default_rng(5)
    R = model.rotation
    for i in range(20):
        model.update(model.position + 2e-3 * R[:, 2], R)
        st = model.state
        arcs = np.append(np.arange(model.needle.length_m, st.free_length_m, -5e-3)[::-1][:-1], model.needle.length_m)
        pts = model.points_at(arcs, tissue_offset=np.array([1e-3, -5e-4, 0.0])) + rng.normal(0.0, 2.5e-4,
                                                                                          (len(arcs), 3))
        rep = est.step(pts, arcs)
        _reference_step(est, ref, pts, arcs, 1.0)
        assert rep.used == len(arcs) and not rep.repaired
        _agree(est, ref)


def test_one_point_at_the_tip_from_a_wide_prior(make_chiba):
    """The edge of one point (S is 3 x 3) from a prior 100 times wider than the noise: the gain is near one."""
    model = make_chiba()
    run_steps(model, "insert:0.05")
    est = TissueMotionEstimator(model, EstimatorSettings(initial_std_m=2.5e-2, gate_probability=0.999999999))
    ref = _reference(est)
    arcs = np.array([model.needle.length_m])
    pts = model.points_at(arcs, tissue_offset=np.array([3e-3, 2e-3, 0.0]))
    est.step(pts, arcs)
    _reference_step(est, ref, pts, arcs, est.dt)
    _agree(est, ref)
