"""Closed-loop targeting in still tissue (the paper's scenario, both controllers) and the ``target`` command line."""

import json
import math
from dataclasses import replace

import numpy as np
import pytest

from mpc_needle.cli import main
from mpc_needle.errors import ParameterError
from mpc_needle.experiments.targeting import run_targeting
from mpc_needle.experiments.targeting_settings import TargetingSettings

from .helpers import SHORT


@pytest.mark.parametrize("controller", ["reactive", "predictive"])
def test_still_tissue_target_reached_within_half_a_millimetre(controller, tracking_functions):
    # the paper's scenario: 8 cm deep, 4 mm off the initial axis, seed 0
    r = run_targeting(TargetingSettings(controller=controller, motion="still", seed=0), functions=tracking_functions)
    assert r.end_reason == "target depth reached"
    assert r.targeting_error_m < 0.5e-3
    assert r.motion["limits_respected"]
    s = r.summary()
    assert s["qp_status_counts"].get("stopped") == 1
    assert abs(s["final_depth_error_mm"]) < 0.5
    if controller == "predictive":
        assert s["qp_status_counts"].get("solved", 0) > 0.95 * (len(r.qp_status) - 1)
    else:  # the reactive law stays within the tissue-stretch bound here: the guard never changes a command
        assert s["stretch_limited_steps"] == 0 and s["max_model_stretch_mm"] < s["stretch_bound_mm"]
    json.dumps(s, allow_nan=False)


def test_reactive_closed_loop_converges_on_a_still_straight_case(tracking_functions):
    """Reactive law, still tissue, no UKF and no visual tip correction (``tip_bias_time_s = 0``: the law on the
    model alone), target 3 cm deep and 2 mm off the initial axis (SHORT, seed 0)."""
    r = run_targeting(replace(SHORT, controller="reactive", ukf=False, tip_bias_time_s=0.0),
                      functions=tracking_functions)
    assert r.end_reason == "target depth reached"
    s = r.series
    after = s["depth_m"] >= 0.01  # after the first centimetre
    e = s["axis_distance_model_m"][after]
    assert e[0] > 1e-3  # the bevel has pulled the tip axis away meanwhile (1.2 mm): something to correct
    # Without the UKF and the tip correction the model is driven by odometry only: no camera noise reaches what
    # the controller steers, so the distance from the target to the model tip's axis is a deterministic
    # function of the robot's path, and the law (tip velocity aimed at the target) shrinks it at every control
    # period: strictly, no tolerance (the smallest decrease measured is 0.8 µm per period)
    assert np.all(np.diff(e) < 0)
    # and it converges: at the target depth the axis passes within 10 µm of the target (1 % of the 1 mm reach
    # tolerance; measured 0.2 µm)
    assert e[-1] < 1e-5
    # at the nominal speed: the model tip closes in on the target at 2 mm/s.  Taken over windows of 3 control
    # periods, which are exactly 100 ticks of the 1 kHz servo (a 1/30 s period gets 33, 33 or 34 ticks: per
    # period the rate alternates 1.98 / 2.04 mm/s), while the tip is more than 0.5 mm from the target (closer,
    # the distance falls slower than the speed as the tip passes beside it).  Measured 1.9978-2.0003 mm/s; 1 %
    # allowed for ruckig's lag behind a command that turns a little every period
    dist = np.linalg.norm(r.target_m - s["model_tips_m"][after], axis=1)
    dist = dist[: np.argmax(dist < 0.5e-3)]
    rate = -np.diff(dist[::3]) / (3 / SHORT.control_rate_hz)
    assert len(rate) > 50 and np.all(np.abs(rate - 2e-3) < 0.01 * 2e-3)
    # the true tip (the phantom: its own K_T and finer model) ends within the 1 mm reach tolerance
    assert r.reached


