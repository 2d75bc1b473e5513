"""The estimator's contract in closed form: settings and errors, the initial state and the process noise of each
motion model, the translation a state stands for, the gate and its bypass, the regularisation of S, the SPD repairs
and the log's counters.

Most tests use :class:`RigidNeedle`, a needle whose points all translate with the tissue: h(x) = base(s) +
offset(x), exactly linear with gain 1.  With it (and a linear motion model) the UKF *is* the linear Kalman filter,
so every quantity has a textbook value.  Its base points are (0, 0, s): the z coordinate of a point does not depend
on the (x, y) state of the random walk, so a residual along z is seen through the measurement noise alone and its
squared Mahalanobis distance is r_z² / σ_n² exactly.  Dyadic numbers (powers of two) are used where a test needs
bit-exact residuals.
"""

import math
from types import SimpleNamespace

import numpy as np
import pytest
from scipy.stats import chi2

from mpc_needle.errors import ParameterError
from mpc_needle.estimation.settings import MOTION_MODELS, EstimatorSettings
from mpc_needle.estimation.ukf import ARC_TOLERANCE_M, MAX_INNOVATION_CONDITION, TissueMotionEstimator

from .helpers import inserted_model

L = 0.25  # the rigid needle's length, m
DEFAULT = EstimatorSettings()
SQRT_FAILED = "sigma-point square root failed; P projected onto SPD matrices"


class RigidNeedle:
    """Test double of :class:`~mpc_needle.model.needle_model.NeedleModel` for the estimator, which reads only
    ``needle.length_m`` and calls ``points_for_offsets``: the point at arc length s is (0, 0, s) + ``gain`` x the
    tissue translation.  Records the arc lengths it is asked for."""

    def __init__(self, gain=1.0):
        self.needle = SimpleNamespace(length_m=L)
        self.gain = gain
        self.asked = []

    def points_for_offsets(self, s_m, offsets_m):
        s = np.atleast_1d(np.asarray(s_m, float))
        self.asked.append(s.copy())
        offs = np.asarray(offsets_m, float).reshape(-1, 3)
        base = np.stack([np.zeros_like(s), np.zeros_like(s), s], axis=1)
        return base[None, :, :] + self.gain * offs[:, None, :]


def _prior_variance(s=DEFAULT):
    """P of a fresh random-walk filter after one predict step of its own dt: σ_0² + σ_w² per axis (m²)."""
    return s.initial_std_m ** 2 + s.process_variance_m2


def _f3(x):
    """CDF of the chi-square distribution with 3 degrees of freedom (closed form)."""
    return math.erf(math.sqrt(x / 2)) - math.sqrt(2 * x / math.pi) * math.exp(-x / 2)


# ------------------------------------------------------------------------------------------ settings and errors
@pytest.mark.parametrize("dt", [0.0, -1 / 30, math.inf, math.nan])
def test_time_step_must_be_finite_and_positive(dt):
    """Both the constructor's and a step's dt; the error names the field, the value and the allowed range."""
    def check(err):
        assert err.field == "dt" and err.allowed == "a finite time step > 0 (s)"
        assert isinstance(err.value, float) and repr(err.value) == repr(dt)
        assert str(err) == f"invalid dt = {dt!r}; allowed: a finite time step > 0 (s)"

    with pytest.raises(ParameterError) as info:
        TissueMotionEstimator(RigidNeedle(), dt=dt)
    check(info.value)
    est = TissueMotionEstimator(RigidNeedle(), dt=1e-3)  # any finite dt > 0 is accepted
    with pytest.raises(ParameterError) as info:
        est.step(None, None, dt=dt)
    check(info.value)


def test_one_arc_length_per_point():
    est = TissueMotionEstimator(RigidNeedle())
    with pytest.raises(ParameterError) as info:
        est.step(np.zeros((3, 3)), [0.1, 0.2])
    err = info.value
    assert (err.field, err.value, err.allowed) == ("arc_lengths_m", 2, "one arc length per point (3)")
    assert str(err) == "invalid arc_lengths_m = 2; allowed: one arc length per point (3)"
    with pytest.raises(ParameterError, match=r"^invalid arc_lengths_m = 1; allowed: one arc length per point \(0\)$"):
        est.step(None, [0.1])
    # a rejected frame is rejected before the prediction: the filter is as it was (bit for bit)
    x, P = est.state()
    np.testing.assert_array_equal(x, np.zeros(2))
    np.testing.assert_array_equal(P, np.eye(2) * DEFAULT.initial_std_m ** 2)


