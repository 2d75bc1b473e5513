"""Control faults, each injected: OSQP not solving (iteration limit, inaccurate, infeasible, NaN data,
exceptions), the reactive fallback failing too, ruckig invalid input (a real error and an injected error
result), and a target that cannot be reached within the tissue-stretch bound."""

import math
from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pytest
from ruckig import Result

from mpc_needle import run_steps
from mpc_needle.control.predictive import PredictiveController, PredictiveSettings
from mpc_needle.control.reactive import ReactiveController
from mpc_needle.model.robot_params import load_robot
from mpc_needle.sim.robot import Robot, brake_tick
from mpc_needle.experiments.targeting import run_targeting, unreachable_reason
from mpc_needle.experiments.targeting_settings import TargetingSettings
from mpc_needle.control.safety_guard import STRETCH_SLACK_M, StretchGuard

TARGET = np.array([0.004, 0.0, 0.08])
ROBOT = load_robot("needle-holder-6dof")
V0 = np.array([0.0, 0.0, 2e-3, 0.0, 0.0, 0.0])


@pytest.fixture
def inserted(make_chiba):
    model = make_chiba()
    run_steps(model, "insert:0.04,shift-x:0.0005,insert:0.002")
    return model


def _assert_reactive(step, model, status):
    """The step fell back with ``status`` and sent exactly the reactive command for the same model."""
    assert step.status == status
    np.testing.assert_array_equal(step.command, ReactiveController().command(model, TARGET))


# ------------------------------------------------------------------------------------------------ OSQP
def test_iteration_limit_falls_back_to_the_reactive_command(inserted):
    ctrl = PredictiveController(ROBOT, PredictiveSettings(max_iter=5))
    step = ctrl.step(inserted, TARGET, V0)
    _assert_reactive(step, inserted, "fallback: maximum iterations reached")
    assert step.iterations == 5 and ctrl._plan is None  # the next step starts from nominal insertion


def test_solved_inaccurate_is_not_accepted(inserted, monkeypatch):
    ctrl = PredictiveController(ROBOT)
    assert ctrl.step(inserted, TARGET, V0).status == "solved"
    real = ctrl._solver.solve

    def inaccurate(raise_error=False):
        res = real(raise_error=raise_error)
        return SimpleNamespace(x=res.x, info=SimpleNamespace(status="solved inaccurate", iter=res.info.iter,
                                                             solve_time=res.info.solve_time))

    monkeypatch.setattr(ctrl._solver, "solve", inaccurate)
    _assert_reactive(ctrl.step(inserted, TARGET, V0), inserted, "fallback: solved inaccurate")


def test_nan_in_the_linearisation_falls_back(inserted, monkeypatch):
    ctrl = PredictiveController(ROBOT)
    real = ctrl.linearise

    def poisoned(*args, **kw):
        tips, dirs, T, D = real(*args, **kw)
        T = T.copy()
        T[4, 7] = math.nan  # one sensitivity of the tip to the plan
        return tips, dirs, T, D

    monkeypatch.setattr(ctrl, "linearise", poisoned)
    _assert_reactive(ctrl.step(inserted, TARGET, V0), inserted, "fallback: non-finite QP data")


def test_osqp_exception_falls_back_and_sets_up_afresh(inserted, monkeypatch):
    ctrl = PredictiveController(ROBOT)
    ctrl.step(inserted, TARGET, V0)

    def broken(**kw):
        raise ValueError("injected")

    monkeypatch.setattr(ctrl._solver, "update", broken)
    _assert_reactive(ctrl.step(inserted, TARGET, V0), inserted, "fallback: OSQP error (injected)")
    assert ctrl._solver is None
    assert ctrl.step(inserted, TARGET, V0).status == "solved"  # a new solver


def test_nonfinite_jacobian_stops_when_the_reactive_fallback_fails_too(inserted, monkeypatch):
    ctrl = PredictiveController(ROBOT)
    # a Jacobian with a NaN that slips past the model's own check: the QP data is non-finite, and the
    # reactive law's least squares fails on it too
    monkeypatch.setattr(inserted, "tip_jacobian", lambda: np.full((6, 6), math.nan))
    step = ctrl.step(inserted, TARGET, V0)
    assert step.status == "fallback: non-finite QP data; reactive failed: stop"
    np.testing.assert_array_equal(step.command, np.zeros(6))
    rstep = ReactiveController().step(inserted, TARGET)
    assert rstep.status == "reactive failed: stop" and not rstep.command.any()

    def raising():
        raise FloatingPointError("tip Jacobian has non-finite values")  # the model's own check

    monkeypatch.setattr(inserted, "tip_jacobian", raising)
    step = ctrl.step(inserted, TARGET, V0)
    assert step.status == ("fallback: linearisation failed (tip Jacobian has non-finite values); "
                           "reactive failed: stop")
    np.testing.assert_array_equal(step.command, np.zeros(6))


