"""True probe radiances from panoramas: step 1 of METHOD.md.

A white Lambertian probe sphere sits at the centre of the panorama. Its radiance at normal n is

    L(n) = sum_j L_j (omega_j / pi) max(0, n . l_j)            (eqs. 1-3, per channel)

over every pixel j, with radiance L_j, unit direction l_j and exact solid angle omega_j
(``frames.equirect_row_solid_angles``). A uniform panorama of radiance c gives L(n) = c.

:func:`probe_radiance_exact` evaluates that sum pixel by pixel. :func:`probe_radiance`, the
default of the pipeline, first integrates the pixels into cells of a coarse equirectangular
grid by area, keeping per cell and channel the flux-weighted direction moment
``m = sum_j L_j omega_j l_j``. Since ``max(0, n . l)`` is linear on each side of the
terminator, ``sum_j L_j omega_j max(0, n . l_j) = max(0, n . m)`` holds exactly for every cell
that the terminator of n does not cross; only the few cells it crosses carry an error. With
the default 64 x 128 cells (2.8 degrees each, as fine as the paper's 5120-face scene sphere)
the result agrees with the exact integral to about 1e-4 (see ``tests/test_ibl.py``).

The moments are sums over pixels, so they can be gathered a block of rows at a time
(:class:`MomentAccumulator`, fed by ``io.PanoramaReader.blocks``): a panorama of any size is
reduced in bounded memory, to the same moments as the whole image in one piece
(:func:`direction_moments`). :func:`probe_radiance_from_moments` takes it from there.

How the moments are taken: the direction separates into a row factor and a column factor,
``l = (sin(theta) sin(phi), cos(theta), -sin(theta) cos(phi))``, so each cell row's pixel rows
are first summed with the weights ``omega sin(theta)`` and ``omega cos(theta)`` (one matrix
product reads every pixel once), then each cell's columns with ``sin(phi)``, 1 and
``-cos(phi)``. From the moments, the cells wholly lit for a normal form runs along the grid,
summed from prefix sums; the crossed ones are gathered, dotted and clamped: both are sparse
products whose pattern depends only on the grid and the normals, built once and cached.
Where the compiled library is built (``native.built``: never compiled from here, as this runs
in the reader processes), both steps run in C (``native/probe.c``) instead: the moments of a
float32 block in one pass over its pixels, and the probe radiance normal by normal from the
float64 sums as kept (no copy), where a normal whose exact antipode is also asked for costs
one dot product, ``L(-n) = L(n) - n . M / pi`` (M the sum of the moments; cell by cell
``max(0, x) - max(0, -x) = x``), wherever their terminator splits mirror each other.

Other layouts (angular maps, mirror balls, cube crosses and strips, ``projections``) have no
row structure to exploit: :class:`LayoutMomentAccumulator` takes each pixel's direction and
exact solid angle from ``projections.pixel_geometry`` (a block of rows at a time, so memory
stays bounded as for latlong) and adds its moment ``L omega l`` to the cell of a 64 x 128
equirectangular grid of the sphere that holds its direction. Every cell's moment is then a sum
of pixels whose directions lie inside the cell, so the same terminator split, run on that grid,
is exact wherever the terminator misses a cell, and the result agrees with the pixel-by-pixel
sum (:func:`probe_radiance_exact` with ``projection=``) as closely as for latlong.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
import torch

from lightfit_torch import native
from lightfit_torch.frames import equirect_directions, equirect_row_solid_angles
from lightfit_torch.io.layouts import check_shape, pixel_geometry
from lightfit_torch.native import kernels

__all__ = [
    "DEFAULT_CELLS",
    "LayoutMomentAccumulator",
    "MomentAccumulator",
    "MomentSums",
    "moment_accumulator",
    "direction_moments",
    "probe_radiance",
    "probe_radiance_exact",
    "probe_radiance_from_moments",
]

# (rows, columns) of the integration grid; at most the panorama's own size is used.
DEFAULT_CELLS = (64, 128)

# Pixels of another layout whose moments are binned at once (bounds the (pixels, 3c, 3xyz)
# float64 terms to about 20 MB a panorama).
_BIN_PIXELS = 1 << 18
# Panoramas whose moments go through the sparse products at once (bounds the intermediates).
_BATCH_CHUNK = 64
# Normals whose terminator is traced at once (bounds the (normals, rows, cols) samples).
_NORMALS_CHUNK = 16
# Probe operators kept, keyed by size, grid, normals, dtype and device.
_OPERATOR_CACHE_SIZE = 16


def _grid_shape(height: int, width: int, cells: tuple[int, int]) -> tuple[int, int]:
    """(rows, columns) of the cell grid used for a height x width panorama."""
    return min(cells[0], height), min(cells[1], width)


@dataclass(frozen=True)
class _Grid:
    """Which cell each pixel row and column falls in, and their moment weights (float64).

    Pixels fall in the cell that holds their centre: ``cell = floor(i * cells / n)``.
    """

    row_cell: np.ndarray  # (H,) int64
    col_cell: np.ndarray  # (W,) int64
    row_weights: torch.Tensor  # (2, H): omega sin(theta), omega cos(theta)
    col_weights: torch.Tensor  # (W, 3xyz): sin(phi), 0, -cos(phi)
    rows_per_cell: int | None  # H / rows when it divides, else None
    cols_per_cell: int | None
    plan: kernels.MomentPlan  # the same, for native.kernels.add_moments


@lru_cache(maxsize=16)
def _grid(height: int, width: int, grid: tuple[int, int]) -> _Grid:
    rows, cols = grid
    theta = (torch.arange(height, dtype=torch.float64) + 0.5) * (math.pi / height)
    phi = ((torch.arange(width, dtype=torch.float64) + 0.5) / width - 0.5) * (2.0 * math.pi)
    omega = equirect_row_solid_angles(height, width)
    row_cell = np.arange(height, dtype=np.int64) * rows // height
    col_cell = np.arange(width, dtype=np.int64) * cols // width
    row_weights = torch.stack((omega * torch.sin(theta), omega * torch.cos(theta)))
    col_weights = torch.stack((torch.sin(phi), torch.zeros_like(phi), -torch.cos(phi)), -1)
    return _Grid(
        row_cell=row_cell,
        col_cell=col_cell,
        row_weights=row_weights,
        col_weights=col_weights,
        rows_per_cell=height // rows if height % rows == 0 else None,
        cols_per_cell=width // cols if width % cols == 0 else None,
        plan=kernels.moment_plan(
            grid,
            row_weights,
            torch.from_numpy(row_cell),
            col_weights[:, ::2].T,
            torch.from_numpy(col_cell),
        ),
    )


@lru_cache(maxsize=64)
def _weights(
    height: int, width: int, grid: tuple[int, int], dtype: torch.dtype
) -> tuple[torch.Tensor, torch.Tensor]:
    """The row weights (2, H) and column weights (W, 3xyz) of ``_Grid`` in ``dtype``."""
    geometry = _grid(height, width, grid)
    return geometry.row_weights.to(dtype), geometry.col_weights.to(dtype)


def _block(
    planes: torch.Tensor | np.ndarray, row: int, col: int, width: int, height: int, what: str
) -> tuple[torch.Tensor, list[int], int, int]:
    """A block of channel planes (..., 3, n, k) for an accumulator's ``add``, checked to fit
    at (row, col) in a ``width`` x ``height`` ``what``: the tensor, its batch shape, n and k."""
    planes = torch.as_tensor(planes)
    if planes.dim() < 3 or planes.shape[-3] != 3:
        raise ValueError(f"expected planes of shape (..., 3, n, k), got {tuple(planes.shape)}")
    *batch, _, n, k = planes.shape
    if row < 0 or col < 0 or row + n > height or col + k > width:
        raise ValueError(
            f"a block of {k}x{n} pixels at row {row}, column {col} does not fit in a "
            f"{width}x{height} {what}"
        )
    return planes, batch, n, k


class MomentSums:
    """The accumulator core: cell moments of images gathered from blocks of their pixels.

    Every accumulator checks a block the same way, keeps its sums in float64 from the first
    block on, and turns them into probe radiances the same way (from the float64 sums); what
    differs is how a block's pixels reach their cells (:meth:`_accumulate`) and how the sums
    are laid out (:meth:`_float64_moments`).

    Args:
        height, width: size of the image(s) in pixels.
        grid: (rows, columns) of the cell grid the moments are kept on.
        probe_size: the (height, width) :func:`probe_radiance_from_moments` takes the moments
            with: the panorama's own for latlong, the grid's for the other layouts.
    """

    # What an image is called in the messages of :meth:`add`.
    image = "image"

    def __init__(
        self, height: int, width: int, grid: tuple[int, int], probe_size: tuple[int, int]
    ) -> None:
        self.height, self.width = height, width
        self.grid = (int(grid[0]), int(grid[1]))
        self._probe_size = probe_size
        self._sums: torch.Tensor | None = None  # float64, laid out by the subclass
        self._dtype = torch.float32

    def add(self, planes: torch.Tensor | np.ndarray, row: int, col: int = 0) -> None:
        """Add the moments of a block of pixels.

        Args:
            planes: (..., 3, n, k) channel planes (R, G, B) of linear radiance, float32 or
                float64, of the pixels in rows [row, row + n) and columns [col, col + k);
                any leading dimensions are a batch of images. Not checked: finite, >= 0.
            row, col: where the block's first pixel sits (row 0 is the top, column 0 left).
        """
        planes, batch, n, k = _block(planes, row, col, self.width, self.height, self.image)
        if self._sums is None:
            self._sums = self._zeros(planes, batch)
            self._dtype = planes.dtype
        if n and k:
            self._accumulate(planes, row, col)

    def _zeros(self, planes: torch.Tensor, batch: list[int]) -> torch.Tensor:
        raise NotImplementedError

    def _accumulate(self, planes: torch.Tensor, row: int, col: int) -> None:
        raise NotImplementedError

    def _float64_moments(self) -> torch.Tensor:
        """(..., C, 3c, 3xyz) float64 view of the sums, laid out as :meth:`moments`."""
        raise NotImplementedError

    def moments(self) -> torch.Tensor:
        """(..., C, 3, 3) moments so far, C = rows * columns of the grid, in the dtype of the
        blocks: ``[..., cell, channel] = sum_j L_j omega_j l_j`` over the pixels added, a
        vector in the world frame (a copy)."""
        return self._float64_moments().to(self._dtype, copy=True)

    def probe_radiance(self, *normals: torch.Tensor) -> torch.Tensor | tuple[torch.Tensor, ...]:
        """(..., P, 3) probe radiance of the pixels added, in the dtype of the blocks, for
        (P, 3) unit normals; given several sets of normals, a tuple, one each.

        From the float64 sums, all sets at once (one operator for their union, cached).
        """
        height, width = self._probe_size
        radiance = _radiance_of(
            self._float64_moments(), height, width, torch.cat(normals), self.grid
        ).to(self._dtype)
        out = radiance.split([len(n) for n in normals], dim=-2)
        return out[0] if len(out) == 1 else out

    def _checked_sums(self) -> torch.Tensor:
        if self._sums is None:
            raise ValueError("no pixels were added")
        return self._sums


class MomentAccumulator(MomentSums):
    """Cell moments of equirectangular panoramas, gathered from blocks of their pixels.

    The moments of the whole are those of :func:`direction_moments`, up to float rounding;
    they are summed in float64. Float32 blocks on the CPU go through ``probe.c`` where the
    library is built (one pass over the pixels), others through torch products.

    Args:
        height, width: size of the panorama(s) in pixels (equirectangular).
        cells: (rows, columns) of the grid; clipped to (H, W).
    """

    image = "panorama"

    def __init__(self, height: int, width: int, cells: tuple[int, int] = DEFAULT_CELLS) -> None:
        if height < 1 or width < 1:
            raise ValueError(f"expected a panorama of at least 1 x 1 pixels, got {width}x{height}")
        grid = _grid_shape(height, width, cells)
        super().__init__(height, width, grid, (height, width))
        self._geometry = _grid(height, width, self.grid)

    def _zeros(self, planes: torch.Tensor, batch: list[int]) -> torch.Tensor:
        # The layout native.probe reads in place: (cell, xyz) rows, the channels in three of
        # four lanes.
        return planes.new_zeros(*batch, self.grid[0] * self.grid[1], 3, 4, dtype=torch.float64)

    def _accumulate(self, planes: torch.Tensor, row: int, col: int) -> None:
        *batch, _, n, k = planes.shape
        dtype = planes.dtype
        if dtype == torch.float32 and planes.device.type == "cpu" and native.built():
            sums = self._sums.view(-1, *self._sums.shape[-3:])
            planes = planes.reshape(-1, 3, n, k).contiguous()
            kernels.add_moments(sums, planes, self._geometry.plan, row, col)
            return
        geometry = self._geometry
        row_weights, sin_weights = (
            weights.to(planes.device)
            for weights in _weights(self.height, self.width, self.grid, dtype)
        )
        row_cells = geometry.row_cell[row : row + n]
        first_row, last_row = int(row_cells[0]), int(row_cells[-1]) + 1
        per_row = geometry.rows_per_cell
        if per_row is not None and row % per_row == 0 and n % per_row == 0:
            # Every cell row whole: one product sums each cell row's pixel rows.
            weights = row_weights[:, row : row + n].reshape(2, -1, per_row).transpose(0, 1)
            blocks = planes.reshape(*batch, 3, n // per_row, per_row, k)
            reduced = torch.matmul(weights, blocks)  # (..., 3c, cell rows, 2, k)
        else:
            starts = np.flatnonzero(np.diff(row_cells, prepend=-1))
            ends = np.append(starts[1:], n)
            reduced = planes.new_empty(*batch, 3, last_row - first_row, 2, k)
            for i, (start, end) in enumerate(zip(starts.tolist(), ends.tolist(), strict=True)):
                weights = row_weights[:, row + start : row + end]
                reduced[..., i, :, :] = torch.matmul(weights, planes[..., start:end, :])
        sums, first_col, last_col = self._column_sums(reduced, col, sin_weights)
        lead = len(batch)
        sums = sums.view(last_col - first_col, *batch, 3, last_row - first_row, 3)
        cells = self._sums.view(*batch, *self.grid, 3, 4)
        target = cells[..., first_row:last_row, first_col:last_col, :, :3]
        target += sums.permute(*range(1, lead + 1), lead + 2, 0, lead + 3, lead + 1)

    def _column_sums(
        self, reduced: torch.Tensor, col: int, sin_weights: torch.Tensor
    ) -> tuple[torch.Tensor, int, int]:
        """Sum row-reduced pixels over each cell's columns: x and z from the sine-weighted
        row sums times sin(phi) and -cos(phi), y from the cosine-weighted ones.

        Args:
            reduced: (..., 3c, cell rows, 2, k) row sums weighted by omega sin(theta) and
                omega cos(theta), of columns [col, col + k).
            sin_weights: (W, 3xyz) (sin(phi), 0, -cos(phi)) of every column.

        Returns:
            (cell cols, m, 3xyz) sums, m = (..., 3c, cell rows) flattened; the first and
            last + 1 cell column they fill.
        """
        k = reduced.shape[-1]
        halves = reduced.reshape(-1, 2, k)
        sin_rows, cos_rows = halves[:, 0], halves[:, 1]  # (m, k) each
        col_cells = self._geometry.col_cell[col : col + k]
        first_col, last_col = int(col_cells[0]), int(col_cells[-1]) + 1
        sin_weights = sin_weights[col : col + k]
        per_col = self._geometry.cols_per_cell
        if per_col is not None and col % per_col == 0 and k % per_col == 0:
            # One small product per cell column; the plain sums by a matrix-vector product.
            n_cols = k // per_col
            sines = sin_rows.view(-1, n_cols, per_col).transpose(0, 1)
            sums = torch.bmm(sines, sin_weights.view(n_cols, per_col, 3))
            sums[:, :, 1] += (cos_rows.view(-1, n_cols, per_col) @ cos_rows.new_ones(per_col)).T
            return sums, first_col, last_col
        terms = sin_rows.unsqueeze(-1) * sin_weights
        terms[:, :, 1] += cos_rows
        sums = terms.new_zeros(last_col - first_col, len(terms), 3)
        index = torch.from_numpy(col_cells - first_col).to(terms.device)
        return sums.index_add_(0, index, terms.transpose(0, 1)), first_col, last_col

    def _float64_moments(self) -> torch.Tensor:
        return self._checked_sums()[..., :3].transpose(-1, -2)


class LayoutMomentAccumulator(MomentSums):
    """Cell moments of images in any layout of ``io.layouts``, gathered from blocks of pixels.

    Each pixel's moment ``L omega l`` (exact solid angle, direction of its centre) goes to the
    cell of a ``cells`` equirectangular grid of the sphere that holds its direction; pixels
    of solid angle 0 (outside a disc, the empty cells of a cross) are skipped. Summed in
    float64. The moments are laid out as those of :class:`MomentAccumulator` for a
    ``cells[0]`` x ``cells[1]`` panorama, so :func:`probe_radiance_from_moments` takes them
    with that size (:meth:`probe_radiance` does).

    Args:
        height, width: size of the image(s) in pixels; the shape must fit ``projection``.
        projection: one of ``io.layouts.PROJECTIONS``.
        cells: (rows, columns) of the grid on the sphere.
    """

    def __init__(
        self, height: int, width: int, projection: str, cells: tuple[int, int] = DEFAULT_CELLS
    ) -> None:
        check_shape(projection, height, width)
        grid = (int(cells[0]), int(cells[1]))
        super().__init__(height, width, grid, grid)
        self.projection = projection

    def _zeros(self, planes: torch.Tensor, batch: list[int]) -> torch.Tensor:
        n_cells = self.grid[0] * self.grid[1]
        return planes.new_zeros(n_cells, *batch, 3, 3, dtype=torch.float64)

    def _accumulate(self, planes: torch.Tensor, row: int, col: int) -> None:
        n, k = planes.shape[-2:]
        pixel, cell, weighted = _binning(
            self.projection, self.height, self.width, self.grid, row, n, col, k
        )
        values = planes.reshape(-1, n * k)  # (batch * 3c, n k)
        pixel, cell = pixel.to(values.device), cell.to(values.device)
        weighted = weighted.to(device=values.device, dtype=values.dtype)
        sums = self._sums.view(len(self._sums), -1, 3)
        for start in range(0, len(cell), _BIN_PIXELS):
            stop = start + _BIN_PIXELS
            chunk = values[:, pixel[start:stop]].T  # (m, batch * 3c)
            terms = chunk.unsqueeze(-1) * weighted[start:stop].unsqueeze(1)
            sums.index_add_(0, cell[start:stop], terms.double())

    def _float64_moments(self) -> torch.Tensor:
        sums = self._checked_sums()
        lead = sums.dim() - 3
        return sums.permute(*range(1, 1 + lead), 0, lead + 1, lead + 2)


def moment_accumulator(
    height: int, width: int, projection: str = "latlong", cells: tuple[int, int] = DEFAULT_CELLS
) -> MomentSums:
    """The accumulator for an image of ``projection``: by rows for latlong, by pixel otherwise."""
    if projection == "latlong":
        return MomentAccumulator(height, width, cells)
    return LayoutMomentAccumulator(height, width, projection, cells)


@lru_cache(maxsize=4)
def _binning(
    projection: str,
    height: int,
    width: int,
    grid: tuple[int, int],
    row: int,
    rows: int,
    col: int,
    cols: int,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Where the pixels of a block go: kept once per block shape, as files share sizes.

    Returns:
        pixel (m,) int32 indices (row-major in the block) of the pixels of solid angle > 0,
        cell (m,) int32 their cells, weighted (m, 3xyz) float32 ``omega l`` (the precision
        of the latlong path's weights; 20 bytes a pixel kept).
    """
    directions, omega = pixel_geometry(projection, height, width, row, rows, col, cols)
    pixel = torch.nonzero(omega.reshape(-1) > 0).view(-1)
    directions = directions.reshape(-1, 3)[pixel]
    weighted = omega.reshape(-1)[pixel].unsqueeze(-1) * directions
    return pixel.int(), _cell_of(directions, grid).int(), weighted.float()


