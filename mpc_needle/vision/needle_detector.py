"""The needle's centreline and tip in one grey image, to a fraction of a pixel.

The needle is a thin dark bar, about 3 px wide at 0.25 mm per pixel, running along the image columns (the
insertion axis is the image's u axis).  In each column of the searched region the detector takes the
intensity profile across the needle (along v), subtracts the local background (the profile's median) and
smooths it with a Gaussian of the bar's width: a matched filter.  The peak of that filtered dip, refined by a
parabola through its three samples, is the column's centre.  The centres, outliers trimmed and smoothed
along the columns, are the centreline; the tip is where the dip along that centreline falls to half the shaft's, the
middle of the blurred end of the bar.

Search regions (:class:`SearchBand`) come from the model's prediction: a band around the predicted
centreline, as wide as its uncertainty.  Without one, :func:`detect_full_frame` searches every column with a
morphological black-hat, and fits the centreline robustly.  No ground truth enters either.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import cv2
import numpy as np
from scipy.ndimage import gaussian_filter1d, median_filter

from ..errors import ParameterError, check_range
from .smoothing import savgol_smooth

__all__ = ["DetectorSettings", "SearchBand", "Detection", "detect_in_band", "detect_full_frame"]


@dataclass(frozen=True)
class DetectorSettings:
    """Thresholds of the detector.

    Attributes
    ----------
    min_dip_grey : float
        Smallest filtered dip (background minus needle, grey levels) that counts as the needle.
    filter_sigma_px : float
        Width of the matched filter across the needle, px.
    max_residual_px : float
        Columns farther than this from the fitted centreline are outliers, px.
    min_columns : int
        Fewest inlier columns for a detection.
    max_gap_px : int
        Longest run of columns without the needle inside the detected needle (an occlusion), px.
    """

    min_dip_grey: float = 30.0
    filter_sigma_px: float = 1.2
    max_residual_px: float = 1.5
    min_columns: int = 12
    max_gap_px: int = 60

    def __post_init__(self) -> None:
        src = "detector"
        check_range("min_dip_grey", self.min_dip_grey, 1.0, 200.0, src)
        check_range("filter_sigma_px", self.filter_sigma_px, 0.3, 5.0, src, unit="px")
        check_range("max_residual_px", self.max_residual_px, 0.2, 20.0, src, unit="px")
        check_range("min_columns", self.min_columns, 3, 10000, src, integer=True)
        check_range("max_gap_px", self.max_gap_px, 0, 10000, src, unit="px", integer=True)


@dataclass(frozen=True, eq=False)
class SearchBand:
    """Where to look in one image: around a predicted centreline v(u), ± a half width per column.

    Attributes
    ----------
    u_px, v_px : ndarray, shape (m,)
        The predicted centreline (u increasing), px.
    half_width_px : ndarray, shape (m,)
        Half height of the band around it, px.
    """

    u_px: np.ndarray
    v_px: np.ndarray
    half_width_px: np.ndarray

    def __post_init__(self) -> None:
        u, v, h = (np.asarray(a, float).ravel() for a in (self.u_px, self.v_px, self.half_width_px))
        finite = np.all(np.isfinite(u)) and np.all(np.isfinite(v)) and np.all(np.isfinite(h))
        if not (len(u) == len(v) == len(h) >= 2) or not finite:
            raise ParameterError("search band", (len(u), len(v), len(h)),
                                 "finite u, v, half widths of one length >= 2 (px)", "detector")
        if np.any(np.diff(u) <= 0):
            raise ParameterError("u_px", "not increasing", "increasing columns", "detector")
        object.__setattr__(self, "u_px", u)
        object.__setattr__(self, "v_px", v)
        object.__setattr__(self, "half_width_px", np.maximum(h, 0.0))

    def area_px(self, width: int, height: int) -> int:
        """Pixels the band covers in an image of ``width`` x ``height``."""
        cols = np.arange(max(0, math.ceil(self.u_px[0])), min(width, math.floor(self.u_px[-1]) + 1))
        half = np.interp(cols, self.u_px, self.half_width_px)
        return int(np.sum(np.minimum(2 * np.ceil(half) + 1, height)))

    def contains(self, u_px: np.ndarray, v_px: np.ndarray) -> np.ndarray:
        """Whether the pixels (u, v) lie inside the band."""
        u, v = np.asarray(u_px, float), np.asarray(v_px, float)
        inside_u = (u >= self.u_px[0]) & (u <= self.u_px[-1])
        return inside_u & (np.abs(v - np.interp(u, self.u_px, self.v_px)) <= np.interp(u, self.u_px,
                                                                                      self.half_width_px))


@dataclass(frozen=True, eq=False)
class Detection:
    """The needle found in one image.

    Attributes
    ----------
    u_px, v_px : ndarray, shape (n,)
        The smoothed centreline at every column from the needle's first detected column to its last,
        px (u increasing by 1).
    tip_px : ndarray, shape (2,)
        The tip (u, v), px.
    residual_px : float
        RMS distance of the inlier columns' centres from the smoothed centreline, px.
    columns : int
        Inlier columns.
    searched_px : int
        Pixels examined.
    full_frame : bool
        Found by the full-frame search.
    """

    u_px: np.ndarray
    v_px: np.ndarray
    tip_px: np.ndarray
    residual_px: float
    columns: int
    searched_px: int
    full_frame: bool

    def __post_init__(self) -> None:
        # the lines the centreline is extrapolated along beyond its ends (least squares over END_FIT_PX columns)
        n = min(END_FIT_PX, len(self.u_px))
        object.__setattr__(self, "_ends", tuple(_line(self.u_px[sl], self.v_px[sl])
                                                for sl in (slice(0, n), slice(len(self.u_px) - n, None))))

    def v_at(self, u_px: np.ndarray) -> np.ndarray:
        """The centreline's row at columns ``u_px``; beyond its ends, the line through its first or last
        :data:`END_FIT_PX` columns."""
        u = np.asarray(u_px, float)
        v = np.interp(u, self.u_px, self.v_px)
        (u0, v0, k0), (u1, v1, k1) = self._ends
        v = np.where(u < self.u_px[0], v0 + k0 * (u - u0), v)
        return np.where(u > self.u_px[-1], v1 + k1 * (u - u1), v)

    def centreline(self, step_px: float = 1.0, extend_px: float = 0.0) -> np.ndarray:
        """Pixels (n, 2) along the centreline from its start to the tip, every ``step_px`` columns; with
        ``extend_px`` more columns on either side."""
        u = np.arange(self.u_px[0] - extend_px, self.tip_px[0] + extend_px, step_px)
        u = np.append(u, self.tip_px[0] + extend_px)
        return np.column_stack([u, self.v_at(u)])


def _line(u: np.ndarray, v: np.ndarray) -> tuple[float, float, float]:
    """Least-squares line through (u, v): (mean u, mean v, slope)."""
    um, vm = float(u.sum()) / len(u), float(v.sum()) / len(v)
    du = u - um
    den = float(du @ du)
    return um, vm, float(du @ (v - vm)) / den if den > 0 else 0.0


#: Columns of each end the centreline is extrapolated from, px.
END_FIT_PX = 20
#: Window of the centreline's smoothing (Savitzky-Golay, quadratic), px.
SMOOTH_PX = 21


def _centreline(u: np.ndarray, v: np.ndarray, s: DetectorSettings, robust: bool):
    """The smoothed centreline (u every column, v), the inlier mask of the raw centres and their RMS
    residual, or None.

    With ``robust`` (no search region), a quadratic with a generous bound first rejects peaks off the
    needle, and the median test below runs twice; then centres farther than
    ``max_residual_px`` from their running median are outliers; the inliers, interpolated over gaps onto every
    column, are smoothed by a quadratic Savitzky-Golay filter."""
    if len(u) < s.min_columns:
        return None
    x = (u - 0.5 * (u[0] + u[-1])) / 100.0
    keep = np.ones(len(u), bool)
    for _ in range(3 if robust else 0):
        if keep.sum() < s.min_columns:
            return None
        r = np.abs(v - np.polyval(np.polyfit(x[keep], v[keep], 2), x))
        keep = r <= max(3.0 * s.max_residual_px, 4.0 * np.median(r[keep]) + 1.0)
    for _ in range(2 if robust else 1):
        if keep.sum() < s.min_columns:
            return None
        idx = np.flatnonzero(keep)
        med = median_filter(v[idx], size=9, mode="nearest")
        keep[idx[np.abs(v[idx] - med) > s.max_residual_px]] = False
    if keep.sum() < s.min_columns:
        return None
    uk, vk = u[keep], v[keep]
    grid = np.arange(uk[0], uk[-1] + 1.0)
    vg = np.interp(grid, uk, vk)
    if len(grid) >= SMOOTH_PX:
        vg = savgol_smooth(vg, SMOOTH_PX, 2)
    resid = float(np.sqrt(np.mean((vk - np.interp(uk, grid, vg)) ** 2)))
    return grid, vg, keep, resid


def _longest_run(cols: np.ndarray, max_gap: int) -> np.ndarray:
    """Mask of the longest chain of columns whose gaps are at most ``max_gap`` (the needle, not stray peaks)."""
    if len(cols) == 0:
        return np.zeros(0, bool)
    breaks = np.flatnonzero(np.diff(cols) > max_gap + 1)
    starts, ends = np.concatenate(([0], breaks + 1)), np.append(breaks + 1, len(cols))
    spans = cols[ends - 1] - cols[starts]
    k = int(np.argmax(spans))
    mask = np.zeros(len(cols), bool)
    mask[starts[k]:ends[k]] = True
    return mask


def _profile_dips(img: np.ndarray, cols: np.ndarray, rows: np.ndarray, sigma: float):
    """Filtered dips (rows x cols) of the windows ``rows`` (2W+1, n) in ``cols``; rows outside the image -inf."""
    h = img.shape[0]
    win = img[np.clip(rows, 0, h - 1), cols[None, :]].astype(np.float32)
    # the background: the mean of the window's three outer rows on either side, clear of the ~3 px needle
    bg = (win[:3].sum(axis=0) + win[-3:].sum(axis=0)) / 6.0
    dip = gaussian_filter1d(bg[None, :] - win, sigma, axis=0, mode="nearest")
    return np.where((rows >= 0) & (rows < h), dip, -np.inf)


def _peaks(dip: np.ndarray, rows: np.ndarray):
    """Per column: the filtered dip's peak value and its sub-pixel row (parabola through three samples)."""
    n = dip.shape[1]
    m = np.argmax(dip, axis=0)
    j = np.arange(n)
    peak = dip[m, j]
    lo, hi = np.clip(m - 1, 0, dip.shape[0] - 1), np.clip(m + 1, 0, dip.shape[0] - 1)
    a, b = dip[lo, j], dip[hi, j]
    with np.errstate(invalid="ignore", divide="ignore"):
        den = a - 2 * peak + b
        off = np.where(np.isfinite(a) & np.isfinite(b) & (den < 0), 0.5 * (a - b) / den, 0.0)
    return peak, rows[m, j] + np.clip(off, -0.5, 0.5)


