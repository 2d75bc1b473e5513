"""The forecast-accuracy figure (mpc_needle.experiments.forecast) on short breathing runs: its invariants, not
closed-loop numbers (those move with every last bit; the bench reports them)."""

from dataclasses import replace

import numpy as np
import pytest

from mpc_needle.errors import ParameterError
from mpc_needle.experiments.forecast import forecast_accuracy, linear_forecast_bound

from .helpers import SHORT

#: A 3 cm breathing run (the ideal plant, reactive control): 15 s, 15 frames at 1 Hz.
BREATHING = replace(SHORT, motion="breathing", controller="reactive", rate_hz=1.0, motion_model="random-walk")


def test_a_model_that_predicts_nothing_scores_one(tracking_functions):
    """The random walk holds the translation: its forecast increments are zero, so the error is the motion itself
    and nRMS = 1 (the same sums divided: to round-off, 1e-12)."""
    acc = forecast_accuracy(BREATHING, (0.3, 1.0), warmup_s=2.0, functions=tracking_functions)
    assert acc.motion_model == "random-walk" and acc.frames >= 5
    np.testing.assert_allclose(acc.nrms, 1.0, rtol=1e-12)
    np.testing.assert_allclose(acc.rms_forecast_m, acc.rms_hold_m, rtol=1e-12)
    assert all(0.0 < r < 0.01 for r in acc.rms_hold_m)  # the breath moves the tissue by mm, not cm
    # every run carries the linear bound per horizon, within [0, 1] (NaN if the run is too short to fit it)
    assert len(acc.bound_nrms) == 2 and all(np.isnan(b) or 0.0 <= b <= 1.0 for b in acc.bound_nrms)


def test_the_periodic_model_predicts_some_of_the_breath(tracking_functions):
    """The periodic model forecasts the breath: nRMS below 1 at 1 s (measured 0.58 and 0.64 on compare's 50 s
    breathing runs, seeds 0-1, realistic plant; here a 15 s run whose filter has had less time, so only < 1)."""
    acc = forecast_accuracy(replace(BREATHING, motion_model="periodic"), (1.0,), warmup_s=5.0,
                            functions=tracking_functions)
    assert acc.nrms[0] < 1.0


def test_bad_requests_name_the_field(tracking_functions):
    for horizons in ((), (0.0,), (11.0,), (float("nan"),)):
        with pytest.raises(ParameterError, match="horizons_s"):
            forecast_accuracy(BREATHING, horizons, functions=tracking_functions)
    with pytest.raises(ParameterError, match="warmup_s"):
        forecast_accuracy(BREATHING, (0.3,), warmup_s=-1.0, functions=tracking_functions)
    with pytest.raises(ParameterError, match="moving tissue"):  # still tissue: nothing to forecast
        forecast_accuracy(replace(BREATHING, motion="still"), (0.3,), warmup_s=2.0, functions=tracking_functions)


def _sampled(times_s: np.ndarray, values: np.ndarray):
    return lambda when: np.stack([np.interp(when, times_s, values[:, i]) for i in range(3)], axis=-1)


def test_the_linear_bound_is_zero_for_a_sinusoid_and_one_for_a_random_walk():
    """The bound's two ends, analytic: a sinusoid with an offset is exactly a linear function of its own past
    samples (two lags span it), so the residual is round-off (measured 2e-14 of the increment's RMS; asserted
    1e-9); the increments of a random walk are independent of its past, so the in-sample fit explains only
    its overfit, a few percent with 7 coefficients on 150 rows (measured 0.98; asserted within 0.9-1, and ≤ 1
    always: the fit includes the zero predictor)."""
    w = 2 * np.pi * 0.27
    t = np.arange(0.0, 70.0, 0.01)
    sine = np.stack([2e-3 * np.sin(w * t + 0.3) + 1e-3, 1e-3 * np.cos(w * t), 0 * t], axis=-1)
    frames = np.arange(10.0, 60.0, 1.0)
    horizons = np.array([0.3, 1.0])
    assert np.all(linear_forecast_bound(_sampled(t, sine), frames, horizons, 1.0) < 1e-9)
    walk = np.cumsum(np.random.default_rng(0).normal(0.0, 1e-4, (len(t), 3)), axis=0)
    b = linear_forecast_bound(_sampled(t, walk), frames, horizons, 1.0)
    assert np.all((b > 0.9) & (b <= 1.0))
    # too few frames for the six lags of 1 Hz: no fit, NaN rather than a number from an underdetermined solve
    assert np.all(np.isnan(linear_forecast_bound(_sampled(t, sine), frames[:2], horizons, 1.0)))
