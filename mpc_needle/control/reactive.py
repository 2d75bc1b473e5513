"""Reactive targeting control (paper eq. 14, from its ref. [15]).

V_b = J⁺ [v_t; ω_roll]: the tip moves toward the target at a fixed speed while
the base rolls about its shaft to keep the bevel toward the target.  J stacks
the three tip-velocity rows of the model's 6×6 tip Jacobian and the tip's roll
rate about its own axis; the pseudo-inverse is weighted so that 1 rad/s of
base rotation costs as much as ``rotation_scale_m`` m/s of translation.

The weighted least-norm solve is written in closed form: with A = J W (W the
weights), V = W Aᵀ (A Aᵀ)⁻¹ [v_t; ω_roll], the 4 × 4 system solved directly once
its Cholesky factor shows it well conditioned.  A task whose rows are (nearly) dependent, so that A Aᵀ has
no factor or one whose diagonal spans more than :data:`MAX_FACTOR_RATIO`, is
solved by the SVD-based pseudo-inverse (``numpy.linalg.lstsq``, singular
values below 1e-10 of the largest dropped) instead.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from ..errors import check_range
from ..model.needle_model import NeedleModel
from .protocol import StepRecord


@dataclass(frozen=True)
class ReactiveSettings:
    """Settings of :class:`ReactiveController` (SI units).

    Attributes
    ----------
    tip_speed_m_s : float
        Norm of the commanded tip velocity v_t, m/s (paper: 2 mm/s).
    roll_gain_per_s : float
        Roll rate per radian of bevel misalignment, 1/s.
    max_roll_rate_rad_s : float
        Largest commanded roll rate, rad/s.
    rotation_scale_m : float
        Length that converts rad/s to m/s in the weighted pseudo-inverse, m.
    roll_deadband_m : float
        The roll gain fades to zero as the target comes within this distance of
        the tip axis, m (the bevel direction toward an on-axis target is
        undefined; without it the roll chatters).
    """

    tip_speed_m_s: float = 2e-3
    roll_gain_per_s: float = 1.0
    max_roll_rate_rad_s: float = 1.0
    rotation_scale_m: float = 0.02
    roll_deadband_m: float = 2e-3

    def __post_init__(self) -> None:
        for name, lo, hi, unit in (("tip_speed_m_s", 1e-5, 0.05, "m/s"), ("roll_gain_per_s", 0.0, 100.0, "1/s"),
                                   ("max_roll_rate_rad_s", 0.0, 10.0, "rad/s"), ("rotation_scale_m", 1e-4, 1.0, "m"),
                                   ("roll_deadband_m", 0.0, 0.05, "m")):
            check_range(name, getattr(self, name), lo, hi, "reactive controller", unit=unit)


#: Largest ratio of the diagonal entries of the Cholesky factor of A Aᵀ for the closed-form solve (the ratio
#: approximates the spread of A's singular values; beyond 1e5, A Aᵀ's condition passes 1e10 and the solve
#: loses more than 6 digits): larger goes to the SVD.
MAX_FACTOR_RATIO = 1e5
#: Below this distance from the tip (or its axis), m, the direction toward the target is undefined.
MIN_TARGET_DISTANCE_M = 1e-9
#: Below this lateral offset of the cutting point from the tip axis, m, the bevel has no side (a symmetric tip).
MIN_BEVEL_OFFSET_M = 1e-12


def bevel_misalignment(model: NeedleModel, target_m: np.ndarray) -> tuple[float, float]:
    """Signed angle (rad) about the tip axis from the bevel direction to the target direction,
    and the target's distance from the tip axis (m).

    Both directions are projected on the plane perpendicular to the tip axis.  The angle is zero when
    either has no direction: the target within 1 nm of the tip axis (``MIN_TARGET_DISTANCE_M``), or the
    cutting point within 1 pm of it (``MIN_BEVEL_OFFSET_M``, a symmetric tip); at those distances or more
    it is defined.
    """
    st = model.state
    d = st.tip_direction / np.linalg.norm(st.tip_direction)
    bevel = st.cut_point - st.tip
    to_target = np.asarray(target_m, float) - st.tip
    b = bevel - (bevel @ d) * d
    g = to_target - (to_target @ d) * d
    dist = float(np.linalg.norm(g))
    if np.linalg.norm(b) < MIN_BEVEL_OFFSET_M or dist < MIN_TARGET_DISTANCE_M:
        return 0.0, dist
    (b0, b1, b2), (g0, g1, g2) = b.tolist(), g.tolist()
    cross = np.array([b1 * g2 - b2 * g1, b2 * g0 - b0 * g2, b0 * g1 - b1 * g0])  # np.cross's arithmetic
    return float(math.atan2(cross @ d, b @ g)), dist


def least_norm(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The least-norm solution of A x = b for a wide A of full row rank: x = Aᵀ (A Aᵀ)⁻¹ b.

    A Aᵀ solved directly where its Cholesky factor exists; where it has none, or its diagonal spans more than
    :data:`MAX_FACTOR_RATIO` (rows nearly dependent), the pseudo-inverse solution of ``numpy.linalg.lstsq``
    (singular values below 1e-10 of the largest dropped), which is the same x when A has full row rank.
    """
    G = A @ A.T
    try:
        L = np.linalg.cholesky(G)
    except np.linalg.LinAlgError:
        L = None
    if L is not None:
        diag = np.diagonal(L)
        if diag.min() * MAX_FACTOR_RATIO >= diag.max():
            return A.T @ np.linalg.solve(G, b)
    return np.linalg.lstsq(A, b, rcond=1e-10)[0]


