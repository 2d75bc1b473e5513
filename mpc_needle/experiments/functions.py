"""The generated functions of an experiment's two models: the estimator's and the plant's."""

from __future__ import annotations

from ..model.codegen.build import ModelFunctions, load_functions
from ..model.codegen.layout import ShapeLayout
from ..model.params import Discretisation, load_needle

__all__ = ["load_experiment_functions", "layout_for"]


def layout_for(needle: str, discretisation: Discretisation) -> ShapeLayout:
    """The packed layout of a needle (shipped name or path) at a resolution."""
    length = load_needle(needle).length_m
    return ShapeLayout.for_needle(discretisation.segment_count(length), discretisation.order, length,
                                  discretisation.cut_segment_length_m)


def load_experiment_functions(settings) -> tuple[ModelFunctions, ModelFunctions]:
    """Generated functions of the estimator model and of the plant (built once, cached).

    Parameters
    ----------
    settings : TrackingSettings, TargetingSettings or SoakSettings
        Anything with ``discretisation`` (the estimator's) and ``phantom`` (the plant's
        :class:`~mpc_needle.sim.phantom.PhantomSettings`, with its needle and discretisation).

    Returns
    -------
    (ModelFunctions, ModelFunctions)
        Estimator functions, plant functions.
    """
    needle = settings.phantom.needle
    return (load_functions(layout_for(needle, settings.discretisation)),
            load_functions(layout_for(needle, settings.phantom.discretisation)))
