"""Tissue-motion estimation from tracked needle points (paper Section II-B, eqs. 9-13).

An unscented Kalman filter (filterpy's ``UnscentedKalmanFilter`` with
``MerweScaledSigmaPoints``) estimates the translation of the rest cut path.
The measurement function h(x) is the needle model itself: for each sigma
point the model is solved with the cut path translated by x and the base at
its odometry pose, and the needle points at the measured arc lengths are
returned (one generated-code solve per sigma point).

The number of points and their arc lengths may change every frame; zero
points means predict only.  Faults are handled, counted and logged, never
raised:

* non-finite points are dropped;
* points reported at an arc length outside the needle, [0, L], are dropped
  (a detection beyond the tip or behind the holder cannot be a needle point);
* points whose Mahalanobis distance to their prediction exceeds a chi-square
  gate are rejected (outliers, points off the needle or outside the tissue);
  when more than half the points of a frame (and at least three) are beyond
  the gate *with residuals that agree* -- the tissue moved faster than the
  process model allows -- the frame is used ungated and the bypass logged, so
  fast motion cannot lock the filter out while scattered outliers still
  cannot pull it;
* a near-singular innovation covariance (condition number above
  :data:`MAX_INNOVATION_CONDITION`) is regularised by inflating the
  measurement noise before the update;
* P is kept symmetric positive definite: a failed sigma-point square root or
  a non-positive-definite P after a step is projected onto the SPD matrices,
  and a non-finite state is reset.

The log keeps counters of every kind of event and the last
:data:`LOG_MESSAGES` messages, so memory stays bounded on long runs.
Frames that arrive late or out of order are handled by
:class:`mpc_needle.estimation.timeline.MeasurementTimeline`.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg
from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter
from filterpy.kalman.unscented_transform import unscented_transform
from scipy.stats import chi2

from ..errors import ParameterError
from ..model.needle_model import NeedleModel
from .settings import MOTION_MODELS, EstimatorSettings

__all__ = ["MOTION_MODELS", "EstimatorLog", "EstimatorSettings", "TissueMotionEstimator", "UpdateReport",
           "MAX_INNOVATION_CONDITION", "LOG_MESSAGES", "frame_arrays"]

#: Largest accepted condition number of the innovation covariance S.  Beyond it
#: the inverse loses more than 6 of float64's 16 digits and the gain can break
#: P's symmetry and positivity; R is inflated until S is this well conditioned.
MAX_INNOVATION_CONDITION = 1e10
#: Messages kept in :attr:`EstimatorLog.messages` (counters are kept for all).
LOG_MESSAGES = 200
#: Arc lengths within this of [0, L] are clipped into it, not rejected (m): a tracker reports the
#: tip at L computed in floating point; 1 nm is far below any localisation error.
ARC_TOLERANCE_M = 1e-9
#: The gate is bypassed (see :meth:`TissueMotionEstimator.step`) only for at least this many
#: points beyond it, whose residuals agree to this ratio of |mean| to mean norm.
JUMP_MIN_POINTS = 3
JUMP_COHERENCE = 0.8


def frame_arrays(points_m: np.ndarray | None, arc_lengths_m: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    """A frame's tracked points and arc lengths as new float64 arrays, checked to match.

    Parameters
    ----------
    points_m : ndarray, shape (k, 3) or (3k,), or None
        Measured needle points, m (None: no points).
    arc_lengths_m : ndarray, shape (k,), or None
        Arc length from the base of each point, m.

    Returns
    -------
    points : ndarray, shape (k, 3)
    arcs : ndarray, shape (k,)
        Copies: a caller may reuse its buffers for the next frame.

    Raises
    ------
    ParameterError
        If the number of arc lengths is not the number of points.
    """
    pts = np.zeros((0, 3)) if points_m is None else np.array(points_m, float).reshape(-1, 3)
    arcs = np.zeros(0) if arc_lengths_m is None else np.array(arc_lengths_m, float).ravel()
    if len(arcs) != len(pts):
        raise ParameterError("arc_lengths_m", len(arcs), f"one arc length per point ({len(pts)})")
    return pts, arcs

@dataclass(frozen=True)
class UpdateReport:
    """What one :meth:`TissueMotionEstimator.step` did.

    Attributes
    ----------
    used, rejected_nonfinite, rejected_gate : int
        Numbers of points used, dropped as non-finite, and rejected by the gate.
    mahalanobis2 : ndarray
        Squared Mahalanobis distance of each finite, in-range point (before gating).
    repaired : bool
        True if P (or its square root for the sigma points) had to be repaired to stay
        positive definite, the state was reset, or the update was skipped because the
        model's predicted measurements were not finite.
    gate_bypassed : bool
        True if more than half the points were beyond the gate, so that the
        frame was used ungated (the motion outran the process model).
    rejected_range : int
        Points dropped because their arc length is outside the needle, [0, L].
    regularised : bool
        True if the innovation covariance was near-singular and R was inflated.
    """

    used: int
    rejected_nonfinite: int
    rejected_gate: int
    mahalanobis2: np.ndarray
    repaired: bool
    gate_bypassed: bool = False
    rejected_range: int = 0
    regularised: bool = False

    @property
    def rejected(self) -> int:
        """All points not used: non-finite, out of range and gated."""
        return self.rejected_nonfinite + self.rejected_range + self.rejected_gate


@dataclass
class EstimatorLog:
    """Running counters of rejected points and filter repairs, and the latest messages.

    Attributes
    ----------
    rejected_nonfinite, rejected_range, rejected_gate : int
        Points dropped as non-finite, outside [0, L], and by the gate.
    repair_count : int
        Covariance repairs (failed square root, P not SPD, state reset).
    gate_bypasses : int
        Frames used ungated because most points were beyond the gate.
    regularisations : int
        Updates whose near-singular innovation covariance was regularised.
    repairs : deque of str
        The last :data:`LOG_MESSAGES` messages of all these events.
    """

    rejected_nonfinite: int = 0
    rejected_gate: int = 0
    rejected_range: int = 0
    repair_count: int = 0
    gate_bypasses: int = 0
    regularisations: int = 0
    repairs: deque = field(default_factory=lambda: deque(maxlen=LOG_MESSAGES))

    @property
    def events(self) -> int:
        """Repairs, gate bypasses and regularisations together."""
        return self.repair_count + self.gate_bypasses + self.regularisations

    def counters(self) -> dict[str, int]:
        """Every counter, and the number of messages kept (JSON-ready)."""
        return {"rejected_nonfinite": self.rejected_nonfinite, "rejected_range": self.rejected_range,
                "rejected_gate": self.rejected_gate, "repairs": self.repair_count, "gate_bypasses": self.gate_bypasses,
                "regularisations": self.regularisations, "messages_kept": len(self.repairs)}

    def add(self, kind: str, message: str) -> None:
        """Count an event of ``kind`` ("repair", "bypass" or "regularisation") and keep its message."""
        attr = {"repair": "repair_count", "bypass": "gate_bypasses", "regularisation": "regularisations"}[kind]
        setattr(self, attr, getattr(self, attr) + 1)
        self.repairs.append(message)


class TissueMotionEstimator:
    """UKF on the translation of the rest cut path.

    Parameters
    ----------
    model : NeedleModel
        The estimator's needle model, whose solve is the measurement function.
        The filter reads the model and never writes it: the model's tissue
        translation is set from the estimate by
        :class:`~mpc_needle.estimation.model_updater.ModelUpdater`.
    settings : EstimatorSettings
    dt : float
        Time between filter steps, s (used by the constant-velocity model).
    """

    def __init__(self, model: NeedleModel, settings: EstimatorSettings | None = None, dt: float = 1.0 / 30) -> None:
        self.model = model
        self.settings = s = settings or EstimatorSettings()
        if not (math.isfinite(dt) and dt > 0):
            raise ParameterError("dt", dt, "a finite time step > 0 (s)")
        self.dt = dt
        n = s.state_size
        self.log = EstimatorLog()
        self._root_repairs = 0  # sigma-point square roots that needed P repaired (counted by _sqrt)
        points = MerweScaledSigmaPoints(n, alpha=s.alpha, beta=s.beta, kappa=s.kappa, sqrt_method=self._sqrt)
        self.ukf = UnscentedKalmanFilter(dim_x=n, dim_z=3, dt=dt, hx=None, fx=self._fx, points=points)
        self.ukf.x, self.ukf.P = self._initial_state()
        self._gate = float(chi2.ppf(s.gate_probability, 3))

    # ------------------------------------------------------------- internals
    def _initial_state(self) -> tuple[np.ndarray, np.ndarray]:
        """The prior (x, P) of a fresh filter: zero translation, the settings' standard deviations."""
        s = self.settings
        n = s.state_size
        x, P = np.zeros(n), np.eye(n) * s.initial_std_m ** 2
        if s.motion_model == "constant-velocity":
            P[2:, 2:] = np.eye(2) * (s.initial_std_m / 1.0) ** 2  # (m/s)²: initial_std per second
        elif s.motion_model == "periodic":
            x[6] = 2 * math.pi * s.frequency_hz
            P[2:6, 2:6] = np.eye(4) * s.oscillation_std_m ** 2
            P[6, 6] = (2 * math.pi * s.frequency_std_hz) ** 2
        return x, P

    def _process_noise(self, dt: float) -> np.ndarray:
        """Q for a step of ``dt`` seconds."""
        s = self.settings
        q = s.process_variance_m2 * dt / self.dt
        if s.motion_model == "constant-velocity":
            # position random walk plus continuous white acceleration of spectral density q_a
            qa = s.acceleration_psd_m2_s3
            blk = qa * np.array([[dt ** 3 / 3, dt ** 2 / 2], [dt ** 2 / 2, dt]]) + np.diag([q, 0.0])
            Q = np.zeros((4, 4))
            for i in range(2):
                Q[np.ix_([i, i + 2], [i, i + 2])] = blk
            return Q
        if s.motion_model == "periodic":
            return np.diag([q] * 6 + [(2 * math.pi * s.frequency_drift_hz) ** 2 * dt])
        return np.eye(s.state_size) * q

    def _fx(self, x: np.ndarray, dt: float) -> np.ndarray:
        model = self.settings.motion_model
        if model == "constant-velocity":
            return np.array([x[0] + dt * x[2], x[1] + dt * x[3], x[2], x[3]])
        if model == "periodic":
            c, sn = math.cos(x[6] * dt), math.sin(x[6] * dt)
            u, w = x[2:4], x[4:6]
            return np.r_[x[:2], c * u + sn * w, -sn * u + c * w, x[6]]
        return x.copy()

    def _sqrt(self, P: np.ndarray) -> np.ndarray:
        """Upper Cholesky factor (filterpy's convention), repairing P if needed."""
        P = 0.5 * (P + P.T)
        try:
            return scipy.linalg.cholesky(P, lower=False)
        except (np.linalg.LinAlgError, ValueError):
            fixed = self._nearest_spd(P)
            self._root_repairs += 1
            self.log.add("repair", "sigma-point square root failed; P projected onto SPD matrices")
            return scipy.linalg.cholesky(fixed, lower=False)

    def _nearest_spd(self, P: np.ndarray) -> np.ndarray:
        P = 0.5 * (P + P.T)
        if not np.all(np.isfinite(P)):
            return np.eye(len(P)) * self.settings.initial_std_m ** 2
        w, V = np.linalg.eigh(P)
        floor = 1e-12 * max(float(np.max(np.abs(w))), self.settings.process_variance_m2)
        return (V * np.maximum(w, floor)) @ V.T

    def offset_of(self, x: np.ndarray) -> np.ndarray:
        """World translation (m) of the cut path for a state vector."""
        model = self.settings.motion_model
        if model == "random-walk-3d":
            return np.asarray(x[:3], float)
        if model == "periodic":
            return np.array([x[0] + x[2], x[1] + x[3], 0.0])
        return np.array([x[0], x[1], 0.0])

    def predict_points(self, x: np.ndarray, arc_lengths_m: np.ndarray) -> np.ndarray:
        """h(x): needle points (m) at arc lengths from the base, for tissue translation x."""
        return self.model.points_for_offsets(arc_lengths_m, self.offset_of(x)[None, :])[0]

    # --------------------------------------------------------------- public
    @property
    def offset(self) -> np.ndarray:
        """Estimated cut-path translation, m (world)."""
        return self.offset_of(self.ukf.x)

    def offset_after(self, seconds: float) -> np.ndarray:
        """Translation (m) the motion model predicts ``seconds`` after the last step, without measurements."""
        return self.offset_of(self._fx(self.ukf.x, float(seconds)))

    def offset_covariance(self) -> np.ndarray:
        """Covariance (m², 3 x 3) of the estimated translation :attr:`offset` (a linear function of the state)."""
        n = len(self.ukf.x)
        J = np.column_stack([self.offset_of(e) for e in np.eye(n)])
        return J @ self.ukf.P @ J.T

    def point_distribution(self, arc_lengths_m: np.ndarray, ahead_s: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        """Mean (k, 3), m, and covariance (k, 3, 3), m², of the model's needle points at ``arc_lengths_m``.

        The filter's uncertainty propagated to the points by the unscented transform: the state is predicted
        ``ahead_s`` seconds by the motion model (its process noise added), then its sigma points are passed
        through the model.  What an image tracker searches: the needle lies within a few standard deviations of
        the mean if the filter is consistent.  Nothing in the filter changes.
        """
        arcs = np.atleast_1d(np.asarray(arc_lengths_m, float))
        if not (math.isfinite(ahead_s) and ahead_s >= 0):
            raise ParameterError("ahead_s", ahead_s, "a finite time >= 0 (s)")
        fn = self.ukf.points_fn
        x, P = self.ukf.x, self.ukf.P
        if ahead_s > 0:
            sig = np.array([self._fx(s, ahead_s) for s in fn.sigma_points(x, P)])
            x, P = unscented_transform(sig, fn.Wm, fn.Wc, self._process_noise(ahead_s))
        sig = fn.sigma_points(x, P)
        offsets = np.array([self.offset_of(s) for s in sig])
        pts = self.model.points_for_offsets(arcs, offsets)  # (n_sigma, k, 3)
        mean = np.einsum("s,skj->kj", fn.Wm, pts)
        d = pts - mean[None]
        return mean, np.einsum("s,ski,skj->kij", fn.Wc, d, d)

    @property
    def covariance(self) -> np.ndarray:
        """State covariance P (m², and m²/s², m²/s for velocities)."""
        return self.ukf.P.copy()

    def step(self, points_m: np.ndarray | None, arc_lengths_m: np.ndarray | None,
             dt: float | None = None) -> UpdateReport:
        """Predict, then update with tracked points.

        Parameters
        ----------
        points_m : ndarray, shape (k, 3), or None
            Measured needle points, m (world).  Rows with NaN/inf are dropped.
            ``None`` or k = 0 means predict only.
        arc_lengths_m : ndarray, shape (k,)
            Arc length from the base of each measured point, m.
        dt : float, optional
            Time since the previous step, s (default: the filter's ``dt``).

        Returns
        -------
        UpdateReport
        """
        ukf = self.ukf
        dt = self.dt if dt is None else float(dt)
        if not (math.isfinite(dt) and dt > 0):
            raise ParameterError("dt", dt, "a finite time step > 0 (s)")
        pts, arcs = frame_arrays(points_m, arc_lengths_m)  # checked before the filter changes
        ukf.Q = self._process_noise(dt)
        roots = self._root_repairs
        ukf.predict(dt=dt)
        if self._keep_spd():  # the sigma points of the update must come from the repaired prior
            ukf.sigmas_f = ukf.points_fn.sigma_points(ukf.x, ukf.P)
            ukf.x_prior, ukf.P_prior = ukf.x.copy(), ukf.P.copy()
            repaired = True
        else:  # the prediction's square root may still have needed P repaired
            repaired = self._root_repairs != roots
        finite = np.all(np.isfinite(pts), axis=1) & np.isfinite(arcs)
        bad = int((~finite).sum())
        length = self.model.needle.length_m
        in_range = finite & (arcs >= -ARC_TOLERANCE_M) & (arcs <= length + ARC_TOLERANCE_M)
        out = int((finite & ~in_range).sum())
        self.log.rejected_nonfinite += bad
        self.log.rejected_range += out
        pts, arcs = pts[in_range], np.clip(arcs[in_range], 0.0, length)
        if len(pts) == 0:
            return UpdateReport(0, bad, 0, np.zeros(0), repaired, False, out)
        sig = ukf.sigmas_f
        offsets = np.array([self.offset_of(x) for x in sig])
        s = self.settings
        R_full = np.eye(3 * len(pts)) * s.measurement_std_m ** 2
        zp = S = np.array(np.nan)
        if np.all(np.isfinite(offsets)):  # the model refuses non-finite offsets
            try:
                H = self.model.points_for_offsets(arcs, offsets).reshape(len(sig), -1)  # (n_sigma, 3k)
                zp, S = unscented_transform(H, ukf.Wm, ukf.Wc, R_full)
            except FloatingPointError:  # a shape solve that was not finite
                pass
        if not (np.all(np.isfinite(zp)) and np.all(np.isfinite(S))):
            # the model's prediction failed (not the data): skip the update, keep the prior
            self.log.add("repair", "predicted measurements not finite; update skipped")
            return UpdateReport(0, bad, 0, np.zeros(0), True, False, out)
        R_full, S, regularised = self._condition(R_full, S)
        r = (pts.ravel() - zp).reshape(-1, 3)
        k = len(pts)
        blocks = S.reshape(k, 3, k, 3)[np.arange(k), :, np.arange(k), :]  # (k, 3, 3) diagonal blocks
        d2 = np.einsum("ki,ki->k", r, np.linalg.solve(blocks, r[:, :, None])[:, :, 0])
        keep = d2 <= self._gate
        bypassed = self._coherent_jump(r[~keep], len(keep))
        if bypassed:
            # most points disagree with the prediction in the same way: the tissue moved
            # faster than the process model allows, not a burst of outliers; gating them
            # all would lock the filter out, so this frame is used ungated
            self.log.add("bypass", f"gate bypassed: {int((~keep).sum())} of {len(keep)} points beyond it "
                                   "(motion faster than the process model)")
            keep = np.ones_like(keep)
        gated = int((~keep).sum())
        self.log.rejected_gate += gated
        if keep.any():
            cols = np.repeat(keep, 3)
            rows = iter(H[:, cols])
            ukf.update(pts[keep].ravel(), R=R_full[np.ix_(cols, cols)], hx=lambda _x: next(rows))
            repaired |= self._keep_spd()
        return UpdateReport(int(keep.sum()), bad, gated, d2, repaired, bypassed, out, regularised)

    @staticmethod
    def _coherent_jump(residuals: np.ndarray, count: int) -> bool:
        """True if more than half of ``count`` points, and at least :data:`JUMP_MIN_POINTS`, are beyond the gate
        with residuals (m) that agree: the norm of their mean is at least :data:`JUMP_COHERENCE` of their mean norm.

        Outliers point in unrelated directions (for three random directions the ratio is
        about 0.5); a tissue translation shifts all points alike (ratio near 1).
        """
        n = len(residuals)
        if n < JUMP_MIN_POINTS or 2 * n <= count:
            return False
        mean_norm = float(np.mean(np.linalg.norm(residuals, axis=1)))
        return float(np.linalg.norm(residuals.mean(axis=0))) >= JUMP_COHERENCE * mean_norm

    def _condition(self, R: np.ndarray, S: np.ndarray) -> tuple[np.ndarray, np.ndarray, bool]:
        """Inflate R (and S) when S is near-singular or not positive definite; log it."""
        w = np.linalg.eigvalsh(0.5 * (S + S.T))  # S is finite here (checked by the caller)
        top = float(np.max(np.abs(w)))
        if w.min() > 0 and top / w.min() <= MAX_INNOVATION_CONDITION:
            return R, S, False
        # diagonal loading: the smallest eigenvalue becomes top / MAX_INNOVATION_CONDITION
        load = max(top / MAX_INNOVATION_CONDITION - float(w.min()), self.settings.measurement_std_m ** 2 * 1e-6)
        R = R + np.eye(len(R)) * load
        S = S + np.eye(len(S)) * load
        self.log.add("regularisation", f"innovation covariance near-singular (eigenvalues {w.min():.3g}.."
                                       f"{top:.3g} m²); R inflated by {load:.3g} m²")
        return R, S, True

    def _keep_spd(self) -> bool:
        """Symmetrise P, project it onto the SPD matrices if needed, reset a non-finite state; True if repaired."""
        P = 0.5 * (self.ukf.P + self.ukf.P.T)
        repaired = False
        try:
            if not np.all(np.isfinite(P)):
                raise np.linalg.LinAlgError("non-finite P")
            np.linalg.cholesky(P)
            self.ukf.P = P
        except np.linalg.LinAlgError as exc:
            self.ukf.P = self._nearest_spd(P)
            self.log.add("repair", f"P not positive definite ({exc}); projected onto SPD matrices")
            repaired = True
        if not np.all(np.isfinite(self.ukf.x)):
            self.ukf.x, self.ukf.P = self._initial_state()
            self.log.add("repair", "non-finite state reset to the initial estimate")
            repaired = True
        return repaired

    def state(self) -> tuple[np.ndarray, np.ndarray]:
        """Copies of the filter's state x and covariance P (for :meth:`set_state`)."""
        return self.ukf.x.copy(), self.ukf.P.copy()

    def set_state(self, x: np.ndarray, P: np.ndarray) -> None:
        """Return the filter to a state saved by :meth:`state`."""
        self.ukf.x = np.array(x, float)
        self.ukf.P = np.array(P, float)
