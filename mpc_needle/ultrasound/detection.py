"""Needle detection in a 3-D ultrasound volume: Hessian enhancement, a RANSAC curve, the tip where the echo ends.

1. **Search.**  In the model's predicted region (:func:`~mpc_needle.ultrasound.region.search_tube`), or over the
   whole volume (the baseline).
2. **Candidates.**  Voxels brighter by ``candidate_db`` than the median of the searched voxels that echo at all,
   whose Hessian (of the volume smoothed at ``hessian_sigma_vox``, :func:`skimage.feature.hessian_matrix`) is a
   bright line's: its two most negative eigenvalues are large and the third is not (Sato's line measure,
   -λ₂ - |λ₃|, at those voxels only), and the second is not small beside the first (a plate: a bright
   interface).  The strongest ``max_candidates`` are kept.
3. **Curve.**  A polynomial centreline along the expected axis
   (:class:`~mpc_needle.ultrasound.curve_model.PolynomialCurve`): a line if the candidates span less than 8 mm
   along it, a quadratic below 30 mm, else a cubic (a short needle does not set a curvature).  It is fitted by
   :func:`skimage.measure.ransac`, then grown: refitted, ``grow_passes`` times, to the candidates within the
   inlier distance of the last fit, weighted by their line measure (RANSAC's minimal samples fall short of the
   needle's ends).  In a predicted region up to ``hypotheses`` curves are fitted, each to the candidates the
   previous ones left, and the one kept has the most inliers weighted by the prediction's likelihood of its
   distance from the predicted centreline (the spread: the region's radius over 3): a bright interface
   crossing the region may hold more candidates than the needle.  The curve is then moved along the beam to
   the needle's first echo (the reverberations below it pull the fit deeper): the median, along the needle, of
   the shallowest echo peak within 1.5 mm.  Near the tip a quadratic (or a line) is fitted to the last 15 mm of
   inliers.
4. **Tip.**  The echo along the curve (the brightest voxel within 0.5 mm of it), back in linear amplitude (the
   display's dynamic range is the scanner's setting): the tip is where it falls half-way from the needle's
   echo to the tissue's, beyond the deepest inlier.
5. **Covariance.**  Across the needle, the fitted centreline's standard error (the inliers' residual variance,
   the voxels counted once per resolution cell of the point-spread function, through the least-squares
   covariance of the curve); along it, half the width of the tip's edge (from 75 % to 25 % of the way down).
   Both have a floor of a voxel's quantisation, h²/12.

The detected points are reported from the tip back every ``spacing_m``, with their arc lengths from the base
(the tip at s = L), as the camera trackers report them.
"""

from __future__ import annotations

import math
import time
import warnings
from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from skimage.feature import hessian_matrix
from skimage.measure import ransac

from ..errors import ParameterError, check_range
from .curve_model import PolynomialCurve
from .region import SearchTube
from .volume import Volume

__all__ = ["DetectorSettings", "NeedleDetection", "detect_needle"]

#: The tip's own curve is fitted to the inliers this far from the deepest one, mm.
TIP_REACH_MM = 15.0
#: The curve is moved along the beam to the needle's first echo within this distance, mm.
DEPTH_WINDOW_MM = 1.5
#: The echo profile along the curve takes the brightest voxel within this distance of it, mm (the fit's error).
PROFILE_RADIUS_MM = 0.5


