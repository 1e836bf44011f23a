"""Command-line options shared by several commands."""

from __future__ import annotations

import argparse

from lightfit_torch.count import DEFAULT_MAX_LIGHTS
from lightfit_torch.fit import MAX_LIGHTS
from lightfit_torch.projections import AUTO, CHOICES


def add_projection_argument(parser: argparse.ArgumentParser) -> None:
    """``--projection``: the layout the files are stored in (see ``projections``)."""
    parser.add_argument(
        "--projection", choices=CHOICES, default=AUTO,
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
