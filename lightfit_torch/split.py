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
pixel is about a pixel across). ``solid_angle_sr`` is that disc's solid angle. E[a^2] comes
in the same pass as m_c, from the sums of the luminance each pixel lost s, of s l and of
s l l^T: with c = |l - d|^2, a^2 = c + c^2 / 12 to within 1e-4 of itself at 25 degrees.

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

from lightfit_torch import native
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


# Candidate pixels worked on together (bounded memory on 16K files).
_CHUNK = 1 << 18


@dataclass(frozen=True)
class _Runs:
    """Horizontal runs of pixels: (n,) int64 rows, first columns and ends (exclusive), in
    row-major order, a row's runs disjoint and apart (a run ends where its row's pixels stop)."""

    row: torch.Tensor
    start: torch.Tensor
    end: torch.Tensor

    def __len__(self) -> int:
        return len(self.row)

    def select(self, index: torch.Tensor | slice) -> _Runs:
        return _Runs(self.row[index], self.start[index], self.end[index])

    def shifted(self, rows: int = 0, columns: int = 0) -> _Runs:
        return _Runs(self.row + rows, self.start + columns, self.end + columns)


def _runs_of(mask: np.ndarray, first_row: int = 0) -> np.ndarray:
    """(3, n) int64: the rows, first columns and ends of the runs of the True pixels of an
    (n, W) mask whose first row is ``first_row``, row-major."""
    steps = np.diff(mask.view(np.int8), axis=1, prepend=0, append=0)
    row, start = np.nonzero(steps == 1)
    end = np.nonzero(steps == -1)[1]
    return np.stack((row + first_row, start, end))


class _RunStore:
    """Runs gathered a block of rows at a time into one buffer that doubles when full (the
    blocks' own small arrays, kept, would split the heap's large free blocks: a 16K file's
    reader then grew by the size of its blocks, 7 MB a block)."""

    def __init__(self) -> None:
        self._buffer = np.empty((3, 1 << 12), dtype=np.int64)
        self._count = 0

    def add(self, runs: np.ndarray) -> None:
        end = self._count + runs.shape[1]
        if end > self._buffer.shape[1]:
            grown = np.empty((3, max(2 * self._buffer.shape[1], end)), dtype=np.int64)
            grown[:, : self._count] = self._buffer[:, : self._count]
            self._buffer = grown
        self._buffer[:, self._count : end] = runs
        self._count = end

    def runs(self) -> _Runs:
        row, start, end = torch.from_numpy(self._buffer[:, : self._count].copy())
        return _Runs(row, start, end)


def _concat(parts: Sequence[_Runs]) -> tuple[_Runs, torch.Tensor]:
    """The runs of ``parts`` in one row-major order, and the index of each in their
    concatenation."""
    runs = _Runs(*(torch.cat([getattr(p, key) for p in parts]) for key in ("row", "start", "end")))
    if not len(runs):
        return runs, torch.zeros(0, dtype=torch.int64)
    low = runs.start.min()
    order = torch.argsort(runs.row * (runs.end.max() - low + 1) + (runs.start - low), stable=True)
    return runs.select(order), order


