"""Where the image tracker searches: the estimator's predicted needle, with its uncertainty."""

from __future__ import annotations

import numpy as np

from ..estimation.factory import estimator_model, make_updater
from ..estimation.model_updater import ModelUpdater
from ..model.codegen.build import ModelFunctions
from ..model.params import load_needle

__all__ = ["predicted_needle", "tracker_guide", "PREDICTION_ABOVE_SURFACE_M", "PREDICTION_STEP_M"]

#: Above the surface, the predicted needle given to the image tracker reaches this far, m (the entry point
#: needs a stretch of shaft outside the tissue).
PREDICTION_ABOVE_SURFACE_M = 0.01
#: Arc-length step of that prediction, m.
PREDICTION_STEP_M = 2e-3


def predicted_needle(updater: ModelUpdater, t_s: float, prior: bool = False) -> tuple[np.ndarray, np.ndarray] | None:
    """The updater's predicted needle at ``t_s`` (s): points from 1 cm above the surface to the tip, every 2 mm,
    and their covariances (the UKF's, propagated to the points and predicted to ``t_s``); None without a UKF, or
    before its first frame unless ``prior`` (then the model's needle with the UKF's prior covariance: an
    ultrasound detector has no easy first frame to start from).  Without a prediction the tracker searches the
    whole images."""
    est, model = updater.estimator, updater.model
    if est is None or (updater.last_frame_s is None and not prior):
        return None
    L = model.needle.length_m
    start = max(0.0, L - model.state.inserted_length_m - PREDICTION_ABOVE_SURFACE_M)
    arcs = np.append(np.arange(start, L, PREDICTION_STEP_M), L)
    last = updater.last_frame_s
    return est.point_distribution(arcs, ahead_s=0.0 if last is None else max(0.0, t_s - last))


def tracker_guide(s, functions: ModelFunctions | None) -> ModelUpdater:
    """The image tracker's own model in the tracking experiment and its replays: the estimator's discretisation
    with a UKF and the cut-end correction (case 5) at the frame rate (the volume rate under ultrasound), fed by the
    tracker's frames; it predicts
    where to search.  ``s``: the :class:`~mpc_needle.experiments.tracking_settings.TrackingSettings`."""
    needle = load_needle(s.phantom.needle)
    model = estimator_model(needle, s.phantom.tissue, s.phantom.bevel_direction, s.model_stiffness_n_per_m2,
                            s.discretisation, functions)
    # its filter runs at the rate of the frames it is given: every camera frame, or every ultrasound volume
    rate = s.ultrasound.scanner.probe.volume_rate_hz if s.tracker_kind == "ultrasound" else s.frame_rate_hz
    return make_updater(model, ukf=True, correct_cut_end=True, motion_model=s.motion_model, rate_hz=rate,
                        measurement_std_m=s.tracker.noise_std_m, process_variance_m2=s.variance_at(rate),
                        max_delay_s=s.max_delay_s)
