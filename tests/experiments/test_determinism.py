"""Seeded runs are deterministic (hypothesis; issue 6): same seed, same numbers (bitwise) for tracking and
targeting, whole runs on the compiled and on the VM functions agree, and the sweep engines agree.

See also ``test_sweep.py``, which compares the local pool with a Dask ``LocalCluster``, and
``test_comparison.py``, which compares the comparison's 1 and 2 workers.  Examples are derandomised and
there is no example database, so every run (and CI) draws the same examples.
"""

from __future__ import annotations

import csv
from dataclasses import fields, is_dataclass, replace
from pathlib import Path
from typing import Any, Callable

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from mpc_needle.experiments.targeting import run_targeting
from mpc_needle.experiments.targeting_settings import TargetingSettings
from mpc_needle.experiments.tracking import run_tracking
from mpc_needle.experiments.tracking_settings import TrackingSettings
from mpc_needle.model.codegen.build import ModelFunctions
from mpc_needle.sim.phantom import PhantomSettings

from ..helpers import examples_settings, vm_for
from .helpers import TIMING

#: Wall-clock fields of results, not numbers of the run: the sweep table's (helpers.TIMING) and the
#: targeting series' controller and QP times.
TIMING_KEYS = frozenset(TIMING) | {"controller_ms", "qp_solve_ms"}


# --------------------------------------------------------------------------- determinism
def _is_number(x: Any) -> bool:
    """A scalar number (not a bool)."""
    return isinstance(x, (int, float, np.number)) and not isinstance(x, (bool, np.bool_))


def _walk(a: Any, b: Any, leaf: Callable[[np.ndarray, np.ndarray, str], None], path: str = "") -> None:
    """Compare two results field by field (dataclasses, dicts, sequences, arrays), skipping timing fields."""
    if is_dataclass(a) and not isinstance(a, type):
        assert type(a) is type(b), path
        for f in fields(a):
            if f.name not in TIMING_KEYS:
                _walk(getattr(a, f.name), getattr(b, f.name), leaf, f"{path}.{f.name}")
    elif isinstance(a, dict):
        assert a.keys() == b.keys(), path
        for k in a:
            if k not in TIMING_KEYS:
                _walk(a[k], b[k], leaf, f"{path}[{k!r}]")
    elif isinstance(a, (list, tuple)) and not all(_is_number(x) for x in a):
        assert type(a) is type(b) and len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b)):
            _walk(x, y, leaf, f"{path}[{i}]")
    elif isinstance(a, (np.ndarray, list, tuple)) or _is_number(a):
        leaf(np.asarray(a), np.asarray(b), path)
    else:
        assert a == b, path


def _bitwise(a: np.ndarray, b: np.ndarray, path: str) -> None:
    """Same dtype, shape and bytes (so -0.0 ≠ 0.0 and NaN payloads count)."""
    assert a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes(), f"{path} differs"


def assert_same_numbers(a: Any, b: Any) -> None:
    """Every number of two results identical to the bit (timing fields excepted)."""
    _walk(a, b, _bitwise)


def assert_close_numbers(a: Any, b: Any, atol: float) -> None:
    """Every float of two results within ``atol`` (same shapes; integers and strings identical)."""
    def leaf(x: np.ndarray, y: np.ndarray, path: str) -> None:
        assert x.shape == y.shape, path
        if x.dtype.kind == "f":
            assert np.allclose(x, y, rtol=0.0, atol=atol, equal_nan=True), f"{path}: {np.nanmax(np.abs(x - y))}"
        else:
            _bitwise(x, y, path)
    _walk(a, b, leaf)


seeds = st.integers(0, 2 ** 63 - 2)


def _other(seed: int) -> int:
    """A different seed, run in between to show that no state carries over from one run to the next."""
    return seed + 1


motions = st.sampled_from(["manual", "breathing", "still"])


@pytest.fixture(scope="module")
def tracking_vm_functions(tracking_functions) -> tuple[ModelFunctions, ModelFunctions]:
    """VM functions of the tracking experiment's two layouts (estimator, plant)."""
    return vm_for(tracking_functions[0].layout), vm_for(tracking_functions[1].layout)


def _short_tracking(seed: int, motion: str) -> TrackingSettings:
    """A 2 cm tracking insertion (120 frames at 30 Hz), cases 1-5 at 30 and 1 Hz."""
    return TrackingSettings(seed=seed, insertion_depth_m=0.02, prediction_depth_m=0.005,
                            phantom=PhantomSettings(motion=motion))


@examples_settings(2)
@given(seed=seeds, motion=motions)
def test_tracking_same_seed_same_numbers(tracking_functions, seed: int, motion: str) -> None:
    """run_tracking(seed) twice, with another seed in between: every series identical to the bit."""
    first = run_tracking(_short_tracking(seed, motion), functions=tracking_functions)
    # in between, the most stateful case (UKF on images) with another seed
    run_tracking(replace(_short_tracking(_other(seed), motion), rates_hz=(30.0,)), cases=(5,),
                 functions=tracking_functions)
    again = run_tracking(_short_tracking(seed, motion), functions=tracking_functions)
    assert_same_numbers(first, again)


