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

A source's pixels become the surroundings' colour (bilinear between the cells' colours: each
cell's is that of the pixel holding its surroundings' median, a colour the panorama has),
scaled down where that would be brighter than the pixel and rounded towards zero in the
input's pixel type: the residual never adds light, and every pixel outside the sources is the
input's, bit for bit. Only a few float32 passes touch the whole image; the candidates' pixels
(a small part of it) are worked on alone, in float64.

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
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from functools import lru_cache

import numpy as np
import torch

from lightfit_torch.dense import ambient_sh, dense_normals
from lightfit_torch.errors import LightfitError
from lightfit_torch.fit import fit_lights
from lightfit_torch.frames import (
    equirect_directions,
    equirect_row_solid_angles,
    luminance,
    probe_normals,
    sh_basis,
    uv_to_direction,
)
from lightfit_torch.ibl import MomentAccumulator
from lightfit_torch.io.read import BLOCK_PIXELS
from lightfit_torch.limits import FITTING_FACES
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
    "SKETCH_ROWS",
    "PanoramaSketch",
    "Patch",
    "Split",
    "Strips",
    "light_sizes",
    "memory_strips",
    "residual_lights",
    "residual_strips",
    "sizes_of",
    "sketch_sizes",
    "source_table",
    "split_panorama",
    "split_strips",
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
# Rows of the sketch the paper's mode measures sizes on (``PanoramaSketch``): 1.4 degrees.
SKETCH_ROWS = 128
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


