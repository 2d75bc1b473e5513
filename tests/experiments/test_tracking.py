"""The tracking experiment (paper Section III-B): case ordering, determinism, outputs, CLI."""

import json
import math
from dataclasses import replace

import numpy as np
import pytest

from mpc_needle.cli import main
from mpc_needle.experiments.tracking import run_tracking
from mpc_needle.experiments.tracking_result import PAPER_TABLE_II, rate_key, save_tracking, summarise
from mpc_needle.experiments.tracking_settings import TrackingSettings

SHORT = TrackingSettings(seed=3, insertion_depth_m=0.04, rates_hz=(30.0, 1.0))


@pytest.fixture(scope="module")
def short_run(tracking_functions):
    return run_tracking(SHORT, functions=tracking_functions)


def test_case_ordering_on_a_short_seeded_run(short_run):
    e = {c: short_run.runs[(c, 30.0)].position_error_m.mean() for c in range(1, 6)}
    # the paper's ordering: the more the model is updated from images, the smaller the error
    # (test_case_ordering_over_ten_seeds, marked slow, checks seeds 0-9)
    assert e[5] < e[3] < e[2]
    assert e[4] < e[3]
    # the UKF cases sit near the measurement noise: the norm of a 3-D error with
    # σ = 0.25, 0.25, 0.18 mm averages about 0.37 mm
    assert e[5] < 0.6e-3
    p = {c: short_run.runs[(c, 1.0)].position_error_m.mean() for c in (2, 3, 5)}
    assert p[5] < p[3] < p[2]


def test_errors_are_finite_and_frames_complete(short_run):
    K = SHORT.frames
    look = int(round(0.01 / 5e-3 * 30))
    for run in short_run.runs.values():
        assert run.position_error_m.shape == (K + 1,)
        assert np.all(np.isfinite(run.position_error_m))
        np.testing.assert_array_equal(run.prediction_frames, np.arange(K - look + 1))
        assert np.all(np.isfinite(run.prediction_error_m))


def test_rigid_case_is_the_odometry_axis(short_run):
    rec = short_run.recording
    run = short_run.runs[(1, 30.0)]
    np.testing.assert_allclose(run.tips_m, rec.base_positions_m + 0.126 * rec.base_rotation[:, 2], atol=1e-15)


def test_same_seed_same_numbers(tracking_functions, short_run):
    again = run_tracking(replace(SHORT, rates_hz=(30.0,)), cases=(5,), functions=tracking_functions)
    np.testing.assert_array_equal(again.runs[(5, 30.0)].position_error_m, short_run.runs[(5, 30.0)].position_error_m)


def test_summary_json_contract(short_run):
    s = summarise([short_run])
    assert set(s["cases"]) == {"1", "2", "3", "4", "5"}
    for case in s["cases"].values():
        assert set(case) == {"30", "1"}
        for rate in case.values():
            assert len(rate["position_error_mm"]) == 2 and len(rate["prediction_error_mm"]) == 2
    assert s["phantom"]["stiffness_n_per_m2"] > 0 and s["phantom"]["seed"] == 3
    json.dumps(s)


def test_save_writes_series_settings_and_labelled_figures(short_run, tmp_path):
    written = save_tracking([short_run], tmp_path)
    names = {p.name for p in written}
    assert {"track.json", "track-seed3.npz", "fig3_errors.png", "fig4_cut_paths_30hz.png",
            "fig4_cut_paths_1hz.png"} <= names
    doc = json.loads((tmp_path / "track.json").read_text())
    assert doc["settings"]["seed"] == 3 and "casadi" in doc["provenance"]["versions"]
    data = np.load(tmp_path / "track-seed3.npz")
    np.testing.assert_array_equal(data["case5_30hz_position_error_m"], short_run.runs[(5, 30.0)].position_error_m)
    from mpc_needle.plotting.tracking import plot_cut_paths, plot_tracking_errors
    fig = plot_tracking_errors(short_run)
    assert len(fig.axes) == 5
    for ax in fig.axes:
        assert ax.get_ylabel() and ax.get_title()
    assert fig.axes[-1].get_xlabel() == "time (s)"
    fig4 = plot_cut_paths(short_run)
    assert all(ax.get_xlabel().endswith("(mm)") and ax.get_ylabel() == "z (mm)" for ax in fig4.axes)
    from mpc_needle.plotting.report import make_report
    make_report(tmp_path)
    text = (tmp_path / "report.md").read_text()
    assert "## Tracking experiment (Table II)" in text and "fig3_errors.png" in text