# ------------------------------------------------------------------------ initial state and process noise
#: Settings whose standard deviations differ from one another and from 1, so that σ² is neither 2σ nor σ³.
ODD = dict(initial_std_m=2e-3, oscillation_std_m=3e-3, frequency_hz=0.3, frequency_std_hz=0.04,
           process_variance_m2=2e-8, acceleration_psd_m2_s3=7e-5, frequency_drift_hz=0.006, harmonics=2,
           harmonic_variance_m2=3e-9)


@pytest.mark.parametrize("motion_model", MOTION_MODELS)
def test_initial_state_of_each_motion_model(motion_model):
    """Zero translation with the settings' standard deviations (settings docstring): σ_0 per position axis,
    σ_0 per second on each velocity, σ_osc on each of u, w (σ_osc / k on harmonic k's) and the angular frequency
    2π f ± 2π σ_f.

    Exact formulas: compared to 1e-14 relative (the same products, possibly rounded in another order)."""
    s = EstimatorSettings(motion_model=motion_model, **ODD)
    est = TissueMotionEstimator(RigidNeedle(), s)
    x, P = est.state()
    var0, osc = s.initial_std_m ** 2, s.oscillation_std_m ** 2
    diag = {"random-walk": [var0] * 2, "constant-velocity": [var0] * 4, "random-walk-3d": [var0] * 3,
            "periodic": [var0] * 2 + [osc] * 4 + [(2 * math.pi * s.frequency_std_hz) ** 2],
            "harmonic": [var0] * 2 + [osc] * 4 + [osc / 4] * 4 + [(2 * math.pi * s.frequency_std_hz) ** 2]
            }[motion_model]
    x_ref = np.zeros(len(diag))
    if motion_model in ("periodic", "harmonic"):
        x_ref[-1] = 2 * math.pi * s.frequency_hz
    np.testing.assert_allclose(x, x_ref, rtol=1e-14, atol=0)
    np.testing.assert_allclose(P, np.diag(diag), rtol=1e-14, atol=0)
    np.testing.assert_array_equal(est.covariance, P)
    # the translation's covariance is the position's (plus the oscillation's for the periodic model, each
    # harmonic's for the harmonic one)
    lateral = var0 + {"periodic": osc, "harmonic": osc + osc / 4}.get(motion_model, 0.0)
    cov_ref = np.diag([lateral, lateral, var0 if motion_model == "random-walk-3d" else 0.0])
    np.testing.assert_allclose(est.offset_covariance(), cov_ref, rtol=1e-14, atol=0)


@pytest.mark.parametrize("motion_model", MOTION_MODELS)
def test_process_noise_of_each_motion_model(motion_model):
    """One predict-only step of 0.05 s on a filter of dt = 1/30 s (1.5 steps' worth of σ_w²).

    References (settings docstring): the random walks add σ_w² dt/dt_0 per axis; the constant-velocity model is
    x' = x + dt v with a position random walk plus the discretised continuous white acceleration of density q_a,
    q_a [[dt³/3, dt²/2], [dt²/2, dt]] per axis (Bar-Shalom), so P' = F P Fᵀ + Q; the periodic model adds σ_w² dt/dt_0
    to the centre and the oscillation and (2π σ_drift)² dt to ω (σ_drift is the frequency's standard deviation per
    second).  With u = w = 0 and an isotropic oscillation prior the rotation leaves P unchanged.  The unscented
    transform is exact for these linear maps: 1e-12 relative or 1e-20 m² (rounding of the sigma-point sums)."""
    s = EstimatorSettings(motion_model=motion_model, **ODD)
    dt0, dt = 1 / 30, 0.05
    est = TissueMotionEstimator(RigidNeedle(), s, dt=dt0)
    x0, P0 = est.state()
    if motion_model == "constant-velocity":
        x0 = np.array([1e-3, -2e-3, 3e-3, 4e-3])  # moving at 3, 4 mm/s
        est.set_state(x0, P0)
    q = s.process_variance_m2 * dt / dt0
    if motion_model == "constant-velocity":
        F = np.block([[np.eye(2), dt * np.eye(2)], [np.zeros((2, 2)), np.eye(2)]])
        qa = s.acceleration_psd_m2_s3
        Q = np.block([[(qa * dt ** 3 / 3 + q) * np.eye(2), qa * dt ** 2 / 2 * np.eye(2)],
                      [qa * dt ** 2 / 2 * np.eye(2), qa * dt * np.eye(2)]])
        x_ref, P_ref = F @ x0, F @ P0 @ F.T + Q
    elif motion_model == "periodic":
        x_ref, P_ref = x0, P0 + np.diag([q] * 6 + [(2 * math.pi * s.frequency_drift_hz) ** 2 * dt])
    elif motion_model == "harmonic":  # the centre σ_w² dt/dt_0, each harmonic's coefficients σ_h² dt
        x_ref, P_ref = x0, P0 + np.diag([q] * 2 + [s.harmonic_variance_m2 * dt] * 8
                                        + [(2 * math.pi * s.frequency_drift_hz) ** 2 * dt])
    else:
        x_ref, P_ref = x0, P0 + q * np.eye(len(x0))
    rep = est.step(None, None, dt=dt)
    assert rep.used == 0 and rep.repaired is False
    x1, P1 = est.state()
    np.testing.assert_allclose(x1, x_ref, rtol=1e-12, atol=1e-18)  # the weighted mean of sigma points ± 4 mm
    np.testing.assert_allclose(P1, P_ref, rtol=1e-12, atol=1e-20)


