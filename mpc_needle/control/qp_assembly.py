"""A QP stacked from terms: each cost or constraint owns its variables, rows, sparsity and value update.

The MPC's QP, ½ xᵀPx + qᵀx subject to l <= Ax <= u, is the sum of its terms
(:class:`QPTerm`).  A term says, once:

* how many variables of its own it adds after the plan's (an obstacle's slack, say) and their bounds;
* how many constraint rows it owns, which entries of them may be non-zero (its sparsity pattern) and the
  values that never change;

and, every control period, writes the values of its rows (:meth:`QPTerm.update`) and adds its cost
(:meth:`QPTerm.add_cost`).  :class:`QPAssembler` lays the terms out once (the variables: the plan z, then each
term's own; the rows: a box row per variable, then each term's rows in the order given), builds the fixed
sparsity pattern OSQP is set up with, and each period stacks the terms' values (OSQP then takes the values
only).  Adding a cost or a constraint is adding a term: no other term, offset or mask changes.

The per-period quantities the terms read (the rollout's linearisation, the goals, the stretch Jacobian, …)
come in one context object of the controller's choosing (for the MPC:
:class:`~mpc_needle.control.qp_terms.PlanContext`); the terms do not recompute them.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.sparse as sps

from ..errors import ParameterError

__all__ = ["QPAssembler", "QPColumns", "QPData", "QPRows", "QPTerm"]


@dataclass(frozen=True)
class QPData:
    """One linearised QP, ½ xᵀPx + qᵀx subject to l <= Ax <= u (dense copies, for checks).

    x = (z, own variables of the terms): for the MPC the blocked screws (6 B, m/s and rad/s) and, with an
    obstacle, its slack (m).
    """

    P: np.ndarray
    q: np.ndarray
    A: np.ndarray
    lower: np.ndarray
    upper: np.ndarray


@dataclass(frozen=True)
class QPColumns:
    """Where a term's variables are: the plan's ``plan`` (the first ``n`` columns), the term's own ``own`` (an
    empty slice if it has none), of ``nx`` variables in all."""

    n: int
    nx: int
    own: slice


@dataclass(frozen=True)
class QPRows:
    """A term's rows of one period's QP: views of A (rows, nx), l and u, written in place by the term."""

    A: np.ndarray
    lower: np.ndarray
    upper: np.ndarray


class QPTerm:
    """A cost or constraint of the QP (the base class does nothing: a term overrides what it has).

    Attributes
    ----------
    name : str
        Unique among an assembler's terms (:meth:`QPAssembler.rows` finds a term's rows by it).
    variables : int
        Variables of the term's own, placed after the plan's and the earlier terms'.
    rows : int
        Constraint rows the term owns.
    """

    name: str = "term"
    variables: int = 0
    rows: int = 0

    def variable_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Lower and upper bounds of the term's own variables (their box rows), default unbounded."""
        return np.full(self.variables, -np.inf), np.full(self.variables, np.inf)

    def pattern(self, cols: QPColumns) -> np.ndarray:
        """Which entries of the term's rows may be non-zero, bool (rows, nx); default: every entry."""
        return np.ones((self.rows, cols.nx), bool)

    def constant(self, cols: QPColumns, out: QPRows) -> None:
        """Write the values of the term's rows that never change into ``out`` (zeros, −∞ and +∞ there before)."""

    def update(self, ctx: Any, cols: QPColumns, out: QPRows) -> None:
        """Write this period's values of the term's rows into ``out`` (it holds the constant values)."""

    def add_cost(self, ctx: Any, cols: QPColumns, P: np.ndarray, q: np.ndarray) -> None:
        """Add the term's cost to P (nx, nx; upper and lower parts alike, the assembler symmetrises) and q."""

    def reset(self) -> None:
        """Forget anything kept from earlier periods."""


