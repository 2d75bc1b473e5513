"""K_T identification recovers a known stiffness from noisy synthetic insertions."""

import numpy as np
import pytest

from mpc_needle import TissueParams, fit_kt
from mpc_needle.model.fit import simulate_deflection
from mpc_needle.model.insertion import SCENARIOS


@pytest.mark.parametrize("kt, scenario, seed", [(3203.0, 1, 0), (1600.0, 2, 1), (4800.0, 3, 2)])
def test_recovers_kt_within_5_percent(chiba, kt, scenario, seed):
    steps = SCENARIOS[scenario]
    d, w = simulate_deflection(chiba, TissueParams.uniform(kt), steps)
    keep = np.r_[True, np.diff(d) > 1e-6]
    rng = np.random.default_rng(seed)
    noisy = w[keep] + rng.normal(0.0, 1e-4, keep.sum())  # 0.1 mm noise, as the issue asks
    fit = fit_kt(d[keep], noisy, chiba, steps)
    assert abs(fit.kt_n_per_m2 / kt - 1.0) < 0.05
    # the residual is the noise: RMS close to 0.1 mm
    assert 0.5e-4 < fit.rms_residual_m < 1.5e-4
    assert 3 * fit.kt_std_n_per_m2 < 0.05 * kt


def test_bad_data(chiba):
    from mpc_needle import ParameterError

    with pytest.raises(ParameterError, match="depth_m"):
        fit_kt([0.02, 0.01], [0.0, 0.0], chiba, "insert:0.1")
    with pytest.raises(ParameterError, match="data"):
        fit_kt([0.01, np.nan], [0.0, 0.0], chiba, "insert:0.1")
