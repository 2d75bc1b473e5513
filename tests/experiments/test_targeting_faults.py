"""Targeting runs with faults: a robot too slow for the QP, fallbacks counted in a run, a ruckig fault in a
run, and a target that cannot be reached within the tissue-stretch bound."""

import math
from dataclasses import replace

import numpy as np
import pytest

from mpc_needle.control.predictive import PredictiveController, PredictiveSettings
from mpc_needle.experiments.targeting import run_targeting, unreachable_reason
from mpc_needle.experiments.targeting_settings import TargetingSettings
from mpc_needle.sim.robot import Robot

from ..helpers import VMAX
from .helpers import SHORT


def test_infeasible_run_falls_back_every_step_and_ends_with_a_reason(tmp_path, tracking_functions):
    robot = tmp_path / "slow.toml"
    robot.write_text('[robot]\nname = "slow"\nservo_rate_hz = 1000.0\n'
                     'max_velocity = [0.01, 0.01, 0.0005, 0.3, 0.3, 1.5]\n'
                     'max_acceleration = [0.05, 0.05, 0.05, 1.0, 1.0, 5.0]\nmax_jerk = [1, 1, 1, 20, 20, 100]\n')
    r = run_targeting(replace(SHORT, controller="predictive", robot=str(robot), target_depth_m=0.01),
                      functions=tracking_functions)
    s = r.summary()
    # insertion at 0.5 mm/s cannot reach 1 cm within twice the nominal 5 s: the time limit ends it
    assert s["end_reason"] == "time limit" and not s["reached"]
    fallbacks = sum(v for k, v in s["qp_status_counts"].items() if k.startswith("fallback"))
    # nearly every step (a tilted shaft lets lateral speed add to the insertion speed, so a few
    # QPs become feasible), each recorded with its reason
    assert fallbacks > 0.9 * (len(r.qp_status) - 1)
    infeasible = sum(v for k, v in s["qp_status_counts"].items() if "infeasible" in k)  # incl. "... inaccurate"
    assert infeasible > 0.8 * (len(r.qp_status) - 1)
    assert sum(s["qp_status_counts"].values()) == len(r.qp_status)
    assert s["limits_respected"] and s["clipped_commands"] > 0


def test_run_counts_each_fallback(tracking_functions, monkeypatch):
    """In a run: NaN QP data every 7th step, and the iteration limit on every step of a second run."""
    real = PredictiveController.linearise
    calls = []

    def poisoned(self, *args, **kw):
        lin = real(self, *args, **kw)
        calls.append(1)
        if len(calls) % 7 == 0:
            lin = replace(lin, T=np.where(np.arange(lin.T.size).reshape(lin.T.shape) == 3, math.nan, lin.T))
        return lin

    monkeypatch.setattr(PredictiveController, "linearise", poisoned)
    r = run_targeting(replace(SHORT, controller="predictive"), functions=tracking_functions)
    counts = r.summary()["qp_status_counts"]
    assert counts["fallback: non-finite QP data"] == len(calls) // 7 > 0
    assert sum(counts.values()) == len(r.qp_status) and r.reached and r.motion["limits_respected"]
    monkeypatch.undo()

    r = run_targeting(replace(SHORT, controller="predictive", predictive=PredictiveSettings(max_iter=1)),
                      functions=tracking_functions)
    counts = r.summary()["qp_status_counts"]
    # every controller step falls back (and the reactive fallback reaches the target)
    assert counts == {"fallback: maximum iterations reached": len(r.qp_status) - 1, "stopped": 1}
    assert r.reached and r.end_reason == "target depth reached"


def test_ruckig_fault_in_a_run(tracking_functions, monkeypatch):
    """Every 50th command slips into ruckig as NaN: the robot decelerates, the run goes on within limits."""
    real = Robot.set_command
    calls = []

    def slipping(self, screw):
        real(self, screw)
        calls.append(1)
        if len(calls) % 50 == 0:
            self.servo_input.target_velocity = [math.nan] * 6

    monkeypatch.setattr(Robot, "set_command", slipping)
    r = run_targeting(replace(SHORT, controller="reactive"), functions=tracking_functions)
    s = r.summary()
    assert s["ruckig_errors"] == len(calls) // 50 > 0 and s["braked_ticks"] == 0
    assert s["limits_respected"] and r.end_reason == "target depth reached"


