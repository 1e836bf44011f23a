"""Small dense solves written with elementwise operators only, so that they export to ONNX.

ONNX has no linear solver. The fitter's damped normal equations ``A x = rhs`` are small (n =
3 + 5N unknowns, N lights) and symmetric positive definite, so a Cholesky factorisation
unrolled over the n columns, a number known when the graph is traced, needs nothing but
slices, products, differences and one reciprocal square root per column.
:func:`cholesky_solve_unrolled` is the ``solve=`` that ``onnx_export.export_refine`` hands to
the fitter; ``tests/test_linalg.py`` checks it against ``torch.linalg``.
"""

from __future__ import annotations

import torch

__all__ = [
    "cholesky_solve",
    "cholesky_solve_unrolled",
    "cholesky_unrolled",
    "factor_solve_unrolled",
    "lower_solve_unrolled",
]


def _static_size(size: int | torch.Tensor) -> int:
    # While tracing, a tensor's size is itself a traced tensor; the unrolled loops need a plain
    # int, fixed in the graph, and ``len(range(...))`` gives one without a TracerWarning.
    return len(range(size))


def _eliminate(work: torch.Tensor, steps: int) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
    """Right-looking Cholesky elimination of the first ``steps`` columns of ``work``.

    Args:
        work: (..., m, m) symmetric, m >= steps; its leading (steps x steps) block positive
            definite.

    Returns:
        The columns of the factor, each (..., m, 1) with zeros above its diagonal entry, and
        the reciprocal diagonal entries 1 / L_jj, each (..., 1, 1).
    """
    size = _static_size(work.shape[-1])
    columns, inverse_diagonal = [], []
    # index_select with a constant index exports as one Gather: fewer graph nodes than a slice.
    for j in range(steps):
        index = work.new_tensor([j], dtype=torch.int64)
        mask = work.new_tensor([[1.0 if i >= j else 0.0] for i in range(size)])  # (m, 1)
        column = work.index_select(-1, index)  # (..., m, 1)
        inverse_root = torch.rsqrt(column.index_select(-2, index))  # (..., 1, 1)
        column = column * inverse_root * mask
        columns.append(column)
        inverse_diagonal.append(inverse_root)
        if j + 1 < steps:
            work = work - column * column.transpose(-1, -2)
    return columns, inverse_diagonal


def cholesky_unrolled(matrices: torch.Tensor) -> torch.Tensor:
    """Lower Cholesky factor L of symmetric positive definite matrices, A = L L^T.

    The loop runs over the n columns (n read from the shape when traced), so the exported
    graph holds n copies of a few elementwise operators and serves any batch size.

    Args:
        matrices: (..., n, n) symmetric positive definite (the whole matrix is read: pass a
            symmetric one).

    Returns:
        (..., n, n) lower triangular L. A matrix that is not positive definite meets a
        non-positive pivot, which gives non-finite entries from that column on: no exception,
        the caller checks ``isfinite`` as it would check ``info`` of ``cholesky_ex``.
    """
    n = _static_size(matrices.shape[-1])
    columns, _ = _eliminate(matrices, n)
    return torch.cat(columns, dim=-1)


