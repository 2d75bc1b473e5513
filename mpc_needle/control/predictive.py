"""Model-predictive targeting control: a sparse QP over blocked base screws, solved by OSQP.

Each control period (real-time-iteration style):

1. the estimator's needle model is rolled out along the previous plan over a
   horizon of N steps (``horizon_s``, 5.2 s by default: longer than a breathing
   cycle), the screw held constant over blocks of steps (move blocking: six
   screws by default), with the tissue translation the motion model forecasts
   for each step (periodic or constant-velocity; none for a random walk);
2. tip, tip direction and the bevel's roll are linearised along that rollout
   (:mod:`mpc_needle.control.horizon`): the bevel orientation is a state, so
   the plan steers with the bevel as well as with the base;
3. the QP in z = (V_0 … V_{B−1}) (and an obstacle slack) is updated in place
   (fixed sparsity) and solved warm-started.

Cost: the transversal distance from the tip axis to the target (the paper's
Fig. 5 quantity) at every step until the target depth, and, with a terminal
weight, the lateral error where the tip axis crosses the target depth.  The
arrival time is free: that crossing is taken from the last step above the
target depth, wherever it falls, and the insertion speed costs only
``insertion_weight``; with a target that moves with the tissue the target is
the forecast one at the crossing time, which moves with the plan
(d target/dt × d arrival/dz, through the crossing distance; the change of the
insertion speed with z is left out).  Further terms: the deviation from nominal
insertion (effort), the change of the command (smoothness, from the robot's
velocity), the roll rate toward the reactive law's (weakly).

Constraints: velocity and acceleration limits per axis (acceleration between
blocks; ruckig enforces the robot's real limits), insertion speed bounds (no
withdrawal), bounds on the base's lateral speed, tilt and roll rates in its own
frame with a trust region around the plan the linearisation is taken along
(dropped for one re-solve if it makes the QP infeasible), the lateral tissue stretch at stations from the surface to the
tip after every block, kept inside an octagon inscribed in the bound's circle
(or, where it already exceeds it, not increased), and the obstacle's
clearance (:mod:`mpc_needle.control.obstacle`), all linearised.

The target and the obstacle are in the estimator's frame: ``target_m`` is the
target minus the visual tip correction (what the model tip must reach), and
the obstacle is shifted by the same correction (``correction_m``).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import osqp

from ..errors import ParameterError, check_finite, check_positive, check_range
from ..model.needle_model import NeedleModel
from ..model.robot_params import RobotParams
from ..model.tissue_stretch import lateral_basis, station_depths, stretch_jacobian, stretch_vectors
from .horizon import BlockedHorizon, Linearisation, RollSensitivity, linearise, roll_sensitivity, rollout
from .obstacle import Obstacle
from .protocol import StepRecord
from .qp_assembly import QPAssembler, QPData, QPTerm
from .qp_terms import (
    AccelerationRows,
    EffortCost,
    InsertionRows,
    ObstacleRows,
    PlanContext,
    StretchRows,
    TrackingCost,
    TrustRegionRows,
    axis_at_depth,
)
from .reactive import ReactiveController

__all__ = ["PredictiveController", "PredictiveSettings", "QPData"]

#: A stretch row of the QP within this distance (m) of its bound is active: 2 × the default OSQP eps_abs.
STRETCH_ACTIVE_M = 2e-5

#: Scale of the obstacle slack variable in the scaled QP, m.
SLACK_SCALE_M = 1e-4

#: Time step of the finite difference of the target forecast (its velocity at the crossing), s.
FORECAST_DIFF_S = 0.05

def _memoised(offset_at: Callable[[float], np.ndarray] | None) -> Callable[[float], np.ndarray] | None:
    """``offset_at`` evaluated once per time asked (the forecast is a pure function of the time ahead)."""
    if offset_at is None:
        return None
    cache: dict[float, np.ndarray] = {}

    def cached(tau_s: float) -> np.ndarray:
        if tau_s not in cache:
            cache[tau_s] = np.asarray(offset_at(tau_s), float)
        return cache[tau_s]

    return cached


@dataclass(frozen=True)
class PredictiveSettings:
    """Settings of :class:`PredictiveController` (SI units).

    Attributes
    ----------
    horizon_s : float
        Length of the horizon, s (default 5.2 s: a breathing cycle of the phantom lasts 3.3–5 s on average; its
        steps of 0.4 s advance the tip 0.8 mm at the nominal speed, within one cut-path segment, so the
        rollout needs no sub-steps).
    blocks : tuple of int
        Move blocking: the horizon's steps per block (one screw per block); N = their sum.
    insertion_speed_m_s : float
        Nominal insertion speed along the shaft, m/s (the effort's reference and the first rollout's plan).
    min_insertion_speed_m_s, max_insertion_speed_m_s : float
        Bounds on the insertion speed, m/s (a negative minimum allows withdrawal); within them the
        arrival time at the target depth is free.
    max_lateral_speed_m_s, max_tilt_rate_rad_s, max_roll_rate_rad_s : float
        Bounds on the base's speed across its shaft (m/s), its tilt rate and its roll rate (rad/s) in the plan
        (base frame; the robot's own per-axis limits apply as well).  The reactive law's peaks are 0.8 mm/s,
        0.035 rad/s and 1 rad/s (its roll limit).  Beyond 0.05 rad/s of tilt the run's stretch guard was
        measured to let the model's stretch past its bound (0.14 mm with a 3 mm bound).
    trust_speed_m_s, trust_rate_rad_s, trust_roll_rad_s : float
        Trust region: each control period the plan's lateral speeds, tilt and roll rates move at most this
        far from the plan the linearisation is taken along (the rollout is linear only near it).
    stretch_bound_m : float
        Largest lateral tissue stretch allowed, m.
    stretch_margin_m : float
        The plan keeps the stretch this far inside the bound, m (the stretch is not linear over a 0.4 s block:
        planned right at it, the run's guard has to correct the first command, and its corrections let the
        stretch past the bound by 0.13 mm in the tests' far-target run).
    stretch_stations : int
        Depths along the inserted needle where the stretch is constrained (after every block).
    stretch_jacobian_every : int
        Recompute the stretch Jacobian (7 extra solves) every this many steps;
        in between the last one is reused (it changes slowly with depth).  A recomputation that falls on a
        step that recomputes the bevel's effect (``roll_sensitivity_every``) waits one step, never more.
    bevel_state : bool
        Linearise the bevel's roll as a state (one extra rollout every ``roll_sensitivity_every`` steps);
        False: a roll acts through the instantaneous Jacobians only.
    roll_sensitivity_every : int
        Recompute the bevel's effect along the horizon every this many steps.
    axis_error_scale_m, stage_weight, terminal_weight : float
        Scale of the transversal distance in the cost (m), the weight of its value at each horizon step, and
        the weight of the lateral error where the tip axis crosses the target depth.
    speed_scale_m_s, rate_scale_rad_s : float
        Scales of translation and rotation velocities in the effort and
        smoothness terms.
    effort_weight, insertion_weight, smoothness_weight, roll_weight : float
        Relative weights: the deviation from nominal insertion (lateral
        translation and rotation), the insertion speed's deviation from
        nominal, the change of the command, and the roll rate's deviation
        from the reactive law's.
    obstacle_stretch_bound_m : float or None
        The plan's stretch bound (m) while it has an obstacle to keep clear of; None: ``stretch_bound_m``.  The
        clearance is a hard requirement and ``stretch_bound_m`` a planning preference: going round a vessel and
        back to the target takes lateral displacement, and with the preference's bound the plan cannot turn
        back once past it (its rows only say "do not grow").  The run's safety guard bounds the model's
        stretch either way.  Default 5 mm (how it was chosen: ``docs/notes/2026-12-25-tuned-defaults.md``).
    obstacle_margin_m : float
        Added to the required clearance of an obstacle in the plan, m: it covers the model's tip error and the
        linearisation (default 0.4 mm; see the same note).
    obstacle_weight : float
        Weight of the squared obstacle slack relative to the stage cost's.
    eps_abs, eps_rel : float
        OSQP tolerances (the variables are the velocities divided by the
        speed and rate scales; the constraint rows are not scaled).
    max_iter : int
        OSQP iteration limit.
    """

    horizon_s: float = 5.2
    blocks: tuple[int, ...] = (1, 1, 2, 2, 3, 4)
    insertion_speed_m_s: float = 2e-3
    min_insertion_speed_m_s: float = 1e-3
    max_insertion_speed_m_s: float = 4e-3
    max_lateral_speed_m_s: float = 3e-3
    max_tilt_rate_rad_s: float = 0.05
    max_roll_rate_rad_s: float = 1.0
    trust_speed_m_s: float = 1e-3
    trust_rate_rad_s: float = 0.01
    trust_roll_rad_s: float = 0.3
    stretch_bound_m: float = 3e-3
    stretch_margin_m: float = 1e-4
    stretch_stations: int = 4
    stretch_jacobian_every: int = 10
    bevel_state: bool = True
    roll_sensitivity_every: int = 10
    axis_error_scale_m: float = 1e-3
    stage_weight: float = 1.0
    terminal_weight: float = 20.0
    speed_scale_m_s: float = 2e-3
    rate_scale_rad_s: float = 0.1
    effort_weight: float = 0.05
    insertion_weight: float = 0.5
    smoothness_weight: float = 0.05
    roll_weight: float = 0.2
    obstacle_stretch_bound_m: float | None = 5e-3
    obstacle_margin_m: float = 4e-4
    obstacle_weight: float = 1e4
    eps_abs: float = 1e-5
    eps_rel: float = 1e-5
    max_iter: int = 4000

    def __post_init__(self) -> None:
        src = "predictive controller"
        for name, high in (("stretch_jacobian_every", 1000), ("roll_sensitivity_every", 1000),
                           ("stretch_stations", 50), ("max_iter", 10 ** 6)):
            check_range(name, getattr(self, name), 1, high, src, integer=True)
        if not self.blocks or len(self.blocks) > 20 or any(int(b) != b or not 1 <= b <= 50 for b in self.blocks):
            raise ParameterError("blocks", self.blocks, "1 to 20 integers in [1, 50]", src)
        check_range("horizon_s", self.horizon_s, 0.1, 60.0, src, unit="s")
        for name in ("max_lateral_speed_m_s", "max_tilt_rate_rad_s", "max_roll_rate_rad_s", "trust_speed_m_s",
                     "trust_rate_rad_s", "trust_roll_rad_s",
                     "max_insertion_speed_m_s", "insertion_speed_m_s", "axis_error_scale_m",
                     "speed_scale_m_s", "rate_scale_rad_s", "eps_abs", "eps_rel"):
            check_positive(name, getattr(self, name), src)
        for name in ("stretch_margin_m", "stage_weight", "terminal_weight", "effort_weight", "insertion_weight",
                     "smoothness_weight", "roll_weight", "obstacle_weight", "obstacle_margin_m"):
            check_range(name, getattr(self, name), 0.0, None, src)
        for name in ("stretch_bound_m", "obstacle_stretch_bound_m"):  # a bound within the margin plans nothing
            if getattr(self, name) is not None:
                check_range(name, getattr(self, name), self.stretch_margin_m, None, src, unit="m", low_open=True)
        check_finite("min_insertion_speed_m_s", self.min_insertion_speed_m_s, src)
        if not self.min_insertion_speed_m_s <= self.insertion_speed_m_s <= self.max_insertion_speed_m_s:
            raise ParameterError("insertion_speed_m_s", self.insertion_speed_m_s,
                                 "min_insertion_speed_m_s <= speed <= max_insertion_speed_m_s", src)

    @property
    def horizon(self) -> BlockedHorizon:
        """The blocked horizon: N = sum(blocks) steps of horizon_s / N."""
        return BlockedHorizon(self.horizon_s / sum(self.blocks), tuple(int(b) for b in self.blocks))

    @property
    def step_s(self) -> float:
        """dt_h, duration of one horizon step, s."""
        return self.horizon.step_s


class PredictiveController:
    """Linear time-varying MPC on the needle model, solved by OSQP.

    Parameters
    ----------
    robot : RobotParams
        Velocity and acceleration limits.
    settings : PredictiveSettings
    fallback : ReactiveController, optional
        Used when the QP is not solved (default: a reactive controller).
    obstacle : Obstacle, optional
        An obstacle to keep clear of (its centre moves with the tissue translation).
    target_moves : bool
        The target is a point of the tissue: the rollout moves it with the forecast tissue translation.
    extra_terms : sequence of QPTerm
        Costs and constraints added to the QP after the controller's own
        (:mod:`~mpc_needle.control.qp_assembly`): each reads the period's
        :class:`~mpc_needle.control.qp_terms.PlanContext` and writes its own rows and cost only.

    Attributes
    ----------
    qp : QPAssembler
        The QP's terms and their layout: ``tracking``, ``effort``, ``acceleration``, ``insertion``, ``trust``,
        ``stretch``, ``obstacle`` (with an obstacle), then the extra terms (:meth:`QPAssembler.rows` gives a
        term's rows).

    Examples
    --------
    One period's plan for the needle 2 cm in, a target 4 mm to the side at 8 cm; the first planned command
    is sent, within the plan's speed bounds:

    >>> import numpy as np
    >>> import mpc_needle as mn
    >>> model = mn.NeedleModel(mn.load_needle("chiba-22g"), mn.load_tissue("gelatin-phantom"))
    >>> p, R = model.initial_pose()
    >>> _ = model.update(p + 0.02 * R[:, 2], R)
    >>> mpc = mn.PredictiveController(mn.load_robot("needle-holder-6dof"))
    >>> step = mpc.step(model, np.array([0.004, 0.0, 0.08]), np.zeros(6))
    >>> step.status
    'solved'
    >>> bool(np.all(np.abs(step.command[:2]) <= mpc.settings.max_lateral_speed_m_s + 1e-6))  # OSQP's tolerance
    True
    """

    def __init__(self, robot: RobotParams, settings: PredictiveSettings | None = None,
                 fallback: ReactiveController | None = None, obstacle: Obstacle | None = None,
                 target_moves: bool = False, extra_terms: Sequence[QPTerm] = ()) -> None:
        self.settings = s = settings or PredictiveSettings()
        self.robot = robot
        self.fallback = fallback or ReactiveController()
        self.obstacle = obstacle
        self.target_moves = bool(target_moves)
        self.horizon = h = s.horizon
        B = len(h.blocks)
        self._n = n = h.variables
        #: The last solved blocked plan z = (V_0 … V_{B-1}), m/s and rad/s (None: the next step starts from
        #: nominal insertion).
        self.plan: np.ndarray | None = None
        #: The OSQP solver, set up on the first step and updated in place (None: set up afresh next step).
        self.solver: osqp.OSQP | None = None
        vmax = np.tile(np.array(robot.max_velocity, float), B)
        terms: list[QPTerm] = [
            TrackingCost(s.axis_error_scale_m, s.stage_weight, s.terminal_weight, s.insertion_speed_m_s),
            EffortCost(h, s.speed_scale_m_s, s.rate_scale_rad_s, s.effort_weight, s.insertion_weight, s.roll_weight,
                       s.smoothness_weight),
            AccelerationRows(h, np.array(robot.max_acceleration, float)),
            InsertionRows(h, s.min_insertion_speed_m_s, s.max_insertion_speed_m_s),
            TrustRegionRows(h, [s.max_lateral_speed_m_s] * 2 + [s.max_tilt_rate_rad_s] * 2 + [s.max_roll_rate_rad_s],
                            [s.trust_speed_m_s] * 2 + [s.trust_rate_rad_s] * 2 + [s.trust_roll_rad_s]),
            StretchRows(h, s.stretch_stations, self.planning_bound_m - s.stretch_margin_m),
        ]
        if obstacle is not None:
            terms.append(ObstacleRows(obstacle, h, s.obstacle_margin_m,
                                      s.obstacle_weight / s.axis_error_scale_m ** 2))
        self.qp = QPAssembler(n, -vmax, vmax, [*terms, *extra_terms])
        self._nx = self.qp.nx
        scale = np.r_[[s.speed_scale_m_s] * 3, [s.rate_scale_rad_s] * 3]
        # the variables' scales in the QP OSQP solves: the speed and rate scales, the obstacle's slack's; others 1
        self._S = np.ones(self._nx)
        self._S[:n] = np.tile(scale, B)
        if obstacle is not None:
            self._S[self.qp.columns("obstacle")] = SLACK_SCALE_M
        self._inf = osqp.constant("OSQP_INFTY")
        self.last_qp: QPData | None = None
        self._Js: np.ndarray | None = None  # stretch Jacobian (k, 3, 6), and the obstacle station's last
        self._Js_age = 0
        self._roll: RollSensitivity | None = None
        self._roll_age = 0

    def nominal(self, model: NeedleModel) -> np.ndarray:
        """The blocked plan of nominal insertion along the shaft, m/s."""
        d_b = model.rotation[:, 2]
        screw = np.zeros(6)
        screw[:3] = self.settings.insertion_speed_m_s * d_b
        return np.tile(screw, len(self.horizon.blocks))

    # ------------------------------------------------------------- rollout
    def linearise(self, model: NeedleModel, plan: np.ndarray,
                  offset_at: Callable[[float], np.ndarray] | None = None) -> Linearisation:
        """Roll the model out along the blocked ``plan`` and linearise (:func:`~mpc_needle.control.horizon.linearise`),
        with the bevel's effect refreshed every ``roll_sensitivity_every`` calls."""
        s = self.settings
        nominal = rollout(model, self.horizon, plan, offset_at)
        roll = None
        if s.bevel_state:
            if self._roll is None or self._roll_age >= s.roll_sensitivity_every:
                self._roll = roll_sensitivity(model, self.horizon, plan, offset_at, nominal)
                self._roll_age = 0
            self._roll_age += 1
            roll = self._roll
        return linearise(model, self.horizon, plan, offset_at, roll, nominal)

    # ------------------------------------------------------------------ QP
    def context(self, model: NeedleModel, target_m: np.ndarray, robot_velocity: np.ndarray,
                offset_at: Callable[[float], np.ndarray] | None = None,
                stretch_offset_m: np.ndarray | None = None, correction_m: np.ndarray | None = None,
                obstacle_m: np.ndarray | None = None) -> PlanContext:
        """This period's quantities for the QP's terms: the rollout along the plan (nominal insertion if there is
        none) and its linearisation, the goals, the target depth's crossing, the stretch at the stations and its
        Jacobian, the obstacle's place (the arguments: as for :meth:`step`)."""
        s, h = self.settings, self.horizon
        N, dt = h.steps, h.step_s
        normal = model.surface_normal
        Bl = lateral_basis(normal)
        nominal = self.nominal(model)
        z0 = nominal.copy() if self.plan is None else self.plan
        offset_at = _memoised(offset_at)  # both rollouts, the shifts and the crossing ask for the same times
        lin = self.linearise(model, z0, offset_at)
        times = dt * np.arange(N + 1)
        # the tissue translation along the horizon (forecast, or held) and what moves with it
        o_ref = np.asarray(stretch_offset_m if stretch_offset_m is not None else model.tissue_offset, float)
        if offset_at is not None:
            o_now = np.asarray(offset_at(0.0), float)
            shifts = np.array([offset_at(t) for t in times]) - o_now
        else:
            shifts = np.zeros((N + 1, 3))
        g0 = np.asarray(target_m, float)
        goals = g0 + shifts if self.target_moves else np.broadcast_to(g0, (N + 1, 3))
        # free arrival: the tip axis's crossing of the target depth from the last step above it
        depth = (lin.tips - model.surface_point) @ normal
        g_depth = (goals - model.surface_point) @ normal
        below = np.nonzero(depth[1:] >= g_depth[1:])[0]
        k_c = int(below[0]) if len(below) else N  # the last step above the target depth (0 .. N)
        stage = np.arange(1, N + 1) <= max(k_c, 1)  # no tracking cost once past the target depth
        hit, M_hit = self._crossing(k_c, lin, goals, normal, Bl, offset_at, dt)
        u_prev = np.zeros(self._n)
        u_prev[:6] = robot_velocity
        roll_rate = self.fallback.roll_rate(model, g0) if s.roll_weight > 0 else 0.0
        inserted = model.state.inserted_length_m > 1e-4 and model.cut_path.count > 1
        obs = self._obstacle_depth(model, o_ref, correction_m, obstacle_m)
        past = obs is not None and model.state.inserted_length_m > obs[1] + 1e-4  # the tip is below it
        now = Js = None
        stations = 0
        if inserted:
            depths = station_depths(model, s.stretch_stations)
            now, Js = self._stretch_at(model, np.r_[depths, obs[1]] if past else depths, stretch_offset_m)
            stations = len(depths)
        return PlanContext(model, lin, z0, nominal, u_prev, normal, model.rotation[:, 2], Bl, dt, goals, shifts, k_c,
                           stage, hit, M_hit, roll_rate, inserted, now, Js, stations,
                           None if obs is None else obs[0], math.nan if obs is None else obs[1], past,
                           stretch_offset_m, offset_at)

    def build_qp(self, model: NeedleModel, target_m: np.ndarray, robot_velocity: np.ndarray,
                 offset_at: Callable[[float], np.ndarray] | None = None,
                 stretch_offset_m: np.ndarray | None = None, correction_m: np.ndarray | None = None,
                 obstacle_m: np.ndarray | None = None) -> tuple[QPData, float]:
        """Linearise along the rollout (:meth:`context`) and assemble the QP from its terms (dense); also returns
        the predicted end error, m (the arguments: as for :meth:`step`)."""
        ctx = self.context(model, target_m, robot_velocity, offset_at, stretch_offset_m, correction_m, obstacle_m)
        return self.qp.assemble(ctx), float(np.linalg.norm(ctx.Bl @ ctx.hit))

    def _crossing(self, k_c: int, lin: Linearisation, goals: np.ndarray, normal: np.ndarray, Bl: np.ndarray,
                  offset_at, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """The lateral error where the tip axis from step ``k_c`` crosses the target depth, and its Jacobian
        (2, 6 B) in z (the forecast target's motion over the shifted arrival time included)."""
        n = self._n
        t, d = lin.tips[k_c], lin.dirs[k_c]
        Tk = lin.T[k_c - 1] if k_c else np.zeros((3, n))
        Dk = lin.D[k_c - 1] if k_c else np.zeros((3, n))
        nd = float(normal @ d)
        g = goals[k_c]
        if k_c == 0 or nd < 0.1:
            # within one step of the target depth (or the axis is nearly parallel to the surface): the lateral
            # tip error after the first step is the targeting error
            k = max(k_c, 1)
            return goals[k] - lin.tips[k], Bl @ (-lin.T[k - 1])
        lam, Q, p, dp = axis_at_depth(t, d, Tk, Dk, normal, g)
        hit = g - p
        M = -dp
        if self.target_moves and offset_at is not None:
            speed = max(abs(float(lin.speeds[min(k_c, len(lin.speeds) - 1)])), 1e-6)
            t_cross = k_c * dt + lam / speed
            g_rate = (np.asarray(offset_at(t_cross + FORECAST_DIFF_S), float)
                      - np.asarray(offset_at(t_cross - FORECAST_DIFF_S), float)) / (2 * FORECAST_DIFF_S)
            dlam = -(normal @ Tk) / nd - lam * (normal @ Dk) / nd  # d(crossing distance)/dz
            hit = hit + Q @ g_rate * (t_cross - k_c * dt)  # the target where it is at the crossing
            M = M + np.outer(Q @ g_rate, dlam / speed)
        return hit, Bl @ M

    @property
    def planning_bound_m(self) -> float:
        """The lateral stretch the plan allows, m: ``obstacle_stretch_bound_m`` with an obstacle (if set), else
        ``stretch_bound_m``."""
        s = self.settings
        if self.obstacle is not None and s.obstacle_stretch_bound_m is not None:
            return s.obstacle_stretch_bound_m
        return s.stretch_bound_m

    def _stretch_at(self, model: NeedleModel, depths: np.ndarray,
                    stretch_offset_m: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
        """The lateral stretch at ``depths`` (the stations, then the obstacle's depth if the tip is past it), m,
        and its Jacobian (k, 3, 6), the latter recomputed every ``stretch_jacobian_every`` periods."""
        s = self.settings
        o = stretch_offset_m
        now = stretch_vectors(model, depths, None, o)
        # a recomputation that falls due on a step that recomputed the bevel's effect waits one step (never more,
        # also where the bevel's is recomputed every step): steps paying for both set the step time's 95th
        # percentile (they were 1 in 10)
        every = s.stretch_jacobian_every
        # the bevel's effect was recomputed in this step's linearisation: its age restarts there at 1 (it stays 0
        # without a bevel state, and is at least 2 on a step that reused it)
        roll_fresh = self._roll_age == 1
        due = self._Js_age > every or (self._Js_age == every and not roll_fresh)
        if self._Js is None or due or len(self._Js) != len(depths):
            self._Js = stretch_jacobian(model, depths, tissue_offset=o)
            self._Js_age = 0
        self._Js_age += 1
        return now, self._Js

    def _obstacle_depth(self, model, o_ref, correction_m, obstacle_m) -> tuple[np.ndarray, float] | None:
        """The obstacle's centre now in the model's frame (m, world) and its depth below the surface, m: as measured
        (``obstacle_m``), or else its centre at rest moved by the tissue translation ``o_ref``; minus the tip
        correction."""
        if self.obstacle is None:
            return None
        c = np.asarray(obstacle_m, float) if obstacle_m is not None else np.asarray(self.obstacle.centre_m) + o_ref
        if correction_m is not None:
            c = c - np.asarray(correction_m, float)
        return c, float(model.surface_normal @ (c - (model.surface_point)))

    def step(self, model: NeedleModel, target_m: np.ndarray, robot_velocity: np.ndarray,
             offset_at: Callable[[float], np.ndarray] | None = None,
             stretch_offset_m: np.ndarray | None = None,
             correction_m: np.ndarray | None = None, obstacle_m: np.ndarray | None = None) -> StepRecord:
        """Plan and return the first command; falls back to the reactive law if the QP is not solved.

        ``stretch_offset_m`` (m, world): the tissue translation at which the stretch rows are evaluated
        (the :class:`~mpc_needle.control.protocol.Controller` protocol); None: the model's own.
        ``correction_m`` (m, world): the visual tip correction already subtracted from ``target_m``; the
        obstacle is shifted by it too (None: none).  ``obstacle_m`` (m, world): the obstacle's centre as last
        measured (None: its centre at rest moved by the tissue translation).

        Only OSQP's "solved" is accepted.  A "primal infeasible" QP is solved once more without the trust region
        (its iterations and time are added); solved then, the status is "solved without trust region" and the
        kept :attr:`last_qp` has the bounds without it.  Every other status falls back to the
        reactive command (a stop if that fails too), recorded as
        "fallback: <status>"; so do non-finite QP data ("fallback: non-finite
        QP data"), a failed rollout or linearisation ("fallback: linearisation
        failed (…)") and an OSQP exception ("fallback: OSQP error (…)").
        "solved inaccurate" (the iteration limit reached with the residuals
        only within OSQP's relaxed tolerances) is not accepted either: its
        acceleration and stretch rows may be violated by more than the
        tolerance the plan relies on, while the reactive command, behind the
        run's stretch guard, is a known safe step.  The record's
        ``stretch_limited`` tells whether a stretch constraint is active in the plan.
        """
        t0 = time.perf_counter()
        s = self.settings
        try:
            qp, predicted = self.build_qp(model, target_m, robot_velocity, offset_at, stretch_offset_m, correction_m,
                                          obstacle_m)
        except (FloatingPointError, ValueError, ZeroDivisionError, RuntimeError, np.linalg.LinAlgError) as exc:
            self.plan = None
            return self._fallback(model, target_m, f"fallback: linearisation failed ({exc})", 0, 0.0, t0, math.nan)
        self.last_qp = qp
        # solve in scaled variables x / S (S: the speed and rate scales, the slack's), so that they are O(1)
        S = self._S
        Px, Ax, qz = self.qp.values(qp, S)
        if not (np.all(np.isfinite(Px)) and np.all(np.isfinite(Ax)) and np.all(np.isfinite(qz))):
            return self._fallback(model, target_m, "fallback: non-finite QP data", 0, 0.0, t0, predicted)
        inf = self._inf
        lo = np.where(np.isfinite(qp.lower), qp.lower, -inf)
        hi = np.where(np.isfinite(qp.upper), qp.upper, inf)
        try:
            if self.solver is None:
                solver = osqp.OSQP()
                P0 = self.qp.P_pattern.copy()
                P0.data = Px
                A0 = self.qp.A_pattern.copy()
                A0.data = Ax
                solver.setup(P=P0, q=qz, A=A0, l=lo, u=hi, verbose=False, eps_abs=s.eps_abs, eps_rel=s.eps_rel,
                             max_iter=s.max_iter, warm_starting=True, polishing=False, eps_prim_inf=1e-7)
                self.solver = solver
            else:
                self.solver.update(Px=Px, Ax=Ax, q=qz, l=lo, u=hi)
                if self.plan is not None:
                    self.solver.warm_start(x=np.concatenate((self.plan, np.zeros(self._nx - self._n))) / S)
            res = self.solver.solve(raise_error=False)  # the status is checked below
            iters, solve_ms, retried = int(res.info.iter), 1e3 * float(res.info.solve_time), False
            if str(res.info.status).startswith("primal infeasible"):
                # the trust region can conflict with the stretch rows (a forced insertion growing the stretch that
                # the lateral motion the region allows cannot relieve): solve once more without it
                rows, bound = self.qp.rows("trust"), self.qp.term("trust").rate_bound
                lo[rows], hi[rows] = -bound, bound
                self.solver.update(l=lo, u=hi)
                res = self.solver.solve(raise_error=False)
                iters, solve_ms, retried = iters + int(res.info.iter), solve_ms + 1e3 * float(res.info.solve_time), True
                self.last_qp = qp = QPData(qp.P, qp.q, qp.A, np.where(lo <= -inf, -np.inf, lo),
                                           np.where(hi >= inf, np.inf, hi))
        except (ValueError, RuntimeError) as exc:
            self.solver, self.plan = None, None  # set up afresh next time
            return self._fallback(model, target_m, f"fallback: OSQP error ({exc})", 0, 0.0, t0, predicted)
        status = str(res.info.status)
        if status != "solved" or res.x is None or not np.all(np.isfinite(res.x)):
            self.plan = None
            return self._fallback(model, target_m, f"fallback: {status}", iters, solve_ms, t0, predicted)
        x = np.array(res.x) * S
        self.plan = x[: self._n]
        if retried:
            status = "solved without trust region"
        return StepRecord(self.plan[:6].copy(), status, iters, solve_ms, 1e3 * (time.perf_counter() - t0), predicted,
                          self._stretch_active(qp, x))

    def _stretch_active(self, qp: QPData, x: np.ndarray) -> bool:
        """Whether a tissue-stretch row of the QP is at its bound in the solution ``x``.

        A row counts as active within :data:`STRETCH_ACTIVE_M` of a bound: twice
        OSQP's absolute tolerance (the stretch rows are in metres, not scaled,
        and OSQP meets each row to about eps_abs = 1e-5 m).
        """
        rows = self.qp.rows("stretch")
        lo, hi = qp.lower[rows], qp.upper[rows]
        Ax = qp.A[rows] @ x
        gap = np.minimum(np.where(np.isfinite(hi), hi - Ax, np.inf), np.where(np.isfinite(lo), Ax - lo, np.inf))
        return bool(np.any(gap < STRETCH_ACTIVE_M))

    def _fallback(self, model, target_m, why, iters, solve_ms, t0, predicted) -> StepRecord:
        """The reactive command (or a stop if it fails too), with the reason in the status."""
        cmd, failed = self.fallback.safe_command(model, target_m)
        if failed:
            why += "; reactive failed: stop"
        return StepRecord(cmd, why, iters, solve_ms, 1e3 * (time.perf_counter() - t0), predicted)

    def reset(self) -> None:
        """Forget the plan (the next step starts from nominal insertion), the cached stretch Jacobian and
        bevel effect, and the obstacle's chosen side."""
        self.plan = None
        self._Js = None
        self._roll = None
        self.qp.reset()
