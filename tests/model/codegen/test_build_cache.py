"""Cache of generated code: builds keyed by content, and each fault of issue 6 injected.

Faults: no compiler (disabled, ``$CC`` missing, failing or not runnable); corrupt
entries (truncated library, garbage with a matching checksum, garbage manifest,
missing library); two processes building the same layout at once; a read-only cache
(as an unprivileged user, and under ``/proc``); a stale lock and a crashed build.
Each must give correct results with exactly one :class:`codegen.CodegenWarning`.
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
import shutil
import subprocess
import sys
import tempfile
import textwrap
import time
import warnings
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mpc_needle.model.codegen import build as codegen
from mpc_needle.model.codegen.layout import ShapeLayout

TINY = ShapeLayout(segments=2, order=3, regular_points=4, open_points=4, open_segments=2)

#: The directory holding the package under test, for child processes.
PACKAGE_ROOT = Path(codegen.__file__).resolve().parents[3]
#: The system temporary directory (the tests redirect tempfile.tempdir).
SYSTEM_TMP = tempfile.gettempdir()
NOBODY = 65534


def _z() -> np.ndarray:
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


def _inputs() -> list[np.ndarray]:
    """A straight insertion and one with the base shifted and tilted (a bent needle)."""
    bent = _z()
    bent[TINY.inputs["base_position"]] = [0.002, -0.001, -0.1]
    bent[TINY.inputs["base_rotation"]] = Rotation.from_rotvec([0.05, -0.03, 0.02]).as_matrix().ravel()
    return [_z(), bent]


def _outputs(funs: codegen.ModelFunctions) -> list[np.ndarray]:
    """Shape and tip Jacobian at each of :func:`_inputs`."""
    return [np.asarray(f(z)).ravel() for z in _inputs() for f in (funs.shape, funs.tip_jacobian)]


def _assert_same(outputs: list, reference: list[np.ndarray]) -> None:
    """Compiled by the same compiler with the same flags from the same C: bitwise identical."""
    assert len(outputs) == len(reference)
    for a, b in zip(outputs, reference):
        assert np.array_equal(np.asarray(a), b)


def _assert_vm_close(outputs: list, reference: list[np.ndarray]) -> None:
    """VM versus compiled code, to 1e-12 relative.

    Both evaluate the same expression graph in the same order of operations, and
    -fno-fast-math forbids the compiler to reassociate; only the contraction of
    a*b+c into FMA instructions (on targets that have them by default, e.g. aarch64)
    may change roundings, by an ulp (1e-16) per operation propagated through a small,
    well-conditioned banded solve.  1e-12 leaves four orders of magnitude for that
    (on x86-64 the two agree bitwise) and still catches any real difference.
    """
    assert len(outputs) == len(reference)
    for a, b in zip(outputs, reference):
        a = np.asarray(a)
        assert np.all(np.isfinite(a))
        assert np.abs(a - b).max() <= 1e-12 * np.abs(b).max()


def _codegen_warnings(record: list[warnings.WarningMessage]) -> list[warnings.WarningMessage]:
    return [w for w in record if issubclass(w.category, codegen.CodegenWarning)]


@dataclass(frozen=True)
class Pristine:
    """A cache with TINY built by the system compiler, and the reference outputs."""

    root: Path
    entry: Path
    outputs: list[np.ndarray]

    def copy_to(self, root: Path) -> Path:
        """Copy the entry into another cache root (a new path: never mapped by this process)."""
        return Path(shutil.copytree(self.entry, root / self.entry.name))


@pytest.fixture(autouse=True)
def _isolated(monkeypatch, tmp_path):
    """Fresh warning/failure memory, the system compiler, and a private temp dir per test."""
    codegen.forget_process_state()
    monkeypatch.delenv("CC", raising=False)
    monkeypatch.delenv("MPC_NEEDLE_NO_COMPILE", raising=False)
    (tmp_path / "tmp").mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path / "tmp"))  # where the private fallback cache goes


@pytest.fixture
def tmp_cache(tmp_path, monkeypatch) -> Path:
    root = tmp_path / "cache"
    monkeypatch.setenv("MPC_NEEDLE_CACHE", str(root))
    return root


@pytest.fixture(scope="module")
def pristine(tmp_path_factory) -> Pristine:
    with pytest.MonkeyPatch.context() as mp:
        mp.delenv("CC", raising=False)
        mp.delenv("MPC_NEEDLE_NO_COMPILE", raising=False)
        if codegen.find_compiler() is None:
            pytest.skip("no C compiler")
        root = tmp_path_factory.mktemp("pristine")
        mp.setenv("MPC_NEEDLE_CACHE", str(root))
        funs = codegen.load_functions(TINY, "compiled")
    return Pristine(root, Path(funs.report.library).parent, _outputs(funs))


def _build_dirs(root: Path) -> list[Path]:
    return list(root.glob("*/build-*"))


def test_build_then_load_from_cache(tmp_cache, pristine):
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        first = codegen.load_functions(TINY, "compiled")
        again = codegen.load_functions(TINY, "compiled")
    assert first.report.built and first.report.backend == "compiled"
    assert not again.report.built  # warm: loaded from the cache
    assert Path(again.report.library).parent.parent == tmp_cache
    assert not _codegen_warnings(w)
    _assert_same(_outputs(first), pristine.outputs)
    _assert_same(_outputs(again), pristine.outputs)
    assert not _build_dirs(tmp_cache)


def test_key_depends_on_what_determines_the_library(monkeypatch):
    other = ShapeLayout(segments=3, order=3, regular_points=4, open_points=4, open_segments=2)
    key = codegen.cache_key(TINY, None)
    assert key == codegen.cache_key(TINY, None)
    assert key != codegen.cache_key(other, None)
    # codegen.py is not hashed (see _SOURCES); what it contributes to a library is
    monkeypatch.setattr(codegen, "ENTRY_FORMAT", codegen.ENTRY_FORMAT + 1)
    assert codegen.cache_key(TINY, None) != key
    monkeypatch.undo()
    monkeypatch.setattr(codegen, "CODEGEN_OPTIONS", {"with_header": True})
    assert codegen.cache_key(TINY, None) != key
    monkeypatch.undo()
    monkeypatch.setattr(codegen, "CFLAGS", codegen.CFLAGS + ("-g",))
    assert codegen.cache_key(TINY, None) != key


# ---------------------------------------------------------------------------- no compiler


def _script(path: Path, body: str) -> Path:
    path.write_text("#!/bin/sh\n" + body)
    path.chmod(0o755)
    return path


@pytest.mark.parametrize("case", ["disabled", "cc-missing", "cc-false", "cc-exits-1", "cc-not-runnable"])
def test_no_compiler_uses_the_vm_with_one_warning(case, tmp_cache, tmp_path, pristine, monkeypatch):
    log = tmp_path / "cc.log"
    if case == "disabled":
        monkeypatch.setenv("MPC_NEEDLE_NO_COMPILE", "1")
        expected = "MPC_NEEDLE_NO_COMPILE"
    elif case == "cc-missing":  # $CC is honoured, not silently replaced by cc
        monkeypatch.setenv("CC", str(tmp_path / "no-such-compiler"))
        expected = "is not an executable program"
    elif case == "cc-false":
        monkeypatch.setenv("CC", "false")
        expected = "failed (exit status 1)"
    elif case == "cc-exits-1":
        monkeypatch.setenv("CC", str(_script(tmp_path / "broken-cc",
                                             f'echo "$*" >> {log}\necho "fatal: broken toolchain" >&2\nexit 1\n')))
        expected = "fatal: broken toolchain"
    else:  # executable bit set, but not a program: exec fails with ENOEXEC
        bad = tmp_path / "garbage-cc"
        bad.write_bytes(b"\x7fELF\x00garbage")
        bad.chmod(0o755)
        monkeypatch.setenv("CC", str(bad))
        expected = "cannot be run"
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        a = codegen.load_functions(TINY)
        b = codegen.load_functions(TINY)
    assert a.report.backend == b.report.backend == "vm"
    assert expected in a.report.reason
    (warning,) = _codegen_warnings(w)
    assert warning.category is codegen.VMFallbackWarning
    assert "virtual machine" in str(warning.message) and expected in str(warning.message)
    _assert_vm_close(_outputs(a), pristine.outputs)
    _assert_vm_close(_outputs(b), pristine.outputs)
    if log.exists():  # the failed build is not retried on the second call
        assert sum("-shared" in line for line in log.read_text().splitlines()) == 1
    assert not _build_dirs(tmp_cache)
    with pytest.raises(RuntimeError, match="generated code unavailable"):
        codegen.load_functions(TINY, "compiled")


# ---------------------------------------------------------------------------- corrupt entries


def _corrupt(entry: Path, how: str) -> str:
    """Damage a cache entry; returns a phrase the warning must contain."""
    manifest = entry / "manifest.json"
    lib = entry / json.loads(manifest.read_text())["library"]
    if how == "truncated":
        lib.write_bytes(lib.read_bytes()[:1000])
        return "does not match its checksum (truncated or modified)"
    if how == "garbage-with-matching-checksum":  # passes the checksum, fails in dlopen
        # (a new file name: a path this process has loaded would be served from the loader's cache)
        garbage = np.random.default_rng(0).bytes(20_000)
        (entry / "model-garbage.so").write_bytes(garbage)
        meta = json.loads(manifest.read_text())
        meta.update(library="model-garbage.so", sha256=hashlib.sha256(garbage).hexdigest())
        manifest.write_text(json.dumps(meta))
        return "library model-garbage.so does not load"
    if how == "garbage-manifest":
        manifest.write_bytes(b'{"sha256": "\xff\x00 not json')
        return "not a valid manifest"
    if how == "missing-library":
        lib.unlink()
        return "is missing"
    raise ValueError(how)


@pytest.mark.parametrize("how", ["truncated", "garbage-with-matching-checksum", "garbage-manifest", "missing-library"])
def test_corrupt_entry_is_rebuilt_with_one_warning(how, tmp_cache, pristine):
    entry = pristine.copy_to(tmp_cache)
    phrase = _corrupt(entry, how)
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        rebuilt = codegen.load_functions(TINY)
        again = codegen.load_functions(TINY)
    assert rebuilt.report.backend == "compiled" and rebuilt.report.built
    assert again.report.backend == "compiled" and not again.report.built
    (warning,) = _codegen_warnings(w)
    assert warning.category is codegen.CacheRebuiltWarning
    message = str(warning.message)
    assert f"the code cache entry {entry} was corrupt" in message and "rebuilt" in message
    assert phrase in message
    if how == "garbage-with-matching-checksum":
        assert "invalid ELF header" in message  # the loader's own words
    _assert_same(_outputs(rebuilt), pristine.outputs)
    _assert_same(_outputs(again), pristine.outputs)
    assert [p.name for p in entry.glob("model-*.so")] == [Path(rebuilt.report.library).name]
    assert json.loads((entry / "manifest.json").read_text())["library"] == Path(rebuilt.report.library).name
    assert not _build_dirs(tmp_cache)


# ---------------------------------------------------------------------------- concurrency

#: Child process: load TINY-like functions and print what happened as JSON.
CHILD = textwrap.dedent("""
    import json, os, sys, tempfile, time, warnings
    cfg = json.loads(sys.argv[1])
    if cfg.get("tempdir"):
        tempfile.tempdir = cfg["tempdir"]
    import numpy as np
    from mpc_needle.model.codegen import build as codegen
    from mpc_needle.model.codegen.layout import ShapeLayout
    layout = ShapeLayout(**cfg["layout"])
    if cfg.get("ready"):
        open(cfg["ready"], "w").close()
        while not os.path.exists(cfg["start"]):
            time.sleep(0.001)
    t0 = time.time()
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        funs = codegen.load_functions(layout)
    t1 = time.time()
    outputs = [np.asarray(f(np.array(z))).ravel().tolist() for z in cfg["inputs"]
               for f in (funs.shape, funs.tip_jacobian)]
    print(json.dumps({"backend": funs.report.backend, "built": funs.report.built, "library": funs.report.library,
                      "t0": t0, "t1": t1, "outputs": outputs,
                      "warnings": [[x.category.__name__, str(x.message)] for x in w
                                   if issubclass(x.category, codegen.CodegenWarning)]}))
