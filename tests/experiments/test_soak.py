"""Soak runs: a short one with dropouts stays bounded, the one-hour one (slow) passes, the settings are validated."""

import pytest

from mpc_needle.errors import ParameterError
from mpc_needle.experiments.soak import SoakSettings, run_soak
from mpc_needle.sim.faults import TrackingFaults


def test_short_soak_is_bounded(tracking_functions):
    s = SoakSettings(duration_s=60.0, window_s=10.0, drift_windows=2,
                     faults=TrackingFaults(dropout_every_s=20.0, dropout_s=5.0), insertion_depth_m=0.03)
    r = run_soak(s, functions=tracking_functions)
    sm = r.summary()
    assert r.passed, sm
    # frames 0 .. 59.97 s: dropouts [20, 25) and [40, 45) s, 150 frames each
    assert sm["dropout_frames"] == 2 * 150
    assert sm["offset_error_mm"]["mean"] < 1.5 and sm["tip_error_mm"]["mean"] < 1.0


@pytest.mark.slow
def test_one_hour_soak(tracking_functions):
    """One hour of breathing with a 5 s dropout every minute (about 6 min of wall time)."""
    r = run_soak(SoakSettings(), functions=tracking_functions)
    assert r.passed, r.summary()
    assert r.frames == 108000


def test_soak_settings_are_validated():
    with pytest.raises(ParameterError, match="duration_s"):
        SoakSettings(duration_s=0.0)
    with pytest.raises(ParameterError, match="duration_s"):
        SoakSettings(duration_s=100.0, window_s=60.0, drift_windows=10)
    with pytest.raises(ParameterError, match="motion_model"):
        SoakSettings(motion_model="kalman")
