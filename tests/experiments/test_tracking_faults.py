"""Whole tracking runs with each fault preset: the clean measurement untouched, every fault survived and
counted, and the faulty runs deterministic (issue 6)."""

from dataclasses import replace

import numpy as np
import pytest

from mpc_needle.experiments.tracking import run_tracking
from mpc_needle.experiments.tracking_result import summarise
from mpc_needle.experiments.tracking_settings import TrackingSettings
from mpc_needle.sim.faults import FAULT_PRESETS, faults_from_names

#: The presets' dropouts start at 8 s; the 3 cm insertion of these runs lasts 6 s, so they get
#: 1.5 s dropouts every 2.5 s instead (at 2.5-4 s and 5-6 s).
SHORT_DROPOUTS = {"dropout_every_s": 2.5, "dropout_s": 1.5}


@pytest.fixture(scope="module")
def fault_runs(tracking_functions):
    """Cases 3-5 on a 3 cm insertion, clean and with each fault preset (same seed)."""
    out = {}
    for name in ["none", *FAULT_PRESETS, "all"]:
        faults = faults_from_names(name)
        if faults.dropout_every_s > 0:
            faults = replace(faults, **SHORT_DROPOUTS)
        s = TrackingSettings(seed=1, insertion_depth_m=0.03, faults=faults)
        out[name] = run_tracking(s, cases=(3, 4, 5), functions=tracking_functions)
    return out


def test_faults_leave_the_clean_measurement_untouched(fault_runs):
    ref = fault_runs["none"].recording
    for name, r in fault_runs.items():
        assert np.array_equal(r.recording.measured_tips_m, ref.measured_tips_m), name
        assert np.array_equal(r.recording.true_tips_m, ref.true_tips_m), name


def test_every_fault_is_survived_and_counted(fault_runs):
    clean = summarise([fault_runs["none"]])["cases"]
    for name, r in fault_runs.items():
        cases = summarise([r])["cases"]
        for case in ("4", "5"):
            for rate in ("30", "1"):
                c = cases[case][rate]
                assert np.all(np.isfinite(c["position_error_mm"])), (name, case, rate)
                base = clean[case][rate]["position_error_mm"][0]
                if name in ("outliers", "nonfinite", "spurious"):
                    # rejected points only: within 0.05 mm (a fifth of the noise) of the clean run
                    assert c["position_error_mm"][0] < base + 0.05, (name, case, rate)
                if name == "latency":
                    # 100-300 ms old frames: the estimate lags by up to 0.3 s of motion
                    assert c["position_error_mm"][0] < base + 0.5, (name, case, rate)
    for name in ("dropouts", "all"):  # the dropouts happened, and outside them the UKF cases are as clean
        r = fault_runs[name]
        drop = np.array([r.settings.faults.in_dropout(t) for t in r.recording.times_s])
        assert 60 < drop.sum() < 100 and all(len(r.recording.points_m[k]) == 0 for k in np.flatnonzero(drop))
        for case in (4, 5):
            run, ref = r.runs[(case, 30.0)], fault_runs["none"].runs[(case, 30.0)]
            # outside the dropouts: within 0.5 mm of the clean run (the estimate re-converges within
            # about a second after each dropout; the 0.25 mm noise sets the scale)
            assert np.mean(run.position_error_m[~drop]) < np.mean(ref.position_error_m[~drop]) + 5e-4, (name, case)
            # inside: the model predicts with the motion model alone, bounded by the tissue's own motion
            # (within 1 cm of its start) plus the clean error
            assert np.max(run.position_error_m[drop]) < 0.01 + np.max(ref.position_error_m), (name, case)
    tl = summarise([fault_runs["latency"]])["cases"]["4"]["30"]["timeline"]
    assert tl["rewinds"] > 0 and tl["dropped_late"] == 0
    assert summarise([fault_runs["spurious"]])["cases"]["4"]["30"]["rejected_points"] > 0
    assert summarise([fault_runs["outliers"]])["cases"]["4"]["30"]["rejected_points"] > 0


def test_faulty_runs_are_deterministic(tracking_functions, fault_runs):
    """Same seed, same faults: the same numbers (the fault stream is seeded like the others)."""
    again = run_tracking(fault_runs["all"].settings, cases=(3, 4, 5), functions=tracking_functions)
    for key, run in fault_runs["all"].runs.items():
        assert np.array_equal(run.tips_m, again.runs[key].tips_m), key
        assert run.timeline == again.runs[key].timeline and run.rejected_points == again.runs[key].rejected_points
