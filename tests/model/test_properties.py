"""Properties (hypothesis) of the shape solve (issue 6).

* For any needle, tissue and base motion within the documented ranges the
  shape solve is finite, its energy is ≥ 0 and it is the constrained
  minimiser of that energy (perturbations within the linear constraints never
  lower it).
* Rigid-body invariance: the same insertion in a rotated and translated world
  (base poses, surface, hence cut path) gives the rotated and translated shape.
* The compiled functions and CasADi's VM agree on drawn states (whole runs on
  both, and the determinism of seeded runs: ``tests/experiments/test_determinism.py``).

Layouts: the compiled functions depend on the layout (segment count n, order
r, Gauss points), not on the needle.  With n = 13 and h_T = L / 130 every
needle length gets the layout of the default chiba-22g discretisation
(13, 3, 10, 4, 2), so the fast properties reuse its compiled functions for any
L; other orders and segment counts run on CasADi's VM (no compilation).

Examples are derandomised and there is no example database, so every run (and
CI) draws the same examples.  Two bugs found here are fixed and kept as
regression tests: orders 8-9 crashed the interpreter (now refused, r <= 7),
and an empty cut path was sampled at the world origin (now the entry point).
"""

from __future__ import annotations

import math
import subprocess
import sys
from dataclasses import dataclass
from typing import Callable

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from scipy.linalg import null_space
from scipy.spatial.transform import Rotation

from mpc_needle import NeedleModel, NeedleParams, TissueParams
from mpc_needle.errors import ParameterError
from mpc_needle.model.codegen.layout import ShapeLayout
from mpc_needle.model.geometry import exp_so3
from mpc_needle.model.params import KT_MAX, MAX_ORDER, Discretisation, TissueLayer
from mpc_needle.model.reference_kkt import fixed_cut_energy

from ..helpers import examples_settings, vm_for

#: Unit round-off of float64.
U = np.finfo(float).eps / 2


# --------------------------------------------------------------------------- strategies
def _log_uniform(lo: float, hi: float) -> st.SearchStrategy[float]:
    """Floats in [lo, hi], uniform in log10 (the parameters span orders of magnitude)."""
    return st.floats(math.log10(lo), math.log10(hi)).map(lambda x: 10.0 ** x)


@st.composite
def needles(draw: st.DrawFn) -> NeedleParams:
    """Needles in the ranges the needle files accept: L ≤ 0.5 m, E 1e9–1e12 Pa, OD 0.1–5 mm, 0 ≤ ID < OD,
    bevel or symmetric tip (the tip angle does not enter the model)."""
    od = draw(_log_uniform(1e-4, 5e-3))
    return NeedleParams(
        name="drawn",
        youngs_modulus_pa=draw(_log_uniform(1e9, 1e12)),
        outer_diameter_m=od,
        inner_diameter_m=od * draw(st.sampled_from([0.0, 0.5, 0.9]) | st.floats(0.0, 0.95)),
        length_m=draw(st.floats(0.04, 0.5)),
        tip=draw(st.sampled_from(["bevel", "symmetric"])),
        tip_angle_deg=draw(st.floats(1.0, 89.0)),
    )


@st.composite
def tissues(draw: st.DrawFn, max_stiffness: float = KT_MAX) -> TissueParams:
    """One to three layers, K_T log-uniform in [1, max_stiffness] N/m² (KT_MAX by default), thicknesses
    1 mm–5 cm."""
    count = draw(st.integers(1, 3))
    layers = []
    for i in range(count):
        thickness = math.inf if i == count - 1 else draw(st.floats(1e-3, 0.05))
        layers.append(TissueLayer(draw(_log_uniform(min(1.0, max_stiffness), max_stiffness)), thickness))
    return TissueParams("drawn", tuple(layers))


#: Largest K_T h⁴ / EI (tissue over bending stiffness on one needle segment) of the well-posed regime.
#: Beyond ~1e4 the linear model runs away while inserting (paths of metres to kilometres for a 0.1 m
#: insertion) and amplifies round-off; the chiba-22g at KT_MAX has 5, a 30G steel needle there ~100.
WELL_POSED_RATIO = 1e3