def _cell_of(directions: torch.Tensor, grid: tuple[int, int]) -> torch.Tensor:
    """(m,) row-major index of the equirectangular cell holding each (m, 3) unit direction."""
    rows, cols = grid
    theta = torch.atan2(torch.hypot(directions[:, 0], directions[:, 2]), directions[:, 1])
    phi = torch.atan2(directions[:, 0], -directions[:, 2])
    row = (theta * (rows / math.pi)).floor().clamp(0, rows - 1).long()
    col = ((phi / (2.0 * math.pi) + 0.5) * cols).floor().clamp(0, cols - 1).long()
    return row * cols + col


def _radiance_of(
    moments: torch.Tensor, height: int, width: int, normals: torch.Tensor, grid: tuple[int, int]
) -> torch.Tensor:
    """:func:`probe_radiance_from_moments` for checked (..., C, 3, 3) moments with any leading
    dimensions, on the clipped ``grid``: (..., P, 3) float64."""
    *batch, n_cells, _, _ = moments.shape
    flat = moments.reshape(-1, n_cells, 3, 3)
    operator = _probe_operator(height, width, grid, normals, flat.dtype, flat.device)
    chunks = [operator(flat[i : i + _BATCH_CHUNK]) for i in range(0, len(flat), _BATCH_CHUNK)]
    radiance = chunks[0] if len(chunks) == 1 else torch.cat(chunks)
    return radiance.reshape(*batch, *radiance.shape[1:])


