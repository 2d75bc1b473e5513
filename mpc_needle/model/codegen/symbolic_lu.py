"""Symbolic sparse LU solve whose cost stays linear for banded systems.

CasADi's generic symbolic ``solve`` on SX expands a dense factorisation (cost
cubic in the size, and enormous generated code).  The system matrix of the
spline model is banded (plus a short coupling block at the tip), so we factor
it on its *envelope*: row i of L and column i of U start at index
``first[i]``, and an LU factorisation without pivoting creates no fill outside
the envelope.  Cost is O(size · bandwidth²).

No pivoting is needed: the matrix is the stiffness matrix of a clamped beam on
an elastic foundation (symmetric positive definite) plus a small coupling at
the tip that keeps it diagonally dominant in practice; a zero pivot would show
up as a non-finite result, which the callers check.
"""

from __future__ import annotations

import casadi as ca


def envelope(matrix: ca.SX) -> list[int]:
    """First structurally non-zero index of each row/column pair (symmetrised pattern)."""
    size = matrix.size1()
    first = list(range(size))
    rows, cols = matrix.sparsity().get_triplet()
    for r, c in zip(rows, cols):
        lo, hi = (c, r) if c < r else (r, c)
        if lo < first[hi]:
            first[hi] = lo
    return first


def lu_solve(matrix: ca.SX, rhs: ca.SX) -> ca.SX:
    """Solve ``matrix @ X = rhs`` by envelope LU (Doolittle, no pivoting).

    Parameters
    ----------
    matrix : casadi.SX, shape (m, m)
    rhs : casadi.SX, shape (m, k)

    Returns
    -------
    casadi.SX, shape (m, k)
    """
    size = matrix.size1()
    first = envelope(matrix)
    lower: list[dict[int, ca.SX]] = [dict() for _ in range(size)]  # L[i][j], first[i] <= j < i
    upper: list[dict[int, ca.SX]] = [dict() for _ in range(size)]  # U[j][i] (column i), first[i] <= j <= i
    for i in range(size):
        fi = first[i]
        for j in range(fi, i):  # row i of L and column i of U, entries before the diagonal
            k0 = max(fi, first[j])
            acc_l = matrix[i, j]
            acc_u = matrix[j, i]
            for k in range(k0, j):
                acc_l = acc_l - lower[i][k] * upper[j][k]
                acc_u = acc_u - lower[j][k] * upper[i][k]
            lower[i][j] = acc_l / upper[j][j]
            upper[i][j] = acc_u
        d = matrix[i, i]
        for k in range(fi, i):
            d = d - lower[i][k] * upper[i][k]
        upper[i][i] = d
    # forward substitution L y = b
    y: list[ca.SX] = []
    for i in range(size):
        acc = rhs[i, :]
        for k in range(first[i], i):
            acc = acc - lower[i][k] * y[k]
        y.append(acc)
    # back substitution U x = y (column-oriented)
    x = list(y)
    for j in range(size - 1, -1, -1):
        x[j] = x[j] / upper[j][j]
        for i in range(first[j], j):
            x[i] = x[i] - upper[j][i] * x[j]
    return ca.vertcat(*x)
