"""The unrolled Cholesky solve against torch.linalg, in float64 and float32, and in ONNX."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import torch

from lightfit_torch.frames import probe_normals
from lightfit_torch.model import shade
from lightfit_torch.solver.full import normal_equations
from lightfit_torch.solver.linalg import cholesky_solve_unrolled, cholesky_unrolled

# The fitter's normal equations have n = 3 + 5N unknowns for N = 1..10 lights.
SIZES = [3 + 5 * n_lights for n_lights in range(1, 11)]
EPS = {torch.float64: torch.finfo(torch.float64).eps, torch.float32: torch.finfo(torch.float32).eps}
# Condition numbers per dtype: benign, and ill-conditioned (cond * eps ~ 1e-6 and ~ 1e-1).
CONDITIONS = {torch.float64: (1e2, 1e10), torch.float32: (1e2, 1e6)}
# Backward error of Cholesky is bounded by c n eps, forward error by c n cond eps; the
# observed c are about 0.04 here.
BACKWARD_FACTOR = 0.5
FORWARD_FACTOR = 0.5


def _spd(batch: int, n: int, condition: float, seed: int) -> torch.Tensor:
    """(batch, n, n) float64 SPD matrices with eigenvalues log-spaced from 1 to 1 / condition."""
    generator = torch.Generator().manual_seed(seed)
    q, _ = torch.linalg.qr(torch.randn(batch, n, n, generator=generator, dtype=torch.float64))
    eigenvalues = torch.logspace(0.0, -math.log10(condition), n, dtype=torch.float64)
    matrices = (q * eigenvalues) @ q.transpose(-1, -2)
    return 0.5 * (matrices + matrices.transpose(-1, -2))


def _backward_error(matrices: torch.Tensor, x: torch.Tensor, rhs: torch.Tensor) -> torch.Tensor:
    """||A x - b|| / (||A|| ||x|| + ||b||) per problem, in float64."""
    a, x, b = matrices.double(), x.double(), rhs.double()
    residual = (a @ x.unsqueeze(-1)).squeeze(-1) - b
    scale = torch.linalg.matrix_norm(a, ord=2) * x.norm(dim=-1) + b.norm(dim=-1)
    return residual.norm(dim=-1) / scale


def _relative_error(x: torch.Tensor, reference: torch.Tensor) -> torch.Tensor:
    return (x.double() - reference).norm(dim=-1) / reference.norm(dim=-1)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32], ids=["float64", "float32"])
@pytest.mark.parametrize("n", SIZES)
def test_solve_matches_linalg_solve(n: int, dtype: torch.dtype) -> None:
    for k, condition in enumerate(CONDITIONS[dtype]):
        matrices = _spd(6, n, condition, seed=n + 100 * k).to(dtype)
        generator = torch.Generator().manual_seed(n)
        truth = torch.randn(6, n, generator=generator, dtype=torch.float64)
        rhs = (matrices.double() @ truth.unsqueeze(-1)).squeeze(-1).to(dtype)
        # The exact solution of the problem as rounded to dtype: for float32, float64 gives it
        # closely enough; for float64, the truth is off only by the rounding of rhs.
        exact = (
            torch.linalg.solve(matrices.double(), rhs.double()) if dtype != torch.float64 else truth
        )

        x = cholesky_solve_unrolled(matrices, rhs)
        assert x.dtype == dtype and x.shape == (6, n)
        assert torch.isfinite(x).all()
        eps = EPS[dtype]
        assert _backward_error(matrices, x, rhs).max() <= BACKWARD_FACTOR * n * eps
        forward = _relative_error(x, exact).max()
        assert forward <= FORWARD_FACTOR * n * condition * eps
        # No worse than torch.linalg.solve in the same dtype, give or take rounding.
        torch_forward = _relative_error(torch.linalg.solve(matrices, rhs), exact).max()
        assert forward <= 10.0 * torch_forward + 10.0 * n * eps


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32], ids=["float64", "float32"])
def test_factor_matches_linalg_cholesky(dtype: torch.dtype) -> None:
    for n in (SIZES[0], SIZES[3], SIZES[-1]):
        matrices = _spd(4, n, 1e3, seed=n).to(dtype)
        factor = cholesky_unrolled(matrices)
        expected = torch.linalg.cholesky(matrices.double())
        assert torch.equal(factor, torch.tril(factor))
        tolerance = 10.0 * n * EPS[dtype] * 1e3
        assert (factor.double() - expected).abs().max() <= tolerance


@pytest.mark.parametrize("n_lights", [1, 4, 10])
def test_solves_the_fitters_damped_normal_equations(n_lights: int) -> None:
    """Matrices as the fitter builds them: J^T J of the model, Jacobi-scaled, tiny damping."""
    generator = torch.Generator().manual_seed(n_lights)
    normals = probe_normals(320, dtype=torch.float64)
    batch = 8
    directions = torch.randn(batch, n_lights, 3, generator=generator, dtype=torch.float64)
    directions = directions / directions.norm(dim=-1, keepdim=True)
    radiance = torch.rand(batch, n_lights, 3, generator=generator, dtype=torch.float64) * 3.0
    ambient = torch.rand(batch, 3, generator=generator, dtype=torch.float64)
    targets = shade(normals, ambient, directions, radiance) * 1.1
    hessian, gradient, _ = normal_equations(targets, normals, ambient, directions, radiance)
    scale = torch.rsqrt(torch.diagonal(hessian, dim1=-2, dim2=-1))
    eye = torch.eye(hessian.shape[-1], dtype=torch.float64)
    system = hessian * scale.unsqueeze(-1) * scale.unsqueeze(-2) + 1e-9 * eye
    rhs = scale * gradient
    exact = torch.linalg.solve(system, rhs)
    condition = torch.linalg.cond(system).max().item()
    for dtype in (torch.float64, torch.float32):
        x = cholesky_solve_unrolled(system.to(dtype), rhs.to(dtype))
        n = system.shape[-1]
        assert (
            _backward_error(system.to(dtype), x, rhs.to(dtype)).max()
            <= BACKWARD_FACTOR * n * EPS[dtype]
        )
        if dtype == torch.float64:
            assert _relative_error(x, exact).max() <= FORWARD_FACTOR * n * condition * EPS[dtype]


def test_failure_is_non_finite_and_stays_in_its_problem() -> None:
    n = SIZES[2]
    matrices = _spd(4, n, 10.0, seed=7)
    generator = torch.Generator().manual_seed(7)
    flip = torch.randn(n, generator=generator, dtype=torch.float64)
    flip = flip / flip.norm()
    matrices[1] = matrices[1] - 2.0 * torch.outer(flip, flip)  # indefinite
    matrices[2] = torch.zeros(n, n, dtype=torch.float64)  # singular
    rhs = torch.ones(4, n, dtype=torch.float64)
    x = cholesky_solve_unrolled(matrices, rhs)
    assert not torch.isfinite(x[1]).all() and not torch.isfinite(x[2]).all()
    keep = [0, 3]
    torch.testing.assert_close(x[keep], torch.linalg.solve(matrices[keep], rhs[keep]))


def test_any_leading_batch_shape() -> None:
    n = SIZES[1]
    matrices = _spd(6, n, 1e2, seed=3).reshape(2, 3, n, n)
    rhs = torch.randn(2, 3, n, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    torch.testing.assert_close(
        cholesky_solve_unrolled(matrices, rhs), torch.linalg.solve(matrices, rhs)
    )


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32], ids=["float64", "float32"])
def test_exports_to_onnx_with_a_dynamic_batch(tmp_path, dtype: torch.dtype) -> None:
    import onnxruntime

    class Solve(torch.nn.Module):
        def forward(self, matrices: torch.Tensor, rhs: torch.Tensor) -> torch.Tensor:
            return cholesky_solve_unrolled(matrices, rhs)

    n = SIZES[1]
    path = tmp_path / "solve.onnx"
    example = (_spd(2, n, 1e2, seed=1).to(dtype), torch.ones(2, n, dtype=dtype))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            Solve(),
            example,
            str(path),
            dynamo=False,
            opset_version=17,
            input_names=["matrices", "rhs"],
            output_names=["x"],
            dynamic_axes={"matrices": {0: "B"}, "rhs": {0: "B"}, "x": {0: "B"}},
        )
    session = onnxruntime.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    matrices = _spd(33, n, 1e4, seed=2).to(dtype)
    rhs = torch.randn(33, n, generator=torch.Generator().manual_seed(2), dtype=torch.float64)
    rhs = rhs.to(dtype)
    (x,) = session.run(None, {"matrices": matrices.numpy(), "rhs": rhs.numpy()})
    exact = torch.linalg.solve(matrices.double(), rhs.double())
    assert (
        _backward_error(matrices, torch.from_numpy(x), rhs).max()
        <= BACKWARD_FACTOR * n * EPS[dtype]
    )
    np.testing.assert_allclose(
        x, cholesky_solve_unrolled(matrices, rhs).numpy(), rtol=0, atol=1e4 * n * EPS[dtype] * 10
    )
    assert (
        _relative_error(torch.from_numpy(x), exact).max() <= FORWARD_FACTOR * n * 1e4 * EPS[dtype]
    )
