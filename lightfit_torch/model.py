"""The shading model of METHOD.md (eqs. 4-6): ambient plus N directional lights.

This is the single definition of the equation. The fitter differentiates it, the ONNX export
traces it and the GLSL shader of the renderer mirrors it line by line; tests prove they agree.
"""

from __future__ import annotations

import torch

__all__ = ["shade"]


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
        ka: ambient reflection coefficient, a float or a tensor broadcastable to (..., 1).

    Returns:
        (..., P, 3) RGB radiance; leading dimensions broadcast between the arguments.
    """
    cosines = torch.relu(normals @ directions.transpose(-1, -2))  # (..., P, N)
    return (ka * ambient).unsqueeze(-2) + cosines @ radiance
