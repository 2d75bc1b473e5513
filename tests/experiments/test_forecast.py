"""The forecast-accuracy figure (mpc_needle.experiments.forecast) on short breathing runs: its invariants, not
closed-loop numbers (those move with every last bit; the bench reports them)."""

from dataclasses import replace

import numpy as np
import pytest

from mpc_needle.errors import ParameterError
from mpc_needle.experiments.forecast import forecast_accuracy

from .helpers import SHORT

#: A 3 cm breathing run (the ideal plant, reactive control): 15 s, 15 frames at 1 Hz.
BREATHING = replace(SHORT, motion="breathing", controller="reactive", rate_hz=1.0)


def test_a_model_that_predicts_nothing_scores_one(tracking_functions):
    """The random walk holds the translation: its forecast increments are zero, so the error is the motion itself
    and nRMS = 1 (the same sums divided: to round-off, 1e-12)."""
    acc = forecast_accuracy(BREATHING, (0.3, 1.0), warmup_s=2.0, functions=tracking_functions)
    assert acc.motion_model == "random-walk" and acc.frames >= 5
    np.testing.assert_allclose(acc.nrms, 1.0, rtol=1e-12)
    np.testing.assert_allclose(acc.rms_forecast_m, acc.rms_hold_m, rtol=1e-12)
    assert all(0.0 < r < 0.01 for r in acc.rms_hold_m)  # the breath moves the tissue by mm, not cm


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