def test_constant_velocity_prediction_extrapolates_each_axis():
    """offset_after(t) = position + t x velocity, per axis (exact to rounding: 1e-15 m)."""
    est = TissueMotionEstimator(RigidNeedle(), EstimatorSettings(motion_model="constant-velocity"))
    est.set_state([1e-3, -2e-3, 3e-3, -4e-3], np.eye(4) * 1e-6)
    np.testing.assert_allclose(est.offset_after(0.5), [2.5e-3, -4e-3, 0.0], rtol=0, atol=1e-15)
    np.testing.assert_allclose(est.offset_after(0.0), [1e-3, -2e-3, 0.0], rtol=0, atol=1e-15)


# ------------------------------------------------------------------------------ state <-> translation
@pytest.mark.parametrize("motion_model, expected", [
    ("random-walk", [1, 2, 0]), ("constant-velocity", [1, 2, 0]), ("random-walk-3d", [1, 2, 3]),
    ("periodic", [1 + 3, 2 + 4, 0]),  # centre + oscillation u for the periodic model; velocities are not offsets
    ("harmonic", [1 + 3 + 7, 2 + 4 + 8, 0])])  # centre + u_1 + u_2
def test_offset_of_each_motion_model(motion_model, expected):
    est = TissueMotionEstimator(RigidNeedle(), EstimatorSettings(motion_model=motion_model))
    n = est.settings.state_size
    state = np.arange(1, n + 1)  # integers: the translation is a float array all the same
    off = est.offset_of(state)
    assert off.dtype == np.float64 and off.shape == (3,)
    np.testing.assert_array_equal(off, expected)
    np.testing.assert_array_equal(est.offset_of(1e-3 * state), 1e-3 * np.asarray(expected, float))


def test_set_state_stores_float_copies():
    """A state read back from a file (integers, lists) is restored as float arrays, copied from the caller's."""
    est = TissueMotionEstimator(RigidNeedle())
    x, P = np.array([1, 2]), np.array([[4, 1], [1, 9]])
    est.set_state(x, P)
    x[0], P[0, 0] = 99, 99
    x1, P1 = est.state()
    assert x1.dtype == np.float64 and P1.dtype == np.float64 and est.covariance.dtype == np.float64
    np.testing.assert_array_equal(x1, [1.0, 2.0])
    np.testing.assert_array_equal(P1, [[4.0, 1.0], [1.0, 9.0]])


