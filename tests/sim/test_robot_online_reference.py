"""The robot's servo loop (ruckig's trajectory computed once per step, sampled every tick) against the loop it
replaced: ruckig's online generator updated every tick, the pose integrated with the midpoint velocity.

Both follow the same time-optimal profile and integrate the pose by the same midpoint rule; they differ by
round-off only: the online generator re-plans from its own rounded state every tick.  Velocities and
accelerations are allowed 1e-12 of their limits (1e-16 relative per tick over thousands of ticks, with a
margin of 10 or more; measured: 1.3e-15 m/s); the pose, which integrates the velocities, that times the
duration.
"""

import math

import numpy as np
from ruckig import ControlInterface, InputParameter, OutputParameter, Result, Ruckig

from mpc_needle.model.geometry import log_so3
from mpc_needle.sim.robot import Robot, quaternion_to_matrix

from ..helpers import AMAX, ROBOT, VMAX


class OnlineServo:
    """The previous servo loop: ruckig's online generator, one update per tick, midpoint integration."""

    def __init__(self):
        self.dt = 1.0 / ROBOT.servo_rate_hz
        self.gen, self.inp, self.out = Ruckig(6, self.dt), InputParameter(6), OutputParameter(6)
        inp = self.inp
        inp.control_interface = ControlInterface.Velocity
        inp.current_position = inp.current_velocity = inp.current_acceleration = [0.0] * 6
        inp.target_velocity = inp.target_acceleration = [0.0] * 6
        inp.max_velocity, inp.max_acceleration, inp.max_jerk = (list(ROBOT.max_velocity), list(ROBOT.max_acceleration),
                                                                list(ROBOT.max_jerk))
        self.p, self.q, self.v = np.zeros(3), (1.0, 0.0, 0.0, 0.0), np.zeros(6)
        self.velocities = []

    def command(self, screw):
        self.inp.target_velocity = np.clip(screw, -VMAX, VMAX).tolist()

    def tick(self):
        assert self.gen.update(self.inp, self.out) in (Result.Working, Result.Finished)
        v_new = np.array(self.out.new_velocity)
        mid = 0.5 * (self.v + v_new) * self.dt
        self.p = self.p + mid[:3]
        th = float(np.linalg.norm(mid[3:]))
        if th > 0:
            qw, qx, qy, qz = self.q
            c, sn = math.cos(0.5 * th), math.sin(0.5 * th) / th
            ax, ay, az = mid[3:] * sn
            self.q = (c * qw - ax * qx - ay * qy - az * qz, c * qx + ax * qw + ay * qz - az * qy,
                      c * qy - ax * qz + ay * qw + az * qx, c * qz + ax * qy - ay * qx + az * qw)
        self.out.pass_to_input(self.inp)
        self.v = v_new
        self.velocities.append(v_new)


def _run(commands, period_ticks):
    robot, ref = Robot(ROBOT, np.zeros(3), np.eye(3)), OnlineServo()
    velocities = []
    for c in commands:
        robot.set_command(c)
        ref.command(c)
        for _ in range(period_ticks):
            ref.tick()
        robot.step(period_ticks * robot.dt)
        velocities.append(robot.velocity)
    return robot, ref, np.array(velocities)


def _agree(robot, ref, velocities, period_ticks, ticks):
    np.testing.assert_allclose(velocities, np.array(ref.velocities)[period_ticks - 1::period_ticks], rtol=0,
                               atol=1e-12 * VMAX.max())
    np.testing.assert_allclose(robot.acceleration, ref.out.new_acceleration, rtol=0, atol=1e-12 * AMAX.max())
    bound = ticks * robot.dt * 1e-12 * VMAX.max()  # the velocities' tolerance over the duration (m, or rad)
    np.testing.assert_allclose(robot.position, ref.p, rtol=0, atol=bound)
    R_ref = quaternion_to_matrix(*ref.q)
    assert np.linalg.norm(log_so3(robot.rotation @ R_ref.T)) <= bound + 1e-15  # and the rotation's round-off
    assert robot.stats().limits_respected


def test_random_commands_at_30_hz_follow_the_online_generator():
    """A recorded-like sequence: a new random command (some beyond the limits) every 33 ticks for 10 s."""
    rng = np.random.default_rng(27)
    commands = rng.uniform(-1.2, 1.2, (300, 6)) * VMAX
    robot, ref, v = _run(commands, 33)
    _agree(robot, ref, v, 33, 300 * 33)


def test_a_controllers_commands_follow_the_online_generator():
    """Insertion at 2 mm/s with small lateral and roll corrections changing every period, then a stop: the
    commands a targeting run sends."""
    k = np.arange(150)
    commands = np.zeros((150, 6))
    commands[:, 2] = 2e-3
    commands[:, 0] = 3e-4 * np.sin(0.1 * k)
    commands[:, 5] = 0.2 * np.cos(0.05 * k)
    commands[-20:] = 0.0
    robot, ref, v = _run(commands, 33)
    _agree(robot, ref, v, 33, 150 * 33)
    assert robot.at_rest


def test_edge_cases_one_tick_periods_and_the_limits():
    """Commands at exactly the velocity limits, held for one tick each, and zero."""
    commands = [VMAX, -VMAX, np.zeros(6), VMAX * 0.5, -VMAX] * 20
    robot, ref, v = _run(commands, 1)
    _agree(robot, ref, v, 1, len(commands))
    robot2, ref2, v2 = _run([VMAX] * 5 + [np.zeros(6)] * 5, 200)
    _agree(robot2, ref2, v2, 200, 2000)
