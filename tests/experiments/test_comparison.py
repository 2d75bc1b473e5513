"""The controller comparison: independent of the number of workers, and its Markdown, JSON and figure outputs."""

import json
from dataclasses import replace

import matplotlib.image as mpimg
import numpy as np
import pytest

from mpc_needle.experiments.targeting import run_targeting

from .helpers import SHORT


def test_comparison_does_not_depend_on_the_number_of_workers():
    from mpc_needle.experiments.comparison import ComparisonSettings, run_comparison
    base = ComparisonSettings(seeds=2, motions=("manual",), controllers=("reactive",), ukf=(True,),
                              rates_hz=(30.0,), workers=1, base=replace(SHORT, motion="manual", target_depth_m=0.02))
    one = run_comparison(base)
    two = run_comparison(replace(base, workers=2))
    keys = ("targeting_error_mm", "max_tissue_stretch_mm", "model_tip_error_mm", "final_depth_error_mm")
    assert [[t[k] for k in keys] for t in one.trials] == [[t[k] for k in keys] for t in two.trials]


def test_compare_writes_markdown_and_json(tmp_path, tracking_functions):
    from mpc_needle.experiments.comparison import ComparisonSettings, run_comparison
    cs = ComparisonSettings(seeds=1, motions=("still",), controllers=("reactive",), ukf=(True, False),
                            rates_hz=(30.0,), workers=1, base=SHORT)
    res = run_comparison(cs)
    assert len(res.configurations) == 2
    paths = res.save(tmp_path)
    text = paths[0].read_text()
    assert "| still | reactive | on | 30 Hz |" in text and "| still | reactive | off | 30 Hz |" in text
    data = json.loads(paths[1].read_text())
    assert data["configurations"][0]["limits_respected"] is True
    # the saved figure is a PNG of the Fig. 5 figure: two panels of 3.2 x 2.6 in (+0.4 in for the title) at 110 dpi
    assert [p.name for p in paths] == ["compare.md", "compare.json", "compare_series.npz", "fig5_still.png"]
    assert mpimg.imread(paths[3]).shape == (330, 704, 4)
    _check_fig5(res, tracking_functions)


def _check_fig5(res, tracking_functions):
    """The Fig. 5 small multiples of a comparison of the reactive law, UKF on and off, 30 Hz, still tissue
    (SHORT, one seed): one panel per configuration (UKF on first), the seed's model and measured curves."""
    from mpc_needle.plotting.comparison import plot_fig5

    fig = plot_fig5(res, "still")
    assert [a.get_title() for a in res.plot(motion="still").axes] == [a.get_title() for a in fig.axes]
    assert len(fig.axes) == 2 and "still motion" in fig.get_suptitle()
    errors = {t["ukf"]: t["targeting_error_mm"] for t in res.trials}
    top = 1.1e3 * max(float(np.max(ser["axis_distance_model_m"])) for ser in res.series.values())
    for ax, ukf in zip(fig.axes, (True, False)):
        assert (ax.get_xlabel(), ax.get_ylabel()) == ("tip depth (mm)", "tip axis – target (mm)")
        assert ax.get_title() == (f"reactive, UKF {'on' if ukf else 'off'}, 30 Hz\n"
                                  f"error {errors[ukf]:.2f} ± 0.00 mm (1 seeds)")
        # the plot takes 1.1 × (max × 1e3), this 1.1e3 × max: the same product in another order, a few roundings
        # (≤ 5e-16 relative, fl(1.1) included) apart; 1e-14 relative.  The lower limit is set to 0: exact
        assert ax.get_ylim() == pytest.approx((0.0, top), rel=1e-14, abs=0.0)
        measured, model = ax.lines  # the measured curve first (thin), then the model's (same colour)
        ser = res.series[("", "still", "reactive", ukf, 30.0, 0)]
        assert measured.get_color() == model.get_color() and measured.get_linewidth() < model.get_linewidth()
        for line, key in ((model, "axis_distance_model_m"), (measured, "axis_distance_measured_m")):
            np.testing.assert_array_equal(line.get_xdata(), ser["depth_m"] * 1e3)  # mm
            np.testing.assert_array_equal(line.get_ydata(), ser[key] * 1e3)
        # the curve ends where the run stops: the model tip at the 30 mm target depth (within one 1/30 s period
        # at 2 mm/s, 0.067 mm)
        assert 30.0 <= model.get_xdata()[-1] < 30.0 + 2.0 / 30
    # and the series are those of the trial itself: the same run made here directly gives the same numbers
    # (deterministic: same seed, same settings, same code; bitwise)
    direct = run_targeting(replace(SHORT, controller="reactive", ukf=False), functions=tracking_functions).series
    measured, model = fig.axes[1].lines
    for line, key in ((model, "axis_distance_model_m"), (measured, "axis_distance_measured_m")):
        np.testing.assert_array_equal(line.get_xdata(), direct["depth_m"] * 1e3)
        np.testing.assert_array_equal(line.get_ydata(), direct[key] * 1e3)