def test_predict_points_is_the_model_at_the_translated_state(make_chiba):
    """h(x) is the model's needle at the translation x stands for: the same points as the model's own solve with
    that tissue offset (two solves of the same generated code: 1e-12 m, far below any tracking error)."""
    model, arcs = inserted_model(make_chiba)
    for motion_model, x in (("random-walk", [1e-3, -5e-4]), ("random-walk-3d", [5e-4, 1e-3, -1e-3])):
        est = TissueMotionEstimator(model, EstimatorSettings(motion_model=motion_model))
        pts = est.predict_points(np.array(x), arcs)
        ref = model.points_at(arcs, tissue_offset=est.offset_of(np.array(x)))
        assert pts.shape == (len(arcs), 3)
        np.testing.assert_allclose(pts, ref, rtol=0, atol=1e-12)
        # and it does move with the translation (the tip by about as much as the tissue)
        assert np.linalg.norm(pts[0] - est.predict_points(np.zeros(len(x)), arcs)[0]) > 5e-4


# ------------------------------------------------------------------------------ reports and counters
def test_counters_accumulate_over_frames():
    """Two frames, each with a non-finite point, a point beyond the tip, a 5 cm outlier and two good points, then
    a frame of three points that all jump 2 cm the same way (bypass).  Every counter is the sum over frames."""
    est = TissueMotionEstimator(RigidNeedle())
    arcs = np.array([0.2, 0.1, 0.05, L + 1e-3, 0.15])
    for _ in range(2):
        pts = np.stack([np.zeros(5), np.zeros(5), arcs], axis=1)
        pts[1, 0] = np.nan
        pts[2, 2] += 0.05  # 5 cm off along z: d2 = (0.05 / 0.25 mm)² = 4e4
        rep = est.step(pts, arcs)
        assert (rep.used, rep.rejected_nonfinite, rep.rejected_range, rep.rejected_gate) == (2, 1, 1, 1)
        assert rep.rejected == 3 and rep.gate_bypassed is False
    jump = np.array([[0.02, 0.0, s] for s in (0.2, 0.1, 0.05)])
    assert est.step(jump, jump[:, 2]).gate_bypassed is True
    assert est.log.counters() == {"rejected_nonfinite": 2, "rejected_range": 2, "rejected_gate": 2, "repairs": 0,
                                  "gate_bypasses": 1, "regularisations": 0, "messages_kept": 1}
    assert est.log.events == 1


def test_a_frame_without_usable_points_only_predicts():
    """A non-finite point and one 1 mm behind the base: both counted, nothing used, the prior kept."""
    est = TissueMotionEstimator(RigidNeedle())
    rep = est.step([[np.nan, 0.0, 0.1], [0.0, 0.0, 0.0]], [0.1, -1e-3])
    assert (rep.used, rep.rejected_nonfinite, rep.rejected_gate, rep.rejected_range, rep.rejected) == (0, 1, 0, 1, 2)
    assert rep.mahalanobis2.shape == (0,)
    assert rep.repaired is False and rep.gate_bypassed is False and rep.regularised is False
    x, P = est.state()
    np.testing.assert_array_equal(x, [0.0, 0.0])
    np.testing.assert_allclose(P, np.eye(2) * _prior_variance(), rtol=1e-14, atol=0)  # the predicted prior


def test_failed_prediction_skips_the_update_and_keeps_the_prior():
    """A model whose predictions overflow (gain 1e160: the predicted mean is finite, its covariance is not) is a
    failure of the model, not of the data: the update is skipped, the prior kept, the event logged."""
    est = TissueMotionEstimator(RigidNeedle(gain=1e160))
    pts = [[0.0, 0.0, 0.1], [np.nan, 0.0, 0.2], [0.0, 0.0, L + 1e-3]]
    with np.errstate(over="ignore", invalid="ignore"):
        rep = est.step(pts, [0.1, 0.2, L + 1e-3])
    assert (rep.used, rep.rejected_nonfinite, rep.rejected_gate, rep.rejected_range) == (0, 1, 0, 1)
    assert rep.mahalanobis2.shape == (0,)
    assert rep.repaired is True and rep.gate_bypassed is False and rep.regularised is False
    assert list(est.log.repairs) == ["predicted measurements not finite; update skipped"]
    assert est.log.repair_count == 1
    x, P = est.state()
    np.testing.assert_array_equal(x, [0.0, 0.0])
    np.testing.assert_allclose(P, np.eye(2) * _prior_variance(), rtol=1e-14, atol=0)


class FailingNeedle(RigidNeedle):
    """A model whose shape solves fail as :class:`NeedleModel`'s do: ``FloatingPointError``."""

    def points_for_offsets(self, s_m, offsets_m):
        raise FloatingPointError("shape solve returned non-finite values")


