"""Shared fixtures.  Compiled functions go to the user cache (built once per machine)."""

from __future__ import annotations

import pytest

from mpc_needle import NeedleModel, load_needle, load_tissue


@pytest.fixture(scope="session")
def chiba():
    return load_needle("chiba-22g")


@pytest.fixture(scope="session")
def gelatin():
    return load_tissue("gelatin-phantom")


@pytest.fixture(scope="session")
def chiba_functions(chiba, gelatin):
    """Compiled functions of the default chiba-22g discretisation, shared by the tests."""
    return NeedleModel(chiba, gelatin, backend="compiled").functions


@pytest.fixture
def make_chiba(chiba, gelatin, chiba_functions):
    def make(**kw) -> NeedleModel:
        needle = kw.pop("needle", chiba)
        return NeedleModel(needle, kw.pop("tissue", gelatin), functions=chiba_functions, **kw)
    return make


@pytest.fixture(scope="session")
def tracking_functions():
    """(estimator, plant) compiled functions of the default tracking experiment."""
    from mpc_needle.experiments.functions import load_experiment_functions
    from mpc_needle.experiments.tracking_settings import TrackingSettings
    return load_experiment_functions(TrackingSettings())
