"""A needle base moved by a script instead of a robot: insert to a depth at a constant speed, then hold."""

from __future__ import annotations

import numpy as np

from ..errors import check_range

__all__ = ["ScriptedInsertion"]


class ScriptedInsertion:
    """Insertion along the initial shaft axis at ``speed_m_s`` until ``depth_m``, then held, with a fixed rotation.

    The pose at period k is computed from k (not accumulated), so that it is
    the same whatever the number of periods already run.

    Parameters
    ----------
    position, rotation : array_like
        Initial base pose (m; rotation matrix, third column = shaft).
    speed_m_s : float
        Insertion speed, m/s.
    depth_m : float
        Insertion depth, m.
    period_s : float
        Duration of one :meth:`step`, s.
    """

    def __init__(self, position: np.ndarray, rotation: np.ndarray, speed_m_s: float, depth_m: float,
                 period_s: float) -> None:
        check_range("speed_m_s", speed_m_s, 0.0, 1.0, "scripted insertion", unit="m/s", low_open=True)
        check_range("depth_m", depth_m, 0.0, 1.0, "scripted insertion", unit="m")
        check_range("period_s", period_s, 0.0, 10.0, "scripted insertion", unit="s", low_open=True)
        self._p0 = np.array(position, float)
        self.rotation = np.array(rotation, float)
        self._direction = self.rotation[:, 2]
        self.speed_m_s, self.depth_m, self.period_s = float(speed_m_s), float(depth_m), float(period_s)
        self.periods = 0

    @property
    def time_s(self) -> float:
        """Time of the present pose, s."""
        return self.periods * self.period_s

    @property
    def position(self) -> np.ndarray:
        """Base position now, m."""
        return self._p0 + min(self.time_s * self.speed_m_s, self.depth_m) * self._direction

    @property
    def velocity(self) -> np.ndarray:
        """Base screw now (v, ω), m/s and rad/s."""
        moving = self.time_s * self.speed_m_s < self.depth_m
        return np.r_[self.speed_m_s * self._direction if moving else np.zeros(3), np.zeros(3)]

    def step(self, duration_s: float) -> None:
        """Advance by ``duration_s`` (s), a whole number of periods."""
        self.periods += int(round(duration_s / self.period_s))
