"""The QP stacked from terms (mpc_needle.control.qp_assembly): a term added to the controller leaves every other
term's rows and cost as they were, and its own rows, variables and cost land where the layout says."""

import numpy as np
import pytest

from mpc_needle.control.obstacle import Obstacle
from mpc_needle.control.predictive import PredictiveController
from mpc_needle.control.qp_assembly import QPAssembler, QPColumns, QPRows, QPTerm
from mpc_needle.errors import ParameterError
from mpc_needle.model.robot_params import load_robot

from .helpers import TARGET, V0

ROBOT = load_robot("needle-holder-6dof")

#: The extra term's bound on the first block's world-x speed, m/s (the unconstrained plan moves faster: below).
X_SPEED_M_S = 5e-5


class FirstBlockXSpeed(QPTerm):
    """|v_x| of the first block <= X_SPEED_M_S: one row on one variable."""

    name = "first-block-x"
    rows = 1

    def pattern(self, cols: QPColumns) -> np.ndarray:
        mask = np.zeros((1, cols.nx), bool)
        mask[0, 0] = True
        return mask

    def constant(self, cols: QPColumns, out: QPRows) -> None:
        out.A[0, 0] = 1.0
        out.lower[0], out.upper[0] = -X_SPEED_M_S, X_SPEED_M_S


class PulledSlack(QPTerm):
    """An own variable w in [0, 1] with cost (w − 0.5)² and one row w − v_z >= −1: a term with a variable."""

    name = "pulled"
    variables = 1
    rows = 1

    def variable_bounds(self):
        return np.zeros(1), np.ones(1)

    def pattern(self, cols: QPColumns) -> np.ndarray:
        mask = np.zeros((1, cols.nx), bool)
        mask[0, 2] = mask[0, cols.own] = True
        return mask

    def constant(self, cols: QPColumns, out: QPRows) -> None:
        out.A[0, 2], out.A[0, cols.own] = -1.0, 1.0
        out.lower[0] = -1.0

    def add_cost(self, ctx, cols, P, q) -> None:
        P[cols.own, cols.own] += 2.0
        q[cols.own] += -1.0


@pytest.mark.parametrize("with_obstacle", [False, True], ids=["plain", "obstacle"])
def test_an_extra_term_leaves_the_others_as_they_were(inserted, with_obstacle):
    """The QP with the extra constraint is the QP without it plus one row at the end (bitwise: the same
    computation, the same arithmetic), and the plan meets the new row to OSQP's absolute tolerance (1e-5 on
    the scaled variable, i.e. 2e-8 m/s at the 2 mm/s speed scale; asserted within 1e-7 m/s), though without it
    the first block moves faster in x."""
    st = inserted.state
    obstacle = Obstacle(tuple(st.tip + np.array([6e-4, 0.0, 4e-3])), 5e-4) if with_obstacle else None
    plain = PredictiveController(ROBOT, obstacle=obstacle)
    extra = PredictiveController(ROBOT, obstacle=obstacle, extra_terms=[FirstBlockXSpeed()])
    a, _ = plain.build_qp(inserted, TARGET, V0)
    b, _ = extra.build_qp(inserted, TARGET, V0)
    m = len(a.lower)
    assert len(b.lower) == m + 1 and extra.qp.rows("first-block-x") == slice(m, m + 1)
    for name in ("P", "q"):
        assert np.array_equal(getattr(a, name), getattr(b, name))
    for name in ("A", "lower", "upper"):
        assert np.array_equal(getattr(a, name), getattr(b, name)[:m])
    assert extra.qp.fits_pattern(b.A)
    free = plain.step(inserted, TARGET, V0)
    bound = extra.step(inserted, TARGET, V0)
    assert free.status == bound.status == "solved"
    assert abs(free.command[0]) > 2 * X_SPEED_M_S
    assert abs(bound.command[0]) <= X_SPEED_M_S + 1e-7


def test_a_term_with_its_own_variable(inserted):
    """A term's own variable comes after the plan's (its box row is its column's), its cost is its own; the
    solved variable is its cost's minimiser 0.5 (its row is slack: w − v_z >= −1 with v_z of a few mm/s), to
    OSQP's tolerance (1e-5 relative and absolute on an O(1) variable; asserted within 1e-4)."""
    ctrl = PredictiveController(ROBOT, extra_terms=[PulledSlack()])
    n, col = ctrl._n, ctrl.qp.columns("pulled")
    assert col == slice(n, n + 1) and ctrl.qp.nx == n + 1
    qp, _ = ctrl.build_qp(inserted, TARGET, V0)
    assert qp.lower[n] == 0.0 and qp.upper[n] == 1.0 and qp.A[n, n] == 1.0
    assert qp.P[n, n] == 2.0 and qp.q[n] == -1.0 and not np.any(qp.P[n, :n])
    assert ctrl.step(inserted, TARGET, V0).status == "solved"
    assert ctrl.solver.solve(raise_error=False).x[n] == pytest.approx(0.5, abs=1e-4)


def test_the_assembler_names_what_is_wrong():
    """Two terms of one name, a pattern of the wrong shape, a name that is not a term's: each a ParameterError
    naming the field."""
    one = FirstBlockXSpeed()
    with pytest.raises(ParameterError, match="terms"):
        QPAssembler(6, -np.ones(6), np.ones(6), [one, FirstBlockXSpeed()])

    class Wrong(FirstBlockXSpeed):
        name = "wrong"

        def pattern(self, cols):
            return np.ones((2, cols.nx), bool)

    with pytest.raises(ParameterError, match="wrong.pattern"):
        QPAssembler(6, -np.ones(6), np.ones(6), [Wrong()])
    asm = QPAssembler(6, -np.ones(6), np.ones(6), [one])
    with pytest.raises(ParameterError, match="name"):
        asm.rows("missing")
    assert asm.rows("first-block-x") == slice(6, 7) and asm.m == 7
