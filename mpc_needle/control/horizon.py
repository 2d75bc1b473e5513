"""The MPC's horizon: move blocking, the rollout along a plan and its linearisation (tip, direction, bevel roll).

The horizon has N steps of ``dt`` seconds.  Move blocking holds one base
screw over each block of consecutive steps, so a horizon long enough to
cover a breathing cycle (≥ 5 s) keeps a small QP: the decision variable is
z = (V_0 … V_{B−1}), one screw (v, ω) per block.

The rollout drives the estimator's model along the plan (each step an
update that cuts, with the tissue translation the motion model forecasts at
its end); a step that would advance the tip more than the cut-path segment is
split into sub-steps so the compiled kernel never falls back.

The linearisation propagates the deviations of the tip t, its unit direction
d and the bevel's roll angle θ about the shaft (a state, so the plan can
steer with the bevel):

    δθ_{k+1} = δθ_k + d_bᵀ δω_k dt
    δd_{k+1} = δd_k − [d̄_k]× J_k^ω δu_k dt + g_k δθ_k
    δt_{k+1} = δt_k + J_k^v δu_k dt + v_k dt δd_k + h_k δθ_k

J_k: the exact tip Jacobian at step k (generated code), v_k: the nominal
insertion speed, d_b: the shaft axis at the base.  g_k and h_k, the change of
the direction and the tip over step k per radian of bevel roll held since
step 0, come from the rollout itself: a second rollout with the base rolled
by ``ROLL_STEP_RAD`` about its shaft, differenced step by step (the first
step's roll acts through the Jacobian's roll column).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..errors import ParameterError, check_positive, check_range
from ..model.geometry import exp_so3, screw_poses
from ..model.needle_model import NeedleModel

__all__ = ["BlockedHorizon", "Linearisation", "ROLL_STEP_RAD", "RollSensitivity", "linearise", "roll_sensitivity",
           "rollout"]

#: Roll of the base (rad) in the rollout that measures the bevel's effect: 1.1°, small enough that the bevel's
#: lateral offset moves linearly (second order 1e-4 relative) and large enough that the cut nodes' discrete
#: depths do not make the difference noisy.
ROLL_STEP_RAD = 0.02

#: The rollout holds the base this far above the tissue surface, m.
MIN_BASE_HEIGHT_M = 5e-3

#: A rollout step advancing the tip more than this fraction of the cut-path segment is split into sub-steps.
SUBSTEP_FRACTION = 0.9


@dataclass(frozen=True)
class BlockedHorizon:
    """N steps of ``step_s`` seconds, the screw held constant over each block of ``blocks`` steps.

    Attributes
    ----------
    step_s : float
        Duration of one step, s.
    blocks : tuple of int
        Steps per block (their sum is N).
    """

    step_s: float
    blocks: tuple[int, ...]

    def __post_init__(self) -> None:
        check_positive("step_s", self.step_s, "horizon")
        if not self.blocks or any(int(b) != b or b < 1 for b in self.blocks):
            raise ParameterError("blocks", self.blocks, "a non-empty tuple of integers >= 1", "horizon")

    @property
    def steps(self) -> int:
        """N, the number of rollout steps."""
        return int(sum(self.blocks))

    @property
    def duration_s(self) -> float:
        """The horizon's length, s."""
        return self.steps * self.step_s

    @property
    def variables(self) -> int:
        """Size of z, 6 per block."""
        return 6 * len(self.blocks)

    @property
    def block_of_step(self) -> np.ndarray:
        """Block index of each step, shape (N,)."""
        return np.repeat(np.arange(len(self.blocks)), self.blocks)

    @property
    def block_ends(self) -> np.ndarray:
        """The step (1 .. N) at which each block ends, shape (B,)."""
        return np.cumsum(self.blocks)

    def expand(self, z: np.ndarray) -> np.ndarray:
        """The per-step plan (N, 6) of a blocked plan z (6 B,)."""
        return np.asarray(z, float).reshape(-1, 6)[self.block_of_step]

    def steps_before(self) -> np.ndarray:
        """L (B, B): L[c, b] = steps of block b before the end of block c (a block's steps up to that end)."""
        ends = self.block_ends
        starts = ends - np.asarray(self.blocks)
        return np.clip(ends[:, None] - starts[None, :], 0, np.asarray(self.blocks)[None, :]).astype(float)