def test_track_cli_json(capsys):
    assert main(["track", "--depth", "0.02", "--rates", "30", "--seed", "1", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out["cases"]["5"]["30"]) >= {"position_error_mm", "prediction_error_mm"}
    assert out["phantom"]["motion"] == "manual"


@pytest.mark.parametrize("args, field", [
    (["--rates", "7"], "rates"),
    (["--depth", "0.5"], "insertion_depth_m"),
    (["--seeds", "0"], "--seeds"),
    (["--seed", "-1"], "seed"),
])
def test_track_cli_errors(args, field, capsys):
    assert main(["track", *args]) == 2
    err = capsys.readouterr().err
    assert field in err and err.count("\n") == 1


@pytest.mark.slow
def test_case_ordering_over_ten_seeds(tracking_functions):
    for seed in range(10):
        r = run_tracking(replace(SHORT, seed=seed, rates_hz=(30.0,)), cases=(2, 3, 5), functions=tracking_functions)
        e = {c: r.runs[(c, 30.0)].position_error_m.mean() for c in (2, 3, 5)}
        assert e[5] < e[3] < e[2], (seed, e)


#: Seeds pooled for Table II, like the paper's three insertions (one 10 cm insertion each, about 4.5 s).
TABLE_SEEDS = (0, 1, 2, 3)


def _check_table_ii(summary):
    """The simulated Table II against the paper's (mean, std in mm per case and imaging rate).

    Tolerance: the paper's own std.  The simulation is not the paper's lab (its motion is a drawn manual profile,
    its K_T drawn per seed, its cameras and tracker idealised), so its means cannot be expected to agree to within
    the paper's sampling error; the paper's std is the frame-to-frame spread that the motion alone gives the
    error in its three insertions, the scale by which another motion may move the mean.  Measured over seeds
    0-3: every mean within 0.70 std of the paper's (largest: case 4, 30 Hz, 0.39 vs 0.6 ± 0.3 mm; case 3, 1 Hz
    prediction, 3.5 vs 2.4 ± 1.7 mm); on seed 2 alone within 0.80 std.  The UKF left out (case 4 becomes case
    2: 5.7 mm against 0.6 ± 0.3) or the cut-end correction left out (case 3 becomes case 2: 5.7 mm against 2.1 ±
    1.6) is far outside.
    """
    cases = summary["cases"]
    for case, rates in PAPER_TABLE_II.items():
        for rate, paper in rates.items():
            row = cases[str(case)][rate_key(rate)]
            for name, (mean, std) in zip(("position_error_mm", "prediction_error_mm"), paper):
                sim = row[name][0]
                assert abs(sim - mean) <= std, (case, rate, name, sim, mean, std)
    pos = {(c, r): cases[str(c)][rate_key(r)]["position_error_mm"][0] for c in range(1, 6) for r in (30, 1)}
    # the paper's ordering: the more the model is updated from images, the smaller the error; at 30 Hz
    # 5 < 4 < 3 < 2 (paper 0.4 < 0.6 < 2.1 < 6.1; simulated 0.36 < 0.39 < 2.1 < 5.7).  At 1 Hz the cut-end
    # correction adds little to the UKF in the simulation (0.77 vs 0.78 mm pooled, either way per seed), so
    # there only 4 < 3 < 2 and 5 < 3
    assert pos[5, 30] < pos[4, 30] < pos[3, 30] < pos[2, 30]
    assert pos[4, 1] < pos[3, 1] < pos[2, 1] and pos[5, 1] < pos[3, 1]
    # one image a second: the estimate is up to 1 s old and the tissue moves by mm in that time, so the UKF
    # cases' error is clearly larger than at 30 Hz (paper 1.5 and 1.75 x, simulated 2.0 and 2.1 x pooled and
    # 1.8 and 1.9 x on seed 2); 1.3 x asks for that growth (images at 30 Hz in the "1 Hz" run would give 1.0 x)
    for case in (4, 5):
        assert pos[case, 1] > 1.3 * pos[case, 30], (case, pos[case, 1], pos[case, 30])


@pytest.mark.slow
def test_table_ii_magnitudes_pooled_over_four_seeds(tracking_functions):
    results = [run_tracking(TrackingSettings(seed=s), functions=tracking_functions) for s in TABLE_SEEDS]
    _check_table_ii(summarise(results))


def test_table_ii_magnitudes_on_one_seed(tracking_functions):
    """The cheap variant of test_table_ii_magnitudes_pooled_over_four_seeds: one full insertion, seed 2."""
    _check_table_ii(summarise([run_tracking(TrackingSettings(seed=2), functions=tracking_functions)]))


def test_breathing_with_the_periodic_model_runs_the_predictive_path(tracking_functions):
    from mpc_needle.sim.phantom import PhantomSettings
    s = replace(SHORT, rates_hz=(1.0,), motion_model="periodic", phantom=PhantomSettings(motion="breathing"))
    r = run_tracking(s, cases=(2, 4), functions=tracking_functions)
    run = r.runs[(4, 1.0)]
    # between images the model takes the oscillator's prediction: the offset changes every frame
    changes = np.count_nonzero(np.linalg.norm(np.diff(run.offsets_m, axis=0), axis=1) > 0)
    assert changes > 0.9 * SHORT.frames
    assert run.position_error_m.mean() < r.runs[(2, 1.0)].position_error_m.mean()
    assert np.all(np.isfinite(run.prediction_error_m))


def test_track_with_the_image_tracker_reports_its_errors_against_the_truth(capsys):
    """``track --tracker images`` on a 2 cm insertion: the cases run on tracked frames, and the ``"tracker"``
    object reports every documented field.  Its tip error is against the plant's truth: within the issue's
    medians (0.3 mm median, 0.8 mm p95; measured 0.05 / 0.12 mm on 3 cm), every frame detected."""
    assert main(["track", "--tracker", "images", "--depth", "0.02", "--rates", "30", "--seed", "1", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    t = out["tracker"]
    assert set(t) == {"kind", "tip_error_mm", "tip_lateral_error_mm", "tip_lateral_bias_mm", "point_error_mm",
                      "detection_rate", "undrawable_frames", "full_frame_fallbacks", "roi_area_fraction", "frame_ms",
                      "full_frame_ms", "calibration_rms_px", "refound_after_dropout_frames"}
    assert t["kind"] == "images" and t["detection_rate"] == 1.0 and t["undrawable_frames"] == 0
    assert t["tip_error_mm"]["median"] <= 0.3 and t["tip_error_mm"]["p95"] <= 0.8
    # the error across the insertion axis is a component of the tip's error frame by frame, so also in the median
    assert 0.0 <= t["tip_lateral_error_mm"]["median"] <= t["tip_error_mm"]["median"]
    assert math.isfinite(t["tip_lateral_bias_mm"]) and t["tip_lateral_bias_mm"] >= 0.0
    assert 0 < t["roi_area_fraction"] < 0.05 and 0 < t["calibration_rms_px"] < 0.3
    # the UKF cases see the tracked points: the tip is followed to well under a millimetre
    assert out["cases"]["5"]["30"]["position_error_mm"][0] < 0.5


def test_the_image_tracker_keeps_its_middle_frame_and_draws_it(tracking_functions):
    """The stereo-frame figure of ``track --out`` holds what the tracker saw and did: both images, the search
    region's two edges, the model's predicted needle, the detected centreline and tip, the tracked points."""
    from mpc_needle.plotting.images import plot_stereo_frame

    s = TrackingSettings(seed=2, insertion_depth_m=0.02, rates_hz=(30.0,), tracker_kind="images")
    r = run_tracking(s, cases=(5,), functions=tracking_functions)
    frame = r.stereo_frame
    assert frame.index == s.frames // 2 and frame.result.needle is not None and frame.predicted_m is not None
    fig = plot_stereo_frame(frame)
    front, side = fig.axes
    for ax, cam, name in ((front, frame.rig.front, "front"), (side, frame.rig.side, "side")):
        assert ax.get_title() == f"{name} camera, frame {frame.index}"
        assert (ax.get_xlabel(), ax.get_ylabel()) == ("u (px)", "v (px)")
        assert len(ax.images) == 1 and ax.images[0].get_array().shape == (cam.height_px, cam.width_px)
        lower, upper, model, centreline, tip, points = ax.lines
        band = frame.result.bands[0 if name == "front" else 1]
        np.testing.assert_array_equal(lower.get_ydata(), band.v_px - band.half_width_px)
        np.testing.assert_array_equal(upper.get_ydata(), band.v_px + band.half_width_px)
        assert len(model.get_xdata()) == len(frame.predicted_m)
        assert len(points.get_xdata()) == len(frame.result.needle.points_m) >= 2  # 1 cm deep: 2 or 3 points
    assert [t.get_text() for t in front.get_legend().get_texts()] == [
        "search region", "model (predicted)", "detected centreline", "detected tip", "tracked points (every 5 mm)"]


def test_track_animates_the_tracked_images(tmp_path, capsys):
    """``--animate``: a GIF of every 15th tracked stereo frame (2 cm at 5 mm/s, 30 Hz: frames 0-120, so 9)."""
    from PIL import Image

    gif = tmp_path / "t.gif"
    assert main(["track", "--tracker", "images", "--depth", "0.02", "--rates", "30", "--animate", str(gif),
                 "--quiet"]) == 0
    with Image.open(gif) as im:
        assert im.n_frames == 9
    assert main(["track", "--depth", "0.02", "--animate", str(tmp_path / "p.gif")]) == 2  # points: no images
    assert "--animate" in capsys.readouterr().err


def test_after_a_dropout_the_image_tracker_finds_the_needle_again_within_two_frames(tracking_functions):
    """1.5 s dropouts every 2.5 s (no images at all) while the tissue moves: the tracker's own model has only
    its motion model to go on, the region grows with the random walk's variance, and the first frame after each
    dropout finds the needle, in the region or by the full-frame fallback (the issue asks for 2 frames at most;
    measured: 1 after each)."""
    from mpc_needle.sim.faults import faults_from_names

    faults = replace(faults_from_names("dropouts"), dropout_every_s=2.5, dropout_s=1.5)
    s = TrackingSettings(seed=1, insertion_depth_m=0.04, rates_hz=(30.0,), tracker_kind="images", faults=faults)
    t = run_tracking(s, cases=(5,), functions=tracking_functions).tracker
    assert len(t["refound_after_dropout_frames"]) == 2  # dropouts at 2.5-4 s and 5-6.5 s of the 8 s
    assert max(t["refound_after_dropout_frames"]) <= 2
