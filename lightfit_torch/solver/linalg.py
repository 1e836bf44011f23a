"""Small dense solves written with elementwise operators only, so that they export to ONNX.

ONNX has no linear solver. The fitter's damped normal equations ``A x = rhs`` are small (n =
3 + 5N unknowns, N lights) and symmetric positive definite, so a Cholesky factorisation
unrolled over the n columns, a number known when the graph is traced, needs nothing but
slices, products, differences and one reciprocal square root per column.
:func:`cholesky_solve_unrolled` is the ``solve=`` that ``onnx.polish.export_refine`` hands to
the fitter; ``tests/test_linalg.py`` checks it against ``torch.linalg``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import torch

__all__ = [
    "TORCH",
    "UNROLLED",
    "Solves",
    "cholesky_solve",
    "cholesky_solve_unrolled",
    "cholesky_unrolled",
    "factor_solve_unrolled",
    "lower_solve_unrolled",
    "nonnegative_linear",
    "ridge_least_squares",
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


class Solves(NamedTuple):
    """One implementation of the small batched solves the fit's linear parts are made of.

    Attributes:
        factor: symmetric positive definite (..., m, m) -> (Cholesky factor (..., m, m),
            failed (...) bool: where the matrix was not positive definite).
        factor_solve: (factor (..., m, m), rhs (..., m, k)) -> (..., m, k) solution.
        solve: (matrices (..., m, m), rhs (..., m, k)) -> (..., m, k), a general solve.
    """

    factor: Callable[[torch.Tensor], tuple[torch.Tensor, torch.Tensor]]
    factor_solve: Callable[[torch.Tensor, torch.Tensor], torch.Tensor]
    solve: Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


def _torch_factor(matrices: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    factor, info = torch.linalg.cholesky_ex(matrices)
    return factor, info != 0


def _torch_factor_solve(factor: torch.Tensor, rhs: torch.Tensor) -> torch.Tensor:
    return torch.cholesky_solve(rhs, factor)


def _unrolled_factor(matrices: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    # A failed pivot gives non-finite factor entries (where cholesky_ex reports info != 0).
    factor = cholesky_unrolled(matrices)
    return factor, ~torch.isfinite(factor).all(dim=-1).all(dim=-1)


def _unrolled_solve(matrices: torch.Tensor, rhs: torch.Tensor) -> torch.Tensor:
    columns = [cholesky_solve_unrolled(matrices, rhs[..., j]) for j in range(rhs.shape[-1])]
    return torch.stack(columns, dim=-1)


# torch.linalg's solvers: the fit's definition, on any device.
TORCH = Solves(_torch_factor, _torch_factor_solve, torch.linalg.solve)
# Elementwise-only solves (this module's docstring): the traced estimator of fit.onnx.
UNROLLED = Solves(_unrolled_factor, factor_solve_unrolled, _unrolled_solve)


def nonnegative_linear(
    gram: torch.Tensor, rhs: torch.Tensor, fixed: torch.Tensor, solves: Solves = TORCH
) -> tuple[torch.Tensor, torch.Tensor]:
    """Non-negative least squares for the ambient and radiances of every channel.

    One active-set step: the unknowns negative in the unconstrained solution are held at zero,
    channel by channel, and the others solved again.

    Args:
        gram: (B, m, m) = Phi^T Phi, shared by the channels; rhs: (B, m, 3) = Phi^T L.
        fixed: (m,) bool, unknowns held at zero for every problem (the ambient when ka = 0).
        solves: the implementation (:data:`TORCH`, or :data:`UNROLLED` where traced).

    Returns:
        linear (B, m, 3) >= 0 (NaN where the Gram matrix is singular), and the Cholesky factor
        (B, m, m) of the Gram matrix with only the ``fixed`` unknowns held (identity rows),
        from which the Gauss-Newton matrix is made.
    """
    eye = torch.eye(gram.shape[-1], dtype=gram.dtype, device=gram.device)
    free0 = ~fixed
    factor, failed = solves.factor(torch.where(free0[:, None] & free0, gram, eye))
    first = solves.factor_solve(factor, rhs * free0[:, None])  # (B, m, 3) unconstrained
    free = ((first >= 0) & free0[:, None]).transpose(-1, -2)  # (B, 3, m)
    held = free.unsqueeze(-1) & free.unsqueeze(-2)  # (B, 3, m, m)
    per_channel, failed_channel = solves.factor(torch.where(held, gram.unsqueeze(1), eye))
    linear = solves.factor_solve(per_channel, (rhs.transpose(-1, -2) * free).unsqueeze(-1))
    linear = (linear[..., 0] * free).clamp_min(0.0).transpose(-1, -2)  # (B, m, 3)
    singular = failed | failed_channel.any(dim=-1)
    return torch.where(singular[:, None, None], torch.nan, linear), factor


def ridge_least_squares(
    design: torch.Tensor, targets: torch.Tensor, solves: Solves = TORCH
) -> torch.Tensor:
    """Approximate non-negative least squares: ridge-stabilised least squares, clipped at zero.

    The ridge is 1e-6 times the Gram matrix's mean diagonal (the compiled kernel's greedy
    starts use the same).

    Args:
        design: (B, P, K); targets: (B, P, C).
        solves: the implementation (:data:`TORCH`, or :data:`UNROLLED` where traced).

    Returns:
        (B, K, C) coefficients >= 0.
    """
    gram = design.transpose(-1, -2) @ design
    ridge = 1e-6 * torch.diagonal(gram, dim1=-2, dim2=-1).mean(-1).clamp_min(1e-30)
    gram = gram + ridge.view(-1, 1, 1) * torch.eye(
        gram.shape[-1], dtype=gram.dtype, device=gram.device
    )
    coefficients = solves.solve(gram, design.transpose(-1, -2) @ targets)
    return coefficients.clamp_min(0.0)
