"""One factory for the estimation side of every experiment: the estimator's model, its UKF, its updater.

Tracking, targeting and soak runs all estimate with the same construction:

* the model (:func:`estimator_model`) is the phantom's needle in the
  phantom's tissue file, with the estimator's own K_T and resolution (it never
  knows the plant's drawn K_T or its finer discretisation);
* the UKF (:func:`make_estimator`) has σ_w² per step from the imaging rate
  (:func:`~mpc_needle.estimation.settings.process_variance_for`, unless given)
  and σ_n from the tracker's stated noise;
* the :class:`~mpc_needle.estimation.model_updater.ModelUpdater` joins them
  (:func:`make_updater`).
"""

from __future__ import annotations

from ..model.codegen.build import ModelFunctions
from ..model.needle_model import NeedleModel
from ..model.params import Discretisation, NeedleParams, TissueParams, load_tissue
from .model_updater import ModelUpdater
from .settings import EstimatorSettings, process_variance_for
from .ukf import TissueMotionEstimator

__all__ = ["estimator_tissue", "estimator_model", "make_estimator", "make_updater"]


def estimator_tissue(name: str, stiffness_n_per_m2: float) -> TissueParams:
    """The estimator model's tissue: a single-layer file gets ``stiffness_n_per_m2`` (N/m², paper: 3202);
    a layered one keeps its nominal layers."""
    tissue = load_tissue(name)
    return tissue.with_stiffness(stiffness_n_per_m2) if len(tissue.layers) == 1 else tissue


def estimator_model(needle: NeedleParams, tissue: str, bevel_direction: str, stiffness_n_per_m2: float,
                    discretisation: Discretisation, functions: ModelFunctions | None = None) -> NeedleModel:
    """The estimator's model of an experiment.

    Parameters
    ----------
    needle : NeedleParams
        The phantom's needle.
    tissue : str
        The phantom's tissue file (see :func:`estimator_tissue`).
    bevel_direction : str
        The needle's bevel side at the start ("+x", "-x", "+y", "-y").
    stiffness_n_per_m2 : float
        The estimator's K_T, N/m².
    discretisation : Discretisation
        The estimator's resolution.
    functions : ModelFunctions, optional
        Generated functions of that resolution (loaded if omitted).
    """
    return NeedleModel(needle, estimator_tissue(tissue, stiffness_n_per_m2), discretisation,
                       bevel_direction=bevel_direction, functions=functions)


def make_estimator(model: NeedleModel, motion_model: str, rate_hz: float, measurement_std_m: float,
                   process_variance_m2: float | None = None) -> TissueMotionEstimator:
    """The UKF of an experiment, stepping at the imaging rate ``rate_hz`` (Hz).

    ``process_variance_m2`` is σ_w² per step (m²; default: :func:`process_variance_for` the rate) and
    ``measurement_std_m`` σ_n per coordinate (m).
    """
    variance = process_variance_for(rate_hz) if process_variance_m2 is None else process_variance_m2
    settings = EstimatorSettings(motion_model=motion_model, process_variance_m2=variance,
                                 measurement_std_m=measurement_std_m)
    return TissueMotionEstimator(model, settings, dt=1.0 / rate_hz)


def make_updater(model: NeedleModel, *, ukf: bool, correct_cut_end: bool = False, motion_model: str = "random-walk",
                 rate_hz: float = 30.0, measurement_std_m: float = 2.5e-4, process_variance_m2: float | None = None,
                 max_delay_s: float = 0.5) -> ModelUpdater:
    """The :class:`ModelUpdater` of an experiment: with the UKF of :func:`make_estimator` if ``ukf``, the
    paper's cut-end correction if ``correct_cut_end``; the UKF's first prediction spans one image period."""
    est = make_estimator(model, motion_model, rate_hz, measurement_std_m, process_variance_m2) if ukf else None
    return ModelUpdater(model, est, correct_cut_end=correct_cut_end, max_delay_s=max_delay_s,
                        first_dt_s=1.0 / rate_hz)
