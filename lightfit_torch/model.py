"""The shading model of METHOD.md (eqs. 4-6): ambient plus N lights, and light models.

This is the single definition of the equation. The fitter differentiates it (``torch.func``,
see ``projection``), the ONNX export traces it and the GLSL shader of the renderer mirrors it
line by line; tests prove they agree.

A light model is its per-light shading function, the *lobe*: the radiance of a white
Lambertian probe at each normal under one light of unit radiance. The shading of ambient + N
lights is then ``ka * A + sum_k S_k * lobe_k``, linear in the ambient A and the radiances S;
each light's direction and any shape parameters of the model are the nonlinear unknowns the
solver moves. The default model, :data:`DIRECTIONAL`, has the clamped-cosine lobe
``max(0, n . d)`` of a distant light and no shape parameters.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import torch

__all__ = ["DIRECTIONAL", "LightModel", "clamped_cosine", "shade"]


def clamped_cosine(normals: torch.Tensor, directions: torch.Tensor) -> torch.Tensor:
    """Lobes of directional lights: ``max(0, n_p . d_k)``.

    Args:
        normals: (P, 3) unit surface normals, world frame (+Y up, see ``frames``).
        directions: (..., N, 3) unit vectors pointing towards each light.

    Returns:
        (..., N, P) the shading of each normal by each light of unit radiance.
    """
    return torch.relu(directions @ normals.transpose(-1, -2))


def shade(
    normals: torch.Tensor,
    ambient: torch.Tensor,
    directions: torch.Tensor,
    radiance: torch.Tensor,
    ka: float | torch.Tensor = 1.0,
) -> torch.Tensor:
    """Radiance of a white Lambertian surface under ambient + N directional lights.

    ``M_i = ka * A + sum_k S_k * max(0, n_i . d_k)`` per RGB channel, with diffuse
    coefficient k_d = 1 and white albedo C = (1, 1, 1), normalised as in METHOD.md: a light
    of radiance S facing a normal head-on gives radiance S, and a uniform environment of
    radiance c seen as pure ambient gives c (with ka = 1).

    Args:
        normals: (..., P, 3) unit surface normals, world frame (+Y up, see ``frames``).
        ambient: (..., 3) ambient RGB radiance.
        directions: (..., N, 3) unit vectors pointing towards each light.
        radiance: (..., N, 3) RGB radiance of each light.
        ka: ambient coefficient, a float or a tensor broadcastable to (..., 1).

    Returns:
        (..., P, 3) RGB radiance; leading dimensions broadcast between the arguments.
    """
    return _shading(ambient, clamped_cosine(normals, directions), radiance, ka)


def _shading(
    ambient: torch.Tensor,
    lobes: torch.Tensor,
    radiance: torch.Tensor,
    ka: float | torch.Tensor,
) -> torch.Tensor:
    """``ka * A + sum_k S_k lobe_k``: ambient (..., 3), lobes (..., N, P), radiance (..., N, 3)
    -> (..., P, 3). The composition every light model shares."""
    return (ka * ambient).unsqueeze(-2) + lobes.transpose(-1, -2) @ radiance


Lobes = Callable[[torch.Tensor, torch.Tensor, torch.Tensor], torch.Tensor]


class LightModel(NamedTuple):
    """A light model for the solver: its lobe function and nothing else.

    Attributes:
        name: for messages and records.
        lobes: ``lobes(normals (P, 3), directions (..., N, 3), shape (..., N, E)) ->
            (..., N, P)``, the shading of each normal by each light of unit radiance; light k's
            lobe may depend only on light k's direction and shape (the solver relies on it).
            Written with torch operations that ``torch.func`` can differentiate.
        shape_size: E, nonlinear shape parameters per light besides its direction (0: none).
        shape_start: (E,) start value of the shape parameters (empty when E = 0).
    """

    name: str
    lobes: Lobes
    shape_size: int = 0
    shape_start: tuple[float, ...] = ()

    def shade(
        self,
        normals: torch.Tensor,
        ambient: torch.Tensor,
        directions: torch.Tensor,
        radiance: torch.Tensor,
        shape: torch.Tensor | None = None,
        ka: float | torch.Tensor = 1.0,
    ) -> torch.Tensor:
        """``ka * A + sum_k S_k lobe_k``: (..., P, 3), arguments as :func:`shade` plus the
        shape parameters (..., N, E)."""
        if shape is None:
            shape = directions.new_zeros(directions.shape[:-1] + (self.shape_size,))
        return _shading(ambient, self.lobes(normals, directions, shape), radiance, ka)


DIRECTIONAL = LightModel(
    "directional", lambda normals, directions, shape: clamped_cosine(normals, directions)
)
