"""Frames, units and sphere samplings: the one place where lightfit's conventions live.

Convention:
    World frame: right-handed, **+Y up**. The centre column of a panorama (u = 0.5) looks
    towards **-Z**; moving right on the image turns towards **+X** (u = 0.75 looks at +X),
    so the image is seen as from inside the sphere, not mirrored.

    Panorama pixels: an equirectangular image of H rows and W = 2H columns, as stored in the
    file. ``u = x / W`` with x measured rightwards from the left edge, ``v = y / H`` with y
    measured downwards from the top edge, both continuous: the centre of pixel column j is
    u = (j + 0.5) / W, of pixel row i is v = (i + 0.5) / H. The top row (v = 0) is +Y (up).

    With polar angle theta = pi * v from +Y and azimuth phi = 2 * pi * (u - 0.5)::

        direction = (sin(theta) sin(phi), cos(theta), -sin(theta) cos(phi))

    Angles are radians everywhere inside the package; degrees appear only at the edges
    (JSON records and the command line): ``azimuth_deg`` is phi in degrees, in (-180, 180],
    0 at the panorama's centre column, positive towards +X (rightwards on the image);
    ``elevation_deg`` is 90 - theta in degrees, +90 straight up.

    Spherical harmonics (``sh_basis``, the records' ``ambient_sh``): the 9 real functions up
    to l = 2, in this order and with these constants, of the world frame's (x, y, z)::

        Y0 = 0.282095
        Y1 = 0.488603 y,  Y2 = 0.488603 z,  Y3 = 0.488603 x
        Y4 = 1.092548 x y,  Y5 = 1.092548 y z,  Y6 = 0.315392 (3 z^2 - 1),
        Y7 = 1.092548 x z,  Y8 = 0.546274 (x^2 - y^2)

    (Ramamoorthi & Hanrahan's order and constants, with z the world's z, so +Y up is Y1.)

    Other layouts of a light probe (Debevec's angular map, the mirror ball, cube crosses and
    strips) are stated in :mod:`lightfit_torch.io.layouts`: the same world frame, their pixel
    directions and exact per-pixel solid angles. Everything above holds for ``latlong``.
"""

from __future__ import annotations

import math
from functools import lru_cache

import torch

__all__ = [
    "azimuth_elevation_to_direction",
    "direction_to_azimuth_elevation",
    "direction_to_uv",
    "equirect_directions",
    "equirect_row_solid_angles",
    "fibonacci_sphere",
    "icosphere",
    "luminance",
    "probe_normals",
    "sh_basis",
    "tangent_basis",
    "uv_to_direction",
]


# Rec. 709 / sRGB luminance weights of linear RGB: "brightest" means largest luminance.
LUMINANCE_WEIGHTS = (0.2126, 0.7152, 0.0722)


def luminance(rgb: torch.Tensor) -> torch.Tensor:
    """(..., 3) linear RGB -> (...) Rec. 709 luminance."""
    return rgb @ rgb.new_tensor(LUMINANCE_WEIGHTS)


def uv_to_direction(uv: torch.Tensor) -> torch.Tensor:
    """Unit directions of continuous panorama coordinates.

    Args:
        uv: (..., 2) panorama coordinates (u rightwards, v downwards, both in [0, 1]).

    Returns:
        (..., 3) unit directions in the world frame (+Y up).
    """
    theta = math.pi * uv[..., 1]
    phi = 2.0 * math.pi * (uv[..., 0] - 0.5)
    sin_theta = torch.sin(theta)
    return torch.stack(
        (sin_theta * torch.sin(phi), torch.cos(theta), -sin_theta * torch.cos(phi)), dim=-1
    )


def direction_to_uv(directions: torch.Tensor) -> torch.Tensor:
    """Continuous panorama coordinates of directions; the inverse of :func:`uv_to_direction`.

    Args:
        directions: (..., 3) directions in the world frame; need not be unit length.

    Returns:
        (..., 2) (u, v) with u in [0, 1) and v in [0, 1].
    """
    d = directions / directions.norm(dim=-1, keepdim=True).clamp_min(1e-30)
    phi = torch.atan2(d[..., 0], -d[..., 2])
    theta = torch.acos(d[..., 1].clamp(-1.0, 1.0))
    u = torch.remainder(phi / (2.0 * math.pi) + 0.5, 1.0)
    return torch.stack((u, theta / math.pi), dim=-1)