""")


def _child_args(**cfg) -> list[str]:
    cfg = {"layout": asdict(TINY), "inputs": [z.tolist() for z in _inputs()], **cfg}
    return [sys.executable, "-c", CHILD, json.dumps(cfg)]


def _child_env(**env: str) -> dict[str, str]:
    return {"PATH": os.environ.get("PATH", "/usr/bin:/bin"), "PYTHONPATH": str(PACKAGE_ROOT),
            "PYTHONDONTWRITEBYTECODE": "1", **env}


def _result(proc: subprocess.CompletedProcess | subprocess.Popen, stdout: str, stderr: str) -> dict:
    assert proc.returncode == 0, stderr[-3000:]
    return json.loads(stdout.strip().splitlines()[-1])


def test_two_processes_build_once(tmp_cache, tmp_path, pristine):
    # a compiler that takes 1.5 s more, so that both processes are surely inside
    # load_functions while the build runs: the second must wait for the lock
    slow_cc = _script(tmp_path / "slow-cc", f'case " $* " in *" -shared "*) sleep 1.5 ;; esac\n'
                                            f'exec {codegen.find_compiler()} "$@"\n')
    start = tmp_path / "start"
    env = _child_env(MPC_NEEDLE_CACHE=str(tmp_cache), CC=str(slow_cc), HOME=str(tmp_path))
    procs = [subprocess.Popen(_child_args(ready=str(tmp_path / f"ready-{i}"), start=str(start)), env=env,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for i in range(2)]
    try:
        deadline = time.monotonic() + 120
        while not all((tmp_path / f"ready-{i}").exists() for i in range(2)):
            assert time.monotonic() < deadline and all(p.poll() is None for p in procs), "children did not start"
            time.sleep(0.01)
        start.touch()
        results = [_result(p, *p.communicate(timeout=120)) for p in procs]
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
    assert sorted(r["built"] for r in results) == [False, True]  # exactly one build
    assert all(r["backend"] == "compiled" and not r["warnings"] for r in results)
    assert max(r["t0"] for r in results) < min(r["t1"] for r in results)  # they really overlapped
    assert results[0]["library"] == results[1]["library"]
    assert results[0]["outputs"] == results[1]["outputs"]
    _assert_same(results[0]["outputs"], pristine.outputs)
    (entry,) = tmp_cache.iterdir()
    assert len(list(entry.glob("model-*.so"))) == 1
    assert not _build_dirs(tmp_cache)


# ---------------------------------------------------------------------------- crashed builds


def test_stale_lock_and_crashed_build_are_harmless(tmp_cache, pristine):
    entry = tmp_cache / codegen.cache_key(TINY, codegen.find_compiler())
    crashed = entry / "build-crashed0"
    crashed.mkdir(parents=True)
    (crashed / "model.c").write_text("/* half written */ static double f(")
    (crashed / "model.so").write_bytes(b"\x7fELF half")
    (entry / "model-orphan1.so").write_bytes(b"\x7fELF renamed, manifest never written")
    # a process takes the lock and dies holding it (SIGKILL: no clean-up of any kind)
    with subprocess.Popen([sys.executable, "-c", "import fcntl, sys, time; f = open(sys.argv[1], 'a'); "
                           "fcntl.flock(f, fcntl.LOCK_EX); print('locked', flush=True); time.sleep(60)",
                           str(entry / ".lock")], stdout=subprocess.PIPE, text=True) as locker:
        try:
            assert locker.stdout.readline().strip() == "locked"
        finally:
            locker.kill()
    with open(entry / ".lock") as fh:  # fail here rather than hang below if the lock were still held
        fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        funs = codegen.load_functions(TINY)
    assert funs.report.backend == "compiled" and funs.report.built
    assert not _codegen_warnings(w)  # no manifest: a cold entry, not a corrupt one
    _assert_same(_outputs(funs), pristine.outputs)
    assert not _build_dirs(tmp_cache)
    assert [p.name for p in entry.glob("model-*.so")] == [Path(funs.report.library).name]


# ---------------------------------------------------------------------------- read-only cache


def test_unwritable_cache_uses_the_private_cache(tmp_path, pristine, monkeypatch):
    # nothing can be created under /proc, not even by root
    root = Path("/proc/mpc-needle-test-cache")
    monkeypatch.setenv("MPC_NEEDLE_CACHE", str(root))
    private = codegen.private_cache_dir()
    assert private.parent == tmp_path / "tmp"
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        first = codegen.load_functions(TINY)
        again = codegen.load_functions(TINY)
    assert first.report.backend == again.report.backend == "compiled"
    assert first.report.built and not again.report.built
    assert Path(first.report.library).parent.parent == private
    (warning,) = _codegen_warnings(w)
    assert warning.category is codegen.CacheFallbackWarning
    assert str(warning.message) == (f"mpc_needle: the code cache {root} is not writable (No such file or "
                                    f"directory); using the private cache {private}")
    assert private.stat().st_mode & 0o777 == 0o700
    _assert_same(_outputs(first), pristine.outputs)
    _assert_same(_outputs(again), pristine.outputs)


@pytest.mark.parametrize("private", ["unwritable", "not-private"])
def test_no_writable_cache_uses_the_vm(private, tmp_path, pristine, monkeypatch):
    monkeypatch.setenv("MPC_NEEDLE_CACHE", "/proc/mpc-needle-test-cache")
    if private == "unwritable":
        monkeypatch.setattr(tempfile, "tempdir", "/proc/mpc-needle-test-tmp")
        expected = "No such file or directory"
    else:  # another user could plant a library there: refused
        codegen.private_cache_dir().mkdir(mode=0o777)
        codegen.private_cache_dir().chmod(0o777)
        expected = "is not a directory of mode 0700"
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        a = codegen.load_functions(TINY)
        b = codegen.load_functions(TINY)
    assert a.report.backend == b.report.backend == "vm"
    (warning,) = _codegen_warnings(w)
    assert warning.category is codegen.VMFallbackWarning
    assert "/proc/mpc-needle-test-cache is not writable" in str(warning.message)
    assert expected in str(warning.message)
    _assert_vm_close(_outputs(a), pristine.outputs)


@pytest.fixture(scope="module")
def unprivileged() -> list[str]:
    """Command prefix running a program as user and group 65534 (we are root: chmod alone stops nothing)."""
    setpriv = shutil.which("setpriv")
    if os.geteuid() != 0 or setpriv is None:
        pytest.skip("needs root and setpriv to run a child as an unprivileged user")
    prefix = [setpriv, f"--reuid={NOBODY}", f"--regid={NOBODY}", "--clear-groups"]
    probe = subprocess.run([*prefix, sys.executable, "-c", "import os, casadi, mpc_needle; print(os.getuid())"],
                           env=_child_env(HOME="/"), capture_output=True, text=True, timeout=120)
    if probe.returncode != 0 or probe.stdout.strip() != str(NOBODY):
        pytest.skip(f"cannot import the package as uid {NOBODY}: {probe.stderr[-500:]}")
    return prefix


@pytest.fixture
def shared_dir():
    """A directory the unprivileged user can reach (pytest's tmp_path is private to root)."""
    if any(not p.stat().st_mode & 0o001 for p in Path(SYSTEM_TMP).resolve().parents):
        pytest.skip(f"{SYSTEM_TMP} is not reachable by other users")
    path = Path(tempfile.mkdtemp(prefix="mpc-needle-ro-test-", dir=SYSTEM_TMP))
    path.chmod(0o755)
    yield path
    shutil.rmtree(path)


def _read_only(path: Path) -> None:
    for p in [path, *path.rglob("*")]:
        p.chmod(0o555 if p.is_dir() else 0o444)


@pytest.mark.parametrize("case", ["valid-entry", "no-entry", "corrupt-entry", "no-fallback"])
def test_read_only_cache_as_unprivileged_user(case, unprivileged, shared_dir, pristine):
    cache, home = shared_dir / "cache", shared_dir / "home"
    cache.mkdir()
    home.mkdir(mode=0o700)
    os.chown(home, NOBODY, NOBODY)
    if case in ("valid-entry", "corrupt-entry"):
        entry = pristine.copy_to(cache)
        if case == "corrupt-entry":
            _corrupt(entry, "truncated")
    _read_only(cache)  # root-owned, mode 0555: the child cannot write in it
    before = sorted(str(p) for p in cache.rglob("*"))
    # no-fallback: point the child's temp dir at the read-only cache, so the private cache fails too
    tempdir = str(cache) if case == "no-fallback" else None
    proc = subprocess.run([*unprivileged, *_child_args(tempdir=tempdir)], capture_output=True, text=True,
                          timeout=300, env=_child_env(MPC_NEEDLE_CACHE=str(cache), HOME=str(home), TMPDIR=str(home)))
    r = _result(proc, proc.stdout, proc.stderr)
    assert sorted(str(p) for p in cache.rglob("*")) == before  # nothing written into the read-only cache
    private = home / f"mpc-needle-{NOBODY}"
    if case == "valid-entry":  # loading writes nothing: works, silently
        assert r["backend"] == "compiled" and not r["built"] and not r["warnings"]
        assert Path(r["library"]).parent.parent == cache
        _assert_same(r["outputs"], pristine.outputs)
    elif case in ("no-entry", "corrupt-entry"):
        assert r["backend"] == "compiled" and r["built"]
        assert Path(r["library"]).parent.parent == private
        ((category, message),) = r["warnings"]
        assert category == "CacheFallbackWarning"
        tail = f"the code cache {cache} is not writable (Permission denied); using the private cache {private}"
        if case == "no-entry":
            assert message == f"mpc_needle: {tail}"
        else:
            assert message.startswith(f"mpc_needle: the code cache entry {cache}/")
            assert message.endswith(f"does not match its checksum (truncated or modified)) and cannot be rebuilt: "
                                    f"{tail}")
        _assert_same(r["outputs"], pristine.outputs)
    else:
        assert r["backend"] == "vm"
        ((category, message),) = r["warnings"]
        assert category == "VMFallbackWarning"
        assert f"the code cache {cache} is not writable (Permission denied), nor is the private cache" in message
        _assert_vm_close(r["outputs"], pristine.outputs)
