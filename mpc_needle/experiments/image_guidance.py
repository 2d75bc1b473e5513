"""Where the image tracker searches: the estimator's predicted needle, with its uncertainty."""

from __future__ import annotations

import numpy as np

from ..estimation.model_updater import ModelUpdater

__all__ = ["predicted_needle", "PREDICTION_ABOVE_SURFACE_M", "PREDICTION_STEP_M"]

#: Above the surface, the predicted needle given to the image tracker reaches this far, m (the entry point
#: needs a stretch of shaft outside the tissue).
PREDICTION_ABOVE_SURFACE_M = 0.01
#: Arc-length step of that prediction, m.
PREDICTION_STEP_M = 2e-3


def predicted_needle(updater: ModelUpdater, t_s: float) -> tuple[np.ndarray, np.ndarray] | None:
    """The updater's predicted needle at ``t_s`` (s): points from 1 cm above the surface to the tip, every 2 mm,
    and their covariances (the UKF's, propagated to the points and predicted to ``t_s``); None without a UKF or
    before its first frame (the tracker then searches the whole images)."""
    est, model = updater.estimator, updater.model
    if est is None or updater.last_frame_s is None:
        return None
    L = model.needle.length_m
    start = max(0.0, L - model.state.inserted_length_m - PREDICTION_ABOVE_SURFACE_M)
    arcs = np.append(np.arange(start, L, PREDICTION_STEP_M), L)
    return est.point_distribution(arcs, ahead_s=max(0.0, t_s - updater.last_frame_s))
