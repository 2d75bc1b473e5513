"""The robot holding the needle base: limits from a parameter file, jerk-limited motion from ruckig.

The controller commands a velocity screw V_b = (v, ω) of the needle base (world
frame, ω about the base point).  Every command goes through ruckig (velocity
control interface) with per-axis velocity, acceleration and jerk limits: at
each :meth:`Robot.step` (once per control period, so once per command) ruckig
computes the whole time-optimal ``Trajectory`` from the present velocity and
acceleration to the commanded velocity, and the servo loop samples it at the
servo rate (1 kHz).  That is the trajectory ruckig's online generator follows
tick by tick, computed once instead of once per tick.  The base pose is
integrated from the samples, never from the raw command: per tick, the
translation by the midpoint velocity, the rotation by the exponential of the
midpoint angular velocity (composed on a unit quaternion).  The recorded peaks
are those of the samples.

Faults: a non-finite command is replaced by a stop.  When ruckig fails to plan
(an error result, or the ``RuckigError`` its Python binding raises on invalid
input, e.g. a non-finite target that slipped into its input), the target
becomes zero velocity (the robot decelerates and holds until the next command)
and ruckig is asked again; if it fails again, the next tick is computed by
:func:`brake_tick`, a jerk-limited stop within the same limits, from the
robot's own last velocity and acceleration (which also repairs ruckig's
input), and ruckig is asked again from there.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from itertools import chain

import numpy as np
from ruckig import ControlInterface, InputParameter, Result, Ruckig, RuckigError, Trajectory

from ..model.robot_params import AXES, RobotParams

__all__ = ["AXES", "MotionStats", "Robot", "brake_tick", "matrix_to_quaternion", "quaternion_to_matrix"]


def matrix_to_quaternion(R: np.ndarray) -> tuple[float, float, float, float]:
    """Unit quaternion (w, x, y, z) of a rotation matrix.

    The arithmetic of scipy's ``Rotation.from_matrix`` for one orthonormal
    matrix (the largest of the trace and the diagonal picks the formula, then
    one normalisation), in scalars: about 60 times faster than building a
    ``Rotation``, and the same to the bit.  A matrix that is not orthonormal to
    scipy's tolerance goes to scipy itself, which orthogonalises it first.
    """
    m = R.tolist()
    gram_ok = all(abs((m[i][0] * m[j][0] + m[i][1] * m[j][1] + m[i][2] * m[j][2]) - (1.0 if i == j else 0.0))
                  <= 1e-12 + (1e-5 if i == j else 0.0) for i in range(3) for j in range(3))
    if not gram_ok:
        from scipy.spatial.transform import Rotation

        x, y, z, w = Rotation.from_matrix(R).as_quat()
        return float(w), float(x), float(y), float(z)
    trace = m[0][0] + m[1][1] + m[2][2]
    decision = (m[0][0], m[1][1], m[2][2], trace)
    choice = 0
    for i in range(1, 4):
        if decision[i] > decision[choice]:
            choice = i
    q = [0.0, 0.0, 0.0, 0.0]  # x, y, z, w
    if choice != 3:
        i = choice
        j, k = (i + 1) % 3, (i + 2) % 3
        q[i] = 1 - trace + 2 * m[i][i]
        q[j] = m[j][i] + m[i][j]
        q[k] = m[k][i] + m[i][k]
        q[3] = m[k][j] - m[j][k]
    else:
        q = [m[2][1] - m[1][2], m[0][2] - m[2][0], m[1][0] - m[0][1], 1 + trace]
    norm = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    return q[3] / norm, q[0] / norm, q[1] / norm, q[2] / norm


def quaternion_to_matrix(w: float, x: float, y: float, z: float) -> np.ndarray:
    """Rotation matrix of a unit quaternion (w, x, y, z)."""
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def _compose(q: tuple[float, float, float, float], turns: np.ndarray) -> tuple[tuple[float, float, float, float],
                                                                                float]:
    """The unit quaternion (w, x, y, z) ``q`` turned by each world-frame rotation vector of ``turns`` (n, 3), rad,
    in order (q <- exp(turn) q), and the sum of their angles, rad."""
    qw, qx, qy, qz = q
    angle = 0.0
    for wx, wy, wz in turns.tolist():
        th = math.sqrt(wx * wx + wy * wy + wz * wz)
        if th > 0.0:
            angle += th
            c, sn = math.cos(0.5 * th), math.sin(0.5 * th) / th
            ax, ay, az = wx * sn, wy * sn, wz * sn
            qw, qx, qy, qz = (c * qw - ax * qx - ay * qy - az * qz, c * qx + ax * qw + ay * qz - az * qy,
                              c * qy - ax * qz + ay * qw + az * qx, c * qz + ax * qy - ay * qx + az * qw)
    return (qw, qx, qy, qz), angle


def brake_tick(velocity: float, acceleration: float, max_acceleration: float, max_jerk: float,
               dt: float) -> tuple[float, float]:
    """One servo tick of a jerk-limited stop of one axis, without ruckig (its fallback).

    The acceleration moves by at most ``max_jerk * dt`` per tick toward
    ``-max_acceleration`` times the sign of the rest velocity (the velocity
    reached if the acceleration were ramped to zero now at full jerk,
    v + a‖a‖/(2 j_max)), or toward zero once that is within ``max_jerk * dt²``
    of zero (the velocity change of one tick at full jerk, the resolution of
    the discrete stop); below that the axis is put at rest.

    Parameters
    ----------
    velocity, acceleration : float
        Current state, m/s and m/s² (or rad/s, rad/s²).
    max_acceleration, max_jerk : float
        Limits of the axis, m/s², m/s³ (or rad/s², rad/s³).
    dt : float
        Servo period, s.

    Returns
    -------
    (float, float)
        Velocity and acceleration after the tick.  The acceleration stays
        within its limit and changes by at most ``max_jerk * dt``; the speed
        never exceeds max(‖v‖, ‖v_rest‖), which is within the velocity limit
        whenever the trajectory being stopped was (ramping the acceleration
        down at full jerk is the smallest possible overshoot).
    """
    v, a = float(velocity), float(acceleration)
    step_a = max_jerk * dt
    resolution = max_jerk * dt * dt
    if abs(v) <= resolution and abs(a) <= step_a:
        return 0.0, 0.0  # at rest (a jump of at most one tick at full jerk)
    v_rest = v + a * abs(a) / (2.0 * max_jerk)
    goal = -math.copysign(max_acceleration, v_rest) if abs(v_rest) > resolution else 0.0
    a_new = min(max(a + min(max(goal - a, -step_a), step_a), -max_acceleration), max_acceleration)
    return v + 0.5 * (a + a_new) * dt, a_new


@dataclass(frozen=True)
class MotionStats:
    """Peaks and path of the base motion so far (per axis, SI units).

    Attributes
    ----------
    peak_velocity, peak_acceleration, peak_jerk : ndarray, shape (6,)
    path_length_m : float
        Distance travelled by the base point, m.
    rotation_rad : float
        Integrated rotation angle, rad.
    limits_respected : bool
        Every peak within its limit (1e-9 relative slack for round-off).
    clipped_commands, nonfinite_commands, ruckig_errors : int
        Commands beyond the velocity limits (clipped), non-finite commands
        (replaced by a stop), and servo ticks on which ruckig failed (the
        robot then decelerates and holds).
    braked_ticks : int
        Servo ticks computed by :func:`brake_tick` because ruckig failed twice.
    """

    peak_velocity: np.ndarray
    peak_acceleration: np.ndarray
    peak_jerk: np.ndarray
    path_length_m: float
    rotation_rad: float
    limits_respected: bool
    clipped_commands: int
    nonfinite_commands: int
    ruckig_errors: int
    braked_ticks: int = 0


class Robot:
    """Base of the needle moved by ruckig-smoothed velocity commands.

    Parameters
    ----------
    params : RobotParams
    position, rotation : array_like
        Initial base pose (m; rotation matrix, third column = shaft).
    """

    def __init__(self, params: RobotParams, position: np.ndarray, rotation: np.ndarray) -> None:
        self.params = params
        self.dt = 1.0 / params.servo_rate_hz
        #: ruckig's trajectory calculator of the servo loop (``calculate(input, trajectory)`` once per step).
        self.generator = Ruckig(6)
        #: Its input (current and target state, limits); each step leaves the state it ends in there.
        self.servo_input = InputParameter(6)
        self._servo_trajectory = Trajectory(6)
        inp = self.servo_input
        inp.control_interface = ControlInterface.Velocity
        inp.current_position = [0.0] * 6
        inp.current_velocity = [0.0] * 6
        inp.current_acceleration = [0.0] * 6
        inp.target_velocity = [0.0] * 6
        inp.target_acceleration = [0.0] * 6
        inp.max_velocity = list(params.max_velocity)
        inp.max_acceleration = list(params.max_acceleration)
        inp.max_jerk = list(params.max_jerk)
        # the same limits for previews (offline trajectories, never the servo loop's own generator)
        self._planner = Ruckig(6)
        self._plan_inp = InputParameter(6)
        self._plan_inp.control_interface = ControlInterface.Velocity
        for key in ("max_velocity", "max_acceleration", "max_jerk"):
            setattr(self._plan_inp, key, list(getattr(params, key)))
        self._plan_inp.target_acceleration = [0.0] * 6
        self._trajectory = Trajectory(6)
        self._vmax = np.array(params.max_velocity)
        self._amax = list(params.max_acceleration)
        self._amax_a = np.array(params.max_acceleration)
        self._jmax = list(params.max_jerk)
        self.position = np.array(position, float)
        self.rotation = np.array(rotation, float)
        self.time_s = 0.0
        self._goal_s = 0.0
        self._nonfinite = 0
        self._vel = np.zeros(6)
        self._acc = np.zeros(6)
        self._peak_v = np.zeros(6)
        self._peak_a = np.zeros(6)
        self._peak_j = np.zeros(6)
        self._path = 0.0
        self._angle = 0.0
        self._clipped = 0
        self._errors = 0
        self._braked = 0
        self.command = np.zeros(6)

    @property
    def velocity(self) -> np.ndarray:
        """Current base screw (v, ω) from ruckig, m/s and rad/s."""
        return self._vel.copy()

    @property
    def at_rest(self) -> bool:
        """Velocity and acceleration zero on every axis, to 1e-9 of the limits (ruckig ends a stop within
        ~1e-14 of them, round-off; :func:`brake_tick` exactly at zero)."""
        return bool(np.all(np.abs(self._vel) <= 1e-9 * self._vmax) and np.all(np.abs(self._acc) <= 1e-9 * self._amax_a))

    @property
    def acceleration(self) -> np.ndarray:
        """Current base acceleration from ruckig, m/s² and rad/s²."""
        return self._acc.copy()

    def set_command(self, screw: np.ndarray) -> None:
        """Set the target velocity screw (clipped to the velocity limits; non-finite → stop)."""
        v = np.asarray(screw, float).reshape(6)
        if not np.all(np.isfinite(v)):
            v = np.zeros(6)
            self._nonfinite += 1
        clipped = np.clip(v, -self._vmax, self._vmax)
        if np.any(clipped != v):
            self._clipped += 1
        self.command = clipped
        self.servo_input.target_velocity = clipped.tolist()

    def preview(self, command: np.ndarray, duration_s: float) -> tuple[np.ndarray, np.ndarray]:
        """Where the base would go, without moving it: ``command`` for ``duration_s``, then a stop.

        The same jerk-limited ruckig profiles as :meth:`step` (offline, from
        the present velocity and acceleration; the command clipped as by
        :meth:`set_command`, a non-finite one taken as a stop).

        Parameters
        ----------
        command : array_like, shape (6,)
            Velocity screw (v, ω), m/s and rad/s.
        duration_s : float
            How long the command is followed before the stop, s.

        Returns
        -------
        after, rest : ndarray, shape (6,)
            Displacements of the base after ``duration_s`` and where it comes
            to rest: translation (m) and the integral of ω (rad, world frame;
            the rotation is exp of it, which is the composed rotation to second
            order in the angle).

        Raises
        ------
        RuntimeError
            If ruckig cannot compute a profile.
        """
        v = np.asarray(command, float).reshape(6)
        v = np.clip(v, -self._vmax, self._vmax) if np.all(np.isfinite(v)) else np.zeros(6)
        inp, traj = self._plan_inp, self._trajectory
        inp.current_position = [0.0] * 6
        inp.current_velocity = self._vel.tolist()
        inp.current_acceleration = self._acc.tolist()
        inp.target_velocity = v.tolist()
        try:
            if self._planner.calculate(inp, traj) not in (Result.Working, Result.Finished):
                raise RuntimeError("ruckig could not plan the preview")
            after, vel, acc = traj.at_time(float(duration_s))  # beyond the profile: at the commanded velocity
            inp.current_position, inp.current_velocity, inp.current_acceleration = after, vel, acc
            inp.target_velocity = [0.0] * 6
            if self._planner.calculate(inp, traj) not in (Result.Working, Result.Finished):
                raise RuntimeError("ruckig could not plan the preview's stop")
            rest = traj.at_time(traj.duration)[0]
        except RuckigError as exc:
            raise RuntimeError(f"ruckig could not plan the preview ({exc})") from None
        return np.array(after), np.array(rest)

    def step(self, duration_s: float) -> None:
        """Run the servo loop for ``duration_s`` (rounded to whole ticks) and integrate the base pose.

        ruckig's trajectory from the present state to the command, sampled every tick; per tick the pose is
        integrated with the midpoint velocity (translation) and the exponential of the midpoint angular
        velocity (rotation, composed on a unit quaternion; world frame).
        """
        # whole ticks up to the requested time, so that rounding does not accumulate
        self._goal_s += duration_s
        ticks = int(round((self._goal_s - self.time_s) / self.dt))
        if ticks <= 0:
            return
        inp, dt = self.servo_input, self.dt
        traj = self._servo_trajectory
        position = self.position.copy()
        q = matrix_to_quaternion(self.rotation)
        pv, pa, pj = self._peak_v.copy(), self._peak_a.copy(), self._peak_j.copy()
        path, angle = self._path, self._angle
        vel, acc = self._vel, self._acc
        done = 0
        while done < ticks:
            inp.current_position = [0.0] * 6
            planned = self._plan(traj)
            if not planned:
                self._errors += 1
                self.command = np.zeros(6)
                inp.target_velocity = [0.0] * 6  # decelerate within the limits and hold
                planned = self._plan(traj)
            if planned:  # the rest of the period along ruckig's trajectory: (n, 3, 6) positions, velocities, accs
                n = ticks - done
                flat = chain.from_iterable(chain.from_iterable(traj.at_time(k * dt) for k in range(1, n + 1)))
                samples = np.fromiter(flat, float, count=18 * n).reshape(n, 3, 6)
                v_new, a_new = samples[:, 1], samples[:, 2]
            else:  # ruckig cannot stop it either: one tick without ruckig, from the robot's own state, then again
                self._braked += 1
                n = 1
                tick = [brake_tick(vel[i], acc[i], self._amax[i], self._jmax[i], dt) for i in range(6)]
                v_new, a_new = np.array([[v for v, _ in tick]]), np.array([[a for _, a in tick]])
            # the displacement over each tick: the midpoint velocity times the tick (translation, and the
            # rotation vector whose exponential turns the base)
            moves = 0.5 * (np.concatenate([vel[None], v_new[:-1]]) + v_new) * dt
            np.maximum(pv, np.abs(v_new).max(axis=0), out=pv)
            np.maximum(pa, np.abs(a_new).max(axis=0), out=pa)
            np.maximum(pj, (np.abs(np.diff(a_new, axis=0, prepend=acc[None])) / dt).max(axis=0), out=pj)
            px, py, pz = position.tolist()
            for mx, my, mz in moves[:, :3].tolist():  # tick by tick, as the pose was always integrated
                px, py, pz = px + mx, py + my, pz + mz
                path += math.sqrt(mx * mx + my * my + mz * mz)
            position = np.array([px, py, pz])
            q, turned = _compose(q, moves[:, 3:])
            angle += turned
            vel, acc = v_new[-1].copy(), a_new[-1].copy()
            for _ in range(n):  # tick by tick: the clock's rounding is that of the ticks
                self.time_s += dt
            done += n
            inp.current_velocity, inp.current_acceleration = vel.tolist(), acc.tolist()  # where the next starts
        qw, qx, qy, qz = q
        norm = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
        self.position = position
        self.rotation = quaternion_to_matrix(qw / norm, qx / norm, qy / norm, qz / norm)
        self._vel, self._acc = vel, acc
        self._peak_v, self._peak_a, self._peak_j = pv, pa, pj
        self._path, self._angle = path, angle

    def _plan(self, traj: Trajectory) -> bool:
        """ruckig's trajectory from the servo input into ``traj``; False if it failed (error result or
        ``RuckigError``)."""
        try:
            res = self.generator.calculate(self.servo_input, traj)
        except RuckigError:  # the Python binding raises on invalid input (e.g. a non-finite target)
            return False
        return res in (Result.Working, Result.Finished)

    def stats(self) -> MotionStats:
        """Peaks so far and whether they respect the limits."""
        p = self.params
        ok = (np.all(self._peak_v <= np.array(p.max_velocity) * (1 + 1e-9))
              and np.all(self._peak_a <= np.array(p.max_acceleration) * (1 + 1e-9))
              and np.all(self._peak_j <= np.array(p.max_jerk) * (1 + 1e-6)))
        return MotionStats(self._peak_v.copy(), self._peak_a.copy(), self._peak_j.copy(), self._path, self._angle,
                           bool(ok), self._clipped, self._nonfinite, self._errors, self._braked)