@pytest.mark.slow  # 13 s (every scenario of sims/scenarios once): CI's time budget
def test_a_suite_runs_every_scenario_and_reports_each_with_a_verdict(tmp_path):
    """``compare --suite``: each scenario file is its own base (motion, target, latency); the grid runs on each;
    compare.md has one section per scenario with its paired table and verdict, and a summary figure each."""
    from mpc_needle.cli import main

    suite = tmp_path / "suite"
    suite.mkdir()
    common = "target_depth_m = 0.02\ntarget_lateral_m = 0.002\n"
    (suite / "near.toml").write_text(f'[scenario]\nmotion = "still"\n{common}')
    (suite / "late.toml").write_text(f'[scenario]\nmotion = "manual"\nimage_latency_s = 0.1\n{common}')
    out = tmp_path / "out"
    assert main(["compare", "--suite", str(suite), "--seeds", "1", "--first-seed", "5", "--rates", "30",
                 "--workers", "1", "--plant", "ideal", "--out", str(out), "--quiet"]) == 0
    doc = json.loads((out / "compare.json").read_text())
    keys = {(c["scenario"], c["motion"], c["controller"], c["ukf"]) for c in doc["configurations"]}
    assert keys == {(sc, m, c, u) for sc, m in (("late", "manual"), ("near", "still"))
                    for c in ("reactive", "predictive") for u in (True, False)}
    assert sorted({t["seed"] for t in doc["trials"]}) == [5]
    assert {t["scenario"] for t in doc["trials"]} == {"late", "near"}
    text = (out / "compare.md").read_text()
    assert "### late (manual motion)" in text and "### near (still motion)" in text
    assert text.count("Verdict: ") == 2 and text.count("Paired difference") == 2
    for name in ("fig5_late.png", "fig5_near.png", "summary_late.png", "summary_near.png"):
        assert (out / name).stat().st_size > 0
    # the saved comparison loads back with every seed's Fig. 5 series (the arrays of compare_series.npz)
    from mpc_needle.experiments.comparison import ComparisonResult

    back = ComparisonResult.load(out)
    assert sorted(back.series) == sorted((sc, m, c, u, 30.0, 5) for sc, m in (("late", "manual"), ("near", "still"))
                                         for c in ("reactive", "predictive") for u in (True, False))
    assert back.configurations == doc["configurations"]
    # the latency reached the trial: its frames arrive 0.1 s after capture
    from mpc_needle.experiments.scenario import load_scenario
    from mpc_needle.experiments.targeting import build_targeting_loop

    loop, _, _ = build_targeting_loop(load_scenario(suite / "late.toml"))
    assert loop.feed.processing_s == 0.1


def test_a_latency_beyond_the_delay_bound_is_refused():
    import pytest

    from mpc_needle.errors import ParameterError
    from mpc_needle.experiments.targeting_settings import TargetingSettings

    with pytest.raises(ParameterError, match="image_latency_s"):
        TargetingSettings(image_latency_s=0.6, max_delay_s=0.5)
    # the image tracker's own processing (one 1/30 s control period) counts toward the delay
    TargetingSettings(image_latency_s=0.49, max_delay_s=0.5)
    with pytest.raises(ParameterError, match="the tracker's own processing"):
        TargetingSettings(image_latency_s=0.49, max_delay_s=0.5, tracker_kind="images")


#: The default robot of the targeting settings (the aggregation reads its limits).
ROBOT = "needle-holder-6dof"


def _row(seed: int, controller: str, stretch_mm: float, bound_mm: float = 6.0) -> dict:
    """A trial summary with the keys the aggregation reads (still tissue, UKF on, 1 Hz)."""
    return {"scenario": "", "motion": "still", "controller": controller, "ukf": True, "rate_hz": 1.0, "seed": seed,
            "targeting_error_mm": 0.1 * (seed + 1), "max_tissue_stretch_mm": stretch_mm, "stretch_bound_mm": bound_mm,
            "model_tip_error_mm": [0.1], "qp_status_counts": {}, "reached": True,
            "end_reason": "target depth reached", "base_path_length_mm": 80.0, "peak_velocity": [0.0] * 6,
            "peak_acceleration": [0.0] * 6, "peak_jerk": [0.0] * 6, "limits_respected": True,
            "clipped_commands": 0, "ruckig_errors": 0}