def _short_targeting(controller: str, seed: int, motion: str, ukf: bool, rate: float) -> TargetingSettings:
    """A 1 cm targeting run (the shortest target depth accepted), 1 mm off the axis."""
    return TargetingSettings(controller=controller, seed=seed, motion=motion, ukf=ukf, rate_hz=rate,
                             target_depth_m=0.01, target_lateral_m=0.001)


#: Examples per controller: the predictive one takes ~1 s per 1 cm run on 2 cores.
TARGETING_EXAMPLES = {"reactive": 2, "predictive": 1}


@pytest.mark.parametrize("controller", ["reactive", "predictive"])
def test_targeting_same_seed_same_numbers(tracking_functions, controller: str) -> None:
    """run_targeting(seed) twice, with another seed in between: every series and summary number identical."""
    @examples_settings(TARGETING_EXAMPLES[controller])
    @given(seed=seeds, motion=motions, ukf=st.booleans(), rate=st.sampled_from([30.0, 1.0]))
    def check(seed: int, motion: str, ukf: bool, rate: float) -> None:
        _targeting_twice(tracking_functions, _short_targeting(controller, seed, motion, ukf, rate))
    check()


def _targeting_twice(functions: tuple[ModelFunctions, ModelFunctions], s: TargetingSettings) -> None:
    """Run ``s``, another seed, ``s`` again; the two runs of ``s`` must agree to the bit."""
    first = run_targeting(s, functions=functions)
    run_targeting(replace(s, seed=_other(s.seed)), functions=functions)
    again = run_targeting(s, functions=functions)
    assert_same_numbers(first, again)
    assert_same_numbers(first.summary(), again.summary())


@pytest.mark.slow
def test_tracking_compiled_and_vm_agree(tracking_functions, tracking_vm_functions) -> None:
    """A whole tracking run on the VM: the same numbers up to a stated tolerance (slow: ~4 s, the default run
    compares the two backends function by function on drawn states)."""
    s = _short_tracking(5, "manual")
    a = run_tracking(s, functions=tracking_functions)
    b = run_tracking(s, functions=tracking_vm_functions)
    # each solve agrees to ~1e-10 relative (see above), i.e. ~1e-11 m on 0.1 m coordinates; the
    # UKF and the cut-path growth are stable maps of these, so 1e-9 m (1 nm) over ~120 frames
    # leaves two orders of margin while being ~1e5 below the 0.25 mm measurement noise
    assert_close_numbers(a, b, atol=1e-9)


@pytest.mark.slow
@pytest.mark.parametrize("controller", ["reactive", "predictive"])
def test_targeting_compiled_and_vm_agree(tracking_functions, tracking_vm_functions, controller: str) -> None:
    """A whole targeting run on the VM (slow: the predictive controller on the VM takes a few seconds)."""
    s = _short_targeting(controller, 2, "manual", True, 30.0)
    a = run_targeting(s, functions=tracking_functions)
    b = run_targeting(s, functions=tracking_vm_functions)
    # as for tracking; OSQP's iterations are continuous in the data, so its solutions move by
    # the same order (its stopping test could flip on a tie, which would show as a failure)
    assert_close_numbers(a, b, atol=1e-9)


# --------------------------------------------------------------------------- sweep engines
SWEEP = """
[sweep]
name = "props"
seeds = 2
[grid]
motion = ["manual"]
controller = ["reactive"]
rate_hz = [30.0]
[fixed]
target_depth_m = 0.01
target_lateral_m = 0.001
"""


def _rows(out: Path) -> list[dict]:
    """results.csv rows as written (strings), sorted by trial, without the timing columns."""
    with (out / "results.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    return sorted(({k: v for k, v in r.items() if k not in TIMING} for r in rows), key=lambda r: r["trial_id"])


def _sweep(tmp_path: Path, name: str, **engine: int) -> list[dict]:
    """Run the two-trial SWEEP with an engine (``workers=`` or ``dask_local=``) and return its rows."""
    from mpc_needle.experiments.sweep import run_sweep
    from mpc_needle.experiments.sweep_spec import load_sweep
    spec_path = tmp_path / "props.toml"
    spec_path.write_text(SWEEP)
    run = run_sweep(load_sweep(spec_path), tmp_path / name, quiet=True, **engine)
    assert run.failed == 0 and run.ran == 2
    return _rows(tmp_path / name)


def test_sweep_one_and_two_local_workers_write_the_same_rows(tmp_path: Path) -> None:
    """In-process (1 worker) vs a 2-process pool: results.csv identical except timing (test_sweep.py: local vs Dask)."""
    assert _sweep(tmp_path, "one", workers=1) == _sweep(tmp_path, "two", workers=2)


@pytest.mark.slow
def test_sweep_dask_one_worker_matches_local(tmp_path: Path) -> None:
    """A Dask LocalCluster with one worker writes the rows of the in-process engine."""
    pytest.importorskip("distributed")
    assert _sweep(tmp_path, "dask1", dask_local=1) == _sweep(tmp_path, "local1", workers=1)
