"""Generated C code for the model functions: build, cache, load, fall back.

The shape and tip-Jacobian functions of a discretisation are generated with
CasADi's code generator into one C file, compiled with the system C compiler
into a shared library and loaded with :func:`casadi.external`.

Cache
-----
Libraries live in ``$MPC_NEEDLE_CACHE`` (default ``$XDG_CACHE_HOME/mpc-needle``
or ``~/.cache/mpc-needle``), one directory per key.  The key is a SHA-256 of
everything that determines the library: the discretisation layout, the source
of the modules that write the expressions, the CasADi, NumPy and SciPy
versions, the code-generator options, the compiler, its flags and the entry
format.  A build writes into a temporary ``build-*`` directory of the entry and
renames its results into place (atomic), holding an exclusive
:func:`fcntl.flock` on ``<entry>/.lock``, so that concurrent processes build
once: the others wait for the lock and load the result.  Each entry's
``manifest.json`` records the SHA-256 of its library.

Faults
------
Every fault below still gives correct results.  Each call of
:func:`load_functions` emits at most one :class:`CodegenWarning` (of the
subclass named), and the same message only once per process.

* **No compiler**: none of cc, gcc, clang on ``PATH``; ``$CC`` set but not an
  executable program (``$CC`` is then not replaced by another compiler); or
  ``MPC_NEEDLE_NO_COMPILE=1``.  Also a compiler that fails or cannot be run.
  CasADi's virtual machine evaluates the same expression graphs
  (:class:`VMFallbackWarning`).  A failed build is remembered for the rest of
  the process and not retried on every call.
* **Corrupt entry**: a manifest that is not a valid manifest (garbage JSON), a
  missing or unreadable library, a library whose checksum does not match
  (truncated or modified), or one that passes the checksum but does not load
  (:func:`casadi.external` fails).  The entry is rebuilt under the lock
  (:class:`CacheRebuiltWarning`).  An entry without a manifest is a cold
  entry (or a first build that crashed before finishing) and is built
  without a warning.
* **Crashed builds**: ``flock`` locks are released by the kernel when their
  process dies, so a leftover ``.lock`` file never blocks; ``build-*``
  directories found while holding the lock belong to crashed builds (builds
  only run under the lock) and are removed.
* **Cache not writable**: a valid entry is loaded as it is (loading writes
  nothing, so no warning).  Otherwise the entry is loaded or built in the
  private cache ``<tempfile.gettempdir()>/mpc-needle-<uid>`` (a directory of
  mode 0700 owned by the user, checked, since libraries are loaded from it),
  with a :class:`CacheFallbackWarning` naming both directories; if that fails
  too, the VM is used (:class:`VMFallbackWarning`).
"""

from __future__ import annotations

import contextlib
import ctypes
import fcntl
import hashlib
import json
import os
import re
import shutil
import stat
import subprocess
import tempfile
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator

import casadi as ca
import numpy as np

from .kernel import kernel_source
from .layout import ShapeLayout

#: Compiler flags; part of the cache key.  -O1: the generated straight-line code runs as fast as with -O2
#: and compiles several times faster (docs/notes/2026-12-25-tuned-defaults.md).
#: No fused multiply-adds (-ffp-contract=off): the kernel's arithmetic is the Python
#: reference's, operation for operation, on every architecture.
CFLAGS = ("-O1", "-fPIC", "-shared", "-fno-fast-math", "-ffp-contract=off")

#: Libraries linked after the source; part of the cache key.
_LIBS = ("-lm",)

#: Options of :class:`casadi.CodeGenerator`; part of the cache key.
CODEGEN_OPTIONS = {"with_header": False}

#: Version of the entry layout (file names, manifest fields, symbol names looked
#: up on load); part of the cache key.  Bump it when any of these changes.
ENTRY_FORMAT = 3

