"""The needle's centreline as a polynomial curve along an axis: the model that RANSAC fits to candidate voxels.

In a frame (u, v, w) whose u is along the needle's expected axis, the centreline is v(u), w(u), each a
polynomial of degree ``DEGREE`` (a cubic: a needle pushed sideways by moving tissue bends with a curvature
that changes along it, which a quadratic does not follow to the tip).  The class follows scikit-image's RANSAC
model protocol (:func:`skimage.measure.ransac`): ``from_estimate`` and ``residuals``.
"""

from __future__ import annotations

import numpy as np

__all__ = ["PolynomialCurve"]


class PolynomialCurve:
    """v(u), w(u) = c0 + c1 u + ... + c_d u^d fitted by least squares to points (n, 3) = (u, v, w), in any unit.

    Parameters
    ----------
    coef : ndarray, shape (DEGREE + 1, 2), or None
        Coefficients (rows c0, c1, ...; columns v, w); None for a failed estimate (falsy).
    """

    #: The polynomial's degree; RANSAC's minimal sample is one more point.
    DEGREE = 3

    def __init__(self, coef: np.ndarray | None = None) -> None:
        self.coef = coef

    @staticmethod
    def of_degree(degree: int) -> type[PolynomialCurve]:
        """The model class of another degree (1 to 5)."""
        if degree not in _CLASSES:
            raise ValueError(f"degree: {degree!r} not in 1..5")
        return _CLASSES[degree]

    def __bool__(self) -> bool:
        return self.coef is not None

    @classmethod
    def from_estimate(cls, data: np.ndarray, weights: np.ndarray | None = None) -> PolynomialCurve:
        """The least-squares curve through ``data`` (n, 3), optionally weighted; falsy if ill-posed."""
        data = np.asarray(data, float)
        u = data[:, 0]
        n = cls.DEGREE + 1
        if len(u) < n or np.ptp(u) <= 0.0:
            return cls(None)
        A = np.vander(u, n, increasing=True)
        b = data[:, 1:]
        if weights is not None:
            sw = np.sqrt(np.asarray(weights, float))[:, None]
            A, b = A * sw, b * sw
        coef, _, rank, _ = np.linalg.lstsq(A, b, rcond=None)
        return cls(coef) if rank == n and np.all(np.isfinite(coef)) else cls(None)

    def __call__(self, u: np.ndarray) -> np.ndarray:
        """(v, w) at ``u`` (n,) -> (n, 2)."""
        return np.vander(np.atleast_1d(np.asarray(u, float)), len(self.coef), increasing=True) @ self.coef

    def slope(self, u: np.ndarray) -> np.ndarray:
        """(dv/du, dw/du) at ``u`` (n,) -> (n, 2)."""
        u = np.atleast_1d(np.asarray(u, float))
        n = len(self.coef)
        return np.vander(u, n - 1, increasing=True) @ (self.coef[1:] * np.arange(1, n)[:, None])

    def residuals(self, data: np.ndarray) -> np.ndarray:
        """Distance across the axis from each point of ``data`` (n, 3) to the curve at its u."""
        data = np.asarray(data, float)
        return np.linalg.norm(data[:, 1:] - self(data[:, 0]), axis=1)


_CLASSES = {d: type(f"PolynomialCurve{d}", (PolynomialCurve,), {"DEGREE": d}) for d in range(1, 6)}
