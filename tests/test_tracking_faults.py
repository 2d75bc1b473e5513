"""Tracking and estimation under injected faults: dropouts, outliers, NaN/inf, false detections,
late and out-of-order frames, near-singular covariances (issue 6)."""

import math
from dataclasses import replace

import numpy as np
import pytest

from mpc_needle import run_steps
from mpc_needle.errors import ParameterError
from mpc_needle.estimation.settings import EstimatorSettings
from mpc_needle.estimation.ukf import LOG_MESSAGES, TissueMotionEstimator
from mpc_needle.sim.faults import FAULT_PRESETS, FaultInjector, TrackingFaults, faults_from_names
from mpc_needle.estimation.timeline import MeasurementTimeline
from mpc_needle.experiments.soak import SoakSettings, run_soak
from mpc_needle.experiments.tracking import run_tracking
from mpc_needle.experiments.tracking_result import summarise
from mpc_needle.experiments.tracking_settings import TrackingSettings

SIGMA = 2.5e-4
FPS = 30.0


def _inserted(make_chiba, depth="0.06"):
    model = make_chiba()
    run_steps(model, f"insert:{depth}")
    L = model.needle.length_m
    arcs = L - 5e-3 * np.arange(int(model.state.inserted_length_m / 5e-3) + 1)
    return model, arcs


def _frame(model, arcs, offset, rng):
    pts = model.points_at(arcs, tissue_offset=np.asarray(offset, float))
    return pts + rng.normal(0.0, SIGMA, pts.shape)


def _spd(P):
    return np.allclose(P, P.T, rtol=0, atol=0) and np.all(np.linalg.eigvalsh(P) > 0)


