"""Provenance of saved results: package versions, git revision, time."""

from __future__ import annotations

import platform
import subprocess
import time
from importlib import metadata
from pathlib import Path

PACKAGES = ("mpc-needle", "casadi", "numpy", "scipy", "osqp", "ruckig", "filterpy", "matplotlib")


def package_versions() -> dict[str, str]:
    """Installed versions of the packages a result depends on ("missing" if absent)."""
    out = {}
    for name in PACKAGES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = "missing"
    return out


def git_revision() -> str | None:
    """Git revision of the source tree the package runs from, or None (installed wheel, no git)."""
    here = Path(__file__).resolve().parent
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
