"""A Sphinx directive that writes the command-line reference from the argparse parser itself.

``.. mpc-needle-cli::`` (in MyST: a ``{mpc-needle-cli}`` fenced block) renders ``mpc-needle --help`` and then,
for every subcommand, a section with its ``--help`` text, so the reference cannot drift from the parser.
"""

from __future__ import annotations

import os

from docutils import nodes
from sphinx.util.docutils import SphinxDirective


class CliReference(SphinxDirective):
    """The ``mpc-needle`` parser's help, one section per subcommand."""

    has_content = False

    def run(self) -> list[nodes.Node]:
        os.environ.setdefault("COLUMNS", "100")  # argparse wraps at the terminal's width: fix it
        from mpc_needle.cli import build_parser

        parser = build_parser()
        parser.prog = "mpc-needle"
        out: list[nodes.Node] = [nodes.literal_block(text=parser.format_help())]
        for name, sub in parser.subcommands.items():
            section = nodes.section(ids=[f"cli-{name}"])
            section += nodes.title(text=f"mpc-needle {name}")
            section += nodes.literal_block(text=sub.format_help())
            out.append(section)
        return out


def setup(app):
    app.add_directive("mpc-needle-cli", CliReference)
    return {"version": "1", "parallel_read_safe": True}