def test_a_model_that_raises_on_a_failed_solve_skips_the_update_too():
    """The real model raises instead of returning non-finite points; that is the same failure of the model, so the
    update is skipped in the same way (no exception reaches the loop)."""
    est = TissueMotionEstimator(FailingNeedle())
    rep = est.step([[0.0, 0.0, 0.1]], [0.1])
    assert (rep.used, rep.repaired) == (0, True)
    assert list(est.log.repairs) == ["predicted measurements not finite; update skipped"]
    np.testing.assert_allclose(est.covariance, np.eye(2) * _prior_variance(), rtol=1e-14, atol=0)


def test_points_and_arc_lengths_may_be_lists_with_none_for_a_lost_value():
    """array_like input is read as float: integers are numbers like any other, and None (a coordinate or an arc
    length the tracker lost) is NaN, so that point is dropped as non-finite.  The update is then the one of the
    two valid points given as float arrays, to the bit."""
    est = TissueMotionEstimator(RigidNeedle())
    rep = est.step([[0, 0, 0.125], [None, 0.0, 0.0625], [0.0, 0.0, 0.03125], [1e-4, 0, 0]], [0.125, 0.0625, None, 0])
    assert (rep.used, rep.rejected_nonfinite, rep.rejected_range) == (2, 2, 0)
    ref = TissueMotionEstimator(RigidNeedle())
    ref.step(np.array([[0.0, 0.0, 0.125], [1e-4, 0.0, 0.0]]), np.array([0.125, 0.0]))
    for a, b in zip(est.state(), ref.state()):
        np.testing.assert_array_equal(a, b)
    assert est.offset[0] > 0  # the point 0.1 mm off in x pulled the estimate


def test_arc_lengths_within_a_nanometre_of_the_needle_are_clipped_into_it():
    """[0, L] widened by ARC_TOLERANCE_M on both sides, bounds included; those points are evaluated at the clipped
    arc length, the points beyond the tolerance are rejected."""
    model = RigidNeedle()
    est = TissueMotionEstimator(model)
    arcs = np.array([-ARC_TOLERANCE_M, 0.0, L, L + ARC_TOLERANCE_M, -2 * ARC_TOLERANCE_M, L + 2 * ARC_TOLERANCE_M])
    pts = np.stack([np.zeros(6), np.zeros(6), np.clip(arcs, 0.0, L)], axis=1)
    rep = est.step(pts, arcs)
    assert (rep.used, rep.rejected_range, rep.rejected_gate) == (4, 2, 0)
    np.testing.assert_array_equal(model.asked[-1], [0.0, 0.0, L, L])


# ------------------------------------------------------------------------------------------ the gate
@pytest.mark.parametrize("p, inside, beyond", [(0.9999, 21.0, 21.2), (0.99, 11.2, 11.5)])
def test_gate_is_the_chi_square_quantile_of_3_dof(p, inside, beyond):
    """A point is rejected when its squared Mahalanobis distance d2 exceeds the χ² (3 dof) quantile of
    ``gate_probability``: F_3(d2) > p, with F_3 the closed-form CDF.  A single point moved along z has
    d2 = r_z²/σ_n² (reported to 1e-12 relative: the residual is rounded against the arc length 0.125 m)."""
    assert _f3(inside) < p < _f3(beyond)
    sigma = DEFAULT.measurement_std_m
    for d2, kept in ((inside, True), (beyond, False)):
        est = TissueMotionEstimator(RigidNeedle(), EstimatorSettings(gate_probability=p))
        rep = est.step([[0.0, 0.0, 0.125 + sigma * math.sqrt(d2)]], [0.125])
        assert rep.mahalanobis2 == pytest.approx([d2], rel=1e-12)
        assert (rep.used, rep.rejected_gate) == ((1, 0) if kept else (0, 1)), (p, d2)
        assert rep.gate_bypassed is False  # a single point never bypasses the gate