@dataclass(frozen=True)
class DetectorSettings:
    """The needle detector.

    Attributes
    ----------
    hessian_sigma_vox : float
        Scale of the Hessian, voxels.
    candidate_db : float
        Candidates are at least this much brighter than the searched voxels' median, dB.
    min_eigen_ratio : float
        A candidate's second eigenvalue must be at least this share of its first (both negative): a bright plate
        (an interface) has a second near zero.  The needle's echo, wider in elevation than in depth, has about
        0.35 at the default point-spread function.
    max_candidates : int
        The strongest candidates kept for the fit.
    residual_m : float
        RANSAC's inlier distance across the curve, m.
    ransac_trials : int
        RANSAC's samples.
    grow_passes : int
        Refits to the candidates near the last fit, after RANSAC.
    hypotheses : int
        Curves fitted in a predicted region, each to the candidates the previous ones left: the one with the
        most inliers times the prediction's likelihood of its distance from the predicted centreline is kept.
    max_angle_deg : float
        A curve more than this far from the expected axis anywhere along it is rejected, deg.
    min_inliers : int
        Fewer inliers: no needle found.
    min_length_m : float
        A detected needle shorter than this is no detection, m.
    spacing_m : float
        Spacing of the reported points along the needle, m.
    dynamic_range_db : float
        The scanner's displayed dynamic range, dB (to read the echo back in amplitude).
    cell_voxels : float
        Voxels per resolution cell of the point-spread function (their errors are not independent).
    """

    hessian_sigma_vox: float = 1.0
    candidate_db: float = 12.0
    min_eigen_ratio: float = 0.15
    max_candidates: int = 600
    residual_m: float = 8e-4
    ransac_trials: int = 60
    grow_passes: int = 3
    hypotheses: int = 3
    max_angle_deg: float = 30.0
    min_inliers: int = 20
    min_length_m: float = 3e-3
    spacing_m: float = 5e-3
    dynamic_range_db: float = 50.0
    cell_voxels: float = 6.0

    def __post_init__(self) -> None:
        src = "ultrasound detector"
        check_range("hessian_sigma_vox", self.hessian_sigma_vox, 0.3, 5.0, src)
        check_range("candidate_db", self.candidate_db, 0.0, 60.0, src, unit="dB")
        check_range("min_eigen_ratio", self.min_eigen_ratio, 0.0, 1.0, src)
        check_range("max_candidates", self.max_candidates, 10, 100000, src, integer=True)
        check_range("residual_m", self.residual_m, 1e-5, 0.01, src, unit="m")
        check_range("ransac_trials", self.ransac_trials, 1, 100000, src, integer=True)
        check_range("grow_passes", self.grow_passes, 0, 20, src, integer=True)
        check_range("hypotheses", self.hypotheses, 1, 10, src, integer=True)
        check_range("max_angle_deg", self.max_angle_deg, 1.0, 89.0, src, unit="deg")
        check_range("min_inliers", self.min_inliers, 3, 100000, src, integer=True)
        check_range("min_length_m", self.min_length_m, 0.0, 0.2, src, unit="m")
        check_range("spacing_m", self.spacing_m, 1e-4, 0.05, src, unit="m")
        check_range("dynamic_range_db", self.dynamic_range_db, 10.0, 100.0, src, unit="dB")
        check_range("cell_voxels", self.cell_voxels, 1.0, 1000.0, src)


@dataclass(frozen=True, eq=False)
class NeedleDetection:
    """What the detector found in one volume.

    Attributes
    ----------
    found : bool
        A needle was found (the arrays below are then filled; else empty).
    tip_m : ndarray, shape (3,)
        The detected tip, world, m (NaN if not found).
    points_m : ndarray, shape (k, 3)
        Detected needle points from the tip back every ``spacing_m``, world, m.
    arc_lengths_m : ndarray, shape (k,)
        Their arc lengths from the base, m (the tip at L).
    covariances_m2 : ndarray, shape (k, 3, 3)
        Their covariances, m².
    inliers : int
        RANSAC's inliers.
    candidates : int
        Candidate voxels given to RANSAC.
    searched_fraction : float
        Share of the volume's voxels searched.
    ms : float
        Detection time, ms.
    """

    found: bool
    tip_m: np.ndarray
    points_m: np.ndarray
    arc_lengths_m: np.ndarray
    covariances_m2: np.ndarray
    inliers: int
    candidates: int
    searched_fraction: float
    ms: float


