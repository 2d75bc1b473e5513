"""Ruckig faults (an invalid input, a corrupted state, an error result on every tick): the robot stops
within its limits, braking without ruckig where it must, and follows commands again afterwards."""

import math

import numpy as np
import pytest
from ruckig import Result

from mpc_needle.sim.robot import Robot, brake_tick

from ..helpers import AMAX, JMAX, ROBOT, VMAX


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
    robot.servo_input.target_velocity = [math.nan] + [0.0] * 5  # slipped past set_command's check
    fig = _stop_within_limits(robot)
    st = robot.stats()
    assert st.ruckig_errors == 1 and st.braked_ticks == 0  # ruckig itself stops it, on the retried tick
    assert not robot.command.any() and fig["stop_s"] < 0.3


def test_corrupted_ruckig_state_is_braked_without_ruckig_then_repaired():
    robot = _moving_robot()
    robot.servo_input.current_velocity = [math.inf] + [0.0] * 5  # ruckig fails on the retry as well
    _stop_within_limits(robot)
    st = robot.stats()
    assert st.ruckig_errors == 1 and st.braked_ticks == 1  # one tick without ruckig, then ruckig again


class _Failing:
    """A trajectory calculator that always returns ``ErrorInvalidInput``."""

    def calculate(self, inp, trajectory):
        return Result.ErrorInvalidInput


def test_ruckig_error_result_on_every_tick_brakes_within_limits():
    robot = _moving_robot()
    working = robot.generator
    robot.generator = _Failing()
    t0 = robot.time_s
    fig = _stop_within_limits(robot)
    st = robot.stats()
    assert st.ruckig_errors == st.braked_ticks == 1000 and robot.time_s == pytest.approx(t0 + 1.0)
    # the brake uses the full acceleration at full jerk: at the limits, never beyond
    assert fig["peak_acc_ratio"] == pytest.approx(1.0) and fig["peak_jerk_ratio"] <= 1 + 1e-6
    robot.generator = working  # ruckig back: the next command is followed again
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