class ReactiveController:
    """Tip velocity toward the target through the pseudo-inverse of the tip Jacobian.

    Parameters
    ----------
    settings : ReactiveSettings

    Examples
    --------
    With the needle 2 cm in and a target 4 mm to the side at 8 cm, the command inserts and turns the bevel:

    >>> import numpy as np
    >>> import mpc_needle as mn
    >>> model = mn.NeedleModel(mn.load_needle("chiba-22g"), mn.load_tissue("gelatin-phantom"))
    >>> p, R = model.initial_pose()
    >>> _ = model.update(p + 0.02 * R[:, 2], R)
    >>> step = mn.ReactiveController().step(model, np.array([0.004, 0.0, 0.08]), np.zeros(6))
    >>> v, w = step.command[:3], step.command[3:]      # base velocity (m/s) and angular velocity (rad/s), world
    >>> bool(v[2] > 0), step.status
    (True, 'reactive')
    >>> float(w[2])                                      # roll about the shaft, at its limit (rad/s)
    -1.0
    """

    def __init__(self, settings: ReactiveSettings | None = None) -> None:
        self.settings = settings or ReactiveSettings()
        s = self.settings.rotation_scale_m
        self._weights = np.array([1.0, 1.0, 1.0, 1.0 / s, 1.0 / s, 1.0 / s])

    def roll_rate(self, model: NeedleModel, target_m: np.ndarray) -> float:
        """Commanded roll rate about the shaft to bring the bevel toward the target, rad/s."""
        s = self.settings
        angle, dist = bevel_misalignment(model, target_m)
        fade = min(1.0, dist / s.roll_deadband_m) if s.roll_deadband_m > 0 else 1.0
        return float(np.clip(s.roll_gain_per_s * fade * angle, -s.max_roll_rate_rad_s, s.max_roll_rate_rad_s))

    def command(self, model: NeedleModel, target_m: np.ndarray) -> np.ndarray:
        """Base velocity screw (v, ω) for the current model state, m/s and rad/s (world, about the base).

        The tip is driven toward the target at ``tip_speed_m_s``; a target less than 1 nm from the tip
        (``MIN_TARGET_DISTANCE_M``) has no direction, and the tip goes straight on along its own.
        """
        st = model.state
        J = model.tip_jacobian()
        d = st.tip_direction / np.linalg.norm(st.tip_direction)
        to_target = np.asarray(target_m, float) - st.tip
        dist = float(np.linalg.norm(to_target))
        # toward the target; one closer to the tip than 1 nm has no direction: straight on
        v_t = self.settings.tip_speed_m_s * (to_target / dist if dist >= MIN_TARGET_DISTANCE_M else d)
        A = np.empty((4, 6))
        A[:3] = J[:3]
        A[3] = d @ J[3:]  # tip velocity and tip roll rate
        A *= self._weights
        rhs = np.empty(4)
        rhs[:3] = v_t
        rhs[3] = self.roll_rate(model, target_m)
        V = self._weights * least_norm(A, rhs)
        if not np.all(np.isfinite(V)):
            raise FloatingPointError("reactive command is not finite")
        return V

    def safe_command(self, model: NeedleModel, target_m: np.ndarray) -> tuple[np.ndarray, bool]:
        """:meth:`command`, or a stop (zero screw) if it fails (e.g. a non-finite Jacobian); and whether it failed."""
        try:
            return self.command(model, target_m), False
        except (FloatingPointError, ValueError, RuntimeError, np.linalg.LinAlgError):
            return np.zeros(6), True

    def step(self, model: NeedleModel, target_m: np.ndarray, robot_velocity: np.ndarray | None = None,
             offset_at=None, stretch_offset_m: np.ndarray | None = None,
             correction_m: np.ndarray | None = None, obstacle_m: np.ndarray | None = None) -> StepRecord:
        """One control step (the :class:`~mpc_needle.control.protocol.Controller` call; the robot velocity, the
        tissue forecast, the stretch reference, the tip correction and the obstacle are unused): a failed command
        becomes a stop, status "reactive failed: stop"."""
        t0 = time.perf_counter()
        V, failed = self.safe_command(model, target_m)
        return StepRecord(V, "reactive failed: stop" if failed else "reactive", 0, 0.0,
                          1e3 * (time.perf_counter() - t0), math.nan)
