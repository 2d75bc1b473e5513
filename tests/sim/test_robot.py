"""The robot: ruckig-smoothed velocity commands within every limit, and its parameter file."""

import numpy as np
import pytest

from mpc_needle.errors import ParameterError
from mpc_needle.model.robot_params import RobotParams, load_robot
from mpc_needle.sim.robot import Robot


@pytest.fixture(scope="module")
def params():
    return load_robot("needle-holder-6dof")


def test_random_commands_respect_every_limit_and_never_jump(params):
    robot = Robot(params, np.zeros(3), np.eye(3))
    rng = np.random.default_rng(8)
    vmax, amax = np.array(params.max_velocity), np.array(params.max_acceleration)
    dt = 1.0 / params.servo_rate_hz
    prev = robot.velocity
    for i in range(3000):  # 3 s at 1 kHz, a new random command every 50 ms
        if i % 50 == 0:
            robot.set_command(rng.uniform(-1.2, 1.2, 6) * vmax)  # some beyond the limits: clipped
        robot.step(dt)
        v = robot.velocity
        # no jump: the velocity changes by at most a_max dt per tick (1e-9 relative slack for round-off)
        assert np.all(np.abs(v - prev) <= amax * dt * (1 + 1e-9))
        prev = v
    st = robot.stats()
    assert st.limits_respected
    assert np.all(st.peak_velocity <= vmax * (1 + 1e-9))
    assert np.all(st.peak_acceleration <= amax * (1 + 1e-9))
    assert np.all(st.peak_jerk <= np.array(params.max_jerk) * (1 + 1e-6))
    assert st.clipped_commands > 0 and st.ruckig_errors == 0
    np.testing.assert_allclose(robot.rotation.T @ robot.rotation, np.eye(3), atol=1e-12)


def test_command_change_mid_ramp_is_followed_smoothly(params):
    robot = Robot(params, np.zeros(3), np.eye(3))
    robot.set_command([0.0, 0.0, 0.008, 0.0, 0.0, 0.0])
    robot.step(0.05)  # still accelerating
    v_mid = robot.velocity[2]
    assert 0 < v_mid < 0.008
    robot.set_command([0.0, 0.0, -0.004, 0.0, 0.0, 0.0])
    dt = 1.0 / params.servo_rate_hz
    prev = v_mid
    for _ in range(2000):
        robot.step(dt)
        v = robot.velocity[2]
        assert abs(v - prev) <= params.max_acceleration[2] * dt * (1 + 1e-9)
        prev = v
    assert robot.velocity[2] == pytest.approx(-0.004, abs=1e-12)


def test_pose_integrates_the_ruckig_velocity(params):
    robot = Robot(params, np.zeros(3), np.eye(3))
    robot.set_command([0.002, 0.0, 0.0, 0.0, 0.0, 0.5])
    robot.step(3.0)
    # after the ramps (< 0.2 s), constant velocity: x ≈ 2 mm/s * (3 s - half the ramp)
    assert robot.position[0] == pytest.approx(0.006, abs=2e-4)
    angle = np.arctan2(robot.rotation[1, 0], robot.rotation[0, 0])
    assert angle == pytest.approx(1.5, abs=0.1)
    assert robot.stats().rotation_rad == pytest.approx(abs(angle), rel=1e-9)


def test_robot_file_errors_name_the_field(tmp_path):
    bad = tmp_path / "r.toml"
    bad.write_text('[robot]\nname = "x"\nservo_rate_hz = 1000.0\nmax_velocity = [1, 1, 1]\n'
                   'max_acceleration = [1, 1, 1, 1, 1, 1]\nmax_jerk = [1, 1, 1, 1, 1, 1]\n')
    with pytest.raises(ParameterError, match="max_velocity"):
        load_robot(bad)
    bad.write_text('[robot]\nname = "x"\nservo_rate_hz = 1000.0\nmax_velocity = [1, 1, 1, 1, 1, 1]\n'
                   'max_acceleration = [1, 1, 1, 1, 1, 1]\nmax_jerk = [1, 1, 1, 1, 1, 1]\nspeed = 3\n')
    with pytest.raises(ParameterError, match="speed"):
        load_robot(bad)
    with pytest.raises(ParameterError, match="servo_rate_hz"):
        RobotParams("x", 1.0, (1,) * 6, (1,) * 6, (1,) * 6)


def test_preview_predicts_the_motion_without_moving(params):
    from mpc_needle.model.geometry import log_so3
    robot = Robot(params, np.zeros(3), np.eye(3))
    robot.set_command([0.002, -0.001, 0.002, 0.05, -0.05, 0.5])
    robot.step(0.05)  # mid-ramp
    cmd = np.array([-0.003, 0.002, 0.002, -0.1, 0.02, -0.3])
    p0, R0, v0 = robot.position.copy(), robot.rotation.copy(), robot.velocity
    after, rest = robot.preview(cmd, 0.04)  # a whole number of servo ticks, as advance runs
    assert np.array_equal(robot.position, p0) and np.array_equal(robot.velocity, v0)  # nothing moved
    robot.set_command(cmd)
    robot.step(0.04)
    # translation: the same profiles, integrated per tick (midpoint rule, error j_max dt³/12 = 1e-10 m a
    # tick) instead of exactly: 40 ticks, 1e-8 m
    np.testing.assert_allclose(robot.position - p0, after[:3], rtol=0, atol=1e-8)
    # rotation: the integral of ω against the composed rotation, equal to second order in the angle
    # (0.01 rad here: 1e-5 rad)
    np.testing.assert_allclose(log_so3(robot.rotation @ R0.T), after[3:], rtol=0, atol=1e-5)
    robot.set_command(np.zeros(6))
    robot.step(1.0)
    assert robot.at_rest
    np.testing.assert_allclose(robot.position - p0, rest[:3], rtol=0, atol=1e-7)  # < 1000 ticks
    np.testing.assert_allclose(log_so3(robot.rotation @ R0.T), rest[3:], rtol=0, atol=1e-4)


def test_matrix_to_quaternion_is_scipys():
    """The robot's pose integration converts its rotation to a quaternion every period; the scalar conversion
    follows scipy's ``Rotation.from_matrix`` operation by operation.  Tolerance 4.5e-16 (two ulps of 1, the
    components' largest magnitude): the same operations give the same bits, but another scipy build may fuse
    or reorder them."""
    from scipy.spatial.transform import Rotation

    from mpc_needle.sim.robot import matrix_to_quaternion, quaternion_to_matrix

    rng = np.random.default_rng(0)
    for i in range(2000):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        R = quaternion_to_matrix(*q) if i % 2 else Rotation.random(rng=rng).as_matrix()
        x, y, z, w = Rotation.from_matrix(R).as_quat()
        np.testing.assert_allclose(matrix_to_quaternion(R), (w, x, y, z), rtol=0, atol=4.5e-16)
    # a matrix that is not orthonormal to scipy's 1e-12 goes through scipy's orthogonalisation
    R = quaternion_to_matrix(*q) * (1 + 1e-9)
    x, y, z, w = Rotation.from_matrix(R).as_quat()
    assert matrix_to_quaternion(R) == (w, x, y, z)  # scipy's own result, passed through: exact
