"""The ``lightfit`` command: argument parsing and printing only, no maths.

Each sub-command lives in a module of this package exposing ``register(subparsers)``, which
adds its parser and sets ``run`` (a callable taking the parsed namespace and returning the
exit status). The commands call the same public functions a Python user would.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

from lightfit_torch.errors import LightfitError

# Sub-command modules, in the order their commands are listed by ``lightfit --help``.
_COMMAND_MODULES = ("fit", "export", "onnx", "render")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="lightfit",
        description="Fit ambient + N directional lights to HDR panoramas (Madsen et al. 2003).",
    )
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in _COMMAND_MODULES:
        try:
            module = importlib.import_module(f"{__name__}.{name}")
        except ModuleNotFoundError as error:
            if error.name != f"{__name__}.{name}":
                raise
            continue
        module.register(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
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