def _tip(img: np.ndarray, line: Detection, u_end: float) -> float:
    """The column where the dip along the centreline falls to half the shaft's, searched from the last
    inlier column forward (up to ``u_end``)."""
    h, w = img.shape
    u_last = float(line.u_px[-1])
    u = np.arange(u_last - 40.0, min(u_end, w - 2.0), 0.25)
    v = line.v_at(u)
    ok = (u >= 1) & (v >= 6) & (v <= h - 7)
    u, v = u[ok], v[ok]
    if len(u) < 8:
        return u_last
    # sample a float crop around the end of the needle: the centreline and 6 px either side of it
    r0, r1 = int(v.min()) - 7, int(v.max()) + 9
    c0, c1 = int(u[0]), int(u[-1]) + 2
    f = img[r0:r1, c0:c1].astype(np.float32)
    uu = (u - c0).astype(np.float32)[None, :]
    vv = (v - r0).astype(np.float32)[None, :]
    centre = cv2.remap(f, uu, vv, cv2.INTER_LINEAR)[0]
    side = 0.5 * (cv2.remap(f, uu, vv - 6, cv2.INTER_LINEAR)[0] + cv2.remap(f, uu, vv + 6, cv2.INTER_LINEAR)[0])
    dip = gaussian_filter1d(side - centre, 2.0)
    behind = dip[u <= u_last]
    shaft = float(np.partition(behind, len(behind) // 2)[len(behind) // 2])  # its median (the upper one)
    if shaft <= 0:
        return u_last
    below = np.flatnonzero((dip < 0.5 * shaft) & (u > u_last - 4.0))
    if len(below) == 0:
        return float(u[-1])
    k = below[0]
    if k == 0:
        return u_last
    # linear interpolation of the half-dip crossing between samples k-1 and k
    t = (dip[k - 1] - 0.5 * shaft) / (dip[k - 1] - dip[k])
    return float(u[k - 1] + t * (u[k] - u[k - 1]))


def _detection(img, cols, centres, ok, searched, full_frame, s: DetectorSettings, u_end) -> Detection | None:
    cols, centres = cols[ok].astype(float), centres[ok]
    run = _longest_run(cols, s.max_gap_px)
    fit = _centreline(cols[run], centres[run], s, robust=full_frame)
    if fit is None:
        return None
    grid, vg, keep, resid = fit
    line = Detection(grid, vg, np.zeros(2), resid, int(keep.sum()), int(searched), full_frame)
    u_tip = _tip(img, line, u_end)  # the tip, once the centreline is known
    return replace(line, tip_px=np.array([u_tip, float(line.v_at(np.array([u_tip]))[0])]))


def _check_image(img: np.ndarray) -> np.ndarray:
    a = np.asarray(img)
    if a.ndim != 2 or a.dtype != np.uint8:
        raise ParameterError("image", f"{a.dtype} {a.shape}", "an 8-bit grey image (h, w)", "detector")
    return a


def detect_in_band(image: np.ndarray, band: SearchBand, settings: DetectorSettings | None = None) -> Detection | None:
    """The needle inside ``band`` of ``image``, or None if it is not there.

    The band is resampled into a strip, one column per image column and one row per pixel across the predicted
    centreline (``cv2.remap``, bilinear), so the work is proportional to the band, not the image."""
    s = settings or DetectorSettings()
    img = _check_image(image)
    h, w = img.shape
    cols = np.arange(max(0, math.ceil(band.u_px[0])), min(w, math.floor(band.u_px[-1]) + 1))
    if len(cols) < s.min_columns:
        return None
    vc = np.interp(cols, band.u_px, band.v_px)
    half = np.interp(cols, band.u_px, band.half_width_px)
    W = int(math.ceil(half.max())) + 4  # the strip reaches 4 px beyond the band for the background
    offs = np.arange(-W, W + 1, dtype=np.float32)
    # a float crop holding the strip, then the strip itself
    r0, r1 = max(0, int(vc.min()) - W - 1), min(h, int(vc.max()) + W + 3)
    c0, c1 = int(cols[0]), int(cols[-1]) + 1
    crop = img[r0:r1, c0:c1].astype(np.float32)
    map_x = np.broadcast_to((cols - c0).astype(np.float32)[None, :], (len(offs), len(cols)))
    map_y = (vc - r0).astype(np.float32)[None, :] + offs[:, None]
    strip = cv2.remap(crop, np.ascontiguousarray(map_x), map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    bg = (strip[:3].sum(axis=0) + strip[-3:].sum(axis=0)) / 6.0
    k = 2 * int(math.ceil(3 * s.filter_sigma_px)) + 1
    dip = bg[None, :] - cv2.GaussianBlur(strip, (1, k), 0, sigmaY=s.filter_sigma_px, borderType=cv2.BORDER_REPLICATE)
    valid = (np.abs(offs)[:, None] <= half[None, :] + 0.5)
    dip = np.where(valid, dip, -np.inf)
    peak, row = _peaks(dip, np.broadcast_to(offs[:, None], dip.shape))
    return _detection(img, cols, vc + row, peak >= s.min_dip_grey, int(valid.sum()), False, s, band.u_px[-1])


def detect_full_frame(image: np.ndarray, settings: DetectorSettings | None = None) -> Detection | None:
    """The needle anywhere in ``image`` (no prediction), or None."""
    s = settings or DetectorSettings()
    img = _check_image(image)
    h, w = img.shape
    hat = cv2.morphologyEx(img, cv2.MORPH_BLACKHAT, cv2.getStructuringElement(cv2.MORPH_RECT, (1, 15)))
    hat = cv2.GaussianBlur(hat, (1, 5), 0, sigmaY=s.filter_sigma_px)  # across the needle only
    m = np.argmax(hat, axis=0)
    cols = np.arange(w)
    peak = hat[m, cols].astype(float)
    ok = peak >= 0.6 * s.min_dip_grey
    # sub-pixel rows from the image itself, in a window around each column's peak
    rows = m[None, :] + np.arange(-6, 7)[:, None]
    dip = _profile_dips(img, cols, rows, s.filter_sigma_px)
    dpk, centre = _peaks(dip, rows)
    ok &= dpk >= s.min_dip_grey
    return _detection(img, cols, centre, ok, h * w, True, s, float(w - 1))
