"""Dense numpy solve of the paper's formulation (eq. 8), for checks and benchmarks.

This is an independent implementation of the same model: the unknowns are the
monomial coefficients of every segment (paper eq. 2, all three coordinates:
3 n (r + 1) unknowns), the continuity and base constraints are explicit rows
of A m = b, and the KKT system is solved densely with numpy.  It shares only
the quadrature stations and the packed input layout with the generated code.
:func:`fixed_cut_energy` evaluates the full energy (with its constant term)
of any coefficients for a given cut path, for minimality and sign checks.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .codegen.layout import ShapeLayout
from .codegen.quadrature import NUMPY, gauss_legendre, stations


@dataclass(frozen=True)
class ReferenceSolution:
    """Result of :func:`solve_kkt`.

    Attributes
    ----------
    coefficients : ndarray, shape (n, 3, r + 1)
        Monomial coefficients per segment, ascending powers of (s - s_i), m.
    tip, tip_direction : ndarray, shape (3,)
    energy : float
        Bending + tissue energy at the solution, J (up to the constant term).
    hessian, gradient : ndarray
        The energy for the cut path this solution creates (open piece ending at
        its own cutting point) is ``½ mᵀ H m − gᵀ m`` (+ const) in the stacked
        coefficients m; the solution minimises it.
    constraints, constraint_rhs : ndarray
        A and b of A m = b (base pose and C0–C2 continuity).
    solution : ndarray
        The stacked coefficients m.
    """

    coefficients: np.ndarray
    tip: np.ndarray
    tip_direction: np.ndarray
    energy: float
    hessian: np.ndarray
    gradient: np.ndarray
    constraints: np.ndarray
    constraint_rhs: np.ndarray
    solution: np.ndarray


def _powers(x: float | np.ndarray, r: int, derivative: int = 0) -> np.ndarray:
    x = np.asarray(x, float)
    out = np.zeros(x.shape + (r + 1,))
    for p in range(derivative, r + 1):
        c = 1.0
        for k in range(derivative):
            c *= p - k
        out[..., p] = c * x ** (p - derivative)
    return out


@dataclass(frozen=True)
class FixedCutEnergy:
    """The energy E_B + E_T of :func:`fixed_cut_energy` as a quadratic in the stacked coefficients m.

    ``E(m) = ½ mᵀ H m − gᵀ m + constant`` (J) with the whole cut path fixed,
    the open piece ending at a given cutting point.  Nothing is dropped: E is
    the full energy, a sum of squares (≥ 0 for every m).

    Attributes
    ----------
    hessian, gradient : ndarray
        H (symmetric positive semi-definite) and g.
    constant : float
        ½ ∫ K_T ‖c_T‖² over the inserted part, J.
    constraints, constraint_rhs : ndarray
        A and b of A m = b (base pose and C0–C2 continuity).
    """

    hessian: np.ndarray
    gradient: np.ndarray
    constant: float
    constraints: np.ndarray
    constraint_rhs: np.ndarray

    def __call__(self, m: np.ndarray) -> float:
        """E(m), J, for stacked monomial coefficients m (``coefficients.ravel()``, shape (3 n (r + 1),))."""
        m = np.asarray(m, float)
        return float(0.5 * m @ self.hessian @ m - self.gradient @ m + self.constant)


@dataclass(frozen=True)
class _Assembly:
    """The quadratic program of :func:`solve_kkt` before it is solved (see the comments there)."""

    H: np.ndarray
    g: np.ndarray
    T: np.ndarray
    g_tip: np.ndarray
    A: np.ndarray
    rhs: np.ndarray
    delta: np.ndarray
    tip_row: np.ndarray
    shape: tuple[int, int, int]  # n, r, r + 1
    h: float
    constant_regular: float
    open_weights: np.ndarray  # Σ w (1 - t)², Σ w t (1 - t), Σ w t² over the open stations
    open_node: np.ndarray


def _assemble(layout: ShapeLayout, z: np.ndarray) -> _Assembly:
    """Hessian, gradients, constant terms and constraints of the energy for the packed input ``z``."""
    f = {k: z[s] for k, s in layout.inputs.items()}
    n, r = layout.segments, layout.order
    L = float(f["length"][0])
    EI = float(f["bending_stiffness"][0])
    h = L / n
    p_b = f["base_position"]
    R = f["base_rotation"].reshape(3, 3)
    d_b = R[:, 2]
    normal = f["surface_normal"]
    lam = normal @ (f["surface_point"] - p_b) / (normal @ d_b)
    L_free = min(max(lam, 0.0), L)
    l_open = float(f["open_start"][0])
    delta = R @ f["cut_offset"]
    P_J = f["open_node"]
    st = stations(L, L_free, l_open, n, layout.open_segments, gauss_legendre(layout.regular_points),
                  gauss_legendre(layout.open_points), NUMPY)
    nc = r + 1
    nv = 3 * n * nc  # variable index: ((i * 3) + c) * nc + p

    def var(i: int, c: int) -> slice:
        return slice((i * 3 + c) * nc, (i * 3 + c + 1) * nc)

    H = np.zeros((nv, nv))
    g = np.zeros(nv)
    # bending energy: EI ∫ (c'')² ds, exact per segment in x = s - s_i ∈ [0, h]
    p = np.arange(nc)
    a, b = np.meshgrid(p, p, indexing="ij")
    with np.errstate(divide="ignore", invalid="ignore"):
        gram = np.where((a >= 2) & (b >= 2),
                        a * (a - 1) * b * (b - 1) * h ** np.maximum(a + b - 3, 0) / np.maximum(a + b - 3, 1), 0.0)
    for i in range(n):
        for c in range(3):
            H[var(i, c), var(i, c)] += EI * gram
    # tissue energy on regular stations
    cut = f["cut_points"].reshape(-1, 3)
    k_reg = f["stiffness_regular"]
    q = layout.regular_points
    constant_regular = 0.0  # ½ Σ w |c_T|² on the regular stations
    for i in range(n):
        for k in range(q):
            j = i * q + k
            w = st.w_regular[i, k] * k_reg[j]
            if w == 0.0:
                continue
            phi = _powers(st.s_regular[i, k] - i * h, r)
            for c in range(3):
                H[var(i, c), var(i, c)] += w * np.outer(phi, phi)
                g[var(i, c)] += w * phi * cut[j, c]
            constant_regular += 0.5 * w * cut[j] @ cut[j]
    # open piece: c_T = (1 - t) P_J + t (c(L) + δ), with c(L) the needle's own tip:
    # equilibrium for that cut path, i.e. (H - T) m = g with T coupling to the tip
    L_ins = L - L_free
    denom = max(L_ins - l_open, 1e-12)
    tip_row = _powers(h, r)
    k_open = f["stiffness_open"]
    m0 = n - layout.open_segments
    qo = layout.open_points
    T = np.zeros((nv, nv))
    g_tip = np.zeros((nv, 3))  # g = g0 + g_tip @ (tip + δ) for the fixed-cut-path energy
    open_weights = np.zeros(3)
    for io, i in enumerate(range(m0, n)):
        for k in range(qo):
            w = st.w_open[io, k] * k_open[io * qo + k]
            if w == 0.0:
                continue
            s = st.s_open[io, k]
            t = (s - L_free - l_open) / denom
            phi = _powers(s - i * h, r)
            open_weights += w * np.array([(1 - t) ** 2, t * (1 - t), t * t])
            for c in range(3):
                H[var(i, c), var(i, c)] += w * np.outer(phi, phi)
                g[var(i, c)] += w * phi * (1 - t) * P_J[c]
                g_tip[var(i, c), c] += w * phi * t
                T[var(i, c), var(n - 1, c)] += w * t * np.outer(phi, tip_row)
    # constraints
    rows, rhs = [], []
    for c in range(3):
        e = np.zeros(nv)
        e[var(0, c)] = _powers(0.0, r)
        rows.append(e)
        rhs.append(p_b[c])
        e = np.zeros(nv)
        e[var(0, c)] = _powers(0.0, r, 1)
        rows.append(e)
        rhs.append(d_b[c])
        for i in range(n - 1):
            for d in range(3):  # C0, C1, C2 at the break s_{i+1}
                e = np.zeros(nv)
                e[var(i, c)] = _powers(h, r, d)
                e[var(i + 1, c)] = -_powers(0.0, r, d)
                rows.append(e)
                rhs.append(0.0)
    A = np.array(rows)
    return _Assembly(H, g, T, g_tip, A, np.asarray(rhs), delta, tip_row, (n, r, nc), h, constant_regular,
                     open_weights, np.asarray(P_J, float))


def solve_kkt(layout: ShapeLayout, z: np.ndarray) -> ReferenceSolution:
    """Solve min E_B + E_T s.t. A m = b densely for the packed input ``z``."""
    asm = _assemble(layout, z)
    H, g, g_tip, A, rhs, delta, tip_row = asm.H, asm.g, asm.g_tip, asm.A, asm.rhs, asm.delta, asm.tip_row
    n, r, nc = asm.shape
    nv, nb = len(g), len(rhs)
    K = np.block([[H - asm.T, A.T], [A, np.zeros((nb, nb))]])
    sol = np.linalg.solve(K, np.r_[g + g_tip @ delta, rhs])
    m = sol[:nv]
    coeffs = m.reshape(n, 3, nc)
    tip = coeffs[-1] @ tip_row
    tangent = coeffs[-1] @ _powers(asm.h, r, 1)
    g_fixed = g + g_tip @ (tip + delta)  # energy of the cut path this solution creates
    energy = 0.5 * m @ H @ m - g_fixed @ m
    return ReferenceSolution(coeffs, tip, tangent / np.linalg.norm(tangent), float(energy), H, g_fixed, A, rhs, m)


def fixed_cut_energy(layout: ShapeLayout, z: np.ndarray, cut_end: np.ndarray) -> FixedCutEnergy:
    """The full energy E_B + E_T for the packed input ``z`` with the open piece ending at ``cut_end``.

    Parameters
    ----------
    layout : ShapeLayout
    z : ndarray
        Packed input (e.g. :attr:`NeedleModel.inputs`).
    cut_end : array_like, shape (3,)
        End of the open cut piece, m (world): the solved shape's own cutting
        point (:attr:`ShapeState.cut_point`) gives the energy that shape
        minimises.  Ignored when no piece is open.

    Returns
    -------
    FixedCutEnergy
        Callable on the stacked monomial coefficients of
        :meth:`NeedleModel.polynomial_coefficients` (``.ravel()``).
    """
    asm = _assemble(layout, z)
    x = np.asarray(cut_end, float)
    P_J = asm.open_node
    a, b, c = asm.open_weights
    constant = asm.constant_regular + 0.5 * (a * P_J @ P_J + 2.0 * b * P_J @ x + c * x @ x)
    return FixedCutEnergy(asm.H, asm.g + asm.g_tip @ x, float(constant), asm.A, asm.rhs)
