"""The reactive law's contract on constructed geometries: its settings' bounds, the bevel misalignment angle, the
roll rate with its deadband fade and clipping, the weighted pseudo-inverse of eq. 14 and the step record.

The law reads only ``model.state`` (tip, unit tip direction, cutting point) and ``model.tip_jacobian()``, so a
stand-in holding a hand-made state and Jacobian gives exactly known references (the model's own solve is
exercised by ``test_reactive.py``).
"""

import math
from types import SimpleNamespace

import numpy as np
import pytest

from mpc_needle.control import reactive
from mpc_needle.control.protocol import StepRecord
from mpc_needle.control.reactive import ReactiveController, ReactiveSettings, bevel_misalignment
from mpc_needle.errors import ParameterError

#: Tip of the constructed needle, m, away from the origin and the world axes so that sign errors show.
TIP = np.array([0.011, -0.023, 0.052])
#: Tip axis (unit): tilted, with no zero component.
AXIS = np.array([0.3, -0.2, 1.0]) / np.linalg.norm([0.3, -0.2, 1.0])
#: Lateral unit vectors: E1 ⟂ AXIS, E2 = AXIS × E1, so angles about AXIS count from E1 toward E2.
E1 = np.cross(AXIS, [1.0, 0.0, 0.0]) / np.linalg.norm(np.cross(AXIS, [1.0, 0.0, 0.0]))
E2 = np.cross(AXIS, E1)
#: Bevel side of the constructed tip: 0.3 mm along E1, and 0.1 mm ahead along the axis (which must not count).
BEVEL = 3e-4 * E1 + 1e-4 * AXIS

#: Angles compare within 1e-11 rad: the geometry is built from coordinates of ~5 cm, whose round-off (~1e-17 m)
#: over lateral distances of at least 0.2 mm is ~1e-13 rad; distances compare to 1e-11 relative for the same reason.
ANGLE_TOL = 1e-11


class _Needle:
    """A stand-in for :class:`NeedleModel`: the state and the tip Jacobian the reactive law reads."""

    def __init__(self, cut_point=None, jacobian=None, tip=TIP, axis=AXIS):
        self.state = SimpleNamespace(tip=np.array(tip, float), tip_direction=np.array(axis, float),
                                     cut_point=np.array(TIP + BEVEL if cut_point is None else cut_point, float))
        self._J = np.eye(6) if jacobian is None else np.array(jacobian, float)

    def tip_jacobian(self):
        return self._J.copy()


def _target(angle, lateral_m, ahead_m=0.03):
    """A target ``ahead_m`` along the tip axis and ``lateral_m`` off it, ``angle`` rad about the axis from E1."""
    return TIP + ahead_m * AXIS + lateral_m * (math.cos(angle) * E1 + math.sin(angle) * E2)


# --------------------------------------------------------------------------------------------------- settings
#: (field, low, high, the allowed range as the error states it); every bound is inclusive.
BOUNDS = [("tip_speed_m_s", 1e-5, 0.05, "1e-05 <= tip_speed_m_s <= 0.05 m/s"),
          ("roll_gain_per_s", 0.0, 100.0, "0 <= roll_gain_per_s <= 100 1/s"),
          ("max_roll_rate_rad_s", 0.0, 10.0, "0 <= max_roll_rate_rad_s <= 10 rad/s"),
          ("rotation_scale_m", 1e-4, 1.0, "0.0001 <= rotation_scale_m <= 1 m"),
          ("roll_deadband_m", 0.0, 0.05, "0 <= roll_deadband_m <= 0.05 m")]


@pytest.mark.parametrize("name, low, high, allowed", BOUNDS)
def test_settings_accept_their_bounds(name, low, high, allowed):
    for value in (low, high):
        assert getattr(ReactiveSettings(**{name: value}), name) == value


