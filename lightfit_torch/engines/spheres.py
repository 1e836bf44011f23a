"""What an engine's picture of a sphere should show: the checks of the exported scenes.

Convention:
    A sphere of radius 1 at the origin seen through an orthographic camera of half-width 1
    on lightfit's +Z looking along -Z, an S x S picture with rows from the top (the preview's
    probe, ``render.probe_image_normals``): the pixel (i, j) covers the square of x in
    [j, j + 1] * 2 / S - 1 and y in 1 - [i + 1, i] * 2 / S and shows the sphere point
    (x, y, sqrt(1 - x^2 - y^2)), its normal. A white Lambertian sphere shows the exact IBL
    of the panorama at that normal (``ibl.probe_radiance``); a mirror sphere shows the
    radiance arriving along the camera ray's reflection, ``mirror_directions``.
"""

from __future__ import annotations

import torch

from lightfit_torch.frames import direction_to_uv

__all__ = ["clear_of_sources", "footprint_normals", "latlong_radiance", "mirror_directions"]

# The camera ray's travel, lightfit's frame.
VIEW_TRAVEL = (0.0, 0.0, -1.0)


def footprint_normals(size: int, per_side: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Normals at per_side x per_side evenly spaced points of every pixel's square.

    Args:
        size: S, the picture's width and height in pixels.
        per_side: K points along each side of a pixel (K^2 per pixel), at the centres of a
            K x K grid of sub-squares.

    Returns:
        normals (S, S, K^2, 3) float64, lightfit's frame (zero off the sphere), and inside
        (S, S) bool: every point of the pixel on the sphere.
    """
    offsets = (torch.arange(per_side, dtype=torch.float64) + 0.5) / per_side
    corners = torch.arange(size, dtype=torch.float64)
    along = ((corners[:, None] + offsets[None, :]) * (2.0 / size)).reshape(size, per_side)
    x = (along - 1.0)[None, :, None, :].expand(size, size, per_side, per_side)
    y = (1.0 - along)[:, None, :, None].expand(size, size, per_side, per_side)
    x, y = x.reshape(size, size, -1), y.reshape(size, size, -1)
    r2 = x * x + y * y
    normals = torch.stack((x, y, (1.0 - r2).clamp_min(0.0).sqrt()), dim=-1)
    on_sphere = r2 < 1.0
    return normals * on_sphere.unsqueeze(-1), on_sphere.all(dim=-1)


def mirror_directions(normals: torch.Tensor) -> torch.Tensor:
    """(..., 3) the directions a mirror of these unit normals (..., 3) shows to the camera:
    the camera ray's travel (0, 0, -1) reflected, d - 2 (d . n) n."""
    travel = normals.new_tensor(VIEW_TRAVEL)
    return travel - 2.0 * (normals @ travel)[..., None] * normals


def clear_of_sources(
    directions: torch.Tensor, towards: torch.Tensor, angles_deg: torch.Tensor, clearance_deg: float
) -> torch.Tensor:
    """Whether every direction of a pixel lies ``clearance_deg`` outside every source's disc.

    Args:
        directions: (..., K, 3) unit directions (a pixel's reflected directions).
        towards: (N, 3) unit directions towards the sources' centres.
        angles_deg: (N,) the sources' angular diameters, degrees.
        clearance_deg: the margin outside each disc's rim, degrees.

    Returns:
        (...) bool.
    """
    cosines = (directions @ towards.to(directions.dtype).T).clamp(-1.0, 1.0)
    apart = torch.rad2deg(torch.acos(cosines))
    return (apart > angles_deg.to(directions.dtype) / 2 + clearance_deg).all(dim=-1).all(dim=-1)


def latlong_radiance(pixels: torch.Tensor, directions: torch.Tensor) -> torch.Tensor:
    """A latlong panorama looked up bilinearly along directions (the pixel centres as
    samples, wrapping around in u and clamped at the poles: what an engine's linear
    environment lookup returns).

    Args:
        pixels: (H, W, 3) linear RGB, rows from the top (``frames.direction_to_uv``).
        directions: (..., 3) directions, lightfit's frame.

    Returns:
        (..., 3) RGB radiance, the dtype of ``directions``.
    """
    height, width, _ = pixels.shape
    image = pixels.to(directions.dtype)
    uv = direction_to_uv(directions)
    column = uv[..., 0] * width - 0.5
    row = (uv[..., 1] * height - 0.5).clamp(0.0, height - 1.0)
    left, top = column.floor(), row.floor()
    fx, fy = (column - left)[..., None], (row - top)[..., None]
    x0 = left.long() % width
    x1 = (x0 + 1) % width
    y0 = top.long()
    y1 = (y0 + 1).clamp(max=height - 1)
    upper = image[y0, x0] * (1 - fx) + image[y0, x1] * fx
    lower = image[y1, x0] * (1 - fx) + image[y1, x1] * fx
    return upper * (1 - fy) + lower * fy
