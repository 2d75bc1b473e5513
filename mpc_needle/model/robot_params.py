"""Robot parameter files: the limits of the 6-DoF needle base (``models/robots/*.toml``).

The controllers plan within these limits and the simulated robot
(:class:`mpc_needle.sim.robot.Robot`) enforces them, so they sit below both.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

from ..errors import ParameterError, check_range
from ..io.schema import Field, Table, load_toml
from .params import TEXT_FIELDS, located, resolve_file

AXES = ("vx", "vy", "vz", "wx", "wy", "wz")


@dataclass(frozen=True)
class RobotParams:
    """Limits of the 6-DoF base motion.

    Attributes
    ----------
    name : str
    servo_rate_hz : float
        Rate of the trajectory generator and of the pose integration, Hz.
    max_velocity, max_acceleration, max_jerk : tuple of 6 floats
        Per axis (vx, vy, vz, wx, wy, wz): m/s, m/s², m/s³ and rad/s, rad/s², rad/s³.
    """

    name: str
    servo_rate_hz: float
    max_velocity: tuple[float, ...]
    max_acceleration: tuple[float, ...]
    max_jerk: tuple[float, ...]

    def __post_init__(self) -> None:
        src = f"robot {self.name!r}"
        check_range("servo_rate_hz", self.servo_rate_hz, 10.0, 100_000.0, src, unit="Hz")
        for field in ("max_velocity", "max_acceleration", "max_jerk"):
            v = getattr(self, field)
            if len(v) != 6 or not all(isinstance(x, (int, float)) and math.isfinite(x) and x > 0 for x in v):
                raise ParameterError(field, list(v), "6 finite numbers > 0 (vx, vy, vz, wx, wy, wz)", src)


#: Schema of ``models/robots/*.toml``.
ROBOT_SCHEMA = Table("", (Table("robot", (
    *TEXT_FIELDS,
    Field("servo_rate_hz", "float", required=True, minimum=10.0, maximum=100_000.0, unit="Hz",
          doc="rate of the trajectory generator and of the pose integration"),
    *(Field(key, "array", item="float", length=len(AXES), required=True, minimum=0.0, exclusive_minimum=True,
            unit=unit, doc=f"{what} limit per axis ({', '.join(AXES)})")
      for key, what, unit in (("max_velocity", "velocity", "m/s for vx, vy, vz; rad/s for wx, wy, wz"),
                              ("max_acceleration", "acceleration", "m/s² for vx, vy, vz; rad/s² for wx, wy, wz"),
                              ("max_jerk", "jerk", "m/s³ for vx, vy, vz; rad/s³ for wx, wy, wz"))),
), required=True, doc="limits of the 6-DoF base motion"),))


def load_robot(name_or_path: str | Path) -> RobotParams:
    """Load robot limits by shipped name (e.g. ``"needle-holder-6dof"``) or from a TOML path.

    The file is checked against :data:`ROBOT_SCHEMA`.
    """
    path = resolve_file("robots", name_or_path)
    body = load_toml(path, ROBOT_SCHEMA)["robot"]
    try:
        return RobotParams(name=body["name"], servo_rate_hz=body["servo_rate_hz"],
                           max_velocity=tuple(body["max_velocity"]), max_acceleration=tuple(body["max_acceleration"]),
                           max_jerk=tuple(body["max_jerk"]))
    except ParameterError as exc:
        raise located(exc, "robot", str(path)) from None
