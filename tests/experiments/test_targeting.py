"""Closed-loop targeting in still tissue (the paper's scenario, both controllers) and the ``target`` command line."""

import json

import pytest

from mpc_needle.cli import main
from mpc_needle.experiments.targeting import run_targeting
from mpc_needle.experiments.targeting_settings import TargetingSettings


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


def test_target_cli_json(capsys):
    assert main(["target", "--controller", "reactive", "--motion", "still", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out) >= {"targeting_error_mm", "reached", "max_tissue_stretch_mm", "controller_ms",
                        "qp_status_counts", "limits_respected", "max_model_stretch_mm", "stretch_bound_mm",
                        "stretch_limited_steps", "braked_ticks"}
    assert out["reached"] and out["limits_respected"]


def test_target_cli_rejects_a_rate_that_does_not_divide_30(capsys):
    assert main(["target", "--rate", "7"]) == 2
    assert "rate" in capsys.readouterr().err