@dataclass(frozen=True)
class RollSensitivity:
    """Per step k (0 .. N−1): the change of tip direction g_k and of tip h_k over step k per radian of roll, (N, 3)."""

    g: np.ndarray
    h: np.ndarray


@dataclass(frozen=True)
class Linearisation:
    """The nominal rollout and the sensitivities of steps 1 .. N to the blocked plan z.

    Attributes
    ----------
    tips, dirs : ndarray, shape (N + 1, 3)
        Nominal tip (m) and unit tip direction at steps 0 .. N.
    T, D : ndarray, shape (N, 3, 6 B)
        d tip / dz (m per m/s or rad/s) and d direction / dz at steps 1 .. N.
    speeds : ndarray, shape (N,)
        Nominal insertion speed along the shaft at each step, m/s.
    """

    tips: np.ndarray
    dirs: np.ndarray
    T: np.ndarray
    D: np.ndarray
    speeds: np.ndarray


def _substeps(model: NeedleModel, plan: np.ndarray, step_s: float) -> np.ndarray:
    """Sub-steps per step, so that none advances the tip more than SUBSTEP_FRACTION of a cut segment."""
    d_b = model.rotation[:, 2]
    advance = np.abs(plan[:, :3] @ d_b) * step_s
    limit = SUBSTEP_FRACTION * model.discretisation.cut_segment_length_m
    return np.maximum(1, np.ceil(advance / limit)).astype(int)


def _rollout(model: NeedleModel, plan: np.ndarray, step_s: float, offset_at: Callable[[float], np.ndarray] | None,
             roll_rad: float = 0.0):
    """Tips, directions (N + 1, 3) and Jacobians at the start of each step (N, 6, 6) along a per-step plan; the
    base rolled by ``roll_rad`` about its shaft from the first step on."""
    sub = _substeps(model, plan, step_s)
    fine = np.repeat(plan, sub, axis=0)
    dt = np.repeat(step_s / sub, sub)
    poses = screw_poses(model.position, model.rotation, fine, dt)
    # a long horizon near the end of the insertion would drive the base into the surface: the rollout holds the
    # base once it comes within MIN_BASE_HEIGHT_M of it (only steps past the target depth, which carry no cost)
    height = (model.surface_point - poses[:, :3]) @ model.surface_normal
    low = np.nonzero(height < MIN_BASE_HEIGHT_M)[0]
    if len(low):
        poses[low[0]:] = poses[low[0] - 1] if low[0] else np.r_[model.position, model.rotation.ravel()]
    if roll_rad:
        Rz = exp_so3(np.array([0.0, 0.0, roll_rad]))
        poses[:, 3:] = (poses[:, 3:].reshape(-1, 3, 3) @ Rz).reshape(-1, 9)
    offsets = None if offset_at is None else np.array([offset_at(t) for t in np.cumsum(dt)])
    tips, dirs, jacs = model.rollout_poses(poses, offsets)
    ends = np.concatenate(([0], np.cumsum(sub)))
    return tips[ends], dirs[ends], jacs[ends[:-1]]


def rollout(model: NeedleModel, horizon: BlockedHorizon, z: np.ndarray,
            offset_at: Callable[[float], np.ndarray] | None = None):
    """The model driven along the blocked plan z: tips, directions (N + 1, 3) and the tip Jacobians at the start
    of each step (N, 6, 6); the model is left as it was."""
    n = horizon.variables
    check_range("z", len(z), n, n, "horizon", integer=True)
    return _rollout(model, horizon.expand(z), horizon.step_s, offset_at)


