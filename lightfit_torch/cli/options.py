"""Command-line options shared by several commands."""

from __future__ import annotations

import argparse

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
