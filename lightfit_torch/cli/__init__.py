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
import signal
import sys

from lightfit_torch.cli.options import COMMANDS
from lightfit_torch.errors import LightfitError


class _Version(argparse.Action):
    """``--version``: the installed version, read from the package metadata only when asked
    (a Ctrl-C at start-up then always falls inside :func:`main`)."""

    def __init__(self, option_strings: list[str], dest: str = argparse.SUPPRESS, **_) -> None:
        super().__init__(
            option_strings, dest, nargs=0, default=argparse.SUPPRESS,
            help="show the version and exit",
        )  # fmt: skip

    def __call__(self, parser, namespace, values, option_string=None) -> None:
        import lightfit_torch

        print(f"lightfit {lightfit_torch.__version__}")  # to standard output, as argparse's
        parser.exit()


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The parser of ``lightfit``: the full parser of ``command`` (of its module's commands),
    and a help line alone for every other command (for all, when ``command`` is None)."""
    parser = argparse.ArgumentParser(
        prog="lightfit",
        description="Fit ambient + N directional lights to HDR panoramas (Madsen et al. 2003).",
    )
    parser.add_argument("--version", action=_Version)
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
    """Run ``lightfit`` with ``argv`` (default: the process's arguments); the exit status.

    One rule for every command: 0 done, 1 a file that failed (an error record, an unreadable
    input, an unwritable output: also any OSError that reaches here), 2 a bad argument or
    option value (argparse's own, or a :class:`~lightfit_torch.errors.UsageError`), 130 an
    interrupt; each failure is one line ``lightfit <command>: error: <message>`` on standard
    error, never a traceback.
    """
    argv = sys.argv[1:] if argv is None else list(argv)
    command = _command(argv)
    try:
        args = build_parser(command).parse_args(argv)
    except KeyboardInterrupt:  # while the command's module loads
        print(f"{f'lightfit {command}' if command else 'lightfit'}: interrupted", file=sys.stderr)
        return 130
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
    except OSError as error:
        # A file the command's own checks did not foresee (a disk filling up, a folder made
        # read-only meanwhile): still one line, naming the file, never a traceback.
        print(f"lightfit {args.command}: error: {_os_error_line(error)}", file=sys.stderr)
        return 1


def _os_error_line(error: OSError) -> str:
    """``"<file>: <reason>"`` for an OSError (both files of a failed rename), one line."""
    reason = error.strerror or str(error) or type(error).__name__
    names = [name for name in (error.filename, error.filename2) if name is not None]
    if not names:
        return " ".join(reason.split())
    files = " -> ".join(str(name) if isinstance(name, int) else os.fsdecode(name) for name in names)
    return " ".join(f"{files}: {reason}".split())


def entry_point() -> None:
    status = main()
    # A Ctrl-C while the interpreter shuts down would end it by the signal, not with our status.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    sys.exit(status)
