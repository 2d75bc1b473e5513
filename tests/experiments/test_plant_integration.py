"""The plant presets reach every command and file: --plant, [plant] tables, sweep grids, the closed loop."""

import json
from dataclasses import replace

import numpy as np
import pytest

from mpc_needle.cli import build_parser, main
from mpc_needle.errors import ParameterError
from mpc_needle.experiments.comparison import ComparisonSettings
from mpc_needle.experiments.scenario import load_scenario
from mpc_needle.experiments.sweep_spec import load_sweep
from mpc_needle.experiments.targeting import run_targeting
from mpc_needle.experiments.targeting_settings import TargetingSettings
from mpc_needle.sim.plant_settings import PLANT_PRESETS, plant_preset


@pytest.mark.parametrize("command, default", [("track", "ideal"), ("target", None), ("compare", None),
                                              ("sweep", None), ("soak", "ideal")])
def test_every_simulating_command_takes_plant(command, default):
    extra = ["spec.toml"] if command == "sweep" else []
    parser = build_parser()
    assert parser.parse_args([command, *extra]).plant == default
    assert parser.parse_args([command, *extra, "--plant", "hard"]).plant == "hard"
    assert parser.parse_args([command, *extra, "--plant", "realistic/layers"]).plant == "realistic/layers"
    with pytest.raises(SystemExit):
        parser.parse_args([command, *extra, "--plant", "wobbly"])


def test_the_comparison_runs_in_the_realistic_plant():
    from mpc_needle.cli import _compare_base

    assert ComparisonSettings().base.phantom.plant == PLANT_PRESETS["realistic"]
    # compare's --plant defaults to none given: realistic, or in a suite each scenario's own
    assert _compare_base(build_parser().parse_args(["compare"])).phantom.plant == PLANT_PRESETS["realistic"]
    assert TargetingSettings().phantom.plant.is_ideal  # a single run keeps the ideal plant unless asked


def test_scenario_plant_table(tmp_path):
    p = tmp_path / "s.toml"
    p.write_text('[scenario]\nmotion = "still"\n[scenario.plant]\npreset = "realistic"\naxial_m = 1e-4\n')
    s = load_scenario(p)
    assert s.phantom.plant.axial_m == 1e-4 and s.phantom.plant.relaxed_fraction == (0.2, 0.6)
    p.write_text('[scenario]\n[scenario.plant]\npreset = "realistic"\nlayers = [3, 2]\n')
    with pytest.raises(ParameterError) as e:
        load_scenario(p)
    assert e.value.field == "scenario.plant.layers" and str(p) in str(e.value)
    p.write_text('[scenario]\n[scenario.plant]\npreset = "soft"\n')
    with pytest.raises(ParameterError, match="scenario.plant.preset"):
        load_scenario(p)


def test_sweep_plant_grid_and_table(tmp_path):
    p = tmp_path / "s.toml"
    p.write_text('[sweep]\n[grid]\nplant = ["ideal", "realistic/motion"]\nmotion = ["still"]\n')
    plants = [t.settings.phantom.plant for t in load_sweep(p).trials()]
    assert plants == [PLANT_PRESETS["ideal"], plant_preset("realistic/motion")]
    p.write_text('[sweep]\n[grid]\nmotion = ["still"]\n[plant]\npreset = "hard"\n')
    spec = load_sweep(p)
    assert spec.trials()[0].settings.phantom.plant == PLANT_PRESETS["hard"]
    assert spec.with_plant("ideal").trials()[0].settings.phantom.plant.is_ideal
    p.write_text('[sweep]\n[grid]\nplant = ["hard"]\n[plant]\npreset = "hard"\n')
    with pytest.raises(ParameterError, match="not both"):
        load_sweep(p)
    p.write_text('[sweep]\n[grid]\nplant = ["firm"]\n')
    with pytest.raises(ParameterError):
        load_sweep(p)


def test_the_ablation_sweep_file_is_valid():
    from pathlib import Path

    spec = load_sweep(Path(__file__).resolve().parents[2] / "sims" / "sweep-plant-ablation.toml")
    assert len(spec.trials()) == 7 * 2 * 2 * 2 * 10
    assert {dict(t.point)["plant"] for t in spec.trials()} >= {"ideal", "realistic"}


def test_a_short_realistic_run_degrades_gracefully(tracking_functions):
    """Hard plant, still tissue, 3 cm: the target is still reached, the limits hold, nothing is NaN; the report
    carries every drawn value of the plant.  With the realistic preset's 2-3 layers (the hard one's 3-4 need a
    layout of their own, minutes of cold compilation on a 2-core machine; the main job compiles this one)."""
    s = TargetingSettings(controller="reactive", motion="still", target_depth_m=0.03, target_lateral_m=0.002)
    hard = replace(PLANT_PRESETS["hard"], layers=PLANT_PRESETS["realistic"].layers)
    s = replace(s, phantom=replace(s.phantom, plant=hard))
    r = run_targeting(s)
    summary = r.summary()
    assert summary["reached"] and summary["limits_respected"]
    assert np.isfinite(summary["targeting_error_mm"]) and summary["targeting_error_mm"] < 1.0
    assert summary["max_tissue_stretch_mm"] <= 6.0 + 1e-9
    draw = summary["phantom"]["plant"]["draw"]
    assert draw["surface_shift_m"] != 0.0 and len(draw["layer_stiffnesses_n_per_m2"]) >= 2


def test_track_plant_json(capsys):
    assert main(["track", "--plant", "realistic", "--depth", "0.03", "--rates", "30", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["phantom"]["plant"]["preset"] == "realistic"
    for case in ("1", "2", "3", "4", "5"):
        assert np.all(np.isfinite(out["cases"][case]["30"]["position_error_mm"]))


def test_target_plant_json(tmp_path, capsys):
    p = tmp_path / "short.toml"
    p.write_text('[scenario]\ncontroller = "reactive"\nmotion = "still"\ntarget_depth_m = 0.02\n'
                 'target_lateral_m = 0.001\n')
    assert main(["target", "--scenario", str(p), "--plant", "realistic", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["phantom"]["plant"]["preset"] == "realistic" and np.isfinite(out["targeting_error_mm"])
    assert out["limits_respected"]