#: Modules whose source is hashed into the cache key: they write the expressions,
#: hence the generated C.  This module is deliberately not among them: what it
#: contributes to a library is the code-generator options, the compiler command
#: (compiler identity, CFLAGS, _LIBS) and the entry layout, and each of those is
#: hashed explicitly (CODEGEN_OPTIONS, _compiler_id, CFLAGS, _LIBS, ENTRY_FORMAT).  The
#: rest of this file (locking, fault detection, fallbacks, warnings) does not
#: change a library, and hashing it would make every edit of that plumbing
#: recompile every cached layout (~40 s each).
_SOURCES = ("symbolic_model.py", "symbolic_lu.py", "quadrature.py", "spline_basis.py", "layout.py", "kernel.py")

#: Seconds a compilation may take before it counts as failed.
_COMPILE_TIMEOUT_S = 1800

_warned: set[str] = set()  # messages already warned about in this process
_failed: dict[str, str] = {}  # cache entry -> why its build failed in this process (not retried)


def forget_process_state() -> None:
    """Forget the warnings already given and the builds that failed in this process.

    Each fault is otherwise warned about once per process, and a failed build is not retried; a
    process that changes its compiler or cache (a test, a long-lived service) calls this to start afresh.
    """
    _warned.clear()
    _failed.clear()


class CodegenWarning(UserWarning):
    """Base class: the cached generated code could not be used as it was; results are still correct."""


class VMFallbackWarning(CodegenWarning):
    """Generated code could not be built or loaded; CasADi's VM evaluates the same functions (slower)."""


class CacheRebuiltWarning(CodegenWarning):
    """A corrupt cache entry was found and rebuilt."""


class CacheFallbackWarning(CodegenWarning):
    """The code cache is not writable; a private cache of the user is used instead."""


class _Unwritable(Exception):
    """A cache directory cannot be created, locked or written into.

    ``corrupt`` says what is wrong with the entry if it exists but is corrupt.
    """

    def __init__(self, why: str) -> None:
        super().__init__(why)
        self.why = why
        self.corrupt = ""


class _BuildFailed(Exception):
    """Code generation, compilation or loading of a fresh build failed."""

    def __init__(self, why: str) -> None:
        super().__init__(why)
        self.why = why


def cache_dir() -> Path:
    """Root directory of the compiled-code cache.

    Returns
    -------
    Path
        ``$MPC_NEEDLE_CACHE``, else ``$XDG_CACHE_HOME/mpc-needle``, else
        ``~/.cache/mpc-needle``.  It need not exist or be writable.
    """
    env = os.environ.get("MPC_NEEDLE_CACHE")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "mpc-needle"


def private_cache_dir() -> Path:
    """Per-user fallback cache used when :func:`cache_dir` is not writable.

    Returns
    -------
    Path
        ``<tempfile.gettempdir()>/mpc-needle-<uid>`` (not created here).
    """
    return Path(tempfile.gettempdir()) / f"mpc-needle-{os.getuid()}"


def _find_compiler() -> tuple[str | None, str]:
    """The C compiler to use: (path, "") or (None, why there is none)."""
    if os.environ.get("MPC_NEEDLE_NO_COMPILE", "") not in ("", "0"):
        return None, "compilation disabled by MPC_NEEDLE_NO_COMPILE"
    cc = os.environ.get("CC", "").strip()
    if cc:
        # an explicit $CC is the user's choice: never silently replace it by another compiler
        path = shutil.which(cc)
        return (path, "") if path else (None, f"CC={cc!r} is not an executable program")
    for name in ("cc", "gcc", "clang"):
        path = shutil.which(name)
        if path:
            return path, ""
    return None, "no C compiler found (install gcc or clang, or set CC)"


def find_compiler() -> str | None:
    """Path of the C compiler to use, or None.

    Returns
    -------
    str or None
        ``$CC`` if set (None if it is not an executable program), else the first
        of cc, gcc, clang on ``PATH``; None if ``MPC_NEEDLE_NO_COMPILE`` is set
        to anything but ``0``.
    """
    return _find_compiler()[0]


def _compiler_id(compiler: str) -> str:
    """First line of ``compiler --version`` (the path if it prints nothing); part of the cache key."""
    try:
        out = subprocess.run([compiler, "--version"], capture_output=True, text=True, errors="replace",
                             timeout=30).stdout
    except (OSError, subprocess.SubprocessError):
        out = ""
    return out.splitlines()[0] if out.strip() else compiler


