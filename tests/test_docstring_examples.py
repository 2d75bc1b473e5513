"""The Examples sections of the public docstrings run as doctests: every ``>>>`` line in the package, with its
printed output compared as doctest does (whitespace normalised; the outputs are rounded or boolean, so that no
last-bit difference between machines changes them)."""

from __future__ import annotations

import doctest
import importlib
import pkgutil

import matplotlib
import pytest

import mpc_needle

matplotlib.use("Agg")  # examples draw figures; nothing is shown


def _examples() -> list[doctest.DocTest]:
    finder = doctest.DocTestFinder(exclude_empty=True)
    tests = []
    for info in pkgutil.walk_packages(mpc_needle.__path__, "mpc_needle."):
        if info.name.endswith("__main__"):
            continue
        module = importlib.import_module(info.name)
        tests += [t for t in finder.find(module) if t.examples]
    return sorted(tests, key=lambda t: t.name)


EXAMPLES = _examples()


def test_the_entry_points_have_examples():
    """The public entry points that issue 29 names each carry an Examples section."""
    names = {t.name.rsplit(".", 1)[-1] for t in EXAMPLES}
    assert names >= {"NeedleModel", "ModelUpdater", "TissueMotionEstimator", "ReactiveController",
                     "PredictiveController", "run_targeting", "TargetingResult", "run_tracking", "TrackingResult",
                     "PinholeCamera"}


@pytest.mark.parametrize("test", EXAMPLES, ids=lambda t: t.name)
def test_docstring_example(test):
    runner = doctest.DocTestRunner(optionflags=doctest.NORMALIZE_WHITESPACE | doctest.ELLIPSIS)
    out = []
    result = runner.run(test, out=out.append)
    assert result.failed == 0, "".join(out)
