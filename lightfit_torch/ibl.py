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
"""

from __future__ import annotations

import math

import torch

from lightfit_torch.frames import equirect_directions, equirect_row_solid_angles, uv_to_direction

__all__ = ["DEFAULT_CELLS", "direction_moments", "probe_radiance", "probe_radiance_exact"]

# (rows, columns) of the integration grid; at most the panorama's own size is used.
DEFAULT_CELLS = (64, 128)


def _cell_weights(n: int, n_cells: int, values: torch.Tensor) -> torch.Tensor:
    """(n_cells, n, K): values (n, K) of each pixel placed in the cell holding its centre."""
    cell = torch.div(torch.arange(n, device=values.device) * n_cells, n, rounding_mode="floor")
    onehot = cell.unsqueeze(0) == torch.arange(n_cells, device=values.device).unsqueeze(1)
    return onehot.to(values.dtype).unsqueeze(-1) * values.unsqueeze(0)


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
        (B, C, 3, 3) for C = rows * columns cells:
        ``[b, cell, channel] = sum_j L_j omega_j l_j``, a vector in the world frame whose
        length is at most the cell's flux in that channel.
    """
    batch, h, w, _ = panoramas.shape
    rows, cols = min(cells[0], h), min(cells[1], w)
    device, dtype = panoramas.device, panoramas.dtype
    theta = (torch.arange(h, device=device, dtype=torch.float64) + 0.5) * (math.pi / h)
    phi = ((torch.arange(w, device=device, dtype=torch.float64) + 0.5) / w - 0.5) * (2.0 * math.pi)
    omega = equirect_row_solid_angles(h, w, device=device)
    # l = (sin(theta) sin(phi), cos(theta), -sin(theta) cos(phi)) separates into a column
    # factor (1, sin(phi), cos(phi)) and a row factor omega * (sin(theta), cos(theta)).
    col_values = torch.stack((torch.ones_like(phi), torch.sin(phi), torch.cos(phi)), dim=-1)
    row_values = torch.stack((omega * torch.sin(theta), omega * torch.cos(theta)), dim=-1)
    if w % cols == 0 and h % rows == 0:
        col_w = col_values.view(cols, w // cols, 3).to(dtype)
        row_w = row_values.view(rows, h // rows, 2).to(dtype)
        blocks = panoramas.reshape(batch, h, cols, w // cols, 3)
        col_sums = torch.einsum("bhckx,ckf->bhcfx", blocks, col_w)  # (B, H, cols, 3f, 3c)
        col_sums = col_sums.reshape(batch, rows, h // rows, cols, 3, 3)
        sums = torch.einsum("brkcfx,rkg->brcgfx", col_sums, row_w)  # (B, rows, cols, 2g, 3f, 3c)
    else:
        col_w = _cell_weights(w, cols, col_values).to(dtype)  # (cols, W, 3f)
        row_w = _cell_weights(h, rows, row_values).to(dtype)  # (rows, H, 2g)
        col_sums = torch.einsum("bhwx,cwf->bhcfx", panoramas, col_w)
        sums = torch.einsum("bhcfx,rhg->brcgfx", col_sums, row_w)
    moments = torch.stack(
        (sums[:, :, :, 0, 1], sums[:, :, :, 1, 0], -sums[:, :, :, 0, 2]), dim=-1
    )  # (B, rows, cols, 3c, 3xyz)
    return moments.reshape(batch, rows * cols, 3, 3)


def probe_radiance(
    panoramas: torch.Tensor,
    normals: torch.Tensor,
    cells: tuple[int, int] = DEFAULT_CELLS,
) -> torch.Tensor:
    """True IBL radiance of the white Lambertian probe (step 1 of METHOD.md), by cell moments.

    Args:
        panoramas: (B, H, W, 3) linear radiance, equirectangular (W = 2H), world frame.
        normals: (P, 3) unit probe normals, world frame (e.g. ``frames.probe_normals(320)``).
        cells: integration grid (rows, columns); ``(H, W)`` makes it the exact pixel sum.

    Returns:
        (B, P, 3) RGB probe radiance; a uniform panorama of radiance c gives c everywhere.
    """
    batch, h, w, _ = panoramas.shape
    grid = (min(cells[0], h), min(cells[1], w))
    moments = direction_moments(panoramas, cells).reshape(batch, -1, 9)  # (B, C, 3c x 3xyz)
    normals = normals.to(panoramas.dtype)
    lit, straddling = _terminator_split(h, w, grid, normals)
    # Cells wholly on the lit side of a normal's terminator add n . m exactly: one product.
    lit_sum = (lit.to(moments.dtype) @ moments).view(batch, -1, 3, 3)  # (B, P, 3c, 3xyz)
    out = (lit_sum @ normals.unsqueeze(-1)).squeeze(-1)
    # Cells the terminator crosses: max(0, n . m), gathered per normal (padding: a zero cell).
    padded = torch.cat((moments, torch.zeros_like(moments[:, :1])), dim=1)
    step = max(1, (16 * 1024 * 1024) // max(straddling.numel() * 9, 1))
    for first in range(0, batch, step):
        crossed = padded[first : first + step, straddling]  # (b, P, S, 9)
        crossed = crossed.view(*crossed.shape[:3], 3, 3) @ normals.view(-1, 1, 3, 1)
        out[first : first + step] += torch.relu(crossed.squeeze(-1)).sum(dim=2)
    return out / math.pi


_SPLIT_CACHE: dict[tuple, tuple[torch.Tensor, torch.Tensor]] = {}


def _terminator_split(
    h: int, w: int, grid: tuple[int, int], normals: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Which cells lie wholly on the lit side of each normal, and which its terminator crosses.

    Each cell is sampled on a 5 x 5 grid over its extent, edges included; a cell whose samples
    all face the normal is lit, one whose samples all face away is dark, any other crossed.

    Returns:
        lit (P, C) bool, and crossed (P, S) int64 cell indices, padded with C (a zero cell).
    """
    key = (h, w, grid, normals.dtype, normals.device, normals.cpu().numpy().tobytes())
    if key in _SPLIT_CACHE:
        return _SPLIT_CACHE[key]
    rows, cols = grid

    def extents(n: int, n_cells: int) -> tuple[torch.Tensor, torch.Tensor]:
        cell = torch.div(torch.arange(n) * n_cells, n, rounding_mode="floor")
        first = torch.searchsorted(cell, torch.arange(n_cells))
        last = torch.searchsorted(cell, torch.arange(n_cells), right=True)
        return first.double() / n, last.double() / n  # cell edges as fractions of the image

    samples = torch.linspace(0.0, 1.0, 5, dtype=torch.float64)
    v0, v1 = extents(h, rows)
    u0, u1 = extents(w, cols)
    v = v0[:, None] + (v1 - v0)[:, None] * samples  # (rows, 5)
    u = u0[:, None] + (u1 - u0)[:, None] * samples  # (cols, 5)
    uv = torch.stack(torch.broadcast_tensors(u[None, :, None, :], v[:, None, :, None]), dim=-1)
    directions = uv_to_direction(uv).reshape(rows * cols, 25, 3)  # (C, 25, 3)
    dots = torch.einsum("pk,csk->pcs", normals.double().cpu(), directions)
    lit = (dots > 0).all(dim=-1)
    crossed = ~lit & (dots > 0).any(dim=-1)
    width = max(int(crossed.sum(dim=1).max()), 1)
    # Stable sort puts each normal's crossed cells first, in cell order; the rest is padding.
    order = torch.argsort((~crossed).to(torch.int8), dim=1, stable=True)[:, :width]
    index = torch.where(crossed.gather(1, order), order, rows * cols)
    result = (lit.to(normals.device), index.to(normals.device))
    if len(_SPLIT_CACHE) > 16:
        _SPLIT_CACHE.clear()
    _SPLIT_CACHE[key] = result
    return result


def probe_radiance_exact(
    panoramas: torch.Tensor, normals: torch.Tensor, chunk_pixels: int = 32768
) -> torch.Tensor:
    """The exact pixel-level probe radiance: every pixel is a light with its own solid angle.

    Slow (H * W * P work per panorama); the reference that scores fits and checks
    :func:`probe_radiance`. Accumulates in float64.

    Args:
        panoramas: (B, H, W, 3) linear radiance, equirectangular, world frame.
        normals: (P, 3) unit normals, world frame.

    Returns:
        (B, P, 3) RGB probe radiance, in the dtype of ``panoramas``.
    """
    batch, h, w, _ = panoramas.shape
    directions = equirect_directions(h, w, dtype=torch.float64, device=panoramas.device)
    omega = equirect_row_solid_angles(h, w, device=panoramas.device)
    flux = (panoramas.double() * omega.view(1, h, 1, 1) / math.pi).reshape(batch, h * w, 3)
    directions = directions.reshape(h * w, 3)
    normals64 = normals.double()
    total = torch.zeros(batch, normals.shape[0], 3, dtype=torch.float64, device=panoramas.device)
    for start in range(0, h * w, chunk_pixels):
        cosines = torch.relu(normals64 @ directions[start : start + chunk_pixels].T)  # (P, n)
        total += cosines @ flux[:, start : start + chunk_pixels]
    return total.to(panoramas.dtype)
