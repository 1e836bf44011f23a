"""``lightfit export``: fit records into glTF, USD, three.js or Blender files.

Parsing and printing only; the files are made by :mod:`lightfit_torch.engines`.
"""

from __future__ import annotations

import argparse
import sys

from lightfit_torch.cli.options import add_command
from lightfit_torch.limits import EXPORT_AMBIENTS, EXPORT_FORMATS, UNITS


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = add_command(
        subparsers,
        "export",
        description="Write one file per fitted record of a `lightfit fit` JSON-lines file, "
        "named after its panorama, holding every light (with its size), the panorama's path "
        "and, for a record of residual mode (`lightfit fit --residual`), its residual "
        "environment's path (both relative to the file), else its ambient; aligned with the "
        "panorama and in the target's units. Error records are skipped with a note (exit "
        "status 1); records of the paper's mode with no light (the ambient alone, which "
        "--lights auto may choose) are left out with a note.",
    )
    parser.add_argument("records", metavar="LIGHTS.jsonl", help="output of `lightfit fit`")
    parser.add_argument(
        "--format", required=True, metavar="FORMAT", help=f"one of {', '.join(EXPORT_FORMATS)}"
    )
    parser.add_argument("--out", required=True, metavar="DIR", help="folder to write to")
    parser.add_argument(
        "--units", default="relative", metavar="UNITS",
        help="relative: the panorama's units (default); photometric: 683 lm/W "
        f"(one of {', '.join(UNITS)})",
    )  # fmt: skip
    parser.add_argument(
        "--index", type=int, default=None, metavar="I", help="only record I (from 0)"
    )
    parser.add_argument(
        "--ambient", default="sh", metavar="AMBIENT",
        help="three.js and Blender, records of the paper's mode: sh (default) lights with "
        "the record's ambient_sh (three: a LightProbe; Blender: the World's SH), constant "
        "with the uniform ambient (records without ambient_sh get it anyway; one of "
        f"{', '.join(EXPORT_AMBIENTS)})",
    )  # fmt: skip
    parser.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from lightfit_torch.engines import export_records

    result = export_records(
        args.records, args.format, args.out, args.units, args.index, args.ambient
    )
    for path in result.written:
        print(path)
    for note in result.skipped + result.without_lights:
        print(f"lightfit export: {note}", file=sys.stderr)
    return 1 if result.skipped else 0
