"""Progress bars of long commands (``sweep``, ``compare``, ``track``)."""

from __future__ import annotations

import sys


def progress(total: int, quiet: bool, desc: str):
    """A tqdm bar on stderr: trials done / total, rate, ETA and (via ``set_postfix``) failures.

    Off with ``quiet`` or when stderr is not a terminal (logs and CI stay clean).
    """
    from tqdm import tqdm

    return tqdm(total=total, unit="trial", desc=desc, disable=quiet or not sys.stderr.isatty(), dynamic_ncols=True)