def cholesky_solve_unrolled(matrices: torch.Tensor, rhs: torch.Tensor) -> torch.Tensor:
    """Solve A x = rhs for symmetric positive definite A with an unrolled Cholesky factor.

    The factorisation runs on the bordered matrix [[A, rhs], [rhs^T, 0]]: after n columns the
    last row of its factor is y^T with L y = rhs, so the forward substitution comes with it.
    The back substitution L^T x = y then goes column by column (each step removes one solved
    unknown times one row of L). Only slices, products, differences, concatenations and
    reciprocal square roots enter the graph.

    Args:
        matrices: (..., n, n) symmetric positive definite, n fixed when traced (the fitter's
            3 + 5N).
        rhs: (..., n) right-hand sides, batch dimensions equal to those of ``matrices``.

    Returns:
        (..., n) the solution x. Where A is not positive definite, x holds non-finite values.
    """
    n = _static_size(matrices.shape[-1])
    border = rhs.unsqueeze(-1)  # (..., n, 1)
    corner = torch.zeros_like(border[..., :1, :])  # (..., 1, 1)
    bordered = torch.cat(
        (torch.cat((matrices, border), dim=-1), torch.cat((border.transpose(-1, -2), corner), -1)),
        dim=-2,
    )  # (..., n + 1, n + 1)
    columns, inverse_diagonal = _eliminate(bordered, n)
    factor = torch.cat(columns, dim=-1)  # (..., n + 1, n): L above, y^T in the last row

    # L^T x = y from the last unknown up: column j of L^T is row j of L.
    rows = factor.split(1, dim=-2)  # n + 1 rows, each (..., 1, n); the last is y^T
    remainder = rows[n]
    solution = []
    for j in reversed(range(n)):
        x_j = (
            remainder.index_select(-1, rhs.new_tensor([j], dtype=torch.int64)) * inverse_diagonal[j]
        )
        solution.append(x_j)  # (..., 1, 1)
        if j > 0:
            remainder = remainder - x_j * rows[j]
    # Indexing, not squeeze: a squeeze of a dimension of unknown size exports as an If.
    return torch.cat(solution[::-1], dim=-1)[..., 0, :]


def lower_solve_unrolled(factor: torch.Tensor, rhs: torch.Tensor) -> torch.Tensor:
    """Solve L Y = rhs by forward substitution, unrolled over the n rows (one MatMul each).

    Args:
        factor: (..., n, n) lower triangular L, n fixed when traced.
        rhs: (..., n, k) right-hand sides, batch dimensions equal to those of ``factor``.

    Returns:
        (..., n, k) Y; non-finite where L has a zero or non-finite diagonal entry.
    """
    n = _static_size(factor.shape[-1])
    solved: list[torch.Tensor] = []
    for i in range(n):
        row = factor[..., i : i + 1, :]  # (..., 1, n)
        value = rhs[..., i : i + 1, :]
        if i:
            value = value - row[..., :i] @ torch.cat(solved, dim=-2)
        solved.append(value / row[..., i : i + 1])
    return torch.cat(solved, dim=-2)


def factor_solve_unrolled(factor: torch.Tensor, rhs: torch.Tensor) -> torch.Tensor:
    """Solve L L^T X = rhs from a Cholesky factor, as ``torch.cholesky_solve``, unrolled.

    Args:
        factor: (..., n, n) lower triangular L (:func:`cholesky_unrolled`), n fixed when traced.
        rhs: (..., n, k) right-hand sides.

    Returns:
        (..., n, k) X; non-finite where the factor is.
    """
    n = _static_size(factor.shape[-1])
    forward = lower_solve_unrolled(factor, rhs)
    solved: list[torch.Tensor] = []  # from the last unknown up
    for i in reversed(range(n)):
        value = forward[..., i : i + 1, :]
        if solved:
            below = factor[..., i + 1 :, i : i + 1].transpose(-1, -2)  # (..., 1, n - i - 1)
            value = value - below @ torch.cat(solved[::-1], dim=-2)
        solved.append(value / factor[..., i : i + 1, i : i + 1])
    return torch.cat(solved[::-1], dim=-2)


def cholesky_solve(matrices: torch.Tensor, rhs: torch.Tensor) -> torch.Tensor:
    """Solve symmetric positive definite systems (..., n, n) x = (..., n) by batched Cholesky.

    Returns:
        (..., n); NaN where a matrix is not positive definite (the driver drops such a step).
    """
    factor, info = torch.linalg.cholesky_ex(matrices)
    x = torch.cholesky_solve(rhs.unsqueeze(-1), factor).squeeze(-1)
    return torch.where((info == 0).unsqueeze(-1), x, torch.nan)