class QPAssembler:
    """Lays out terms once and stacks their values each period (see the module notes).

    Parameters
    ----------
    n : int
        Variables of the plan (the first n).
    lower, upper : array_like, shape (n,)
        Bounds on the plan's variables (its box rows: the first n rows).
    terms : sequence of QPTerm
        Costs and constraints, in the order their variables and rows are stacked.
    """

    def __init__(self, n: int, lower: np.ndarray, upper: np.ndarray, terms: Sequence[QPTerm]) -> None:
        names = [t.name for t in terms]
        if len(set(names)) != len(names):
            raise ParameterError("terms", names, "terms with unique names", "QP assembler")
        self.terms = tuple(terms)
        self.n = n = int(n)
        self.nx = nx = n + sum(int(t.variables) for t in terms)
        self._cols: dict[str, QPColumns] = {}
        self._rows: dict[str, slice] = {}
        c, r = n, nx  # the box rows come first: one per variable
        lo_box, hi_box = [np.asarray(lower, float)], [np.asarray(upper, float)]
        for t in terms:
            self._cols[t.name] = QPColumns(n, nx, slice(c, c + t.variables))
            self._rows[t.name] = slice(r, r + t.rows)
            lo, hi = t.variable_bounds()
            lo_box.append(np.asarray(lo, float))
            hi_box.append(np.asarray(hi, float))
            c, r = c + t.variables, r + t.rows
        self.m = r
        mask = np.zeros((r, nx), bool)
        mask[:nx, :nx] = np.eye(nx, dtype=bool)
        self._A0 = np.zeros((r, nx))
        self._A0[:nx, :nx] = np.eye(nx)
        self._lo0, self._hi0 = np.full(r, -np.inf), np.full(r, np.inf)
        self._lo0[:nx], self._hi0[:nx] = np.concatenate(lo_box), np.concatenate(hi_box)
        for t in terms:
            rows, cols = self._rows[t.name], self._cols[t.name]
            p = np.asarray(t.pattern(cols), bool)
            if p.shape != (t.rows, nx):
                raise ParameterError(f"{t.name}.pattern", p.shape, f"shape ({t.rows}, {nx})", "QP assembler")
            mask[rows] = p
            t.constant(cols, QPRows(self._A0[rows], self._lo0[rows], self._hi0[rows]))
        #: The fixed sparsity of A and of P's upper triangle (dense: the plan's blocks all couple in the cost).
        self.A_pattern = sps.csc_matrix(mask.astype(float))
        self.P_pattern = sps.csc_matrix(np.triu(np.ones((nx, nx))))
        self.A_index = _pattern_index(self.A_pattern)
        self.P_index = _pattern_index(self.P_pattern)

    def term(self, name: str) -> QPTerm:
        """The term called ``name``."""
        for t in self.terms:
            if t.name == name:
                return t
        raise ParameterError("name", name, f"one of {[t.name for t in self.terms]}", "QP assembler")

    def rows(self, name: str) -> slice:
        """The rows of the term called ``name`` in A, l and u."""
        self.term(name)
        return self._rows[name]

    def columns(self, name: str) -> slice:
        """The columns of the own variables of the term called ``name``."""
        self.term(name)
        return self._cols[name].own

    def assemble(self, ctx: Any) -> QPData:
        """This period's QP from the terms' costs and rows (dense; P symmetrised)."""
        nx = self.nx
        P, q = np.zeros((nx, nx)), np.zeros(nx)
        for t in self.terms:
            t.add_cost(ctx, self._cols[t.name], P, q)
        A, lo, hi = self._A0.copy(), self._lo0.copy(), self._hi0.copy()
        for t in self.terms:
            rows = self._rows[t.name]
            t.update(ctx, self._cols[t.name], QPRows(A[rows], lo[rows], hi[rows]))
        return QPData(0.5 * (P + P.T), q, A, lo, hi)

    def values(self, qp: QPData, scale: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """OSQP's data in the variables x / ``scale``: P's upper-triangle values, A's values (each in its pattern's
        order) and q."""
        S = np.asarray(scale, float)
        return (qp.P * np.outer(S, S))[self.P_index], (qp.A * S)[self.A_index], qp.q * S

    def fits_pattern(self, A: np.ndarray) -> bool:
        """Whether A has no entry outside the fixed pattern (OSQP takes the pattern's values only: an entry
        outside would be dropped)."""
        return not np.any(A[self.A_pattern.toarray() == 0])

    def reset(self) -> None:
        """Reset every term."""
        for t in self.terms:
            t.reset()


def _pattern_index(pattern: sps.csc_matrix) -> tuple[np.ndarray, np.ndarray]:
    """Row and column of each stored entry of ``pattern``, in its storage order."""
    cols = np.repeat(np.arange(pattern.shape[1]), np.diff(pattern.indptr))
    return pattern.indices.copy(), cols