def test_trials_whose_phantom_stretch_passed_the_safety_bound_are_counted_and_told():
    """The guard keeps the *model's* stretch within the bound; a trial whose phantom stretch went past it (strictly
    above: equal is within) is counted per configuration and named in the verdict, with the largest stretch."""
    from mpc_needle.experiments.comparison import _configuration, paired_differences, verdict

    steps = np.array([1.0, 2.0])
    reactive = [_row(0, "reactive", 5.9), _row(1, "reactive", 6.0)]
    predictive = [_row(0, "predictive", 6.01), _row(1, "predictive", 7.7)]
    configs = [_configuration(("", "still", c, True, 1.0), rows, steps, 0, ROBOT)
               for c, rows in (("reactive", reactive), ("predictive", predictive))]
    assert [c["stretch_past_bound_trials"] for c in configs] == [0, 2]
    assert [c["stretch_bound_mm"] for c in configs] == [6.0, 6.0]
    text = verdict(configs, paired_differences(reactive + predictive))
    assert ("true tissue stretch went past the safety bound, which guards the model's stretch, in 2 of 2 "
            "predictive trials (UKF on, 1 Hz; bound 6 mm, largest 7.70 mm)") in text
    assert "reactive trials (UKF" not in text.split("safety bound")[1]  # the reactive law stayed within
    # rows of earlier versions (no bound recorded): no count, and no claim
    old = [{k: v for k, v in r.items() if k != "stretch_bound_mm"} for r in predictive]
    assert "stretch_past_bound_trials" not in _configuration(("", "still", "predictive", True, 1.0), old, steps, 0,
                                                             ROBOT)


def test_the_sensing_floor_is_the_trackers_systematic_tip_error_and_the_verdict_names_who_sits_on_it():
    """With the image tracker, each configuration carries the mean over its trials of the tracker's systematic tip
    error across the insertion axis (the floor) and of its median error per frame; the verdict states the floor
    averaged over the configurations and names those whose mean error is within AT_FLOOR (1.25×) of that stated
    floor, the boundary included.  Trials without the figures are left out and counted; none at all: no claim."""
    from mpc_needle.experiments.comparison import AT_FLOOR, _configuration, paired_differences, verdict

    steps = np.array([1.0, 2.0])

    def imaged(row: dict, error_mm: float, per_frame_mm: float, bias_mm: float) -> dict:
        return row | {"targeting_error_mm": error_mm,
                      "tracker": {"kind": "images", "tip_lateral_error_mm": {"median": per_frame_mm, "p95": 0.3},
                                  "tip_lateral_bias_mm": bias_mm}}

    # floors (biases) 0.08 and 0.12 mm per configuration, 0.10 mm stated; AT_FLOOR × 0.10 = 0.125 mm
    reactive = [imaged(_row(0, "reactive", 1.0), 0.10, 0.13, 0.07), imaged(_row(1, "reactive", 1.0), 0.15, 0.15, 0.09)]
    predictive = [imaged(_row(0, "predictive", 1.0), 0.12, 0.16, 0.11), imaged(_row(1, "predictive", 1.0), 0.14, 0.18,
                                                                                0.13)]
    configs = [_configuration(("", "still", c, True, 1.0), rows, steps, 0, ROBOT)
               for c, rows in (("reactive", reactive), ("predictive", predictive))]
    assert [c["tracker_tip_lateral_bias_mm"] for c in configs] == pytest.approx([0.08, 0.12], abs=1e-12)
    assert [c["tracker_tip_lateral_error_mm"] for c in configs] == pytest.approx([0.14, 0.17], abs=1e-12)
    assert [c["tracker_floor_trials"] for c in configs] == [2, 2]
    text = verdict(configs, paired_differences(reactive + predictive))
    assert ("sensing floor: the image tracker's mean tip error across the insertion axis was 0.10 mm long (its "
            "systematic part; the median error per frame was 0.15 mm)") in text
    # reactive's mean 0.125 mm is exactly AT_FLOOR × the stated 0.10 mm (within, the boundary included);
    # predictive's 0.13 mm is within 1.25× of its own floor (0.12) but not of the stated one
    assert AT_FLOOR == 1.25
    assert "within 1.25× of it: reactive (UKF on, 1 Hz, 0.12 mm)." in text
    # a trial whose needle was never found has no figures: left out of the mean, and counted
    lost = reactive[:1] + [reactive[1] | {"tracker": {"kind": "images", "tip_lateral_error_mm":
                                                      {"median": None, "p95": None}, "tip_lateral_bias_mm": None}}]
    c = _configuration(("", "still", "reactive", True, 1.0), lost, steps, 0, ROBOT)
    assert c["tracker_tip_lateral_bias_mm"] == pytest.approx(0.07) and c["tracker_floor_trials"] == 1
    assert "(1 trials without the tracker's figures left out)" in verdict([c], {})
    points = [_row(0, "reactive", 1.0), _row(1, "reactive", 1.0)]
    plain = _configuration(("", "still", "reactive", True, 1.0), points, steps, 0, ROBOT)
    assert "tracker_tip_lateral_bias_mm" not in plain and "sensing floor" not in verdict([plain], {})