def cache_key(layout: ShapeLayout, compiler: str | None) -> str:
    """Content hash identifying the generated library of a layout.

    Parameters
    ----------
    layout : ShapeLayout
        The discretisation.
    compiler : str or None
        Path of the C compiler (its ``--version`` line is hashed), or None.

    Returns
    -------
    str
        20 hexadecimal digits; the name of the entry directory.
    """
    h = hashlib.sha256()
    h.update(f"entry format {ENTRY_FORMAT}\n".encode())
    h.update(repr(layout).encode())
    import scipy

    for version in (ca.__version__, np.__version__, scipy.__version__):  # numbers baked into the code
        h.update(version.encode())
    here = Path(__file__).resolve().parent
    for name in _SOURCES:
        h.update((here / name).read_bytes())
    h.update(repr(sorted(CODEGEN_OPTIONS.items())).encode())
    if compiler:
        h.update(_compiler_id(compiler).encode())
    h.update(" ".join(CFLAGS + _LIBS).encode())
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
class Kernel:
    """The compiled model kernel of a library (:mod:`mpc_needle.model.codegen.kernel`), called through ctypes.

    Attributes
    ----------
    library : ctypes.CDLL
    update : ctypes function
        ``update(model, pose) -> int``: :meth:`NeedleModel.update` in C.
    w, iw : ndarray
        Work arrays of the generated solve (scratch, shared by the models of the layout).
    """

    library: ctypes.CDLL
    update: Callable
    refresh: Callable
    peek: Callable
    tip_jacobian: Callable
    controls: Callable
    rollout: Callable
    w: np.ndarray
    iw: np.ndarray


#: The kernel's entry points and their argument types (``model`` is a pointer to its struct; see kernel.py).
_KERNEL_ARGS = {
    "update": [ctypes.c_void_p, ctypes.c_void_p],
    "refresh": [ctypes.c_void_p],
    "peek": [ctypes.c_void_p, ctypes.c_void_p],
    "tip_jacobian": [ctypes.c_void_p],
    "controls": [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_longlong, ctypes.c_void_p, ctypes.c_void_p,
                 ctypes.c_void_p],
    "rollout": [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_longlong, ctypes.c_void_p, ctypes.c_void_p,
                ctypes.c_void_p, ctypes.c_void_p],
}


def _kernel(lib: Path, layout: ShapeLayout) -> Kernel | None:
    """The kernel of a built library (AttributeError/OSError if the library does not hold it)."""
    key = layout.key()
    dll = ctypes.CDLL(str(lib))
    work = getattr(dll, f"shape_{key}_work")
    sizes = [ctypes.c_longlong() for _ in range(4)]
    work(*(ctypes.byref(s) for s in sizes))
    jac_sizes = [ctypes.c_longlong() for _ in range(4)]
    getattr(dll, f"tipjac_{key}_work")(*(ctypes.byref(s) for s in jac_sizes))
    funs = {}
    for name, args in _KERNEL_ARGS.items():
        f = getattr(dll, f"mpcn_{name}_{key}")
        f.argtypes, f.restype = args, ctypes.c_int
        funs[name] = f
    n_w = max(1, sizes[3].value, jac_sizes[3].value)
    n_iw = max(1, sizes[2].value, jac_sizes[2].value)
    return Kernel(dll, **funs, w=np.zeros(n_w), iw=np.zeros(n_iw, dtype=np.int64))


@dataclass(frozen=True, eq=False)
class ModelFunctions:
    """Callable shape and Jacobian functions of one layout, with fast buffers.

    ``kernel`` is the compiled model kernel (None with CasADi's VM: the models then run their Python mechanics).
    """

    layout: ShapeLayout
    shape: ca.Function
    tip_jacobian: ca.Function
    report: BuildReport
    kernel: Kernel | None = None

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


_Loaded = tuple[ca.Function, ca.Function, Path, Kernel]


def _sha(path: Path) -> str:
    """SHA-256 of a file's bytes, hexadecimal."""
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _strerror(exc: OSError) -> str:
    """The system's message for an OSError, with the file name if known."""
    where = f" ({exc.filename})" if exc.filename else ""
    return f"{exc.strerror or exc}{where}"