def _ranges(starts: torch.Tensor, counts: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """The integers of the ranges [starts_k, starts_k + counts_k) one after the other, and the
    k of each: (owner, value), each (sum of counts,)."""
    owner = torch.repeat_interleave(torch.arange(len(counts)), counts)
    offsets = torch.cumsum(counts, 0) - counts
    return owner, starts[owner] + torch.arange(len(owner)) - offsets[owner]


def _touching_runs(a: _Runs, b: _Runs) -> tuple[torch.Tensor, torch.Tensor]:
    """Every pair (i, j) of run i of ``a`` and run j of ``b`` in the same row that touch (a
    pixel of j within one column of one of i's): ``b`` is sorted and disjoint as :class:`_Runs`
    (its columns may be any integers, ``a``'s within [0, W))."""
    if not len(a) or not len(b):
        empty = torch.zeros(0, dtype=torch.int64)
        return empty, empty
    low = int(torch.minimum(a.start.min(), b.start.min())) - 2
    stride = int(torch.maximum(a.end.max(), b.end.max())) - low + 2
    b_start = b.row * stride + (b.start - low)
    b_end = b.row * stride + (b.end - low)
    # The first run of b with b.end >= a.start, and past the last with b.start <= a.end.
    first = torch.searchsorted(b_end, a.row * stride + (a.start - low))
    past = torch.searchsorted(b_start, a.row * stride + (a.end - low), right=True)
    return _ranges(first, (past - first).clamp_min(0))


def _run_components(runs: _Runs, height: int, width: int) -> torch.Tensor:
    """Labels 0, 1, ... (in the order of their first pixel) of the touching groups of
    ``runs``, with the touching rule of the split: 8-neighbours, the left and right edges
    touching, and a first (last) row's pixel touching those of the same row half a turn round
    (through the pole). Union-find on the runs (:func:`_union_labels`)."""
    if not len(runs):
        return runs.row.new_zeros(0)
    # The seam: the runs again a turn to either side (they stay sorted and disjoint).
    turned, turned_index = _concat(
        (runs.shifted(columns=-width), runs, runs.shifted(columns=width))
    )
    n = len(runs)
    firsts, seconds = [], []
    # The next row's runs (b's row moved up by one), and the same row's a turn away.
    i, j = _touching_runs(runs, turned.shifted(rows=-1))
    firsts.append(i)
    seconds.append(turned_index[j] % n)
    side = turned_index // n != 1
    i, j = _touching_runs(runs, turned.select(side))
    firsts.append(i)
    seconds.append(turned_index[side][j] % n)
    # Through the poles: a pole row's runs half a turn round, against the same row.
    for pole in {0, height - 1}:
        (mine,) = torch.nonzero(runs.row == pole, as_tuple=True)
        if not len(mine):
            continue
        ring = runs.select(mine)
        half, half_index = _concat([ring.shifted(columns=width // 2 - width),
                                    ring.shifted(columns=width // 2)])  # fmt: skip
        i, j = _touching_runs(ring, half)
        firsts.append(mine[i])
        seconds.append(mine[half_index[j] % len(mine)])
    first, second = torch.cat(firsts).numpy(), torch.cat(seconds).numpy()
    return torch.from_numpy(_union_labels(first, second, n))


def _components(pixel: np.ndarray, height: int, width: int) -> np.ndarray:
    """Labels 0, 1, ... (in the order of their first pixel) of the touching groups of a few
    flat pixels ``pixel`` (ascending), with the touching rule of :func:`_run_components`,
    pixel by pixel in NumPy: a light's few hundred pixels on a sketch, where the runs' torch
    operations would cost more than the work."""
    n = len(pixel)
    if not n:
        return np.zeros(0, dtype=np.int64)
    ys, xs = np.divmod(pixel, width)
    firsts, seconds = [], []
    for dy in (-1, 0, 1):
        y = ys + dy
        over = (y < 0) | (y >= height)  # through the pole: the same row, half a turn round
        turn = np.where(over, width // 2, 0)
        y = np.clip(y, 0, height - 1)
        for dx in (-1, 0, 1):
            if dy or dx:
                other = y * width + (xs + dx + turn) % width
                at = np.minimum(np.searchsorted(pixel, other), n - 1)
                (touching,) = np.nonzero(pixel[at] == other)
                firsts.append(touching)
                seconds.append(at[touching])
    return _union_labels(np.concatenate(firsts), np.concatenate(seconds), n)


def _union_labels(first: np.ndarray, second: np.ndarray, n: int) -> np.ndarray:
    """Labels 0, 1, ... (in the order of their least member) of the groups of n things that
    the pairs (first[i], second[i]) join: every thing points at a root; each pass hooks the
    larger root of every pair that joins two roots under the smaller, then points every thing
    at its root again (pointer jumping), until no pair joins two (a few passes)."""
    parent = np.arange(n)
    while True:
        a, b = parent[first], parent[second]
        joins = a != b
        if not joins.any():
            break
        np.minimum.at(parent, np.maximum(a, b)[joins], np.minimum(a, b)[joins])  # roots only
        while True:
            jumped = parent[parent]
            if np.array_equal(jumped, parent):
                break
            parent = jumped
    return np.unique(parent, return_inverse=True)[1]


def _bits(packed: np.ndarray, ys: torch.Tensor, xs: torch.Tensor) -> torch.Tensor:
    """The bits of a packed (H, ceil(W / 8)) mask (``np.packbits`` of its rows) at pixels
    (ys, xs), as bools."""
    ys, xs = ys.numpy(), xs.numpy()
    return torch.from_numpy(((packed[ys, xs >> 3] >> (7 - (xs & 7))) & 1).astype(bool))


def _expand(runs: _Runs, width: int) -> torch.Tensor:
    """The flat pixels of ``runs`` (row * W + column), in their order."""
    return _ranges(runs.row * width + runs.start, runs.end - runs.start)[1]


def _run_chunks(runs: _Runs, pixels: int) -> Iterator[slice]:
    """Slices of consecutive runs of about ``pixels`` pixels each (a run is never cut)."""
    ends = torch.cumsum(runs.end - runs.start, 0)
    begins = ends - (runs.end - runs.start)
    start = 0
    while start < len(runs):
        stop = int(torch.searchsorted(ends, begins[start] + pixels, right=True))
        stop = max(stop, start + 1)
        yield slice(start, stop)
        start = stop


def _rim(
    runs: _Runs, group: torch.Tensor, core: np.ndarray, above: np.ndarray, height: int, width: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """The rim of the candidates: the pixels touching a core pixel (``runs``, of candidates
    ``group``) that are not in the core but above their surroundings at all (``core`` and
    ``above``: packed bits per pixel), each with the least candidate it touches; found a chunk
    of runs at a time, from each run's border (the pixels beside it and along the rows above
    and below it). Returns the rim's flat pixels (ascending) and candidates."""
    near_pixels, near_groups = [], []
    for part in _run_chunks(runs, _CHUNK):
        chunk = runs.select(part)
        mine = group[part]
        # The rows above and below, from a column before each run to a column after it.
        run, column = _ranges(chunk.start - 1, chunk.end - chunk.start + 2)
        ys, xs, owners = [], [], []
        for dy in (-1, 1):
            ys.append(chunk.row[run] + dy)
            xs.append(column)
            owners.append(mine[run])
        for x in (chunk.start - 1, chunk.end):  # beside each run, in its row
            ys.append(chunk.row)
            xs.append(x)
            owners.append(mine)
        y, x, owner = torch.cat(ys), torch.cat(xs), torch.cat(owners)
        over = (y < 0) | (y >= height)  # through the pole: the same row, half a turn round
        x = (x + torch.where(over, width // 2, 0)) % width
        y = y.clamp(0, height - 1)
        rim = ~_bits(core, y, x) & _bits(above, y, x)
        near_pixels.append(y[rim] * width + x[rim])
        near_groups.append(owner[rim])
    if not near_pixels:
        empty = torch.zeros(0, dtype=torch.int64)
        return empty, empty
    rim_pixel, rim_slot = torch.unique(torch.cat(near_pixels), return_inverse=True)
    rim_group = torch.full((len(rim_pixel),), int(group.max()) + 1, dtype=torch.int64)
    rim_group = rim_group.scatter_reduce(0, rim_slot, torch.cat(near_groups), "amin")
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
class _Candidates:
    """The candidates' pixels: their cores as runs (row-major), each run's candidate, and the
    rim's flat pixels (ascending) with theirs."""

    runs: _Runs
    run_group: torch.Tensor
    rim_pixel: torch.Tensor
    rim_group: torch.Tensor
    width: int

    def within(self, row: int, count: int) -> tuple[torch.Tensor, torch.Tensor]:
        """The flat pixels of the candidates in rows [row, row + count), ascending, and the
        candidate of each."""
        low, high = torch.searchsorted(self.runs.row, torch.tensor([row, row + count])).tolist()
        part = self.runs.select(slice(low, high))
        pixel = _expand(part, self.width)
        group = torch.repeat_interleave(self.run_group[low:high], part.end - part.start)
        bounds = torch.tensor([row * self.width, (row + count) * self.width])
        first, past = torch.searchsorted(self.rim_pixel, bounds).tolist()
        pixel = torch.cat((pixel, self.rim_pixel[first:past]))
        group = torch.cat((group, self.rim_group[first:past]))
        order = torch.argsort(pixel)
        return pixel[order], group[order]


def _no_candidates(width: int) -> _Candidates:
    empty = torch.zeros(0, dtype=torch.int64)
    return _Candidates(_Runs(empty, empty, empty), empty, empty, empty, width)


def _replacement(
    colours: torch.Tensor, pixel: torch.Tensor, values: torch.Tensor, height: int, width: int
) -> torch.Tensor:
    """(n, 3) float64: what the flat pixels ``pixel`` of values ``values`` (float64) become:
    the surroundings' colour (bilinear between the (R, Cc, 3) cells' ``colours``), scaled down
    where it would be brighter than the pixel."""
    rows, cols, _ = colours.shape
    ys, xs = pixel // width, pixel % width
    replacement = _bilinear(
        colours,
        (ys.double() + 0.5) * rows / height - 0.5,
        (xs.double() + 0.5) * cols / width - 0.5,
    ).clamp_min(0.0)
    replacement_lum, value_lum = luminance(replacement), luminance(values)
    scale = torch.where(
        replacement_lum > value_lum, value_lum / replacement_lum.clamp_min(1e-300), 1.0
    )
    return replacement * scale.unsqueeze(-1)


@dataclass(frozen=True)
class Patch:
    """What a split changes: the kept sources' pixels and what they become, worked out for a
    block of rows from the candidates and the block's own pixels (nothing is held per pixel).

    Attributes:
        candidates: the split's candidates (runs of core pixels, the rim).
        rank: (candidates,) 1 + the index of the source (in :attr:`Split.sources`) each
            candidate became, 0 where it is none.
        colours: (R, Cc, 3) float64, the cells' surroundings colour.
        height: the panorama's rows.
        dtype: its pixel type.
    """

    candidates: _Candidates
    rank: torch.Tensor
    colours: torch.Tensor
    height: int
    dtype: torch.dtype

    def changed(self, row: int, count: int) -> tuple[torch.Tensor, torch.Tensor]:
        """The flat pixels (row * W + column) of rows [row, row + count) that the residual
        replaces, ascending, and the rank of the source each belongs to."""
        pixel, group = self.candidates.within(row, count)
        rank = self.rank[group]
        taken = rank > 0
        return pixel[taken], rank[taken]

    def apply(self, row: int, strip: torch.Tensor) -> torch.Tensor:
        """The residual of the rows ``strip`` (n, W, 3) that start at ``row``: a copy."""
        out = strip.clone()
        width = strip.shape[1]
        pixel, _ = self.changed(row, len(strip))
        local = pixel - row * width
        values = strip.reshape(-1, 3)[local].double()
        replacement = _replacement(self.colours, pixel, values, self.height, width)
        out.view(-1, 3)[local] = _round_down(replacement, self.dtype)
        return out

    def labels(self) -> torch.Tensor:
        """(H, W) int64: 0 outside the sources, k + 1 in source k's pixels."""
        width = self.candidates.width
        labels = torch.zeros(self.height, width, dtype=torch.int64)
        step = max(1, BLOCK_PIXELS // width)
        for row in range(0, self.height, step):
            pixel, rank = self.changed(row, step)
            labels.view(-1)[pixel] = rank
        return labels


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
    strips = memory_strips(pixels)
    sources, patch = split_strips(strips, height, width, pixels.dtype, max_sources)
    residual = torch.cat([patch.apply(row, strip) for row, strip in strips()])
    return Split(residual, sources, patch.labels())


def split_strips(
    strips: Strips,
    height: int,
    width: int,
    dtype: torch.dtype,
    max_sources: int | None = None,
) -> tuple[list[Source], Patch]:
    """:func:`split_panorama` of a panorama read a block of rows at a time, in three passes
    (``strips`` called three times): the cells' medians, then the candidates, then their
    statistics. It holds a cell row's pixels, two bits a pixel, the candidates' cores as runs
    of pixels along the rows (a few ten thousand on a 16K file) and a block's candidates at
    most, never a value per candidate pixel: the :class:`Patch` works out the residual of a
    block from the block itself.

    Returns:
        the sources, brightest first, and the :class:`Patch` that makes the residual.
    """
    row_omega = equirect_row_solid_angles(height, width)  # (H,) float64
    rows = min(_CELL_ROWS, height)
    cols = min(2 * rows, width)
    nothing = Patch(_no_candidates(width), torch.zeros(0, dtype=torch.int64),
                    torch.zeros(rows, cols, 3, dtype=torch.float64), height, dtype)  # fmt: skip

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

    # Pass 2: the candidates' cores (bright pixels) as runs, and two bits per pixel: bright,
    # and above its level at all.
    store = _RunStore()
    core = np.zeros((height, (width + 7) // 8), dtype=np.uint8)
    above = np.zeros_like(core)
    for row, strip in strips():
        lum = luminance(strip.float())
        level = _level(level_cells, height, width, row, len(strip))
        bright = ((lum >= SOURCE_CONTRAST * level) & (lum >= SOURCE_FLOOR * mean)).numpy()
        store.add(_runs_of(bright, row))
        core[row : row + len(strip)] = np.packbits(bright, axis=1)
        above[row : row + len(strip)] = np.packbits((lum > level).numpy(), axis=1)
    runs = store.runs()
    del store
    if not len(runs):
        return [], nothing
    run_group = _run_components(runs, height, width)
    # The rim: pixels touching a candidate, not bright, but above their surroundings at all
    # (the anti-aliased edge); each takes the least label among the candidates it touches.
    rim_pixel, rim_group = _rim(runs, run_group, core, above, height, width)
    del core, above
    candidates = _Candidates(runs, run_group, rim_pixel, rim_group, width)
    count = int(run_group.max()) + 1

    # Pass 3: each candidate's statistics, a block of rows (and of its candidates) at a time.
    moments = torch.zeros(count, 3, 3, dtype=torch.float64)  # (candidate, channel, xyz)
    flux = torch.zeros(count, dtype=torch.float64)  # sum of s, the luminance each pixel lost
    axis_sums = torch.zeros(count, 3, dtype=torch.float64)  # sum of s l
    outer_sums = torch.zeros(count, 3, 3, dtype=torch.float64)  # sum of s l l^T
    omega_sums = torch.zeros(count, dtype=torch.float64)  # sum of s omega
    sizes = torch.zeros(count, dtype=torch.int64)
    top = torch.full((count,), -math.inf, dtype=torch.float64)  # the brightest red
    plateau = torch.zeros(count, dtype=torch.int64)  # white pixels at it
    for row, strip in strips():
        pixels, groups = candidates.within(row, len(strip))
        flat = strip.reshape(-1, 3)
        for first in range(0, len(pixels), _CHUNK):
            pixel, which = pixels[first : first + _CHUNK], groups[first : first + _CHUNK]
            values = flat[pixel - row * width].double()
            removed = values - _replacement(colour_cells, pixel, values, height, width)
            ys, xs = pixel // width, pixel % width
            weight = row_omega[ys]
            uv = torch.stack(((xs.double() + 0.5) / width, (ys.double() + 0.5) / height), -1)
            dirs = uv_to_direction(uv)
            lost = removed * weight.unsqueeze(-1)
            moments.index_add_(0, which, lost.unsqueeze(-1) * dirs[:, None])
            share = luminance(removed).clamp_min(0.0) * weight
            flux.index_add_(0, which, share)
            axis_sums.index_add_(0, which, share.unsqueeze(-1) * dirs)
            outer_sums.index_add_(0, which, share[:, None, None] * dirs[:, :, None] * dirs[:, None])
            omega_sums.index_add_(0, which, share * weight)
            sizes.index_add_(0, which, torch.ones_like(which))
            red = values[:, 0]
            new_top = torch.maximum(top, top.scatter_reduce(0, which, red, "amax"))
            plateau = torch.where(new_top > top, 0, plateau)
            white = (red == values[:, 1]) & (values[:, 1] == values[:, 2]) & (red == new_top[which])
            plateau.index_add_(0, which[white], torch.ones_like(which[white]))
            top = new_top

    found: list[tuple[float, int, Source]] = []
    for k in range(count):
        if flux[k] < MIN_SOURCE_SHARE * total:
            continue
        axis = luminance(moments[k].T)  # (3,) xyz
        if float(axis.norm()) == 0.0:
            continue
        direction = axis / axis.norm()
        rgb = (moments[k] @ direction).clamp_min(0.0) / math.pi
        # E[a^2] about the direction, from the sums: with c = |l - d|^2 = 2 - 2 l.d, the
        # squared angle is 4 asin^2(sqrt(c) / 2) = c + c^2 / 12 + O(c^3) (1e-4 relative at 25
        # degrees), and both sums of s c and s c^2 follow from those of s, s l and s l l^T.
        along = float(direction @ axis_sums[k])
        chord = max(2.0 * float(flux[k]) - 2.0 * along, 0.0)
        chord_squared = max(
            4.0 * float(flux[k]) - 8.0 * along + 4.0 * float(direction @ outer_sums[k] @ direction),
            0.0,
        )
        spread = chord + chord_squared / 12.0 + float(omega_sums[k]) / (2 * math.pi)
        mean_square = spread / max(float(flux[k]), 1e-300)
        radius = min(math.sqrt(2.0 * mean_square), math.pi)
        if 2.0 * radius > math.radians(MAX_SOURCE_DEG):
            continue
        n_pixels = int(sizes[k])
        source = Source(
            direction=direction,
            rgb=rgb,
            angle_deg=math.degrees(2.0 * radius),
            solid_angle_sr=2.0 * math.pi * (1.0 - math.cos(radius)),
            clipped=int(plateau[k]) >= CLIPPED_PIXELS and int(plateau[k]) >= 0.1 * n_pixels,
            pixels=n_pixels,
        )
        found.append((float(luminance(rgb)), k, source))
    found.sort(key=lambda item: -item[0])
    if max_sources is not None:
        found = found[:max_sources]
    rank = torch.zeros(count, dtype=torch.int64)
    for place, (_, k, _) in enumerate(found):
        rank[k] = place + 1
    patch = Patch(candidates, rank, colour_cells, height, dtype)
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
    directions = directions.detach().double().cpu().numpy()
    sizes: list[LightSize | None] = [None] * len(directions)
    table = sources.tolist()
    reach = [math.cos(math.radians(max(row[3] / 2.0, 1.0))) for row in table]
    for index, direction in enumerate(directions.tolist()):
        for k, row in enumerate(table):
            if sum(d * c for d, c in zip(direction, row[:3], strict=True)) >= reach[k]:
                sizes[index] = LightSize(row[3], row[4], bool(row[5]), k)
                break
    if all(size is not None for size in sizes):
        return sizes  # type: ignore[return-value]
    pixel_directions, omega = _sketch_grid(*lum.shape)
    weight = lum.double().reshape(-1).numpy() * omega.numpy()
    # Every pixel to its nearest light at once: its share and squared angle, summed per light.
    # (The product by torch, on the threads it is given: NumPy's BLAS takes every core.)
    cosines = (pixel_directions @ torch.from_numpy(directions).T).numpy()
    nearest = cosines.argmax(axis=1)
    cosine = np.take_along_axis(cosines, nearest[:, None], axis=1)[:, 0]
    share = weight * np.maximum(cosine, 0.0)
    squared = np.arccos(np.clip(cosine, -1.0, 1.0)) ** 2
    shares = np.bincount(nearest, share, len(directions))
    moments = np.bincount(nearest, share * squared, len(directions))
    for index, size in enumerate(sizes):
        if size is not None:
            continue
        mean_square = float(moments[index] / max(shares[index], 1e-300))
        radius = min(math.sqrt(2.0 * mean_square), math.pi / 2)
        sizes[index] = LightSize(
            math.degrees(2.0 * radius), 2.0 * math.pi * (1.0 - math.cos(radius)), False, None
        )
    return sizes  # type: ignore[return-value]


@lru_cache(maxsize=4)
def _sketch_grid(height: int, width: int) -> tuple[torch.Tensor, torch.Tensor]:
    """(H W, 3) pixel directions and (H W,) solid angles of an H x W latlong image: made once
    for each size (read only)."""
    directions = equirect_directions(height, width, dtype=torch.float64).view(-1, 3)
    omega = equirect_row_solid_angles(height, width).view(-1, 1).expand(height, width)
    return directions, omega.reshape(-1).contiguous()


@lru_cache(maxsize=4)
def _sketch_grid_by_component(height: int, width: int) -> torch.Tensor:
    """(3, H W): :func:`_sketch_grid`'s pixel directions by component, as ``sizes.c`` reads
    them (read only)."""
    return _sketch_grid(height, width)[0].T.contiguous()


def sketch_sizes(
    directions: torch.Tensor, lum: torch.Tensor, compiled: bool | None = None
) -> list[LightSize]:
    """The paper's mode: :func:`light_sizes` of fitted lights on a panorama's sketch (the
    (h, 2h) luminance of a :class:`PanoramaSketch`), the split's rule applied around each
    light alone (a few thousand pixels a light, not the whole sketch's surroundings).

    Around a light: the surroundings are the median luminance within SURROUNDINGS_DEG of
    it; bright are the pixels within MAX_SOURCE_DEG of it at least SOURCE_CONTRAST times
    that and SOURCE_FLOOR times the mean; a touching group of them (the touching rule of the
    split) that carries MIN_SOURCE_SHARE of the light, is at most MAX_SOURCE_DEG across, and
    that the light points at, is its source (its size as :class:`Source`'s). Any other light
    is as wide as the light it stands for (:func:`sizes_of`).

    ``compiled``: by ``native.sketch_sizes`` (the same rule in C; default: where the kernels
    are built), or in NumPy (this function's body: the definition the C is checked against).
    """
    directions = directions.detach().double().cpu()
    height, width = lum.shape
    pixel_directions, pixel_omega = _sketch_grid(height, width)
    flat = lum.reshape(-1).double().numpy()
    total = float((flat * pixel_omega.numpy()).sum())  # the sketch's light, the rule's unit
    reach_cos = math.cos(math.radians(MAX_SOURCE_DEG))
    near_cos = math.cos(math.radians(SURROUNDINGS_DEG))
    if native.built() if compiled is None else compiled:
        constants = (
            SOURCE_CONTRAST, SOURCE_FLOOR, MIN_SOURCE_SHARE, math.radians(MAX_SOURCE_DEG),
            reach_cos, near_cos,
        )  # fmt: skip
        sizes = native.sketch_sizes(
            torch.from_numpy(flat).view(height, width), _sketch_grid_by_component(height, width),
            pixel_omega[::width], total, directions, constants,
        ).tolist()  # fmt: skip
        return [
            LightSize(angle, solid, bool(clipped), None if source < 0 else int(source))
            for angle, solid, clipped, source in sizes
        ]  # fmt: skip
    # In NumPy: a few hundred pixels a light, where torch's per-operation cost would dominate.
    grid, omega = pixel_directions.numpy(), pixel_omega.numpy()
    rows: list[list[float]] = []
    if total > 0:
        mean = total / (4 * math.pi)
        # To pick pixels by angle (by torch, on the threads it is given: NumPy's BLAS takes
        # every core).
        cosines = (pixel_directions @ directions.T).numpy()
        for index in range(len(directions)):
            # The pixels within MAX_SOURCE_DEG of the light (a few per cent of the sketch),
            # those within SURROUNDINGS_DEG among them: the rest is never looked at.
            reach = np.flatnonzero(cosines[:, index] >= reach_cos)
            values = flat[reach]
            if not bool((values >= SOURCE_FLOOR * mean).any()):
                continue  # nothing near is bright enough to be a source (most broad lights)
            around = values[cosines[reach, index] >= near_cos]
            middle = (len(around) - 1) // 2  # the lower median, as torch's
            level = float(np.partition(around, middle)[middle])
            bright = (values >= SOURCE_CONTRAST * level) & (values >= SOURCE_FLOOR * mean)
            pixel = reach[bright]
            if not len(pixel):
                continue
            group = _components(pixel, height, width)
            count = int(group.max()) + 1
            # Every touching group's statistics at once (the rule of ``Source``).
            share = np.maximum(flat[pixel] - level, 0.0) * omega[pixel]
            shares = np.bincount(group, share, count)
            at = grid[pixel]
            axes = np.stack([np.bincount(group, share * at[:, c], count) for c in range(3)], 1)
            centres = axes / np.maximum(np.linalg.norm(axes, axis=1, keepdims=True), 1e-300)
            cosine = np.clip((at * centres[group]).sum(axis=1), -1.0, 1.0)
            spread = np.arccos(cosine) ** 2 + omega[pixel] / (2 * math.pi)
            spreads = np.bincount(group, share * spread, count)
            radii = np.sqrt(2.0 * spreads / np.maximum(shares, 1e-300))
            keep = (shares >= MIN_SOURCE_SHARE * total) & (
                2.0 * radii <= math.radians(MAX_SOURCE_DEG)
            )
            for k in np.flatnonzero(keep).tolist():
                radius = float(radii[k])
                rows.append([*centres[k].tolist(), math.degrees(2.0 * radius),
                             2.0 * math.pi * (1.0 - math.cos(radius)), 0.0])  # fmt: skip
    table = torch.tensor(rows, dtype=torch.float64).reshape(-1, 6)
    return sizes_of(directions, table, lum)


@lru_cache(maxsize=4)
def _sketch_bins(height: int, width: int) -> tuple:
    """A :class:`PanoramaSketch`'s bins for an H x W panorama, made once per size (read only):
    each pixel row's and column's bin (NumPy int64, and torch int32 for ``native.box_sums``)
    and each bin's pixel count."""
    rows = min(SKETCH_ROWS, height)
    cols = min(2 * rows, width)
    row_bin = np.arange(height) * rows // height
    col_bin = np.arange(width) * cols // width
    counts = np.outer(
        np.bincount(row_bin, minlength=rows), np.bincount(col_bin, minlength=cols)
    ).astype(np.float64)
    return (row_bin, col_bin, counts, torch.from_numpy(row_bin.astype(np.int32)),
            torch.from_numpy(col_bin.astype(np.int32)))  # fmt: skip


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
        (self._row_bin, self._col_bin, self._counts, self._row_bin_tensor,
         self._col_bin_tensor) = _sketch_bins(height, width)  # fmt: skip
        self._sums = np.zeros((3, self.rows, self.cols))
        self._sums_tensor = torch.from_numpy(self._sums)  # the same memory, for native

    def add(self, planes: np.ndarray, row: int, col: int = 0) -> None:
        """Add a block: (3, n, k) float32 planes of rows [row, row + n), columns [col, col + k)."""
        n, k = planes.shape[1:]
        if native.built() and planes.dtype == np.float32:  # in C, in the read's pass
            native.box_sums(
                self._sums_tensor, torch.from_numpy(np.ascontiguousarray(planes)),
                self._row_bin_tensor[row : row + n], self._col_bin_tensor[col : col + k],
            )  # fmt: skip
            return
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
    lights.split = Split(residual, lights.split.sources, lights.patch.labels())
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
    coefficients = ambient_sh(residual_dense)  # at the dense normals in float64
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