@st.composite
def well_posed(draw: st.DrawFn) -> tuple[NeedleParams, TissueParams]:
    """A needle and a tissue with K_T h⁴ / EI <= WELL_POSED_RATIO on the default-layout segments h = L / 13."""
    needle = draw(needles())
    h = needle.length_m / 13
    return needle, draw(tissues(min(KT_MAX, WELL_POSED_RATIO * needle.bending_stiffness_nm2 / h ** 4)))


@dataclass(frozen=True)
class Move:
    """One base move: ``insert`` (``amount`` m along the shaft), ``shift`` (``amount``, ``second`` m along
    base x and y), ``rotate`` (``amount`` deg about the shaft) or ``tilt`` (``amount`` deg about the base
    point, about the axis ⟂ the shaft at ``second`` deg from base x)."""

    kind: str
    amount: float
    second: float = 0.0


@dataclass(frozen=True)
class Insertion:
    """A base trajectory: pivot the straight needle about its tip on the surface to ``tilt_deg`` (toward
    ``azimuth_deg``) and ``roll_deg``, insert ``depth_fraction`` of the needle, then apply ``moves``."""

    tilt_deg: float
    azimuth_deg: float
    roll_deg: float
    depth_fraction: float
    moves: tuple[Move, ...]


#: Deepest insertion drawn, as a fraction of the needle length ("most of the needle").
MAX_DEPTH_FRACTION = 0.9


#: Largest angle between the shaft and the surface normal ("sensible insertion angles"), degrees.
MAX_TILT_DEG = 40.0


_moves = st.one_of(
    st.builds(Move, st.just("insert"), st.floats(-0.01, 0.04)),
    st.builds(Move, st.just("shift"), st.floats(-2e-3, 2e-3), st.floats(-2e-3, 2e-3)),
    st.builds(Move, st.just("rotate"), st.floats(-180.0, 180.0)),
    st.builds(Move, st.just("tilt"), st.floats(-5.0, 5.0), st.floats(0.0, 360.0)),
)


insertions = st.builds(
    Insertion,
    tilt_deg=st.sampled_from([0.0, 30.0]) | st.floats(0.0, 30.0),
    azimuth_deg=st.floats(0.0, 360.0),
    roll_deg=st.floats(-180.0, 180.0),
    depth_fraction=st.sampled_from([0.0, MAX_DEPTH_FRACTION]) | st.floats(0.0, MAX_DEPTH_FRACTION),
    moves=st.lists(_moves, max_size=3).map(tuple),
)


def _rot(axis: np.ndarray, deg: float) -> np.ndarray:
    """Rotation by ``deg`` degrees about the unit vector ``axis``."""
    return exp_so3(np.asarray(axis, float) * math.radians(deg))


