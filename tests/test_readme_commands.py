"""Every command line of the README's examples runs, as printed, and succeeds.

The lines are read from the README's ``bash`` blocks (the set-up block is what CI
itself runs, so it is only parsed here).  Each ``mpc-needle`` line is parsed by the
real argument parser in the default run; the cheap ones are also executed there,
and the ones that take minutes (:data:`SLOW`) only with ``-m slow``.  Every
execution runs in a scratch directory (the README's relative paths, e.g.
``sims/...``, are linked there) and must exit with status 0.
"""

from __future__ import annotations

import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

from mpc_needle.cli import build_parser, normalise_argv

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()
#: Subcommands whose examples take minutes (the benchmark, sweeps, comparisons, soak runs), or about one with an
#: empty code cache, as in CI (``codegen``: every default layout's generated code, 58 s cold on 2 cores).
SLOW = ("mpc-needle bench", "mpc-needle compare", "mpc-needle sweep", "mpc-needle soak", "python sims/",
        "mpc-needle codegen")
#: Examples that run a closed-loop trial and draw it frame by frame (about 20 s), or the hard plant, whose
#: generated code (its four layers) only that example builds (200 s with an empty cache, as in CI): slow too.
SLOW_WORDS = ("--animate", "--scenario", "--plant hard")


def _bash_lines() -> list[tuple[int, str]]:
    """(block index, command line) of every bash block, comments stripped."""
    out = []
    for i, block in enumerate(re.findall(r"```bash\n(.*?)```", README, flags=re.S)):
        for line in block.splitlines():
            line = line.split("  #")[0].strip()
            if line and not line.startswith("#"):
                out.append((i, line))
    return out


LINES = _bash_lines()
SETUP = [line for i, line in LINES if i == 0]
EXAMPLES = [line for i, line in LINES if i > 0]


def test_the_readme_has_examples_of_every_command():
    commands = {line.split()[1] for line in EXAMPLES if line.startswith("mpc-needle ")}
    parser_commands = set(build_parser().subcommands)
    assert commands == parser_commands


def test_the_setup_block_installs_and_runs_the_tests():
    assert SETUP == ["python3 -m venv .venv && .venv/bin/pip install '.[test]' && .venv/bin/mpc-needle compare",
                     ".venv/bin/python -m pytest"]
    ci = (ROOT / ".ci" / "run").read_text()
    assert all(line in ci for line in SETUP)


@pytest.mark.parametrize("line", [line for line in EXAMPLES if line.startswith("mpc-needle ")] +
                         [SETUP[0].split("&& .venv/bin/")[-1]])
def test_every_command_line_parses(line):
    build_parser().parse_args(_argv(line)[1:])


def _argv(line: str) -> list[str]:
    return normalise_argv(shlex.split(line))  # the same preprocessing as main()


def _run(line: str, tmp_path: Path) -> subprocess.CompletedProcess:
    (tmp_path / "sims").symlink_to(ROOT / "sims")
    argv = shlex.split(line)
    if argv[0] == "mpc-needle":
        argv = [sys.executable, "-m", "mpc_needle", *argv[1:]]
    elif argv[0] == "python":
        argv = [sys.executable, *argv[1:]]
    return subprocess.run(argv, cwd=tmp_path, capture_output=True, text=True, timeout=1800)


@pytest.mark.parametrize("line", [pytest.param(line, marks=pytest.mark.slow)
                                  if line.startswith(SLOW) or any(w in line for w in SLOW_WORDS) else line
                                  for line in EXAMPLES])
def test_every_example_runs_as_printed(line, tmp_path):
    if line.startswith("mpc-needle report"):  # a report of the results the line before it wrote
        before = EXAMPLES[EXAMPLES.index(line) - 1]
        assert _run(before, tmp_path).returncode == 0
        (tmp_path / "sims").unlink()
    proc = _run(line, tmp_path)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "Traceback" not in proc.stderr


def test_the_cli_docstring_lists_every_command():
    import mpc_needle.cli as cli

    listed = set(re.findall(r"^\* ``([a-z-]+)``", cli.__doc__, flags=re.M))
    assert listed == set(build_parser().subcommands)
