"""The ``colontexture`` command: a thin front end over :mod:`ColonTextureLib.pipeline`.

Exit status: 0 on success, 2 on bad input or arguments (one ``error: ...`` line on stderr),
1 on an unexpected failure. Nothing partial is ever left in an output folder.

One module per command group, each with its ``add_parser(subparsers)`` and ``run(args)``:
:mod:`.run`, :mod:`.phantom`, :mod:`.demo`, :mod:`.render`, :mod:`.bake` (``bake``, ``report``),
:mod:`.batch`, :mod:`.export`, :mod:`.unfold` and :mod:`.locate`; :mod:`.common` holds what they
share, :mod:`.progress` the stage bars and :mod:`.session` what holds around every command
(signals, exit statuses, the libraries' output).
"""

from __future__ import annotations

import argparse

from .. import __version__
from ..memory import restart_with_huge_pages
from . import bake, batch, demo, export, locate, phantom, render, run, unfold
from .common import Parser
from .session import execute

__all__ = ["build_parser", "entry", "main"]

COMMAND_MODULES = (run, phantom, demo, render, bake, batch, export, unfold, locate)  # in the order --help lists


def build_parser() -> argparse.ArgumentParser:
    """The ``colontexture`` parser: each command module's subparser, and ``--verbose`` on every command."""
    parser = Parser(prog="colontexture", description="Seam-free texture coordinates for colon surface meshes.")
    parser.add_argument("--version", action="version", version=f"colontexture {__version__}")
    commands = parser.add_subparsers(dest="command", required=True, parser_class=Parser)
    for module in COMMAND_MODULES:
        module.add_parser(commands)
    for command in commands.choices.values():
        command.add_argument(
            "--verbose", action="store_true", help="also print what the libraries (VTK, ITK, GDCM) said on the way"
        )
    return parser


def entry() -> int:
    """The ``colontexture`` command: :func:`main` in a process whose ``malloc`` uses huge pages
    (:func:`~ColonTextureLib.memory.restart_with_huge_pages`; the same results, less time)."""
    restart_with_huge_pages()
    return main()


def main(argv: list[str] | None = None) -> int:
    """Run the command ``argv`` names (default: this process's arguments); returns its exit status."""
    args = build_parser().parse_args(argv)
    handlers = {name: module.run for module in COMMAND_MODULES for name in module.COMMANDS}
    return execute(handlers[args.command], args)