@pytest.mark.parametrize("side", ["below", "above"])
@pytest.mark.parametrize("name, low, high, allowed", BOUNDS)
def test_settings_reject_the_next_number_beyond_a_bound_naming_field_range_and_unit(name, low, high, allowed, side):
    value = float(np.nextafter(low, -np.inf) if side == "below" else np.nextafter(high, np.inf))
    with pytest.raises(ParameterError) as err:
        ReactiveSettings(**{name: value})
    e = err.value
    assert (e.field, e.value, e.source, e.allowed) == (name, value, "reactive controller", allowed)
    assert str(e) == f"reactive controller: invalid {name} = {value!r}; allowed: {allowed}"


# ------------------------------------------------------------------------------------------ bevel misalignment
@pytest.mark.parametrize("angle", [0.0, 0.4, math.pi / 2, 2.5, -1.0, -2.9, math.pi])
@pytest.mark.parametrize("lateral_m", [2e-4, 7e-3])
def test_bevel_misalignment_of_constructed_geometries(angle, lateral_m):
    """The signed angle about the tip axis from the bevel side to the target, both projected on the plane ⟂ to
    the axis, and the target's distance from the axis; the axial parts of the bevel and the target do not count."""
    got, dist = bevel_misalignment(_Needle(), _target(angle, lateral_m))
    assert dist == pytest.approx(lateral_m, rel=ANGLE_TOL)
    # the angle is defined modulo 2π; π may come back as -π
    assert math.remainder(got - angle, 2 * math.pi) == pytest.approx(0.0, abs=ANGLE_TOL)


def test_bevel_misalignment_reads_the_bevel_from_the_cutting_point_relative_to_the_tip():
    """The same relative geometry anywhere in space gives the same angle (only differences of points count)."""
    shift = np.array([0.2, -0.1, 0.3])
    moved = _Needle(cut_point=TIP + shift + BEVEL, tip=TIP + shift)
    got, dist = bevel_misalignment(moved, _target(1.1, 3e-3) + shift)
    assert got == pytest.approx(1.1, abs=1e-10)  # coordinates of ~0.3 m: round-off ~1e-16 m / 3 mm
    assert dist == pytest.approx(3e-3, rel=1e-10)


@pytest.mark.parametrize("lateral_m", [0.0, 4e-10])
def test_a_target_on_the_tip_axis_has_no_direction_and_zero_angle(lateral_m):
    """On the axis (here within half a nanometre of it) the direction toward the target is undefined: angle 0."""
    got, dist = bevel_misalignment(_Needle(), _target(1.0, lateral_m))
    assert got == 0.0
    assert dist == pytest.approx(lateral_m, abs=1e-16)  # round-off of 5 cm coordinates, below 1e-16 m
    assert dist < 1e-9


@pytest.mark.parametrize("cut_point", [TIP, TIP + 2e-4 * AXIS], ids=["at the tip", "ahead on the axis"])
def test_a_bevel_with_no_lateral_side_gives_zero_angle(cut_point):
    """A symmetric tip (cutting point on the axis): the bevel has no direction, so there is nothing to roll."""
    got, dist = bevel_misalignment(_Needle(cut_point=cut_point), _target(1.3, 4e-3))
    assert got == 0.0
    assert dist == pytest.approx(4e-3, rel=ANGLE_TOL)


# -------------------------------------------------------------------------------------------------- roll rate
def _roll(angle, lateral_m, **settings):
    return ReactiveController(ReactiveSettings(**settings)).roll_rate(_Needle(), _target(angle, lateral_m))


@pytest.mark.parametrize("angle", [0.6, -1.2])
def test_roll_rate_is_the_gain_times_the_angle_beyond_the_deadband(angle):
    # 5 deadbands (2 mm) off the axis: no fade; 0.5/s x at most 1.2 rad stays below the 1 rad/s limit
    assert _roll(angle, 1e-2, roll_gain_per_s=0.5) == pytest.approx(0.5 * angle, rel=ANGLE_TOL)


