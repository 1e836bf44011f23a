"""The commands and the command-line options shared by several of them (nothing heavy imported:
``lightfit --help`` and a command's ``--help`` load no torch)."""

from __future__ import annotations

import argparse

from lightfit_torch.limits import (
    AUTO_PROJECTION,
    DEFAULT_MAX_LIGHTS,
    MAX_LIGHTS,
    PROJECTION_CHOICES,
)

# Every command: the module of this package that defines it, and its line in ``lightfit --help``,
# in the order they are listed there.
COMMANDS: dict[str, tuple[str, str]] = {
    "fit": ("fit", "fit ambient + N directional lights to panoramas, one JSON line per file"),
    "export": ("export", "write the fitted lights as glTF, GLB, USD, three.js or Blender files"),
    "export-onnx": (
        "onnx", "write probe.onnx, fit.onnx, refine.onnx and shading.onnx (and their JSON)"
    ),
    "check-onnx": (
        "onnx", "check exported models against torch in onnxruntime, print a JSON report"
    ),
    "preview": (
        "render",
        "render virtual objects lit and shadowed by the fitted lights inside the panorama",
    ),
    "compare": (
        "render",
        "sheet comparing fits with several light counts (or the one --lights auto chooses, "
        "with its error curve): lights, probes, error maps",
    ),
    "render-probe": (
        "render",
        "render the probe sphere under a record's lights with the GLSL shader, to EXR or PNG",
    ),
    "view": ("render", "interactive window of the preview scene (drag to look around)"),
}


def add_command(subparsers, name: str, **kwargs) -> argparse.ArgumentParser:
    """The parser of command ``name``, with its help line from :data:`COMMANDS`."""
    return subparsers.add_parser(name, help=COMMANDS[name][1], **kwargs)


def add_projection_argument(parser: argparse.ArgumentParser) -> None:
    """``--projection``: the layout the files are stored in (see ``io.layouts``)."""
    parser.add_argument(
        "--projection", choices=PROJECTION_CHOICES, default=AUTO_PROJECTION,
        help="how the files are stored: auto (default: 2:1 latlong, 3:4 cross-vertical, "
        "4:3 cross-horizontal, 6:1 strip), latlong, angular (Debevec), mirrorball (as "
        "probe libraries store it), mirrorball-photo (the raw photograph of the ball, its "
        "mirror image), cross-vertical (HDRShop), cross-horizontal, strip",
    )  # fmt: skip


def add_light_count_arguments(parser: argparse.ArgumentParser) -> None:
    """``--max-error`` and ``--max-lights``: the bounds of ``--lights auto`` (checked by
    ``pipeline.FitOptions``)."""
    parser.add_argument(
        "--max-error", type=float, default=None, metavar="E",
        help="with --lights auto, the dense relative error to meet, in (0, 1), e.g. 0.02",
    )  # fmt: skip
    parser.add_argument(
        "--max-lights", type=int, default=None, metavar="K",
        help=f"with --lights auto, the most lights per panorama, 1 to {MAX_LIGHTS} (default "
        f"{DEFAULT_MAX_LIGHTS}); a panorama that needs more gets K and \"met\": false",
    )  # fmt: skip