def test_the_lateral_tip_errors_are_the_parts_across_the_insertion_axis_and_the_bias_their_mean():
    """Known misses: one along the normal has no part across it; (3, 4, 7) mm across +z is 5 mm; a tilted normal
    takes its own perpendicular part; misses ±v average to no bias, and a constant miss is all bias.  Exact to
    round-off (1e-15 relative)."""
    from mpc_needle.sim.image_pipeline import lateral_tip_errors

    z = np.array([0.0, 0.0, 1.0])
    lengths, bias = lateral_tip_errors(np.array([[0.0, 0.0, 2e-3], [3e-3, 4e-3, 7e-3]]), z)
    np.testing.assert_allclose(lengths, [0.0, 5e-3], rtol=1e-15, atol=1e-18)
    assert bias == pytest.approx(np.hypot(1.5e-3, 2e-3), rel=1e-15)
    n = np.array([1.0, 0.0, 1.0]) / np.sqrt(2.0)
    lengths, _ = lateral_tip_errors(np.array([[1e-3, 0.0, 1e-3], [1e-3, 0.0, -1e-3]]), n)
    np.testing.assert_allclose(lengths, [0.0, np.sqrt(2.0) * 1e-3], rtol=1e-15, atol=1e-18)
    v = np.array([1e-4, -2e-4, 5e-5])
    assert lateral_tip_errors(np.array([v, -v]), z)[1] == pytest.approx(0.0, abs=1e-20)
    assert lateral_tip_errors(np.array([v, v, v]), z)[1] == pytest.approx(np.hypot(1e-4, 2e-4), rel=1e-15)
    assert lateral_tip_errors(np.zeros((0, 3)), z)[1] is None


def _floor_rows(controller: str, errors_mm, floors_mm=None, oracle: bool = False) -> list[dict]:
    rows = []
    for seed, e in enumerate(errors_mm):
        r = _row(seed, controller, 1.0)
        r.update(targeting_error_mm=e, oracle=oracle)
        if floors_mm is not None:
            r["perception_floor_mm"] = floors_mm[seed]
        rows.append(r)
    return rows


def _rule2_case(reactive_mm, predictive_mm, oracle_mm, floors_mm):
    from mpc_needle.experiments.comparison import _configuration, config_key, paired_differences, rule2, verdict

    steps = np.array([1.0])
    groups = {"reactive": _floor_rows("reactive", reactive_mm, floors_mm),
              "predictive": _floor_rows("predictive", predictive_mm, floors_mm),
              "oracle": _floor_rows("predictive", oracle_mm, oracle=True)}
    configs = [_configuration(config_key(rows[0]), rows, steps, 0, ROBOT) for rows in groups.values()]
    assert [c["controller"] for c in configs] == ["reactive", "predictive", "oracle"]
    paired = paired_differences([r for rows in groups.values() for r in rows])
    return rule2(configs, paired), verdict(configs, paired)


def test_rule2_near_the_floor_asks_for_non_inferiority():
    """Reactive 0.30 mm against a floor of max(oracle 0.22, perception 0.25) = 0.25 mm: within 1.5×, so the
    predictive controller must be non-inferior; paired +0.04 ± SE 0.0 mm is within the 0.05 mm margin (met), +0.10
    is not (NOT met).  The figures are the hand-computed means of the rows."""
    checks, text = _rule2_case([0.3, 0.3], [0.34, 0.34], [0.2, 0.24], [0.25, 0.25])
    (c,) = checks
    assert c["test"] == "non-inferior" and c["floor_mm"] == pytest.approx(0.25, abs=1e-12)
    assert c["difference_mm"] == pytest.approx(0.04, abs=1e-12) and c["allowed_mm"] == 0.05 and c["passed"]
    assert "rule 2: UKF on at 1 Hz: floor 0.25 mm (oracle 0.22, perception 0.25)" in text and " met" in text
    checks, text = _rule2_case([0.3, 0.3], [0.4, 0.4], [0.2, 0.24], [0.25, 0.25])
    assert not checks[0]["passed"] and "NOT met" in text


