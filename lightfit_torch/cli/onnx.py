"""``lightfit export-onnx`` and ``lightfit check-onnx``: parsing and printing only.

The work is done by :mod:`lightfit_torch.onnx.check`, the functions a Python user calls.
"""

from __future__ import annotations

import argparse
import json
from typing import Any

from lightfit_torch.cli.options import add_command
from lightfit_torch.onnx.check import check_models, export_models
from lightfit_torch.onnx.common import (
    DEFAULT_LIGHTS,
    DEFAULT_OPSET,
    MAX_EXPORT_LIGHTS,
    SUPPORTED_OPSETS,
)
from lightfit_torch.onnx.polish import DEFAULT_ITERATIONS, DEFAULT_PRECISION, PRECISIONS

DEFAULT_OUT = "models"


def _int_in(low: int, high: int | None, what: str):
    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer {what}, got {text!r}") from None
        if value < low or (high is not None and value > high):
            bounds = f"{low} to {high}" if high is not None else f"at least {low}"
            raise argparse.ArgumentTypeError(f"expected {bounds} {what}, got {value}")
        return value

    return parse


def register(subparsers: Any) -> None:
    export = add_command(
        subparsers, "export-onnx",
        description=(
            "Export the probe step, the estimator, the polish and the shading model to ONNX, "
            "each with a JSON description of its inputs, outputs, frame, units and budgets."
        ),
    )
    export.add_argument(
        "--out",
        default=DEFAULT_OUT,
        metavar="FOLDER",
        help=f"output folder (default {DEFAULT_OUT})",
    )
    export.add_argument(
        "--lights",
        type=_int_in(1, MAX_EXPORT_LIGHTS, "lights"),
        default=DEFAULT_LIGHTS,
        help=f"light count of fit.onnx and refine.onnx, 1 to {MAX_EXPORT_LIGHTS} "
        f"(default {DEFAULT_LIGHTS})",
    )
    export.add_argument(
        "--ka",
        type=float,
        default=1.0,
        help="ambient coefficient fit.onnx fits with, fixed in it (default 1.0)",
    )
    export.add_argument(
        "--iterations",
        type=_int_in(1, None, "iterations"),
        default=DEFAULT_ITERATIONS,
        help=f"Levenberg-Marquardt iterations of refine.onnx (default {DEFAULT_ITERATIONS})",
    )
    export.add_argument(
        "--quality-rotations",
        type=_int_in(0, None, "rotations"),
        default=0,
        metavar="R",
        help="measure fit.onnx's quality bar on the bundled panoramas under R rotations each "
        "(16: the bar's 128 pairs; minutes at N = 8) and write it in fit.json as "
        "measured_quality (default 0: not measured)",
    )
    export.add_argument(
        "--opset",
        type=_int_in(SUPPORTED_OPSETS.start, SUPPORTED_OPSETS.stop - 1, "opset"),
        default=DEFAULT_OPSET,
        help=f"ONNX opset (default {DEFAULT_OPSET})",
    )
    export.add_argument(
        "--precision",
        choices=tuple(PRECISIONS),
        default=DEFAULT_PRECISION,
        help="arithmetic inside refine.onnx, whose inputs and outputs are float32 "
        f"(default {DEFAULT_PRECISION})",
    )
    export.set_defaults(run=run_export)

    check = add_command(
        subparsers, "check-onnx",
        description=(
            "Run the parity suite and the quality bar on the models in FOLDER (onnxruntime, "
            "CPU) and print a JSON report; exit status 1 if a figure is out of tolerance."
        ),
    )
    check.add_argument("folder", metavar="FOLDER", help="folder written by lightfit export-onnx")
    check.add_argument(
        "--panoramas",
        metavar="DIR",
        help="real panoramas for fit targets (default: the bundled examples/hdri)",
    )
    check.add_argument(
        "--rotations",
        type=_int_in(1, None, "rotations"),
        default=16,
        help="problems per real panorama, each turned by a random rotation (default 16)",
    )
    check.add_argument(
        "--synthetic",
        type=_int_in(0, None, "synthetic problems"),
        default=128,
        help="synthetic problems (default 128)",
    )
    check.add_argument(
        "--threads", type=_int_in(1, None, "threads"), help="onnxruntime threads (default: its own)"
    )
    check.set_defaults(run=run_check)


def run_export(args: argparse.Namespace) -> int:
    paths = export_models(
        args.out, args.lights, args.iterations, args.opset, args.precision, args.ka,
        args.quality_rotations,
    )  # fmt: skip
    for path in paths:
        print(path)
    return 0


def run_check(args: argparse.Namespace) -> int:
    report = check_models(
        args.folder,
        panoramas=args.panoramas,
        rotations=args.rotations,
        synthetic=args.synthetic,
        threads=args.threads,
    )
    print(json.dumps(report, indent=2, allow_nan=False))
    return 0 if report["passed"] else 1
