"""Model-predictive targeting control: a sparse QP over the base velocity screw, solved by OSQP.

Each control period (real-time-iteration style):

1. the estimator's needle model is rolled out along the previous plan (N steps
   of ``dt_h`` covering ``horizon_insertion_m`` of insertion), with the tissue
   translation its motion model predicts, giving the nominal tip t̄_k, tip
   direction d̄_k and the exact tip Jacobians J_k from the generated code;
2. tip and tip direction are linearised along that rollout, the deviations
   propagating step by step: δd_{k+1} = δd_k − [d̄_k]× J_k^ω δu_k dt_h and
   δt_{k+1} = δt_k + J_k^v δu_k dt_h + v_k dt_h δd_k (v_k: nominal insertion
   speed, so a change of direction moves the later tip).  The bevel's
   orientation is not a state of this linearisation: a roll acts through the
   instantaneous Jacobians and the roll cost only (it is measured to be off by
   ~70 % over the horizon, so the roll follows the reactive law's);
3. the QP in u = (V_0 … V_{N−1}) is updated in place (fixed sparsity) and
   solved warm-started.

Cost: the transversal distance from the tip axis to the target (the paper's
Fig. 5 quantity) at every step, its value where the axis crosses the target
depth at the end of the horizon, the deviation from nominal insertion, the
change of the command (smoothness, from the robot's current velocity) and the
bevel orientation (the roll rate of the reactive law).  Constraints: velocity
and acceleration limits per axis (the acceleration over a horizon step; ruckig
enforces the robot's real limits), insertion speed bounds (no withdrawal), and
the lateral tissue stretch at stations from the surface to the tip, kept
inside an octagon inscribed in the bound's circle (or, where it already
exceeds it, not increased), linearised.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import osqp
import scipy.sparse as sps

from ..errors import ParameterError, check_finite, check_positive, check_range
from ..model.geometry import skew
from ..model.needle_model import NeedleModel
from ..model.robot_params import RobotParams
from ..model.tissue_stretch import lateral_basis, station_depths, stretch_jacobian, stretch_vectors
from .protocol import StepRecord
from .reactive import ReactiveController

#: A stretch row of the QP within this distance (m) of its bound is active: 2 × the default OSQP eps_abs.
STRETCH_ACTIVE_M = 2e-5

#: Unit directions 0°, 45°, 90°, 135° in the lateral plane (rows, in lateral-basis coordinates).
_OCTAGON = np.array([[1.0, 0.0], [math.sqrt(0.5), math.sqrt(0.5)], [0.0, 1.0], [-math.sqrt(0.5), math.sqrt(0.5)]])


@dataclass(frozen=True)
class PredictiveSettings:
    """Settings of :class:`PredictiveController` (SI units).

    Attributes
    ----------
    horizon_steps : int
        N, number of steps of the horizon.
    horizon_insertion_m : float
        Insertion covered by the horizon at the nominal speed, m (sets dt_h).
        Once the nominal rollout reaches the target depth within the horizon,
        the terminal cost is the lateral tip error at that step (the
        targeting error) and later steps carry no tracking cost.
    insertion_speed_m_s : float
        Nominal insertion speed along the shaft, m/s.
    min_insertion_speed_m_s, max_insertion_speed_m_s : float
        Bounds on the insertion speed, m/s (a negative minimum allows withdrawal).
    stretch_bound_m : float
        Largest lateral tissue stretch allowed, m.
    stretch_stations : int
        Depths along the inserted needle where the stretch is constrained.
    stretch_jacobian_every : int
        Recompute the stretch Jacobian (6 extra solves) every this many steps;
        in between the last one is reused (it changes slowly with depth).
    axis_error_scale_m, terminal_weight : float
        Scale of the transversal distance in the cost (m) and the weight of its
        value at the target depth relative to one horizon step.
    speed_scale_m_s, rate_scale_rad_s : float
        Scales of translation and rotation velocities in the effort and
        smoothness terms.
    effort_weight, smoothness_weight, roll_weight : float
        Relative weights of those terms.
    eps_abs, eps_rel : float
        OSQP tolerances (the variables are the velocities divided by the
        speed and rate scales; the constraint rows are not scaled).
    max_iter : int
        OSQP iteration limit.
    """

    horizon_steps: int = 10
    horizon_insertion_m: float = 5e-3
    insertion_speed_m_s: float = 2e-3
    min_insertion_speed_m_s: float = 1e-3
    max_insertion_speed_m_s: float = 4e-3
    stretch_bound_m: float = 3e-3
    stretch_stations: int = 5
    stretch_jacobian_every: int = 5
    axis_error_scale_m: float = 1e-3
    terminal_weight: float = 20.0
    speed_scale_m_s: float = 2e-3
    rate_scale_rad_s: float = 0.1
    effort_weight: float = 0.05
    smoothness_weight: float = 0.05
    roll_weight: float = 1.0
    eps_abs: float = 1e-5
    eps_rel: float = 1e-5
    max_iter: int = 4000

    def __post_init__(self) -> None:
        src = "predictive controller"
        for name, high in (("horizon_steps", 100), ("stretch_jacobian_every", 1000), ("stretch_stations", 50),
                           ("max_iter", 10 ** 6)):
            check_range(name, getattr(self, name), 1, high, src, integer=True)
        for name in ("horizon_insertion_m", "insertion_speed_m_s", "max_insertion_speed_m_s", "stretch_bound_m",
                     "axis_error_scale_m", "speed_scale_m_s", "rate_scale_rad_s", "eps_abs", "eps_rel"):
            check_positive(name, getattr(self, name), src)
        for name in ("terminal_weight", "effort_weight", "smoothness_weight", "roll_weight"):
            check_range(name, getattr(self, name), 0.0, None, src)
        check_finite("min_insertion_speed_m_s", self.min_insertion_speed_m_s, src)
        if not self.min_insertion_speed_m_s <= self.insertion_speed_m_s <= self.max_insertion_speed_m_s:
            raise ParameterError("insertion_speed_m_s", self.insertion_speed_m_s,
                                 "min_insertion_speed_m_s <= speed <= max_insertion_speed_m_s", src)

    @property
    def step_s(self) -> float:
        """dt_h, duration of one horizon step, s."""
        return self.horizon_insertion_m / (self.horizon_steps * self.insertion_speed_m_s)


@dataclass(frozen=True)
class QPData:
    """One linearised QP, ½ uᵀPu + qᵀu subject to l <= Au <= u (dense copies, for checks)."""

    P: np.ndarray
    q: np.ndarray
    A: np.ndarray
    lower: np.ndarray
    upper: np.ndarray


class PredictiveController:
    """Linear time-varying MPC on the needle model, solved by OSQP.

    Parameters
    ----------
    robot : RobotParams
        Velocity and acceleration limits.
    settings : PredictiveSettings
    fallback : ReactiveController, optional
        Used when the QP is not solved (default: a reactive controller).
    """

    def __init__(self, robot: RobotParams, settings: PredictiveSettings | None = None,
                 fallback: ReactiveController | None = None) -> None:
        self.settings = s = settings or PredictiveSettings()
        self.robot = robot
        self.fallback = fallback or ReactiveController()
        N = s.horizon_steps
        self._n = 6 * N
        #: The last solved plan u = (V_0 … V_{N-1}), m/s and rad/s (None: the next step starts from nominal
        #: insertion).
        self.plan: np.ndarray | None = None
        #: The OSQP solver, set up on the first step and updated in place (None: set up afresh next step).
        self.solver: osqp.OSQP | None = None
        self._vmax = np.array(robot.max_velocity)
        self._amax = np.array(robot.max_acceleration)
        scale = np.r_[[s.speed_scale_m_s] * 3, [s.rate_scale_rad_s] * 3]
        self._w_u = 1.0 / scale ** 2
        self._S = np.tile(scale, N)
        self._build_patterns()
        # the parts of the QP that are the same at every step
        n, dt = self._n, s.step_s
        self._W = np.tile(self._w_u, N)
        self._Dm = np.eye(n) - np.eye(n, k=-6)
        self._P_effort = s.effort_weight * np.diag(self._W)
        self._P_smooth = s.smoothness_weight * self._Dm.T @ np.diag(self._W) @ self._Dm
        self._A0 = np.zeros((self._rows, n))
        self._A0[:n] = np.eye(n)
        self._A0[n: 2 * n] = self._Dm
        self._v_lo, self._v_hi = -np.tile(self._vmax, N), np.tile(self._vmax, N)
        self._da = np.tile(self._amax * dt, N)
        self.last_qp: QPData | None = None
        self._Js: np.ndarray | None = None
        self._Js_age = 0

    # ------------------------------------------------------------ structure
    def _build_patterns(self) -> None:
        s = self.settings
        N, n = s.horizon_steps, self._n
        m_st = 4 * s.stretch_stations
        rows = n + n + N + m_st * N
        mask = np.zeros((rows, n), bool)
        mask[:n] = np.eye(n, dtype=bool)
        for k in range(N):  # differences u_k - u_{k-1}
            mask[n + 6 * k: n + 6 * k + 6, 6 * k: 6 * k + 6] |= np.eye(6, dtype=bool)
            if k:
                mask[n + 6 * k: n + 6 * k + 6, 6 * (k - 1): 6 * k] |= np.eye(6, dtype=bool)
            mask[2 * n + k, 6 * k: 6 * k + 3] = True  # insertion speed d_b · v_k
            r0 = 2 * n + N + m_st * k
            mask[r0: r0 + m_st, : 6 * k] = True  # stretch at step k+1... depends on u_0..u_{k-1}
            mask[r0: r0 + m_st, 6 * k: 6 * k + 6] = True
        self._A_pattern = sps.csc_matrix(mask.astype(float))
        self._A_idx = self._pattern_index(self._A_pattern)
        P_mask = np.triu(np.ones((n, n), bool))
        self._P_pattern = sps.csc_matrix(P_mask.astype(float))
        self._P_idx = self._pattern_index(self._P_pattern)
        self._rows = rows

    @staticmethod
    def _pattern_index(pattern: sps.csc_matrix) -> tuple[np.ndarray, np.ndarray]:
        cols = np.repeat(np.arange(pattern.shape[1]), np.diff(pattern.indptr))
        return pattern.indices.copy(), cols

    # ------------------------------------------------------------- rollout
    def _rollout(self, model: NeedleModel, plan: np.ndarray, offset_at: Callable[[float], np.ndarray] | None):
        """The model driven along the plan (:meth:`NeedleModel.rollout`), with the tissue translation the
        motion model forecasts for each step."""
        s = self.settings
        dt, N = s.step_s, s.horizon_steps
        offsets = None if offset_at is None else np.array([offset_at((k + 1) * dt) for k in range(N)])
        return model.rollout(plan, dt, offsets)

    def linearise(self, model: NeedleModel, plan: np.ndarray,
                  offset_at: Callable[[float], np.ndarray] | None = None):
        """Roll the model out along ``plan`` and return the nominal tips and tip directions (N+1, 3)
        and the sensitivities T, D (3N × 6N) of the tip and its direction at steps 1..N to the plan."""
        s = self.settings
        N, n, dt = s.horizon_steps, self._n, s.step_s
        d_b = model.rotation[:, 2]
        tips, dirs, jacs = self._rollout(model, plan, offset_at)

        # sensitivities of tip position and direction at steps 1..N to u (3N x 6N each), propagated
        # along the rollout: δd_{k+1} = δd_k - [d_k]× J_k^ω δu_k dt and
        # δt_{k+1} = δt_k + J_k^v δu_k dt + v_k dt δd_k (the insertion carries the tip along its new direction)
        T = np.zeros((3 * N, n))
        D = np.zeros((3 * N, n))
        t_prev, d_prev = np.zeros((3, n)), np.zeros((3, n))
        for k in range(N):
            speed = float(d_b @ plan[6 * k: 6 * k + 3])
            t_new = t_prev + speed * dt * d_prev
            d_new = d_prev.copy()
            t_new[:, 6 * k: 6 * k + 6] += jacs[k][:3] * dt
            d_new[:, 6 * k: 6 * k + 6] += -skew(dirs[k]) @ jacs[k][3:] * dt
            T[3 * k: 3 * k + 3], D[3 * k: 3 * k + 3] = t_new, d_new
            t_prev, d_prev = t_new, d_new
        return tips, dirs, T, D

    # ------------------------------------------------------------------ QP
    def build_qp(self, model: NeedleModel, target_m: np.ndarray, robot_velocity: np.ndarray,
                 offset_at: Callable[[float], np.ndarray] | None = None,
                 stretch_offset_m: np.ndarray | None = None) -> tuple[QPData, float]:
        """Linearise along the rollout and assemble the QP (dense); also returns the predicted end error, m
        (``stretch_offset_m``: as for :meth:`step`)."""
        s = self.settings
        N, n, dt = s.horizon_steps, self._n, s.step_s
        g = np.asarray(target_m, float)
        normal = model.surface_normal
        d_b = model.rotation[:, 2]
        nominal = np.tile(np.r_[s.insertion_speed_m_s * d_b, 0.0, 0.0, 0.0], N)
        plan = nominal.copy() if self.plan is None else self.plan
        tips, dirs, T, D = self.linearise(model, plan, offset_at)

        # transversal distance e_k = (I - d dᵀ)(g - t): e ≈ ē + E_t δt + E_d δd, stacked over k
        Me = np.empty((3 * N, n))
        ce = np.empty(3 * N)
        for k in range(1, N + 1):
            t, d = tips[k], dirs[k]
            r = g - t
            Pk = np.eye(3) - np.outer(d, d)
            Ed = -(d @ r) * np.eye(3) - np.outer(d, r)
            rows = slice(3 * (k - 1), 3 * k)
            Me[rows] = -Pk @ T[rows] + Ed @ D[rows]
            ce[rows] = Pk @ r
        ce -= Me @ plan
        # the step at which the nominal tip reaches the target depth, if within the horizon
        depth = (tips - model.surface_point) @ normal
        g_depth = float(normal @ (g - model.surface_point))
        reach = np.nonzero(depth[1:] >= g_depth)[0]
        k_end = int(reach[0]) + 1 if len(reach) else N
        B = lateral_basis(normal)
        rows_end = slice(3 * (k_end - 1), 3 * k_end)
        t, d = tips[k_end], dirs[k_end]
        nd = float(normal @ d)
        if len(reach) or nd < 0.1:
            # the run ends there (or the tip axis is nearly parallel to the surface):
            # the lateral tip error itself is the targeting error
            hit = g - t
            M_hit = B @ (-T[rows_end])
        else:
            # where the tip axis crosses the target depth after the horizon (lateral components)
            lam = float(normal @ (g - t)) / nd
            Q = np.eye(3) - np.outer(d, normal) / nd
            hit = g - (t + lam * d)
            M_hit = B @ (-Q @ T[rows_end] - lam * Q @ D[rows_end])
        c_hit = B @ hit - M_hit @ plan

        w_e = 1.0 / s.axis_error_scale_m ** 2
        stage = np.repeat(np.arange(1, N + 1) <= k_end, 3)  # no tracking cost once past the target depth
        P = w_e * Me[stage].T @ Me[stage]
        q = w_e * Me[stage].T @ ce[stage]
        P += s.terminal_weight * w_e * M_hit.T @ M_hit
        q += s.terminal_weight * w_e * M_hit.T @ c_hit
        # effort (deviation from nominal insertion) and smoothness (from the robot's velocity)
        W, Dm = self._W, self._Dm
        P += self._P_effort
        q -= s.effort_weight * W * nominal
        P += self._P_smooth
        u_prev = np.zeros(n)
        u_prev[:6] = robot_velocity
        q -= s.smoothness_weight * Dm.T @ (W * u_prev)
        # bevel orientation: roll rate about the shaft toward the reactive law's
        roll_des = self.fallback.roll_rate(model, g)
        sel = np.zeros((N, n))
        for k in range(N):
            sel[k, 6 * k + 3: 6 * k + 6] = d_b
        w_r = s.roll_weight / s.rate_scale_rad_s ** 2
        P += w_r * sel.T @ sel
        q -= w_r * sel.T @ np.full(N, roll_des)

        # constraints (the velocity and acceleration rows are the same every step)
        A = self._A0.copy()
        lo = np.zeros(self._rows)
        hi = np.zeros(self._rows)
        lo[:n], hi[:n] = self._v_lo, self._v_hi
        da = self._da
        lo[n: 2 * n], hi[n: 2 * n] = -da + u_prev, da + u_prev
        for k in range(N):
            A[2 * n + k, 6 * k: 6 * k + 3] = d_b
        lo[2 * n: 2 * n + N], hi[2 * n: 2 * n + N] = s.min_insertion_speed_m_s, s.max_insertion_speed_m_s
        r0 = 2 * n + N
        if model.state.inserted_length_m > 1e-4 and model.cut_path.count > 1:
            depths = station_depths(model, s.stretch_stations)
            O = _OCTAGON @ B  # four directions in the lateral plane, 45° apart
            o = stretch_offset_m
            now = (stretch_vectors(model, depths, None, o) @ O.T).ravel()  # (4k,)
            if self._Js is None or self._Js_age >= s.stretch_jacobian_every:
                self._Js = np.einsum("ij,kjl->kil", O, stretch_jacobian(model, depths, tissue_offset=o)
                                     ).reshape(-1, 6)  # (4k, 6)
                self._Js_age = 0
            self._Js_age += 1
            Js = self._Js
            # |o·r| <= b cos(22.5°) in four directions: an octagon inside the circle of radius b;
            # where the stretch is already beyond it, it may not grow
            bound = np.maximum(s.stretch_bound_m * math.cos(math.pi / 8), np.abs(now))
            m_st = len(now)
            for j in range(N):  # stretch after step k depends on u_0 .. u_k
                A[r0 + m_st * j: r0 + m_st * N, 6 * j: 6 * j + 6] = np.tile(Js * dt, (N - j, 1))
            lo[r0:], hi[r0:] = np.tile(-bound - now, N), np.tile(bound - now, N)
        else:
            lo[r0:], hi[r0:] = -np.inf, np.inf
        predicted = float(np.linalg.norm(hit))
        return QPData(0.5 * (P + P.T), q, A, lo, hi), predicted

    def step(self, model: NeedleModel, target_m: np.ndarray, robot_velocity: np.ndarray,
             offset_at: Callable[[float], np.ndarray] | None = None,
             stretch_offset_m: np.ndarray | None = None) -> StepRecord:
        """Plan and return the first command; falls back to the reactive law if the QP is not solved.

        ``stretch_offset_m`` (m, world): the tissue translation at which the stretch rows are evaluated
        (the :class:`~mpc_needle.control.protocol.Controller` protocol); None: the model's own.

        Only OSQP's "solved" is accepted.  Every other status falls back to the
        reactive command (a stop if that fails too), recorded as
        "fallback: <status>"; so do non-finite QP data ("fallback: non-finite
        QP data"), a failed rollout or linearisation ("fallback: linearisation
        failed (…)") and an OSQP exception ("fallback: OSQP error (…)").
        "solved inaccurate" (the iteration limit reached with the residuals
        only within OSQP's relaxed tolerances) is not accepted either: its
        acceleration and stretch rows may be violated by more than the
        tolerance the plan relies on, while the reactive command, behind the
        run's stretch guard, is a known safe step (it happens in 2 of ~1270
        steps of the default run).  The record's ``stretch_limited`` tells
        whether a stretch constraint is active in the plan.
        """
        t0 = time.perf_counter()
        s = self.settings
        try:
            qp, predicted = self.build_qp(model, target_m, robot_velocity, offset_at, stretch_offset_m)
        except (FloatingPointError, ValueError, ZeroDivisionError, RuntimeError, np.linalg.LinAlgError) as exc:
            self.plan = None
            return self._fallback(model, target_m, f"fallback: linearisation failed ({exc})", 0, 0.0, t0, math.nan)
        self.last_qp = qp
        # solve in scaled variables z = u / S (S: the speed and rate scales), so that z is O(1)
        S = self._S
        Px = (qp.P * np.outer(S, S))[self._P_idx]
        Ax = (qp.A * S)[self._A_idx]
        qz = qp.q * S
        if not (np.all(np.isfinite(Px)) and np.all(np.isfinite(Ax)) and np.all(np.isfinite(qz))):
            return self._fallback(model, target_m, "fallback: non-finite QP data", 0, 0.0, t0, predicted)
        lo = np.where(np.isfinite(qp.lower), qp.lower, -osqp.constant("OSQP_INFTY"))
        hi = np.where(np.isfinite(qp.upper), qp.upper, osqp.constant("OSQP_INFTY"))
        try:
            if self.solver is None:
                solver = osqp.OSQP()
                P0 = self._P_pattern.copy()
                P0.data = Px
                A0 = self._A_pattern.copy()
                A0.data = Ax
                solver.setup(P=P0, q=qz, A=A0, l=lo, u=hi, verbose=False, eps_abs=s.eps_abs, eps_rel=s.eps_rel,
                             max_iter=s.max_iter, warm_starting=True, polishing=False)
                self.solver = solver
            else:
                self.solver.update(Px=Px, Ax=Ax, q=qz, l=lo, u=hi)
                if self.plan is not None:
                    self.solver.warm_start(x=self.plan / S)
            res = self.solver.solve(raise_error=False)  # the status is checked below
        except (ValueError, RuntimeError) as exc:
            self.solver, self.plan = None, None  # set up afresh next time
            return self._fallback(model, target_m, f"fallback: OSQP error ({exc})", 0, 0.0, t0, predicted)
        status = str(res.info.status)
        iters = int(res.info.iter)
        solve_ms = 1e3 * float(res.info.solve_time)
        if status != "solved" or res.x is None or not np.all(np.isfinite(res.x)):
            self.plan = None
            return self._fallback(model, target_m, f"fallback: {status}", iters, solve_ms, t0, predicted)
        self.plan = np.array(res.x) * S
        return StepRecord(self.plan[:6].copy(), status, iters, solve_ms, 1e3 * (time.perf_counter() - t0), predicted,
                          self._stretch_active(qp, self.plan))

    def _stretch_active(self, qp: QPData, plan: np.ndarray) -> bool:
        """Whether a tissue-stretch row of the QP is at its bound in ``plan``.

        A row counts as active within :data:`STRETCH_ACTIVE_M` of a bound: twice
        OSQP's absolute tolerance (the stretch rows are in metres, not scaled,
        and OSQP meets each row to about eps_abs = 1e-5 m).
        """
        s = self.settings
        r0 = 2 * self._n + s.horizon_steps
        lo, hi = qp.lower[r0:], qp.upper[r0:]
        Au = qp.A[r0:] @ plan
        gap = np.minimum(np.where(np.isfinite(hi), hi - Au, np.inf), np.where(np.isfinite(lo), Au - lo, np.inf))
        return bool(np.any(gap < STRETCH_ACTIVE_M))

    def _fallback(self, model, target_m, why, iters, solve_ms, t0, predicted) -> StepRecord:
        """The reactive command (or a stop if it fails too), with the reason in the status."""
        cmd, failed = self.fallback.safe_command(model, target_m)
        if failed:
            why += "; reactive failed: stop"
        return StepRecord(cmd, why, iters, solve_ms, 1e3 * (time.perf_counter() - t0), predicted)

    def reset(self) -> None:
        """Forget the plan (the next step starts from nominal insertion) and the cached stretch Jacobian."""
        self.plan = None
        self._Js = None