def direction_moments(
    panoramas: torch.Tensor, cells: tuple[int, int] = DEFAULT_CELLS
) -> torch.Tensor:
    """Flux-weighted direction moments of the panorama, integrated into a grid of cells by area.

    Args:
        panoramas: (B, H, W, 3) linear radiance, equirectangular, world frame of ``frames``.
        cells: (rows, columns) of the grid; clipped to (H, W). Pixels fall into the cell
            that holds their centre, so any H and W work (a grid that divides H and W is
            fastest: each cell is then a plain block of pixels).

    Returns:
        (B, C, 3, 3) for C = rows * columns cells, row-major:
        ``[b, cell, channel] = sum_j L_j omega_j l_j``, a vector in the world frame whose
        length is at most the cell's flux in that channel.
    """
    _, h, w, _ = panoramas.shape
    accumulator = MomentAccumulator(h, w, cells)
    accumulator.add(panoramas.permute(0, 3, 1, 2), row=0)
    return accumulator.moments()


def probe_radiance_from_moments(
    moments: torch.Tensor,
    height: int,
    width: int,
    normals: torch.Tensor,
    cells: tuple[int, int] = DEFAULT_CELLS,
) -> torch.Tensor:
    """True IBL radiance of the white Lambertian probe from the cell moments of panoramas.

    Per normal n: ``sum over cells of max(0, n . m) / pi``, the cells wholly lit by n summed
    before the product (exact), the cells its terminator crosses clamped one by one.

    Args:
        moments: (B, C, 3, 3) cell moments (:func:`direction_moments`,
            :class:`MomentAccumulator`) of height x width panoramas on the grid ``cells``.
        height, width: the panoramas' size in pixels.
        normals: (P, 3) unit probe normals, world frame (e.g. ``frames.probe_normals(320)``).
        cells: the grid the moments were taken on (clipped to (H, W), as there).

    Returns:
        (B, P, 3) RGB probe radiance in the dtype of ``moments``.
    """
    grid = _grid_shape(height, width, cells)
    n_cells = grid[0] * grid[1]
    if moments.dim() != 4 or moments.shape[1:] != (n_cells, 3, 3):
        raise ValueError(
            f"expected moments of shape (B, {n_cells}, 3, 3) for a {width}x{height} panorama "
            f"on {grid[0]} x {grid[1]} cells, got {tuple(moments.shape)}"
        )
    if normals.dim() != 2 or normals.shape[1] != 3:
        raise ValueError(f"expected normals of shape (P, 3), got {tuple(normals.shape)}")
    return _radiance_of(moments, height, width, normals, grid).to(moments.dtype)