def _cell_medians(lum: torch.Tensor, rows: int, cols: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The median luminance of each cell of a rows x cols grid over (H, W) ``lum``, and the
    flat index (into H W) of the pixel that holds it: (rows, cols) each."""
    height, width = lum.shape
    if height % rows == 0 and width % cols == 0:  # the common case: no padding, one view
        tall, wide = height // rows, width // cols
        block = lum.view(rows, tall, cols, wide).permute(0, 2, 1, 3).reshape(rows, cols, -1)
        values, which = block.median(dim=-1)
        y = torch.arange(rows).view(-1, 1) * tall + which // wide
        x = torch.arange(cols).view(1, -1) * wide + which % wide
        return values, y * width + x
    row_index, col_index = _groups(height, rows), _groups(width, cols)
    flat = torch.cat((lum.reshape(-1), lum.new_full((1,), math.nan)))
    rows_at = row_index.view(rows, 1, -1, 1)
    cols_at = col_index.view(1, cols, 1, -1)
    index = torch.where((rows_at >= 0) & (cols_at >= 0), rows_at * width + cols_at, height * width)
    index = index.reshape(rows, cols, -1)
    values, which = flat[index].nanmedian(dim=-1)
    return values, index.gather(-1, which.unsqueeze(-1)).squeeze(-1)


@lru_cache(maxsize=8)
def _surroundings_table(rows: int, cols: int) -> tuple[torch.Tensor, ...]:
    """Per cell row, the (Cc, k) flat indices of the cells within SURROUNDINGS_DEG of each of
    its cells on the sphere (the reach in azimuth widening towards the poles)."""
    row_deg, col_deg = 180.0 / rows, 360.0 / cols
    reach_rows = max(1, math.ceil(SURROUNDINGS_DEG / row_deg))
    tables = []
    for row in range(rows):
        sin_theta = math.sin((row + 0.5) * math.pi / rows)
        reach_cols = min(cols // 2, math.ceil(SURROUNDINGS_DEG / (col_deg * max(sin_theta, 1e-3))))
        near_rows = torch.arange(max(0, row - reach_rows), min(rows, row + reach_rows + 1))
        offsets = torch.arange(-reach_cols, reach_cols + 1)
        near_cols = (torch.arange(cols).unsqueeze(1) + offsets) % cols  # (Cc, k)
        index = (near_rows.view(-1, 1, 1) * cols + near_cols).permute(1, 0, 2)
        tables.append(index.reshape(cols, -1))
    return tuple(tables)


def _surroundings(cells: torch.Tensor) -> torch.Tensor:
    """(R, Cc) flat index (into R Cc) of the cell holding the median of the cells within
    SURROUNDINGS_DEG of each cell, on the sphere (:func:`_surroundings_table`)."""
    rows, cols = cells.shape
    flat = cells.reshape(-1)
    out = torch.empty(rows, cols, dtype=torch.int64)
    for row_list, index in _surroundings_groups(rows, cols):
        _, which = flat[index].median(dim=-1)  # rows of one neighbourhood size at once
        out[row_list] = index.gather(1, which.unsqueeze(1)).squeeze(1).view(len(row_list), cols)
    return out


@lru_cache(maxsize=8)
def _surroundings_groups(rows: int, cols: int) -> tuple[tuple[list[int], torch.Tensor], ...]:
    """:func:`_surroundings_table`'s rows grouped by the size of their neighbourhoods: (the
    rows, their (n Cc, k) tables stacked)."""
    by_size: dict[int, list[int]] = {}
    tables = _surroundings_table(rows, cols)
    for row, table in enumerate(tables):
        by_size.setdefault(table.shape[1], []).append(row)
    return tuple((rows_of, torch.cat([tables[r] for r in rows_of])) for rows_of in by_size.values())


def _bilinear(cells: torch.Tensor, y: torch.Tensor, x: torch.Tensor) -> torch.Tensor:
    """(n, C) bilinear interpolation of (R, Cc, C) cell values at pixel rows ``y`` and columns
    ``x`` (pixel centres of an H x W image, given as ``(y + 0.5) R / H - 0.5`` and the same in
    x, in cells), wrapping round in azimuth and held at the first and last cell rows."""
    rows, cols, _ = cells.shape
    y = y.clamp(0, rows - 1)
    y0 = y.floor().long().clamp_max(rows - 1)
    y1 = (y0 + 1).clamp_max(rows - 1)
    x0 = x.floor().long()
    wy, wx = (y - y0).unsqueeze(-1), (x - x0).unsqueeze(-1)
    x0, x1 = x0 % cols, (x0 + 1) % cols
    top = cells[y0, x0] * (1 - wx) + cells[y0, x1] * wx
    bottom = cells[y1, x0] * (1 - wx) + cells[y1, x1] * wx
    return top * (1 - wy) + bottom * wy


def _level(cells: torch.Tensor, height: int, width: int, row: int = 0, count: int | None = None):
    """(n, W) the bilinear interpolation of (R, Cc) cell values at the pixel centres of rows
    [row, row + n) of an H x W image (default all; as :func:`_bilinear`), separably: along
    the rows of cells first, then across."""
    rows, cols = cells.shape
    count = height - row if count is None else count
    y = (torch.arange(row, row + count, dtype=cells.dtype) + 0.5) * rows / height - 0.5
    y = y.clamp(0, rows - 1)
    y0 = y.floor().long().clamp_max(rows - 1)
    y1 = (y0 + 1).clamp_max(rows - 1)
    wy = (y - y0).unsqueeze(1)
    by_row = cells[y0] * (1 - wy) + cells[y1] * wy  # (n, Cc)
    x = (torch.arange(width, dtype=cells.dtype) + 0.5) * cols / width - 0.5
    x0 = x.floor().long()
    wx = x - x0
    return by_row[:, x0 % cols] * (1 - wx) + by_row[:, (x0 + 1) % cols] * wx


def _neighbours(pixel: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """(8, n) flat indices of the 8 neighbours on the sphere of the flat pixels ``pixel``:
    columns wrap round, and the row above the first (below the last) is the first (last)
    row itself, half a turn round (the pixels that meet across the pole)."""
    ys, xs = pixel // width, pixel % width
    out = []
    for dy in (-1, 0, 1):
        y = ys + dy
        over = (y < 0) | (y >= height)
        turn = torch.where(over, width // 2, 0)
        y = y.clamp(0, height - 1)
        for dx in (-1, 0, 1):
            if dy or dx:
                out.append(y * width + (xs + dx + turn) % width)
    return torch.stack(out)


# Candidate pixels whose neighbours are looked at together (bounded memory on 16K files).
_CHUNK = 1 << 20


def _touching_pairs(
    pixel: torch.Tensor, height: int, width: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Every pair (i, j), i < j, of the flat pixels ``pixel`` (ascending) that touch (the rule
    of :func:`_neighbours`), as positions in ``pixel``; found a chunk of pixels at a time."""
    firsts, seconds = [], []
    for start in range(0, len(pixel), _CHUNK):
        part = pixel[start : start + _CHUNK]
        around = _neighbours(part, height, width)  # (8, m)
        other = torch.searchsorted(pixel, around).clamp_max(len(pixel) - 1)
        mine = torch.arange(start, start + len(part)).expand(8, -1)
        touching = (pixel[other] == around) & (other > mine)  # each pair once
        firsts.append(mine[touching])
        seconds.append(other[touching])
    return torch.cat(firsts), torch.cat(seconds)


def _components(pixel: torch.Tensor, height: int, width: int) -> torch.Tensor:
    """Labels 0, 1, ... of the touching groups of the flat pixels ``pixel`` (sorted), with
    the touching rule of :func:`_neighbours`: every pixel points at a root, each pass hooks
    the larger root of every touching pair under the smaller and then points every pixel at
    its root again (pointer jumping), until no pair joins two roots (a few passes, whatever
    a group's shape)."""
    if not len(pixel):
        return pixel.new_zeros(0)
    first, second = _touching_pairs(pixel, height, width)
    parent = torch.arange(len(pixel))
    while True:
        a, b = parent[first], parent[second]
        joins = a != b
        if not bool(joins.any()):
            break
        low, high = torch.minimum(a, b)[joins], torch.maximum(a, b)[joins]
        parent = parent.scatter_reduce(0, high, low, "amin")  # roots only: no cycle
        while True:
            jumped = parent[parent]
            if torch.equal(jumped, parent):
                break
            parent = jumped
    return torch.unique(parent, return_inverse=True)[1]