def roll_sensitivity(model: NeedleModel, horizon: BlockedHorizon, z: np.ndarray,
                     offset_at: Callable[[float], np.ndarray] | None = None, nominal=None) -> RollSensitivity:
    """The bevel's effect along the horizon (see the module notes): one extra rollout with the base rolled by
    :data:`ROLL_STEP_RAD`.  ``nominal``: the :func:`rollout` along z, if already computed."""
    plan = horizon.expand(z)
    dt = horizon.step_s
    if nominal is None:
        nominal = rollout(model, horizon, z, offset_at)
    tips, dirs = nominal[0], nominal[1]
    tr, dr, _ = _rollout(model, plan, dt, offset_at, ROLL_STEP_RAD)
    St, Sd = (tr - tips) / ROLL_STEP_RAD, (dr - dirs) / ROLL_STEP_RAD
    speeds = plan[:, :3] @ model.rotation[:, 2]
    g, h = np.zeros((horizon.steps, 3)), np.zeros((horizon.steps, 3))
    g[1:] = Sd[2:] - Sd[1:-1]
    h[1:] = St[2:] - St[1:-1] - (speeds[1:] * dt)[:, None] * Sd[1:-1]
    return RollSensitivity(g, h)


def linearise(model: NeedleModel, horizon: BlockedHorizon, z: np.ndarray,
              offset_at: Callable[[float], np.ndarray] | None = None,
              roll: RollSensitivity | None = None, nominal=None) -> Linearisation:
    """Roll the model out along the blocked plan z and propagate the deviations (module notes).

    Parameters
    ----------
    model : NeedleModel
        Left as it was.
    horizon : BlockedHorizon
    z : ndarray, shape (6 B,)
        Blocked plan, m/s and rad/s (world, about the base).
    offset_at : callable, optional
        ``tau -> tissue translation (m) tau seconds ahead`` (None: unchanged).
    roll : RollSensitivity, optional
        The bevel's effect (None: the roll acts through the Jacobians only).
    nominal : tuple, optional
        The :func:`rollout` along z, if already computed.
    """
    plan = horizon.expand(z)
    dt, N, n = horizon.step_s, horizon.steps, horizon.variables
    tips, dirs, jacs = rollout(model, horizon, z, offset_at) if nominal is None else nominal
    d_b = model.rotation[:, 2]
    speeds = plan[:, :3] @ d_b
    blocks = horizon.block_of_step
    # the instantaneous effect of each step's screw: tip velocity and direction rate (world), per unit screw
    Jv = jacs[:, :3] * dt
    sk = np.zeros((N, 3, 3))  # [d_k]x
    sk[:, 0, 1], sk[:, 0, 2], sk[:, 1, 2] = -dirs[:-1, 2], dirs[:-1, 1], -dirs[:-1, 0]
    sk[:, 1, 0], sk[:, 2, 0], sk[:, 2, 1] = dirs[:-1, 2], -dirs[:-1, 1], dirs[:-1, 0]
    Jd = np.einsum("kij,kjl->kil", sk, jacs[:, 3:]) * -dt
    T, D = np.empty((N, 3, n)), np.empty((N, 3, n))
    xt, xd, xr = np.zeros((3, n)), np.zeros((3, n)), np.zeros(n)
    roll_step = d_b * dt
    for k in range(N):  # written in place into T[k], D[k], which then hold x_t, x_d of step k
        c = slice(6 * blocks[k], 6 * blocks[k] + 6)
        np.multiply(xd, speeds[k] * dt, out=T[k])
        T[k] += xt  # x_t + (speed dt) x_d
        if roll is not None:
            T[k] += roll.h[k][:, None] * xr
            np.multiply(roll.g[k][:, None], xr, out=D[k])
            D[k] += xd  # x_d + g x_r
        else:
            D[k] = xd
        xt, xd = T[k], D[k]
        xt[:, c] += Jv[k]
        xd[:, c] += Jd[k]
        xr[c.start + 3: c.stop] += roll_step
    return Linearisation(tips, dirs, T, D, speeds)
