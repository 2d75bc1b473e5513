"""Numeric B-spline basis of the needle spline.

The needle curve is a spline of n polynomial segments of order r with C0, C1
and C2 continuity (paper eqs. 1-2 and the continuity constraints of eq. 8).
Instead of carrying the polynomial coefficients m and the constraints A m = b,
we parameterise the same function space by B-spline control points: a clamped
knot vector on a uniform grid with interior knots of multiplicity r - 2 spans
exactly the piecewise polynomials of degree r that are C2 at the breaks.  The
continuity constraints are then satisfied by construction, and each segment
depends on r + 1 consecutive control points, so every matrix is banded.

Everything here is in the normalised coordinate u = s / h, where s is the arc
length from the needle base (m) and h = L / n the segment length (m).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from scipy.interpolate import PPoly


@dataclass(frozen=True, eq=False)
class SplineBasis:
    """Polynomial form of the B-spline basis on each segment.

    Attributes
    ----------
    segments : int
        Number of segments n.
    order : int
        Polynomial order r.
    size : int
        Number of control points N per coordinate.
    start : ndarray of int, shape (n,)
        Index of the first control point acting on each segment.
    local : ndarray, shape (n, r + 1, r + 1)
        ``local[i] @ C[start[i]:start[i] + r + 1]`` gives the monomial
        coefficients (ascending powers of the local coordinate
        u - i in [0, 1]) of segment i.
    bending : ndarray, shape (N, N)
        Gram matrix of the second derivative, ∫ (d²B/du²)(d²B/du²)ᵀ du over
        all segments.  The bending energy is ``EI / (2 h³) * Cᵀ bending C``.
    """

    segments: int
    order: int
    size: int
    start: np.ndarray
    local: np.ndarray
    bending: np.ndarray

    def monomials(self, u: np.ndarray, derivative: int = 0) -> np.ndarray:
        """Monomial row vectors [1, u, ..., u^r] (or their derivative) at local u in [0, 1]."""
        exponents, coefs = _power_rows(self.order, derivative)
        return coefs * np.asarray(u, dtype=float)[..., None] ** exponents

    def evaluate(self, control: np.ndarray, s: np.ndarray, length_m: float, derivative: int = 0) -> np.ndarray:
        """Evaluate the spline (or a derivative with respect to s) at arc lengths s.

        Parameters
        ----------
        control : ndarray, shape (N, 3)
            Control points, m.
        s : ndarray, shape (k,)
            Arc length from the base, m, in [0, L].
        length_m : float
            Needle length L, m.
        derivative : int
            Order of the derivative with respect to s.

        Returns
        -------
        ndarray, shape (k, 3)
        """
        seg, weights, h = self._weights(s, length_m, derivative)
        idx = self.start[seg][:, None] + _OFFSETS[self.order]  # (k, r+1)
        out = (weights[:, None, :] @ control[idx])[:, 0, :]
        return out / h ** derivative if derivative else out

    def matrix(self, s: np.ndarray, length_m: float, derivative: int = 0) -> np.ndarray:
        """Dense evaluation matrix B, shape (k, N): ``B @ control`` equals :meth:`evaluate`."""
        seg, weights, h = self._weights(np.atleast_1d(s), length_m, derivative)
        B = np.zeros((len(seg), self.size))
        rows = np.arange(len(seg))[:, None]
        B[rows, self.start[seg][:, None] + _OFFSETS[self.order]] = weights
        return B / h ** derivative

    def _weights(self, s: np.ndarray, length_m: float, derivative: int) -> tuple[np.ndarray, np.ndarray, float]:
        h = length_m / self.segments
        x = np.clip(np.asarray(s, dtype=float) / h, 0.0, self.segments)
        seg = np.minimum(x.astype(np.intp), self.segments - 1)  # x >= 0: truncation is the floor
        mono = self.monomials(x - seg, derivative)                  # (k, r+1)
        return seg, (mono[:, None, :] @ self.local[seg])[:, 0, :], h


@lru_cache(maxsize=None)
def _derivative_factors(order: int, derivative: int) -> tuple[tuple[int, float], ...]:
    """(p, p! / (p - d)!) for the powers p >= d of the monomials u^p differentiated d times."""
    return tuple((p, float(math.prod(range(p - derivative + 1, p + 1)))) for p in range(derivative, order + 1))


@lru_cache(maxsize=None)
def _power_rows(order: int, derivative: int) -> tuple[np.ndarray, np.ndarray]:
    """The exponents p - d (0 where p < d) and factors p! / (p - d)! (0 where p < d) of the monomials u^p
    differentiated d times, p = 0..r, as rows (read-only): the monomial row is ``factors * u ** exponents``."""
    exponents = np.zeros(order + 1, dtype=np.intp)
    factors = np.zeros(order + 1)
    for p, coef in _derivative_factors(order, derivative):
        exponents[p], factors[p] = p - derivative, coef
    for arr in (exponents, factors):
        arr.flags.writeable = False
    return exponents, factors


class _Offsets(dict):
    """0..r as a read-only index row, per order r (the control points of a segment after its first)."""

    def __missing__(self, order: int) -> np.ndarray:
        row = np.arange(order + 1)
        row.flags.writeable = False
        self[order] = row
        return row


_OFFSETS = _Offsets()


def knot_vector(segments: int, order: int) -> np.ndarray:
    """Clamped knot vector on 0..n with interior multiplicity r - 2 (C2 splines)."""
    interior = np.repeat(np.arange(1, segments), order - 2)
    return np.r_[np.zeros(order + 1), interior, np.full(order + 1, float(segments))].astype(float)


@lru_cache(maxsize=64)
def spline_basis(segments: int, order: int) -> SplineBasis:
    """Build (and cache) the basis for n segments of order r."""
    t = knot_vector(segments, order)
    size = len(t) - order - 1
    # polynomial pieces of every basis function on every segment
    pieces = np.zeros((size, segments, order + 1))
    for j in range(size):
        c = np.zeros(size)
        c[j] = 1.0
        pp = PPoly.from_spline((t, c, order))
        for i in range(segments):
            k = np.searchsorted(pp.x, i, side="right") - 1
            while pp.x[k + 1] <= i:  # skip zero-length intervals
                k += 1
            pieces[j, i] = pp.c[::-1, k]  # ascending powers of (u - i)
    start = np.zeros(segments, dtype=int)
    local = np.zeros((segments, order + 1, order + 1))
    for i in range(segments):
        active = np.flatnonzero(np.abs(pieces[:, i, :]).max(axis=1) > 1e-14)
        if len(active) != order + 1 or np.any(np.diff(active) != 1):
            raise RuntimeError(f"unexpected B-spline support on segment {i}: {active}")
        start[i] = active[0]
        local[i] = pieces[active, i, :].T
    p = np.arange(order + 1)
    a, b = np.meshgrid(p, p, indexing="ij")
    with np.errstate(divide="ignore", invalid="ignore"):
        q2 = np.where((a >= 2) & (b >= 2), a * (a - 1) * b * (b - 1) / np.maximum(a + b - 3, 1), 0.0)
    bending = np.zeros((size, size))
    for i in range(segments):
        sl = slice(start[i], start[i] + order + 1)
        bending[sl, sl] += local[i].T @ q2 @ local[i]
    for arr in (start, local, bending):
        arr.setflags(write=False)
    return SplineBasis(segments, order, size, start, local, bending)
