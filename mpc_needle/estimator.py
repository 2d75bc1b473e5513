"""Tissue-motion estimation from tracked needle points (paper Section II-B, eqs. 9-13).

An unscented Kalman filter (filterpy's ``UnscentedKalmanFilter`` with
``MerweScaledSigmaPoints``) estimates the translation of the rest cut path.
The measurement function h(x) is the needle model itself: for each sigma
point the model is solved with the cut path translated by x and the base at
its odometry pose, and the needle points at the measured arc lengths are
returned (one generated-code solve per sigma point).

The number of points and their arc lengths may change every frame; zero
points means predict only.  Non-finite points are dropped and points whose
Mahalanobis distance to their prediction exceeds a chi-square gate are
rejected (both recorded); when more than half the points of a frame are
beyond the gate the frame is used ungated and the bypass logged, so fast
motion cannot lock the filter out.  P is kept symmetric positive definite; a
failed factorisation is repaired and logged, never raised.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import scipy.linalg
from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter
from filterpy.kalman.unscented_transform import unscented_transform
from scipy.stats import chi2

from .errors import ParameterError
from .estimator_settings import MOTION_MODELS, EstimatorSettings
from .model import NeedleModel

__all__ = ["MOTION_MODELS", "EstimatorLog", "EstimatorSettings", "TissueMotionEstimator", "UpdateReport"]

@dataclass(frozen=True)
class UpdateReport:
    """What one :meth:`TissueMotionEstimator.step` did.

    Attributes
    ----------
    used, rejected_nonfinite, rejected_gate : int
        Numbers of points used, dropped as non-finite, and rejected by the gate.
    mahalanobis2 : ndarray
        Squared Mahalanobis distance of each finite point (before gating).
    repaired : bool
        True if P had to be repaired to stay positive definite.
    gate_bypassed : bool
        True if more than half the points were beyond the gate, so that the
        frame was used ungated (the motion outran the process model).
    """

    used: int
    rejected_nonfinite: int
    rejected_gate: int
    mahalanobis2: np.ndarray
    repaired: bool
    gate_bypassed: bool = False


@dataclass
class EstimatorLog:
    """Running counters of rejected points and covariance repairs."""

    rejected_nonfinite: int = 0
    rejected_gate: int = 0
    repairs: list[str] = field(default_factory=list)


class TissueMotionEstimator:
    """UKF on the translation of the rest cut path.

    Parameters
    ----------
    model : NeedleModel
        The estimator's needle model; its ``tissue_offset`` is set to the
        estimate after each step.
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
        points = MerweScaledSigmaPoints(n, alpha=s.alpha, beta=s.beta, kappa=s.kappa, sqrt_method=self._sqrt)
        self.ukf = UnscentedKalmanFilter(dim_x=n, dim_z=3, dt=dt, hx=None, fx=self._fx, points=points)
        self.ukf.x = np.zeros(n)
        self.ukf.P = np.eye(n) * s.initial_std_m ** 2
        if s.motion_model == "constant-velocity":
            self.ukf.P[2:, 2:] = np.eye(2) * (s.initial_std_m / 1.0) ** 2  # (m/s)²: initial_std per second
        elif s.motion_model == "periodic":
            self.ukf.x[6] = 2 * math.pi * s.frequency_hz
            self.ukf.P[2:6, 2:6] = np.eye(4) * s.oscillation_std_m ** 2
            self.ukf.P[6, 6] = (2 * math.pi * s.frequency_std_hz) ** 2
        self._gate = float(chi2.ppf(s.gate_probability, 3))

    # ------------------------------------------------------------- internals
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
            self.log.repairs.append("sigma-point square root failed; P projected onto SPD matrices")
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
        ukf.Q = self._process_noise(dt)
        ukf.predict(dt=dt)
        repaired = self._keep_spd()
        if repaired:  # the sigma points of the update must come from the repaired prior
            ukf.sigmas_f = ukf.points_fn.sigma_points(ukf.x, ukf.P)
            ukf.x_prior, ukf.P_prior = ukf.x.copy(), ukf.P.copy()
        pts = np.zeros((0, 3)) if points_m is None else np.asarray(points_m, float).reshape(-1, 3)
        arcs = np.zeros(0) if arc_lengths_m is None else np.asarray(arc_lengths_m, float).ravel()
        if len(arcs) != len(pts):
            raise ParameterError("arc_lengths_m", len(arcs), f"one arc length per point ({len(pts)})")
        finite = np.all(np.isfinite(pts), axis=1) & np.isfinite(arcs)
        bad = int((~finite).sum())
        self.log.rejected_nonfinite += bad
        pts, arcs = pts[finite], arcs[finite]
        if len(pts) == 0:
            self.model.tissue_offset = self.offset
            return UpdateReport(0, bad, 0, np.zeros(0), repaired, False)
        sig = ukf.sigmas_f
        offsets = np.array([self.offset_of(x) for x in sig])
        H = self.model.points_for_offsets(arcs, offsets).reshape(len(sig), -1)  # (n_sigma, 3k)
        s = self.settings
        R_full = np.eye(3 * len(pts)) * s.measurement_std_m ** 2
        zp, S = unscented_transform(H, ukf.Wm, ukf.Wc, R_full)
        r = (pts.ravel() - zp).reshape(-1, 3)
        k = len(pts)
        blocks = S.reshape(k, 3, k, 3)[np.arange(k), :, np.arange(k), :]  # (k, 3, 3) diagonal blocks
        d2 = np.einsum("ki,ki->k", r, np.linalg.solve(blocks, r[:, :, None])[:, :, 0])
        keep = d2 <= self._gate
        bypassed = 2 * int((~keep).sum()) > len(keep)
        if bypassed:
            # most points disagree with the prediction: the tissue moved faster than the
            # process model allows, not a burst of outliers; gating them all would lock
            # the filter out, so this frame is used ungated
            self.log.repairs.append(f"gate bypassed: {int((~keep).sum())} of {len(keep)} points beyond it "
                                    "(motion faster than the process model)")
            keep = np.ones_like(keep)
        gated = int((~keep).sum())
        self.log.rejected_gate += gated
        if keep.any():
            cols = np.repeat(keep, 3)
            rows = iter(H[:, cols])
            ukf.update(pts[keep].ravel(), R=R_full[np.ix_(cols, cols)], hx=lambda _x: next(rows))
            repaired |= self._keep_spd()
        self.model.tissue_offset = self.offset
        return UpdateReport(int(keep.sum()), bad, gated, d2, repaired, bypassed)

    def _keep_spd(self) -> bool:
        P = self.ukf.P
        P = 0.5 * (P + P.T)
        try:
            if not np.all(np.isfinite(P)):
                raise np.linalg.LinAlgError("non-finite P")
            np.linalg.cholesky(P)
            self.ukf.P = P
            return False
        except np.linalg.LinAlgError as exc:
            self.ukf.P = self._nearest_spd(P)
            self.log.repairs.append(f"P not positive definite ({exc}); projected onto SPD matrices")
            if not np.all(np.isfinite(self.ukf.x)):
                self.ukf.x = np.zeros_like(self.ukf.x)
                self.log.repairs.append("non-finite state reset to zero")
            return True