def probe_radiance(
    panoramas: torch.Tensor,
    normals: torch.Tensor,
    cells: tuple[int, int] = DEFAULT_CELLS,
    projection: str = "latlong",
) -> torch.Tensor:
    """True IBL radiance of the white Lambertian probe (step 1 of METHOD.md), by cell moments.

    Args:
        panoramas: (B, H, W, 3) linear radiance, world frame; equirectangular (W = 2H) or
            the layout ``projection`` names.
        normals: (P, 3) unit probe normals, world frame (e.g. ``frames.probe_normals(320)``).
        cells: integration grid (rows, columns); for latlong ``(H, W)`` makes it the exact
            pixel sum; for other layouts, the grid on the sphere the pixels are binned into.
        projection: the layout of the images (``projections.PROJECTIONS``; not ``auto``).

    Returns:
        (B, P, 3) RGB probe radiance; a uniform panorama of radiance c gives c everywhere.
    """
    _, h, w, _ = panoramas.shape
    if projection != "latlong":
        accumulator: MomentSums = LayoutMomentAccumulator(h, w, projection, cells)
    else:
        accumulator = MomentAccumulator(h, w, cells)
    accumulator.add(panoramas.permute(0, 3, 1, 2), row=0)
    return accumulator.probe_radiance(normals)