def test_a_point_exactly_on_the_gate_is_kept():
    """Bit-exact: σ_n = 2^-12 m (0.24 mm) and a residual ρ 2^-12 along z from the base (arc 0, residual exact)
    with fl(ρ²) equal to the quantile, so d2 is the gate itself: kept ('beyond' is strict).  The first float
    ρ' > ρ with fl(ρ'²) above the quantile is rejected."""
    for p in (0.9999, 0.9997, 0.9995, 0.999, 0.998):  # a quantile that is the square of a float
        g = float(chi2.ppf(p, 3))
        root = math.sqrt(g)
        rho = [r for r in (root, np.nextafter(root, 0), np.nextafter(root, np.inf)) if r * r == g]
        if rho:
            break
    assert rho, "no quantile is a square of a float"
    out = rho[0]
    while out * out <= g:
        out = np.nextafter(out, np.inf)
    sigma = 2.0 ** -12
    for r, kept in ((rho[0], True), (out, False)):
        est = TissueMotionEstimator(RigidNeedle(), EstimatorSettings(measurement_std_m=sigma, gate_probability=p))
        rep = est.step([[0.0, 0.0, r * sigma]], [0.0])
        assert rep.mahalanobis2[0] == r * r  # exactly: d2 is the gate for ρ, just above it for ρ'
        assert rep.used == int(kept) and rep.rejected_gate == int(not kept)


def _jump_frame(residuals):
    """Points of the rigid needle at dyadic arc lengths, displaced by ``residuals`` (m) from the prediction."""
    arcs = 2.0 ** -np.arange(3, 3 + len(residuals))
    pts = np.stack([np.zeros(len(arcs)), np.zeros(len(arcs)), arcs], axis=1) + np.asarray(residuals, float)
    return pts, arcs


@pytest.mark.parametrize("beyond, total", [(3, 3), (3, 4), (4, 4)])
def test_gate_bypass_for_a_coherent_jump_of_most_points(beyond, total):
    """``beyond`` of ``total`` points jump 2 cm along x (d2 ≈ 370, all beyond the gate; the rest on their
    prediction): more than half, at least three, residuals that agree (ratio 1) -- the frame is used whole.

    Reference: the Kalman update of x with ``total`` measurements of noise σ_n², ``beyond`` of them at 2 cm:
    x = P Σz / (k P + σ_n²) (exact for a linear h; 1e-9 relative)."""
    est = TissueMotionEstimator(RigidNeedle())
    res = np.zeros((total, 3))
    res[:beyond, 0] = 0.02
    pts, arcs = _jump_frame(res)
    rep = est.step(pts, arcs)
    assert rep.gate_bypassed is True and (rep.used, rep.rejected_gate) == (total, 0)
    assert np.all(rep.mahalanobis2[:beyond] > chi2.ppf(DEFAULT.gate_probability, 3))
    assert est.log.gate_bypasses == 1 and est.log.counters()["rejected_gate"] == 0
    assert list(est.log.repairs) == [f"gate bypassed: {beyond} of {total} points beyond it "
                                     "(motion faster than the process model)"]
    P, r = _prior_variance(), DEFAULT.measurement_std_m ** 2
    assert est.offset[0] == pytest.approx(P * beyond * 0.02 / (total * P + r), rel=1e-9)
    assert est.offset[1] == pytest.approx(0.0, abs=1e-18)


@pytest.mark.parametrize("case", ["half", "two", "scattered"])
def test_gate_is_kept_for_half_the_points_two_points_or_scattered_residuals(case):
    """No bypass: 3 of 6 points beyond (exactly half, not more); 2 of 2 (fewer than three); 3 of 3 beyond in
    orthogonal directions (|mean| / mean norm = 1/√3 = 0.58 < 0.8).  The points beyond are rejected."""
    res = {"half": [[0.02, 0, 0]] * 3 + [[0, 0, 0]] * 3, "two": [[0.02, 0, 0]] * 2,
           "scattered": [[0.02, 0, 0], [0, 0.02, 0], [0, 0, 0.02]]}[case]
    beyond = sum(np.any(np.asarray(r) != 0) for r in res)
    est = TissueMotionEstimator(RigidNeedle())
    rep = est.step(*_jump_frame(res))
    assert rep.gate_bypassed is False
    assert (rep.rejected_gate, rep.used) == (beyond, len(res) - beyond)
    assert est.log.gate_bypasses == 0 and est.log.rejected_gate == beyond