def trajectory(length_m: float, ins: Insertion) -> list[list[tuple[np.ndarray, np.ndarray]]]:
    """Base poses in the default world (surface z = 0, normal +z), grouped by move; increments of at most
    0.5 mm or 2°, like :func:`mpc_needle.run_steps`.  The first group pivots the needle (nothing cut), the
    second inserts it.  Increments that would go deeper than MAX_DEPTH_FRACTION of the needle or tilt the shaft
    beyond MAX_TILT_DEG are dropped (the motion stops there)."""
    normal = np.array([0.0, 0.0, 1.0])
    a = math.radians(ins.azimuth_deg)
    R = _rot([-math.sin(a), math.cos(a), 0.0], ins.tilt_deg) @ _rot(normal, ins.roll_deg)
    p = -length_m * R[:, 2]  # tip on the surface point (origin)
    groups: list[list[tuple[np.ndarray, np.ndarray]]] = [[(p, R)]]

    def admissible(p1: np.ndarray, R1: np.ndarray) -> bool:
        cos = R1[2, 2]
        if cos < math.cos(math.radians(MAX_TILT_DEG)):
            return False
        return length_m - (-p1[2] / cos) <= MAX_DEPTH_FRACTION * length_m

    def translate(direction: np.ndarray, distance: float) -> None:
        nonlocal p
        count = max(1, math.ceil(abs(distance) / 0.5e-3))
        group = []
        for _ in range(count):
            p1 = p + distance / count * direction
            if not admissible(p1, R):
                break
            p = p1
            group.append((p, R))
        groups.append(group)

    def turn(axis: np.ndarray, deg: float) -> None:
        nonlocal R
        count = max(1, math.ceil(abs(deg) / 2.0))
        group = []
        for _ in range(count):
            R1 = _rot(axis, deg / count) @ R
            if not admissible(p, R1):
                break
            R = R1
            group.append((p, R))
        groups.append(group)

    translate(R[:, 2], ins.depth_fraction * length_m)
    for mv in ins.moves:
        if mv.kind == "insert":
            translate(R[:, 2], mv.amount)
        elif mv.kind == "shift":
            d = mv.amount * R[:, 0] + mv.second * R[:, 1]
            translate(d / max(np.linalg.norm(d), 1e-300), float(np.linalg.norm(d)))
        elif mv.kind == "rotate":
            turn(R[:, 2], mv.amount)
        else:
            b = math.radians(mv.second)
            turn(math.cos(b) * R[:, 0] + math.sin(b) * R[:, 1], mv.amount)
    return [g for g in groups if g]


def default_layout_discretisation(length_m: float) -> Discretisation:
    """Discretisation giving the default chiba-22g layout (13, 3, 10, 4, 2) for any needle length."""
    return Discretisation(segments=13, order=3, cut_segment_length_m=length_m / 130)


# --------------------------------------------------------------------------- energy checks
#: Tolerance on the energy, in units of u · (sum of the magnitudes of its terms): see _check_minimiser.
ENERGY_ROUNDING = 64.0


_NULL_SPACES: dict[tuple[int, int], np.ndarray] = {}


def _null_space(As: np.ndarray, key: tuple[int, int]) -> np.ndarray:
    """Orthonormal null-space basis of the constraints in scaled coefficients, cached per (n, r).

    In scaled coefficients the rows differ between needle lengths only by the factors h^-d of
    the derivative order d, which leave the null space unchanged; the SVD (~0.1 s) runs once.
    """
    Z = _NULL_SPACES.get(key)
    if Z is None:
        Z = _NULL_SPACES[key] = null_space(As / np.abs(As).max(axis=1, keepdims=True))
    # the cached basis satisfies these constraints to round-off of each row's size
    assert np.all(np.abs(As @ Z).max(axis=1) <= 1e-12 * np.abs(As).sum(axis=1))
    return Z


def _check_minimiser(model: NeedleModel, rng: np.random.Generator) -> None:
    """Finite state, E ≥ 0, and E(m + δ) ≥ E(m) for δ in the null space of the constraints, several scales."""
    state = model.state
    for v in (state.control, state.tip, state.tip_direction, state.cut_point):
        assert np.all(np.isfinite(v))
    energy = fixed_cut_energy(model.layout, model.inputs, state.cut_point)
    A, b = energy.constraints, energy.constraint_rhs
    # Work in metres: the monomial coefficient of (s - s_i)^p times h^p (D undoes it), so that
    # every coefficient and every perturbation has the same unit whatever h and p.
    n, r = model.layout.segments, model.layout.order
    D = (model.needle.length_m / n) ** -np.tile(np.arange(r + 1.0), 3 * n)
    m = model.polynomial_coefficients().ravel()
    scaled = m / D
    size = max(np.abs(scaled).max(), 1e-300)
    As = A * D
    # feasible: the coefficients come from the control points by an exact change of basis, so
    # each carries round-off of a few u of the largest one; a row adds up |row| of them
    resid = np.abs(As @ scaled - b)
    assert np.all(resid <= ENERGY_ROUNDING * U * (np.abs(As).sum(axis=1) * size + np.abs(b)))

    def magnitude(x: np.ndarray) -> float:
        # sum of the magnitudes of the terms E is computed from
        return float(0.5 * np.abs(x) @ np.abs(energy.hessian) @ np.abs(x) + np.abs(energy.gradient) @ np.abs(x)
                     + abs(energy.constant))

    # E = ½ mᵀHm − gᵀm + c is a sum of squares computed with cancellation between its terms:
    # each evaluation is exact up to a few u times the sum of the magnitudes of the terms
    # (dot products of length 3n(r+1) ≈ 150 accumulate at most that many u, typically ~√150 u);
    # ENERGY_ROUNDING = 64 covers that with margin.  The solve itself is exact up to round-off:
    # its error moves E only at second order (∇E ⟂ the constraint set at the minimiser).
    e0 = energy(m)
    tol0 = ENERGY_ROUNDING * U * magnitude(m)
    assert e0 >= -tol0, f"negative energy {e0:.3e} J (tolerance {tol0:.1e})"
    Z = _null_space(As, (n, r))
    for scale in (1e-6, 1e-4, 1e-2):
        for _ in range(4):
            d = Z @ rng.normal(size=Z.shape[1])
            d *= scale * size / np.abs(d).max()
            e1 = energy(m + D * d)
            tol = ENERGY_ROUNDING * U * (magnitude(m) + magnitude(m + D * d))
            assert e1 - e0 >= -tol, f"E(m + δ) - E(m) = {e1 - e0:.3e} J < -{tol:.1e} at scale {scale}"