def _dl_error(exc: Exception, lib: Path) -> str:
    """The loader's message for ``lib`` out of CasADi's long error text."""
    text = str(exc)
    found = re.findall(rf"Error code: {re.escape(str(lib))}: (.*)", text)
    if found:
        return found[-1].strip()
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    return (lines[-1] if lines else type(exc).__name__)[:200]


def _check(entry: Path, layout: ShapeLayout) -> _Loaded | str:
    """Load a cache entry.

    Returns
    -------
    tuple or str
        (shape, tip_jacobian, library) if the entry is valid; otherwise what is
        wrong with it, or "" if it has no manifest (never built, or a first
        build that did not finish).
    """
    try:
        text = (entry / "manifest.json").read_bytes()
    except FileNotFoundError:
        return ""
    except OSError as exc:
        return f"manifest.json cannot be read: {_strerror(exc)}"
    try:
        meta = json.loads(text)
        name = Path(meta["library"]).name
        expected = str(meta["sha256"])
    except (ValueError, KeyError, TypeError):
        return "manifest.json is not a valid manifest"
    lib = entry / name
    try:
        actual = _sha(lib)
    except FileNotFoundError:
        return f"library {name} is missing"
    except OSError as exc:
        return f"library {name} cannot be read: {_strerror(exc)}"
    if actual != expected:
        return f"library {name} does not match its checksum (truncated or modified)"
    key = layout.key()
    try:
        shape, jac = ca.external(f"shape_{key}", str(lib)), ca.external(f"tipjac_{key}", str(lib))
    except RuntimeError as exc:
        return f"library {name} does not load: {_dl_error(exc, lib)}"
    try:
        kernel = _kernel(lib, layout)
    except (OSError, AttributeError) as exc:
        return f"library {name} has no model kernel ({exc})"
    return shape, jac, lib, kernel


@contextlib.contextmanager
def _locked(entry: Path) -> Iterator[None]:
    """Hold the exclusive build lock of an entry, creating the entry if needed.

    Raises
    ------
    _Unwritable
        If the entry or its lock file cannot be created, or the lock not taken.
    """
    try:
        entry.mkdir(parents=True, exist_ok=True)
        # read-only is enough for flock, and works on a lock file created by another user
        fd = os.open(entry / ".lock", os.O_RDONLY | os.O_CREAT | os.O_CLOEXEC, 0o666)
    except OSError as exc:
        raise _Unwritable(exc.strerror or str(exc)) from exc
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX)
        except OSError as exc:
            raise _Unwritable(f"cannot lock: {exc.strerror or exc}") from exc
        yield
    finally:
        os.close(fd)  # releases the lock (so does the death of the process)