def equirect_directions(
    h: int, w: int, dtype: torch.dtype = torch.float32, device: torch.device | str | None = None
) -> torch.Tensor:
    """Unit direction of every pixel centre of an h x w equirectangular panorama.

    Returns:
        (h, w, 3) unit directions in the world frame; row 0 is the top (up) of the image.
    """
    v = (torch.arange(h, dtype=torch.float64, device=device) + 0.5) / h
    u = (torch.arange(w, dtype=torch.float64, device=device) + 0.5) / w
    uv = torch.stack(torch.meshgrid(u, v, indexing="xy"), dim=-1)
    return uv_to_direction(uv).to(dtype)


def equirect_row_solid_angles(
    h: int, w: int, dtype: torch.dtype = torch.float64, device: torch.device | str | None = None
) -> torch.Tensor:
    """Exact solid angle (steradians) of one pixel in each row of an h x w panorama.

    A pixel of row i spans polar angles [pi i / h, pi (i + 1) / h] and 2 pi / w of azimuth,
    so its solid angle is (2 pi / w) (cos(theta_top) - cos(theta_bottom)). The h * w pixels
    sum to 4 pi exactly.

    Returns:
        (h,) solid angle per pixel of each row.
    """
    edges = torch.linspace(0.0, math.pi, h + 1, dtype=torch.float64, device=device)
    band = torch.cos(edges[:-1]) - torch.cos(edges[1:])
    return (band * (2.0 * math.pi / w)).to(dtype)


def direction_to_azimuth_elevation(directions: torch.Tensor) -> torch.Tensor:
    """Azimuth and elevation (radians) of directions, as defined in this module's convention.

    Args:
        directions: (..., 3) directions in the world frame.

    Returns:
        (..., 2) (azimuth in (-pi, pi], elevation in [-pi/2, pi/2]).
    """
    d = directions / directions.norm(dim=-1, keepdim=True).clamp_min(1e-30)
    azimuth = torch.atan2(d[..., 0], -d[..., 2])
    elevation = torch.asin(d[..., 1].clamp(-1.0, 1.0))
    return torch.stack((azimuth, elevation), dim=-1)


def azimuth_elevation_to_direction(az_el: torch.Tensor) -> torch.Tensor:
    """Unit directions from (azimuth, elevation) in radians; inverse of the function above.

    Args:
        az_el: (..., 2) azimuth and elevation in radians.

    Returns:
        (..., 3) unit directions in the world frame.
    """
    azimuth, elevation = az_el[..., 0], az_el[..., 1]
    cos_el = torch.cos(elevation)
    return torch.stack(
        (cos_el * torch.sin(azimuth), torch.sin(elevation), -cos_el * torch.cos(azimuth)), dim=-1
    )


@lru_cache(maxsize=8)
def _icosphere64(subdivisions: int) -> tuple[torch.Tensor, torch.Tensor]:
    t = (1.0 + math.sqrt(5.0)) / 2.0
    vertices = [
        (-1, t, 0), (1, t, 0), (-1, -t, 0), (1, -t, 0),
        (0, -1, t), (0, 1, t), (0, -1, -t), (0, 1, -t),
        (t, 0, -1), (t, 0, 1), (-t, 0, -1), (-t, 0, 1),
    ]  # fmt: skip
    faces = [
        (0, 11, 5), (0, 5, 1), (0, 1, 7), (0, 7, 10), (0, 10, 11),
        (1, 5, 9), (5, 11, 4), (11, 10, 2), (10, 7, 6), (7, 1, 8),
        (3, 9, 4), (3, 4, 2), (3, 2, 6), (3, 6, 8), (3, 8, 9),
        (4, 9, 5), (2, 4, 11), (6, 2, 10), (8, 6, 7), (9, 8, 1),
    ]  # fmt: skip
    verts = [tuple(c / math.sqrt(1.0 + t * t) for c in v) for v in vertices]
    for _ in range(subdivisions):
        midpoint_of: dict[tuple[int, int], int] = {}

        def midpoint(a: int, b: int, midpoint_of: dict[tuple[int, int], int] = midpoint_of) -> int:
            key = (min(a, b), max(a, b))
            if key not in midpoint_of:
                m = [(p + q) / 2.0 for p, q in zip(verts[a], verts[b], strict=True)]
                norm = math.sqrt(sum(c * c for c in m))
                verts.append(tuple(c / norm for c in m))
                midpoint_of[key] = len(verts) - 1
            return midpoint_of[key]

        refined = []
        for a, b, c in faces:
            ab, bc, ca = midpoint(a, b), midpoint(b, c), midpoint(c, a)
            refined += [(a, ab, ca), (b, bc, ab), (c, ca, bc), (ab, bc, ca)]
        faces = refined
    return torch.tensor(verts, dtype=torch.float64), torch.tensor(faces, dtype=torch.int64)