SHORT = replace(TargetingSettings(motion="still", seed=0), target_depth_m=0.03, target_lateral_m=0.002)


def test_run_counts_each_fallback(tracking_functions, monkeypatch):
    """In a run: NaN QP data every 7th step, and the iteration limit on every step of a second run."""
    real = PredictiveController.linearise
    calls = []

    def poisoned(self, *args, **kw):
        tips, dirs, T, D = real(self, *args, **kw)
        calls.append(1)
        if len(calls) % 7 == 0:
            T = np.where(np.arange(T.size).reshape(T.shape) == 3, math.nan, T)
        return tips, dirs, T, D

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


# ---------------------------------------------------------------------------------------------- ruckig
VMAX, AMAX, JMAX = (np.array(x) for x in (ROBOT.max_velocity, ROBOT.max_acceleration, ROBOT.max_jerk))


def _moving_robot() -> Robot:
    """Mid-ramp on every axis: velocity and acceleration both non-zero (the hardest state to stop from)."""
    robot = Robot(ROBOT, np.zeros(3), np.eye(3))
    robot.set_command(VMAX * np.array([1.0, -1.0, 0.5, 0.8, -0.8, 1.0]))
    robot.step(0.12)
    assert np.all(robot.velocity != 0) and np.all(robot.acceleration != 0)
    return robot


def _stop_within_limits(robot: Robot, seconds: float = 1.0) -> dict:
    """Advance tick by tick, checking every sample against the limits; return the stop's figures."""
    dt = robot.dt
    v_prev, a_prev = robot.velocity, robot.acceleration
    # the least a stop can overshoot the present speed: ramping the acceleration down at full jerk
    v_peak = np.minimum(np.abs(v_prev) + a_prev ** 2 / (2 * JMAX), VMAX)
    p0 = robot.position.copy()
    peak_a, peak_j, t_rest = np.abs(a_prev), np.zeros(6), None
    for k in range(int(round(seconds / dt))):
        robot.step(dt)
        v, a = robot.velocity, robot.acceleration
        # per sample: speed within that (so within its limit), velocity changing by at most a_max dt,
        # acceleration within its limit and changing by at most j_max dt (1e-9 / 1e-6 relative slack:
        # round-off of ruckig's profiles, as in MotionStats.limits_respected)
        assert np.all(np.abs(v) <= v_peak * (1 + 1e-9)), k
        assert np.all(np.abs(v - v_prev) <= AMAX * dt * (1 + 1e-9)), k
        assert np.all(np.abs(a) <= AMAX * (1 + 1e-9)), k
        assert np.all(np.abs(a - a_prev) <= JMAX * dt * (1 + 1e-6)), k
        peak_a, peak_j = np.maximum(peak_a, np.abs(a)), np.maximum(peak_j, np.abs(a - a_prev) / dt)
        if t_rest is None and robot.at_rest:
            t_rest, p_rest = (k + 1) * dt, robot.position.copy()
        v_prev, a_prev = v, a
    assert t_rest is not None, "the robot did not come to rest"
    np.testing.assert_allclose(robot.position, p_rest, rtol=0, atol=1e-12)  # and holds (ruckig ends ~1e-17 m/s)
    assert robot.stats().limits_respected
    return {"stop_s": t_rest, "distance_m": float(np.linalg.norm(p_rest - p0)),
            "peak_acc_ratio": float(np.max(peak_a / AMAX)), "peak_jerk_ratio": float(np.max(peak_j / JMAX))}


def test_nan_target_in_ruckig_input_decelerates_and_holds():
    robot = _moving_robot()
    robot._inp.target_velocity = [math.nan] + [0.0] * 5  # slipped past set_command's check
    fig = _stop_within_limits(robot)
    st = robot.stats()
    assert st.ruckig_errors == 1 and st.braked_ticks == 0  # ruckig itself stops it, on the retried tick
    assert not robot.command.any() and fig["stop_s"] < 0.3


def test_corrupted_ruckig_state_is_braked_without_ruckig_then_repaired():
    robot = _moving_robot()
    robot._inp.current_velocity = [math.inf] + [0.0] * 5  # ruckig fails on the retry as well
    _stop_within_limits(robot)
    st = robot.stats()
    assert st.ruckig_errors == 1 and st.braked_ticks == 1  # one tick without ruckig, then ruckig again


class _Failing:
    """A trajectory generator that always returns ``ErrorInvalidInput``."""

    def update(self, inp, out):
        return Result.ErrorInvalidInput