def _build(entry: Path, layout: ShapeLayout, compiler: str) -> None:
    """Generate and compile the library of ``layout`` into ``entry`` (lock held).

    Raises
    ------
    _Unwritable
        If no temporary build directory can be created in the entry.
    _BuildFailed
        If code generation, compilation or installing the result fails.
    """
    from .symbolic_model import build_functions

    for old in entry.glob("build-*"):  # left by crashed builds: none is running, we hold the lock
        shutil.rmtree(old, ignore_errors=True)
    try:
        tmp = Path(tempfile.mkdtemp(prefix="build-", dir=entry))
    except OSError as exc:
        raise _Unwritable(exc.strerror or str(exc)) from exc
    try:
        funs = build_functions(layout)
        src, out = tmp / "model.c", tmp / "model.so"
        try:
            gen = ca.CodeGenerator("model.c", dict(CODEGEN_OPTIONS))
            gen.add(funs["shape"])
            gen.add(funs["tip_jacobian"])
            gen.generate(str(tmp) + os.sep)
            with src.open("a") as fh:  # the model's update mechanics, calling the generated solve
                fh.write(kernel_source(layout))
        except RuntimeError as exc:
            raise _BuildFailed(f"CasADi's code generator failed: {str(exc).strip()[-300:]}") from exc
        try:
            proc = subprocess.run([compiler, *CFLAGS, "-o", str(out), str(src), *_LIBS], capture_output=True,
                                  text=True, errors="replace", timeout=_COMPILE_TIMEOUT_S)
        except subprocess.TimeoutExpired as exc:
            raise _BuildFailed(f"the C compiler {compiler} timed out after {_COMPILE_TIMEOUT_S} s") from exc
        except OSError as exc:
            raise _BuildFailed(f"the C compiler {compiler} cannot be run: {exc.strerror or exc}") from exc
        if proc.returncode != 0 or not out.is_file():
            tail = (proc.stderr.strip() or proc.stdout.strip())[-300:] or "no output"
            raise _BuildFailed(f"the C compiler {compiler} failed (exit status {proc.returncode}): {tail}")
        # a fresh file name per build: the dynamic loader identifies libraries by
        # path, so a rebuilt library must not reuse the name of one already loaded
        name = f"model-{tmp.name[len('build-'):]}.so"
        meta = {"sha256": _sha(out), "library": name, "layout": repr(layout), "compiler": _compiler_id(compiler),
                "cflags": list(CFLAGS), "casadi": ca.__version__, "format": ENTRY_FORMAT,
                "built": time.strftime("%Y-%m-%dT%H:%M:%S")}
        try:
            os.replace(src, entry / "model.c")
            os.replace(out, entry / name)
            (tmp / "manifest.json").write_text(json.dumps(meta, indent=1))
            os.replace(tmp / "manifest.json", entry / "manifest.json")
        except OSError as exc:
            raise _BuildFailed(f"cannot install the built library in {entry}: {_strerror(exc)}") from exc
        for old in entry.glob("model-*.so"):
            if old.name != name:
                old.unlink(missing_ok=True)  # safe on POSIX even if mapped elsewhere
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _load_or_build(entry: Path, layout: ShapeLayout, compiler: str) -> tuple[_Loaded, bool, str]:
    """Functions of a cache entry, built under its lock if it is missing or corrupt.

    Returns
    -------
    loaded : tuple
        (shape, tip_jacobian, library).
    built : bool
        Whether this call built the library.
    problem : str
        What was wrong with the entry if it was corrupt and has been rebuilt, else "".

    Raises
    ------
    _Unwritable
        If the entry must be built and cannot be written.
    _BuildFailed
        If the build fails or the fresh library does not load.
    """
    found = _check(entry, layout)
    if not isinstance(found, str):
        return found, False, ""  # valid: nothing is written, so this works in a read-only cache
    try:
        with _locked(entry):
            found = _check(entry, layout)  # under the lock: another process may have built it meanwhile
            if not isinstance(found, str):
                return found, False, ""
            _build(entry, layout, compiler)
            loaded = _check(entry, layout)
            if isinstance(loaded, str):
                raise _BuildFailed(f"the freshly built library does not load: {loaded}")
            return loaded, True, found
    except _Unwritable as exc:
        exc.corrupt = found
        raise


def _private_cache() -> Path:
    """Create (or check) the private fallback cache.

    Raises
    ------
    _Unwritable
        If it cannot be created, or is not a directory of mode 0700 owned by this user
        (libraries are loaded from it: another user must not be able to plant one).
    """
    path = private_cache_dir()
    try:
        path.mkdir(mode=0o700, exist_ok=True)
        st = path.lstat()
    except OSError as exc:
        raise _Unwritable(exc.strerror or str(exc)) from exc
    if not stat.S_ISDIR(st.st_mode) or st.st_uid != os.getuid() or st.st_mode & 0o077:
        raise _Unwritable(f"{path} is not a directory of mode 0700 owned by uid {os.getuid()}")
    return path


def _warn_once(category: type[CodegenWarning], message: str, stacklevel: int) -> None:
    """Warn, unless the same message was already given in this process."""
    text = f"mpc_needle: {message}"
    if text not in _warned:
        _warned.add(text)
        warnings.warn(text, category, stacklevel=stacklevel + 1)