# ----------------------------------------------------------------- timestamps
def _timeline_run(make_chiba, delays, every=1):
    """Frames of a moving needle (one per ``every`` ticks) through a MeasurementTimeline, frame k
    arriving ``delays[k]`` after its capture.

    The live model's tissue offset is reset to zero before each update, so that
    its history (the recorded snapshots) does not depend on the arrival order.
    """
    model, arcs = _inserted(make_chiba, "0.04")
    est = TissueMotionEstimator(model, EstimatorSettings(initial_std_m=2e-3))
    tl = MeasurementTimeline(est, max_delay_s=0.5)
    rng = np.random.default_rng(11)
    p0, R = model.position.copy(), model.rotation.copy()
    frames, in_flight = [], []
    K = len(delays) * every
    for k in range(K + 12):
        t = k / FPS
        model.tissue_offset = np.zeros(3)
        model.update(p0 + np.array([0.0, 0.0, 1e-4 * k]), R)
        if k < K and k % every == 0:
            tl.record_model(t)
            truth = [1e-3 * math.sin(0.5 * t), 5e-4, 0.0]
            pts = _frame(model, arcs, truth, rng)
            frames.append((t, pts))
            in_flight.append((t + delays[k // every], k, t, pts))
        in_flight.sort()
        while in_flight and in_flight[0][0] <= t + 1e-9:
            _, _, tc, pts = in_flight.pop(0)
            tl.receive(tc, pts, arcs, arrival_s=t)
    return est, tl


def test_out_of_order_frames_give_the_in_order_estimate_bitwise(make_chiba):
    K = 60
    in_order, tl0 = _timeline_run(make_chiba, np.zeros(K))
    delays = np.random.default_rng(3).uniform(0.1, 0.3, K)  # 100-300 ms: frames overtake each other
    late, tl1 = _timeline_run(make_chiba, delays)
    assert tl0.stats().rewinds == 0
    st = tl1.stats()
    assert st.rewinds > 10 and st.dropped_late == 0 and st.applied == K
    assert 0.1 <= st.max_delay_s <= 0.3 + 1.0 / FPS
    # the filter is a function of the capture-ordered frames and the model history only
    assert np.array_equal(in_order.ukf.x, late.ukf.x)
    assert np.array_equal(in_order.ukf.P, late.ukf.P)


def test_late_frames_between_sparse_images_use_the_model_of_their_capture(make_chiba):
    """At 1 Hz the model is recorded at image instants only; a frame 200 ms late must not be
    applied to the live model, whose base has moved on since."""
    in_order, _ = _timeline_run(make_chiba, np.zeros(8), every=30)
    late, tl = _timeline_run(make_chiba, np.full(8, 0.2), every=30)
    assert tl.stats().rewinds == 0 and tl.stats().applied == 8
    assert np.array_equal(in_order.ukf.x, late.ukf.x) and np.array_equal(in_order.ukf.P, late.ukf.P)


def test_frames_older_than_the_window_and_duplicates_are_dropped(make_chiba):
    model, arcs = _inserted(make_chiba)
    est = TissueMotionEstimator(model)
    tl = MeasurementTimeline(est, max_delay_s=0.2)
    rng = np.random.default_rng(0)
    for k in range(20):
        tl.record_model(k / FPS)
    pts = _frame(model, arcs, [0, 0, 0], rng)
    assert tl.receive(19 / FPS, pts, arcs) is not None
    assert tl.receive(19 / FPS, pts, arcs) is None  # duplicate
    assert tl.receive(2 / FPS, pts, arcs) is None  # 0.57 s old: beyond the 0.2 s window
    assert tl.receive(25 / FPS, pts, arcs) is None  # never recorded
    st = tl.stats()
    assert (st.dropped_duplicate, st.dropped_late, st.applied) == (1, 2, 1)
    with pytest.raises(ParameterError, match="max_delay_s"):
        MeasurementTimeline(est, max_delay_s=-1.0)


# ------------------------------------------------------------------- dropouts
def test_five_second_dropout_predicts_then_recovers(make_chiba):
    model, arcs = _inserted(make_chiba)
    est = TissueMotionEstimator(model)
    rng = np.random.default_rng(1)
    for _ in range(60):
        est.step(_frame(model, arcs, [0, 0, 0], rng), arcs)
    std_before = math.sqrt(np.max(np.linalg.eigvalsh(est.offset_covariance())))
    for _ in range(150):  # 5 s without a point, while the tissue moves by 2 mm
        rep = est.step(np.zeros((0, 3)), np.zeros(0))
        assert rep.used == 0 and _spd(est.ukf.P)
    std_after = math.sqrt(np.max(np.linalg.eigvalsh(est.offset_covariance())))
    # the random walk's variance grows by 150 sigma_w^2: std from ~0.05 mm to ~1.2 mm
    assert std_after > 10 * std_before
    moved = np.array([2e-3, -1e-3, 0.0])
    errs = []
    for _ in range(30):
        est.step(_frame(model, arcs, moved, rng), arcs)
        errs.append(np.linalg.norm(est.offset[:2] - moved[:2]))
    # the first frame after the dropout is within the widened gate and pulls the estimate
    # most of the way; after 1 s it is within the 0.25 mm measurement noise
    assert errs[0] < 0.5e-3 and errs[-1] < SIGMA
    assert est.log.rejected_gate == 0 and est.log.repair_count == 0


# ------------------------------------------------------------------- outliers
@pytest.mark.parametrize("depth", ["0.06", "0.006"])  # 13 points, and 2 points (early insertion)
def test_outlier_bursts_are_gated_not_followed(make_chiba, depth):
    model, arcs = _inserted(make_chiba, depth)
    clean = TissueMotionEstimator(model, EstimatorSettings())
    model2, _ = _inserted(make_chiba, depth)
    faulty = TissueMotionEstimator(model2, EstimatorSettings())
    rng, bad = np.random.default_rng(2), np.random.default_rng(7)
    offset = np.array([1e-3, 0.5e-3, 0.0])
    worst_clean = worst = 0.0
    gated = 0
    for k in range(150):
        pts = _frame(model, arcs, offset, rng)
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
    model, arcs = _inserted(make_chiba)
    est = TissueMotionEstimator(model)
    pts = _frame(model, arcs, [0, 0, 0], np.random.default_rng(0))
    pts[3, 1] = bad
    rep = est.step(pts, arcs)
    assert rep.rejected_nonfinite == 1 and rep.used == len(arcs) - 1
    assert np.all(np.isfinite(est.offset)) and _spd(est.ukf.P)


def test_points_beyond_the_tip_and_outside_the_tissue_are_rejected(make_chiba):
    model, arcs = _inserted(make_chiba)
    est = TissueMotionEstimator(model)
    rng = np.random.default_rng(3)
    for _ in range(30):
        est.step(_frame(model, arcs, [0, 0, 0], rng), arcs)
    pts = _frame(model, arcs, [0, 0, 0], rng)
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


# ---------------------------------------------------------------- covariances
def test_near_singular_innovation_covariance_is_regularised(make_chiba):
    model, arcs = _inserted(make_chiba)
    # sigma_n = 1 nm against a 1 mm prior: cond(S) ~ 1e12, and duplicated points make
    # H P H^T rank 2 in 3k dimensions
    est = TissueMotionEstimator(model, EstimatorSettings(measurement_std_m=1e-9))
    pts = model.points_at(arcs, tissue_offset=np.array([5e-4, 0.0, 0.0]))
    dup_pts, dup_arcs = np.vstack([pts, pts]), np.r_[arcs, arcs]
    rep = est.step(dup_pts, dup_arcs)
    assert rep.regularised and est.log.regularisations == 1
    assert any("near-singular" in m for m in est.log.repairs)
    assert _spd(est.ukf.P) and np.all(np.isfinite(est.offset))
    assert np.linalg.norm(est.offset[:2] - [5e-4, 0.0]) < 1e-5  # noiseless data: exact to 10 um
    for _ in range(20):
        est.step(dup_pts, dup_arcs)
    assert _spd(est.ukf.P)


def test_failed_sigma_point_square_root_is_repaired_and_logged(make_chiba):
    model, arcs = _inserted(make_chiba)
    est = TissueMotionEstimator(model)
    est.ukf.P = np.array([[1e-6, 2e-6], [2e-6, 1e-6]])  # indefinite: eigenvalues 3e-6 and -1e-6
    rep = est.step(_frame(model, arcs, [0, 0, 0], np.random.default_rng(0)), arcs)
    assert any("square root failed" in m for m in est.log.repairs)
    assert est.log.repair_count >= 1 and rep.used == len(arcs)
    assert _spd(est.ukf.P) and np.all(np.isfinite(est.offset))


def test_log_keeps_counters_and_a_bounded_number_of_messages(make_chiba):
    model, arcs = _inserted(make_chiba)
    est = TissueMotionEstimator(model)
    for _ in range(LOG_MESSAGES + 50):
        est.ukf.P = np.array([[1e-6, 2e-6], [2e-6, 1e-6]])
        est.step(np.zeros((0, 3)), np.zeros(0))
    assert est.log.repair_count >= LOG_MESSAGES + 50
    assert len(est.log.repairs) == LOG_MESSAGES


# ------------------------------------------------------------------- injector
def test_injector_applies_each_fault_as_specified():
    f = TrackingFaults(dropout_every_s=2.0, dropout_s=0.5, outlier_every_s=1.0, outlier_burst_s=0.5,
                       outlier_fraction=0.2, nonfinite_fraction=0.1, spurious_fraction=0.2, latency_s=(0.1, 0.3))
    inj = FaultInjector(f, 0, 0.12, np.zeros(3), np.array([0.0, 0.0, 1.0]))
    z = np.linspace(0.05, 0.0, 11)
    clean = np.column_stack([np.zeros(11), np.zeros(11), z])
    arcs = 0.12 - 5e-3 * np.arange(11)
    drops = displaced = spurious = nonfinite = burst_frames = 0
    latencies = []
    for k in range(3000):
        t = k / FPS
        fr = inj.apply(t, clean, arcs)
        latencies.append(fr.arrival_s - fr.capture_s)
        if f.in_dropout(t):
            assert len(fr.points_m) == 0
            drops += 1
            continue
        spurious += len(fr.points_m) == 13
        nonfinite += not np.all(np.isfinite(fr.points_m))
        finite = np.all(np.isfinite(fr.points_m[:11]), axis=1)
        d = np.linalg.norm(fr.points_m[:11][finite] - clean[finite], axis=1)
        if f.in_outlier_burst(t):
            moved = d[d > 1e-9]
            assert np.all((moved > 0.01 - 1e-12) & (moved < 0.05 + 1e-12))
            displaced += len(moved)
            burst_frames += 1
        if len(fr.points_m) == 13:
            assert fr.arc_lengths_m[11] > 0.12 and fr.points_m[12][2] < 0  # beyond the tip; above the surface
    frames = 3000 - drops
    assert abs(drops / 3000 - 0.25) < 0.01  # 0.5 s of every 2 s
    assert abs(displaced / (11 * burst_frames) - 0.2) < 0.02  # 20 % of the points of burst frames
    assert abs(spurious / frames - 0.2) < 0.03 and abs(nonfinite / frames - 0.1) < 0.03
    assert min(latencies) >= 0.1 and max(latencies) <= 0.3


def test_fault_settings_are_validated():
    with pytest.raises(ParameterError, match="dropout_s"):
        TrackingFaults(dropout_every_s=1.0, dropout_s=2.0)
    with pytest.raises(ParameterError, match="latency_s"):
        TrackingFaults(latency_s=(0.3, 0.1))
    with pytest.raises(ParameterError, match="outlier_fraction"):
        TrackingFaults(outlier_fraction=1.5)
    with pytest.raises(ParameterError, match="faults"):
        faults_from_names("dropouts,typo")
    assert faults_from_names("all") == TrackingFaults(**{k: v for p in FAULT_PRESETS.values() for k, v in p.items()})
    assert not faults_from_names("none").active


# ------------------------------------------------------------ whole experiment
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


# ------------------------------------------------------------------------ soak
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
