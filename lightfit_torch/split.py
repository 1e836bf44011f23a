"""Compact light sources pulled out of a panorama, and the residual environment they leave.

An engine that lights with the panorama itself (image-based lighting) wants directional lights
only for the shadows IBL cannot give. :func:`split_panorama` finds the panorama's compact
sources, takes their light out, and returns the **residual**: the panorama with each source's
pixels replaced by the level around it. Each source becomes one light, so lights + IBL of the
residual add up to the panorama's light (the light the residual lost is exactly the lights').

What a source is (measured on the sphere, across the seam and over the poles):

1. The *surroundings* of every direction: the median luminance of the panorama over a
   neighbourhood of :data:`SURROUNDINGS_DEG` on each side (cells of about 5.6 degrees, their
   own medians first; the neighbourhood widens towards the poles so that it spans the same
   angle on the sphere). A median ignores a bright patch that covers less than half of it, so a
   disc up to about 25 degrees across does not raise its own surroundings.
2. A pixel is *bright* when its luminance is at least :data:`SOURCE_CONTRAST` times its
   surroundings and at least :data:`SOURCE_FLOOR` times the panorama's mean luminance (so a
   dim speck in a dark corner is no source).
3. Bright pixels that touch (8-neighbours; the left and right edges touch, and so do the
   pixels of the first and of the last row through the pole) form one candidate; it takes in
   the touching pixels that are above their surroundings at all (the anti-aliased rim).
4. A candidate is a source when it is *compact*, at most :data:`MAX_SOURCE_DEG` across (the
   diameter of the disc of the same spread, below), and carries at least
   :data:`MIN_SOURCE_SHARE` of the panorama's light (sum of luminance times solid angle).
   An overcast sky, a smooth panorama or a wall lit evenly has no pixel far above its
   surroundings, so it has no source.

A source's pixels become the surroundings' colour (bilinear between the cells' per-channel
medians), scaled down where that would be brighter than the pixel: the residual never adds
light, and every pixel outside the sources is the input's, bit for bit.

The light of a source is what was taken out, ``dL = L - residual`` per pixel: with
``m_c = sum dL_c omega l`` (per channel, l the pixel's direction, omega its solid angle), the
light points along the luminance of the m_c and its ``rgb`` is ``m_c . d / pi`` (the radiance
it gives a surface facing it, the convention of the records). Its size, ``angle_deg``, is the
diameter of the disc of the same spread: a uniform disc of small angular radius r has a mean
squared angle r^2 / 2 from its centre, so r = sqrt(2 E[a^2]), the mean weighted by the light
each pixel lost, each pixel counted as a disc of its own solid angle (a source within one
pixel is about a pixel across). ``solid_angle_sr`` is that disc's solid angle.

A source is *clipped* when a plateau of its pixels, at least :data:`CLIPPED_PIXELS` and a tenth
of them, share one white value (R = G = B), its brightest: an LDR-merged sun saturates so,
and its radiance is then a lower bound.

Convention:
    Frames and units of ``frames``: +Y up, directions are unit vectors towards the light,
    radiances linear in the panorama's units, angles in radians inside, degrees in
    ``angle_deg``. Only equirectangular panoramas (``latlong``) are split: the neighbourhoods
    and the touching rule are those of the latlong grid.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch

from lightfit_torch.dense import ambient_sh, dense_normals
from lightfit_torch.errors import LightfitError
from lightfit_torch.frames import (
    equirect_directions,
    equirect_row_solid_angles,
    luminance,
    sh_basis,
)
from lightfit_torch.ibl import probe_radiance
from lightfit_torch.model import shade

__all__ = [
    "CLIPPED_PIXELS",
    "MAX_SOURCE_DEG",
    "MIN_SOURCE_SHARE",
    "SOURCE_CONTRAST",
    "SOURCE_FLOOR",
    "SURROUNDINGS_DEG",
    "Source",
    "LightSize",
    "ResidualLights",
    "Split",
    "residual_lights",
    "light_sizes",
    "split_panorama",
]

# A source pixel is at least this many times brighter than its surroundings ...
SOURCE_CONTRAST = 4.0
# ... and at least this many times the panorama's mean luminance.
SOURCE_FLOOR = 2.0
# The surroundings: the median over this many degrees on each side of a direction.
SURROUNDINGS_DEG = 20.0
# Compact: at most this angular diameter (of the disc of the same spread). A directional light
# shades like a disc of radius r up to O(r^2) near its terminator.
MAX_SOURCE_DEG = 25.0
# The least share of the panorama's light (luminance times solid angle) a source carries.
MIN_SOURCE_SHARE = 0.002
# A plateau of at least this many pixels at one white value makes a source clipped.
CLIPPED_PIXELS = 5
# Cells the surroundings are measured on: about 5.6 degrees (rows) at most.
_CELL_ROWS = 32


@dataclass(frozen=True)
class Source:
    """One compact source, as the light that stands for it.

    Attributes:
        direction: (3,) unit vector towards the source, world frame (float64).
        rgb: (3,) the radiance the light gives a surface facing it (irradiance / pi), linear,
            the panorama's units (float64).
        angle_deg: the source's angular diameter (the disc of the same spread).
        solid_angle_sr: that disc's solid angle.
        clipped: a plateau of saturated pixels: ``rgb`` is a lower bound.
        pixels: how many pixels were taken out.
    """

    direction: torch.Tensor
    rgb: torch.Tensor
    angle_deg: float
    solid_angle_sr: float
    clipped: bool
    pixels: int


@dataclass
class Split:
    """A panorama split into sources and a residual environment.

    Attributes:
        residual: (H, W, 3) the panorama less its sources, the input's dtype.
        sources: the sources, brightest (luminance of ``rgb``) first.
        labels: (H, W) int64, 0 outside the sources, k + 1 in source k's pixels.
    """

    residual: torch.Tensor
    sources: list[Source] = field(default_factory=list)
    labels: torch.Tensor | None = None


def _groups(size: int, count: int) -> torch.Tensor:
    """(count, most) indices of the pixels of each of ``count`` even groups of ``size`` pixels
    (group of pixel i: floor(i count / size)), -1 where a group is shorter."""
    owner = torch.arange(size) * count // size
    most = int(torch.bincount(owner, minlength=count).max())
    index = torch.full((count, most), -1, dtype=torch.int64)
    start = torch.searchsorted(owner, torch.arange(count))
    offset = torch.arange(size) - start[owner]
    index[owner, offset] = torch.arange(size)
    return index


def _cell_medians(values: torch.Tensor, rows: int, cols: int) -> torch.Tensor:
    """(rows, cols, C) medians of (H, W, C) values over a rows x cols grid of cells."""
    height, width, channels = values.shape
    row_index, col_index = _groups(height, rows), _groups(width, cols)
    padded = torch.cat((values, values.new_full((1, width, channels), math.nan)), dim=0)
    padded = torch.cat((padded, padded.new_full((height + 1, 1, channels), math.nan)), dim=1)
    block = padded[row_index.where(row_index >= 0, height)]  # (R, mr, W + 1, C)
    block = block[:, :, col_index.where(col_index >= 0, width)]  # (R, mr, Cc, mc, C)
    block = block.permute(0, 2, 4, 1, 3).reshape(rows, cols, channels, -1)
    return block.nanmedian(dim=-1).values


def _surroundings(cells: torch.Tensor) -> torch.Tensor:
    """(R, Cc, C) median of the cells within SURROUNDINGS_DEG of each cell, on the sphere."""
    rows, cols, _ = cells.shape
    row_deg, col_deg = 180.0 / rows, 360.0 / cols
    reach_rows = max(1, math.ceil(SURROUNDINGS_DEG / row_deg))
    out = torch.empty_like(cells)
    for row in range(rows):
        sin_theta = math.sin((row + 0.5) * math.pi / rows)
        reach_cols = min(cols // 2, math.ceil(SURROUNDINGS_DEG / (col_deg * max(sin_theta, 1e-3))))
        near_rows = torch.arange(max(0, row - reach_rows), min(rows, row + reach_rows + 1))
        offsets = torch.arange(-reach_cols, reach_cols + 1)
        near_cols = (torch.arange(cols).unsqueeze(1) + offsets) % cols  # (Cc, k)
        window = cells[near_rows][:, near_cols]  # (r, Cc, k, C)
        out[row] = window.permute(1, 3, 0, 2).reshape(cols, cells.shape[2], -1).median(-1).values
    return out


def _upsample(cells: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """(H, W, C) bilinear interpolation of (R, Cc, C) cell values at the pixel centres,
    wrapping round in azimuth and held at the first and last cell rows."""
    rows, cols, _ = cells.shape
    y = ((torch.arange(height, dtype=cells.dtype) + 0.5) * rows / height - 0.5).clamp(0, rows - 1)
    x = (torch.arange(width, dtype=cells.dtype) + 0.5) * cols / width - 0.5
    y0 = y.floor().long().clamp_max(rows - 1)
    y1 = (y0 + 1).clamp_max(rows - 1)
    x0 = x.floor().long()
    wy, wx = (y - y0).view(-1, 1, 1), (x - x0).view(1, -1, 1)
    x0, x1 = x0 % cols, (x0 + 1) % cols
    top = cells[y0][:, x0] * (1 - wx) + cells[y0][:, x1] * wx
    bottom = cells[y1][:, x0] * (1 - wx) + cells[y1][:, x1] * wx
    return top * (1 - wy) + bottom * wy


def _neighbour_minimum(labels: torch.Tensor) -> torch.Tensor:
    """For each pixel, the least label among itself and its 8 neighbours on the sphere
    (columns wrap; the first and last rows also touch the pixel half a turn round)."""
    height, width = labels.shape
    padded = torch.cat((labels[:1].roll(width // 2, 1), labels, labels[-1:].roll(width // 2, 1)))
    best = labels
    for dy in (-1, 0, 1):
        rows = padded[1 + dy : 1 + dy + height]
        for dx in (-1, 0, 1):
            if dy or dx:
                best = torch.minimum(best, rows.roll(-dx, 1))
    return best


def _components(mask: torch.Tensor) -> torch.Tensor:
    """(H, W) labels of the touching groups of ``mask`` (0 outside; 1, 2, ... inside), with
    the touching rule of :func:`_neighbour_minimum`, by label propagation along the pairs of
    touching pixels with pointer jumping (a few passes, whatever a group's length)."""
    height, width = mask.shape
    flat_mask = mask.reshape(-1)
    pixel = flat_mask.nonzero().squeeze(1)
    out = torch.zeros(height * width, dtype=torch.int64)
    if not len(pixel):
        return out.view(height, width)
    position = torch.full((height * width,), -1, dtype=torch.int64)
    position[pixel] = torch.arange(len(pixel))
    ys, xs = pixel // width, pixel % width
    ends: list[tuple[torch.Tensor, torch.Tensor]] = []
    steps = [(0, 1, ys >= 0), (1, -1, ys < height - 1), (1, 0, ys < height - 1),
             (1, 1, ys < height - 1), (0, width // 2, (ys == 0) | (ys == height - 1))]  # fmt: skip
    for dy, dx, valid in steps:
        other = (ys + dy).clamp_max(height - 1) * width + (xs + dx) % width
        touching = valid & flat_mask[other]
        ends.append((touching.nonzero().squeeze(1), position[other[touching]]))
    first = torch.cat([a for a, _ in ends])
    second = torch.cat([b for _, b in ends])
    label = torch.arange(len(pixel))
    while True:
        least = torch.minimum(label[first], label[second])
        spread = label.scatter_reduce(0, first, least, "amin").scatter_reduce(
            0, second, least, "amin"
        )
        spread = spread[spread]  # a label is a pixel of its own group: take that one's label
        if torch.equal(spread, label):
            break
        label = spread
    _, group = torch.unique(label, return_inverse=True)
    out[pixel] = group + 1
    return out.view(height, width)


def split_panorama(pixels: torch.Tensor, max_sources: int | None = None) -> Split:
    """Split an equirectangular panorama into its compact sources and a residual environment.

    Args:
        pixels: (H, W, 3) linear radiance, W = 2H, world frame of ``frames``; float16, float32
            or float64, finite and >= 0 (as ``io`` reads them).
        max_sources: keep at most this many sources, the strongest (the rest stays in the
            residual); None: every source that qualifies (module docstring).

    Returns:
        :class:`Split`: the residual in the input's dtype (its pixels outside the sources are
        the input's, bit for bit), the sources brightest first, the labels of their pixels.
    """
    if pixels.dim() != 3 or pixels.shape[-1] != 3 or pixels.shape[1] != 2 * pixels.shape[0]:
        raise LightfitError(f"expected a latlong panorama (H, 2H, 3), got {tuple(pixels.shape)}")
    height, width, _ = pixels.shape
    wide = pixels.double()
    lum = luminance(wide)  # (H, W)
    omega = equirect_row_solid_angles(height, width).view(-1, 1).expand(height, width)
    total = float((lum * omega).sum())
    if total <= 0:
        return Split(pixels.clone(), [], torch.zeros(height, width, dtype=torch.int64))
    mean = total / (4 * math.pi)

    rows = min(_CELL_ROWS, height)
    cols = min(2 * rows, width)
    cells = _cell_medians(torch.cat((lum.unsqueeze(-1), wide), dim=-1), rows, cols)
    around = _upsample(_surroundings(cells), height, width)  # (H, W, 4): luminance, RGB
    level = around[..., 0]

    bright = (lum >= SOURCE_CONTRAST * level) & (lum >= SOURCE_FLOOR * mean)
    labels = _components(bright)
    above = (lum > level) & ~bright
    far = labels.max() + 1  # above every label: the rim takes a touching source's label
    rim = _neighbour_minimum(torch.where(bright, labels, far))
    labels = torch.where(bright, labels, torch.where(above & (rim < far), rim, 0))

    directions = equirect_directions(height, width, dtype=torch.float64)
    replacement = around[..., 1:].clamp_min(0.0)
    replacement_lum = luminance(replacement)
    scale = torch.where(replacement_lum > lum, lum / replacement_lum.clamp_min(1e-300), 1.0)
    replacement = replacement * scale.unsqueeze(-1)

    found: list[tuple[float, int, Source]] = []
    count = int(labels.max())
    if count:
        flat = labels.view(-1)
        inside = flat > 0
        which = flat[inside] - 1
        removed = (wide - replacement).view(-1, 3)[inside]  # (n, 3) dL
        weight = omega.reshape(-1)[inside]
        dirs = directions.view(-1, 3)[inside]
        moments = torch.zeros(count, 3, 3, dtype=torch.float64)  # (source, channel, xyz)
        moments.index_add_(0, which, (removed * weight.unsqueeze(-1)).unsqueeze(-1) * dirs[:, None])
        removed_lum = luminance(removed).clamp_min(0.0) * weight
        flux = torch.zeros(count, dtype=torch.float64).index_add_(0, which, removed_lum)
        values = wide.view(-1, 3)[inside]
        for k in range(count):
            if flux[k] < MIN_SOURCE_SHARE * total:
                continue
            axis = luminance(moments[k].T)  # (3,) xyz
            if float(axis.norm()) == 0.0:
                continue
            direction = axis / axis.norm()
            rgb = (moments[k] @ direction).clamp_min(0.0) / math.pi
            mine = which == k
            angles = torch.acos((dirs[mine] @ direction).clamp(-1.0, 1.0))
            spread = angles.square() + weight[mine] / (2 * math.pi)
            share = removed_lum[mine]
            mean_square = float((share * spread).sum() / share.sum().clamp_min(1e-300))
            radius = min(math.sqrt(2.0 * mean_square), math.pi)
            if 2.0 * radius > math.radians(MAX_SOURCE_DEG):
                continue
            found.append(
                (
                    float(luminance(rgb)),
                    k,
                    Source(
                        direction=direction,
                        rgb=rgb,
                        angle_deg=math.degrees(2.0 * radius),
                        solid_angle_sr=2.0 * math.pi * (1.0 - math.cos(radius)),
                        clipped=_clipped(values[mine]),
                        pixels=int(mine.sum()),
                    ),
                )
            )
    found.sort(key=lambda item: -item[0])
    if max_sources is not None:
        found = found[:max_sources]
    keep = torch.zeros(count + 1, dtype=torch.int64)
    for rank, (_, k, _) in enumerate(found):
        keep[k + 1] = rank + 1
    labels = keep[labels]
    taken = (labels > 0).unsqueeze(-1)
    residual = torch.where(taken, replacement.to(pixels.dtype), pixels)
    return Split(residual, [source for _, _, source in found], labels)


@dataclass(frozen=True)
class LightSize:
    """The size of the source a fitted light stands for (the paper's mode).

    Attributes:
        angle_deg, solid_angle_sr, clipped: as :class:`Source`'s.
        source: the index of the source of :func:`split_panorama` the light points at, or None
            where it points at none and the size is the spread of the light it stands for.
    """

    angle_deg: float
    solid_angle_sr: float
    clipped: bool
    source: int | None


def light_sizes(
    pixels: torch.Tensor, directions: torch.Tensor, split: Split | None = None
) -> list[LightSize]:
    """Sizes of fitted lights (ambient + N lights, the paper's mode), from the panorama.

    A light that points at a source of :func:`split_panorama` (its direction within the
    source's angular radius, or a degree where that is less) takes the source's size. Any
    other light stands for a broad part of the panorama: its size is the spread of the light
    of the pixels it is the nearest light to, within 90 degrees of it (weighted by luminance
    times solid angle times the cosine to the light), as the diameter of the disc of the same
    mean squared angle (the rule of :class:`Source`).

    Args:
        pixels: (H, W, 3) the panorama (latlong), as :func:`split_panorama` takes it.
        directions: (N, 3) unit vectors towards the fitted lights, world frame.
        split: the panorama's split, if already made.

    Returns:
        One :class:`LightSize` per light, in the order of ``directions``.
    """
    split = split_panorama(pixels) if split is None else split
    directions = directions.double()
    sizes: list[LightSize | None] = [None] * len(directions)
    for index, direction in enumerate(directions):
        for k, source in enumerate(split.sources):
            radius = math.radians(max(source.angle_deg / 2.0, 1.0))
            if float(direction @ source.direction) >= math.cos(radius):
                sizes[index] = LightSize(source.angle_deg, source.solid_angle_sr, source.clipped, k)
                break
    if all(size is not None for size in sizes):
        return sizes  # type: ignore[return-value]
    height, width, _ = pixels.shape
    pixel_directions = equirect_directions(height, width, dtype=torch.float64).view(-1, 3)
    omega = equirect_row_solid_angles(height, width).view(-1, 1).expand(height, width)
    weight = (luminance(pixels.double()) * omega).reshape(-1)
    cosines = pixel_directions @ directions.T  # (H W, N)
    nearest = cosines.argmax(dim=1)
    for index, size in enumerate(sizes):
        if size is not None:
            continue
        mine = (nearest == index) & (cosines[:, index] > 0)
        cosine = cosines[mine, index]
        share = weight[mine] * cosine
        angles = torch.acos(cosine.clamp(-1.0, 1.0))
        mean_square = float((share * angles.square()).sum() / share.sum().clamp_min(1e-300))
        radius = min(math.sqrt(2.0 * mean_square), math.pi / 2)
        sizes[index] = LightSize(
            math.degrees(2.0 * radius), 2.0 * math.pi * (1.0 - math.cos(radius)), False, None
        )
    return sizes  # type: ignore[return-value]


@dataclass
class ResidualLights:
    """A panorama's lights in residual mode: its sources as lights beside its residual.

    Attributes:
        split: the :class:`Split` (residual pixels, sources, labels).
        directions: (N, 3) unit vectors towards the lights, N = the sources kept (float64).
        radiance: (N, 3) their ``rgb`` (float64).
        ambient: (3,) the residual's constant part: the mean of its probe radiance over the
            sphere (l = 0), divided by ``ka``: what an engine without IBL adds instead.
        ambient_sh: (9, 3) ``dense.ambient_sh`` of the residual's probe radiance.
        rel_rmse_dense: the dense error of lights + IBL(residual) against the true IBL.
        light_share: the lights' share of the diffuse light: the sum over the dense normals of
            the lights' shading over that of the true IBL, both as luminance.
    """

    split: Split
    directions: torch.Tensor
    radiance: torch.Tensor
    ambient: torch.Tensor
    ambient_sh: torch.Tensor
    rel_rmse_dense: float
    light_share: float


def residual_lights(
    pixels: torch.Tensor, max_sources: int | None = None, ka: float = 1.0
) -> ResidualLights:
    """Split a latlong panorama (:func:`split_panorama`) and score its lights + residual.

    Args:
        pixels: (H, 2H, 3) the panorama, as :func:`split_panorama` takes it.
        max_sources: keep at most this many sources (``--lights N``); None: all (``auto``).
        ka: the ambient coefficient the record's ``ambient`` is for (> 0).

    Returns:
        :class:`ResidualLights`; the true and the residual IBL are the probe step's
        (``ibl.probe_radiance``) at ``dense.dense_normals()``.
    """
    if not ka > 0:
        raise LightfitError(f"residual mode needs ka > 0 for its constant ambient, got {ka}")
    split = split_panorama(pixels, max_sources)
    normals = dense_normals(torch.float64)
    both = probe_radiance(torch.stack((pixels.float(), split.residual.float())), normals)
    truth, residual = both[0].double(), both[1].double()
    if split.sources:
        directions = torch.stack([source.direction for source in split.sources])
        radiance = torch.stack([source.rgb for source in split.sources])
    else:
        directions = radiance = torch.zeros(0, 3, dtype=torch.float64)
    lights = shade(normals, torch.zeros(3, dtype=torch.float64), directions, radiance, 0.0)
    scale = truth.norm()
    error = (lights + residual - truth).norm()
    coefficients = ambient_sh(residual, normals)
    total = float(luminance(truth).sum())
    return ResidualLights(
        split=split,
        directions=directions,
        radiance=radiance,
        ambient=coefficients[0] * float(sh_basis(normals[:1])[0, 0]) / ka,
        ambient_sh=coefficients,
        rel_rmse_dense=float(error / scale) if float(scale) > 0 else float(error),
        light_share=float(luminance(lights).sum()) / total if total > 0 else 0.0,
    )


def _clipped(values: torch.Tensor) -> bool:
    """Whether (n, 3) pixel values hold a plateau of one white value, their brightest."""
    white = (values[:, 0] == values[:, 1]) & (values[:, 1] == values[:, 2])
    if not bool(white.any()):
        return False
    top = values[:, 0].max()
    plateau = white & (values[:, 0] == top) & (values.max(dim=1).values == top)
    count = int(plateau.sum())
    return count >= CLIPPED_PIXELS and count >= 0.1 * len(values)
