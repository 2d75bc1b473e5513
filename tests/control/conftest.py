"""Fixtures of the controller tests."""

import pytest

from mpc_needle import run_steps


@pytest.fixture
def inserted(make_chiba):
    model = make_chiba()
    run_steps(model, "insert:0.04,shift-x:0.0005,insert:0.002")
    return model
