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

from lightfit_torch.frames import icosphere, sh_basis
from lightfit_torch.model import DIRECTIONAL, LightModel

__all__ = ["DENSE_POINTS", "ambient_sh", "dense_normals", "dense_rel_rmse", "dense_squared_error"]

# Vertices of the icosphere subdivided 4 times: 10 * 4**4 + 2.
DENSE_SUBDIVISIONS = 4
DENSE_POINTS = 10 * 4**DENSE_SUBDIVISIONS + 2


@lru_cache(maxsize=4)
def _dense_normals(dtype: torch.dtype) -> torch.Tensor:
    return icosphere(DENSE_SUBDIVISIONS, dtype)[0]


def dense_normals(dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """(DENSE_POINTS, 3) even unit normals, world frame, on which the dense error is scored."""
    return _dense_normals(dtype).clone()


def dense_squared_error(
    dense_targets: torch.Tensor,
    ambient: torch.Tensor,
    directions: torch.Tensor,
    radiance: torch.Tensor,
    ka: float | torch.Tensor = 1.0,
    normals: torch.Tensor | None = None,
    shape: torch.Tensor | None = None,
    model: LightModel = DIRECTIONAL,
) -> torch.Tensor:
    """||shade - true IBL||^2 on the dense normals, summed over normals and channels, in float64.

    The one dense error of the package: the search's judge ranks refined starts by it, the fit
    of N grown from N - 1 and the light count compare fits by it (through
    :func:`dense_rel_rmse`), and records report it. Everything is shaded in float64, so two
    fits are ranked by their lights, not by the rounding of their shading.

    Args:
        dense_targets: (..., D, 3) true probe radiance at ``normals`` (``ibl.probe_radiance``
            or a moment accumulator's ``probe_radiance(dense_normals())``).
        ambient (..., 3), directions (..., N, 3), radiance (..., N, 3): the lights; N may be 0.
        ka: the ambient coefficient.
        normals: (D, 3); default :func:`dense_normals` in the targets' dtype.
        shape: (..., N, E) the lights' shape parameters, for a ``model`` that has some.
        model: the light model the lights belong to (``model.DIRECTIONAL``: the paper's).

    Returns:
        (...) float64.
    """
    if normals is None:
        normals = _dense_normals(dense_targets.dtype).to(dense_targets.device)
    wide = torch.float64
    prediction = model.shade(
        normals.to(wide), ambient.to(wide), directions.to(wide), radiance.to(wide),
        None if shape is None else shape.to(wide),
        ka.to(wide) if isinstance(ka, torch.Tensor) else ka,
    )  # fmt: skip
    return (prediction - dense_targets.to(wide)).square().sum(dim=(-1, -2))


def dense_rel_rmse(
    dense_targets: torch.Tensor,
    ambient: torch.Tensor,
    directions: torch.Tensor,
    radiance: torch.Tensor,
    ka: float | torch.Tensor = 1.0,
    normals: torch.Tensor | None = None,
    shape: torch.Tensor | None = None,
    model: LightModel = DIRECTIONAL,
) -> torch.Tensor:
    """||shade - true IBL|| / ||true IBL|| on the dense normals (0 where both are 0).

    Args:
        as :func:`dense_squared_error`.

    Returns:
        (...) the dense relative error, in float64.
    """
    squared = dense_squared_error(
        dense_targets, ambient, directions, radiance, ka, normals, shape, model
    )  # fmt: skip
    error = squared.sqrt()
    scale = dense_targets.to(torch.float64).square().sum(dim=(-1, -2)).sqrt()
    return torch.where(scale > 0, error / scale.clamp_min(torch.finfo(torch.float64).tiny), error)


def ambient_sh(
    dense_radiance: torch.Tensor, normals: torch.Tensor | None = None
) -> torch.Tensor:
    """The 9 spherical-harmonic coefficients that best give a probe radiance, per channel.

    The least-squares fit, on the dense normals, of ``sum_i c_i Y_i(n)`` (``frames.sh_basis``)
    to ``dense_radiance``: what the lights leave of the true IBL (the paper's mode), or the
    IBL of the residual environment (residual mode). The normals are even on the sphere, so
    this is the projection onto the 9 functions up to the sampling's rounding.

    Args:
        dense_radiance: (..., D, 3) probe radiance at ``normals``.
        normals: (D, 3); default :func:`dense_normals` in the radiance's dtype (its
            projection made once).

    Returns:
        (..., 9, 3) float64 coefficients c_i, linear radiance in the panorama's units.
    """
    if normals is None:
        projection = _sh_projection(dense_radiance.dtype).to(dense_radiance.device)
    else:
        projection = torch.linalg.pinv(sh_basis(normals.to(torch.float64)))  # (9, D)
    return projection @ dense_radiance.to(torch.float64)


@lru_cache(maxsize=4)
def _sh_projection(dtype: torch.dtype) -> torch.Tensor:
    """(9, D) float64 least-squares projection onto ``sh_basis`` at the dense normals in
    ``dtype``: made once, not once a panorama."""
    return torch.linalg.pinv(sh_basis(_dense_normals(dtype).to(torch.float64)))