def vm_functions(layout: ShapeLayout, reason: str = "requested") -> ModelFunctions:
    """Functions evaluated by CasADi's VM (no compilation).

    Parameters
    ----------
    layout : ShapeLayout
        The discretisation.
    reason : str
        Recorded in the report.

    Returns
    -------
    ModelFunctions
        With ``report.backend == "vm"``.
    """
    from .symbolic_model import build_functions

    t0 = time.perf_counter()
    funs = build_functions(layout)
    return ModelFunctions(layout, funs["shape"], funs["tip_jacobian"],
                          BuildReport("vm", False, time.perf_counter() - t0, "", reason))


def _vm_fallback(layout: ShapeLayout, backend: str, reason: str) -> ModelFunctions:
    """VM functions with one :class:`VMFallbackWarning`, or RuntimeError if ``backend == "compiled"``."""
    if backend == "compiled":
        raise RuntimeError(f"generated code unavailable: {reason}")
    _warn_once(VMFallbackWarning, f"using CasADi's virtual machine instead of generated C code (same results, "
               f"slower): {reason}", stacklevel=3)
    return vm_functions(layout, reason)


def load_functions(layout: ShapeLayout, backend: str = "auto") -> ModelFunctions:
    """Load compiled functions for a layout, building them if needed.

    Parameters
    ----------
    layout : ShapeLayout
        The discretisation.
    backend : {"auto", "compiled", "vm"}
        ``"auto"`` compiles when it can and falls back to the VM (with one
        warning) otherwise; ``"compiled"`` raises instead of falling back;
        ``"vm"`` never compiles.

    Returns
    -------
    ModelFunctions
        The functions and a :class:`BuildReport` of what was done.

    Raises
    ------
    RuntimeError
        With ``backend="compiled"``, if no compiled library can be had.

    Warns
    -----
    CacheRebuiltWarning
        A corrupt cache entry was rebuilt.
    CacheFallbackWarning
        The cache is not writable; the private cache was used.
    VMFallbackWarning
        No compiler, the build failed, or no cache is writable: the VM is used.
    """
    if backend not in ("auto", "compiled", "vm"):
        raise ValueError(f"backend must be 'auto', 'compiled' or 'vm', not {backend!r}")
    if backend == "vm":
        return vm_functions(layout)
    t0 = time.perf_counter()
    compiler, why = _find_compiler()
    if compiler is None:
        return _vm_fallback(layout, backend, why)
    root = cache_dir()
    key = cache_key(layout, compiler)
    entry = root / key
    if str(entry) in _failed:  # already failed (and warned) in this process: do not retry
        return _vm_fallback(layout, backend, _failed[str(entry)])
    note: tuple[type[CodegenWarning], str] | None = None
    try:
        try:
            loaded, built, problem = _load_or_build(entry, layout, compiler)
            if problem:
                note = CacheRebuiltWarning, f"the code cache entry {entry} was corrupt ({problem}); rebuilt it"
        except _Unwritable as exc:
            unwritable = f"the code cache {root} is not writable ({exc.why})"
            if exc.corrupt:
                unwritable = (f"the code cache entry {entry} is corrupt ({exc.corrupt}) and cannot be rebuilt: "
                              f"{unwritable}")
            try:
                private = _private_cache()
                loaded, built, _ = _load_or_build(private / key, layout, compiler)
            except _Unwritable as exc2:
                raise _BuildFailed(f"{unwritable}, nor is the private cache {private_cache_dir()} ({exc2.why})"
                                   ) from exc2
            note = CacheFallbackWarning, f"{unwritable}; using the private cache {private}"
    except (_BuildFailed, OSError, RuntimeError, subprocess.SubprocessError) as exc:
        # _BuildFailed carries a message; anything else is unexpected, so name its type
        why = exc.why if isinstance(exc, _BuildFailed) else f"{type(exc).__name__}: {exc}"[:300]
        _failed[str(entry)] = why
        return _vm_fallback(layout, backend, why)
    if note is not None:
        _warn_once(*note, stacklevel=2)
    report = BuildReport("compiled", built, time.perf_counter() - t0, str(loaded[2]))
    return ModelFunctions(layout, loaded[0], loaded[1], report, loaded[3])