@pytest.mark.parametrize("fraction", [0.25, 0.7])
def test_roll_gain_fades_linearly_inside_the_deadband(fraction):
    """The gain goes to zero as the target comes onto the axis: x (distance / deadband) inside it."""
    rate = _roll(0.8, fraction * 4e-3, roll_gain_per_s=0.5, roll_deadband_m=4e-3)
    assert rate == pytest.approx(0.5 * fraction * 0.8, rel=ANGLE_TOL)


def test_without_a_deadband_the_gain_does_not_fade():
    assert _roll(0.8, 1e-4, roll_gain_per_s=0.5, roll_deadband_m=0.0) == pytest.approx(0.4, rel=ANGLE_TOL)


@pytest.mark.parametrize("angle, expected", [(2.0, 0.3), (-2.0, -0.3)])
def test_roll_rate_is_clipped_to_its_limit_both_ways(angle, expected):
    assert _roll(angle, 1e-2, roll_gain_per_s=5.0, max_roll_rate_rad_s=0.3) == expected


def test_no_roll_for_a_target_on_the_axis():
    assert _roll(1.0, 0.0, roll_gain_per_s=5.0) == 0.0


# ---------------------------------------------------------------------------------------------------- command
def _jacobian(seed=0):
    """A well-conditioned 6x6 tip Jacobian: unit-scale translation columns, rotation columns of ~5 cm lever."""
    J = np.random.default_rng(seed).normal(size=(6, 6))
    J[:3, 3:] *= 0.05
    return J


def _weighted_min_norm(J, d, rhs, scale_m):
    """Textbook reference: the V of least |v|² + scale² |ω|² with [J_v; d·J_ω] V = rhs (Lagrange multipliers)."""
    A = np.vstack([J[:3], d @ J[3:]])
    Minv = np.diag([1.0, 1.0, 1.0] + [scale_m ** -2] * 3)
    return Minv @ A.T @ np.linalg.solve(A @ Minv @ A.T, rhs)


@pytest.mark.parametrize("scale_m", [0.02, 0.3])
@pytest.mark.parametrize("seed", [0, 1])
def test_command_moves_the_tip_toward_the_target_at_the_set_speed_with_the_least_weighted_base_motion(seed, scale_m):
    J = _jacobian(seed)
    needle = _Needle(jacobian=J)
    target = _target(0.9, 5e-3)
    ctrl = ReactiveController(ReactiveSettings(tip_speed_m_s=3e-3, rotation_scale_m=scale_m))
    V = ctrl.command(needle, target)
    assert V.shape == (6,)
    to_target = target - TIP
    v_t = 3e-3 * to_target / np.linalg.norm(to_target)
    roll = ctrl.roll_rate(needle, target)
    assert roll == pytest.approx(0.9, rel=ANGLE_TOL)  # 5 mm off the axis: the 1/s gain, unfaded, unclipped
    # the task holds: round-off of a 4x6 least-squares solve with condition number below 1e3 is ~1e-13 of the
    # right-hand side; allowed 1e-9 of it
    np.testing.assert_allclose(J[:3] @ V, v_t, rtol=0, atol=1e-9 * 3e-3)
    assert AXIS @ J[3:] @ V == pytest.approx(roll, abs=1e-9)
    # and of all the screws that do it, V is the one of least |v|² + (rotation_scale_m |ω|)²
    np.testing.assert_allclose(V, _weighted_min_norm(J, AXIS, np.r_[v_t, roll], scale_m), rtol=1e-9, atol=1e-15)


def test_command_for_a_target_at_the_tip_advances_along_the_tip_axis():
    J = _jacobian(2)
    V = ReactiveController().command(_Needle(jacobian=J), TIP.copy())
    assert np.all(np.isfinite(V))
    # no direction toward the target: the tip moves along its own axis at 2 mm/s (and does not roll)
    np.testing.assert_allclose(J[:3] @ V, 2e-3 * AXIS, rtol=0, atol=1e-9 * 2e-3)
    assert AXIS @ J[3:] @ V == pytest.approx(0.0, abs=1e-9)


