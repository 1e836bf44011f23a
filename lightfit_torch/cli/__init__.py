"""The ``lightfit`` command: argument parsing and printing only, no maths.

Each sub-command lives in a module of this package exposing ``register(subparsers)``, which
adds its parsers and sets ``run`` (a callable taking the parsed namespace and returning the
exit status). The commands call the same public functions a Python user would.

Only the module of the command being run is imported (``options.COMMANDS`` names it); the
others are listed by their help line alone, and the command modules import torch and the
rest where a command runs, so ``lightfit --help`` and ``lightfit fit --help`` are quick.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

from lightfit_torch import __version__
from lightfit_torch.cli.options import COMMANDS
from lightfit_torch.errors import LightfitError


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The parser of ``lightfit``: the full parser of ``command`` (of its module's commands),
    and a help line alone for every other command (for all, when ``command`` is None)."""
    parser = argparse.ArgumentParser(
        prog="lightfit",
        description="Fit ambient + N directional lights to HDR panoramas (Madsen et al. 2003).",
    )
    parser.add_argument("--version", action="version", version=f"lightfit {__version__}")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    registered: set[str] = set()
    if command is not None:
        module = importlib.import_module(f"{__name__}.{COMMANDS[command][0]}")
        module.register(subparsers)
        registered = set(subparsers.choices)
    for name, (_, line) in COMMANDS.items():
        if name not in registered:
            subparsers.add_parser(name, help=line, add_help=False)
    # List the commands in the order of COMMANDS, whichever were registered first.
    subparsers._choices_actions.sort(key=lambda action: list(COMMANDS).index(action.dest))
    return parser


def _command(argv: list[str]) -> str | None:
    """The command named on the command line, if any (the first argument not an option)."""
    for arg in argv:
        if not arg.startswith("-"):
            return arg if arg in COMMANDS else None
    return None


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser(_command(argv))
    args = parser.parse_args(argv)
    try:
        return int(args.run(args))
    except LightfitError as error:
        print(f"lightfit {args.command}: error: {error}", file=sys.stderr)
        return error.exit_code
    except BrokenPipeError:
        # The reader of our output went away (e.g. `| head`): stop quietly, as Unix tools do.
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.__stdout__.fileno())
        return 1
    except KeyboardInterrupt:
        print(f"lightfit {args.command}: interrupted", file=sys.stderr)
        return 130


def entry_point() -> None:
    sys.exit(main())