class _ProbeOperator:
    """Moments -> probe radiance for one grid and set of normals: two sparse products.

    Lit part: the cells wholly lit for normal p form runs in the row-major cell order, so
    their moments sum to differences of prefix sums: a (P, (C + 1) * 3) matrix holding
    -n_p at each run's first cell and +n_p after its last one, times the prefix sums
    ((C + 1) * 3xyz, channels) in float64. Crossed part: a (K, C * 3) matrix holding n_p at
    the K (normal, crossed cell) pairs gives every pair's n . m; clamped, a (P, K) matrix of
    ones sums them per normal.

    :meth:`torch_product` is that definition. On the CPU, where the compiled library is built,
    :meth:`native_product` (``native.probe``: the same sums as loops, all in float64, the
    mirrored antipodes from their partners) is used instead, about three times faster
    (``bench/prepare_time.py``); ``tests/test_ibl.py`` checks the two against each other.
    """

    def __init__(self, lit: torch.Tensor, crossed: torch.Tensor, normals: torch.Tensor) -> None:
        n_normals, n_cells = lit.shape
        normals64 = normals.double().cpu()
        # +1 where a run of lit cells starts, -1 just after it ends (prefix index).
        padding = torch.zeros(n_normals, 1, dtype=torch.int8)
        edges = torch.diff(torch.cat((padding, lit.to(torch.int8), padding), dim=1), dim=1)
        normal, prefix = torch.nonzero(edges, as_tuple=True)
        values = -edges[normal, prefix].double().unsqueeze(-1) * normals64[normal]
        self.lit = _csr(normal, prefix, values, (n_normals, (n_cells + 1) * 3))
        normal, cell = torch.nonzero(crossed, as_tuple=True)
        self.crossed = _csr(
            torch.arange(len(cell)), cell, normals64[normal], (len(cell), n_cells * 3)
        )
        ones = torch.ones(len(cell), 1, dtype=torch.float64)
        self.gather = _csr(normal, torch.arange(len(cell)), ones, (n_normals, len(cell)))
        # For native.probe, by cell boundary (prefix index) then normal: p where a run of
        # normal p ends (+n_p), -1 - p where one starts (-n_p); the crossed normals by cell.
        # (The entries of the row-major nonzeros, reordered: nonzero of a transposed view
        # took ten times as long, a third of a reader's first file.)
        prefix, normal = _by_column(*torch.nonzero(edges, as_tuple=True), n_normals)
        signed = torch.where(edges[normal, prefix] < 0, normal, -1 - normal)
        cell, crossing = _by_column(*torch.nonzero(crossed, as_tuple=True), n_normals)
        self.plan = native.probe_plan(
            n_cells, normals64, _starts(prefix, n_cells + 1), signed, _starts(cell, n_cells),
            crossing, _antipodes(normals64, lit, crossed),
        )  # fmt: skip

    def to(self, dtype: torch.dtype, device: torch.device) -> _ProbeOperator:
        self.lit = self.lit.to(device)
        self.crossed = self.crossed.to(device=device, dtype=dtype)
        self.gather = self.gather.to(device=device, dtype=dtype)
        return self

    def __call__(self, moments: torch.Tensor) -> torch.Tensor:
        """(B, C, 3c, 3xyz) moments -> (B, P, 3) probe radiance (float64)."""
        if moments.device.type == "cpu" and native.built():
            return self.native_product(moments)
        return self.torch_product(moments)

    def native_product(self, moments: torch.Tensor) -> torch.Tensor:
        """:meth:`torch_product` by the compiled loops (CPU, float64)."""
        return native.probe(moments, self.plan)

    def torch_product(self, moments: torch.Tensor) -> torch.Tensor:
        """(B, C, 3c, 3xyz) moments -> (B, P, 3) probe radiance (float64): the definition."""
        batch, n_cells = moments.shape[:2]
        # Rows (cell, xyz), columns (panorama, channel): a view of MomentAccumulator.moments.
        columns = moments.permute(1, 3, 0, 2).reshape(n_cells * 3, batch * 3)
        prefix = columns.new_empty((n_cells + 1) * 3, batch * 3, dtype=torch.float64)
        prefix[:3] = 0.0
        torch.cumsum(
            columns.view(n_cells, 3, -1),
            dim=0,
            dtype=torch.float64,
            out=prefix[3:].view(n_cells, 3, -1),
        )
        radiance = _sparse_product(self.lit, prefix)
        crossed = torch.relu_(_sparse_product(self.crossed, columns.to(self.crossed.dtype)))
        radiance += _sparse_product(self.gather, crossed)
        return (radiance / math.pi).view(-1, batch, 3).transpose(0, 1)