def test_gate_bypass_at_the_coherence_threshold_exactly():
    """Residuals (4, ±3, 0) u and (4, 0, ±3) u with u = 2^-8 m (bit-exact): mean (4, 0, 0) u, mean norm 5 u, so
    |mean| = 0.8 x mean norm exactly -- 'at least' JUMP_COHERENCE, hence bypassed."""
    u = 2.0 ** -8
    est = TissueMotionEstimator(RigidNeedle())
    rep = est.step(*_jump_frame(u * np.array([[4, 3, 0], [4, -3, 0], [4, 0, 3], [4, 0, -3]])))
    assert rep.gate_bypassed is True and rep.used == 4


# ------------------------------------------------------------------------------ conditioning of S
def test_a_well_conditioned_update_is_the_kalman_update():
    """Three points on their prediction: no regularisation, no repair, and the posterior variance per axis is the
    Kalman filter's (1/P + 3/σ_n²)⁻¹ (linear h; 1e-9 relative)."""
    est = TissueMotionEstimator(RigidNeedle())
    rep = est.step(*_jump_frame(np.zeros((3, 3))))
    assert rep.regularised is False and rep.repaired is False and rep.used == 3
    assert est.log.counters()["regularisations"] == 0 and est.log.events == 0
    P_post = 1 / (1 / _prior_variance() + 3 / DEFAULT.measurement_std_m ** 2)
    np.testing.assert_allclose(est.covariance, np.eye(2) * P_post, rtol=1e-9, atol=1e-22)


def test_near_singular_innovation_covariance_is_loaded_to_the_condition_limit():
    """σ_n = 1 nm against P = 1.01 mm²: S = diag(P + σ_n², P + σ_n², σ_n²), condition number 1e12.  R and S are
    loaded so that the smallest eigenvalue becomes top / MAX_INNOVATION_CONDITION (docstring of the constant).

    Observed through a 20 nm residual along z from the base (exact), whose d2 is r_z² / (top / 1e10) (1e-12
    relative: rounding of the eigenvalues and of the solve), and through the
    posterior variance (1/P + 1/R')⁻¹ with R' = top / 1e10 (1e-4 relative: P - K S Kᵀ cancels 10 of 16 digits)."""
    s = EstimatorSettings(measurement_std_m=1e-9)
    est = TissueMotionEstimator(RigidNeedle(), s)
    r_z = 2e-8
    rep = est.step([[0.0, 0.0, r_z]], [0.0])
    P = _prior_variance(s)
    top = P + s.measurement_std_m ** 2
    loaded = top / MAX_INNOVATION_CONDITION  # the z eigenvalue after loading, m²
    assert rep.regularised is True and est.log.regularisations == 1 and rep.used == 1
    assert est.log.repairs[-1].startswith("innovation covariance near-singular")
    assert rep.mahalanobis2 == pytest.approx([r_z ** 2 / loaded], rel=1e-12)
    np.testing.assert_allclose(est.covariance, np.eye(2) / (1 / P + 1 / loaded), rtol=1e-4, atol=0)


def test_loading_is_at_least_a_millionth_of_the_measurement_variance():
    """Condition number 1e10 (1 + 1e-8), just beyond the limit: the load needed, 1e-8 σ_n², is below the minimum
    of 1e-6 σ_n², so R and S are loaded by 1e-6 σ_n².  The z residual (from the base, exact) then has
    d2 = r_z² / (σ_n² (1 + 1e-6)) -- to 1e-12 relative, against 1e-6 for another load."""
    sigma = 1e-9
    s = EstimatorSettings(measurement_std_m=sigma, process_variance_m2=1e-30)
    est = TissueMotionEstimator(RigidNeedle(), s)
    P = MAX_INNOVATION_CONDITION * (1 + 1e-8) * sigma ** 2 - sigma ** 2 - s.process_variance_m2
    est.set_state(np.zeros(2), np.eye(2) * P)
    r_z = 2e-9
    rep = est.step([[0.0, 0.0, r_z]], [0.0])
    assert rep.regularised is True
    assert rep.mahalanobis2 == pytest.approx([r_z ** 2 / (sigma ** 2 * (1 + 1e-6))], rel=1e-12)


