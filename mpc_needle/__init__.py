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
from .estimation.settings import EstimatorSettings
from .model.fit import KtFit, fit_kt
from .model.insertion import InsertionRecord, Step, parse_steps, run_steps
from .model.needle_model import NeedleModel, ShapeState
from .model.params import Discretisation, NeedleParams, TissueLayer, TissueParams, available, load_needle, load_tissue

#: The package version (semantic, 0.x: the API may still change); CHANGELOG.md lists what each one changed.
__version__ = "0.1.0"

#: Exported names whose modules import filterpy, osqp, ruckig or scipy.stats, loaded on first use
#: so that the model alone starts fast: name -> module (below ``mpc_needle``).
_LAZY = {
    "TissueMotionEstimator": "estimation.ukf", "ModelUpdater": "estimation.model_updater",
    "MeasurementTimeline": "estimation.timeline",
    "ReactiveController": "control.reactive", "PredictiveController": "control.predictive",
    "Controller": "control.protocol", "StretchGuard": "control.safety_guard",
    "Phantom": "sim.phantom", "PhantomSettings": "sim.phantom", "StereoTracker": "sim.tracker",
    "CameraFeed": "sim.camera_feed", "Frame": "sim.frames", "TrackingFaults": "sim.faults", "Robot": "sim.robot",
    "load_robot": "model.robot_params", "RobotParams": "model.robot_params",
    "ClosedLoop": "experiments.closed_loop",
    "TrackingSettings": "experiments.tracking_settings", "run_tracking": "experiments.tracking",
    "TrackingResult": "experiments.tracking_result",
    "TargetingSettings": "experiments.targeting_settings", "run_targeting": "experiments.targeting",
    "TargetingResult": "experiments.targeting_result",
    "ComparisonSettings": "experiments.comparison", "run_comparison": "experiments.comparison",
    "ComparisonResult": "experiments.comparison", "SweepResult": "experiments.sweep_results",
}


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(f".{_LAZY[name]}", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")

__all__ = [
    "Discretisation", "EstimatorSettings", "InsertionRecord", "KtFit", "NeedleModel", "NeedleParams",
    "ParameterError", "ShapeState", "Step", "TissueLayer", "TissueParams", "available", "fit_kt", "load_needle",
    "load_tissue", "parse_steps", "run_steps", *sorted(_LAZY), "__version__",
]