def _run(model: NeedleModel, groups: list[list[tuple[np.ndarray, np.ndarray]]],
         after_move: Callable[[NeedleModel], None] | None = None,
         transform: tuple[np.ndarray, np.ndarray] | None = None) -> None:
    """Apply the pose groups to the model (in the world moved by ``transform`` = (Q, t) if given)."""
    Q, t = transform if transform is not None else (np.eye(3), np.zeros(3))
    for group in groups:
        for p, R in group:
            model.update(Q @ p + t, Q @ R)
        if after_move is not None:
            after_move(model)


# --------------------------------------------------------------------------- properties
@examples_settings(40)
@given(needle=needles(), tissue=tissues(), ins=insertions, bevel=st.sampled_from(["+x", "-x", "+y", "-y"]))
def test_shape_is_finite_nonnegative_and_the_constrained_minimiser(chiba_functions, needle: NeedleParams,
                                                                   tissue: TissueParams, ins: Insertion,
                                                                   bevel: str) -> None:
    """Any needle, tissue and base motion (default layout, compiled): checked after every move."""
    model = NeedleModel(needle, tissue, default_layout_discretisation(needle.length_m), bevel_direction=bevel,
                        functions=chiba_functions)
    rng = np.random.default_rng(0)
    _run(model, trajectory(needle.length_m, ins), lambda m: _check_minimiser(m, rng))


def test_energy_includes_its_constant_term(chiba_functions) -> None:
    """fixed_cut_energy is the full energy: zero for a straight needle along a straight cut (here tilted by
    20°, stopped mid cut segment so the open piece is active), positive once the bevel bends it."""
    for tip, expect_zero in (("symmetric", True), ("bevel", False)):
        needle = NeedleParams("n", 2e11, 0.7e-3, 0.48e-3, 0.126, tip, 25.0)
        model = NeedleModel(needle, TissueParams.uniform(3203.0), default_layout_discretisation(0.126),
                            functions=chiba_functions)
        ins = Insertion(20.0, 0.0, 0.0, 0.0437 / 0.126, ())
        _run(model, trajectory(0.126, ins))
        assert model.state.inserted_length_m > model.cut_path.length  # cutting: the open piece is active
        energy = fixed_cut_energy(model.layout, model.inputs, model.state.cut_point)
        m = model.polynomial_coefficients().ravel()
        e = energy(m)
        # both terms vanish exactly; what is left is the cancellation of ½mᵀHm, gᵀm and c
        # (~0.05 J each here), bounded as in _check_minimiser
        bound = ENERGY_ROUNDING * U * (abs(0.5 * m @ energy.hessian @ m) + abs(energy.gradient @ m) + energy.constant)
        assert (abs(e) <= bound) if expect_zero else (e > 1e3 * bound)


