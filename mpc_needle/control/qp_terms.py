"""The MPC's costs and constraints as QP terms (:mod:`mpc_needle.control.qp_assembly`), and what they read.

:class:`PlanContext` holds one control period's quantities, computed once by the controller from the rollout
along the plan (:mod:`mpc_needle.control.horizon`): the linearisation, the goals, the crossing of the target
depth, the stretch at the stations and its Jacobian, the obstacle's place.  The terms read it and write only
their own rows and cost:

=========================  ===========================================================  =====================
term                       what                                                         rows (B blocks)
=========================  ===========================================================  =====================
:class:`TrackingCost`      transversal distance at each step, the lateral error at the  —
                           target depth's crossing (free arrival)
:class:`EffortCost`        deviation from nominal insertion, roll toward the reactive   —
                           law's, change of the command
:class:`AccelerationRows`  the command's change between blocks within the acceleration  6 B
:class:`InsertionRows`     insertion speed bounds (no withdrawal)                       B
:class:`TrustRegionRows`   lateral speed, tilt and roll rates (base frame) within       5 B
                           bounds and a trust region around the plan
:class:`StretchRows`       the lateral tissue stretch at the stations after every       4 × stations × B
                           block, inside an octagon
:class:`ObstacleRows`      the obstacle's clearance (tip, look-ahead, shaft) with a     N + 2 B, one variable
                           penalised slack
=========================  ===========================================================  =====================

Units: SI (m, s, rad; velocities m/s and rad/s); the cost is dimensionless.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..model.needle_model import NeedleModel
from .horizon import BlockedHorizon, Linearisation
from .obstacle import Obstacle, choose_side, required_lateral
from .qp_assembly import QPColumns, QPRows, QPTerm

__all__ = ["AccelerationRows", "EffortCost", "InsertionRows", "ObstacleRows", "PlanContext", "StretchRows",
           "TrackingCost", "TrustRegionRows", "axis_at_depth", "block_differences"]

#: Unit directions 0°, 45°, 90°, 135° in the lateral plane (rows, in lateral-basis coordinates).
OCTAGON = np.array([[1.0, 0.0], [math.sqrt(0.5), math.sqrt(0.5)], [0.0, 1.0], [-math.sqrt(0.5), math.sqrt(0.5)]])


def block_differences(horizon: BlockedHorizon) -> np.ndarray:
    """D (6 B, 6 B) with (D z)_b = V_b − V_{b−1} (V_{−1} = 0): the change of the command between blocks."""
    n = horizon.variables
    return np.eye(n) - np.eye(n, k=-6)


def axis_at_depth(t: np.ndarray, d: np.ndarray, T: np.ndarray, D: np.ndarray, normal: np.ndarray,
                  point: np.ndarray) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
    """Where the tip axis (tip t, unit direction d; their Jacobians T, D in z) crosses the depth of ``point``.

    Returns the distance along the axis λ (m), the projection Q = I − d nᵀ/(n·d), the crossing p = t + λ d (m)
    and its Jacobian Q T + λ Q D (3, 6 B).  The caller checks that n·d is not small.
    """
    nd = float(normal @ d)
    lam = float(normal @ (point - t)) / nd
    Q = np.eye(3) - np.outer(d, normal) / nd
    return lam, Q, t + lam * d, Q @ T + lam * Q @ D


@dataclass(frozen=True)
class PlanContext:
    """One control period's quantities, shared by the QP terms (computed once by the controller).

    Attributes
    ----------
    model : NeedleModel
        The estimator's model (its state now).
    lin : Linearisation
        The rollout along ``z0`` and its linearisation (steps 0 … N).
    z0 : ndarray, shape (6 B,)
        The plan the linearisation is taken along, m/s and rad/s.
    nominal : ndarray, shape (6 B,)
        Nominal insertion along the shaft, m/s.
    u_prev : ndarray, shape (6 B,)
        The robot's velocity now in the first block's place, zeros elsewhere (m/s, rad/s).
    normal, d_b : ndarray, shape (3,)
        The surface normal and the base's shaft axis (world).
    Bl : ndarray, shape (2, 3)
        Lateral basis of the surface plane (rows).
    dt : float
        Horizon step, s.
    goals, shifts : ndarray, shape (N + 1, 3)
        The target at each step (moved with the forecast tissue translation if it moves with the tissue), m, and
        the forecast translation from now, m.
    k_c : int
        The last step above the target depth (0 … N).
    stage : ndarray of bool, shape (N,)
        Steps 1 … N that carry the tracking cost (up to the crossing).
    hit : ndarray, shape (3,)
        The target minus the tip axis's crossing of its depth, m (world).
    M_hit : ndarray, shape (2, 6 B)
        Jacobian of the lateral part of ``hit`` in z.
    roll_rate : float
        The reactive law's roll rate, rad/s (the roll cost's reference; 0 without a roll weight).
    inserted : bool
        The needle is in the tissue with a cut path (the stretch rows apply).
    stretch_now : ndarray, shape (k, 3) or None
        The model's lateral stretch at the stations (then the obstacle's depth, if the tip is past it), m.
    stretch_jacobian : ndarray, shape (k, 3, 6) or None
        Its Jacobian in the base screw (m per m/s and rad/s, held one second).
    stations : int
        How many of the first rows of ``stretch_now`` are stations.
    obstacle_centre : ndarray, shape (3,) or None
        The obstacle's centre now in the model's frame, m.
    obstacle_depth_m : float
        Its depth below the surface, m (nan without an obstacle).
    past_obstacle : bool
        The tip is below the obstacle's depth (its shaft rows apply).
    stretch_offset_m : ndarray or None
        The tissue translation the stretch is evaluated at (None: the model's own), m.
    offset_at : callable or None
        ``tau -> forecast tissue translation (m) tau seconds ahead`` (memoised; None: no forecast), for terms
        that need the forecast beyond ``shifts``.
    """

    model: NeedleModel
    lin: Linearisation
    z0: np.ndarray
    nominal: np.ndarray
    u_prev: np.ndarray
    normal: np.ndarray
    d_b: np.ndarray
    Bl: np.ndarray
    dt: float
    goals: np.ndarray
    shifts: np.ndarray
    k_c: int
    stage: np.ndarray
    hit: np.ndarray
    M_hit: np.ndarray
    roll_rate: float
    inserted: bool
    stretch_now: np.ndarray | None
    stretch_jacobian: np.ndarray | None
    stations: int
    obstacle_centre: np.ndarray | None
    obstacle_depth_m: float
    past_obstacle: bool
    stretch_offset_m: np.ndarray | None
    offset_at: Callable[[float], np.ndarray] | None = None


class TrackingCost(QPTerm):
    """The transversal distance e_k = (I − d dᵀ)(g − t) from the tip axis to the target at steps 1 … up to the
    crossing (each weighed by the depth it advances), and, ``terminal_weight`` times, the lateral error where the
    tip axis crosses the target depth; both divided by the square of ``axis_error_scale_m``."""

    name = "tracking"

    def __init__(self, axis_error_scale_m: float, stage_weight: float, terminal_weight: float,
                 insertion_speed_m_s: float) -> None:
        self.w_e = 1.0 / axis_error_scale_m ** 2
        self.stage_weight, self.terminal_weight = stage_weight, terminal_weight
        self.insertion_speed_m_s = insertion_speed_m_s

    def add_cost(self, ctx: PlanContext, cols: QPColumns, P: np.ndarray, q: np.ndarray) -> None:
        n, lin, z0 = cols.n, ctx.lin, ctx.z0
        # e ≈ ē + Me δz, steps 1..N
        d, r = lin.dirs[1:], ctx.goals[1:] - lin.tips[1:]
        Pk = np.eye(3) - d[:, :, None] * d[:, None, :]
        Ed = -np.einsum("ki,ki->k", d, r)[:, None, None] * np.eye(3) - d[:, :, None] * r[:, None, :]
        Me = -np.einsum("kij,kjn->kin", Pk, lin.T) + np.einsum("kij,kjn->kin", Ed, lin.D)
        ce = np.einsum("kij,kj->ki", Pk, r) - Me @ z0
        c_hit = ctx.Bl @ ctx.hit - ctx.M_hit @ z0
        # each step's transversal distance weighs in proportion to the depth it advances (a cost per unit of
        # insertion, not per unit of time: summed over the steps before the crossing, a cost per unit of time
        # would pay the plan for arriving early)
        stage = ctx.stage
        w_k = np.sqrt(np.clip(lin.speeds, 0.0, None) / self.insertion_speed_m_s)[stage]
        Me_s, ce_s = (Me[stage] * w_k[:, None, None]).reshape(-1, n), (ce[stage] * w_k[:, None]).ravel()
        M_hit, w_s = ctx.M_hit, self.stage_weight
        P[:n, :n] += self.w_e * (w_s * Me_s.T @ Me_s + self.terminal_weight * M_hit.T @ M_hit)
        q[:n] += self.w_e * (w_s * Me_s.T @ ce_s + self.terminal_weight * M_hit.T @ c_hit)


class EffortCost(QPTerm):
    """The deviation from nominal insertion (lateral translation and rotation ``effort_weight``, the insertion
    speed ``insertion_weight``), per block in proportion to its length; the roll rate about the shaft toward the
    reactive law's (``roll_weight``); the change of the command from the robot's velocity and between blocks
    (``smoothness_weight``).  Velocities over ``speed_scale_m_s`` and ``rate_scale_rad_s``."""

    name = "effort"

    def __init__(self, horizon: BlockedHorizon, speed_scale_m_s: float, rate_scale_rad_s: float,
                 effort_weight: float, insertion_weight: float, roll_weight: float, smoothness_weight: float) -> None:
        B = len(horizon.blocks)
        n = 6 * B
        scale = np.r_[[speed_scale_m_s] * 3, [rate_scale_rad_s] * 3]
        self.w_u = 1.0 / scale ** 2
        self.effort_weight, self.insertion_weight, self.roll_weight = effort_weight, insertion_weight, roll_weight
        self.smoothness_weight = smoothness_weight
        self.lengths = np.asarray(horizon.blocks, float)
        self.Dm = block_differences(horizon)
        self.w_tiled = np.tile(self.w_u, B)
        self.P_smooth = smoothness_weight * self.Dm.T @ np.diag(self.w_tiled) @ self.Dm
        bd = np.arange(n).reshape(B, 6)
        self._bd_rows = np.repeat(bd[:, :, None], 6, axis=2)  # (B, 6, 6) row and column indices of the blocks
        self._bd_cols = np.repeat(bd[:, None, :], 6, axis=1)

    def _block_diagonal(self, M: np.ndarray) -> np.ndarray:
        """The (6 B, 6 B) block-diagonal matrix of M (6, 6) times each block's length."""
        n = len(self.Dm)
        out = np.zeros((n, n))
        out[self._bd_rows, self._bd_cols] = self.lengths[:, None, None] * M
        return out

    def add_cost(self, ctx: PlanContext, cols: QPColumns, P: np.ndarray, q: np.ndarray) -> None:
        n, d_b, w_u = cols.n, ctx.d_b, self.w_u
        ddT = np.outer(d_b, d_b)
        Wb = np.zeros((6, 6))
        Wb[:3, :3] = w_u[0] * (self.effort_weight * (np.eye(3) - ddT) + self.insertion_weight * ddT)
        Wb[3:, 3:] = w_u[3] * (self.effort_weight * np.eye(3) + self.roll_weight * ddT)
        P[:n, :n] += self._block_diagonal(Wb) + self.P_smooth
        ref = ctx.nominal.reshape(-1, 6)
        q_eff = (self.lengths[:, None] * (ref @ Wb)).ravel()
        q_eff.reshape(-1, 6)[:, 3:] += self.lengths[:, None] * (w_u[3] * self.roll_weight * ctx.roll_rate * d_b)
        q[:n] += -q_eff - self.smoothness_weight * self.Dm.T @ (self.w_tiled * ctx.u_prev)


class AccelerationRows(QPTerm):
    """‖V_b − V_{b−1}‖ <= a_max × (time between blocks) per axis, V_{−1} the robot's velocity now."""

    name = "acceleration"

    def __init__(self, horizon: BlockedHorizon, max_acceleration: np.ndarray) -> None:
        B = len(horizon.blocks)
        self.rows = 6 * B
        self.Dm = block_differences(horizon)
        lengths = np.asarray(horizon.blocks, float)
        gaps = np.r_[1.0, 0.5 * (lengths[1:] + lengths[:-1])] * horizon.step_s  # time between blocks, s
        self.da = np.repeat(gaps, 6) * np.tile(np.asarray(max_acceleration, float), B)

    def pattern(self, cols: QPColumns) -> np.ndarray:
        mask = np.zeros((self.rows, cols.nx), bool)
        mask[:, : cols.n] = self.Dm != 0
        return mask

    def constant(self, cols: QPColumns, out: QPRows) -> None:
        out.A[:, : cols.n] = self.Dm

    def update(self, ctx: PlanContext, cols: QPColumns, out: QPRows) -> None:
        out.lower[:], out.upper[:] = ctx.u_prev - self.da, ctx.u_prev + self.da


class InsertionRows(QPTerm):
    """The insertion speed d_bᵀ v_b of each block within [``low``, ``high``], m/s."""

    name = "insertion"

    def __init__(self, horizon: BlockedHorizon, low_m_s: float, high_m_s: float) -> None:
        self.rows = len(horizon.blocks)
        self.low, self.high = low_m_s, high_m_s

    def pattern(self, cols: QPColumns) -> np.ndarray:
        mask = np.zeros((self.rows, cols.nx), bool)
        for b in range(self.rows):
            mask[b, 6 * b: 6 * b + 3] = True
        return mask

    def constant(self, cols: QPColumns, out: QPRows) -> None:
        out.lower[:], out.upper[:] = self.low, self.high

    def update(self, ctx: PlanContext, cols: QPColumns, out: QPRows) -> None:
        B = self.rows
        out.A[np.arange(B)[:, None], 6 * np.arange(B)[:, None] + np.arange(3)] = ctx.d_b


class TrustRegionRows(QPTerm):
    """Each block's lateral speed (base x, y), tilt rates (x, y) and roll rate (z) in the base frame, five rows:
    within ``rate_bound`` and within ``trust`` of the plan the linearisation is taken along."""

    name = "trust"

    def __init__(self, horizon: BlockedHorizon, rate_bound: np.ndarray, trust: np.ndarray) -> None:
        self.B = B = len(horizon.blocks)
        self.rows = 5 * B
        #: The bounds without the trust region (5 B,): what a re-solve without it takes.
        self.rate_bound = np.tile(np.asarray(rate_bound, float), B)
        self.trust = np.tile(np.asarray(trust, float), B)

    def pattern(self, cols: QPColumns) -> np.ndarray:
        mask = np.zeros((self.rows, cols.nx), bool)
        for b in range(self.B):
            mask[5 * b: 5 * b + 2, 6 * b: 6 * b + 3] = True
            mask[5 * b + 2: 5 * b + 5, 6 * b + 3: 6 * b + 6] = True
        return mask

    def update(self, ctx: PlanContext, cols: QPColumns, out: QPRows) -> None:
        Rt = ctx.model.rotation.T  # rows: the base's x, y, z axes (world)
        for b in range(self.B):
            out.A[5 * b: 5 * b + 2, 6 * b: 6 * b + 3] = Rt[:2]
            out.A[5 * b + 2: 5 * b + 5, 6 * b + 3: 6 * b + 6] = Rt
        zb = ctx.z0.reshape(self.B, 2, 3)
        ref = np.concatenate([zb[:, 0] @ Rt[:2].T, zb[:, 1] @ Rt.T], axis=1).ravel()  # the rows' order
        out.lower[:] = np.maximum(ref - self.trust, -self.rate_bound)
        out.upper[:] = np.minimum(ref + self.trust, self.rate_bound)


class StretchRows(QPTerm):
    """The lateral stretch at the stations after every block: ‖o·r‖ <= b cos(22.5°) in four directions o 45° apart
    (an octagon inside the circle of radius b = ``bound_m``); where the stretch already exceeds that, it may not
    grow.  Unbounded rows until the needle is inserted."""

    name = "stretch"

    def __init__(self, horizon: BlockedHorizon, stations: int, bound_m: float) -> None:
        self.B = len(horizon.blocks)
        self.per_block = 4 * stations
        self.rows = self.per_block * self.B
        self.half_width = bound_m * math.cos(math.pi / 8)
        self.L = horizon.steps_before()

    def pattern(self, cols: QPColumns) -> np.ndarray:
        mask = np.zeros((self.rows, cols.nx), bool)
        m = self.per_block
        for b in range(self.B):  # the stretch after block b depends on the blocks up to it
            mask[m * b: m * (b + 1), : 6 * (b + 1)] = True
        return mask

    def update(self, ctx: PlanContext, cols: QPColumns, out: QPRows) -> None:
        if not ctx.inserted:
            return
        k, B = ctx.stations, self.B
        O = OCTAGON @ ctx.Bl  # four directions in the lateral plane, 45° apart
        now = (ctx.stretch_now[:k] @ O.T).ravel()  # (4k,)
        Js = np.einsum("ij,kjl->kil", O, ctx.stretch_jacobian[:k]).reshape(-1, 6)  # (4k, 6)
        bound = np.maximum(self.half_width, np.abs(now))
        m = len(now)
        out.A[:, : cols.n] = ((self.L * ctx.dt)[:, None, :, None] * Js[None, :, None, :]).reshape(m * B, -1)
        out.lower[:] = np.tile(-bound - now, B)
        out.upper[:] = np.tile(bound - now, B)


class ObstacleRows(QPTerm):
    """The obstacle's clearance (:mod:`mpc_needle.control.obstacle`), each row ``a·z + slack >= b``: the tip
    after every step whose depth is near the obstacle's (N rows), the tip axis after every block continued to
    its depth while the tip is above it (B), and the shaft at its depth after every block once the tip is past it
    (B).  One own variable, the slack (>= 0, m), penalised ``weight``; the side to pass on is chosen once and
    kept until :meth:`reset`."""

    name = "obstacle"
    variables = 1

    def __init__(self, obstacle: Obstacle, horizon: BlockedHorizon, margin_m: float, weight: float) -> None:
        self.obstacle, self.horizon, self.margin_m, self.weight = obstacle, horizon, margin_m, weight
        self.rows = horizon.steps + 2 * len(horizon.blocks)
        self.L = horizon.steps_before()
        #: The side to pass on (a unit vector in the lateral plane, world), or None until chosen.
        self.side: np.ndarray | None = None

    def variable_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        return np.zeros(1), np.full(1, np.inf)

    def pattern(self, cols: QPColumns) -> np.ndarray:
        h = self.horizon
        N, B = h.steps, len(h.blocks)
        mask = np.zeros((self.rows, cols.nx), bool)
        blocks = h.block_of_step
        for k in range(N):  # the tip after step k+1 depends on the blocks up to that step's
            mask[k, : 6 * (blocks[k] + 1)] = True
        for b in range(B):  # the look-ahead after block b, and the shaft after it
            mask[N + b, : 6 * (b + 1)] = True
            mask[N + B + b, : 6 * (b + 1)] = True
        mask[:, cols.own] = True
        return mask

    def constant(self, cols: QPColumns, out: QPRows) -> None:
        out.A[:, cols.own] = 1.0

    def add_cost(self, ctx: PlanContext, cols: QPColumns, P: np.ndarray, q: np.ndarray) -> None:
        P[cols.own, cols.own] += self.weight

    def reset(self) -> None:
        self.side = None

    def update(self, ctx: PlanContext, cols: QPColumns, out: QPRows) -> None:
        h, model, lin = self.horizon, ctx.model, ctx.lin
        N, n, B, dt, Bl = h.steps, cols.n, len(h.blocks), ctx.dt, ctx.Bl
        normal = model.surface_normal
        c0 = ctx.obstacle_centre
        R = self.obstacle.keep_out_m(0.5 * model.needle.outer_diameter_m, self.margin_m)
        centres = c0 + ctx.shifts  # the obstacle moves with the forecast tissue translation
        tips = lin.tips
        depth = (tips - model.surface_point) @ normal
        margin = 0.5 * np.abs(lin.speeds) * dt  # the nominal depth of a step is uncertain by this much
        gap = depth[1:] - (centres[1:] - model.surface_point) @ normal
        near = np.abs(gap) < R + margin
        # the tip axis after each block, continued to the obstacle's depth while the tip is above it: where it
        # crosses that depth and the crossing's Jacobian, by block
        ends = h.block_ends
        crossings = {}
        for b, k in enumerate(ends):
            if gap[k - 1] < -R and float(normal @ lin.dirs[k]) > 0.1:
                crossings[b] = axis_at_depth(tips[k], lin.dirs[k], lin.T[k - 1], lin.D[k - 1], normal,
                                             centres[k])[2:]
        ahead = bool(crossings)
        shaft = ctx.inserted and ctx.past_obstacle
        if self.side is None and (near.any() or ahead or shaft):
            if near.any():  # the nominal tip where its depth is closest to the obstacle's
                k = int(np.argmin(np.abs(gap)))
                closest = tips[k + 1] - centres[k + 1]
            elif ahead:  # the latest crossing
                b = max(crossings)
                closest = crossings[b][0] - centres[ends[b]]
            else:
                closest = tips[0] - c0
            self.side = choose_side(Bl.T @ (Bl @ closest), Bl.T @ (Bl @ (ctx.goals[0] - c0)), R, Bl[0])
        if self.side is None:
            return
        a_side = self.side @ Bl.T @ Bl  # the side, in the lateral plane (world)
        z0, A, lo = ctx.z0, out.A, out.lower
        need = required_lateral(R, np.maximum(np.abs(gap) - margin, 0.0))
        for k in np.nonzero(near)[0]:
            a = a_side @ lin.T[k]
            A[k, :n] = a
            lo[k] = need[k] - a_side @ (tips[k + 1] - centres[k + 1]) + a @ z0
        for b, (p_axis, M_axis) in crossings.items():
            a = a_side @ M_axis
            A[N + b, :n] = a
            lo[N + b] = R - a_side @ (p_axis - centres[ends[b]]) + a @ z0
        if shaft:  # the needle at the obstacle's depth, after every block (the stretch Jacobian's last station)
            point = model.rest_path_world(np.array([ctx.obstacle_depth_m]))[0] + ctx.stretch_now[-1]
            if ctx.stretch_offset_m is not None:
                point = point + (np.asarray(ctx.stretch_offset_m, float) - model.tissue_offset)
            a = a_side @ ctx.stretch_jacobian[-1]  # (6,)
            A[N + B: N + 2 * B, :n] = ((self.L * dt)[:, :, None] * a).reshape(B, -1)
            lo[N + B: N + 2 * B] = R - a_side @ (point - c0)