# ------------------------------------------------------------------------------------------ SPD repairs
def test_failed_square_root_projects_P_onto_the_SPD_matrices():
    """P with eigenvalues 3e-6 along (1, 1) and -1e-6 along (1, -1): the sigma points come from its projection,
    the negative eigenvalue clipped (to a floor far below 1e-15 m²), so the predicted P is
    3e-6 vvᵀ + σ_w² I, v = (1, 1)/√2 (1e-15 m²: that floor and rounding)."""
    est = TissueMotionEstimator(RigidNeedle())
    est.set_state(np.zeros(2), [[1e-6, 2e-6], [2e-6, 1e-6]])
    rep = est.step(None, None)
    assert rep.repaired is True  # the only repair was the square root's: the report says so too
    v = np.array([1.0, 1.0]) / math.sqrt(2)
    np.testing.assert_allclose(est.covariance, 3e-6 * np.outer(v, v) + DEFAULT.process_variance_m2 * np.eye(2),
                               rtol=0, atol=1e-15)
    assert list(est.log.repairs) == [SQRT_FAILED] and est.log.repair_count == 1


def test_non_finite_covariance_is_replaced_by_the_initial_one():
    """σ_w² = 1e308 m² over two frames overflows Q, so the predicted P is not finite: it is replaced by σ_0² I
    (exactly), the finite state is kept, and the repair is logged once and reported (the sigma points are drawn
    only from a repaired P, so no square root fails after it)."""
    s = EstimatorSettings(process_variance_m2=1e308)
    est = TissueMotionEstimator(RigidNeedle(), s, dt=1 / 30)
    est.set_state([1e-3, -1e-3], np.eye(2) * 1e-6)
    with np.errstate(over="ignore", invalid="ignore"):
        rep = est.step(None, None, dt=2 / 30)
    x, P = est.state()
    np.testing.assert_array_equal(P, np.eye(2) * s.initial_std_m ** 2)
    np.testing.assert_allclose(x, [1e-3, -1e-3], rtol=1e-14)
    assert rep.repaired is True
    assert list(est.log.repairs) == ["P not positive definite (non-finite P); projected onto SPD matrices"]
    assert est.log.counters()["repairs"] == 1


def test_non_finite_state_is_reset_to_the_initial_estimate():
    est = TissueMotionEstimator(RigidNeedle())
    est.set_state([np.nan, 0.0], np.eye(2) * 1e-6)
    rep = est.step(None, None)
    x, P = est.state()
    np.testing.assert_array_equal(x, [0.0, 0.0])
    np.testing.assert_array_equal(P, np.eye(2) * DEFAULT.initial_std_m ** 2)
    assert rep.repaired is True
    assert list(est.log.repairs) == ["P not positive definite (non-finite P); projected onto SPD matrices",
                                     "non-finite state reset to the initial estimate"]


def test_every_failed_square_root_is_reported_not_only_the_first():
    """Two frames in a row whose prior P is not positive definite: each frame's report says it was repaired."""
    est = TissueMotionEstimator(RigidNeedle())
    for _ in range(2):
        est.set_state(np.zeros(2), [[1e-6, 2e-6], [2e-6, 1e-6]])
        assert est.step(None, None).repaired is True
    assert list(est.log.repairs) == [SQRT_FAILED, SQRT_FAILED]


def _perturbed_prediction(est, perturb):
    """Make the filter's prediction return a state the repair must catch (as round-off or a model failure
    could), leaving its sigma-point square root untouched."""
    predict = est._predict

    def wrapped(dt):
        predict(dt)
        perturb(est)

    est._predict = wrapped


def test_a_predicted_P_that_lost_definiteness_is_repaired_and_reported():
    """The prior is fine (no square-root repair), but the predicted P has a negative eigenvalue: it is projected
    onto the SPD matrices and the report says so."""
    est = TissueMotionEstimator(RigidNeedle())

    def negative(f):
        f.P = np.diag([1e-6, -1e-9])

    _perturbed_prediction(est, negative)
    rep = est.step(None, None)
    assert rep.repaired is True
    assert np.all(np.linalg.eigvalsh(est.covariance) > 0)
    assert len(est.log.repairs) == 1 and est.log.repairs[0].startswith("P not positive definite")


def test_a_non_finite_predicted_state_with_a_finite_P_is_reset_and_reported():
    est = TissueMotionEstimator(RigidNeedle())

    def nan_state(f):
        f.x = np.array([np.nan, 0.0])

    _perturbed_prediction(est, nan_state)
    rep = est.step(None, None)
    np.testing.assert_array_equal(est.state()[0], [0.0, 0.0])
    assert rep.repaired is True
    assert list(est.log.repairs) == ["non-finite state reset to the initial estimate"]
