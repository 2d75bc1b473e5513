"""Settings of the tissue-motion estimator, and the paper's process noise per imaging rate.

No filter code here, so the settings import cheaply.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from ..errors import ParameterError, check_positive, check_range

MOTION_MODELS = ("random-walk", "constant-velocity", "random-walk-3d", "periodic", "harmonic")
#: Paper's process noise σ_w² (m²) per filter step at 30 Hz and at 1 Hz.
PAPER_PROCESS_VARIANCE = {30.0: 1e-8, 1.0: 3e-6}


def process_variance_for(rate_hz: float) -> float:
    """σ_w² (m²) per filter step at an imaging rate (Hz): the paper's values at 30 and 1 Hz, log-interpolated
    between (and extrapolated beyond)."""
    lo, hi = math.log(1.0), math.log(30.0)
    a = (math.log(rate_hz) - lo) / (hi - lo)
    v1, v30 = math.log(PAPER_PROCESS_VARIANCE[1.0]), math.log(PAPER_PROCESS_VARIANCE[30.0])
    return float(math.exp(v1 + a * (v30 - v1)))


@dataclass(frozen=True)
class EstimatorSettings:
    """Settings of :class:`TissueMotionEstimator` (SI units).

    Attributes
    ----------
    motion_model : {"random-walk", "constant-velocity", "random-walk-3d", "periodic", "harmonic"}
        Process model:

        * ``random-walk``: eq. 9 on (x, y);
        * ``constant-velocity``: (x, y, vx, vy) with white acceleration;
        * ``random-walk-3d``: eq. 9 on (x, y, z);
        * ``periodic`` (breathing-like): the translation is a slowly drifting
          centre plus a harmonic oscillation whose angular frequency is part
          of the state, (cx, cy, ux, uy, wx, wy, ω) with translation c + u and
          (u, w) rotating by ω dt each step;
        * ``harmonic`` (breathing of any shape): as ``periodic`` with ``harmonics`` harmonics of the one
          frequency, (cx, cy, u₁, w₁, …, u_H, w_H, ω) with translation c + Σ u_k and (u_k, w_k) rotating by
          k ω dt (a cos⁴ breath, Lujan's, is not one sinusoid: its second harmonic is 1/4 of its first).  The
          process noise lets the centre drift, the amplitudes and phases vary from cycle to cycle and the
          frequency wander; with no oscillation in the measurements the amplitudes stay near zero and the
          centre follows a random walk.
    process_variance_m2 : float
        σ_w² per filter step of ``dt``, m² (paper: 1e-8 at 30 Hz, 3e-6 at
        1 Hz); scaled by the elapsed time when a step is longer or shorter.
        For the constant-velocity model it is a position random walk added
        to the white acceleration; for the periodic model it drives the
        centre and the oscillation amplitude.
    measurement_std_m : float
        σ_n per coordinate of a tracked point, m (paper: 0.25 mm).
    initial_std_m : float
        Standard deviation of the initial translation estimate, m.
    gate_probability : float
        A point is rejected when its squared Mahalanobis distance exceeds the
        chi-square (3 dof) quantile of this probability.
    alpha, beta, kappa : float
        Merwe scaled sigma-point parameters.
    acceleration_psd_m2_s3 : float
        Constant-velocity model: spectral density of the white acceleration,
        m²/s³ (default 5e-5: accelerations of about 7 mm/s² over a second,
        those of a 3 mm, 0.25 Hz breathing motion).
    frequency_hz, frequency_std_hz : float
        Periodic model: initial motion frequency and its standard deviation, Hz.
    oscillation_std_m : float
        Periodic model: initial standard deviation of the oscillation, m.
    frequency_drift_hz : float
        Periodic model: standard deviation of the frequency change per second, Hz.
    harmonics : int
        Harmonic model: harmonics of the frequency in the state (1 to 4; 1 is the periodic model).
    harmonic_variance_m2 : float
        Harmonic model: variance per second added to each harmonic's coefficients (u_k, w_k), m² (the cycle-to-cycle
        variation of the breath's amplitude and shape).
    """

    motion_model: str = "random-walk"
    process_variance_m2: float = 1e-8
    measurement_std_m: float = 2.5e-4
    initial_std_m: float = 1e-3
    gate_probability: float = 0.9999
    alpha: float = 0.5
    beta: float = 2.0
    kappa: float = 0.0
    acceleration_psd_m2_s3: float = 5e-5
    frequency_hz: float = 0.25
    frequency_std_hz: float = 0.05
    oscillation_std_m: float = 2e-3
    frequency_drift_hz: float = 0.005
    harmonics: int = 2
    harmonic_variance_m2: float = 1e-8

    def __post_init__(self) -> None:
        src = "estimator"
        if self.motion_model not in MOTION_MODELS:
            raise ParameterError("motion_model", self.motion_model, " | ".join(MOTION_MODELS), src)
        for name in ("process_variance_m2", "measurement_std_m", "initial_std_m", "alpha", "acceleration_psd_m2_s3",
                     "frequency_hz", "frequency_std_hz", "oscillation_std_m", "frequency_drift_hz"):
            check_positive(name, getattr(self, name), src)
        check_range("harmonics", self.harmonics, 1, 4, src, integer=True)
        check_range("harmonic_variance_m2", self.harmonic_variance_m2, 0.0, None, src, unit="m²")
        if not 0.0 < self.gate_probability < 1.0:
            raise ParameterError("gate_probability", self.gate_probability, "0 < p < 1", src)

    @property
    def predicts_motion(self) -> bool:
        """True if the process model moves the translation between measurements (constant velocity, periodic)."""
        return self.motion_model in ("constant-velocity", "periodic", "harmonic")

    @property
    def state_size(self) -> int:
        """Length of the filter state."""
        if self.motion_model == "harmonic":
            return 3 + 4 * self.harmonics
        return {"random-walk": 2, "constant-velocity": 4, "random-walk-3d": 3, "periodic": 7}[self.motion_model]