def _frame(axis: np.ndarray) -> np.ndarray:
    """Rows: the unit axis and two unit vectors across it."""
    a = np.asarray(axis, float)
    if a.shape != (3,) or not np.all(np.isfinite(a)) or not np.linalg.norm(a) > 0:
        raise ParameterError("axis", axis, "a finite non-zero 3-vector", "ultrasound detector")
    a = a / np.linalg.norm(a)
    other = np.array([1.0, 0.0, 0.0]) if abs(a[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    b1 = np.cross(a, other)
    b1 /= np.linalg.norm(b1)
    return np.vstack([a, b1, np.cross(a, b1)])


def detect_needle(volume: Volume, needle_length_m: float, axis, tube: SearchTube | None = None,
                  settings: DetectorSettings | None = None, rng: np.random.Generator | None = None
                  ) -> NeedleDetection:
    """Detect the needle in ``volume``.

    Parameters
    ----------
    volume : Volume
    needle_length_m : float
        L, m: the arc length given to the tip.
    axis : array_like, shape (3,)
        The needle's expected direction, base to tip, world (the predicted needle's, or the robot's insertion
        axis for the whole-volume search).
    tube : SearchTube, optional
        Search there only (None: the whole volume).
    settings : DetectorSettings, optional
    rng : numpy.random.Generator, optional
        RANSAC's samples (seeded by the caller for a reproducible run; default: seed 0).
    """
    s = settings or DetectorSettings()
    check_range("needle_length_m", needle_length_m, 1e-3, 2.0, "ultrasound detector", unit="m")
    t0 = time.perf_counter()
    F = _frame(axis)
    rng = rng if rng is not None else np.random.default_rng(0)
    if tube is None:
        box = (slice(None),) * 3
        crop = volume.data.astype(np.float32)
        mask = None
        fraction = 1.0
    else:
        box = tube.box
        crop = volume.data[box].astype(np.float32)
        mask = tube.mask
        fraction = tube.fraction
    none = lambda n=0, c=0: NeedleDetection(False, np.full(3, np.nan), np.zeros((0, 3)), np.zeros(0),  # noqa: E731
                                            np.zeros((0, 3, 3)), n, c, fraction, 1e3 * (time.perf_counter() - t0))
    searched = crop[mask] if mask is not None else crop.ravel()
    if searched.size < 27:
        return none()
    gray_per_db = 255.0 / s.dynamic_range_db
    echoing = searched[searched > 0]  # black voxels: no echo at all (outside the tissue, no acoustic coupling)
    if echoing.size < 27:
        return none()
    median = float(np.median(echoing))
    bright = crop >= median + s.candidate_db * gray_per_db
    if mask is not None:
        bright &= mask
    if bright.sum() < s.min_inliers:
        return none()
    H = hessian_matrix(crop, sigma=s.hessian_sigma_vox, mode="nearest", use_gaussian_derivatives=False)
    at = np.nonzero(bright)
    h = np.stack([np.stack([H[0][at], H[1][at], H[2][at]], -1), np.stack([H[1][at], H[3][at], H[4][at]], -1),
                  np.stack([H[2][at], H[4][at], H[5][at]], -1)], axis=1)
    lam = np.linalg.eigvalsh(h)  # ascending
    line = -lam[:, 1] - np.abs(lam[:, 2])
    line[lam[:, 1] > s.min_eigen_ratio * lam[:, 0]] = 0.0  # plate-like (an interface): not a line
    keep = np.flatnonzero(line > 0)
    if len(keep) < s.min_inliers:
        return none(0, len(keep))
    if len(keep) > s.max_candidates:
        keep = keep[np.argpartition(line[keep], -s.max_candidates)[-s.max_candidates:]]
    offset = np.array([box[2].start or 0, box[1].start or 0, box[0].start or 0], float)
    ijk = np.column_stack([at[2][keep], at[1][keep], at[0][keep]]).astype(float) + offset
    world = volume.world(ijk)
    ref = world.mean(axis=0)
    uvw = 1e3 * (world - ref) @ F.T  # mm, in the axis frame
    weights = line[keep]
    tan_max = math.tan(math.radians(s.max_angle_deg))
    u_lo, u_hi = uvw[:, 0].min(), uvw[:, 0].max()

    def valid(model: PolynomialCurve, data: np.ndarray) -> bool:
        slopes = model.slope(np.linspace(data[:, 0].min(), data[:, 0].max(), 5))
        return bool(np.all(np.linalg.norm(slopes, axis=1) <= tan_max))

    span = u_hi - u_lo
    curve = PolynomialCurve.of_degree(1 if span < 8.0 else 2 if span < 30.0 else 3)
    min_spread = min(6.0, 0.3 * span)  # mm

    def spread(sample: np.ndarray) -> bool:
        return bool(np.ptp(sample[:, 0]) >= min_spread)  # a sample far enough apart to set a direction

    def fit(use: np.ndarray) -> tuple[PolynomialCurve | None, np.ndarray | None]:
        """RANSAC on the candidates ``use`` (bool), then grown over them: (curve, inliers among all) or None."""
        idx = np.flatnonzero(use)
        if len(idx) < max(s.min_inliers, curve.DEGREE + 1):
            return None, None
        with warnings.catch_warnings():  # RANSAC finding no valid curve is an outcome here, not a warning
            warnings.simplefilter("ignore", UserWarning)
            model, inl_sub = ransac(uvw[idx], curve, min_samples=curve.DEGREE + 1,
                                    residual_threshold=1e3 * s.residual_m, max_trials=s.ransac_trials,
                                    is_data_valid=spread, is_model_valid=valid, rng=rng)
        if inl_sub is None or inl_sub.sum() < s.min_inliers:
            return None, None
        inl = np.zeros(len(uvw), bool)
        inl[idx[inl_sub]] = True
        if model is None:  # RANSAC's refit to all its inliers was not valid: grow from the inliers' own fit
            model = curve.from_estimate(uvw[inl], weights[inl])
            if not model:
                return None, None
        for _ in range(s.grow_passes + 1):
            refit = curve.from_estimate(uvw[inl], weights[inl])
            if not refit or not valid(refit, uvw[inl]):
                break
            model = refit
            grown = use & (model.residuals(uvw) < 1e3 * s.residual_m)
            if grown.sum() < s.min_inliers or np.array_equal(grown, inl):
                break
            inl = grown
        return model, inl

    # hypotheses: the best curve, then the best among the candidates it leaves, ...; with a prediction, the
    # one nearest to it among those with at least HYPOTHESIS_SHARE of the best's inliers (a bright interface
    # or line inside the region can hold more candidates than the needle), else the best
    hypotheses = []
    free = np.ones(len(uvw), bool)
    for _ in range(s.hypotheses if tube is not None else 1):
        model, inl = fit(free)
        if model is None:
            break
        hypotheses.append((model, inl))
        free &= model.residuals(uvw) >= 2e3 * s.residual_m
    if not hypotheses:
        return none(0, len(keep))
    model, inl = hypotheses[0]
    if len(hypotheses) > 1:
        # each hypothesis scored by its inliers times the prediction's likelihood of its distance to the
        # predicted centreline, the prediction's spread taken as the region's radius over k_sigma
        prior = 1e3 * (tube.centre_m - ref) @ F.T  # the predicted centreline, mm, in the axis frame
        order = np.argsort(prior[:, 0])
        spread_mm = max(1e3 * float(np.median(tube.radius_m)) / 3.0, 0.1)

        def score(h) -> float:
            u = uvw[h[1], 0]
            vw = np.column_stack([np.interp(u, prior[order, 0], prior[order, c]) for c in (1, 2)])
            d = float(np.median(np.linalg.norm(h[0](u) - vw, axis=1)))
            return float(h[1].sum()) * math.exp(-0.5 * (d / spread_mm) ** 2)

        model, inl = max(hypotheses, key=score)
    u_in = uvw[inl, 0]
    if np.ptp(u_in) < 1e3 * s.min_length_m:
        return none(int(inl.sum()), len(keep))
    smooth = ndimage.gaussian_filter(crop, 0.7)
    # the needle's surface is its first echo along the beam: the reverberations below it pull the inliers' fit
    # deeper, so the curve is moved along the beam to the first echo peak (the median over the needle)
    beam_uvw = F @ volume.direction[:, 0]
    u_rows = np.arange(u_in.min(), u_in.max() + 1e-9, 1.0)
    offs = np.arange(-DEPTH_WINDOW_MM, DEPTH_WINDOW_MM + 1e-9, 0.1)
    line = np.column_stack([u_rows, model(u_rows)])
    grid = line[:, None, :] + offs[None, :, None] * beam_uvw[None, None, :]  # (rows, offsets, 3) mm
    idx = volume.index(ref + 1e-3 * grid.reshape(-1, 3) @ F) - offset
    # (on the unsmoothed volume: smoothing would merge the first echo with the reverberation 0.7 mm below it)
    prof = ndimage.map_coordinates(crop, [idx[:, 2], idx[:, 1], idx[:, 0]], order=1, mode="nearest")
    prof = prof.reshape(len(u_rows), len(offs))
    above = prof >= 0.5 * (prof.max(axis=1, keepdims=True) + np.median(prof, axis=1, keepdims=True))
    first = np.argmax(above, axis=1)  # the shallowest sample above half-way, then its peak
    peak = np.array([f + int(np.argmax(np.append(np.diff(r[f:]) < 0, True))) for f, r in zip(first, prof)])
    shift = float(np.median(offs[np.minimum(peak, len(offs) - 1)]))
    model = type(model)(model.coef + np.vstack([shift * beam_uvw[1:], np.zeros((len(model.coef) - 1, 2))]))
    uvw_shift = shift * beam_uvw
    # near the tip, a local fit to the last TIP_REACH_MM of inliers follows the needle's end better than the whole
    u_end = float(u_in.max())
    near = inl & (uvw[:, 0] >= u_end - TIP_REACH_MM)
    tip_model = model
    if near.sum() >= max(s.min_inliers // 2, 4) and np.ptp(uvw[near, 0]) >= 4.0:
        local = PolynomialCurve.of_degree(1 if np.ptp(uvw[near, 0]) < 8.0 else 2).from_estimate(
            uvw[near] + uvw_shift, weights[near])
        if local and valid(local, uvw[near]):
            tip_model = local

    def centreline(u: np.ndarray) -> np.ndarray:
        """(v, w) of the detected centreline at ``u`` (mm): the local tip fit over its reach, else the whole."""
        return np.where((u >= u_end - TIP_REACH_MM)[:, None], tip_model(u), model(u))

    # the tip: where the echo near the curve (the brightest within PROFILE_RADIUS_MM of it) falls half-way to
    # the tissue's, beyond the deepest inlier
    step = 0.1  # mm
    u_prof = np.arange(max(u_in.min(), u_end - TIP_REACH_MM), u_end + 4.0, step)
    ring = PROFILE_RADIUS_MM * np.array([[0.0, 0.0]] + [[math.cos(a), math.sin(a)] for a in
                                                         np.linspace(0, 2 * math.pi, 8, endpoint=False)])
    vw = centreline(u_prof)
    samples = np.concatenate([np.column_stack([u_prof, vw + d]) for d in ring])  # (9 n, 3) mm
    idx = volume.index(ref + 1e-3 * samples @ F) - offset
    vals = ndimage.map_coordinates(smooth, [idx[:, 2], idx[:, 1], idx[:, 0]], order=1, mode="nearest")
    vals = vals.reshape(len(ring), -1).max(axis=0)
    amp = 10.0 ** ((vals / gray_per_db - s.dynamic_range_db) / 20.0)
    tissue = 10.0 ** ((median / gray_per_db - s.dynamic_range_db) / 20.0)
    body = u_prof <= u_end - 2.0
    plateau = float(np.median(amp[body])) if body.sum() >= 5 else float(amp.max())
    half = tissue + 0.5 * (plateau - tissue)
    start = max(int(np.searchsorted(u_prof, u_end - 2.0)), 0)
    below = np.flatnonzero(amp[start:] < half)
    if len(below) == 0:
        u_tip = u_prof[-1]
    else:
        n = start + below[0]
        if n == 0:
            u_tip = u_prof[0]
        else:  # linear between the last sample above and the first below
            a0, a1 = amp[n - 1], amp[n]
            u_tip = u_prof[n - 1] + step * (a0 - half) / max(a0 - a1, 1e-12)
    # the edge's width: from 75 % to 25 % of the way down
    hi_l, lo_l = tissue + 0.75 * (plateau - tissue), tissue + 0.25 * (plateau - tissue)
    tail = amp[start:]
    above_hi = np.flatnonzero(tail >= hi_l)
    below_lo = np.flatnonzero(tail < lo_l)
    edge_mm = (u_prof[start + below_lo[0]] - u_prof[start + above_hi[-1]]) if len(above_hi) and len(below_lo) and \
        below_lo[0] > above_hi[-1] else 1.0
    edge_mm = min(max(edge_mm, 0.0), 5.0)
    # the points from the tip back, along the fitted curve
    fine = np.arange(u_in.min(), u_tip + 1e-9, 0.05)[::-1]
    if len(fine) < 2:
        return none(int(inl.sum()), len(keep))
    line_uvw = np.column_stack([fine, centreline(fine)])
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(line_uvw, axis=0), axis=1))])
    marks = np.arange(0.0, arc[-1] + 1e-9, 1e3 * s.spacing_m)
    u_marks = np.interp(marks, arc, fine)
    pts_mm = np.column_stack([u_marks, centreline(u_marks)])
    points = ref + 1e-3 * pts_mm @ F
    # covariances: the curve's least-squares standard error across, the edge's width along
    res = model.residuals(uvw[inl] + uvw_shift)
    n_eff = max(inl.sum() / s.cell_voxels, 4.0)
    n_coef = len(model.coef)
    sigma2 = float(np.sum(res ** 2) / max(inl.sum() - n_coef, 1))
    A = np.vander(u_in, n_coef, increasing=True)
    G = np.linalg.pinv(A.T @ A) * (inl.sum() / n_eff)
    q = np.vander(u_marks, n_coef, increasing=True)
    var_across = sigma2 * np.einsum("ni,ij,nj->n", q, G, q)  # mm², each of v and w
    h2 = (1e3 * float(volume.spacing_m.max())) ** 2 / 12.0
    var_along = (0.5 * edge_mm) ** 2 + h2
    tangent = np.column_stack([np.ones(len(u_marks)), model.slope(u_marks)]) @ F
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    across = np.eye(3)[None] - tangent[:, :, None] * tangent[:, None, :]
    cov = 1e-6 * ((var_across + h2)[:, None, None] * across + var_along * tangent[:, :, None] * tangent[:, None, :])
    arcs = needle_length_m - 1e-3 * marks
    ok = arcs >= 0.0
    return NeedleDetection(True, points[0], points[ok], arcs[ok], cov[ok], int(inl.sum()), len(keep), fraction,
                           1e3 * (time.perf_counter() - t0))
