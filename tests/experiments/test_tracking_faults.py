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
    # latency and dropouts: test_latency_costs_at_most_the_motion_during_the_latency and
    # test_dropouts_cost_at_most_the_unseen_motion_and_recover_at_once
    tl = summarise([fault_runs["latency"]])["cases"]["4"]["30"]["timeline"]
    assert tl["rewinds"] > 0 and tl["dropped_late"] == 0
    assert summarise([fault_runs["spurious"]])["cases"]["4"]["30"]["rejected_points"] > 0
    assert summarise([fault_runs["outliers"]])["cases"]["4"]["30"]["rejected_points"] > 0


def _unseen_motion(clean, faulty, rate_hz):
    """Per frame t: |x(c0) - x(cf)| (m), the true lateral tissue translation between the capture c0 of the newest
    image the clean run has applied by t and the capture cf of the newest image with points that has reached the
    faulty run by t (latency delays it, a dropout empties it).  NaN before the faulty run's first image."""
    rec = faulty.recording
    t, x = rec.times_s, rec.true_offsets_m[:, :2]
    every = int(round(faulty.settings.frame_rate_hz / rate_hz))
    image = np.arange(len(t)) % every == 0
    usable = image & np.array([len(p) > 0 for p in rec.points_m])
    out = np.full(len(t), np.nan)
    for k in range(len(t)):
        c0 = np.flatnonzero(image[:k + 1])[-1]
        arrived = np.flatnonzero(usable & (rec.arrivals_s <= t[k] + 1e-9))
        if len(arrived):
            out[k] = np.linalg.norm(x[c0] - x[arrived[-1]])
    assert np.array_equal(clean.recording.true_offsets_m, rec.true_offsets_m)  # the same phantom
    return out


#: Tolerances of the latency and dropout bounds below, m.
#: Mean: to first order the faulty run's estimate at t is the clean estimate of cf, carried to t unchanged by the
#: random walk, so its extra tip error is the tissue motion between cf and c0, seen at the tip with a gain of about 1
#: and not always along the clean error.  The mean extra error is then at most the mean of that motion (measured
#: 0.84-0.96 of it with latency, 0.34-0.96 with dropouts and with every fault, seed 1), plus the noise of the
#: difference of two estimates averaged over 180 frames: 0.05 mm, a fifth of σ_n, as for the faults that only
#: reject points.  (Latency adds 0.11-0.13 mm in the mean here; the old bound allowed 0.5 mm.)
MEAN_MARGIN_M = 5e-5
#: Per frame: the tip's gain on the translation is below 1.2 (the estimator model's tip moves 0.97-1.12 mm per mm
#: of translation from 1 to 3 cm deep), and one frame's estimate differs from the clean one by its own noise:
#: 3 σ_n = 0.75 mm (measured: at most 0.21 mm above 1.2 x the motion with dropouts, 0.49 mm with latency, 0.57 mm
#: with every fault).  The old bound allowed a dropout 1 cm above the clean maximum.
TIP_GAIN = 1.2
FRAME_MARGIN_M = 7.5e-4


def _check_against_unseen_motion(clean, faulty, label):
    for case in (4, 5):
        for rate in (30.0, 1.0):
            e, e0 = faulty.runs[(case, rate)].position_error_m, clean.runs[(case, rate)].position_error_m
            dx = _unseen_motion(clean, faulty, rate)
            seen = np.isfinite(dx)
            extra = (e - e0)[seen]
            assert np.mean(extra) < np.mean(dx[seen]) + MEAN_MARGIN_M, (label, case, rate)
            worst = np.max(extra - TIP_GAIN * dx[seen])
            assert worst < FRAME_MARGIN_M, (label, case, rate, worst)


def test_latency_costs_at_most_the_motion_during_the_latency(fault_runs):
    """Frames 100-300 ms late: the estimate lags by the age of the newest arrived frame, and the tip error grows
    by the tissue's motion over that lag (mean 0.12 mm here, up to 0.89 mm in 0.3 s), no more."""
    clean, late = fault_runs["none"], fault_runs["latency"]
    _check_against_unseen_motion(clean, late, "latency")
    for key, run in late.runs.items():
        if key[0] in (4, 5):
            # each late frame is compared with the model of its capture: like the clean run, no point beyond the
            # gate and no gate bypass (the 0.9999 gate rejects 0.1 of the ~900 points by chance; 3 allows for it).
            # Compared with the present model, the needle 0.5-1.5 mm deeper puts dozens of points beyond it.
            ref = clean.runs[key]
            assert run.rejected_points <= ref.rejected_points + 3, (key, run.rejected_points)
            assert run.covariance_repairs <= ref.covariance_repairs + 3, (key, run.covariance_repairs)


def test_dropouts_cost_at_most_the_unseen_motion_and_recover_at_once(fault_runs):
    """1.5 s without points: the random walk holds the last estimate, so the tip error grows by the tissue's
    motion since the last frame (up to 2.9 mm here) and returns to the clean level with the first frame after."""
    clean = fault_runs["none"]
    for name in ("dropouts", "all"):
        r = fault_runs[name]
        drop = np.array([r.settings.faults.in_dropout(t) for t in r.recording.times_s])
        assert 60 < drop.sum() < 100 and all(len(r.recording.points_m[k]) == 0 for k in np.flatnonzero(drop))
        _check_against_unseen_motion(clean, r, name)
    # dropouts alone: outside them (the frames arrive at once) the unseen motion is zero, so the error is the
    # clean one -- within 0.05 mm in the mean (measured -0.02 to +0.001 mm)
    r = fault_runs["dropouts"]
    drop = np.array([r.settings.faults.in_dropout(t) for t in r.recording.times_s])
    for case in (4, 5):
        for rate in (30.0, 1.0):
            e, e0 = r.runs[(case, rate)].position_error_m, clean.runs[(case, rate)].position_error_m
            assert np.mean(e[~drop]) < np.mean(e0[~drop]) + MEAN_MARGIN_M, (case, rate)


def test_faulty_runs_are_deterministic(tracking_functions, fault_runs):
    """Same seed, same faults: the same numbers (the fault stream is seeded like the others)."""
    again = run_tracking(fault_runs["all"].settings, cases=(3, 4, 5), functions=tracking_functions)
    for key, run in fault_runs["all"].runs.items():
        assert np.array_equal(run.tips_m, again.runs[key].tips_m), key
        assert run.timeline == again.runs[key].timeline and run.rejected_points == again.runs[key].rejected_points
