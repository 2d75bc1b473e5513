"""Generated code vs CasADi's VM, vs an independent dense KKT solve, and the exact Jacobian vs finite differences."""

import numpy as np
import pytest

from mpc_needle import NeedleModel, run_steps
from mpc_needle.model.reference_kkt import solve_kkt

from ...helpers import rotation_about


@pytest.fixture(scope="module")
def scenario2(chiba, gelatin, chiba_functions):
    m = NeedleModel(chiba, gelatin, functions=chiba_functions)
    run_steps(m, "insert:0.02,shift-y:0.002,insert:0.0633")  # ends mid cut-segment, tip cutting
    return m


def _rel(a, b):
    return np.abs(np.asarray(a) - np.asarray(b)).max() / max(np.abs(b).max(), 1e-300)


def test_compiled_matches_vm(scenario2, chiba, gelatin):
    vm = NeedleModel(chiba, gelatin, backend="vm")
    z = scenario2.inputs
    for f_c, f_v in ((scenario2.functions.shape, vm.functions.shape),
                     (scenario2.functions.tip_jacobian, vm.functions.tip_jacobian)):
        a = np.asarray(f_c(z)).ravel()
        b = np.asarray(f_v(z)).ravel()
        # same expression graph, compiled vs interpreted: only the order of floating
        # point operations may differ (gcc -O2 without fast-math keeps it); 1e-10 relative
        assert _rel(a, b) < 1e-10


def test_matches_dense_kkt_of_eq_8(scenario2):
    assert scenario2.state.inserted_length_m > scenario2.cut_path.length  # the open piece is active
    ref = solve_kkt(scenario2.layout, scenario2.inputs)
    # two exact solves of the same quadratic program (B-spline basis + banded LDL vs
    # monomials + explicit constraints + dense LU): agreement to round-off, 1e-9 relative
    assert _rel(scenario2.polynomial_coefficients(), ref.coefficients) < 1e-9
    assert _rel(scenario2.state.tip, ref.tip) < 1e-12


def test_energy_minimal(scenario2):
    """Perturbing the coefficients within the constraints (A δ = 0) never lowers the energy."""
    from scipy.linalg import null_space

    ref = solve_kkt(scenario2.layout, scenario2.inputs)
    A, H, g = ref.constraints, ref.hessian, ref.gradient
    m = ref.solution
    assert np.abs(A @ m - ref.constraint_rhs).max() < 1e-10  # feasible (metres / unit directions)
    Z = null_space(A)
    rng = np.random.default_rng(1)

    def energy(x):
        return 0.5 * x @ H @ x - g @ x

    e0 = energy(m)
    for scale in (1e-6, 1e-4, 1e-2):
        for _ in range(20):
            d = Z @ rng.normal(size=Z.shape[1])
            d *= scale / np.abs(d).max()
            # E(m + d) − E(m) = ½ dᵀ H d > 0 exactly at the minimiser; compare with
            # round-off of e0 (relative 1e-12) to allow for floating point
            assert energy(m + d) - e0 > -1e-12 * abs(e0)


def _fd_jacobian(model: NeedleModel, eps_t=1e-6, eps_r=1e-6) -> np.ndarray:
    p, R = model.position, model.rotation
    d_b = R[:, 2]
    d_t = model.state.tip_direction
    J = np.zeros((6, 6))
    for k in range(6):
        e = np.zeros(3)
        if k < 3:
            e[k] = eps_t
            plus, minus = model.peek(p + e, R), model.peek(p - e, R)
            h = eps_t
        else:
            e[k - 3] = 1.0
            plus = model.peek(p, rotation_about(e, eps_r) @ R)
            minus = model.peek(p, rotation_about(e, -eps_r) @ R)
            h = eps_r
        J[:3, k] = (plus.tip - minus.tip) / (2 * h)
        dd = (plus.tip_direction - minus.tip_direction) / (2 * h)
        J[3:, k] = np.cross(d_t, dd) + d_t * (d_b @ e if k >= 3 else 0.0)
    return J


@pytest.mark.parametrize("phase", ["cutting", "after-shift"])
def test_jacobian_matches_central_differences(make_chiba, phase):
    m = make_chiba()
    run_steps(m, "insert:0.0437" if phase == "cutting" else "insert:0.04,shift-x:0.001,rotate:30")
    J = m.tip_jacobian()
    J_fd = _fd_jacobian(m)
    # central differences with 1e-6 steps: truncation ~ (1e-6)² relative, round-off
    # ~ 1e-16 / 1e-6; 1e-6 of each column's norm leaves margin for both
    scale = np.linalg.norm(J, axis=0)
    assert np.all(np.abs(J - J_fd) <= 1e-6 * scale + 1e-12)
    # the insertion column is dominated by the axial motion; the bevel makes the tip drift
    assert J[2, 2] == pytest.approx(1.0, abs=0.01)
