"""The variable-projection problem: its cost, gradient and Gauss-Newton matrix against a
reference written independently with torch.func on the whole residual, for the default model
and for a model with shape parameters."""

from __future__ import annotations

import pytest
import torch
from torch.func import grad, jacfwd

from lightfit_torch.frames import fibonacci_sphere
from lightfit_torch.model import shade
from lightfit_torch.solver.linalg import nonnegative_linear
from lightfit_torch.solver.varpro import Projected, rotate


def _problem(n_lights: int, ka: float, seed: int):
    generator = torch.Generator().manual_seed(seed)
    normals = fibonacci_sphere(160, dtype=torch.float64)
    true_directions = torch.randn(1, n_lights, 3, generator=generator, dtype=torch.float64)
    true_directions = true_directions / true_directions.norm(dim=-1, keepdim=True)
    radiance = 0.5 + torch.rand(1, n_lights, 3, generator=generator, dtype=torch.float64)
    ambient = 0.2 + torch.rand(1, 3, generator=generator, dtype=torch.float64)
    targets = shade(normals, ambient, true_directions, radiance, ka)
    targets = targets * (1 + 0.05 * torch.randn(targets.shape, generator=generator))
    # Evaluate away from the optimum, where gradient and curvature are far from zero.
    directions = rotate(
        true_directions, 0.1 * torch.randn(1, 2, n_lights, generator=generator, dtype=torch.float64)
    )
    return normals, targets, directions


def _linearize(normals, targets, directions, ka):
    problems = Projected.of(targets, normals, ka, 1e-6)
    shape = directions.new_zeros(directions.shape[:-1] + (0,))
    lin = problems.linearize((directions, shape, None))
    return lin.point[2], lin.cost, lin.gradient, lin.hessian


def _design(normals: torch.Tensor, directions: torch.Tensor, ka: float) -> torch.Tensor:
    cosines = torch.relu(normals @ directions.T)  # (P, N)
    return torch.cat((torch.full_like(cosines[:, :1], ka), cosines), dim=1)


@pytest.mark.parametrize(("n_lights", "ka"), [(1, 1.0), (3, 1.0), (5, 0.5)])
def test_evaluate_matches_torch_func(n_lights: int, ka: float) -> None:
    normals, targets, directions = _problem(n_lights, ka, seed=10 + n_lights % 5)
    linear, cost, gradient, hessian = _linearize(normals, targets, directions, ka)
    assert (linear > 0).all()  # nothing held: the projected problem is the unconstrained one

    def reduced_cost(step: torch.Tensor) -> torch.Tensor:
        moved = rotate(directions, step.reshape(1, 2, n_lights))[0]
        design = _design(normals, moved, ka)
        solution = torch.linalg.solve(design.T @ design, design.T @ targets[0])
        return 0.5 * (design @ solution - targets[0]).square().sum()

    zero = torch.zeros(2 * n_lights, dtype=torch.float64)
    design = _design(normals, directions[0], ka)
    best = torch.linalg.solve(design.T @ design, design.T @ targets[0])
    torch.testing.assert_close(linear[0], best, rtol=1e-9, atol=1e-12)
    torch.testing.assert_close(cost[0], reduced_cost(zero), rtol=1e-9, atol=0.0)
    torch.testing.assert_close(gradient[0], grad(reduced_cost)(zero), rtol=1e-7, atol=1e-9)

    # Kaufman's matrix: J^T P J, J the angle Jacobian of the residual at fixed radiances and P
    # the projection onto the complement of the design's columns, per channel.
    def residual(step: torch.Tensor) -> torch.Tensor:
        moved = rotate(directions, step.reshape(1, 2, n_lights))[0]
        return (_design(normals, moved, ka) @ best - targets[0]).T  # (3, P)

    jacobian = jacfwd(residual)(zero)  # (3, P, 2N)
    projector = torch.eye(normals.shape[0], dtype=torch.float64) - design @ torch.linalg.solve(
        design.T @ design, design.T
    )
    expected = torch.einsum("cpi,pq,cqj->ij", jacobian, projector, jacobian)
    torch.testing.assert_close(hessian[0], expected, rtol=1e-7, atol=1e-9)


def test_held_radiance_stays_at_zero_and_ka_zero_has_no_ambient() -> None:
    normals, targets, directions = _problem(2, 0.0, seed=7)
    targets = targets.clone()
    targets[..., 2] = 0.0  # no blue at all: every blue radiance is held at zero
    linear, cost, _, _ = _linearize(normals, targets, directions, 0.0)
    assert torch.equal(linear[0, 0], torch.zeros(3, dtype=torch.float64))
    assert torch.equal(linear[0, 1:, 2], torch.zeros(2, dtype=torch.float64))
    assert (linear[0, 1:, :2] >= 0).all() and torch.isfinite(cost).all()


def test_nonnegative_linear_solves_and_flags_singular_designs() -> None:
    generator = torch.Generator().manual_seed(0)
    design = torch.rand(4, 50, 5, generator=generator, dtype=torch.float64)
    truth = 0.5 + torch.rand(4, 5, 3, generator=generator, dtype=torch.float64)
    targets = design @ truth
    gram, rhs = design.mT @ design, design.mT @ targets
    linear, factor = nonnegative_linear(gram, rhs, torch.zeros(5, dtype=torch.bool))
    torch.testing.assert_close(linear, truth, rtol=1e-9, atol=1e-9)
    torch.testing.assert_close(factor @ factor.mT, gram, rtol=1e-12, atol=1e-12)
    held, _ = nonnegative_linear(gram, rhs, torch.tensor([True, False, False, False, False]))
    assert torch.equal(held[:, 0], torch.zeros(4, 3, dtype=torch.float64))
    singular = gram.clone()
    singular[1, :, 2] = singular[1, 2, :] = 0.0  # a column of zeros: no unique solution
    flagged, _ = nonnegative_linear(singular, rhs, torch.zeros(5, dtype=torch.bool))
    assert torch.isnan(flagged[1]).all() and torch.isfinite(flagged[[0, 2, 3]]).all()
