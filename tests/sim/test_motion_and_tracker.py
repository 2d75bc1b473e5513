"""The plant's inputs: motion profiles, the stereo tracker and the drawn phantom."""

from dataclasses import replace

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


def _estimator_and_plant_settings():
    from mpc_needle.experiments.tracking_settings import TrackingSettings
    return TrackingSettings()  # the tracking experiment: its estimator model and its plant


def test_phantom_is_finer_than_the_estimator_model(tracking_functions):
    from mpc_needle.estimation.factory import estimator_model
    from mpc_needle.model.params import load_needle

    ts = _estimator_and_plant_settings()
    needle = load_needle(ts.phantom.needle)
    est = estimator_model(needle, ts.phantom.tissue, ts.phantom.bevel_direction, ts.model_stiffness_n_per_m2,
                          ts.discretisation, tracking_functions[0])
    ph = Phantom(ts.phantom, seed=4, functions=tracking_functions[1])
    assert ph.needle == est.needle and ph.needle.tip == "bevel"  # the same physical needle
    # README: the plant has 5 mm segments of order 5 and a 0.5 mm cut path, the estimator 1 cm, order 3, 1 mm
    assert ts.phantom.discretisation == PhantomSettings().discretisation
    pd, ed = ph.model.discretisation, est.discretisation
    assert (pd.segment_length_m, pd.order, pd.cut_segment_length_m) == (0.005, 5, 0.5e-3)
    assert (ed.segment_length_m, ed.order, ed.cut_segment_length_m) == (0.01, 3, 1e-3)
    # so the plant's spline has twice the segments (ceil(126 mm / 5 mm) against ceil(126 / 10)), each of a
    # higher order, and its layout is another compiled function
    assert (ph.model.layout.segments, est.layout.segments) == (26, 13)
    assert (ph.model.layout.order, est.layout.order) == (5, 3)
    assert ph.model.functions is not est.functions and ph.model.layout != est.layout
    assert ph.draw.discretisation == {"segment_length_m": 0.005, "order": 5, "cut_segment_length_m": 0.5e-3,
                                      "segments": 26}


def test_phantom_stiffness_follows_the_truncated_spread_of_the_tissue_file(tracking_functions):
    from scipy.stats import kstest, truncnorm

    from mpc_needle.model.params import load_tissue

    layer = load_tissue("gelatin-phantom").layers[0]
    mu, sigma = layer.stiffness_n_per_m2, layer.stiffness_std_n_per_m2
    assert (mu, sigma, STIFFNESS_FLOOR) == (3203.0, 1614.0, 500.0)  # the paper's 3203 ± 1614 N/m², cut at 500
    settings = PhantomSettings(motion="still", duration_s=1.0)
    n = 2000
    kt = np.array([Phantom(settings, seed=s, functions=tracking_functions[1]).draw.stiffness_n_per_m2
                   for s in range(n)])
    # the same seed draws the same phantom, and its model carries the drawn K_T
    again = Phantom(settings, seed=7, functions=tracking_functions[1])
    assert again.draw.stiffness_n_per_m2 == kt[7] and list(again.tissue.stiffnesses) == [kt[7]]
    # a normal truncated below the floor: never at or under it (a clip would pile 4.7 % of the draws on it)
    assert kt.min() > STIFFNESS_FLOOR
    ref = truncnorm((STIFFNESS_FLOOR - mu) / sigma, np.inf, loc=mu, scale=sigma)  # mean 3369, std 1459 N/m²
    # the low tail, where a truncation and a clip differ: the number of draws in (500, 600] N/m² is binomial,
    # n = 2000, p = F(600) = 0.0067 (mean 13.4, std 3.7); 1 to 32 allowed (a correct draw falls outside with a
    # chance below 1e-5; measured 7).  A clip at or just above the floor piles its 4.7 % there (89 draws)
    band = int(np.count_nonzero((kt > STIFFNESS_FLOOR) & (kt <= STIFFNESS_FLOOR + 100.0)))
    assert 1 <= band <= 32, band
    # sample mean and std within 4 standard errors (two-sided 6e-5 chance for a correct draw): SE of the
    # mean σ/√n = 33 N/m²; SE of the std √((m4/σ⁴ - 1) / (4 n)) σ = 22 N/m² with the truncated normal's
    # kurtosis (measured 0.1 and 0.4 SE off; a draw clipped at the floor is 3.6 SE low in mean, so this alone
    # would not tell a clip reliably: the band above does)
    se_mean = ref.std() / np.sqrt(n)
    kurtosis = ref.stats(moments="k") + 3.0
    se_std = ref.std() * np.sqrt((kurtosis - 1.0) / (4 * n))
    assert abs(kt.mean() - ref.mean()) < 4 * se_mean
    assert abs(kt.std(ddof=1) - ref.std()) < 4 * se_std
    # and its shape: Kolmogorov-Smirnov against the truncated normal's CDF, p > 1e-4 (measured 0.55; a draw
    # clipped at the floor instead of truncated gives 3e-4: the band is the sharper test of the tail)
    assert kstest(kt, ref.cdf).pvalue > 1e-4


def test_phantom_at_the_estimators_stiffness_still_predicts_another_tip(tracking_functions):
    """Model mismatch beyond K_T: at the estimator's own K_T (3202 N/m²) the plant's tip after 5 cm differs."""
    from mpc_needle import Discretisation, NeedleModel, run_steps
    from mpc_needle.estimation.factory import estimator_model

    ts = _estimator_and_plant_settings()
    ph = Phantom(replace(ts.phantom, motion="still", duration_s=1.0, stiffness_n_per_m2=ts.model_stiffness_n_per_m2),
                 seed=0, functions=tracking_functions[1])
    est = estimator_model(ph.needle, ts.phantom.tissue, ts.phantom.bevel_direction, ts.model_stiffness_n_per_m2,
                          ts.discretisation, tracking_functions[0])
    assert list(ph.tissue.stiffnesses) == list(est.tissue.stiffnesses) == [3202.0]
    plant_tip = run_steps(ph.model, "insert:0.05").tip_m[-1]
    model_tip = run_steps(est, "insert:0.05").tip_m[-1]
    deflection = plant_tip[1]  # the bevel (+y) bends both toward +y, 2.7 mm
    assert deflection > 2e-3 and model_tip[1] > 2e-3
    # the two differ by more than twice the shape solve's discretisation error bound (1e-3 of the deflection,
    # tests/model/test_analytic_beam.py): the plant is another model, not the same one solved more finely
    # (measured 7e-3 of the deflection, 19 µm)
    mismatch = np.linalg.norm(plant_tip - model_tip)
    assert mismatch > 2e-3 * deflection
    # and what differs is the cut path: the bevel pulls through the open cut piece, one cut segment long
    # (docs/guide/limitations.md).  The estimator's needle (1 cm, order 3) with the plant's 0.5 mm cut path gives the
    # plant's tip within that 1e-3 bound (measured 2e-5)
    hybrid = NeedleModel(ph.needle, est.tissue, Discretisation(0.01, 3, 0.5e-3), backend="vm")
    hybrid_tip = run_steps(hybrid, "insert:0.05").tip_m[-1]
    assert np.linalg.norm(plant_tip - hybrid_tip) < 1e-3 * deflection < mismatch