def test_rule2_far_from_the_floor_asks_to_close_half_the_gap():
    """Reactive 2.0 mm, oracle 0.4 mm (the larger floor; perception 0.3): reactive is above 1.5× it, so the
    predictive controller must close >= 50 % of the 1.6 mm gap: 1.1 mm closes (2.0 - 1.1) / 1.6 = 56 % (met),
    1.3 mm closes 44 % (NOT met)."""
    checks, _ = _rule2_case([2.0, 2.0], [1.1, 1.1], [0.4, 0.4], [0.3, 0.3])
    assert checks[0]["test"] == "closes the gap" and checks[0]["floor_mm"] == pytest.approx(0.4)
    assert checks[0]["gap_closed"] == pytest.approx(0.9 / 1.6) and checks[0]["passed"]
    checks, text = _rule2_case([2.0, 2.0], [1.3, 1.3], [0.4, 0.4], [0.3, 0.3])
    assert checks[0]["gap_closed"] == pytest.approx(0.7 / 1.6) and not checks[0]["passed"]
    assert "closes 44 % of the gap (≥ 50 %) NOT met" in text


def test_without_an_oracle_there_is_no_rule2_verdict():
    from mpc_needle.experiments.comparison import _configuration, paired_differences, rule2

    rows = _floor_rows("reactive", [0.3, 0.3]) + _floor_rows("predictive", [0.2, 0.2])
    configs = [_configuration(("", "still", c, True, 1.0), [r for r in rows if r["controller"] == c],
                              np.array([1.0]), 0, ROBOT) for c in ("reactive", "predictive")]
    assert rule2(configs, paired_differences(rows)) == []


def test_floors_add_one_oracle_configuration_per_scenario():
    """``floors``: per motion and seed, one predictive oracle trial (no UKF, the first rate), reported as its own
    configuration (controller "oracle") and left out of the paired differences."""
    from mpc_needle.experiments.comparison import ComparisonSettings, format_markdown, run_comparison

    cs = ComparisonSettings(seeds=1, motions=("still",), controllers=("reactive", "predictive"), ukf=(True,),
                            rates_hz=(30.0,), workers=1, base=SHORT, floors=True)
    trials = cs.trials()
    assert [(t.controller, t.oracle, t.ukf) for t in trials] == [("reactive", False, True),
                                                                  ("predictive", False, True),
                                                                  ("predictive", True, False)]
    res = run_comparison(cs, quiet=True)
    assert [c["controller"] for c in res.configurations] == ["reactive", "predictive", "oracle"]
    assert res.trials[2]["oracle"] and res.configurations[2]["perception_floor_mm"] < 1e-12
    assert "rule 2: " not in format_markdown(res)  # one seed: no SE, no verdict


def test_the_suite_summary_has_one_row_per_configuration_with_its_paired_difference_and_rule2():
    """The rule-2 case above (reactive 0.30 mm, predictive 0.34 mm, floor 0.25 mm) as the headline table: one row
    (the oracle is a column, not a row), the hand-computed means, successes out of 2, the paired difference
    +0.04 ± 0.00 mm and the verdict with its margin."""
    from types import SimpleNamespace

    from mpc_needle.experiments.comparison import _configuration, config_key, suite_summary

    groups = [_floor_rows("reactive", [0.3, 0.3], [0.25, 0.25]), _floor_rows("predictive", [0.34, 0.34],
                                                                             [0.25, 0.25]),
              _floor_rows("predictive", [0.2, 0.24], oracle=True)]
    res = SimpleNamespace(trials=[r for rows in groups for r in rows],
                          configurations=[_configuration(config_key(rows[0]), rows, np.array([1.0]), 0, ROBOT)
                                          for rows in groups])
    header, rule, *rows = suite_summary(res).splitlines()
    assert header.count("|") == rule.count("|") == 11 and len(rows) == 1
    assert rows[0] == ("| still | on | 1 Hz | 0.30 ± 0.00 | 2/2 | 0.34 ± 0.00 | 2/2 | +0.04 ± 0.00 | 0.22 / 0.25 | "
                       "met (non-inferior: +0.04 ≤ 0.05) |")
