"""The breathing profile's drawn ranges: free breathing's 8-12 mm and 3.5-5 s as settings, checked by field."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mpc_needle.errors import ParameterError
from mpc_needle.experiments.scenario import load_scenario
from mpc_needle.sim.motion_profiles import breathing_profile
from mpc_needle.sim.phantom import Phantom, PhantomSettings


def test_defaults_draw_as_before():
    """The default ranges are the profile's former constants: the same draws from the same stream."""
    a = breathing_profile(np.random.default_rng(5), 30.0)
    b = breathing_profile(np.random.default_rng(5), 30.0, (2e-3, 4e-3), (0.2, 0.3))
    np.testing.assert_array_equal(a.offsets_m, b.offsets_m)
    assert 0.2 <= a.parameters["frequency_hz"] <= 0.3 and 2e-3 <= a.parameters["amplitude_m"] <= 4e-3


@pytest.mark.parametrize("seed", range(6))
def test_free_breathing_ranges_are_drawn_per_seed(seed):
    s = PhantomSettings(motion="breathing", duration_s=40.0, breathing_amplitude_m=(8e-3, 12e-3),
                        breathing_frequency_hz=(0.2, 0.2857))
    prof = Phantom(s, seed=seed).profile
    p = prof.parameters
    assert 8e-3 <= p["amplitude_m"] <= 12e-3 and 0.2 <= p["frequency_hz"] <= 0.2857
    # each cycle's excursion is A_c (1 - cos⁴) from its start: the peak-to-peak of the whole profile lies within
    # the cycles' amplitudes (each drawn within 0.5-1.5 A_c)
    amps = [a for _, a in p["cycles"]]
    span = np.ptp(np.linalg.norm(prof.offsets_m - prof.offsets_m[0], axis=1))
    assert 0.5 * p["amplitude_m"] <= span <= 1.5 * p["amplitude_m"] + 1e-12
    assert min(amps) >= 0.5 * p["amplitude_m"] - 1e-12


@pytest.mark.parametrize("field, value, allowed", [
    ("breathing_amplitude_m", (0.012, 0.008), "low <= high"),
    ("breathing_amplitude_m", (0.0, 0.2), "<= 0.05"),
    ("breathing_frequency_hz", (0.01, 0.3), ">= 0.05"),
    ("breathing_frequency_hz", (0.2,), "2"),
])
def test_bad_ranges_name_the_field(field, value, allowed):
    with pytest.raises(ParameterError, match=field) as exc:
        PhantomSettings(**{field: value})
    assert allowed in str(exc.value)


def test_the_free_breathing_scenario_loads():
    s = load_scenario(Path(__file__).resolve().parents[2] / "sims" / "scenarios" / "free-breathing.toml")
    assert s.phantom.breathing_amplitude_m == (0.008, 0.012)
    assert s.robot == "breathing-holder-6dof" and s.rate_hz == 1.0 and s.target_moves
