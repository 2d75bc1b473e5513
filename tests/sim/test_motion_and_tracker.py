"""The plant's inputs: motion profiles, the stereo tracker and the drawn phantom."""

import numpy as np
import pytest

from mpc_needle.errors import ParameterError
from mpc_needle.sim.motion_profiles import breathing_profile, make_profile, manual_profile
from mpc_needle.sim.phantom import STIFFNESS_FLOOR, Phantom, PhantomSettings
from mpc_needle.sim.tracker import StereoTracker


def test_manual_profile_is_seeded_smooth_and_bounded():
    a = manual_profile(np.random.default_rng(3), 20.0)
    b = manual_profile(np.random.default_rng(3), 20.0)
    np.testing.assert_array_equal(a.offsets_m, b.offsets_m)
    assert a.max_offset_m <= 0.01 + 1e-12
    assert np.all(a.offsets_m[:, 2] == 0.0)
    v = np.linalg.norm(np.diff(a.offsets_m, axis=0), axis=1) * 200.0  # m/s at 200 Hz sampling
    # a 6 mm minimum-jerk move in 0.8 s peaks at 1.875 * 6 / 0.8 = 14 mm/s
    assert v.max() < 0.015
    still = v < 1e-9
    assert still[:200].all()  # still for the first second
    assert 0.2 < still.mean() < 0.9  # still periods and moves


def test_breathing_profile_frequency_and_amplitude():
    prof = breathing_profile(np.random.default_rng(7), 120.0)
    f0, a0 = prof.parameters["frequency_hz"], prof.parameters["amplitude_m"]
    assert 0.2 <= f0 <= 0.3 and 2e-3 <= a0 <= 4e-3
    h = prof.parameters["heading_rad"]
    x = prof.offsets_m[:, :2] @ np.array([np.cos(h), np.sin(h)])  # along the mean direction of motion
    assert prof.offsets_m[0] == pytest.approx(np.zeros(3))  # a translation from the start position
    spec = np.abs(np.fft.rfft(x - x.mean()))
    freqs = np.fft.rfftfreq(len(x), 1.0 / 200.0)
    peak = freqs[np.argmax(spec)]
    # cycle-to-cycle period variation of 10 % spreads the peak; 120 s gives 1/120 Hz bins
    assert peak == pytest.approx(f0, rel=0.15)
    periods = np.array([c[0] for c in prof.parameters["cycles"]])
    assert periods.std() > 0  # cycles differ
    assert x.max() - x.min() <= 1.5 * a0 + 1e-12  # per-cycle amplitudes are clipped at 1.5 a0


def test_profile_errors_name_the_field():
    with pytest.raises(ParameterError, match="motion"):
        make_profile("shaky", np.random.default_rng(0), 10.0)
    with pytest.raises(ParameterError, match="duration_s"):
        make_profile("still", np.random.default_rng(0), -1.0)


def test_tracker_points_and_noise():
    tr = StereoTracker()
    arcs = tr.arc_lengths(0.126, 0.126 - 0.0123)
    np.testing.assert_allclose(arcs, 0.126 - 5e-3 * np.arange(3))  # tip, then every 5 mm, inserted part only
    assert len(tr.arc_lengths(0.126, 0.126)) == 1  # just the tip at the surface
    rng = np.random.default_rng(0)
    truth = np.zeros((40_000, 3))
    err = tr.observe(truth, rng)
    # x from the side camera, y from the front one, z averaged over both: σ, σ, σ/√2.
    # The std of 40 000 samples has a relative standard error of 1/√(2·40 000) = 0.35 %; allow 2 %.
    np.testing.assert_allclose(err.std(axis=0), [2.5e-4, 2.5e-4, 2.5e-4 / np.sqrt(2)], rtol=0.02)
    with pytest.raises(ParameterError, match="noise_std_m"):
        StereoTracker(noise_std_m=-1.0)


def test_phantom_is_not_the_estimator_model(tracking_functions):
    ph = Phantom(PhantomSettings(motion="still", duration_s=5.0), seed=4, functions=tracking_functions[1])
    again = Phantom(PhantomSettings(motion="still", duration_s=5.0), seed=4, functions=ph.model.functions)
    assert ph.draw.stiffness_n_per_m2 == again.draw.stiffness_n_per_m2 >= STIFFNESS_FLOOR
    assert ph.draw.stiffness_n_per_m2 != 3202.0
    assert ph.model.layout.segments == 26 and ph.model.layout.order == 5
    assert ph.model.discretisation.cut_segment_length_m == 5e-4
