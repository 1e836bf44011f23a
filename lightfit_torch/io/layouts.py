"""How light probes are stored: the image layouts lightfit reads, part of ``frames``' conventions.

Every layout maps the pixels of the image as stored in the file (``u = x / W`` rightwards,
``v = y / H`` downwards from the top-left corner, as in ``frames``) to directions of the one
world frame of ``frames``: right-handed, +Y up, forward -Z, and seen from inside the sphere
(looking at -Z with +Y up, image right is +X). So a Debevec probe and its latlong version give
the same lights.

Layouts (``PROJECTIONS``):

``latlong``
    Equirectangular, W = 2 H: the formulas of ``frames``. An image a row or a column off 2:1
    (W = 2 H +- 1 or W = 2 (H +- 1), a crop or an export rounded the wrong way) is read as
    latlong too, its H rows spanning 180 degrees and its W columns 360, with a warning
    (:func:`shape_warning`).

``angular``
    Debevec's angular map ("light probe" pages), a square: with ``x = 2 u - 1`` (right) and
    ``y = 1 - 2 v`` (up), ``r = sqrt(x^2 + y^2)``, the direction is at angle ``alpha = pi r``
    from forward (-Z), towards (x, y) on the image: ``d = (x/r sin(alpha), y/r sin(alpha),
    -cos(alpha))``. The centre looks at -Z, the rim (r = 1) straight back at +Z; the corners
    outside the disc hold no directions.

``mirrorball``
    A chrome ball as skylibs and Debevec's pages store it: the ball seen from the -Z side by an
    orthographic camera, ``alpha = 2 asin(r)``, otherwise as ``angular`` (centre reflects -Z,
    rim +Z, image right towards +X). A camera on the -Z side looking at the ball sees +X on
    its *left*: **a raw photograph of a ball is the mirror image of this layout**.

``mirrorball-photo``
    That raw photograph, as the camera took it: ``mirrorball`` flipped left to right.

``cross-vertical``
    HDRShop's vertical cross, 3 x 4 square faces of F x F pixels (W = 3 F, H = 4 F)::

             [+Y]
        [-X] [-Z] [+X]
             [-Y]
             [+Z]   (upside down)

    Each face is the view from the centre through that face of a cube: -Z with +Y up and +X
    right; the side faces upright (+Y up), continuing the centre face; +Y with -Z along its
    bottom edge, -Y with -Z along its top edge; +Z continuing -Y downwards, so upside down.

``cross-horizontal``
    The horizontal cross ("dice") of py360convert and most tools, 4 x 3 faces
    (W = 4 F, H = 3 F)::

             [+Y]
        [-X] [-Z] [+X] [+Z]
             [-Y]

    The four side faces upright and continuous (a panorama turning right), +Y and -Y as in
    the vertical cross.

``strip``
    Six faces in a row, 6 x 1 (W = 6 F, H = F), in the face order of OpenGL / Direct3D cube
    maps and Unity's horizontal layout: +X, -X, +Y, -Y, +Z, -Z *of the cube map's own
    left-handed axes*, whose +Z is forward. In our frame that is +X, -X, +Y, -Y, -Z (front),
    +Z (back), each face oriented as in the horizontal cross.

Solid angles are exact, pixel by pixel, from each layout's geometry (no Jacobian at the pixel
centre): on a cube face, the rectangle [0, s] x [0, t] of the face at unit distance subtends
``atan(s t / sqrt(1 + s^2 + t^2))``, four of which give a pixel. On a disc, a region's solid
angle is, by Green's theorem, ``integral of G(r) dphi`` round its boundary, where
``G(r) = 1 - cos(alpha(r))`` clamped to 2 beyond the rim (the solid angle of the cap of radius
r is ``2 pi G(r)``): each pixel edge is integrated by Gauss-Legendre quadrature between the
points where it meets the rim (a smooth integrand there, ``G / r^2`` being analytic in r^2) and
in closed form beyond it. So a pixel straddling the rim counts with the part inside, pixels
outside it get 0, and every layout's pixels sum to 4 pi (the edges shared by two pixels cancel,
the image's border lies outside the disc).

A pixel's direction is that of its centre (for a disc pixel whose centre lies beyond the rim,
the rim's: +Z). Pixels of solid angle 0 (outside the disc, the empty cells of a cross) are not
part of the sphere and are ignored.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import torch

from lightfit_torch.frames import direction_to_uv, equirect_row_solid_angles, uv_to_direction
from lightfit_torch.limits import AUTO_PROJECTION, PROJECTION_CHOICES, PROJECTIONS

__all__ = [
    "PROJECTIONS",
    "check_shape",
    "direction_to_image_uv",
    "image_uv_to_direction",
    "pixel_geometry",
    "resolve_projection",
    "shape_warning",
    "to_latlong",
]

_DISCS = ("angular", "mirrorball", "mirrorball-photo")


@dataclass(frozen=True)
class _Face:
    """One square face of a cube layout: where it sits and which way it looks.

    ``cell``: (column, row) of the face in the layout's grid; ``axis``: unit vector through
    its centre; ``right``, ``up``: world directions of the image's rightwards and upwards.
    """

    cell: tuple[int, int]
    axis: tuple[float, float, float]
    right: tuple[float, float, float]
    up: tuple[float, float, float]


_UP = (0.0, 1.0, 0.0)
_FRONT = _Face((1, 1), (0.0, 0.0, -1.0), (1.0, 0.0, 0.0), _UP)
_LEFT = _Face((0, 1), (-1.0, 0.0, 0.0), (0.0, 0.0, -1.0), _UP)
_RIGHT = _Face((2, 1), (1.0, 0.0, 0.0), (0.0, 0.0, 1.0), _UP)
_BACK = _Face((3, 1), (0.0, 0.0, 1.0), (-1.0, 0.0, 0.0), _UP)
_TOP = _Face((1, 0), (0.0, 1.0, 0.0), (1.0, 0.0, 0.0), (0.0, 0.0, 1.0))
_BOTTOM = _Face((1, 2), (0.0, -1.0, 0.0), (1.0, 0.0, 0.0), (0.0, 0.0, -1.0))


def _at(face: _Face, column: int, row: int) -> _Face:
    return _Face((column, row), face.axis, face.right, face.up)


# (columns, rows) of faces and the faces of each cube layout.
_CUBES: dict[str, tuple[tuple[int, int], tuple[_Face, ...]]] = {
    "cross-vertical": (
        (3, 4),
        (
            _TOP,
            _LEFT,
            _FRONT,
            _RIGHT,
            _BOTTOM,
            _Face((1, 3), (0.0, 0.0, 1.0), (1.0, 0.0, 0.0), (0.0, -1.0, 0.0)),
        ),
    ),  # fmt: skip
    "cross-horizontal": ((4, 3), (_TOP, _LEFT, _FRONT, _RIGHT, _BACK, _BOTTOM)),
    "strip": (
        (6, 1),
        (
            _at(_RIGHT, 0, 0),
            _at(_LEFT, 1, 0),
            _at(_TOP, 2, 0),
            _at(_BOTTOM, 3, 0),
            _at(_FRONT, 4, 0),
            _at(_BACK, 5, 0),
        ),
    ),  # fmt: skip
}
_CUBE_NAMES = {
    "cross-vertical": "a vertical cross",
    "cross-horizontal": "a horizontal cross",
    "strip": "a strip",
}

# Gauss-Legendre nodes per piece of a disc pixel's edge in images under 64 pixels: the
# integrand is smooth on the scale of the disc, so 8 nodes reach float64 rounding there (and
# 4 from 64 pixels on, 2 from 512 on, the error falling as the 2n-th power of the pixel).
_QUADRATURE_NODES = 8


def resolve_projection(projection: str, height: int, width: int) -> str:
    """The layout of a ``height`` x ``width`` image: ``projection``, or for ``auto`` its shape's.

    ``auto`` decides only where the shape leaves no doubt: 2:1 latlong, 3:4 vertical cross,
    4:3 horizontal cross, 6:1 strip. A square is an angular map or a mirror ball: it needs to
    be named.

    Raises:
        ValueError: one line saying why (to be prefixed with the file's name): an unknown
            name, a square or other shape under ``auto``, or a shape the layout cannot have.
    """
    if projection not in PROJECTION_CHOICES:
        raise ValueError(
            f"unknown projection {projection!r}; expected one of {', '.join(PROJECTION_CHOICES)}"
        )
    if height <= 0 or width <= 0:
        raise ValueError(f"image has zero size ({width}x{height})")
    if projection == AUTO_PROJECTION:
        if width == 2 * height:
            return "latlong"
        if width == height:
            raise ValueError(
                f"image is {width}x{height}, square: an angular map or a mirror ball, not a "
                "latlong panorama (W = 2 H); say which with --projection angular or "
                "--projection mirrorball"
            )
        for name, ((columns, rows), _) in _CUBES.items():
            if width * rows == height * columns:
                return name
        if _near_two_to_one(height, width):
            return "latlong"
        raise ValueError(
            f"image is {width}x{height} (W x H), not a shape that tells its projection "
            "(latlong W = 2 H, vertical cross 3:4, horizontal cross 4:3, strip 6:1); name it "
            "with --projection"
        )
    check_shape(projection, height, width)
    return projection


def _near_two_to_one(height: int, width: int) -> bool:
    """Whether the image is a row or a column off 2:1: W = 2 H +- 1 or W = 2 (H +- 1)."""
    return 1 <= abs(width - 2 * height) <= 2


def shape_warning(projection: str, height: int, width: int) -> str | None:
    """The note for a ``height`` x ``width`` image read as ``projection``, if its shape needs
    one: a latlong a row or a column off 2:1 (read with its own pixel geometry, rows over 180
    degrees and columns over 360, so its pixels are not quite square); else None."""
    if projection != "latlong" or width == 2 * height:
        return None
    return (
        f"image is {width}x{height} (W x H), not 2:1: read as latlong, its {height} rows "
        f"spanning 180 degrees and its {width} columns 360 (pixels "
        f"{abs(width / (2 * height) - 1) * 100:.2g} % off square)"
    )


def check_shape(projection: str, height: int, width: int) -> None:
    """Raise ValueError (one line) unless a ``height`` x ``width`` image can be ``projection``."""
    if projection == "latlong":
        if width != 2 * height and not _near_two_to_one(height, width):
            raise ValueError(
                f"image is {width}x{height} (W x H); an equirectangular panorama needs "
                f"W = 2 H (a row or a column off is read too: {2 * height}x{height} or "
                f"{width}x{width // 2} would be)"
            )
    elif projection in _DISCS:
        if width != height:
            raise ValueError(
                f"image is {width}x{height} (W x H); --projection {projection} needs a square image"
            )
    elif projection in _CUBES:
        (columns, rows), _ = _CUBES[projection]
        if width % columns or height % rows or width // columns != height // rows:
            raise ValueError(
                f"image is {width}x{height} (W x H); {_CUBE_NAMES[projection]} needs "
                f"{columns} x {rows} square faces of F x F pixels (W = {columns} F, "
                f"H = {rows} F)"
            )
    else:
        raise ValueError(
            f"unknown projection {projection!r}; expected one of {', '.join(PROJECTION_CHOICES)}"
        )


def pixel_geometry(
    projection: str,
    height: int,
    width: int,
    row: int = 0,
    rows: int | None = None,
    col: int = 0,
    cols: int | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Direction and exact solid angle of every pixel of a window of an image.

    Computed for the window asked for only, so a large image can be taken a block at a time.

    Args:
        projection: one of ``PROJECTIONS`` (not ``auto``); the shape must fit it.
        height, width: the image's size in pixels.
        row, rows: the window's first row and number of rows (default: to the bottom).
        col, cols: its first column and number of columns (default: to the right edge).

    Returns:
        directions (rows, cols, 3) float64 unit vectors (world frame) of the pixel centres,
        and solid angles (rows, cols) float64 in steradians, 0 for pixels outside the
        layout's valid area. Over the whole image they sum to 4 pi.
    """
    check_shape(projection, height, width)
    rows = height - row if rows is None else rows
    cols = width - col if cols is None else cols
    if projection == "latlong":
        v = (torch.arange(row, row + rows, dtype=torch.float64) + 0.5) / height
        u = (torch.arange(col, col + cols, dtype=torch.float64) + 0.5) / width
        uv = torch.stack(torch.meshgrid(u, v, indexing="xy"), dim=-1)
        omega = equirect_row_solid_angles(height, width)[row : row + rows]
        return uv_to_direction(uv), omega[:, None].expand(rows, cols).clone()
    if projection in _DISCS:
        return _disc_geometry(projection, width, row, rows, col, cols)
    return _cube_geometry(projection, width, row, rows, col, cols)


def image_uv_to_direction(projection: str, uv: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Directions of continuous image coordinates of a layout (the inverse of the next one).

    Args:
        projection: one of ``PROJECTIONS``.
        uv: (..., 2) image coordinates, u = x / W rightwards, v = y / H downwards, in [0, 1].

    Returns:
        (..., 3) unit directions (world frame; +Z where invalid) and (...) bool, True where
        the point is part of the layout's sphere (inside the disc, on a face of the cross).
    """
    uv = uv.double()
    if projection == "latlong":
        return uv_to_direction(uv), torch.ones(uv.shape[:-1], dtype=torch.bool)
    if projection in _DISCS:
        x, y = 2.0 * uv[..., 0] - 1.0, 1.0 - 2.0 * uv[..., 1]
        return _disc_direction(projection, x, y), x * x + y * y <= 1.0
    (columns, rows), faces = _CUBES[projection]
    gx, gy = uv[..., 0] * columns, uv[..., 1] * rows
    column = gx.floor().clamp(0, columns - 1)
    row = gy.floor().clamp(0, rows - 1)
    s = 2.0 * (gx - column) - 1.0
    t = 1.0 - 2.0 * (gy - row)
    directions = torch.zeros(*uv.shape[:-1], 3, dtype=torch.float64)
    directions[..., 2] = 1.0
    valid = torch.zeros(uv.shape[:-1], dtype=torch.bool)
    for face in faces:
        on_face = (column == face.cell[0]) & (row == face.cell[1])
        d = _face_direction(face, s, t)
        directions = torch.where(on_face[..., None], d, directions)
        valid |= on_face
    return directions, valid


def direction_to_image_uv(projection: str, directions: torch.Tensor) -> torch.Tensor:
    """Where directions appear in an image of a layout: (u, v) from the top-left corner.

    Args:
        projection: one of ``PROJECTIONS``.
        directions: (..., 3) directions in the world frame; need not be unit length.

    Returns:
        (..., 2) float64 (u, v) in [0, 1]: u = x / W rightwards, v = y / H downwards. (+Z,
        the rim of a disc, maps to the disc's rightmost point.)
    """
    d = directions.double()
    d = d / d.norm(dim=-1, keepdim=True).clamp_min(1e-300)
    if projection == "latlong":
        return direction_to_uv(d)
    if projection in _DISCS:
        sideways = torch.hypot(d[..., 0], d[..., 1])
        alpha = torch.atan2(sideways, -d[..., 2])  # accurate near the centre, unlike acos
        radius = alpha / math.pi if projection == "angular" else torch.sin(0.5 * alpha)
        # Straight ahead and straight back have no sideways part: any image direction will do.
        scale = torch.where(sideways > 1e-15, radius / sideways.clamp_min(1e-300), 0.0)
        x = torch.where(sideways > 1e-15, d[..., 0] * scale, radius)
        y = d[..., 1] * scale
        if projection == "mirrorball-photo":
            x = -x
        return torch.stack(((x + 1.0) / 2.0, (1.0 - y) / 2.0), dim=-1)
    (columns, rows), faces = _CUBES[projection]
    best = torch.full(d.shape[:-1], -math.inf, dtype=torch.float64)
    uv = torch.zeros(*d.shape[:-1], 2, dtype=torch.float64)
    for face in faces:
        along = d @ d.new_tensor(face.axis)
        s = (d @ d.new_tensor(face.right)) / along.clamp_min(1e-300)
        t = (d @ d.new_tensor(face.up)) / along.clamp_min(1e-300)
        u = (face.cell[0] + (s.clamp(-1.0, 1.0) + 1.0) / 2.0) / columns
        v = (face.cell[1] + (1.0 - t.clamp(-1.0, 1.0)) / 2.0) / rows
        chosen = along > best
        uv = torch.where(chosen[..., None], torch.stack((u, v), dim=-1), uv)
        best = torch.where(chosen, along, best)
    return uv


def to_latlong(pixels: torch.Tensor, projection: str, height: int | None = None) -> torch.Tensor:
    """An image of any layout resampled to latlong, for pictures only (the probe step never
    resamples): each output pixel reads the image at its direction, bilinearly.

    Args:
        pixels: (H, W, 3) linear radiance in the layout ``projection``.
        height: rows of the result (default: about the image's own angular resolution, 64 to
            2048).

    Returns:
        (height, 2 height, 3) float32 equirectangular panorama (world frame of ``frames``).
    """
    h, w, _ = pixels.shape
    if projection == "latlong" and w == 2 * h and height in (None, h):
        return pixels.float()
    if height is None:
        # A disc's centre has a pixel per pi / W radians or finer, a cube face 90 degrees.
        if projection == "latlong":
            height = h
        elif projection in _DISCS:
            height = w
        else:
            height = 2 * (w // _CUBES[projection][0][0])
        height = min(max(height, 64), 2048)
    v = (torch.arange(height, dtype=torch.float64) + 0.5) / height
    u = (torch.arange(2 * height, dtype=torch.float64) + 0.5) / (2 * height)
    directions = uv_to_direction(torch.stack(torch.meshgrid(u, v, indexing="xy"), dim=-1))
    source = direction_to_image_uv(projection, directions)
    grid = (source * 2.0 - 1.0).float()[None]
    resampled = torch.nn.functional.grid_sample(
        pixels.float().permute(2, 0, 1)[None], grid, mode="bilinear", padding_mode="border",
        align_corners=False,
    )  # fmt: skip
    return resampled[0].permute(1, 2, 0).contiguous()


def _disc_direction(projection: str, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """Directions of disc coordinates x (right), y (up), the radius clamped to the rim."""
    if projection == "mirrorball-photo":
        x = -x
    radius = torch.hypot(x, y)
    inside = radius.clamp(max=1.0)
    alpha = math.pi * inside if projection == "angular" else 2.0 * torch.asin(inside)
    # sin(alpha) / r, finite at the centre.
    if projection == "angular":
        factor = math.pi * torch.sinc(inside) / torch.where(radius > 1.0, radius, 1.0)
    else:
        factor = 2.0 * torch.sqrt((1.0 - inside * inside).clamp_min(0.0))
        factor = factor / torch.where(radius > 1.0, radius, 1.0)
    return torch.stack((x * factor, y * factor, -torch.cos(alpha)), dim=-1)


def _cap(projection: str, squared_radius: torch.Tensor) -> torch.Tensor:
    """G(r) / r^2 for 0 < r^2 <= 1: G(r) = 1 - cos(alpha(r)), the cap's solid angle over 2 pi."""
    if projection == "angular":
        # 1 - cos(pi r) = 2 sin^2(pi r / 2), without cancellation.
        return (
            2.0 * torch.sin((0.5 * math.pi) * torch.sqrt(squared_radius)).square() / squared_radius
        )
    return torch.full_like(squared_radius, 2.0)  # 1 - cos(2 asin r) = 2 r^2


@lru_cache(maxsize=4)
def _gauss_legendre(nodes: int) -> tuple[torch.Tensor, torch.Tensor]:
    points, weights = np.polynomial.legendre.leggauss(nodes)
    return torch.from_numpy(points), torch.from_numpy(weights)


def _line_integral(
    projection: str, c: torch.Tensor, p: torch.Tensor, q: torch.Tensor, nodes: int
) -> torch.Tensor:
    """``integral over t from p to q of c G(r) / r^2 dt`` with r^2 = c^2 + t^2, G clamped to 2.

    Along the line x = c (y = t upwards) this is ``integral of G dphi``; along y = c (x = t
    rightwards) it is minus that. All arguments broadcast; float64. Quadrature runs only on
    the segments with a part inside the rim, the closed form only on those with a part beyond.
    """
    c, p, q = (x.contiguous().view(-1) for x in torch.broadcast_tensors(c, p, q))
    shape = torch.broadcast_shapes(c.shape)
    half_chord = torch.sqrt((1.0 - c * c).clamp_min(0.0))
    low, high = torch.maximum(p, -half_chord), torch.minimum(q, half_chord)
    has_inside = high > low
    result = torch.zeros(shape, dtype=torch.float64)
    part = torch.nonzero(has_inside).view(-1)
    if len(part):
        points, weights = _gauss_legendre(nodes)
        a, b, offset = low[part], high[part], c[part]
        half = (0.5 * (b - a))[:, None]
        t = (0.5 * (a + b))[:, None] + half * points
        squared = (offset * offset)[:, None] + t * t
        squared = torch.where(squared > 0.0, squared, 1.0)  # r = 0 only where c = 0
        result[part] = (half[:, 0] * (_cap(projection, squared) @ weights)) * offset
    # Beyond the rim G = 2: twice the angle swept, atan(t / c) differences (0 on c = 0).
    beyond = ~has_inside | (low > p) | (high < q)
    part = torch.nonzero(beyond & (c != 0.0)).view(-1)
    if len(part):
        offset = c[part]
        a, b = p[part], q[part]
        inner = has_inside[part]
        a_in = torch.where(inner, low[part], a)
        b_in = torch.where(inner, high[part], a)
        swept = torch.atan(b / offset) - torch.atan(a / offset)
        swept_inside = torch.atan(b_in / offset) - torch.atan(a_in / offset)
        result[part] += 2.0 * (swept - swept_inside)
    return result


def _disc_geometry(
    projection: str, size: int, row: int, rows: int, col: int, cols: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Directions and exact solid angles of a window of a size x size disc map."""
    # A pixel's edge is a low-order polynomial's worth of the integrand from 64 pixels on.
    nodes = 2 if size >= 512 else 4 if size >= 64 else _QUADRATURE_NODES
    edges = 1.0 - 2.0 * torch.arange(size + 1, dtype=torch.float64) / size  # y of row edges
    x_edges = (-edges)[col : col + cols + 1]  # x of column edges, leftmost first
    y_edges = edges[row : row + rows + 1]
    # Horizontal edges, left to right: -integral; vertical ones, bottom to top: +integral.
    horizontal = -_line_integral(
        projection, y_edges[:, None], x_edges[None, :-1], x_edges[None, 1:], nodes
    ).view(rows + 1, cols)
    vertical = _line_integral(
        projection, x_edges[None, :], y_edges[1:, None], y_edges[:-1, None], nodes
    ).view(rows, cols + 1)
    # Counter-clockwise round each pixel: bottom edge, right edge, top edge back, left down.
    omega = horizontal[1:] - horizontal[:-1] + vertical[:, 1:] - vertical[:, :-1]
    x = (0.5 * (x_edges[:-1] + x_edges[1:]))[None, :].expand(rows, cols)
    y = (0.5 * (y_edges[:-1] + y_edges[1:]))[:, None].expand(rows, cols)
    # A pixel wholly outside gets rounding-level values: exactly 0 there.
    omega = torch.where(_beyond_rim(x, y, 1.0 / size), 0.0, omega.clamp_min(0.0))
    return _disc_direction(projection, x, y), omega


def _beyond_rim(x: torch.Tensor, y: torch.Tensor, half: float) -> torch.Tensor:
    """Whether the square of half-side ``half`` centred at (x, y) lies wholly outside r = 1."""
    nearest_x = (x.abs() - half).clamp_min(0.0)
    nearest_y = (y.abs() - half).clamp_min(0.0)
    return nearest_x * nearest_x + nearest_y * nearest_y >= 1.0


def _face_direction(face: _Face, s: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """Unit directions of face coordinates s (right), t (up) in [-1, 1]."""
    axis, right, up = (s.new_tensor(v) for v in (face.axis, face.right, face.up))
    d = axis + s[..., None] * right + t[..., None] * up
    return d / d.norm(dim=-1, keepdim=True)


def _rectangle(s: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """Solid angle of [0, s] x [0, t] on a cube face at unit distance (signed, odd in each)."""
    return torch.atan(s * t / torch.sqrt(1.0 + s * s + t * t))


def _cube_geometry(
    projection: str, width: int, row: int, rows: int, col: int, cols: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Directions and exact solid angles of a window of a cube layout."""
    (columns, _), faces = _CUBES[projection]
    size = width // columns
    edges = 1.0 - 2.0 * torch.arange(size + 1, dtype=torch.float64) / size  # t of row edges
    # corner[i, j]: the rectangle from the face's centre to (s of column edge j, t of row
    # edge i); four of them make a pixel.
    corner = _rectangle(-edges[None, :], edges[:, None])
    face_omega = corner[:-1, 1:] - corner[:-1, :-1] - corner[1:, 1:] + corner[1:, :-1]
    centres = 0.5 * (edges[:-1] + edges[1:])
    directions = torch.zeros(rows, cols, 3, dtype=torch.float64)
    directions[..., 2] = -1.0
    omega = torch.zeros(rows, cols, dtype=torch.float64)
    for face in faces:
        # The part of the face inside the window, in face pixels and in window pixels.
        top, left = face.cell[1] * size, face.cell[0] * size
        r0, r1 = max(row, top), min(row + rows, top + size)
        c0, c1 = max(col, left), min(col + cols, left + size)
        if r0 >= r1 or c0 >= c1:
            continue
        s = (-centres)[c0 - left : c1 - left]  # s of the columns, leftmost first
        t = centres[r0 - top : r1 - top]
        s_grid, t_grid = torch.meshgrid(s, t, indexing="xy")
        directions[r0 - row : r1 - row, c0 - col : c1 - col] = _face_direction(face, s_grid, t_grid)
        omega[r0 - row : r1 - row, c0 - col : c1 - col] = face_omega[
            r0 - top : r1 - top, c0 - left : c1 - left
        ]
    return directions, omega