# One control period of motion (1/30 s): what the stretch can change by between two checks, from what the
# look-ahead does not see (the path cut during the period, the poses between the two checked ones, the
# robot's stop from a state the estimator has just moved beyond the bound).  The fastest base motion the
# controllers command is the MPC's, up to 3 mm/s across the shaft while inserting at up to 4 mm/s: 5 mm/s, so
# a period is up to 0.17 mm of motion; 0.15 mm covers what is measured (reactive: at most 2 µm without the UKF,
# 79 µm with it; predictive: 110 µm without, 95 µm with; with the previous MPC, whose plans moved the base less,
# the predictive figures were within 0.1 mm).
ONE_PERIOD_M = 1.5e-4


@pytest.mark.parametrize("ukf", [False, True], ids=["model-only", "ukf"])
@pytest.mark.parametrize("controller", ["reactive", "predictive"])
def test_far_target_ends_unreachable_without_pushing_past_the_bound(controller, ukf, tracking_functions):
    # 3 cm off the axis at 8 cm depth (the largest offset the settings allow): with the bound lifted to
    # 10 cm the MPC still misses it by 4.8 mm, using 42 mm of model stretch (see the closing figures)
    # the paper's random walk: with a forecasting model the model's tissue also moves by itself (the harmonic
    # one's translation jumps by up to 0.5 mm between periods early in a run, before its oscillation is
    # observed), which no command can prevent and this invariant does not allow for (0.17-0.18 mm measured
    # against 0.15); the guard then checks the command at the forecast translation (ClosedLoop._guard_offset)
    s = TargetingSettings(controller=controller, motion="still", ukf=ukf, target_lateral_m=0.03, max_stretch_m=3e-3,
                          motion_model="random-walk")
    r = run_targeting(s, functions=tracking_functions)
    series, summary = r.series, r.summary()
    assert r.end_reason == unreachable_reason(3e-3) == "target unreachable within the tissue-stretch bound (3.0 mm)"
    assert not r.reached and summary["stretch_limited_steps"] > 0
    stretch, moved = series["model_stretch_m"], series["model_stretch_moved_m"]
    # no motion takes the model's stretch past the bound (or past where the estimator had put it)
    assert np.max(moved[1:] - np.maximum(s.max_stretch_m, stretch[:-1])) <= ONE_PERIOD_M
    if not ukf:  # the model's stretch then changes with the motion only
        assert np.max(stretch) <= s.max_stretch_m + ONE_PERIOD_M
    # stopped: at rest at the end, decelerating within the limits
    assert r.qp_status[-1] == "stopped" and np.all(np.abs(series["base_velocity"][-1]) <= 1e-9 * VMAX)
    assert summary["limits_respected"]
    # the phantom's (true) stretch is recorded and reported as it is
    assert summary["max_tissue_stretch_mm"] == round(float(np.max(series["stretch_m"])) * 1e3, 4)


@pytest.mark.slow
def test_far_target_needs_far_more_stretch_than_the_bound(tracking_functions):
    """With the bound lifted to 10 cm (both the run's and the MPC's), the MPC reaches the target depth but
    still misses the 3 cm target, pulling the model's tissue by ten times the 3 mm bound."""
    s = TargetingSettings(controller="predictive", motion="still", ukf=False, target_lateral_m=0.03,
                          max_stretch_m=0.1, predictive=PredictiveSettings(stretch_bound_m=0.1))
    r = run_targeting(s, functions=tracking_functions)
    assert r.end_reason == "target depth reached" and not r.reached  # measured: 4.8 mm off
    assert np.max(r.series["model_stretch_m"]) > 10 * 3e-3  # measured: 42 mm
