"""Generated C code for the model functions: build, cache, load, fall back.

The shape and tip-Jacobian functions of a discretisation are generated with
CasADi's code generator into one C file, compiled with the system C compiler
into a shared library and loaded with :func:`casadi.external`.

Cache
-----
Libraries live in ``$MPC_NEEDLE_CACHE`` (default ``$XDG_CACHE_HOME/mpc-needle``
or ``~/.cache/mpc-needle``), one directory per key.  The key is a SHA-256 of
everything that determines the code: the discretisation layout, the source of
the modules that write the expressions, the CasADi version, the compiler and
its flags.  A build compiles to a temporary file and renames it into place
(atomic), under a file lock so that concurrent processes build once.  Each
entry records the SHA-256 of its library; a missing, truncated or modified
library is detected on load and rebuilt.

When no C compiler is found (or ``MPC_NEEDLE_NO_COMPILE=1``), or the cache is
not writable, the functions are evaluated by CasADi's virtual machine instead,
with one warning.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import os
import shutil
import subprocess
import tempfile
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator

import casadi as ca
import numpy as np

from .layout import ShapeLayout

#: Compiler flags; part of the cache key.  -O1: the generated straight-line code
#: runs as fast as with -O2 (measured on the order-5 layout) and compiles 4× faster.
CFLAGS = ("-O1", "-fPIC", "-shared", "-fno-fast-math")

_SOURCES = ("symbolic_model.py", "symbolic_lu.py", "quadrature.py", "spline_basis.py", "layout.py", "codegen.py")
_warned: set[str] = set()


class CodegenWarning(UserWarning):
    """Generated code could not be used; CasADi's VM is used instead."""


def cache_dir() -> Path:
    """Root directory of the compiled-code cache."""
    env = os.environ.get("MPC_NEEDLE_CACHE")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "mpc-needle"


def find_compiler() -> str | None:
    """Path of the C compiler to use (``$CC``, then cc, gcc, clang), or None."""
    if os.environ.get("MPC_NEEDLE_NO_COMPILE", "") not in ("", "0"):
        return None
    for name in (os.environ.get("CC"), "cc", "gcc", "clang"):
        if name and shutil.which(name):
            return shutil.which(name)
    return None


def _compiler_id(compiler: str) -> str:
    try:
        out = subprocess.run([compiler, "--version"], capture_output=True, text=True, timeout=30).stdout
    except (OSError, subprocess.SubprocessError):
        out = ""
    return out.splitlines()[0] if out else compiler


def cache_key(layout: ShapeLayout, compiler: str | None) -> str:
    """Content hash identifying the generated library of a layout."""
    h = hashlib.sha256()
    h.update(repr(layout).encode())
    import scipy

    for version in (ca.__version__, np.__version__, scipy.__version__):  # numbers baked into the code
        h.update(version.encode())
    here = Path(__file__).resolve().parent
    for name in _SOURCES:
        h.update((here / name).read_bytes())
    if compiler:
        h.update(_compiler_id(compiler).encode())
    h.update(" ".join(CFLAGS).encode())
    return h.hexdigest()[:20]


@dataclass(frozen=True)
class BuildReport:
    """What :func:`load_functions` did.

    Attributes
    ----------
    backend : {"compiled", "vm"}
        How the functions are evaluated.
    built : bool
        True if code was generated and compiled in this call.
    seconds : float
        Wall time of the call, s.
    library : str
        Path of the shared library ("" for the VM).
    reason : str
        Why the VM is used, if it is.
    """

    backend: str
    built: bool
    seconds: float
    library: str
    reason: str = ""


@dataclass(frozen=True, eq=False)
class ModelFunctions:
    """Callable shape and Jacobian functions of one layout, with fast buffers."""

    layout: ShapeLayout
    shape: ca.Function
    tip_jacobian: ca.Function
    report: BuildReport

    def bind(self, z: np.ndarray, out: np.ndarray, jac: np.ndarray) -> "BoundCalls":
        """Zero-copy evaluators writing ``shape(z)`` into ``out`` and the Jacobian into ``jac``.

        The arrays must be C-contiguous float64 and outlive the returned object.
        """
        calls = []
        for fun, res in ((self.shape, out), (self.tip_jacobian, jac)):
            buf, trigger = fun.buffer()
            buf.set_arg(0, memoryview(z))
            buf.set_res(0, memoryview(res))
            calls.append((buf, trigger))
        return BoundCalls(calls[0][1], calls[1][1], tuple(calls))


@dataclass(frozen=True, eq=False)
class BoundCalls:
    """Evaluators returned by :meth:`ModelFunctions.bind` (they keep their buffers alive)."""

    shape: Callable[[], None]
    tip_jacobian: Callable[[], None]
    buffers: tuple


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