def _rim(
    core: torch.Tensor, group: torch.Tensor, above: np.ndarray, height: int, width: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """The rim of the candidates: the pixels touching a core pixel (``core``, ascending, of
    candidates ``group``) that are not in the core but above their surroundings at all
    (``above``: a packed bit per pixel), each with the least candidate it touches; found a
    chunk of core pixels at a time. Returns the rim's flat pixels (ascending) and candidates."""
    near_pixels, near_groups = [], []
    for start in range(0, len(core), _CHUNK):
        near = _neighbours(core[start : start + _CHUNK], height, width).reshape(-1)
        near_group = group[start : start + _CHUNK].expand(8, -1).reshape(-1)
        in_core = core[torch.searchsorted(core, near).clamp_max(len(core) - 1)] == near
        ys, xs = (near // width).numpy(), (near % width).numpy()
        is_above = torch.from_numpy((above[ys, xs >> 3] >> (7 - (xs & 7))) & 1).bool()
        rim = ~in_core & is_above
        near_pixels.append(near[rim])
        near_groups.append(near_group[rim])
    rim_pixel, rim_slot = torch.unique(torch.cat(near_pixels), return_inverse=True)
    rim_group = torch.full((len(rim_pixel),), len(core), dtype=torch.int64).scatter_reduce(
        0, rim_slot, torch.cat(near_groups), "amin"
    )
    return rim_pixel, rim_group


def _round_down(values: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """``values`` (float64, >= 0) in ``dtype``, each rounded towards zero where rounding to
    the nearest would raise it: a replaced pixel never gains light by its pixel type."""
    near = values.to(dtype)
    return torch.where(near.double() > values, torch.nextafter(near, torch.zeros_like(near)), near)


# Passes over a panorama, each a new iterator over its rows in order: (first row, (n, W, 3)
# pixels in the input's dtype), every row once.
Strips = Callable[[], Iterator[tuple[int, torch.Tensor]]]


@dataclass(frozen=True)
class Patch:
    """What a split changes: the kept sources' pixels and what they become.

    Attributes:
        pixel: (n,) flat indices (row * W + column), ascending.
        values: (n, 3) their residual values, in the input's dtype.
        rank: (n,) 1 + the index of the source (in :attr:`Split.sources`) each belongs to.
    """

    pixel: torch.Tensor
    values: torch.Tensor
    rank: torch.Tensor

    def apply(self, row: int, strip: torch.Tensor) -> torch.Tensor:
        """The residual of the rows ``strip`` (n, W, 3) that start at ``row``: a copy."""
        out = strip.clone()
        width = strip.shape[1]
        low, high = torch.searchsorted(
            self.pixel, torch.tensor([row * width, (row + len(strip)) * width])
        ).tolist()
        out.view(-1, 3)[self.pixel[low:high] - row * width] = self.values[low:high]
        return out


def _check_latlong(pixels: torch.Tensor) -> None:
    if pixels.dim() != 3 or pixels.shape[-1] != 3 or pixels.shape[1] != 2 * pixels.shape[0]:
        raise LightfitError(f"expected a latlong panorama (H, 2H, 3), got {tuple(pixels.shape)}")


def memory_strips(pixels: torch.Tensor) -> Strips:
    """:data:`Strips` of a panorama in memory: views of blocks of rows (``io.BLOCK_PIXELS``)."""
    step = max(1, BLOCK_PIXELS // pixels.shape[1])
    return lambda: ((row, pixels[row : row + step]) for row in range(0, len(pixels), step))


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
    _check_latlong(pixels)
    height, width, _ = pixels.shape
    sources, patch = split_strips(memory_strips(pixels), height, width, pixels.dtype, max_sources)
    residual = pixels.clone()
    residual.view(-1, 3)[patch.pixel] = patch.values
    labels = torch.zeros(height, width, dtype=torch.int64)
    labels.view(-1)[patch.pixel] = patch.rank
    return Split(residual, sources, labels)


def split_strips(
    strips: Strips,
    height: int,
    width: int,
    dtype: torch.dtype,
    max_sources: int | None = None,
) -> tuple[list[Source], Patch]:
    """:func:`split_panorama` of a panorama read a block of rows at a time, in three passes
    (``strips`` called three times), holding a cell row's pixels, a bit per pixel and the
    candidates' pixels at most: the cells' medians, then the candidates, then their values.

    Returns:
        the sources, brightest first, and the :class:`Patch` that makes the residual.
    """
    row_omega = equirect_row_solid_angles(height, width)  # (H,) float64
    rows = min(_CELL_ROWS, height)
    cols = min(2 * rows, width)
    nothing = Patch(torch.zeros(0, dtype=torch.int64), torch.zeros(0, 3, dtype=dtype),
                    torch.zeros(0, dtype=torch.int64))  # fmt: skip

    # Pass 1: each cell's median luminance and the colour of the pixel holding it, and the
    # panorama's light; a cell row's pixels are held until it is complete.
    cell_row = torch.arange(height) * rows // height
    cell_lum = torch.empty(rows, cols)
    cell_rgb = torch.empty(rows, cols, 3, dtype=torch.float64)
    held: list[torch.Tensor] = []
    held_lum: list[torch.Tensor] = []
    total = 0.0
    first = 0  # the first row held
    for row, strip in strips():
        lum = luminance(strip.float())
        total += float((lum.double().sum(dim=1) * row_omega[row : row + len(strip)]).sum())
        held.append(strip)
        held_lum.append(lum)
        end = row + len(strip)
        # The cell rows complete by now, all at once where they are as tall as each other.
        done = int(cell_row[end - 1]) + (1 if end == height else 0)
        if end < height and int(cell_row[end]) != int(cell_row[end - 1]):
            done = int(cell_row[end - 1]) + 1
        start_cell = int(cell_row[first])
        if done > start_cell:
            block, block_lum = torch.cat(held), torch.cat(held_lum)
            cut = int((cell_row < done).sum()) - first  # rows of the complete cell rows
            heights = torch.bincount(cell_row[first : first + cut] - start_cell)
            if bool((heights == heights[0]).all()):
                parts = [(start_cell, done, 0, cut)]
            else:  # one cell row at a time
                ends = torch.cumsum(heights, 0).tolist()
                starts = [0, *ends[:-1]]
                parts = [
                    (start_cell + k, start_cell + k + 1, starts[k], ends[k])
                    for k in range(len(ends))
                ]
            for low, high, top, bottom in parts:
                values, which = _cell_medians(block_lum[top:bottom], high - low, cols)
                cell_lum[low:high] = values
                cell_rgb[low:high] = block[top:bottom].reshape(-1, 3)[which].double()
            held = [block[cut:]] if cut < len(block) else []
            held_lum = [block_lum[cut:]] if cut < len(block) else []
            first += cut
    if total <= 0:
        return [], nothing
    mean = total / (4 * math.pi)
    around = _surroundings(cell_lum).view(-1)  # (R Cc) the cell holding each's surroundings
    level_cells = cell_lum.reshape(-1)[around].view(rows, cols)
    colour_cells = cell_rgb.reshape(-1, 3)[around].view(rows, cols, 3)

    # Pass 2: the candidates' cores (bright pixels), and a bit per pixel: above its level.
    cores: list[torch.Tensor] = []
    above = np.zeros((height, (width + 7) // 8), dtype=np.uint8)
    for row, strip in strips():
        lum = luminance(strip.float())
        level = _level(level_cells, height, width, row, len(strip))
        bright = (lum >= SOURCE_CONTRAST * level) & (lum >= SOURCE_FLOOR * mean)
        cores.append(bright.reshape(-1).nonzero().squeeze(1) + row * width)
        above[row : row + len(strip)] = np.packbits((lum > level).numpy(), axis=1)
    core = torch.cat(cores)
    if not len(core):
        return [], nothing
    group = _components(core, height, width)
    # The rim: pixels touching a candidate, not bright, but above their surroundings at all
    # (the anti-aliased edge); each takes the least label among the candidates it touches.
    rim_pixel, rim_group = _rim(core, group, above, height, width)
    pixel, order = torch.sort(torch.cat((core, rim_pixel)))  # every candidate's pixel
    which = torch.cat((group, rim_group))[order]  # and its candidate
    count = int(group.max()) + 1

    # Pass 3: the candidates' pixel values.
    values = torch.empty(len(pixel), 3, dtype=torch.float64)
    for row, strip in strips():
        low, high = torch.searchsorted(
            pixel, torch.tensor([row * width, (row + len(strip)) * width])
        ).tolist()
        values[low:high] = strip.reshape(-1, 3)[pixel[low:high] - row * width].double()

    ys, xs = pixel // width, pixel % width
    replacement = _bilinear(
        colour_cells,
        (ys.double() + 0.5) * rows / height - 0.5,
        (xs.double() + 0.5) * cols / width - 0.5,
    ).clamp_min(0.0)
    replacement_lum, value_lum = luminance(replacement), luminance(values)
    scale = torch.where(
        replacement_lum > value_lum, value_lum / replacement_lum.clamp_min(1e-300), 1.0
    )
    replacement = replacement * scale.unsqueeze(-1)
    removed = values - replacement  # (n, 3) dL
    weight = row_omega[ys]
    uv = torch.stack(((xs.double() + 0.5) / width, (ys.double() + 0.5) / height), dim=-1)
    dirs = uv_to_direction(uv)
    moments = torch.zeros(count, 3, 3, dtype=torch.float64)  # (source, channel, xyz)
    moments.index_add_(0, which, (removed * weight.unsqueeze(-1)).unsqueeze(-1) * dirs[:, None])
    removed_lum = luminance(removed).clamp_min(0.0) * weight
    flux = torch.zeros(count, dtype=torch.float64).index_add_(0, which, removed_lum)
    by_candidate = torch.argsort(which, stable=True)
    bounds = torch.cumsum(torch.bincount(which, minlength=count), 0).tolist()
    found: list[tuple[float, int, Source]] = []
    for k in range(count):
        if flux[k] < MIN_SOURCE_SHARE * total:
            continue
        axis = luminance(moments[k].T)  # (3,) xyz
        if float(axis.norm()) == 0.0:
            continue
        direction = axis / axis.norm()
        rgb = (moments[k] @ direction).clamp_min(0.0) / math.pi
        mine = by_candidate[(bounds[k - 1] if k else 0) : bounds[k]]
        angles = torch.acos((dirs[mine] @ direction).clamp(-1.0, 1.0))
        spread = angles.square() + weight[mine] / (2 * math.pi)
        share = removed_lum[mine]
        mean_square = float((share * spread).sum() / share.sum().clamp_min(1e-300))
        radius = min(math.sqrt(2.0 * mean_square), math.pi)
        if 2.0 * radius > math.radians(MAX_SOURCE_DEG):
            continue
        source = Source(
            direction=direction,
            rgb=rgb,
            angle_deg=math.degrees(2.0 * radius),
            solid_angle_sr=2.0 * math.pi * (1.0 - math.cos(radius)),
            clipped=_clipped(values[mine]),
            pixels=len(mine),
        )
        found.append((float(luminance(rgb)), k, source))
    found.sort(key=lambda item: -item[0])
    if max_sources is not None:
        found = found[:max_sources]
    keep = torch.zeros(count + 1, dtype=torch.int64)
    for rank, (_, k, _) in enumerate(found):
        keep[k + 1] = rank + 1
    rank = keep[which + 1]
    taken = rank > 0
    patch = Patch(pixel[taken], _round_down(replacement[taken], dtype), rank[taken])
    return [source for _, _, source in found], patch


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


def source_table(sources: Sequence[Source]) -> torch.Tensor:
    """(K, 6) float64 rows ``x, y, z, angle_deg, solid_angle_sr, clipped`` of ``sources``: what
    :func:`sizes_of` takes, cheap to send between processes."""
    return torch.tensor(
        [[*s.direction.tolist(), s.angle_deg, s.solid_angle_sr, float(s.clipped)] for s in sources],
        dtype=torch.float64,
    ).reshape(-1, 6)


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
    return sizes_of(directions, source_table(split.sources), luminance(pixels.float()))


def sizes_of(directions: torch.Tensor, sources: torch.Tensor, lum: torch.Tensor) -> list[LightSize]:
    """:func:`light_sizes` from its parts: the sources' :func:`source_table` and the
    panorama's (H, W) luminance (a :class:`PanoramaSketch` of it, in the paper's mode)."""
    directions = directions.detach().double().cpu()
    sizes: list[LightSize | None] = [None] * len(directions)
    for index, direction in enumerate(directions):
        for k, row in enumerate(sources.tolist()):
            radius = math.radians(max(row[3] / 2.0, 1.0))
            if float(direction @ torch.tensor(row[:3], dtype=torch.float64)) >= math.cos(radius):
                sizes[index] = LightSize(row[3], row[4], bool(row[5]), k)
                break
    if all(size is not None for size in sizes):
        return sizes  # type: ignore[return-value]
    pixel_directions, omega = _sketch_grid(*lum.shape)
    weight = lum.double().reshape(-1) * omega
    # Every pixel to its nearest light at once: its share and squared angle, summed per light.
    cosine, nearest = (pixel_directions @ directions.T).max(dim=1)
    share = weight * cosine.clamp_min(0.0)
    squared = torch.acos(cosine.clamp(-1.0, 1.0)).square()
    shares = torch.zeros(len(directions), dtype=torch.float64).index_add_(0, nearest, share)
    moments = torch.zeros(len(directions), dtype=torch.float64).index_add_(
        0, nearest, share * squared
    )
    for index, size in enumerate(sizes):
        if size is not None:
            continue
        mean_square = float(moments[index] / shares[index].clamp_min(1e-300))
        radius = min(math.sqrt(2.0 * mean_square), math.pi / 2)
        sizes[index] = LightSize(
            math.degrees(2.0 * radius), 2.0 * math.pi * (1.0 - math.cos(radius)), False, None
        )
    return sizes  # type: ignore[return-value]


@lru_cache(maxsize=4)
def _sketch_grid(height: int, width: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(H W, 3) pixel directions and (H W,) solid angles of an H x W latlong image."""
    directions = equirect_directions(height, width, dtype=torch.float64).view(-1, 3)
    omega = equirect_row_solid_angles(height, width).view(-1, 1).expand(height, width)
    return directions, omega.reshape(-1).contiguous()


@lru_cache(maxsize=4)
def _sketch_grid_float(height: int, width: int) -> torch.Tensor:
    """:func:`_sketch_grid`'s directions in float32 (to pick pixels by angle)."""
    return _sketch_grid(height, width)[0].float()


def sketch_sizes(directions: torch.Tensor, lum: torch.Tensor) -> list[LightSize]:
    """The paper's mode: :func:`light_sizes` of fitted lights on a panorama's sketch (the
    (h, 2h) luminance of a :class:`PanoramaSketch`), the split's rule applied around each
    light alone (a few thousand pixels a light, not the whole sketch's surroundings).

    Around a light: the surroundings are the median luminance within SURROUNDINGS_DEG of
    it; bright are the pixels within MAX_SOURCE_DEG of it at least SOURCE_CONTRAST times
    that and SOURCE_FLOOR times the mean; a touching group of them (the touching rule of the
    split) that carries MIN_SOURCE_SHARE of the light, is at most MAX_SOURCE_DEG across, and
    that the light points at, is its source (its size as :class:`Source`'s). Any other light
    is as wide as the light it stands for (:func:`sizes_of`).
    """
    directions = directions.detach().double().cpu()
    height, width = lum.shape
    grid, omega = _sketch_grid(height, width)
    flat = lum.reshape(-1).double()
    weight = flat * omega
    total = float(weight.sum())
    rows: list[list[float]] = []
    if total > 0:
        mean = total / (4 * math.pi)
        cosines = _sketch_grid_float(height, width) @ directions.float().T  # to pick pixels
        for index in range(len(directions)):
            # The pixels within MAX_SOURCE_DEG of the light (a few per cent of the sketch),
            # those within SURROUNDINGS_DEG among them: the rest is never looked at.
            reach = (cosines[:, index] >= math.cos(math.radians(MAX_SOURCE_DEG))).nonzero()
            reach = reach.squeeze(1)
            values = flat[reach]
            if not bool((values >= SOURCE_FLOOR * mean).any()):
                continue  # nothing near is bright enough to be a source (most broad lights)
            near = cosines[reach, index] >= math.cos(math.radians(SURROUNDINGS_DEG))
            level = float(flat[reach[near]].median())
            bright = (values >= SOURCE_CONTRAST * level) & (values >= SOURCE_FLOOR * mean)
            pixel = reach[bright]
            if not len(pixel):
                continue
            group = _components(pixel, height, width)
            count = int(group.max()) + 1
            # Every touching group's statistics at once (the rule of ``Source``).
            share = (flat[pixel] - level).clamp_min(0.0) * omega[pixel]
            shares = torch.zeros(count, dtype=torch.float64).index_add_(0, group, share)
            axes = torch.zeros(count, 3, dtype=torch.float64).index_add_(
                0, group, share.unsqueeze(1) * grid[pixel]
            )
            centres = axes / axes.norm(dim=1, keepdim=True).clamp_min(1e-300)
            cosine = (grid[pixel] * centres[group]).sum(dim=1).clamp(-1.0, 1.0)
            spread = torch.acos(cosine).square() + omega[pixel] / (2 * math.pi)
            spreads = torch.zeros(count, dtype=torch.float64).index_add_(0, group, share * spread)
            radii = (2.0 * spreads / shares.clamp_min(1e-300)).sqrt()
            keep = (shares >= MIN_SOURCE_SHARE * total) & (
                2.0 * radii <= math.radians(MAX_SOURCE_DEG)
            )
            for k in keep.nonzero().squeeze(1).tolist():
                radius = float(radii[k])
                rows.append([*centres[k].tolist(), math.degrees(2.0 * radius),
                             2.0 * math.pi * (1.0 - math.cos(radius)), 0.0])  # fmt: skip
    table = torch.tensor(rows, dtype=torch.float64).reshape(-1, 6)
    return sizes_of(directions, table, lum)


class PanoramaSketch:
    """A box-filtered copy of a latlong panorama, at most :data:`SKETCH_ROWS` x
    2 :data:`SKETCH_ROWS` pixels, gathered block by block in the pass that reads the file:
    what the paper's mode measures its lights' sizes on (a source smaller than one of its
    pixels, 1.4 degrees at 128 rows, reads as about that pixel).

    Args:
        height, width: the panorama's size (W = 2 H).
    """

    def __init__(self, height: int, width: int) -> None:
        self.rows = min(SKETCH_ROWS, height)
        self.cols = min(2 * self.rows, width)
        self._row_bin = np.arange(height) * self.rows // height
        self._col_bin = np.arange(width) * self.cols // width
        self._sums = np.zeros((3, self.rows, self.cols))
        rows = np.bincount(self._row_bin, minlength=self.rows)
        cols = np.bincount(self._col_bin, minlength=self.cols)
        self._counts = np.outer(rows, cols).astype(np.float64)

    def add(self, planes: np.ndarray, row: int, col: int = 0) -> None:
        """Add a block: (3, n, k) float32 planes of rows [row, row + n), columns [col, col + k)."""
        n, k = planes.shape[1:]
        tall, wide = len(self._row_bin) // self.rows, len(self._col_bin) // self.cols
        aligned = tall * self.rows == len(self._row_bin) and wide * self.cols == k
        if aligned and col == 0 and row % tall == 0 and n % tall == 0:
            # Whole bins of whole rows (the common case): one pooling pass, the bins' sums.
            pooled = torch.nn.functional.avg_pool2d(torch.from_numpy(planes)[None], (tall, wide))
            self._sums[:, row // tall : (row + n) // tall] += pooled[0].double().numpy() * (
                tall * wide
            )
            return
        row_bins, col_bins = self._row_bin[row : row + n], self._col_bin[col : col + k]
        col_starts = np.flatnonzero(np.r_[True, col_bins[1:] != col_bins[:-1]])
        if col == 0 and k == len(self._col_bin) and k % self.cols == 0:  # whole rows: a view
            grouped = torch.from_numpy(planes).view(3, n, self.cols, k // self.cols)
            part = grouped.sum(dim=-1).double().numpy()  # torch: vectorised over the groups
        else:
            part = np.add.reduceat(planes, col_starts, axis=2, dtype=np.float64)
        row_starts = np.flatnonzero(np.r_[True, row_bins[1:] != row_bins[:-1]])
        part = np.add.reduceat(part, row_starts, axis=1)
        rows, cols = row_bins[row_starts], col_bins[col_starts]
        self._sums[:, rows[:, None], cols[None, :]] += part

    def image(self) -> torch.Tensor:
        """(rows, cols, 3) float32: the mean radiance of each sketch pixel's pixels."""
        return torch.from_numpy((self._sums / self._counts).transpose(1, 2, 0).astype(np.float32))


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
        rel_rmse: the error of lights + IBL(residual) against the true IBL at the probe
            normals; rel_rmse_dense: the same at ``dense.dense_normals()``.
        light_share: the lights' share of the diffuse light: the sum over the dense normals of
            the lights' shading over that of the true IBL, both as luminance.
        patch: the :class:`Patch` that made the residual.
    """

    split: Split
    directions: torch.Tensor
    radiance: torch.Tensor
    ambient: torch.Tensor
    ambient_sh: torch.Tensor
    rel_rmse: float
    rel_rmse_dense: float
    light_share: float
    patch: Patch | None = None


def _relative(error: torch.Tensor, truth: torch.Tensor) -> float:
    scale = float(truth.norm())
    return float(error.norm()) / scale if scale > 0 else float(error.norm())


def residual_lights(
    pixels: torch.Tensor,
    max_sources: int | None = None,
    ka: float = 1.0,
    normals: torch.Tensor | None = None,
    refined: bool = True,
) -> ResidualLights:
    """Split a latlong panorama (:func:`split_panorama`) and score its lights + residual.

    :func:`residual_strips` of the panorama in memory, its residual kept in ``split``.

    Args:
        pixels: (H, 2H, 3) the panorama, as :func:`split_panorama` takes it.
        max_sources, ka, normals, refined: as for :func:`residual_strips`.
    """
    _check_latlong(pixels)
    height, width, _ = pixels.shape
    residual = torch.empty_like(pixels)

    def keep(row: int, strip: torch.Tensor) -> None:
        residual[row : row + len(strip)] = strip

    lights = residual_strips(
        memory_strips(pixels), height, width, pixels.dtype, max_sources, ka, normals, refined,
        keep,
    )  # fmt: skip
    labels = torch.zeros(height, width, dtype=torch.int64)
    labels.view(-1)[lights.patch.pixel] = lights.patch.rank
    lights.split = Split(residual, lights.split.sources, labels)
    return lights


def residual_strips(
    strips: Strips,
    height: int,
    width: int,
    dtype: torch.dtype,
    max_sources: int | None = None,
    ka: float = 1.0,
    normals: torch.Tensor | None = None,
    refined: bool = True,
    sink: Callable[[int, torch.Tensor], None] | None = None,
) -> ResidualLights:
    """Split a latlong panorama read a block of rows at a time (:func:`split_strips`), hand
    each block of its residual to ``sink`` in a fourth pass, and score lights + residual.

    The true and the residual IBL are the probe step's, from the cell moments of both
    images (``ibl.MomentAccumulator``), at ``normals`` and at ``dense.dense_normals()``.
    The lights are the sources' (computed from the removed pixels), or, with ``refined``,
    those lights refined by the solver (``fit.fit_lights``, ambient off) to the IBL of what
    was removed where that measures better on the dense normals and every light stays on its
    source (:func:`_refined`).

    Args:
        strips, height, width, dtype: the panorama (:data:`Strips`).
        max_sources: keep at most this many sources (``--lights N``); None: all (``auto``).
        ka: the ambient coefficient the record's ``ambient`` is for (> 0).
        normals: (P, 3) the probe normals ``rel_rmse`` is measured at (and the refinement
            fitted on); default ``frames.probe_normals(limits.FITTING_FACES)``.
        refined: whether to try the refinement.
        sink: called with (first row, (n, W, 3) residual rows in ``dtype``), in order.

    Returns:
        :class:`ResidualLights`, its ``split`` without residual pixels (an empty tensor).
    """
    if not ka > 0:
        raise LightfitError(f"residual mode needs ka > 0 for its constant ambient, got {ka}")
    sources, patch = split_strips(strips, height, width, dtype, max_sources)
    normals = probe_normals(FITTING_FACES) if normals is None else normals
    dense = dense_normals(torch.float64)
    moments = MomentAccumulator(height, width)
    for row, strip in strips():
        residual = patch.apply(row, strip)
        if sink is not None:
            sink(row, residual)
        moments.add(torch.stack((strip, residual)).float().permute(0, 3, 1, 2).contiguous(), row)
    at_probe, at_dense = moments.probe_radiance(normals.float(), dense.float())
    if sources:
        directions = torch.stack([source.direction for source in sources])
        radiance = torch.stack([source.rgb for source in sources])
    else:
        directions = radiance = torch.zeros(0, 3, dtype=torch.float64)
    none = torch.zeros(3, dtype=torch.float64)
    truth, residual = at_probe.double().unbind(0)
    truth_dense, residual_dense = at_dense.double().unbind(0)
    fitted = refined and _refined(
        sources, truth - residual, normals.double(), truth_dense - residual_dense, dense
    )
    if fitted:
        directions, radiance = fitted
    lights = shade(normals.double(), none, directions, radiance, 0.0)
    lights_dense = shade(dense, none, directions, radiance, 0.0)
    coefficients = ambient_sh(residual_dense, dense)
    total = float(luminance(truth_dense).sum())
    return ResidualLights(
        split=Split(torch.zeros(0, 3, dtype=dtype), sources),
        directions=directions,
        radiance=radiance,
        ambient=coefficients[0] * float(sh_basis(dense[:1])[0, 0]) / ka,
        ambient_sh=coefficients,
        rel_rmse=_relative(lights + residual - truth, truth),
        rel_rmse_dense=_relative(lights_dense + residual_dense - truth_dense, truth_dense),
        light_share=float(luminance(lights_dense).sum()) / total if total > 0 else 0.0,
        patch=patch,
    )


def _refined(
    sources: list[Source],
    removed: torch.Tensor,
    normals: torch.Tensor,
    removed_dense: torch.Tensor,
    dense: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor] | None:
    """The sources' lights refined to ``removed`` (P, 3), the probe radiance of what the
    split took out, at ``normals`` (float64), by the batched solver (``fit.fit_lights``) with
    the computed lights' directions as its one start, the ambient off: (directions,
    radiance), or None where they do no better on the dense normals (against
    ``removed_dense`` at ``dense``) or a light leaves its source (by more than its angular
    radius, or a degree where that is more).

    A computed light is the removed light itself, up to how a directional light shades where
    a disc is cut by a normal's terminator (the error grows with the disc's size, about r^2):
    the solver spreads that error over the sphere instead. On the samples the refined lights
    were better on 23 of 24 views (courtyard 0.21 % to 0.10 % dense; bench/split_quality.py).
    """
    if not sources:
        return None
    directions = torch.stack([source.direction for source in sources])
    radiance = torch.stack([source.rgb for source in sources])
    none = torch.zeros(1, 3, dtype=torch.float64)
    refined = fit_lights(
        removed[None].float(), normals.float(), len(sources), 0.0,
        starts=directions[None, None].float(), dense_targets=removed_dense[None].float(),
        dense_normals=dense.float(),
    )  # fmt: skip
    new_directions = refined.directions[0].double()
    new_radiance = refined.radiance[0].double().clamp_min(0.0)
    # The solver keeps a start's lights in their order; matched to the sources all the same.
    order = (new_directions @ directions.T).argmax(dim=0)
    if len(set(order.tolist())) != len(sources):
        return None
    new_directions, new_radiance = new_directions[order], new_radiance[order]
    if not (
        bool(torch.isfinite(new_directions).all()) and bool(torch.isfinite(new_radiance).all())
    ):
        return None
    reach = torch.tensor([math.radians(max(s.angle_deg / 2.0, 1.0)) for s in sources])
    if bool(((new_directions * directions).sum(-1) < torch.cos(reach)).any()):
        return None

    def error(d: torch.Tensor, r: torch.Tensor) -> float:
        return float((shade(dense, none[0], d, r, 0.0) - removed_dense).norm())

    if error(new_directions, new_radiance) >= error(directions, radiance):
        return None
    return new_directions, new_radiance


def _clipped(values: torch.Tensor) -> bool:
    """Whether (n, 3) pixel values hold a plateau of one white value, their brightest."""
    white = (values[:, 0] == values[:, 1]) & (values[:, 1] == values[:, 2])
    if not bool(white.any()):
        return False
    top = values[:, 0].max()
    plateau = white & (values[:, 0] == top) & (values.max(dim=1).values == top)
    count = int(plateau.sum())
    return count >= CLIPPED_PIXELS and count >= 0.1 * len(values)