#: Other layouts: (segments n, order r, Gauss points per segment q); the (26, 5, 10) one is the tracking
#: plant's, compiled for the tracking tests; the others run on the VM (built in ~0.3-0.7 s each).
OTHER_LAYOUTS = [(26, 5, 10), (4, 3, 20), (6, 4, 6), (3, 7, 8)]


@examples_settings(12)
@given(needle=needles(), tissue=tissues(), ins=insertions, which=st.sampled_from(OTHER_LAYOUTS))
def test_minimiser_on_other_layouts(tracking_functions, needle: NeedleParams, tissue: TissueParams,
                                    ins: Insertion, which: tuple[int, int, int]) -> None:
    """Orders 3–7, 3–26 segments: the same checks after every move (orders 8 and 9: see below)."""
    n, order, q = which
    disc = Discretisation(segments=n, order=order, cut_segment_length_m=needle.length_m / (n * q))
    layout = ShapeLayout.for_needle(n, order, needle.length_m, disc.cut_segment_length_m)
    plant = tracking_functions[1]
    model = NeedleModel(needle, tissue, disc, functions=plant if plant.layout == layout else vm_for(layout))
    rng = np.random.default_rng(0)
    _run(model, trajectory(needle.length_m, ins), lambda m: _check_minimiser(m, rng))


@pytest.mark.parametrize("order", [8, 9])
def test_orders_the_basis_cannot_build_are_refused(order: int) -> None:
    """Orders 8 and 9 crashed the interpreter in scipy's FITPACK (degree <= 5 only); they are refused."""
    with pytest.raises(ParameterError, match="order"):
        Discretisation(order=order)


def test_highest_accepted_order_builds() -> None:
    """r = MAX_ORDER builds its basis (in a subprocess, so that a crash cannot take the test run down)."""
    code = f"from mpc_needle.model.codegen.spline_basis import spline_basis; spline_basis(2, {MAX_ORDER})"
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, timeout=120)
    assert proc.returncode == 0, f"exit status {proc.returncode}"


# ----------------------------------------------------------------- rigid-body invariance
rotations = st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(-1, 1), st.floats(-math.pi, math.pi)).filter(
    lambda v: v[0] ** 2 + v[1] ** 2 + v[2] ** 2 > 1e-2).map(
    lambda v: Rotation.from_rotvec(np.array(v[:3]) / np.linalg.norm(v[:3]) * v[3]).as_matrix())


translations = st.tuples(*[st.floats(-0.5, 0.5)] * 3).map(np.array)


@examples_settings(30)
@given(pair=well_posed(), ins=insertions.filter(lambda i: i.depth_fraction >= 0.02), Q=rotations, t=translations,
       offset=st.tuples(*[st.floats(-5e-3, 5e-3)] * 3).map(np.array))