def _by_column(row: torch.Tensor, column: torch.Tensor, rows: int) -> tuple[torch.Tensor, ...]:
    """The (row, column) entries of a row-major nonzero as (column, row), in column-major
    order: ``torch.nonzero(matrix.T)``'s result."""
    order = torch.argsort(column * rows + row)
    return column[order], row[order]


def _antipodes(normals: torch.Tensor, lit: torch.Tensor, crossed: torch.Tensor) -> torch.Tensor:
    """(P,) for ``native.probe_plan``: for the second normal of each pair that are exact
    negations of each other with mirrored terminator splits (the same crossed cells, the lit
    cells of one the others of the other), the index of the first; -1 elsewhere.

    Args:
        normals: (P, 3) float64; lit, crossed: (P, C) bool, as from :func:`terminator_split`.
    """
    first: dict[tuple[float, ...], int] = {}
    pairs = []
    for p, normal in enumerate(normals.tolist()):
        q = first.get(tuple(-x for x in normal))
        if q is None:
            first.setdefault(tuple(normal), p)
        else:
            pairs.append((q, p))
    antipodes = torch.full((len(normals),), -1, dtype=torch.int64)
    if pairs:
        source, mirror = torch.tensor(pairs).T
        mirrored = (crossed[mirror] == crossed[source]).all(-1)
        mirrored &= (lit[mirror] == ~(lit[source] | crossed[source])).all(-1)
        antipodes[mirror[mirrored]] = source[mirrored]
    return antipodes


