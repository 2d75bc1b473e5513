"""Identification of the tissue stiffness K_T from a measured insertion.

As in the paper (Section III-A), K_T is fitted per insertion so that the
model's tip deflection versus depth matches the measured one, by nonlinear
least squares (scipy) on log K_T.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from ..errors import ParameterError
from .codegen.build import ModelFunctions
from .insertion import Step, parse_steps, run_steps
from .needle_model import NeedleModel
from .params import Discretisation, NeedleParams, TissueParams

#: Search range for K_T, N/m².
KT_BOUNDS = (1.0, 1.0e6)


@dataclass(frozen=True)
class KtFit:
    """Result of :func:`fit_kt`.

    Attributes
    ----------
    kt_n_per_m2 : float
        Fitted K_T, N/m².
    kt_std_n_per_m2 : float
        Standard error from the Gauss-Newton approximation, N/m².
    rms_residual_m : float
        RMS of the deflection residuals at the optimum, m.
    evaluations : int
        Number of simulated insertions.
    """

    kt_n_per_m2: float
    kt_std_n_per_m2: float
    rms_residual_m: float
    evaluations: int


def simulate_deflection(needle: NeedleParams, tissue: TissueParams, steps: tuple[Step, ...] | str,
                        discretisation: Discretisation | None = None, *, bevel_direction: str = "+y",
                        functions: ModelFunctions | None = None,
                        backend: str = "auto") -> tuple[np.ndarray, np.ndarray]:
    """Depth (m) and tip deflection (m) samples of a simulated insertion."""
    model = NeedleModel(needle, tissue, discretisation, bevel_direction=bevel_direction, functions=functions,
                        backend=backend)
    rec = run_steps(model, steps)
    return rec.depth_m, rec.tip_deflection_m


def fit_kt(depth_m: np.ndarray, deflection_m: np.ndarray, needle: NeedleParams, steps: tuple[Step, ...] | str,
           discretisation: Discretisation | None = None, *, bevel_direction: str = "+y", initial_kt: float = 3000.0,
           base_tissue: TissueParams | None = None, backend: str = "auto") -> KtFit:
    """Fit K_T (N/m²) to measured tip deflection versus depth.

    Parameters
    ----------
    depth_m, deflection_m : array_like
        Measured tip depth below the surface and tip distance from the initial
        needle axis, m.  Depths must increase (one insertion pass).
    needle : NeedleParams
    steps : str or tuple of Step
        Base motion of the insertion (same language as ``mpc-needle shape``).
    base_tissue : TissueParams, optional
        Layered tissue whose K_T values are all replaced by the fitted value.
    """
    depth = np.asarray(depth_m, float)
    defl = np.asarray(deflection_m, float)
    if depth.ndim != 1 or depth.shape != defl.shape or len(depth) < 2:
        raise ParameterError("data", f"{depth.shape} vs {defl.shape}", "two equal-length 1-D arrays, >= 2 samples")
    if not (np.all(np.isfinite(depth)) and np.all(np.isfinite(defl))):
        raise ParameterError("data", "non-finite values", "finite depth_m and deflection_m")
    if np.any(np.diff(depth) <= 0):
        raise ParameterError("depth_m", "not increasing", "strictly increasing depths (m)")
    if not KT_BOUNDS[0] < initial_kt < KT_BOUNDS[1]:
        raise ParameterError("initial_kt", initial_kt, f"{KT_BOUNDS[0]} < K_T < {KT_BOUNDS[1]} N/m²")
    steps = parse_steps(steps) if isinstance(steps, str) else steps
    base = base_tissue or TissueParams.uniform(initial_kt, "fit")
    first = NeedleModel(needle, base, discretisation, bevel_direction=bevel_direction, backend=backend)
    functions = first.functions
    count = [0]

    def residual(x: np.ndarray) -> np.ndarray:
        count[0] += 1
        d, w = simulate_deflection(needle, base.with_stiffness(math.exp(x[0])), steps, discretisation,
                                   bevel_direction=bevel_direction, functions=functions)
        order = np.argsort(d, kind="stable")
        if depth[-1] > d[order][-1] + 1e-9 or depth[0] < d[order][0] - 1e-9:
            raise ParameterError("depth_m", f"[{depth[0]:.4g}, {depth[-1]:.4g}]",
                                 f"within the simulated depths [{d[order][0]:.4g}, {d[order][-1]:.4g}] m of the steps")
        return np.interp(depth, d[order], w[order]) - defl

    res = least_squares(residual, [math.log(initial_kt)], bounds=np.log(KT_BOUNDS), x_scale=1.0,
                        diff_step=1e-3, xtol=1e-10, ftol=1e-12)
    kt = math.exp(res.x[0])
    dof = max(len(depth) - 1, 1)
    s2 = float(res.fun @ res.fun) / dof
    jtj = float(res.jac[:, 0] @ res.jac[:, 0])
    std_log = math.sqrt(s2 / jtj) if jtj > 0 else math.inf
    return KtFit(kt, kt * std_log, math.sqrt(float(np.mean(res.fun ** 2))), count[0])