def test_a_numerically_singular_task_direction_is_dropped_not_inverted():
    """A task row dependent on the others to 1e-13 (far below the Jacobian's own accuracy) would command ~1e10 m/s
    if inverted; the pseudo-inverse drops it, and the command is the least-norm one for the three other directions."""
    s = 0.02
    rng = np.random.default_rng(7)
    U = np.linalg.qr(rng.normal(size=(4, 4)))[0]
    Vt = np.linalg.qr(rng.normal(size=(6, 4)))[0].T  # 4 orthonormal rows
    sigma = np.array([1.0, 0.5, 0.2, 1e-13])
    W = np.diag([1.0, 1.0, 1.0, 1 / s, 1 / s, 1 / s])  # the law's weighting: V = W x, x of least norm
    A = U @ np.diag(sigma) @ Vt @ np.linalg.inv(W)  # task matrix whose weighted form has these singular values
    axis = np.array([0.0, 0.0, 1.0])  # tip axis along z: the roll row of the task is J[5]
    J = np.vstack([A[:3], rng.normal(size=(2, 6)), A[3]])
    cut = TIP + 3e-4 * np.array([1.0, 0.0, 0.0])
    needle = _Needle(cut_point=cut, jacobian=J, axis=axis)
    target = TIP + np.array([0.0, 5e-3, 0.03])  # 90° from the bevel: a 1 rad/s roll
    ctrl = ReactiveController(ReactiveSettings(rotation_scale_m=s))
    V = ctrl.command(needle, target)
    to_target = target - TIP
    rhs = np.r_[2e-3 * to_target / np.linalg.norm(to_target), ctrl.roll_rate(needle, target)]
    assert rhs[3] == pytest.approx(1.0)
    # truncated pseudo-inverse of the construction: the fourth singular direction dropped; the SVD recovers the
    # kept subspace to ~1e-13 / 0.2 relative, allowed 1e-9
    expected = W @ Vt[:3].T @ np.diag(1 / sigma[:3]) @ U[:, :3].T @ rhs
    np.testing.assert_allclose(V, expected, rtol=1e-9, atol=1e-12)
    assert np.linalg.norm(V[:3]) < 1.0  # m/s, not 1e10


@pytest.mark.filterwarnings("ignore:invalid value encountered:RuntimeWarning")  # numpy, on the way to the stop
def test_a_non_finite_command_raises_and_the_safe_command_stops():
    needle = _Needle(jacobian=_jacobian(3))
    target = np.array([np.nan, 0.0, 0.08])
    with pytest.raises(FloatingPointError, match=r"^reactive command is not finite$"):
        ReactiveController().command(needle, target)
    V, failed = ReactiveController().safe_command(needle, target)
    assert failed and np.array_equal(V, np.zeros(6))


@pytest.mark.filterwarnings("ignore:invalid value encountered:RuntimeWarning")  # numpy, on the way to the stop
def test_a_jacobian_with_inf_is_a_stop():
    J = _jacobian(3)
    J[2, 4] = np.inf
    V, failed = ReactiveController().safe_command(_Needle(jacobian=J), _target(0.5, 3e-3))
    assert failed and np.array_equal(V, np.zeros(6))


# ------------------------------------------------------------------------------------------------------- step
class _Clock:
    """perf_counter that advances 2 ms per call, from 100 s."""

    def __init__(self):
        self.t = 100.0

    def perf_counter(self):
        t, self.t = self.t, self.t + 2e-3
        return t