def _starts(rows: torch.Tensor, n_rows: int) -> torch.Tensor:
    """(n_rows + 1,) int32 offsets of each row's entries, for sorted row indices ``rows``."""
    starts = torch.zeros(n_rows + 1, dtype=torch.int32)
    torch.cumsum(torch.bincount(rows, minlength=n_rows), dim=0, out=starts[1:])
    return starts


def _sparse_product(sparse: torch.Tensor, dense: torch.Tensor) -> torch.Tensor:
    """``sparse @ dense`` written straight into a new tensor (a third faster than ``@``)."""
    out = dense.new_empty(sparse.shape[0], dense.shape[1])
    return torch.addmm(out, sparse, dense, beta=0, out=out)


def _csr(
    rows: torch.Tensor, first_col: torch.Tensor, values: torch.Tensor, shape: tuple[int, int]
) -> torch.Tensor:
    """A CSR matrix with ``values[i, x]`` at (rows[i], first_col[i] * width + x).

    ``rows`` must be sorted and the columns ascending within a row (nonzero's order does it).
    """
    width = values.shape[1]
    cols = (first_col.unsqueeze(-1) * width + torch.arange(width)).reshape(-1)
    counts = torch.bincount(rows, minlength=shape[0]) * width
    crow = torch.zeros(shape[0] + 1, dtype=torch.int64)
    torch.cumsum(counts, dim=0, out=crow[1:])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # "sparse CSR support is in beta"
        # int32 indices: with int64 ones, every product would convert them first.
        return torch.sparse_csr_tensor(
            crow.int(), cols.int(), values.reshape(-1), shape, check_invariants=False
        )


# By size, grid, dtype, device and number of normals: the normals (float64) and their operator
# (compared rather than hashed: hashing 4k normals took a tenth of a file's probe step).
_OPERATOR_CACHE: dict[tuple, list[tuple[torch.Tensor, _ProbeOperator]]] = {}


