"""Provenance of saved results: package versions, git revision, time."""

from __future__ import annotations

import dataclasses
import platform
import subprocess
import time
from importlib import metadata
from pathlib import Path

import numpy as np

PACKAGES = ("mpc-needle", "casadi", "numpy", "scipy", "osqp", "ruckig", "filterpy", "matplotlib", "tqdm", "pillow",
            "distributed")


def package_versions() -> dict[str, str]:
    """Installed versions of the packages a result depends on ("missing" if absent)."""
    out = {}
    for name in PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "missing"
    return out


def git_revision(path: str | Path | None = None) -> str | None:
    """Git revision of the work tree at ``path`` (default: the source tree the package runs from), with
    ``-dirty`` when tracked files have changed, or None (an installed wheel, no git)."""
    here = Path(__file__).resolve().parent if path is None else Path(path)
    try:
        proc = subprocess.run(["git", "-C", str(here), "rev-parse", "HEAD"], capture_output=True, text=True,
                              timeout=5)
        dirty = subprocess.run(["git", "-C", str(here), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=5)
    except (OSError, subprocess.SubprocessError):
        return None
    if proc.returncode != 0:
        return None
    rev = proc.stdout.strip()
    return rev + ("-dirty" if dirty.returncode == 0 and dirty.stdout.strip() else "")


def provenance() -> dict:
    """Versions, git revision, Python, platform and UTC time, for JSON sidecars."""
    return {"versions": package_versions(), "git_revision": git_revision(), "python": platform.python_version(),
            "platform": platform.platform(), "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}


def to_jsonable(obj):
    """``json.dumps`` default: dataclasses as dicts, arrays as lists, numpy scalars as Python numbers."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return dataclasses.asdict(obj)
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, (np.floating, np.integer, np.bool_)):
        return obj.item()
    return str(obj)
