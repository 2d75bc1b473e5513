"""Exact solutions used as references by the tests."""

from __future__ import annotations

import numpy as np


def winkler_partly_embedded(s: np.ndarray, shift: float, free_length: float, embedded_length: float,
                            bending_stiffness: float, foundation_stiffness: float) -> np.ndarray:
    """Lateral deflection of a beam clamped at s = 0 with a lateral base offset.

    The beam (flexural rigidity EI, N m²) is free on 0 <= s <= a and rests on a
    Winkler foundation of modulus k (N/m², force per unit length per unit
    deflection) on a <= s <= a + b, with a free end.  The base is displaced by
    ``shift`` with zero slope; the foundation's rest line is w = 0.

    Free span: EI w'''' = 0, a cubic.  Embedded span (Hetényi):
    EI w'''' + k w = 0, w = e^{βx}(A cos βx + B sin βx) + e^{-βx}(C cos βx + D sin βx),
    β = (k / 4EI)^{1/4}, x = s - a.  Conditions: w(0) = shift, w'(0) = 0;
    w, w', w'', w''' continuous at s = a; w''(a+b) = w'''(a+b) = 0.
    The 6×6 linear system for the remaining constants is solved exactly.
    """
    a, b = free_length, embedded_length
    beta = (foundation_stiffness / (4.0 * bending_stiffness)) ** 0.25

    def emb(x: float) -> np.ndarray:
        """Rows: derivatives 0..3 of the four embedded basis functions at x."""
        out = np.zeros((4, 4))
        for j, (sg, trig) in enumerate([(1, "c"), (1, "s"), (-1, "c"), (-1, "s")]):
            # f = e^{sg β x} * (cos|sin)(β x); use complex form e^{(sg + i) β x}
            lam = (sg + 1j) * beta
            for d in range(4):
                val = lam ** d * np.exp(lam * x)
                out[d, j] = val.real if trig == "c" else val.imag
        return out

    def free(x: float) -> np.ndarray:
        """Rows: derivatives 0..3 of s², s³ at x (the c2, c3 unknowns)."""
        return np.array([[x ** 2, x ** 3], [2 * x, 3 * x ** 2], [2.0, 6 * x], [0.0, 6.0]])

    M = np.zeros((6, 6))
    rhs = np.zeros(6)
    # continuity at the surface: free(a) [c2 c3] + shift * [1,0,0,0] = emb(0) [A B C D]
    M[:4, :2] = free(a)
    M[:4, 2:] = -emb(0.0)
    rhs[:4] = -shift * np.array([1.0, 0.0, 0.0, 0.0])
    E = emb(b)
    M[4:, 2:] = E[2:4]
    coeff = np.linalg.solve(M, rhs)
    c2, c3 = coeff[:2]
    abcd = coeff[2:]
    s = np.asarray(s, float)
    out = np.empty_like(s)
    fr = s <= a
    out[fr] = shift + c2 * s[fr] ** 2 + c3 * s[fr] ** 3
    x = s[~fr] - a
    out[~fr] = np.array([emb(xi)[0] @ abcd for xi in x])
    return out
