"""Cache of generated code: atomic builds keyed by content, corruption detection, VM fallback."""

import os
import warnings
from pathlib import Path

import numpy as np
import pytest

from mpc_needle import codegen
from mpc_needle.layout import ShapeLayout

TINY = ShapeLayout(segments=2, order=3, regular_points=4, open_points=4, open_segments=2)


@pytest.fixture
def tmp_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("MPC_NEEDLE_CACHE", str(tmp_path))
    return tmp_path


def _z():
    z = np.zeros(TINY.input_size)
    sl = TINY.inputs
    z[sl["base_position"]] = [0, 0, -0.1]
    z[sl["base_rotation"]] = np.eye(3).ravel()
    z[sl["surface_normal"]] = [0, 0, 1]
    z[sl["length"]] = 0.12
    z[sl["bending_stiffness"]] = 1.8e-3
    z[sl["open_start"]] = 1.0
    z[sl["stiffness_regular"]] = 3000.0
    return z


def test_build_load_and_corruption(tmp_cache):
    first = codegen.load_functions(TINY, "compiled")
    assert first.report.built and first.report.backend == "compiled"
    ref = np.asarray(first.shape(_z())).ravel()
    again = codegen.load_functions(TINY, "compiled")
    assert not again.report.built  # warm: loaded from the cache
    lib = Path(again.report.library)
    assert lib.parent.parent == tmp_cache
    # a truncated library appears on disk (replaced, as a crashed copy or another process
    # would leave it: truncating a file this process has mapped would crash it)
    tmp = lib.with_suffix(".tmp")
    tmp.write_bytes(lib.read_bytes()[:1000])
    os.replace(tmp, lib)
    rebuilt = codegen.load_functions(TINY, "compiled")
    assert rebuilt.report.built
    assert np.array_equal(np.asarray(rebuilt.shape(_z())).ravel(), ref)
    assert not list(tmp_cache.glob("*/build-*"))  # no temporary build directories left


def test_no_compiler_falls_back_to_vm_with_one_warning(tmp_cache, monkeypatch):
    monkeypatch.setenv("MPC_NEEDLE_NO_COMPILE", "1")
    monkeypatch.setattr(codegen, "_warned", set())
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        a = codegen.load_functions(TINY)
        b = codegen.load_functions(TINY)
    assert a.report.backend == b.report.backend == "vm"
    assert len([x for x in w if issubclass(x.category, codegen.CodegenWarning)]) == 1
    assert np.all(np.isfinite(np.asarray(a.shape(_z()))))


def test_key_depends_on_layout():
    other = ShapeLayout(segments=3, order=3, regular_points=4, open_points=4, open_segments=2)
    assert codegen.cache_key(TINY, None) != codegen.cache_key(other, None)
    assert codegen.cache_key(TINY, None) == codegen.cache_key(TINY, None)
