"""Savitzky-Golay smoothing with its coefficients computed once (the edges fitted too, as ``mode="interp"``).

``scipy.signal.savgol_filter(..., mode="interp")`` fits a polynomial to each edge window by least squares on
every call; here those fits are fixed linear maps of the window (``scipy.signal.savgol_coeffs`` with ``pos``),
computed once per (window, order), so a call is two small matrix products and a correlation.  The results are
the same to round-off.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
from scipy.ndimage import correlate1d
from scipy.signal import savgol_coeffs

__all__ = ["savgol_smooth"]


@lru_cache(maxsize=16)
def _coefficients(window: int, order: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    half = window // 2
    centre = savgol_coeffs(window, order, use="dot")
    left = np.array([savgol_coeffs(window, order, pos=i, use="dot") for i in range(half)])
    right = np.array([savgol_coeffs(window, order, pos=window - half + i, use="dot") for i in range(half)])
    return centre, left, right


def savgol_smooth(y: np.ndarray, window: int, order: int) -> np.ndarray:
    """Smooth ``y`` along its first axis with a Savitzky-Golay filter (odd ``window`` <= len(y))."""
    y = np.asarray(y, float)
    if window % 2 == 0 or window > len(y) or order >= window:
        raise ValueError(f"savgol_smooth: an odd window <= {len(y)} samples above the order {order} is needed")
    centre, left, right = _coefficients(window, order)
    half = window // 2
    out = correlate1d(y, centre, axis=0, mode="nearest")
    out[:half] = left @ y[:window]
    out[len(y) - half:] = right @ y[len(y) - window:]
    return out