@contextlib.contextmanager
def _locked(path: Path) -> Iterator[None]:
    with open(path, "a+") as fh:
        fcntl.flock(fh, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(fh, fcntl.LOCK_UN)


def _load(entry: Path, layout: ShapeLayout) -> tuple[ca.Function, ca.Function, Path] | None:
    manifest = entry / "manifest.json"
    try:
        meta = json.loads(manifest.read_text())
        lib = entry / Path(meta["library"]).name
        if meta.get("sha256") != _sha(lib):
            return None
        key = layout.key()
        return ca.external(f"shape_{key}", str(lib)), ca.external(f"tipjac_{key}", str(lib)), lib
    except (OSError, ValueError, KeyError, TypeError, RuntimeError):
        return None


def _build(entry: Path, layout: ShapeLayout, compiler: str) -> None:
    from .symbolic_model import build_functions

    funs = build_functions(layout)
    entry.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix="build-", dir=entry))
    try:
        gen = ca.CodeGenerator("model.c", {"with_header": False})
        gen.add(funs["shape"])
        gen.add(funs["tip_jacobian"])
        gen.generate(str(tmp) + os.sep)
        src = tmp / "model.c"
        out = tmp / "model.so"
        proc = subprocess.run([compiler, *CFLAGS, "-o", str(out), str(src), "-lm"],
                              capture_output=True, text=True, timeout=1800)
        if proc.returncode != 0:
            raise RuntimeError(f"compilation failed: {proc.stderr[-2000:]}")
        # a fresh file name per build: the dynamic loader identifies libraries by
        # path, so a rebuilt library must not reuse the name of one already loaded
        name = f"model-{tmp.name[len('build-'):]}.so"
        meta = {"sha256": _sha(out), "library": name, "layout": repr(layout), "compiler": _compiler_id(compiler),
                "cflags": list(CFLAGS), "casadi": ca.__version__, "built": time.strftime("%Y-%m-%dT%H:%M:%S")}
        os.replace(src, entry / "model.c")
        os.replace(out, entry / name)
        (tmp / "manifest.json").write_text(json.dumps(meta, indent=1))
        os.replace(tmp / "manifest.json", entry / "manifest.json")
        for old in entry.glob("model-*.so"):
            if old.name != name:
                old.unlink(missing_ok=True)  # safe on POSIX even if mapped elsewhere
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _warn_once(reason: str) -> None:
    if reason not in _warned:
        _warned.add(reason)
        warnings.warn(f"mpc_needle: using CasADi's virtual machine instead of generated C code: {reason}",
                      CodegenWarning, stacklevel=3)


def vm_functions(layout: ShapeLayout, reason: str = "requested") -> ModelFunctions:
    """Functions evaluated by CasADi's VM (no compilation)."""
    from .symbolic_model import build_functions

    t0 = time.perf_counter()
    funs = build_functions(layout)
    return ModelFunctions(layout, funs["shape"], funs["tip_jacobian"],
                          BuildReport("vm", False, time.perf_counter() - t0, "", reason))


def load_functions(layout: ShapeLayout, backend: str = "auto") -> ModelFunctions:
    """Load compiled functions for a layout, building them if needed.

    Parameters
    ----------
    layout : ShapeLayout
    backend : {"auto", "compiled", "vm"}
        ``"auto"`` compiles when a compiler is available and falls back to the
        VM (with one warning) otherwise; ``"compiled"`` raises instead of
        falling back; ``"vm"`` never compiles.
    """
    if backend not in ("auto", "compiled", "vm"):
        raise ValueError(f"backend must be 'auto', 'compiled' or 'vm', not {backend!r}")
    if backend == "vm":
        return vm_functions(layout)
    t0 = time.perf_counter()
    compiler = find_compiler()
    if compiler is None:
        if backend == "compiled":
            raise RuntimeError("no C compiler found (set CC or install gcc)")
        _warn_once("no C compiler found")
        return vm_functions(layout, "no C compiler found")
    entry = cache_dir() / cache_key(layout, compiler)
    built = False
    try:
        entry.mkdir(parents=True, exist_ok=True)
        loaded = _load(entry, layout)
        if loaded is None:
            with _locked(entry / ".lock"):
                loaded = _load(entry, layout)  # another process may have built it meanwhile
                if loaded is None:
                    _build(entry, layout, compiler)
                    built = True
                    loaded = _load(entry, layout)
        if loaded is None:
            raise RuntimeError("the freshly built library does not load")
    except (OSError, RuntimeError, subprocess.SubprocessError) as exc:
        if backend == "compiled":
            raise
        reason = f"{type(exc).__name__}: {exc}"[:300]
        _warn_once(reason)
        return vm_functions(layout, reason)
    report = BuildReport("compiled", built, time.perf_counter() - t0, str(loaded[2]))
    return ModelFunctions(layout, loaded[0], loaded[1], report)