def test_rigid_motion_of_the_world_moves_the_solution(chiba_functions, pair: tuple[NeedleParams, TissueParams],
                                                      ins: Insertion, Q: np.ndarray, t: np.ndarray,
                                                      offset: np.ndarray) -> None:
    """Base poses, surface (and so the cut path) and tissue translation rotated by Q and moved by t.

    Something is cut (at least 2 % of the needle inserted): with the tip exactly on the surface the
    Jacobian is one-sided (L_free is clamped to L), so round-off would pick the side.  The state before
    the first cut is covered by test_no_cut_yet_does_not_depend_on_the_world_origin (a translation;
    it depended on the world origin until the empty cut path was sampled at the entry point).  The needle-tissue
    pair is well posed (K_T h⁴ / EI <= WELL_POSED_RATIO; beyond it the insertion runs away and
    amplifies round-off).
    """
    needle, tissue = pair
    disc = default_layout_discretisation(needle.length_m)
    a = NeedleModel(needle, tissue, disc, functions=chiba_functions)
    b = NeedleModel(needle, tissue, disc, functions=chiba_functions, surface_point=t, surface_normal=Q[:, 2])
    groups = trajectory(needle.length_m, ins)
    _run(a, groups)
    _run(b, groups, transform=(Q, t))
    a.tissue_offset, b.tissue_offset = offset, Q @ offset
    a.refresh(), b.refresh()
    assert a.cut_path.count and b.cut_path.count
    L = needle.length_m
    s = np.linspace(0.0, L, 27)
    pa = a.points(s)
    # every operation is equivariant, so only round-off differs.  The bending matrix of n = 13
    # segments has a condition number ~ n⁴ ≈ 3e4, so a solve carries ~3e4 u ≈ 3e-12 of the size
    # of the coordinates (|t| + |p|); the cut path passes it on without growth in the well-posed
    # regime (measured: at most 6e-12 over ~800 random examples).  1e-10 leaves 15× margin.
    size = np.abs(t).max() + np.abs(pa).max() + L
    assert np.abs(b.points(s) - (pa @ Q.T + t)).max() <= 1e-10 * size
    # the unit tangent: the same relative round-off over a segment of h >= 3 mm, ≤ 1e-9
    assert np.abs(b.state.tip_direction - Q @ a.state.tip_direction).max() <= 1e-9
    la, Pa = a.cut_path_points()
    lb, Pb = b.cut_path_points()
    assert la.shape == lb.shape
    assert np.abs(la - lb).max(initial=0.0) <= 1e-10 * size
    assert np.abs(Pb - (Pa @ Q.T + t)).max(initial=0.0) <= 1e-10 * size
    # the tip Jacobian maps world screws to world screws: J' = diag(Q, Q) J diag(Q, Q)ᵀ; its
    # entries are derivatives of the same solves, with the same relative round-off (1e-8 of the
    # largest entry: measured at most 6e-11)
    G = np.kron(np.eye(2), Q)
    Ja, Jb = a.tip_jacobian(), b.tip_jacobian()
    assert np.abs(Jb - G @ Ja @ G.T).max() <= 1e-8 * max(1.0, np.abs(Ja).max())


@pytest.mark.parametrize("offset", [(0.0, 0.0, 0.0), (0.0, 0.0, -0.002), (0.002, 0.0, 0.0)])
def test_no_cut_yet_does_not_depend_on_the_world_origin(make_chiba, offset: tuple[float, float, float]) -> None:
    """Nothing cut, tissue translated by ``offset``: the same as in the default world, 5 cm away."""
    t = np.array([0.0, 0.0, 0.05])
    a, b = make_chiba(), make_chiba(surface_point=t)
    for model in (a, b):
        model.tissue_offset = offset
        model.refresh()
    # a pure translation of the world: the tolerances of the rigid-motion property above
    size = np.abs(t).max() + np.abs(a.state.control).max() + a.needle.length_m
    assert np.abs(b.state.control - (a.state.control + t)).max() <= 1e-10 * size
    Ja = a.tip_jacobian()
    assert np.abs(b.tip_jacobian() - Ja).max() <= 1e-8 * max(1.0, np.abs(Ja).max())


# --------------------------------------------------------------------------- compiled and VM functions
@examples_settings(10)
@given(needle=needles(), tissue=tissues(), ins=insertions)
def test_compiled_and_vm_functions_agree_on_drawn_states(chiba_functions, needle: NeedleParams, tissue: TissueParams,
                                                         ins: Insertion) -> None:
    """The generated C code and CasADi's VM evaluate the same expression graph at the same inputs."""
    model = NeedleModel(needle, tissue, default_layout_discretisation(needle.length_m), functions=chiba_functions)
    vm = vm_for(chiba_functions.layout)

    def compare(m: NeedleModel) -> None:
        z = m.inputs
        for f_c, f_v in ((chiba_functions.shape, vm.shape), (chiba_functions.tip_jacobian, vm.tip_jacobian)):
            a, b = np.asarray(f_c(z)).ravel(), np.asarray(f_v(z)).ravel()
            # same graph, only the order of floating-point operations may differ (gcc -O1,
            # no fast-math): 1e-10 of the output's magnitude, as in test_generated_code
            assert np.abs(a - b).max() <= 1e-10 * max(np.abs(b).max(), 1e-300)

    _run(model, trajectory(needle.length_m, ins), compare)