def icosphere(
    subdivisions: int, dtype: torch.dtype = torch.float32
) -> tuple[torch.Tensor, torch.Tensor]:
    """Unit icosphere: an icosahedron whose faces are split in four ``subdivisions`` times.

    Returns:
        vertices (V, 3) on the unit sphere and faces (20 * 4**subdivisions, 3) vertex indices,
        counter-clockwise seen from outside.
    """
    if subdivisions < 0:
        raise ValueError(f"expected subdivisions >= 0, got {subdivisions}")
    vertices, faces = _icosphere64(subdivisions)
    return vertices.to(dtype), faces.clone()


def probe_normals(n_faces: int = 320, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """Normals of the virtual probe: normalised face centroids of an icosphere, as in the paper.

    Args:
        n_faces: 20 * 4**k faces (20, 80, 320, 1280, 5120, ...); the paper's probe has 320.

    Returns:
        (n_faces, 3) unit normals in the world frame.
    """
    subdivisions = round(math.log(max(n_faces, 1) / 20.0, 4)) if n_faces >= 20 else -1
    if subdivisions < 0 or 20 * 4**subdivisions != n_faces:
        raise ValueError(f"expected n_faces = 20 * 4**k (20, 80, 320, 1280, ...), got {n_faces}")
    vertices, faces = _icosphere64(subdivisions)
    centroids = vertices[faces].mean(dim=1)
    return (centroids / centroids.norm(dim=-1, keepdim=True)).to(dtype)


def fibonacci_sphere(n: int, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """n nearly evenly spread unit vectors (a spherical Fibonacci lattice).

    Used as the dense, even set of normals on which fits are scored.

    Returns:
        (n, 3) unit vectors in the world frame.
    """
    i = torch.arange(n, dtype=torch.float64) + 0.5
    y = 1.0 - 2.0 * i / n
    radius = torch.sqrt((1.0 - y * y).clamp_min(0.0))
    golden_angle = math.pi * (3.0 - math.sqrt(5.0))
    phi = golden_angle * i
    return torch.stack((radius * torch.cos(phi), y, radius * torch.sin(phi)), dim=-1).to(dtype)


def tangent_basis(directions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Two unit tangents orthogonal to each direction and to each other, smooth away from +-X.

    Args:
        directions: (..., 3) unit vectors.

    Returns:
        t1, t2: (..., 3) each, with (t1, t2, directions) right-handed.
    """
    # Cross with whichever of Y or X is least aligned, so the tangent never degenerates.
    # Written with plain arithmetic (no in-place writes, no linalg.cross) so it traces to ONNX.
    ey = directions.new_tensor([0.0, 1.0, 0.0])
    ex = directions.new_tensor([1.0, 0.0, 0.0])
    helper = torch.where(directions[..., 1:2].abs() < 0.9, ey, ex)
    t1 = _cross(helper, directions)
    t1 = t1 / t1.norm(dim=-1, keepdim=True)
    t2 = _cross(directions, t1)
    return t1, t2


def _cross(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    ax, ay, az = a.unbind(-1)
    bx, by, bz = b.unbind(-1)
    return torch.stack((ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx), dim=-1)


def sh_basis(directions: torch.Tensor) -> torch.Tensor:
    """The 9 real spherical harmonics up to l = 2 of the module docstring.

    Args:
        directions: (..., 3) unit vectors, world frame.

    Returns:
        (..., 9) Y0 ... Y8 in the order and with the constants stated above.
    """
    x, y, z = directions.unbind(-1)
    return torch.stack(
        (
            0.282095 * torch.ones_like(x),
            0.488603 * y, 0.488603 * z, 0.488603 * x,
            1.092548 * x * y, 1.092548 * y * z, 0.315392 * (3 * z * z - 1),
            1.092548 * x * z, 0.546274 * (x * x - y * y),
        ),
        dim=-1,
    )  # fmt: skip