def _probe_operator(
    h: int,
    w: int,
    grid: tuple[int, int],
    normals: torch.Tensor,
    dtype: torch.dtype,
    device: torch.device,
) -> _ProbeOperator:
    normals = normals.detach().to(torch.device("cpu"), torch.float64)
    key = (h, w, grid, dtype, device, len(normals))
    for known, operator in _OPERATOR_CACHE.get(key, ()):
        if torch.equal(known, normals):
            return operator
    if sum(map(len, _OPERATOR_CACHE.values())) >= _OPERATOR_CACHE_SIZE:
        _OPERATOR_CACHE.clear()
    lit, crossed = terminator_split(h, w, grid, normals)
    operator = _ProbeOperator(lit, crossed, normals).to(dtype, device)
    _OPERATOR_CACHE.setdefault(key, []).append((normals.clone(), operator))
    return operator


def terminator_split(
    h: int, w: int, grid: tuple[int, int], normals: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Which cells lie wholly on the lit side of each normal, and which its terminator crosses.

    Each cell is sampled on a 5 x 5 grid over its extent, edges included; a cell whose samples
    all face the normal is lit, one whose samples all face away is dark, any other crossed.
    Since ``n . l = sin(theta) a(phi) + n_y cos(theta)`` with ``a = n_x sin(phi) - n_z cos(phi)``
    and sin(theta) >= 0, a cell's smallest (largest) sample on each sampled latitude is the one
    with the cell's smallest (largest) a: only those are evaluated.

    Returns:
        lit (P, C) bool and crossed (P, C) bool, cells in row-major order.
    """
    rows, cols = grid

    def extents(n: int, n_cells: int) -> torch.Tensor:
        cell = torch.div(torch.arange(n) * n_cells, n, rounding_mode="floor")
        first = torch.searchsorted(cell, torch.arange(n_cells))
        last = torch.searchsorted(cell, torch.arange(n_cells), right=True)
        samples = torch.linspace(0.0, 1.0, 5, dtype=torch.float64)
        return (first.double()[:, None] + (last - first).double()[:, None] * samples) / n

    theta = math.pi * extents(h, rows)
    phi = 2.0 * math.pi * (extents(w, cols) - 0.5)
    sin_phi, cos_phi = torch.sin(phi), torch.cos(phi)
    normals64 = normals.detach().double().cpu()
    lit, crossed = [], []
    for chunk in normals64.split(_NORMALS_CHUNK):
        horizontal = chunk[:, 0, None, None] * sin_phi - chunk[:, 2, None, None] * cos_phi
        low, high = horizontal.amin(-1)[:, None, :], horizontal.amax(-1)[:, None, :]
        lowest = highest = None
        for sample in range(theta.shape[1]):  # running extremes over the sampled latitudes
            sin_theta = torch.sin(theta[:, sample, None])  # (rows, 1)
            vertical = chunk[:, 1, None, None] * torch.cos(theta[:, sample, None])
            at_low, at_high = sin_theta * low + vertical, sin_theta * high + vertical
            lowest = at_low if lowest is None else torch.minimum(lowest, at_low, out=lowest)
            highest = at_high if highest is None else torch.maximum(highest, at_high, out=highest)
        lit.append((lowest > 0).reshape(len(chunk), -1))
        crossed.append(((lowest <= 0) & (highest > 0)).reshape(len(chunk), -1))
    return torch.cat(lit), torch.cat(crossed)


def probe_radiance_exact(
    panoramas: torch.Tensor,
    normals: torch.Tensor,
    chunk_pixels: int = 32768,
    projection: str = "latlong",
) -> torch.Tensor:
    """The exact pixel-level probe radiance: every pixel is a light with its own solid angle.

    Slow (H * W * P work per panorama); the reference that scores fits and checks
    :func:`probe_radiance`. Accumulates in float64.

    Args:
        panoramas: (B, H, W, 3) linear radiance, world frame; equirectangular or the layout
            ``projection`` names (``projections.PROJECTIONS``).
        normals: (P, 3) unit normals, world frame.

    Returns:
        (B, P, 3) RGB probe radiance, in the dtype of ``panoramas``.
    """
    batch, h, w, _ = panoramas.shape
    if projection == "latlong":
        directions = equirect_directions(h, w, dtype=torch.float64, device=panoramas.device)
        omega = equirect_row_solid_angles(h, w, device=panoramas.device).view(h, 1)
    else:
        directions, omega = (x.to(panoramas.device) for x in pixel_geometry(projection, h, w))
    flux = (panoramas.double() * omega.view(1, h, -1, 1) / math.pi).reshape(batch, h * w, 3)
    directions = directions.reshape(h * w, 3)
    normals64 = normals.double()
    total = torch.zeros(batch, normals.shape[0], 3, dtype=torch.float64, device=panoramas.device)
    for start in range(0, h * w, chunk_pixels):
        cosines = torch.relu(normals64 @ directions[start : start + chunk_pixels].T)  # (P, n)
        total += cosines @ flux[:, start : start + chunk_pixels]
    return total.to(panoramas.dtype)
