"""Tissue-motion estimation from tracked needle points (paper Section II-B, eqs. 9-13).

An unscented Kalman filter estimates the translation of the rest cut path.
Its sigma points and weights are filterpy's ``MerweScaledSigmaPoints`` and
its means and covariances filterpy's ``unscented_transform``, used as
documented.  The filter's predict and update are written here rather than
taken from filterpy's ``UnscentedKalmanFilter`` object, because the update
needs what that object does not offer: the measurement function evaluated
once for all sigma points (one compiled call), the innovation covariance
gated per point before the update, and the gain from a Cholesky factor of
the innovation covariance (``scipy.linalg.cho_factor``) instead of its
explicit inverse, with the factor's condition estimate (LAPACK ``dpocon``)
deciding whether it needs regularising.  The update is the one of filterpy's
filter (sigma points redrawn from the predicted mean and covariance, the
cross-covariance of the state and measurement sigma points, P − K S Kᵀ),
written as P − Wᵀ W with W = L⁻¹ Pxzᵀ.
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
from filterpy.kalman import MerweScaledSigmaPoints
from filterpy.kalman.unscented_transform import unscented_transform
from scipy.stats import chi2

from ..errors import ParameterError
from ..model.needle_model import NeedleModel
from .settings import MOTION_MODELS, EstimatorSettings

__all__ = ["MOTION_MODELS", "EstimatorLog", "EstimatorSettings", "TissueMotionEstimator", "UpdateReport",
           "MAX_INNOVATION_CONDITION", "LOG_MESSAGES", "frame_arrays"]

#: Largest accepted condition number of the innovation covariance S (LAPACK's 1-norm estimate from its
#: Cholesky factor, within a factor of the dimension of the 2-norm one).  Beyond it the solve loses more than
#: 6 of float64's 16 digits and the gain can break P's symmetry and positivity; R is then inflated until S is
#: this well conditioned (in the 2-norm).
MAX_INNOVATION_CONDITION = 1e10
#: Messages kept in :attr:`EstimatorLog.messages` (counters are kept for all).
LOG_MESSAGES = 200
#: Arc lengths within this of [0, L] are clipped into it, not rejected (m): a tracker reports the
#: tip at L computed in floating point; 1 nm is far below any localisation error.
ARC_TOLERANCE_M = 1e-9
#: The gate is bypassed (see :meth:`TissueMotionEstimator.step`) only for at least this many
#: points beyond it, whose residuals agree to this ratio of ‖mean‖ to mean norm.
JUMP_MIN_POINTS = 3
JUMP_COHERENCE = 0.8


def _point_covariances(covariances_m2: np.ndarray | None, k: int) -> np.ndarray | None:
    """A frame's per-point covariances (k, 3, 3) as a new float64 array, checked; None stays None."""
    if covariances_m2 is None:
        return None
    c = np.array(covariances_m2, float)
    if c.shape != (k, 3, 3) or not np.all(np.isfinite(c)) or not np.allclose(c, np.transpose(c, (0, 2, 1)),
                                                                               atol=1e-15, rtol=1e-9):
        raise ParameterError("covariances_m2", getattr(c, "shape", c), f"finite symmetric (k = {k}, 3, 3) (m²)",
                             "tissue motion estimator")
    if k and not np.all(np.linalg.eigvalsh(c)[:, 0] > 0):
        raise ParameterError("covariances_m2", "not positive definite", "positive definite covariances (m²)",
                             "tissue motion estimator")
    return c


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

    Examples
    --------
    >>> import numpy as np
    >>> from mpc_needle import NeedleModel, load_needle, load_tissue
    >>> from mpc_needle.estimation.ukf import TissueMotionEstimator
    >>> model = NeedleModel(load_needle("chiba-22g"), load_tissue("gelatin-phantom"))
    >>> _ = model.update(model.position + 0.04 * model.rotation[:, 2], model.rotation)  # 4 cm into the tissue
    >>> est = TissueMotionEstimator(model)
    >>> arcs = np.array([0.10, 0.11, model.needle.length_m])
    >>> seen = model.points_at(arcs, tissue_offset=np.array([1e-3, 0.0, 0.0]))  # the tissue moved 1 mm in x
    >>> for _ in range(10):
    ...     report = est.step(seen, arcs)
    >>> bool(abs(est.offset[0] - 1e-3) < 2e-4)
    True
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
        #: filterpy's scaled sigma points (Van der Merwe), with this filter's repairing square root.
        self.points = MerweScaledSigmaPoints(n, alpha=s.alpha, beta=s.beta, kappa=s.kappa, sqrt_method=self._sqrt)
        self.x, self.P = self._initial_state()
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
        elif s.motion_model == "harmonic":
            x[-1] = 2 * math.pi * s.frequency_hz
            for k in range(1, s.harmonics + 1):  # harmonic k's prior amplitude falls as 1/k
                P[4 * k - 2: 4 * k + 2, 4 * k - 2: 4 * k + 2] = np.eye(4) * (s.oscillation_std_m / k) ** 2
            P[-1, -1] = (2 * math.pi * s.frequency_std_hz) ** 2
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
        if s.motion_model == "harmonic":
            return np.diag([q] * 2 + [s.harmonic_variance_m2 * dt] * (4 * s.harmonics)
                           + [(2 * math.pi * s.frequency_drift_hz) ** 2 * dt])
        return np.eye(s.state_size) * q

    def _fx(self, x: np.ndarray, dt: float) -> np.ndarray:
        """The motion model: state(s) ``dt`` seconds later (x of shape (n,), or sigma points (m, n))."""
        model = self.settings.motion_model
        x = np.asarray(x, float)
        if model == "constant-velocity":
            out = x.copy()
            out[..., :2] += dt * x[..., 2:4]
            return out
        if model == "periodic":
            c, sn = np.cos(x[..., 6] * dt)[..., None], np.sin(x[..., 6] * dt)[..., None]
            u, w = x[..., 2:4], x[..., 4:6]
            out = x.copy()
            out[..., 2:4] = c * u + sn * w
            out[..., 4:6] = -sn * u + c * w
            return out
        if model == "harmonic":
            out = x.copy()
            for k in range(1, self.settings.harmonics + 1):  # (u_k, w_k) rotate by k ω dt
                c, sn = np.cos(k * x[..., -1] * dt)[..., None], np.sin(k * x[..., -1] * dt)[..., None]
                u, w = x[..., 4 * k - 2: 4 * k], x[..., 4 * k: 4 * k + 2]
                out[..., 4 * k - 2: 4 * k] = c * u + sn * w
                out[..., 4 * k: 4 * k + 2] = -sn * u + c * w
            return out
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
        fixed = (V * np.maximum(w, floor)) @ V.T
        return 0.5 * (fixed + fixed.T)  # exactly symmetric (the product is so only to round-off)

    def _predict(self, dt: float) -> None:
        """The UKF's prediction: the sigma points of (x, P) through the motion model, then the unscented
        transform with Q (filterpy's ``unscented_transform``)."""
        sig = self._fx(self.points.sigma_points(self.x, self.P), dt)
        self.x, self.P = unscented_transform(sig, self.points.Wm, self.points.Wc, self._process_noise(dt))

    def offset_of(self, x: np.ndarray) -> np.ndarray:
        """World translation (m) of the cut path for a state vector (shape (n,)), or for each of several
        (shape (m, n): returns (m, 3))."""
        x = np.asarray(x, float)
        out = np.zeros(x.shape[:-1] + (3,))
        model = self.settings.motion_model
        if model == "random-walk-3d":
            out[...] = x[..., :3]
        elif model == "periodic":
            out[..., :2] = x[..., :2] + x[..., 2:4]
        elif model == "harmonic":
            out[..., :2] = x[..., :2] + sum(x[..., 4 * k - 2: 4 * k] for k in range(1, self.settings.harmonics + 1))
        else:
            out[..., :2] = x[..., :2]
        return out

    def predict_points(self, x: np.ndarray, arc_lengths_m: np.ndarray) -> np.ndarray:
        """h(x): needle points (m) at arc lengths from the base, for tissue translation x."""
        return self.model.points_for_offsets(arc_lengths_m, self.offset_of(x)[None, :])[0]

    # --------------------------------------------------------------- public
    @property
    def offset(self) -> np.ndarray:
        """Estimated cut-path translation, m (world)."""
        return self.offset_of(self.x)

    def offset_after(self, seconds: float) -> np.ndarray:
        """Translation (m) the motion model predicts ``seconds`` after the last step, without measurements."""
        return self.offset_of(self._fx(self.x, float(seconds)))

    def offset_covariance(self) -> np.ndarray:
        """Covariance (m², 3 x 3) of the estimated translation :attr:`offset` (a linear function of the state)."""
        J = self.offset_of(np.eye(len(self.x))).T
        return J @ self.P @ J.T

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
        fn = self.points
        x, P = self.x, self.P
        if ahead_s > 0:
            sig = self._fx(fn.sigma_points(x, P), ahead_s)
            x, P = unscented_transform(sig, fn.Wm, fn.Wc, self._process_noise(ahead_s))
        pts = self.model.points_for_offsets(arcs, self.offset_of(fn.sigma_points(x, P)))  # (n_sigma, k, 3)
        mean = np.einsum("s,skj->kj", fn.Wm, pts)
        d = pts - mean[None]
        return mean, np.einsum("s,ski,skj->kij", fn.Wc, d, d)

    @property
    def mean(self) -> np.ndarray:
        """State mean x (m, and m/s or rad/s for the motion models' other states), a copy."""
        return self.x.copy()

    @property
    def covariance(self) -> np.ndarray:
        """State covariance P (m², and m²/s², m²/s for velocities)."""
        return self.P.copy()

    def step(self, points_m: np.ndarray | None, arc_lengths_m: np.ndarray | None,
             dt: float | None = None, covariances_m2: np.ndarray | None = None) -> UpdateReport:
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
        covariances_m2 : ndarray, shape (k, 3, 3), optional
            The tracker's covariance of each point, m² (an ultrasound detector's, for instance); default: the
            isotropic ``measurement_std_m``.  Each must be finite, symmetric and positive definite.

        Returns
        -------
        UpdateReport
        """
        dt = self.dt if dt is None else float(dt)
        if not (math.isfinite(dt) and dt > 0):
            raise ParameterError("dt", dt, "a finite time step > 0 (s)")
        pts, arcs = frame_arrays(points_m, arc_lengths_m)  # checked before the filter changes
        covs = _point_covariances(covariances_m2, len(pts))
        roots = self._root_repairs
        self._predict(dt)
        repaired = self._keep_spd()
        finite = np.all(np.isfinite(pts), axis=1) & np.isfinite(arcs)
        bad = int((~finite).sum())
        length = self.model.needle.length_m
        in_range = finite & (arcs >= -ARC_TOLERANCE_M) & (arcs <= length + ARC_TOLERANCE_M)
        out = int((finite & ~in_range).sum())
        self.log.rejected_nonfinite += bad
        self.log.rejected_range += out
        if not in_range.all():
            pts, arcs = pts[in_range], np.clip(arcs[in_range], 0.0, length)
            covs = None if covs is None else covs[in_range]
        elif len(arcs) and (arcs.min() < 0.0 or arcs.max() > length):
            arcs = np.clip(arcs, 0.0, length)
        if len(pts) == 0:
            # the prediction's square root (of the prior) may have needed P repaired
            return UpdateReport(0, bad, 0, np.zeros(0), repaired or self._root_repairs != roots, False, out)
        # the update's sigma points, drawn from the predicted (x, P) as filterpy's filter does
        sig = self.points.sigma_points(self.x, self.P)
        repaired |= self._root_repairs != roots
        offsets = self.offset_of(sig)
        s = self.settings
        k = len(pts)
        if covs is None:
            R_full = np.eye(3 * k) * s.measurement_std_m ** 2
        else:
            R_full = scipy.linalg.block_diag(*covs)
        zp = S = np.array(np.nan)
        if np.all(np.isfinite(offsets)):  # the model refuses non-finite offsets
            try:
                H = self.model.points_for_offsets(arcs, offsets).reshape(len(sig), -1)  # (n_sigma, 3k)
                zp, S = unscented_transform(H, self.points.Wm, self.points.Wc, R_full)
            except FloatingPointError:  # a shape solve that was not finite
                pass
        if not (np.all(np.isfinite(zp)) and np.all(np.isfinite(S))):
            # the model's prediction failed (not the data): skip the update, keep the prior
            self.log.add("repair", "predicted measurements not finite; update skipped")
            return UpdateReport(0, bad, 0, np.zeros(0), True, False, out)
        factor, load = self._factor(S)
        if load:
            S = S + np.eye(3 * k) * load
        r = (pts.ravel() - zp).reshape(-1, 3)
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
            if gated:  # the kept points' rows and columns: a principal submatrix of an SPD S is SPD
                cols = np.repeat(keep, 3)
                H, zp, r = H[:, cols], zp[cols], r[keep]
                factor = scipy.linalg.cho_factor(S[np.ix_(cols, cols)], lower=True, check_finite=False)
            self._update(sig, H, zp, r.ravel(), factor)
            repaired |= self._keep_spd()
        return UpdateReport(int(keep.sum()), bad, gated, d2, repaired, bypassed, out, load > 0)

    def _update(self, sig: np.ndarray, H: np.ndarray, zp: np.ndarray, residual: np.ndarray, factor) -> None:
        """The Kalman update from the sigma points ``sig`` (m, n), their predicted measurements ``H`` (m, z), the
        predicted measurement ``zp`` (z,), the residual z - zp and the lower Cholesky factor of S:
        K = Pxz S⁻¹ and P - K S Kᵀ = P - Wᵀ W with W = L⁻¹ Pxzᵀ, with no inverse formed."""
        Wc = self.points.Wc
        Pxz = ((sig - self.x) * Wc[:, None]).T @ (H - zp)  # (n, z): filterpy's cross_variance
        L = factor[0]
        W = scipy.linalg.solve_triangular(L, Pxz.T, lower=True, check_finite=False)  # (z, n)
        self.x = self.x + W.T @ scipy.linalg.solve_triangular(L, residual, lower=True, check_finite=False)
        self.P = self.P - W.T @ W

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

    def _factor(self, S: np.ndarray) -> tuple[tuple[np.ndarray, bool], float]:
        """The lower Cholesky factor of the innovation covariance S (``scipy.linalg.cho_factor``'s pair), and the
        diagonal load added to R (and S) first, m² (0.0 if none was needed).

        S is accepted as it is when its factor exists and LAPACK's estimate of its reciprocal condition number
        from the factor (``dpocon``, 1-norm) is at least 1 / :data:`MAX_INNOVATION_CONDITION`.  Otherwise (not
        positive definite, or near-singular) it is loaded so that its smallest eigenvalue becomes its largest
        divided by :data:`MAX_INNOVATION_CONDITION` (at least 1e-6 of the measurement variance), and the load is
        logged.
        """
        S = 0.5 * (S + S.T)  # S is finite here (checked by the caller)
        L, info = scipy.linalg.lapack.dpotrf(S, lower=True, clean=True)
        if info == 0:
            rcond, info_c = scipy.linalg.lapack.dpocon(L, float(np.max(np.sum(np.abs(S), axis=0))), uplo="L")
            if info_c == 0 and rcond * MAX_INNOVATION_CONDITION >= 1.0:
                return (L, True), 0.0
        # the rare path: the eigenvalues say by how much
        w = np.linalg.eigvalsh(S)
        top = float(np.max(np.abs(w)))
        load = max(top / MAX_INNOVATION_CONDITION - float(w.min()), self.settings.measurement_std_m ** 2 * 1e-6)
        self.log.add("regularisation", f"innovation covariance near-singular (eigenvalues {w.min():.3g}.."
                                       f"{top:.3g} m²); R inflated by {load:.3g} m²")
        S = S + np.eye(len(S)) * load
        return scipy.linalg.cho_factor(S, lower=True, check_finite=False), load

    def _keep_spd(self) -> bool:
        """Symmetrise P, project it onto the SPD matrices if needed, reset a non-finite state; True if repaired."""
        P = 0.5 * (self.P + self.P.T)
        repaired = False
        try:
            if not np.all(np.isfinite(P)):
                raise np.linalg.LinAlgError("non-finite P")
            np.linalg.cholesky(P)
            self.P = P
        except np.linalg.LinAlgError as exc:
            self.P = self._nearest_spd(P)
            self.log.add("repair", f"P not positive definite ({exc}); projected onto SPD matrices")
            repaired = True
        if not np.all(np.isfinite(self.x)):
            self.x, self.P = self._initial_state()
            self.log.add("repair", "non-finite state reset to the initial estimate")
            repaired = True
        return repaired

    def state(self) -> tuple[np.ndarray, np.ndarray]:
        """Copies of the filter's state x and covariance P (for :meth:`set_state`)."""
        return self.x.copy(), self.P.copy()

    def set_state(self, x: np.ndarray, P: np.ndarray) -> None:
        """Return the filter to a state saved by :meth:`state`."""
        self.x = np.array(x, float)
        self.P = np.array(P, float)
