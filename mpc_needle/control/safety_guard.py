"""The tissue-safety guard: every base command keeps the model's lateral tissue stretch within a bound.

:class:`StretchGuard` is the run-level safety monitor (a safety filter):
whatever controller is running, it corrects each base command so that the
*model's* lateral stretch (the quantity the controller can know, see
:mod:`mpc_needle.model.tissue_stretch`) does not go past the bound within one
control period, nor while the robot stops after it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import osqp
import scipy.sparse as sps

from ..errors import check_positive
from ..model.geometry import exp_so3
from ..model.needle_model import NeedleModel, ShapeState
from ..model.tissue_stretch import lateral_basis, rest_points, station_depths, stretch_jacobian, stretch_vectors

#: Slack (m) on "not increased" where the stretch is already at or beyond the bound: 0.1 µm, far below
#: the stretch change of one control period of motion (~0.1 mm at 2 mm/s and 30 Hz) and far above the
#: round-off of a shape solve (the look-ahead at the present pose reproduces the state exactly).
STRETCH_SLACK_M = 1e-7
#: Added to the screening bound of :meth:`StretchGuard._reach`, m: the stretch change that inserting
#: a bent needle alone can cause in a period (measured: up to ~25 µm), with a factor 4.
SCREEN_MARGIN_M = 1e-4

#: Scales of translation (m/s) and rotation (rad/s) in the metric of the guard's correction: the
#: predictive controller's (2 mm/s weighs like 0.1 rad/s, i.e. 1 rad/s like 2 cm/s, as in the reactive law).
_SCALE = np.array([2e-3, 2e-3, 2e-3, 0.1, 0.1, 0.1])


@dataclass(frozen=True)
class StretchLimit:
    """What :meth:`StretchGuard.step` did to one base command (SI units).

    Attributes
    ----------
    command : ndarray, shape (6,)
        The command to send (v, ω), m/s and rad/s.
    limited : bool
        The command was changed (corrected, or replaced by a stop) to respect the bound.
    stretch_m : float
        The model's largest lateral stretch now, over the guard's stations, m.
    predicted_m : float
        Its look-ahead for the sent command: the larger of its values after one
        control period and where the robot comes to rest if stopped then, m.
    reason : str
        "" or, for a stop that could not be checked or does not keep the bound either,
        "stop: look-ahead failed (<exception type>)" or "stop: even a stop ends beyond the bound".
    """

    command: np.ndarray
    limited: bool
    stretch_m: float
    predicted_m: float
    reason: str = ""


class StretchGuard:
    """Run-level tissue-safety monitor (a safety filter): the model's lateral stretch stays within ``bound_m``.

    A command V is accepted if the robot, following it for one control period
    and then stopping (decelerating within its limits, :meth:`Robot.preview`),
    keeps the model's lateral stretch r_i at ``stations`` depths from the
    surface to the tip within its allowed value at both poses (after the
    period, and at rest): the bound, or the present stretch where tissue
    motion or the estimator has already put it beyond (it may then not grow,
    by more than :data:`STRETCH_SLACK_M`).  The model is peeked
    (:meth:`NeedleModel.peek`; nothing is cut or changed).  Checking the stop
    as well makes a stop always available at the next step: the stop from
    there is the one just checked, so the robot's momentum cannot carry the
    stretch past the bound.

    Otherwise V is replaced by the nearest command (2 mm/s weighing like
    0.1 rad/s) that keeps the linearised look-ahead within it,
    ‖r_i(V)‖ + n_iᵀ J_i D (V' − V) ≤ allowed_i (n_i the direction of r_i(V),
    J_i the stretch Jacobian at the present pose, D the sensitivity of the
    previewed displacement to the command, by finite differences through
    ruckig) within the robot's velocity limits, a six-variable QP solved by
    OSQP.  Where its look-ahead is still beyond (the stretch is not linear in
    the pose, nor the preview in the command), the constraint is tightened by
    twice the excess and the QP solved again, at most three times.  Insertion
    continues where it can: inserting a bent needle alone can make the
    stretch near the surface grow (by up to ~25 µm per period in the paper's
    scenario), and the correction adds the lateral motion that relieves it
    rather than stalling.  If no correction passes, the largest fraction of
    the last candidate that passes (bisection to 1/64) is sent, and failing
    that a stop (the robot's own stopping distance is then beyond the guard's
    reach).

    The check is exact only for the model as it is: between steps the
    estimator moves the model's tissue (its stretch may then jump, either
    way), the insertion cuts new path, and the stretch between the two
    checked poses is not checked; see the tests for the measured excess.

    Parameters
    ----------
    bound_m : float
        Largest lateral stretch, m.
    period_s : float
        One control period, s.
    stations : int
        Depths where the stretch is checked, evenly from the surface to just above the tip.
    """

    def __init__(self, bound_m: float, period_s: float, stations: int = 20) -> None:
        check_positive("max_stretch_m", bound_m, "stretch guard")
        check_positive("period_s", period_s, "stretch guard")
        self.bound_m = float(bound_m)
        self.period_s = float(period_s)
        self.stations = int(stations)
        self._basis_key: tuple | None = None
        self._basis_rows = np.zeros((2, 3))
        self._kept_for: tuple | None = None
        self._kept_key: tuple | None = None
        self._kept_rest: np.ndarray | None = None
        self._kept_now: np.ndarray | None = None

    def stations_for(self, model: NeedleModel) -> np.ndarray:
        """Depths (m) where the stretch is checked: ``stations`` from the surface to just above the tip, or
        the surface alone while the cut path has a single node (the entry point: deeper, it is not yet cut)."""
        return station_depths(model, self.stations) if model.cut_path.count > 1 else np.zeros(1)

    def _vectors(self, model: NeedleModel, l_m: np.ndarray, state: ShapeState | None = None,
                 tissue_offset: np.ndarray | None = None) -> np.ndarray:
        """Lateral stretch vectors (k, 2) at ``l_m``, zero while the needle is out of the tissue, m
        (``tissue_offset``: see :meth:`step`; ``state`` must then be a shape there, None: the model's own,
        peeked at ``tissue_offset`` if given).

        What does not depend on the look-ahead's shape is computed once per model state, translations and
        depths, and reused: the rest path at ``l_m``, and the vectors of the model's own shape (the recorder
        asks for them before :meth:`step` does)."""
        # the cut path changes only in a solve, which makes a new state: the state's identity stands for it
        key = (model.cut_path.count, model.tissue_offset.tobytes(),
               None if tissue_offset is None else np.asarray(tissue_offset, float).tobytes(), l_m.tobytes())
        of = self._kept_for
        if of is None or of[0] is not model or of[1] is not model.state or self._kept_key != key:
            self._kept_for, self._kept_key, self._kept_rest, self._kept_now = (model, model.state), key, None, None
        if state is None and self._kept_now is not None:
            return self._kept_now
        own = state is None
        if own and tissue_offset is not None:
            state = model.peek(tissue_offset=tissue_offset)
        st = model.state if state is None else state
        if st.inserted_length_m <= 0.0 or model.cut_path.count == 0:
            out = np.zeros((len(l_m), 2))
        else:
            if self._kept_rest is None:
                self._kept_rest = rest_points(model, l_m, tissue_offset)
            out = stretch_vectors(model, l_m, st, tissue_offset, self._kept_rest) @ self._basis(model).T
        if own:
            out.flags.writeable = False
            self._kept_now = out
        return out

    def _basis(self, model: NeedleModel) -> np.ndarray:
        """:func:`lateral_basis` of the model's surface normal (kept: it is the same every step)."""
        key = tuple(model.surface_normal)
        if self._basis_key != key:
            self._basis_key, self._basis_rows = key, lateral_basis(model.surface_normal)
        return self._basis_rows

    def stretch(self, model: NeedleModel, tissue_offset: np.ndarray | None = None) -> float:
        """The model's largest lateral stretch at the guard's stations, m (what the guard bounds;
        ``tissue_offset``: see :meth:`step`)."""
        return float(np.max(np.linalg.norm(self._vectors(model, self.stations_for(model), None, tissue_offset),
                                           axis=1)))

    def _look(self, model: NeedleModel, robot, command: np.ndarray, l_m: np.ndarray,
              moves: tuple | None = None, tissue_offset: np.ndarray | None = None) -> np.ndarray:
        """Lateral stretch vectors (2, k, 2) after one period of ``command`` and at rest after it, m
        (``moves``: its :meth:`Robot.preview`, if already computed; ``tissue_offset``: see :meth:`step`)."""
        moves = robot.preview(command, self.period_s) if moves is None else moves
        o = tissue_offset
        return np.array([self._vectors(model, l_m, model.peek(model.position + d[:3], exp_so3(d[3:]) @ model.rotation,
                                                              tissue_offset=o), o)
                         for d in moves])

    @staticmethod
    def _reach(model: NeedleModel, moves: tuple) -> float:
        """Screening bound (m) on how much the stretch can change over the previewed base ``moves`` of a command.

        A needle point at arc length s from the base moves by at most ‖Δp‖ + ‖Δθ‖ s
        if the needle moved rigidly with the base; in tissue it moves less (the
        spring bed holds it).  Twice that for the free length L, at the end of the
        period and at rest, plus :data:`SCREEN_MARGIN_M` for what the insertion cuts,
        is taken as the most the stretch can grow.  Only commands that cannot bring
        it near the bound skip the exact look-ahead.
        """
        L = model.needle.length_m
        return max(2.0 * (float(np.linalg.norm(d[:3])) + float(np.linalg.norm(d[3:])) * L)
                   for d in moves) + SCREEN_MARGIN_M

    def _sensitivity(self, robot, command: np.ndarray, moves: tuple) -> np.ndarray:
        """d(displacement)/d(command) of :meth:`Robot.preview`, (2, 6, 6), by forward differences.

        Steps of 1e-3 of the speed and rate scales (2 µm/s, 1e-4 rad/s): the
        profiles are piecewise smooth in the command, and this is far above
        their round-off (~1e-16 m).
        """
        base = np.array(moves)  # the preview of ``command`` itself
        D = np.empty((2, 6, 6))
        for i in range(6):
            e = np.zeros(6)
            e[i] = 1e-3 * _SCALE[i]
            D[:, :, i] = (np.array(robot.preview(command + e, self.period_s)) - base) / e[i]
        return D

    @staticmethod
    def _nearest(V: np.ndarray, G: np.ndarray, h: np.ndarray, v_max: np.ndarray) -> np.ndarray | None:
        """The command nearest to V (scaled metric) with G V' <= h and ‖V'‖ <= v_max, or None if OSQP does
        not solve it (or its data are unusable)."""
        # in scaled variables y = V' / S: minimise ½|y - V/S|² subject to (G S) y <= h (rows normalised;
        # a row without sensitivity constrains nothing the command can change, and is left out) and the
        # velocity limits
        A = G * _SCALE
        norm = np.linalg.norm(A, axis=1)
        rows = np.isfinite(norm) & np.isfinite(h) & (norm > 1e-12 * max(float(norm.max(initial=0.0)), 1e-300))
        if not np.any(rows):
            return None
        box = v_max / _SCALE
        big = osqp.constant("OSQP_INFTY")
        try:
            solver = osqp.OSQP()
            solver.setup(P=sps.identity(6, format="csc"), q=-V / _SCALE,
                         A=sps.csc_matrix(np.vstack([A[rows] / norm[rows, None], np.eye(6)])),
                         l=np.r_[np.full(int(rows.sum()), -big), -box], u=np.r_[h[rows] / norm[rows], box],
                         verbose=False, eps_abs=1e-9, eps_rel=1e-9, max_iter=20_000, polishing=False)
            res = solver.solve(raise_error=False)
        except (ValueError, RuntimeError, osqp.OSQPException):
            return None
        if str(res.info.status) != "solved" or res.x is None or not np.all(np.isfinite(res.x)):
            return None
        return np.clip(np.asarray(res.x) * _SCALE, -v_max, v_max)  # OSQP meets the box to its tolerance only

    def step(self, model: NeedleModel, command: np.ndarray, robot,
             tissue_offset: np.ndarray | None = None) -> StretchLimit:
        """Correct ``command`` (6,) so that the model's lateral stretch stays within the bound.

        Parameters
        ----------
        model : NeedleModel
            The controller's model at the robot's present pose (not changed).
        command : array_like, shape (6,)
            Base screw (v, ω), m/s and rad/s, world frame, ω about the base point.
        robot : Robot
            The robot that will follow it (its present velocity and limits; :meth:`Robot.preview`).
        tissue_offset : array_like, shape (3,), optional
            Where the guard places the model's tissue, m (world): the stretch is that of the model peeked with
            this translation (:func:`~mpc_needle.model.tissue_stretch.stretch_vectors`).  None: the model's own
            :attr:`~mpc_needle.model.needle_model.NeedleModel.tissue_offset`.  A loop whose model is not updated
            passes the translation that puts the model tip on the measured one
            (:func:`~mpc_needle.estimation.tip_placement.tissue_offset_for_tip`): the model's own tissue never
            moves, and its stretch would grow with every command that follows the real tissue.

        Returns
        -------
        StretchLimit
        """
        V = np.asarray(command, float).reshape(6)
        if model.cut_path.count == 0 or not np.all(np.isfinite(V)):
            # nothing cut yet (the first contact makes the rest cut path), or a non-finite command (the robot stops it)
            return StretchLimit(V, False, 0.0, 0.0)
        l = self.stations_for(model)
        o = None if tissue_offset is None else np.asarray(tissue_offset, float)
        now = np.linalg.norm(self._vectors(model, l, None, o), axis=1)
        limit = np.maximum(self.bound_m, now)
        allowed = limit + STRETCH_SLACK_M
        stop = np.zeros(6)
        try:
            moves = robot.preview(V, self.period_s)
            reach = self._reach(model, moves)
            if float(now.max()) + reach <= self.bound_m:
                # screening: no point of the needle can move far enough to reach the bound
                return StretchLimit(V, False, float(now.max()), float(now.max()) + reach)
            r = self._look(model, robot, V, l, moves, o)
            f = np.linalg.norm(r, axis=2)  # (2, k)
            if np.all(f <= allowed):
                return StretchLimit(V, False, float(now.max()), float(f.max()))
            # linearised about V: |r_ji(V')| ≈ |r_ji(V)| + n_jiᵀ J_i D_j (V' - V) <= limit_i
            keep = f > 1e-9
            n = r / np.maximum(f, 1e-300)[..., None]
            J = np.einsum("ij,kjl->kil", self._basis(model), stretch_jacobian(model, l, tissue_offset=o))  # (k, 2, 6)
            D = self._sensitivity(robot, V, moves)
            G = np.einsum("jki,kil,jlm->jkm", n, J, D)[keep]
            f_V = f[keep]
            goal = np.broadcast_to(limit, f.shape)[keep]
            best = V
            for _ in range(4):
                out = self._nearest(V, G, goal - f_V + G @ V, np.asarray(robot.params.max_velocity, float))
                if out is None:
                    break
                f_out = np.linalg.norm(self._look(model, robot, out, l, None, o), axis=2)
                if np.all(f_out <= allowed):
                    return StretchLimit(out, True, float(now.max()), float(f_out.max()))
                best = out
                goal = goal - 2.0 * np.maximum(f_out[keep] - goal, 0.0)  # tighten by twice the excess
            lo, hi, f_lo = 0.0, 1.0, None  # the largest fraction of it that passes
            for _ in range(6):
                mid = 0.5 * (lo + hi)
                f_mid = np.linalg.norm(self._look(model, robot, mid * best, l, None, o), axis=2)
                if np.all(f_mid <= allowed):
                    lo, f_lo = mid, f_mid
                else:
                    hi = mid
            if f_lo is not None:
                return StretchLimit(lo * best, True, float(now.max()), float(f_lo.max()))
            f_stop = np.linalg.norm(self._look(model, robot, stop, l, None, o), axis=2)
            if np.all(f_stop <= allowed):
                return StretchLimit(stop, True, float(now.max()), float(f_stop.max()))
            return StretchLimit(stop, True, float(now.max()), float(f_stop.max()),
                                "stop: even a stop ends beyond the bound")
        except (FloatingPointError, ValueError, RuntimeError, np.linalg.LinAlgError) as exc:
            # e.g. a previewed pose with the shaft out of the tissue's half-space (the model refuses it)
            return StretchLimit(stop, True, float(now.max()), float(now.max()),
                                f"stop: look-ahead failed ({type(exc).__name__})")
