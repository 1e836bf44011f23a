"""The dense error: how well fitted lights shade a probe seen at many more normals than were fitted.

The fit sees the probe at its P points (320 face normals by default), so the error it reports,
``rel_rmse``, is measured on the points it was fitted to; between them the shading of N lights
can be worse. The dense error scores the same lights on :data:`DENSE_POINTS` even normals (the
vertices of a four-times subdivided icosahedron) against the true IBL of the panorama at those
normals, computed from the same cell moments as the fitted targets: it is exact up to the
probe step's accuracy and is the figure to compare fits by (README, "Which error to read").
"""

from __future__ import annotations

from functools import lru_cache

import torch

from lightfit_torch.frames import icosphere
from lightfit_torch.model import shade

__all__ = ["DENSE_POINTS", "dense_normals", "dense_rel_rmse"]

# Vertices of the icosphere subdivided 4 times: 10 * 4**4 + 2.
DENSE_SUBDIVISIONS = 4
DENSE_POINTS = 10 * 4**DENSE_SUBDIVISIONS + 2


@lru_cache(maxsize=4)
def _dense_normals(dtype: torch.dtype) -> torch.Tensor:
    return icosphere(DENSE_SUBDIVISIONS, dtype)[0]


def dense_normals(dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """(DENSE_POINTS, 3) even unit normals, world frame, on which the dense error is scored."""
    return _dense_normals(dtype).clone()


def dense_rel_rmse(
    dense_targets: torch.Tensor,
    ambient: torch.Tensor,
    directions: torch.Tensor,
    radiance: torch.Tensor,
    ka: float | torch.Tensor = 1.0,
    normals: torch.Tensor | None = None,
) -> torch.Tensor:
    """||shade - true IBL|| / ||true IBL|| on the dense normals (0 where both are 0).

    Args:
        dense_targets: (..., D, 3) true probe radiance at ``normals`` (``ibl.probe_radiance``
            or a moment accumulator's ``probe_radiance(dense_normals())``).
        ambient (..., 3), directions (..., N, 3), radiance (..., N, 3): the lights; N may be 0.
        normals: (D, 3); default :func:`dense_normals` in the targets' dtype.

    Returns:
        (...) the dense relative error, in float64.
    """
    if normals is None:
        normals = _dense_normals(dense_targets.dtype).to(dense_targets.device)
    prediction = shade(normals, ambient, directions, radiance, ka).to(torch.float64)
    truth = dense_targets.to(torch.float64)
    error = (prediction - truth).square().sum(dim=(-1, -2)).sqrt()
    scale = truth.square().sum(dim=(-1, -2)).sqrt()
    return torch.where(scale > 0, error / scale.clamp_min(torch.finfo(torch.float64).tiny), error)
