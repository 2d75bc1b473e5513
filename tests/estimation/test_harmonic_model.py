"""The harmonic motion model (EstimatorSettings(motion_model="harmonic")): its forecast against the closed form
c + Σ_k (u_k cos kωt + w_k sin kωt), its one-harmonic case against the periodic model, and its settings."""

import math

import numpy as np
import pytest

from mpc_needle import run_steps
from mpc_needle.errors import ParameterError
from mpc_needle.estimation.settings import EstimatorSettings
from mpc_needle.estimation.ukf import TissueMotionEstimator


def _estimator(model, **kw):
    return TissueMotionEstimator(model, EstimatorSettings(motion_model="harmonic", **kw))


def test_the_forecast_is_the_sum_of_harmonics(make_chiba):
    """A state of two harmonics of 0.27 Hz: the forecast 0-6 s ahead is c + Σ u_k cos kωt + w_k sin kωt, to
    round-off (1e-15 m on mm: each step is one rotation, evaluated directly from the state)."""
    model = make_chiba()
    est = _estimator(model, harmonics=2)
    assert len(est.x) == 11 and est.settings.state_size == 11
    c, u1, w1, u2, w2, omega = (np.array([1e-4, -2e-4]), np.array([1.5e-3, 0.0]), np.array([0.0, 5e-4]),
                                np.array([-3e-4, 1e-4]), np.array([2e-4, 0.0]), 2 * math.pi * 0.27)
    est.x = np.r_[c, u1, w1, u2, w2, omega]
    for t in np.linspace(0.0, 6.0, 13):
        expect = c + u1 * math.cos(omega * t) + w1 * math.sin(omega * t) + u2 * math.cos(2 * omega * t) \
            + w2 * math.sin(2 * omega * t)
        np.testing.assert_allclose(est.offset_after(t)[:2], expect, rtol=0, atol=1e-15)
        assert est.offset_after(t)[2] == 0.0


def test_one_harmonic_is_the_periodic_model(make_chiba):
    """With one harmonic and the amplitude noise the periodic model's (σ_w² per filter step, per second: q / dt),
    the two filters are the same: 30 frames of 3 points agree to 1e-9 relative (the same formulas, with the
    process noise formed by another expression; the tolerance of the filterpy reference test)."""
    model = make_chiba()
    run_steps(model, "insert:0.05")
    s = EstimatorSettings(motion_model="periodic")
    per = TissueMotionEstimator(model, s)
    har = _estimator(model, harmonics=1, harmonic_variance_m2=s.process_variance_m2 / per.dt)
    rng = np.random.default_rng(3)
    L, free = model.needle.length_m, model.state.free_length_m
    for i in range(30):
        arcs = np.sort(rng.uniform(free, L, 3))
        truth = np.array([1e-3 * math.sin(2 * math.pi * 0.25 * i / 30), 0.0, 0.0])
        pts = model.points_at(arcs, tissue_offset=truth) + rng.normal(0.0, 2.5e-4, (3, 3))
        per.step(pts, arcs)
        har.step(pts, arcs)
    np.testing.assert_allclose(har.x, per.x, rtol=1e-9, atol=1e-9 * np.max(np.abs(per.x)))
    np.testing.assert_allclose(har.P, per.P, rtol=0, atol=1e-9 * np.max(np.abs(per.P)))


def test_bad_settings_name_the_field():
    for bad in (0, 5, 1.5):
        with pytest.raises(ParameterError, match="harmonics"):
            EstimatorSettings(motion_model="harmonic", harmonics=bad)
    with pytest.raises(ParameterError, match="harmonic_variance_m2"):
        EstimatorSettings(motion_model="harmonic", harmonic_variance_m2=-1e-9)
