"""mpc_needle: flexible needles in moving soft tissue.

Model of Chevrie, Krupa & Babel (IROS 2016): the needle is a C2 spline
(Euler-Bernoulli beam) in a spring bed pulling it toward the rest cut path.
The energy is written in CasADi; the shape solve and the exact tip Jacobian
run as generated, compiled C code.  SI units throughout.

Typical use::

    import mpc_needle as mn
    model = mn.NeedleModel(mn.load_needle("chiba-22g"), mn.load_tissue("gelatin-phantom"))
    p, R = model.initial_pose()
    state = model.update(p + 0.01 * R[:, 2], R)   # insert 1 cm
    J = model.tip_jacobian()                      # 6x6, base screw -> tip twist
"""

from .errors import ParameterError
from .estimator_settings import EstimatorSettings
from .fit import KtFit, fit_kt
from .insertion import InsertionRecord, Step, parse_steps, run_steps
from .model import NeedleModel, ShapeState
from .params import Discretisation, NeedleParams, TissueLayer, TissueParams, available, load_needle, load_tissue

__version__ = "0.1.0"

#: Exported names whose modules import filterpy/scipy.stats, loaded on first use
#: so that the model alone starts fast.
_LAZY = {"TissueMotionEstimator": "estimator", "TrackingSettings": "tracking", "run_tracking": "tracking",
         "TargetingSettings": "targeting", "run_targeting": "targeting", "Phantom": "phantom",
         "PhantomSettings": "phantom", "StereoTracker": "cameras", "Robot": "robot", "load_robot": "robot",
         "ReactiveController": "reactive_control", "PredictiveController": "predictive_control"}


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

__all__ = [
    "Discretisation", "EstimatorSettings", "InsertionRecord", "KtFit", "NeedleModel", "NeedleParams",
    "ParameterError", "Phantom", "PhantomSettings", "PredictiveController", "ReactiveController", "Robot",
    "ShapeState", "Step", "StereoTracker", "TargetingSettings", "TissueLayer", "TissueMotionEstimator",
    "TissueParams", "TrackingSettings", "available", "fit_kt", "load_needle", "load_robot", "load_tissue", "parse_steps",
    "run_steps", "run_targeting", "run_tracking", "__version__",
]
