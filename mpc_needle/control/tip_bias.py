"""Visual feedback of the tip: a low-pass estimate of the measured-minus-model tip offset.

Paper eq. 14 takes the desired tip velocity from visual feedback: toward the
target from the *measured* tip.  Aiming the model tip at ``target - bias`` is
that law between image frames too (the model's prediction corrected by the
last measurements), in every configuration: the UKF, where it runs, changes
only the model (its Jacobian and predictions).

The model tip and the measured tip differ by what the model gets wrong (the
plant's K_T, its discretisation, the tissue motion the filter has not caught
yet).  The controllers aim the model tip at ``target - bias`` so that the
*measured* tip reaches the target.  The bias is a first-order low-pass, with
time constant ``time_constant_s``, of measured minus model tip at each image
frame, once the needle is ``min_inserted_m`` deep (before that the tip is
barely in the tissue and the offset is mostly noise).
"""

from __future__ import annotations

import math

import numpy as np

from ..errors import check_range

__all__ = ["TipBias"]


class TipBias:
    """Low-pass of measured minus model tip, m (world).

    Parameters
    ----------
    time_constant_s : float
        Time constant of the low-pass, s; 0 disables it (the bias stays zero).
    image_period_s : float
        Time between image frames, s (one low-pass step per frame).
    min_inserted_m : float
        The bias is updated only when the model's inserted length exceeds this, m.
    """

    def __init__(self, time_constant_s: float, image_period_s: float, min_inserted_m: float = 0.01) -> None:
        check_range("tip_bias_time_s", time_constant_s, 0.0, 100.0, "tip bias", unit="s")
        check_range("image_period_s", image_period_s, 0.0, 1e3, "tip bias", unit="s", low_open=True)
        self.time_constant_s = float(time_constant_s)
        self.image_period_s = float(image_period_s)
        self.min_inserted_m = float(min_inserted_m)
        self.bias_m = np.zeros(3)

    def step(self, measured_tip_m: np.ndarray, model_tip_m: np.ndarray, inserted_length_m: float) -> np.ndarray:
        """One image frame: move the bias toward measured minus model tip (m); returns the bias, m."""
        if self.time_constant_s > 0 and inserted_length_m > self.min_inserted_m:
            a = 1.0 - math.exp(-self.image_period_s / self.time_constant_s)
            self.bias_m += a * (measured_tip_m - model_tip_m - self.bias_m)
        return self.bias_m