def test_target_cli_json(capsys):
    """``target`` on its defaults runs in compare's default plant, the realistic one; ``success`` is reached, no
    clearance violation (no obstacle here) and the phantom's stretch within the bound."""
    assert main(["target", "--controller", "reactive", "--motion", "still", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out) >= {"targeting_error_mm", "reached", "success", "max_tissue_stretch_mm", "controller_ms",
                        "qp_status_counts", "limits_respected", "max_model_stretch_mm", "stretch_bound_mm",
                        "stretch_limited_steps", "braked_ticks"}
    assert out["reached"] and out["limits_respected"]
    assert out["success"] == (out["max_tissue_stretch_mm"] <= out["stretch_bound_mm"])
    assert out["phantom"]["plant"]["preset"] == "realistic"


def test_target_cli_rejects_a_rate_that_does_not_divide_30(capsys):
    assert main(["target", "--rate", "7"]) == 2
    assert "rate" in capsys.readouterr().err


def test_the_closed_loop_reaches_the_target_with_the_image_tracker(tracking_functions, tmp_path):
    """Still tissue, the reactive law, UKF at 30 Hz, frames from rendered images: the paper's still case reaches
    its target (within the 1 mm reach tolerance; measured 0.1 mm on 3 cm), the image tracker reports its errors
    against the truth, and the saved run loads with them."""
    from mpc_needle.experiments.targeting_result import TargetingResult

    s = replace(SHORT, controller="reactive", tracker_kind="images")
    r = run_targeting(s, functions=tracking_functions)
    assert r.reached and r.targeting_error_m < 1e-3
    t = r.summary()["tracker"]
    assert t["kind"] == "images" and t["detection_rate"] == 1.0 and t["tip_error_mm"]["median"] < 0.3
    # the UKF's prediction guided the search: a region of a few percent of the pixels, not the whole images
    assert 0 < t["roi_area_fraction"] < 0.05
    r.save(tmp_path, figures=False)
    assert TargetingResult.load(tmp_path / f"{r.name}.json").tracker == r.tracker


def test_scenario_files_take_the_tracker(tmp_path):
    from mpc_needle.experiments.scenario import load_scenario

    f = tmp_path / "s.toml"
    f.write_text('[scenario]\ndescription = "images"\ntracker_kind = "images"\n')
    assert load_scenario(f).tracker_kind == "images"
    f.write_text('[scenario]\ndescription = "bad"\ntracker_kind = "cameras"\n')
    with pytest.raises(ParameterError, match="tracker_kind"):
        load_scenario(f)


def test_without_the_ukf_the_image_tracker_searches_whole_images_and_reports_no_nan(tracking_functions):
    """No UKF, so no prediction: every frame is searched in full, the full-frame comparison is not measured, and
    the summary says so with nulls (JSON without NaN)."""
    s = replace(SHORT, controller="reactive", tracker_kind="images", ukf=False, target_depth_m=0.015)
    t = run_targeting(s, functions=tracking_functions).summary()
    json.dumps(t, allow_nan=False)
    assert t["tracker"]["roi_area_fraction"] == 1.0 and t["tracker"]["full_frame_ms"] == {"median": None, "p95": None}


def test_without_the_ukf_the_tip_velocity_comes_from_visual_feedback(tracking_functions):
    """Paper eq. 14: v_t points from the *measured* tip to the target, with or without the UKF.

    Manual motion, no UKF, reactive law, 3 cm deep and 2 mm off-axis (SHORT, seed 0).  The model never learns
    where the tissue went, so aimed by the model alone (``tip_bias_time_s = 0``) the real tip ends 3.9 mm from
    the target (measured); with the visual tip correction it reaches it (measured 0.03 mm; the reach tolerance
    is 1 mm).  The threshold of 2 mm for the model alone is half of what it measures: the motion is what
    separates the two, not the seed's noise."""
    base = replace(SHORT, motion="manual", controller="reactive", ukf=False)
    fed = run_targeting(base, functions=tracking_functions)
    blind = run_targeting(replace(base, tip_bias_time_s=0.0), functions=tracking_functions)
    assert fed.reached and fed.targeting_error_m < 1e-3
    assert blind.targeting_error_m > 2e-3
    # the frames reached the loop: the measured tips are recorded at the imaging rate
    assert np.isfinite(fed.series["measured_tips_m"]).all(axis=1).sum() > 0.5 * len(fed.series["times_s"])


def test_without_the_ukf_the_stretch_checks_place_the_tissue_at_the_measured_tip(tracking_functions):
    """The safety guard of a model no filter updates bounds the stretch with the model's tissue placed where its
    tip meets the measured tip (:func:`~mpc_needle.estimation.tip_placement.tissue_offset_for_tip`); with the
    UKF it bounds the model's own.  Manual motion moves the tissue by millimetres: the placement follows it
    (more than 0.1 mm, measured 4.3 mm at the end), laterally only."""
    from mpc_needle.experiments.targeting import build_targeting_loop

    base = replace(SHORT, motion="manual", controller="reactive")
    loop, _, _ = build_targeting_loop(replace(base, ukf=False), tracking_functions)
    while not loop.done:
        loop.step()
    placed = loop.stretch_offset_m
    assert placed is not None and np.linalg.norm(placed) > 1e-4
    assert abs(float(loop.model.surface_normal @ placed)) < 1e-15
    assert np.array_equal(loop.model.tissue_offset, np.zeros(3))  # the model itself is not updated
    loop, _, _ = build_targeting_loop(replace(base, ukf=True), tracking_functions)
    loop.step()
    assert loop.stretch_offset_m is None


def test_a_target_in_the_tissue_moves_with_it_and_the_error_is_taken_where_it_is(tracking_functions):
    """``target_moves``: the target is a tissue point (breathing motion, SHORT, seed 0).  The loop aims at its
    measurement (the true target at the frame's capture plus the tracker's noise), the error is taken against
    its true position at the end, which is the phantom's displacement of the rest target; both reference values
    come from the phantom itself."""
    from mpc_needle.experiments.targeting import build_targeting_loop

    s = replace(SHORT, motion="breathing", controller="reactive", target_moves=True)
    loop, _, _ = build_targeting_loop(s, tracking_functions)
    rest = loop.target_m.copy()
    while not loop.done:
        loop.step()
    t_end = loop.recorder.series.last("times_s")
    truth = loop.plant.displace(rest, t_end)
    assert np.linalg.norm(truth - rest) > 1e-4  # breathing moved it (measured 0.97 mm at the end)
    # the aim is a measurement of a recent true position: within 5 sigma of the noise (0.25 mm) plus the
    # motion over one image period and the frame's age (breathing at < 10 mm/s: < 0.7 mm)
    assert np.linalg.norm(loop.target_m - truth) < 5 * s.tracker.noise_std_m + 0.7e-3
    r = run_targeting(s, functions=tracking_functions)
    tip = r.series["true_tips_m"][-1]
    n = loop.plant.surface_normal
    d = tip - truth
    assert abs(r.targeting_error_m - np.linalg.norm(d - (d @ n) * n)) < 1e-15  # the same run, deterministic


def test_obstacle_clearance_is_counted_along_the_inserted_needle(tracking_functions):
    """A sphere on the reactive law's path (SHORT: 3 cm deep, 2 mm off-axis; the tip passes about 1 mm off-axis
    at 1.5 cm) is crossed: negative clearance, violations counted.  One 15 mm off-axis is never approached: its
    clearance is its distance from a needle that stays within 2.5 mm of the axis, minus the two radii.  Without
    an obstacle both figures are null."""
    base = replace(SHORT, controller="reactive")
    hit = run_targeting(replace(base, obstacle_radius_m=5e-4, obstacle_depth_m=0.015, obstacle_lateral_m=1e-3),
                        functions=tracking_functions).summary()
    assert hit["min_obstacle_clearance_mm"] < 0 and hit["clearance_violation_steps"] > 0
    far = run_targeting(replace(base, obstacle_radius_m=5e-4, obstacle_depth_m=0.015, obstacle_lateral_m=0.015),
                        functions=tracking_functions).summary()
    od = 0.5 * 0.70  # the needle's radius, mm (chiba-22g; SHORT is the ideal plant: no diameter error)
    assert 15.0 - 2.5 - 0.5 - od - 0.05 < far["min_obstacle_clearance_mm"] < 15.0 - 0.5 - od + 0.05
    assert far["clearance_violation_steps"] == 0
    none = run_targeting(base, functions=tracking_functions).summary()
    assert none["min_obstacle_clearance_mm"] is None and none["clearance_violation_steps"] is None


@pytest.mark.slow  # 18 s (two 8 cm trials with images): CI's time budget; the suite's obstacle scenario measures it
def test_the_predictive_controller_plans_around_the_obstacle_the_reactive_law_crosses(tracking_functions):
    """The obstacle of the previous test, on the reactive law's path (the reactive law crosses it: closest -0.75 mm,
    248 periods inside the required 0.5 mm): the MPC, told of it, keeps the needle out along its whole inserted
    length.  Measured: closest 0.94 mm, no period inside the required clearance (0.497 mm and 3 periods with the
    earlier 0.2 mm margin and 3 mm planning bound); asserted: at least 0.45 mm (the plan keeps 0.4 mm more than
    required, less the model's tip error) and no more than a twentieth of the reactive law's violations.  It
    then reaches this short run's target (0.12 mm, not asserted; 1.4 mm off with the 3 mm bound, which held the
    plan on the far side of the obstacle).  The loop
    measures the obstacle's centre in each frame like a moving target: within 5 σ of the tracker's noise of the
    truth (still tissue: the centre at rest)."""
    from mpc_needle.experiments.targeting import build_targeting_loop

    s = replace(SHORT, controller="predictive", obstacle_radius_m=5e-4, obstacle_depth_m=0.015,
                obstacle_lateral_m=1e-3)
    r = run_targeting(s, functions=tracking_functions).summary()
    assert r["min_obstacle_clearance_mm"] >= 0.45 and r["clearance_violation_steps"] <= 248 // 20
    loop, _, _ = build_targeting_loop(s, tracking_functions)
    for _ in range(3):
        loop.step()
    centre = s.obstacle_centre(loop.plant.surface_point, loop.plant.surface_normal)
    assert np.linalg.norm(loop.obstacle_m - centre) < 5 * math.sqrt(3) * s.tracker.noise_std_m


def test_tissue_points_are_averaged_in_the_estimated_tissue_frame_over_their_window(tracking_functions):
    """With the UKF, the loop's target (breathing, the target a tissue point) and obstacle are the mean of the
    window's detections, each minus the UKF's translation at its capture, plus the translation now.  Frames
    arrive 0.2 s after capture and the UKF predicts motion (constant velocity), so the translations at capture,
    at arrival and now all differ: each detection must go in with the one at its capture (checked as it is
    added), and the result is recomputed here from what went in; the same operations in the same order, so
    bitwise equal.  Between frames the averaged aim moves with the estimate; with a 0 s window, or without the
    UKF, the newest detection is held (no track, the aim constant between frames)."""
    from mpc_needle.estimation.tissue_point import TissuePointTrack
    from mpc_needle.experiments.targeting import build_targeting_loop

    s = replace(SHORT, motion="breathing", controller="reactive", rate_hz=10.0, target_moves=True,
                motion_model="constant-velocity", image_latency_s=0.2, obstacle_radius_m=5e-4,
                obstacle_depth_m=0.015, obstacle_lateral_m=0.015, tissue_point_window_s=0.5)
    loop, _, _ = build_targeting_loop(s, tracking_functions)
    seen = {"target": [], "obstacle": []}
    for name, track in (("target", loop._target_track), ("obstacle", loop._obstacle_track)):
        assert isinstance(track, TissuePointTrack) and track.window_s == 0.5
        add = track.add

        def recording(capture_s, detected_m, translation_m, _add=add, _seen=seen[name]):
            assert np.array_equal(translation_m, loop.updater.offset_at(capture_s))  # at capture, not now
            assert loop.time_s - capture_s > 0.15  # the frame came late
            _seen.append((capture_s, np.array(detected_m), np.array(translation_m)))
            _add(capture_s, detected_m, translation_m)

        track.add = recording
    aims = []
    for _ in range(45):  # 1.5 s: captures every 0.1 s, the last arrived captured at 1.2 s; 6 in each window
        loop.step()
        aims.append(loop.target_m.copy())
    # the period just run, as the loop computes its time (periods × period_s; loop.time_s - period_s is another
    # expression of it, equal only to rounding)
    t_now = (loop.periods - 1) * loop.period_s
    for name, value in (("target", loop.target_m), ("obstacle", loop.obstacle_m)):
        kept = [d - o for c, d, o in seen[name] if c >= seen[name][-1][0] - 0.5 - 1e-9]
        assert len(seen[name]) == 13 and len(kept) == 6
        assert np.array_equal(value, np.mean(kept, axis=0) + loop.updater.offset_at(t_now))
    assert not np.array_equal(aims[-1], aims[-2])  # no frame arrived in the last period: the estimate moved it
    for held in (replace(s, tissue_point_window_s=0.0), replace(s, ukf=False)):
        loop, _, _ = build_targeting_loop(held, tracking_functions)
        assert loop._target_track is None and loop._obstacle_track is None
        aims = []
        for _ in range(45):
            loop.step()
            aims.append(loop.target_m.copy())
        changes = [k for k, (a, b) in enumerate(zip(aims, aims[1:])) if not np.array_equal(a, b)]
        assert changes == list(range(5, 44, 3))  # only as a frame arrives: 13 of them, every third period
    with pytest.raises(ParameterError, match="tissue_point_window_s"):
        replace(s, tissue_point_window_s=-1.0)


def test_the_mpc_plans_round_an_obstacle_within_the_runs_safety_bound(tracking_functions):
    """With an obstacle the MPC's plan takes its 5 mm obstacle bound, but never more than the run's safety bound:
    with a 3 mm safety bound it plans to 3 mm and the run knows it plans at the bound (its stretch rows then
    count toward "unreachable"); a safety bound within the MPC's own stretch margin is refused, naming it."""
    from mpc_needle.experiments.targeting import build_targeting_loop

    s = replace(SHORT, controller="predictive", obstacle_radius_m=5e-4, obstacle_depth_m=0.015,
                obstacle_lateral_m=1e-3)
    loop, _, _ = build_targeting_loop(s, tracking_functions)
    assert loop.controller.planning_bound_m == 5e-3 and not loop.plans_at_bound
    loop, _, _ = build_targeting_loop(replace(s, max_stretch_m=3e-3), tracking_functions)
    assert loop.controller.planning_bound_m == 3e-3 and loop.plans_at_bound
    with pytest.raises(ParameterError, match="max_stretch_m"):
        build_targeting_loop(replace(s, max_stretch_m=1e-4), tracking_functions)


def test_a_frame_without_points_records_no_measured_tip(tracking_functions):
    """A frame where the image tracker lost the needle (no points) is recorded as no measurement: NaN measured
    tip and tip-axis distance, not a crash (found in the suite: lateral-8mm, seed 218)."""
    from mpc_needle.estimation.model_updater import ModelUpdate
    from mpc_needle.experiments.targeting import build_targeting_loop
    from mpc_needle.sim.camera_feed import FeedStep
    from mpc_needle.sim.frames import Frame

    loop, _, recorder = build_targeting_loop(SHORT, tracking_functions)
    loop.step()
    lost = Frame(loop.time_s, loop.time_s, np.zeros((0, 3)), np.zeros(0))
    recorder.record_state(loop, FeedStep(lost, None, ()), ModelUpdate((), ()))
    assert np.isnan(recorder.series.last("measured_tips_m")).all()
    assert np.isnan(recorder.series.last("axis_distance_measured_m"))
    assert np.isfinite(recorder.series.last("model_tips_m")).all()


def test_frames_the_renderer_cannot_draw_are_skipped_and_counted(tracking_functions, monkeypatch):
    """A needle bent or tilted beyond what the renderer draws (UndrawableNeedle) costs the frame, not the run:
    from the third frame on every render fails, the loop goes on without measurements, and the tracker's summary
    counts the frames (detection rate below 1, no NaN in its figures)."""
    from mpc_needle.experiments.targeting import build_targeting_loop
    from mpc_needle.sim.renderer import UndrawableNeedle

    s = replace(SHORT, controller="reactive", tracker_kind="images")
    loop, _, _ = build_targeting_loop(s, tracking_functions)
    pipeline = loop.feed.tracker
    calls = {"n": 0}
    render = pipeline.renderer.render

    def failing(points, diameter):
        calls["n"] += 1
        if calls["n"] > 2:
            raise UndrawableNeedle("needle points", "tilted beyond 60°", "a needle within 60° of the insertion axis")
        return render(points, diameter)

    monkeypatch.setattr(pipeline.renderer, "render", failing)
    for _ in range(40):
        loop.step()
    t = pipeline.summary()
    assert t["undrawable_frames"] == calls["n"] - 2 > 0
    assert t["detection_rate"] == pytest.approx(2 / (calls["n"]))
    assert all(v is None or math.isfinite(v) for v in (t["tip_lateral_bias_mm"], t["tip_error_mm"]["median"]))


def test_the_oracle_gives_the_controller_the_plants_truth(tracking_functions):
    """``oracle``: every period the model carries the plant's translation at the tip, the tip correction is the
    true tip minus the model tip, the target is where it truly is, nothing is captured, and the forecast is the
    plant's own motion ahead (realistic plant, breathing, the target in the tissue)."""
    from mpc_needle.experiments.targeting import build_targeting_loop
    from mpc_needle.sim.plant_settings import PLANT_PRESETS

    s = replace(SHORT, motion="breathing", target_moves=True, oracle=True,
                phantom=replace(SHORT.phantom, plant=PLANT_PRESETS["realistic"]))
    loop, _, _ = build_targeting_loop(s, tracking_functions)
    assert loop.updater.estimator is None and loop.oracle
    for _ in range(40):
        loop.step()
        plant, model = loop.plant, loop.model
        t = (loop.periods - 1) * loop.period_s  # the period just run, as time_s gave it
        # the same values handed over (bitwise: a copy, not a computation)
        np.testing.assert_array_equal(model.tissue_offset, plant.offset)
        np.testing.assert_array_equal(loop.tip_bias.bias_m, plant.tip - model.state.tip)
        np.testing.assert_array_equal(loop.target_m, loop.true_target_m(t))
        assert not loop.last_feed.arrived
        # the forecast now is the plant's translation at the tip: M r + b - r against tip - r for the tip's rest
        # point r = M^-1 (tip - b), two expressions of the same 1e-3 m vector (rounding: 1e-15 m)
        np.testing.assert_allclose(plant.motion_ahead(t)(0.0), plant.offset, rtol=0, atol=1e-15)
    # the forecast follows the plant's field: ahead by 0.5 s is the field's displacement of that point then
    t0 = loop.time_s - loop.period_s
    rest = loop.plant.model.rest_point(loop.plant.tip)
    np.testing.assert_array_equal(loop.plant.motion_ahead(t0)(0.5), loop.plant.displace(rest, t0 + 0.5) - rest)
    r = run_targeting(s, functions=tracking_functions)
    assert r.summary()["oracle"] and not r.summary()["ukf"]
    assert r.reached and r.targeting_error_m < 1e-3  # the truth given, this short case is reached


def test_an_oracle_loop_refuses_an_estimator(tracking_functions):
    from mpc_needle.experiments.closed_loop import ClosedLoop
    from mpc_needle.experiments.targeting import build_targeting_loop

    loop, _, _ = build_targeting_loop(SHORT, tracking_functions)  # with the UKF
    with pytest.raises(ValueError, match="oracle"):
        ClosedLoop(loop.base, loop.plant, loop.feed, loop.updater, period_s=loop.period_s, oracle=True)


def test_the_perception_floor_is_the_estimates_error_at_the_end(tracking_functions):
    """``perception_floor_mm``: across the normal, (true tip - true target) - (model tip + correction - aim),
    computed by hand from the same deterministic run's loop; 0 for the oracle (its estimate is the truth)."""
    from mpc_needle.experiments.blas import one_blas_thread
    from mpc_needle.experiments.targeting import build_targeting_loop

    s = replace(SHORT, motion="manual", rate_hz=1.0)

    @one_blas_thread  # as run_targeting runs: the same arithmetic
    def run_loop():
        loop, _, _ = build_targeting_loop(s, tracking_functions)
        while not loop.done:
            loop.step()
        return loop

    loop = run_loop()
    n = loop.plant.surface_normal
    e = (loop.plant.tip - loop.true_target_m()) - (loop.model.state.tip + loop.tip_bias.bias_m - loop.target_m)
    by_hand = np.linalg.norm(e - (e @ n) * n)
    r = run_targeting(s, functions=tracking_functions)
    # the same run; the library projects with the lateral basis, the hand with the normal (rounding: 1e-15 m)
    assert r.perception_floor_m == pytest.approx(by_hand, abs=1e-15)
    assert 0.0 < r.perception_floor_m < 2e-3
    assert r.summary()["perception_floor_mm"] == round(r.perception_floor_m * 1e3, 4)
    oracle = run_targeting(replace(s, oracle=True), functions=tracking_functions)
    assert oracle.perception_floor_m < 1e-15


def test_the_measured_tip_direction_is_a_line_fit_over_the_last_20_mm():
    """Paper Fig. 5's measured curve: five points 5 mm apart along a straight needle give its axis to round-off;
    along a circular arc of radius ρ, the least-squares line is the tangent at the points' mean arc length,
    10 mm / ρ off the tip's, to second order (2 % here); isotropic noise σ = 0.2 mm per point turns it by
    √2 σ / √Σ(s − s̄)² = √2 · 0.2 / √250 ≈ 0.018 rad rms (the slope's standard error in each of the two directions
    across the shaft), against √2 · √2 σ / 5 mm ≈ 0.08 rad for two points; with fewer than three points within
    the fitted length, the fallback (the shaft's axis)."""
    from mpc_needle.experiments.targeting_recorder import DIRECTION_FIT_LENGTH_M, measured_direction

    assert 0.020 < DIRECTION_FIT_LENGTH_M < 0.025              # five points 5 mm apart, not six
    s = np.arange(0.0, 0.06, 0.005)                            # arc lengths from the tip, m (tip first)
    axis = np.array([0.3, 0.0, 1.0]) / np.hypot(0.3, 1.0)
    straight = np.array([0.01, 0.0, 0.05]) - s[:, None] * axis
    np.testing.assert_allclose(measured_direction(straight, -axis), axis, atol=1e-12)
    rho = 0.5                                                  # m; tip tangent +z, bending toward +x behind it
    arc = np.column_stack([rho * (1 - np.cos(s / rho)), np.zeros_like(s), -rho * np.sin(s / rho)])
    d = measured_direction(arc, np.array([0.0, 0.0, 1.0]))
    assert d[2] > 0 and math.atan2(-d[0], d[2]) == pytest.approx(0.010 / rho, rel=0.02)
    rng = np.random.default_rng(0)
    angles = [math.acos(min(1.0, measured_direction(straight + rng.normal(0, 2e-4, straight.shape), axis) @ axis))
              for _ in range(400)]
    # 400 draws: the rms is within ±10 % of 0.0179 rad with a margin of over 3 standard errors (2.5 % each)
    assert np.sqrt(np.mean(np.square(angles))) == pytest.approx(np.sqrt(2) * 2e-4 / np.sqrt(2.5e-4), rel=0.1)
    fallback = np.array([0.0, 0.0, 1.0])
    assert measured_direction(straight[:2], fallback) is fallback
    assert measured_direction(straight[[0, 1, 5]], fallback) is fallback  # the third point is 25 mm back