def test_step_records_the_command_and_its_duration(monkeypatch):
    monkeypatch.setattr(reactive, "time", _Clock())
    needle = _Needle(jacobian=_jacobian(4))
    target = _target(0.7, 4e-3)
    ctrl = ReactiveController()
    rec = ctrl.step(needle, target, np.zeros(6))
    assert isinstance(rec, StepRecord)
    assert np.array_equal(rec.command, ctrl.command(needle, target))
    assert rec.status == "reactive"
    # no solver: no iterations, no solve time, no predicted error (nan), no stretch constraints
    assert rec.iterations == 0 and type(rec.iterations) is int
    assert rec.solve_ms == 0.0 and type(rec.solve_ms) is float
    assert math.isnan(rec.predicted_axis_error_m)
    assert rec.stretch_limited is False
    # the step is timed by two perf_counter calls, 2 ms apart here: 1e3 * (100.002 - 100) ms, exact to the
    # round-off of differencing two numbers of 100 s (1.4e-14 s, i.e. 1.4e-11 ms)
    assert rec.step_ms == pytest.approx(2.0, abs=1e-10)


@pytest.mark.filterwarnings("ignore:invalid value encountered:RuntimeWarning")  # numpy, on the way to the stop
def test_a_failed_step_is_a_stop():
    rec = ReactiveController().step(_Needle(jacobian=_jacobian(4)), np.array([0.0, np.inf, 0.08]), np.zeros(6))
    assert rec.status == "reactive failed: stop"
    assert np.array_equal(rec.command, np.zeros(6))
    assert rec.iterations == 0 and rec.solve_ms == 0.0 and math.isnan(rec.predicted_axis_error_m)
    assert rec.step_ms >= 0.0


# ------------------------------------------------------------------------------------ degenerate directions
#: A tip at the origin with its axis along z: lateral offsets along x and y are then exact, so the thresholds
#: of the law (reactive.MIN_TARGET_DISTANCE_M, reactive.MIN_BEVEL_OFFSET_M) can be met exactly.
_ORIGIN, _Z = np.zeros(3), np.array([0.0, 0.0, 1.0])


def test_a_target_exactly_one_nanometre_off_the_axis_and_a_bevel_one_picometre_off_have_directions():
    """At the thresholds the directions are defined (below them they are not): bevel along +x, target along +y,
    a quarter turn counter-clockwise about +z."""
    assert (reactive.MIN_TARGET_DISTANCE_M, reactive.MIN_BEVEL_OFFSET_M) == (1e-9, 1e-12)
    needle = _Needle(cut_point=[1e-12, 0.0, 0.0], tip=_ORIGIN, axis=_Z)
    angle, dist = bevel_misalignment(needle, [0.0, 1e-9, 0.03])
    assert dist == 1e-9 and angle == pytest.approx(math.pi / 2, abs=ANGLE_TOL)
    # just below either threshold: no direction, angle 0
    assert bevel_misalignment(needle, [0.0, math.nextafter(1e-9, 0.0), 0.03])[0] == 0.0
    below = _Needle(cut_point=[math.nextafter(1e-12, 0.0), 0.0, 0.0], tip=_ORIGIN, axis=_Z)
    assert bevel_misalignment(below, [0.0, 1e-9, 0.03])[0] == 0.0


@pytest.mark.parametrize("distance, expected", [(1e-9, [1.0, 0.0, 0.0]),
                                                (math.nextafter(1e-9, 0.0), [0.0, 0.0, 1.0])],
                         ids=["at 1 nm: toward it", "below 1 nm: straight on"])
def test_a_target_a_nanometre_from_the_tip_is_driven_toward_below_that_the_tip_goes_straight_on(distance, expected):
    """With J = I the commanded tip velocity is the base's linear velocity: 2 mm/s toward a target 1 nm from the
    tip along +x, and along the tip's own direction (+z) for a target closer than that."""
    V = ReactiveController().command(_Needle(tip=_ORIGIN, axis=_Z), [distance, 0.0, 0.0])
    np.testing.assert_allclose(V[:3], 2e-3 * np.array(expected), rtol=0, atol=1e-15)