def test_ruckig_error_result_on_every_tick_brakes_within_limits():
    robot = _moving_robot()
    working = robot._otg
    robot._otg = _Failing()
    t0 = robot.time_s
    fig = _stop_within_limits(robot)
    st = robot.stats()
    assert st.ruckig_errors == st.braked_ticks == 1000 and robot.time_s == pytest.approx(t0 + 1.0)
    # the brake uses the full acceleration at full jerk: at the limits, never beyond
    assert fig["peak_acc_ratio"] == pytest.approx(1.0) and fig["peak_jerk_ratio"] <= 1 + 1e-6
    robot._otg = working  # ruckig back: the next command is followed again
    robot.set_command([0.0, 0.0, 0.002, 0.0, 0.0, 0.0])
    robot.step(0.5)
    assert robot.velocity[2] == pytest.approx(0.002, abs=1e-12)


def test_brake_tick_stops_any_state_within_the_limits():
    rng = np.random.default_rng(3)
    dt = 1e-3
    for _ in range(300):
        i = rng.integers(6)  # the limits of one of the robot's axes; any state within them
        vmax, amax, jmax = VMAX[i], AMAX[i], JMAX[i]
        v, a = rng.uniform(-1, 1) * vmax, rng.uniform(-1, 1) * amax
        peak = abs(v) + a * a / (2 * jmax)  # the least overshoot possible
        for _ in range(2000):  # longest stop: 0.01 m/s at 0.05 m/s², 1 m/s³ is 0.25 s
            v2, a2 = brake_tick(v, a, amax, jmax, dt)
            assert abs(a2) <= amax and abs(a2 - a) <= jmax * dt * (1 + 1e-9) and abs(v2) <= peak * (1 + 1e-9) + 1e-12
            v, a = v2, a2
            if v == a == 0.0:
                break
        assert v == a == 0.0


def test_ruckig_fault_in_a_run(tracking_functions, monkeypatch):
    """Every 50th command slips into ruckig as NaN: the robot decelerates, the run goes on within limits."""
    real = Robot.set_command
    calls = []

    def slipping(self, screw):
        real(self, screw)
        calls.append(1)
        if len(calls) % 50 == 0:
            self._inp.target_velocity = [math.nan] * 6

    monkeypatch.setattr(Robot, "set_command", slipping)
    r = run_targeting(replace(SHORT, controller="reactive"), functions=tracking_functions)
    s = r.summary()
    assert s["ruckig_errors"] == len(calls) // 50 > 0 and s["braked_ticks"] == 0
    assert s["limits_respected"] and r.end_reason == "target depth reached"


# ------------------------------------------------------------------------------------- tissue stretch
def test_guard_passes_a_safe_command_and_corrects_a_pushing_one(inserted):
    robot = Robot(ROBOT, inserted.position, inserted.rotation)
    robot.set_command(V0)
    robot.step(0.5)  # inserting steadily (the guard uses its velocity; the pose is the model's)
    guard = StretchGuard(3e-3, 1 / 30)
    now = guard.stretch(inserted)
    assert 0 < now < 3e-3
    # nominal insertion: within the bound, untouched
    ok = guard.step(inserted, V0, robot)
    assert not ok.limited and np.array_equal(ok.command, V0)
    # a lateral push that, with the stop after it, would add 4.2 µm of stretch (measured), with 2 µm of room
    push = np.array([0.01, 0.0, 2e-3, 0.0, 0.0, 0.0])
    assert guard.step(inserted, push, robot).predicted_m > now + 4e-6
    tight = StretchGuard(now + 2e-6, 1 / 30)
    out = tight.step(inserted, push, robot)
    assert out.limited and out.reason == "" and not np.array_equal(out.command, push)
    assert now < out.predicted_m <= now + 2e-6 + STRETCH_SLACK_M  # as far as allowed, no further
    assert out.command[2] == pytest.approx(push[2], rel=1e-3)  # still inserting: a small lateral correction


# One control period of motion (1/30 s): what the stretch can change by between two checks, from what the
# look-ahead does not see (the path cut during the period, the poses between the two checked ones, the
# robot's stop from a state the estimator has just moved beyond the bound).  At the nominal 2 mm/s a period
# is 67 µm of insertion; 0.1 mm covers it (measured: at most 2 µm without the UKF, 79 µm with it).
ONE_PERIOD_M = 1e-4


@pytest.mark.parametrize("ukf", [False, True], ids=["model-only", "ukf"])
@pytest.mark.parametrize("controller", ["reactive", "predictive"])
def test_far_target_ends_unreachable_without_pushing_past_the_bound(controller, ukf, tracking_functions):
    # 3 cm off the axis at 8 cm depth (the largest offset the settings allow): with the bound lifted to
    # 10 cm the MPC still misses it by 4.8 mm, using 42 mm of model stretch (see the closing figures)
    s = TargetingSettings(controller=controller, motion="still", ukf=ukf, target_lateral_m=0.03, max_stretch_m=3e-3)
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
