"""The compiled solver (lightfit_torch/native) against its reference, the torch solver.

Agreement is checked problem by problem, within bounds derived from the precision each part
of the kernel uses (no pass fractions: a bound must hold on every CPU, whatever its vector
width). The kernel's cost and linear solve are double precision; the products that make the
gradient and the Gauss-Newton matrix are single (``projected.c``'s head says why), so those
are bounded by the classical error bound of a float32 dot product,

    |fl(x . y) - x . y| <= gamma_n sum_p |x_p y_p|,   gamma_n = n u / (1 - n u),  u = 2^-24,

with n = P + 2 (the P products, and the rounding of each factor to float32), the sums of
absolute terms computed here in float64 from the masked tangent cosines.
"""

from __future__ import annotations

import math
import os
import re
import stat
import subprocess
import sys
import tempfile
import warnings
from pathlib import Path

import pytest
import torch

from lightfit_torch import native
from lightfit_torch.fit import fit_lights
from lightfit_torch.frames import luminance, probe_normals, tangent_basis
from lightfit_torch.model import shade
from lightfit_torch.native import build
from lightfit_torch.solver import driver
from lightfit_torch.solver.driver import LM, jacobi_scale
from lightfit_torch.solver.starts import (
    _first_lobes_torch as _firsts_torch,
)
from lightfit_torch.solver.starts import (
    _greedy_lobes_native as _greedy_native,
)
from lightfit_torch.solver.starts import (
    _greedy_lobes_torch as _greedy_torch,
)
from lightfit_torch.solver.starts import (
    ka_tensor as _ka_tensor,
)
from lightfit_torch.solver.starts import (
    lobe_tables,
    screening_points,
)
from lightfit_torch.solver.varpro import Projected, rotate

NORMALS = probe_normals(320, dtype=torch.float64)
pytestmark = pytest.mark.skipif(not native.available(), reason="no C compiler here")
F64 = torch.float64
U32, U64 = 2.0**-24, 2.0**-53  # unit roundoffs of float32 and float64
# Tests of the build's plumbing (where it goes, which flags a compiler refuses) build without
# optimisation: seconds, not the minute of the tuned build, which
# test_the_library_is_built_once_into_the_cache makes (under the strict warnings too).
QUICK_BUILD = {"LIGHTFIT_NATIVE_CFLAGS": "-O0"}


def _gamma(n: int, u: float) -> float:
    return n * u / (1 - n * u)


def _targets(batch: int, n_lights: int, seed: int, noise: float = 0.05) -> torch.Tensor:
    """Probe targets of random ambient + lights, perturbed so that no fit is exact."""
    g = torch.Generator().manual_seed(seed)
    directions = torch.nn.functional.normalize(
        torch.randn(batch, n_lights, 3, generator=g, dtype=torch.float64), dim=-1
    )
    radiance = 0.2 + 2.0 * torch.rand(batch, n_lights, 3, generator=g, dtype=torch.float64)
    ambient = 0.5 * torch.rand(batch, 3, generator=g, dtype=torch.float64)
    clean = shade(NORMALS, ambient, directions, radiance)
    return clean * (1 + noise * torch.randn(clean.shape, generator=g, dtype=torch.float64))


def _random_directions(count: int, n_lights: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.nn.functional.normalize(
        torch.randn(count, n_lights, 3, generator=g, dtype=torch.float64), dim=-1
    )


def _reference_linearize(normals, targets, which, directions, ka, hold_ambient):
    """The torch backend's linearisation (``torch.func``) the kernel is checked against, in
    float64: linear (B, 1+N, 3), cost (B,), gradient (B, 2N), hessian (B, 2N, 2N)."""
    assert bool(hold_ambient) == (ka == 0)
    problems = _problems(targets, normals, ka, 1e-6).select(which)
    lin = problems.linearize(_point(directions))
    return lin.point[2], lin.cost, lin.gradient, lin.hessian


def _problems(targets, normals, ka, tolerance):
    return Projected.of(targets.to(F64), normals.to(F64), float(ka), tolerance)


def _point(directions):
    directions = directions.to(F64)
    return directions, directions.new_zeros(directions.shape[:-1] + (0,)), None


def _bounds(normals, targets, which, directions, ka, hold_ambient, linear):
    """Per-problem bounds on the kernel's linearisation errors, from the precision it uses.

    Returns (cost (B,), linear (B,) on the Frobenius norm of the error, gradient (B, 2N),
    hessian (B, 2N, 2N)), computed in float64 from the terms each quantity sums.
    """
    batch, n_lights, _ = directions.shape
    n_points = normals.shape[0]
    m = 1 + n_lights
    cosines = directions @ normals.T
    lit = (cosines > 0).to(F64)
    t1, t2 = tangent_basis(directions)
    tangent = torch.cat(((t1 @ normals.T) * lit, (t2 @ normals.T) * lit), dim=1)  # (B, 2N, P)
    phi = torch.cat((torch.full((batch, 1, n_points), float(ka), dtype=F64), cosines * lit), 1)
    light = targets[which].transpose(1, 2)  # (B, 3, P)
    x = linear.abs()  # (B, m, 3)
    s_rep = x[:, 1:][:, torch.arange(2 * n_lights) % n_lights]  # (B, 2N, 3): S of each angle
    free = slice(1 if hold_ambient else 0, None)
    gram = phi @ phi.mT
    kappa = torch.linalg.cond(gram[:, free, free])
    # Double precision: every Gram entry is a sum of P products (gamma_(P+2) relative, all
    # terms non-negative but the targets'), the cost a sum of m^2 + 2m + 1 of them, and the
    # reference's cost a sum of 3P squared residuals of m + 1 terms each.
    g_d = _gamma(4 * n_points + 3 * m + 3, U64)
    terms = 0.5 * (
        torch.einsum("bac,bad,bdc->b", x, gram.abs(), x)
        + 2 * (x * (phi.abs() @ light.abs().mT)).sum(dim=(1, 2))
        + light.square().sum(dim=(1, 2))
    )
    cost_bound = g_d * terms
    # The linear solve: normwise perturbation of a system with relative entry errors gamma.
    g_p = _gamma(n_points + 2, U64)
    linear_bound = 2 * kappa * g_p / (1 - kappa * g_p) * linear.norm(dim=(1, 2))
    # Single precision: every product with a tangent row.
    g_f = _gamma(n_points + 2, U32) + 2 * kappa * g_p  # (the linear part's own error, too)
    g_f = g_f.view(batch, 1)
    t_abs = tangent.abs()
    with_phi = t_abs @ phi.abs().mT  # (B, 2N, m): sum_p |G_ip| |Phi_ap|
    with_light = t_abs @ light.abs().mT  # (B, 2N, 3)
    gradient_bound = g_f * (s_rep * (with_phi @ x + with_light)).sum(dim=-1)
    # Hessian (G^T G - K^T A^-1 K) o S S^T, K = Phi^T G from float products: to first order
    # the error is dG^T G + K^T A^-1 dK + dK^T A^-1 K.
    solved = torch.linalg.solve(gram[:, free, free], (phi @ tangent.mT)[:, free]).abs()
    k_abs = with_phi.mT[:, free]
    inner = t_abs @ t_abs.mT + k_abs.mT @ solved + solved.mT @ k_abs
    hessian_bound = g_f.unsqueeze(-1) * inner * (s_rep @ s_rep.mT)
    return cost_bound, linear_bound, gradient_bound, hessian_bound


@pytest.mark.parametrize(
    ("n_lights", "ka"), [(1, 1.0), (3, 1.0), (4, 0.0), (7, 0.7), (8, 0.7), (10, 1.0)]
)
def test_linearize_matches_the_torch_reference_per_problem(n_lights: int, ka: float) -> None:
    """Every problem's cost and linear part within double-precision bounds, its gradient and
    Gauss-Newton matrix within the float32 dot-product bound (7 and 10 lights: the generic
    path, the others a fixed-N copy)."""
    targets = _targets(6, n_lights, seed=n_lights)
    # Random directions: none sits exactly on a probe normal's terminator, where the
    # gradient has a kink and the two may take different sides.
    directions = _random_directions(60, n_lights, seed=3)
    which = torch.arange(6).repeat_interleave(10)
    hold = ka == 0
    reference = _reference_linearize(NORMALS, targets, which, directions, ka, hold)
    ours = native.linearize(NORMALS, targets, which, directions, ka, hold)
    bounds = _bounds(NORMALS, targets, which, directions, ka, hold, reference[0])
    linear, cost, gradient, hessian = ours
    assert ((cost - reference[1]).abs() <= bounds[0]).all(), "cost"
    assert ((linear - reference[0]).norm(dim=(1, 2)) <= bounds[1]).all(), "linear"
    assert ((gradient - reference[2]).abs() <= bounds[2]).all(), "gradient"
    assert ((hessian - reference[3]).abs() <= bounds[3]).all(), "hessian"
    if hold:
        assert (linear[:, 0] == 0).all()
    assert (linear >= 0).all()


def _step_bound(hessian, gradient, damping, d_gradient, d_hessian):
    """(B, 2N) bound on each step component's error, from the errors of the gradient and
    matrix it is solved from (d_gradient, d_hessian: bounds on their entries).

    The step solves the Jacobi-scaled system (D H D + damping I) t = -D g, s = D t
    (``projected.iterate``), whose matrix M has ||M^-1||_2 = 1 / its least eigenvalue. The
    errors perturb it by D (dH + damping diag dH) D and the right side by D dg; to all orders
    ||dt|| <= ||M^-1|| (||D dg|| + ||dM|| ||t||) / (1 - ||M^-1|| ||dM||) while that
    denominator is positive (else no bound: inf), plus the double-precision solve's rounding.
    """
    n = hessian.shape[-1]
    scale = jacobi_scale(hessian)
    system = hessian * scale.unsqueeze(-1) * scale.unsqueeze(-2) + torch.diag_embed(
        damping.view(-1, 1).expand(-1, n)
    )
    scaled = torch.linalg.solve(system, -(scale * gradient))
    inverse_norm = 1 / torch.linalg.eigvalsh(system)[:, 0]
    d_system = d_hessian + torch.diag_embed(
        damping.view(-1, 1) * torch.diagonal(d_hessian, dim1=-2, dim2=-1)
    )
    d_norm = (d_system * scale.unsqueeze(-1) * scale.unsqueeze(-2)).norm(dim=(-1, -2))
    rho = inverse_norm * d_norm
    size = scaled.norm(dim=-1)
    bound = inverse_norm * ((scale * d_gradient).norm(dim=-1) + d_norm * size) / (1 - rho)
    rounding = 2 * n * inverse_norm * system.norm(dim=(-1, -2)) * U64 * size
    bound = torch.where(rho < 1, bound + rounding, torch.inf)
    return scale * bound.unsqueeze(-1)


@pytest.mark.parametrize(("n_lights", "ka"), [(2, 1.0), (4, 1.0), (3, 0.0), (7, 1.0)])
def test_one_iteration_matches_the_torch_reference_per_problem(n_lights: int, ka: float) -> None:
    """From the same state, one Levenberg-Marquardt iteration: the same decision unless the
    trial's cost is within precision of the current one, and where both keep the step, the
    same new directions within the bound the step's precision gives."""
    batch = 64
    targets = _targets(16, n_lights, seed=20 + n_lights)
    which = torch.arange(16).repeat_interleave(4)
    directions = _random_directions(batch, n_lights, seed=5)
    damping = torch.tensor([1e-4, 1e-3, 1e-1, 10.0], dtype=F64).repeat(batch // 4)
    iterations = torch.full((batch,), 3, dtype=torch.int64)
    hold = ka == 0
    tolerance = 1e-6
    problems = _problems(targets, NORMALS, ka, tolerance).select(which)
    state = driver.start(problems, _point(directions), damping.clone())
    after = driver.step(state, problems, tolerance)
    ref_accept = after.damping < damping
    # The reference's trial point, rejected or not, and the slope of the cost there.
    n = 2 * n_lights
    scale = jacobi_scale(state.hessian)
    system = state.hessian * scale.unsqueeze(-1) * scale.unsqueeze(-2) + torch.diag_embed(
        damping.view(-1, 1).expand(-1, n)
    )
    step = -scale * torch.linalg.solve(system, scale * state.gradient)
    trial = rotate(directions, step.view(batch, 2, n_lights))
    _, trial_cost, trial_gradient, trial_hessian = _reference_linearize(
        NORMALS, targets, which, trial, ka, hold
    )
    assert torch.equal(ref_accept, (trial_cost < state.cost) & torch.isfinite(trial_cost))

    out = native.run_lm(
        NORMALS, targets, which, directions, damping, iterations, ka, hold, 4, tolerance
    )
    moved, _, cost, new_damping, done, _ = out
    assert torch.equal(done, iterations + 1)
    accept = new_damping < damping
    bounds = _bounds(NORMALS, targets, which, directions, ka, hold, state.point[2])
    trial_bounds = _bounds(NORMALS, targets, which, trial, ka, hold, state.point[2])
    error = _step_bound(state.hessian, state.gradient, damping, bounds[2], bounds[3])
    # Each light moves by at most its step's error (the exponential map is 1-Lipschitz), the
    # whole by at most the norm of the step's error.
    per_light = error.view(batch, 2, n_lights).norm(dim=1) + 1e-14  # (B, N)
    moved_bound = error.norm(dim=-1) + 1e-14
    # The kernel's trial cost differs from the reference's by the slope times the move, and
    # by the rounding of both costs.
    slack = (
        moved_bound * trial_gradient.abs().sum(dim=-1)
        + 0.5 * moved_bound**2 * trial_hessian.abs().sum(dim=(-1, -2))
        + 2 * (bounds[0] + trial_bounds[0])
    )
    finite = torch.isfinite(moved_bound)
    slack = torch.where(finite, slack, torch.inf)  # no bound: any outcome
    assert finite.any(), "no problem's step is determined by the precision used"
    for b in range(batch):
        if accept[b] != ref_accept[b]:
            gap = float((trial_cost[b] - state.cost[b]).abs())
            assert gap <= slack[b], f"problem {b}: decisions differ, {gap} > {float(slack[b])}"
            continue
        # The same decision: the same damping, bit for bit (the same double arithmetic).
        assert new_damping[b] == after.damping[b], f"problem {b}"
        if accept[b]:
            distance = (moved[b] - trial[b]).norm(dim=-1)
            assert (distance <= per_light[b]).all(), f"problem {b}: {distance.tolist()}"
            assert (cost[b] - trial_cost[b]).abs() <= slack[b] - 2 * bounds[0][b], f"problem {b}"
        else:
            assert torch.equal(moved[b], directions[b]), f"problem {b}"
            assert (cost[b] - state.cost[b]).abs() <= bounds[0][b], f"problem {b}"


def _separated_lights(count: int, n_lights: int, seed: int, least: float = 1.0):
    """(count, N, 3) unit directions, every pair at least ``least`` radians apart."""
    g = torch.Generator().manual_seed(seed)
    out = torch.empty(count, n_lights, 3, dtype=F64)
    for b in range(count):
        chosen: list[torch.Tensor] = []
        while len(chosen) < n_lights:
            d = torch.nn.functional.normalize(torch.randn(3, generator=g, dtype=F64), dim=0)
            if all(float(torch.dot(d, c)) < math.cos(least) for c in chosen):
                chosen.append(d)
        out[b] = torch.stack(chosen)
    return out


@pytest.mark.parametrize(("n_lights", "ka"), [(2, 1.0), (4, 1.0), (3, 0.0)])
def test_both_solvers_recover_exact_lights(n_lights: int, ka: float) -> None:
    """Targets made by the model itself from well-separated lights, starts 0.15 rad away:
    every problem converges in both solvers and recovers the lights."""
    batch = 16
    g = torch.Generator().manual_seed(60 + n_lights)
    true = _separated_lights(batch, n_lights, seed=61 + n_lights)
    radiance = 0.5 + 1.5 * torch.rand(batch, n_lights, 3, generator=g, dtype=F64)
    ambient = ka * 0.3 * torch.rand(batch, 3, generator=g, dtype=F64)
    targets = shade(NORMALS, ambient, true, radiance)
    kick = torch.randn(batch, 2, n_lights, generator=g, dtype=F64)
    starts = rotate(true, 0.15 * kick / kick.norm(dim=1, keepdim=True))
    which = torch.arange(batch)
    hold = ka == 0
    problems = _problems(targets, NORMALS, ka, 1e-6)
    reference = driver.run(driver.start(problems, _point(starts)), problems, 200, 1e-6)
    damping = torch.full((batch,), LM.damping_start, dtype=F64)
    out = native.run_lm(
        NORMALS, targets, which, starts, damping, torch.zeros(batch, dtype=torch.int64),
        ka, hold, 200, 1e-6,
    )  # fmt: skip
    for name, directions, linear, converged in (
        ("native", out[0], out[1], out[5]),
        ("torch", reference.point[0], reference.point[2], reference.converged),
    ):
        angle = torch.acos((directions * true).sum(dim=-1).clamp(-1, 1))  # (B, N)
        relative = ((linear[:, 1:] - radiance).abs() / radiance).amax(dim=(1, 2))
        for b in range(batch):
            assert converged[b], f"{name}, problem {b}"
            assert angle[b].max() <= 1e-4, f"{name}, problem {b}: {angle[b].tolist()}"
            assert relative[b] <= 1e-4, f"{name}, problem {b}: {float(relative[b])}"


def test_run_lm_returns_consistent_states() -> None:
    """Unit directions, within the budget, and the cost of its own lights."""
    n_lights = 4
    targets = _targets(16, n_lights, seed=24)
    which = torch.arange(16).repeat_interleave(4)
    directions = _random_directions(64, n_lights, seed=5)
    damping = torch.full((64,), 1e-3, dtype=torch.float64)
    iterations = torch.zeros(64, dtype=torch.int64)
    out = native.run_lm(
        NORMALS, targets, which, directions, damping, iterations, 1.0, False, 150, 1e-6
    )
    moved, linear, cost, _, done, _ = out
    assert (done <= 150).all() and (done >= 1).all()
    torch.testing.assert_close(moved.norm(dim=-1), torch.ones(64, n_lights, dtype=torch.float64))
    prediction = shade(NORMALS, linear[:, 0], moved, linear[:, 1:], 1.0)
    own = 0.5 * (prediction - targets[which]).square().sum(dim=(-1, -2))
    torch.testing.assert_close(cost, own, rtol=1e-9, atol=1e-12)


def test_solve_honours_the_iteration_budget_and_carries_the_state() -> None:
    targets = _targets(4, 3, seed=7)
    which = torch.arange(4)
    directions = _random_directions(4, 3, seed=8)
    damping = torch.full((4,), 1e-3, dtype=torch.float64)
    first = native.run_lm(
        NORMALS, targets, which, directions, damping, torch.zeros(4, dtype=torch.int64),
        1.0, False, 3, 1e-6,
    )  # fmt: skip
    assert (first[4] <= 3).all()
    # Going on from the state after 3 iterations, to 10 in all, is 10 iterations at once (for
    # the problems still moving after 3: the converged flag is not carried, so a converged
    # problem would take one more, confirming step).
    resumed = native.run_lm(
        NORMALS, targets, which, first[0], first[3], first[4], 1.0, False, 10, 1e-6
    )
    at_once = native.run_lm(
        NORMALS, targets, which, directions, damping, torch.zeros(4, dtype=torch.int64),
        1.0, False, 10, 1e-6,
    )  # fmt: skip
    moving = ~first[5]
    assert moving.sum() >= 2
    torch.testing.assert_close(resumed[2][moving], at_once[2][moving], rtol=1e-9, atol=0.0)
    assert torch.equal(resumed[4][moving], at_once[4][moving])
    # No iterations: the start evaluated, unmoved and unconverged.
    none = native.run_lm(
        NORMALS, targets, which, directions, damping, torch.zeros(4, dtype=torch.int64),
        1.0, False, 0, 1e-6,
    )  # fmt: skip
    torch.testing.assert_close(none[0], directions)
    assert not none[5].any()


def test_exact_and_empty_problems() -> None:
    true = _random_directions(1, 2, seed=1)
    radiance = torch.tensor([[[1.0, 2.0, 3.0], [2.0, 1.0, 0.5]]], dtype=torch.float64)
    clean = shade(NORMALS, torch.tensor([[0.1, 0.2, 0.3]], dtype=torch.float64), true, radiance)
    targets = torch.cat((torch.zeros(1, 320, 3, dtype=torch.float64), clean))
    near = rotate(true, torch.tensor([[[0.05, -0.04], [0.03, 0.05]]], dtype=torch.float64))
    out = native.run_lm(
        NORMALS, targets, torch.arange(2), torch.cat((true, near)),
        torch.full((2,), 1e-3, dtype=torch.float64), torch.zeros(2, dtype=torch.int64),
        1.0, False, 60, 1e-6,
    )  # fmt: skip
    moved, linear, cost, _, done, converged = out
    # Nothing to fit: cost 0 and converged at once, radiances 0.
    assert cost[0] == 0 and converged[0] and done[0] == 1 and (linear[0] == 0).all()
    # An exact fit is found and stops at the goal (cost below 1e-12 of the target's).
    assert converged[1] and cost[1] <= 0.5 * 1e-12 * clean.square().sum()
    assert (moved[1] * true[0]).sum(dim=-1).min() > 1 - 1e-8


def test_greedy_starts_match_the_torch_version() -> None:
    targets = _targets(64, 4, seed=11).float()
    normals = NORMALS.float()
    subset = screening_points(normals, 60)
    coarse, coarse_normals = targets[:, subset], normals[subset]
    for ka_value in (1.0, 0.0):
        ka = _ka_tensor(ka_value, coarse)
        tables = lobe_tables(coarse_normals, ka)
        lum = luminance(coarse).unsqueeze(-1)
        first_scores = lum[..., 0] @ tables.basis
        n_lobes = tables.candidates.shape[0]
        firsts = torch.randint(0, n_lobes, (64 * 3, 1), generator=torch.Generator().manual_seed(2))
        a = _greedy_torch(firsts, lum, first_scores, tables, 4, ka, 3)
        b = _greedy_native(firsts, lum, first_scores, tables, 4, ka, 3)
        assert a.shape == b.shape == (64 * 3, 4)
        # Equal but where two lobes score within rounding of each other.
        assert (a == b).all(dim=1).double().mean() > 0.98


def test_first_lobes_match_the_torch_version() -> None:
    targets = _targets(64, 4, seed=12).float()
    normals = NORMALS.float()
    subset = screening_points(normals, 60)
    ka = _ka_tensor(1.0, targets)
    tables = lobe_tables(normals[subset], ka)
    first_scores = luminance(targets[:, subset]) @ tables.basis  # (64, Q)
    for n_starts in (1, 8):
        a = _firsts_torch(first_scores, tables.near, n_starts)
        b = native.first_lobes(first_scores, tables.near, n_starts)
        assert b.shape == (64, n_starts) and torch.equal(a, b)
    # Ties go to the first lobe, and once everything is ruled out the first lobe wins.
    flat = torch.zeros(2, 5)
    everything = torch.ones(5, 5, dtype=torch.bool)
    assert native.first_lobes(flat, everything, 3).tolist() == [[0, 0, 0], [0, 0, 0]]
    assert _firsts_torch(flat, everything, 3).tolist() == [[0, 0, 0], [0, 0, 0]]


def test_the_judge_s_errors_are_the_torch_ones() -> None:
    """``native.shade_errors`` against ``dense.dense_squared_error`` (the definition), per
    problem: lights on both sides of the normals, zero lights, and problems sharing targets;
    on the dense normals (2562: four a vector, two left) and on three (none a vector)."""
    from lightfit_torch.dense import dense_normals, dense_squared_error

    generator = torch.Generator().manual_seed(21)
    cases = ((0, 1.0, None), (1, 0.0, None), (4, 1.0, None), (9, 0.5, None), (4, 1.0, 3))
    for n_lights, ka, n_points in cases:
        normals = dense_normals(F64)[:n_points]
        targets = torch.rand(3, normals.shape[0], 3, generator=generator, dtype=F64)
        which = torch.tensor([0, 2, 2, 1, 0])
        linear = torch.rand(5, 1 + n_lights, 3, generator=generator, dtype=F64)
        directions = torch.randn(5, n_lights, 3, generator=generator, dtype=F64)
        directions = directions / directions.norm(dim=-1, keepdim=True)
        got = native.shade_errors(normals, targets, which, linear, directions, ka)
        want = dense_squared_error(
            targets[which], linear[:, 0], directions, linear[:, 1:], ka, normals
        )  # fmt: skip
        # Sums of 3 D = 7686 squares in another order: a few thousand roundings at most.
        torch.testing.assert_close(got, want, rtol=1e4 * U64, atol=0)
    with pytest.raises(ValueError, match="which must"):
        native.shade_errors(normals, targets, torch.tensor([3]), linear[:1], directions[:1], 1.0)


@pytest.mark.parametrize("n_lights", [2, 4])
def test_fit_lights_is_as_good_by_either_solver(monkeypatch, n_lights: int) -> None:
    targets = _targets(48, n_lights, seed=30 + n_lights).float()
    normals = NORMALS.float()
    ours = fit_lights(targets, normals, n_lights, backend="native")
    reference = fit_lights(targets, normals, n_lights, backend="torch")
    assert ours.directions.dtype == reference.directions.dtype == torch.float32
    # The same search: as good in the median (the winning start of a panorama may differ
    # where two minima are within rounding of each other).
    ratio = ours.rel_rmse.double() / reference.rel_rmse.double()
    assert ratio.median() <= 1.0 + 1e-3
    # Its reported error is that of its own lights.
    prediction = shade(normals, ours.ambient, ours.directions, ours.radiance)
    error = (prediction - targets).square().sum(dim=(-1, -2)).sqrt()
    torch.testing.assert_close(
        ours.rel_rmse, error / targets.square().sum(dim=(-1, -2)).sqrt(), rtol=1e-4, atol=1e-7
    )


def test_a_panorama_fits_the_same_alone_or_in_a_batch() -> None:
    targets = _targets(40, 3, seed=40).float()
    together = fit_lights(targets, NORMALS.float(), 3)
    alone = fit_lights(targets[17:18], NORMALS.float(), 3)
    assert torch.equal(together.directions[17], alone.directions[0])
    assert torch.equal(together.radiance[17], alone.radiance[0])


def test_without_a_compiler_the_torch_solver_takes_over(tmp_path) -> None:
    """A fresh process with no compiler and an empty cache: one warning, then a normal fit."""
    code = (
        "import warnings, torch\n"
        "warnings.simplefilter('always')\n"
        "from lightfit_torch import native\n"
        "from lightfit_torch.fit import fit_lights\n"
        "from lightfit_torch.frames import probe_normals\n"
        "with warnings.catch_warnings(record=True) as caught:\n"
        "    fit = fit_lights(torch.rand(3, 320, 3), probe_normals(320), 2)\n"
        "assert not native.available()\n"
        "ours = [w for w in caught if str(w.message).startswith('lightfit')]\n"
        "assert len(ours) == 1, [str(w.message) for w in ours]\n"
        "print(ours[0].message)\n"
        "assert torch.isfinite(fit.rel_rmse).all()\n"
    )
    env = {"LIGHTFIT_CACHE": str(tmp_path / "cache"), "CC": "no-such-compiler", "PATH": ""}
    done = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0, done.stderr
    assert "compiled solver unavailable" in done.stdout and "no-such-compiler" in done.stdout
    assert not (tmp_path / "cache").exists() or not list((tmp_path / "cache").glob("*.so"))


def test_the_library_is_built_once_into_the_cache(tmp_path, monkeypatch) -> None:
    """Built once, under the strict flags too (-Wall -Wextra -Werror, at -O1, on top of the
    normal flags and the tuning: the strict build of the source, at no extra compile), then
    loaded."""
    log = tmp_path / "cc.log"
    wrapper = tmp_path / "logging-cc"
    wrapper.write_text(f'#!/bin/sh\necho "$@" >> {log}\nexec cc "$@"\n')
    wrapper.chmod(0o755)
    cache = tmp_path / "cache"
    monkeypatch.setenv("LIGHTFIT_CACHE", str(cache))
    monkeypatch.setenv("CC", str(wrapper))
    # -O1: flow analysis for the warnings, in 10 s instead of the minute of -O3 (the last -O wins).
    monkeypatch.setenv("LIGHTFIT_NATIVE_CFLAGS", "-O1 -Wall -Wextra -Werror")
    monkeypatch.delenv("LIGHTFIT_LIBRARY", raising=False)
    monkeypatch.setattr(build, "_loaded", {})
    assert native.needs_build()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert native.available()
    calls = log.read_text().splitlines()
    assert len(calls) == 1, calls  # the first try, with the tuning, passed the strict flags
    strict = ("-Wall", "-Wextra", "-Werror", *build.FLAGS, *build.TUNING)
    assert all(flag in calls[0].split() for flag in strict)
    assert stat.S_IMODE(cache.stat().st_mode) == 0o700
    built = list(cache.glob("projected-*.so"))
    assert len(built) == 1 and not list(cache.glob("*.tmp")) and not list(cache.glob("tmp*"))
    assert not built[0].stat().st_mode & 0o022
    stamp = built[0].stat().st_mtime_ns
    monkeypatch.setattr(build, "_loaded", {})
    assert not native.needs_build()
    assert native.available() and native.unavailable_reason() is None
    assert built[0].stat().st_mtime_ns == stamp  # loaded, not rebuilt
    assert len(log.read_text().splitlines()) == 1
    monkeypatch.setenv("LIGHTFIT_NATIVE", "0")
    monkeypatch.setattr(build, "_loaded", {})
    assert not native.available()
    assert native.unavailable_reason() == "disabled by LIGHTFIT_NATIVE=0"


# --- the cache: a library is loaded only from this user's private directories and files ------

PLANTED = r"""
#include <stdio.h>
__attribute__((constructor)) static void planted(void) {
    FILE *f = fopen(MARKER, "w");
    if (f) { fputs("planted library ran\n", f); fclose(f); }
}
int lf_run_lm(void) { return 0; }
"""


class _Sandbox:
    """The paths and helpers of the ``sandbox`` fixture."""

    def __init__(self, tmp_path: Path, log: Path) -> None:
        self.tmp, self.log = tmp_path, log
        self.temporary = tmp_path / "tmp"
        self.shared = self.temporary / f"lightfit-{os.getuid()}"
        self.marker = tmp_path / "marker"
        self.source = tmp_path / "planted.c"
        self.source.write_text(PLANTED)

    def plant(self, path: Path) -> Path:
        """A real library at ``path`` whose constructor writes the marker file."""
        define = f'-DMARKER="{self.marker}"'
        command = ["cc", "-shared", "-fPIC", define, str(self.source), "-o", str(path)]
        subprocess.run(command, check=True, capture_output=True, timeout=60)
        return path

    def builds(self) -> list[str]:
        return self.log.read_text().splitlines() if self.log.exists() else []


@pytest.fixture
def sandbox(tmp_path, monkeypatch):
    """A fresh loader state whose "compiler" copies the real, already built library (what is
    tested is the choice of directories and files and the rebuild, not the compile), with
    the user's cache under tmp_path and tmp_path/tmp as the system's temporary directory."""
    assert native.available()
    real = build._loaded["path"]
    log = tmp_path / "builds.log"
    fake = tmp_path / "copying-cc"
    fake.write_text(
        "#!/bin/sh\n"
        'out=""\n'
        'while [ $# -gt 0 ]; do [ "$1" = "-o" ] && out="$2"; shift; done\n'
        f'echo "$out" >> {log}\n'
        f'exec cp {real} "$out"\n'
    )
    fake.chmod(0o755)
    box = _Sandbox(tmp_path, log)
    box.temporary.mkdir()
    monkeypatch.setenv("CC", str(fake))
    for name in ("LIGHTFIT_CACHE", "LIGHTFIT_LIBRARY", "LIGHTFIT_NATIVE_CFLAGS", "LIGHTFIT_NATIVE"):
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    monkeypatch.setattr(tempfile, "tempdir", str(box.temporary))
    monkeypatch.setattr(build, "_loaded", {})
    yield box
    monkeypatch.setattr(build, "_loaded", {})


def _loaded_from() -> Path:
    assert native.available(), native.unavailable_reason()
    return Path(build._loaded["path"])


def test_a_library_planted_in_the_shared_temporary_directory_is_not_loaded(
    sandbox, monkeypatch
) -> None:
    """Another user made $TMPDIR/lightfit-<uid> first (world-writable) and put a library of the
    right name in it: it is not loaded; the library is built in a fresh private directory."""
    (sandbox.tmp / "blocked").write_text("a file: the user's cache directory cannot be made")
    monkeypatch.setenv("XDG_CACHE_HOME", str(sandbox.tmp / "blocked" / "cache"))
    sandbox.shared.mkdir()
    sandbox.shared.chmod(0o777)
    planted = sandbox.plant(sandbox.shared / build._library_name())
    assert native.needs_build()
    path = _loaded_from()
    assert not sandbox.marker.exists()
    assert path.parent != sandbox.shared and path.parent.name.startswith("lightfit-")
    assert path.parent.parent == sandbox.temporary
    assert stat.S_IMODE(path.parent.stat().st_mode) == 0o700
    assert len(sandbox.builds()) == 1 and planted.exists()


def test_a_cache_directory_others_can_write_is_skipped(sandbox, monkeypatch) -> None:
    cache = sandbox.tmp / "cache"
    cache.mkdir()
    cache.chmod(0o777)
    sandbox.plant(cache / build._library_name())
    monkeypatch.setenv("LIGHTFIT_CACHE", str(cache))
    path = _loaded_from()
    assert not sandbox.marker.exists()
    assert path.parent == sandbox.shared  # the per-user temporary one, made private
    assert stat.S_IMODE(sandbox.shared.stat().st_mode) == 0o700
    assert len(sandbox.builds()) == 1


@pytest.mark.parametrize("how", ["writable by others", "a symlink"])
def test_a_library_that_fails_the_checks_is_rebuilt(sandbox, monkeypatch, how: str) -> None:
    cache = sandbox.tmp / "cache"
    cache.mkdir(mode=0o700)
    monkeypatch.setenv("LIGHTFIT_CACHE", str(cache))
    name = cache / build._library_name()
    if how == "a symlink":  # to a library that would itself pass
        elsewhere = sandbox.tmp / "elsewhere"
        elsewhere.mkdir(mode=0o700)
        name.symlink_to(sandbox.plant(elsewhere / "lib.so"))
    else:
        sandbox.plant(name).chmod(0o666)
    assert native.needs_build()
    path = _loaded_from()
    assert not sandbox.marker.exists()
    assert path == name and not path.is_symlink() and not path.stat().st_mode & 0o022
    assert len(sandbox.builds()) == 1


def test_a_new_cache_directory_is_private_whatever_the_umask(sandbox) -> None:
    previous = os.umask(0)
    try:
        path = _loaded_from()
    finally:
        os.umask(previous)
    assert path.parent == sandbox.tmp / "xdg" / "lightfit"
    assert stat.S_IMODE(path.parent.stat().st_mode) == 0o700
    assert not path.stat().st_mode & 0o077


def test_a_named_library_goes_through_the_same_checks(sandbox, monkeypatch) -> None:
    open_dir = sandbox.tmp / "open"
    open_dir.mkdir()
    open_dir.chmod(0o777)
    private = sandbox.tmp / "private"
    private.mkdir(mode=0o700)
    link = private / "link.so"
    link.symlink_to(sandbox.plant(private / "planted.so"))
    for named in (sandbox.plant(open_dir / "planted.so"), link):
        monkeypatch.setenv("LIGHTFIT_LIBRARY", str(named))
        monkeypatch.setattr(build, "_loaded", {})
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            assert not native.available()
        assert "unavailable" in native.unavailable_reason()
        assert not sandbox.marker.exists()
    assert not sandbox.builds()


# --- the boundary -----------------------------------------------------------------------------


def _problem(n_lights: int = 2, count: int = 3) -> dict:
    return dict(
        normals=NORMALS, targets=_targets(2, n_lights, seed=1),
        which=torch.tensor([0, 1, 1][:count]),
        directions=_random_directions(count, n_lights, seed=2),
        damping=torch.full((count,), 1e-3, dtype=F64),
        iterations=torch.zeros(count, dtype=torch.int64), ka=1.0, hold_ambient=False,
        until=5, tolerance=1e-6,
    )  # fmt: skip


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (dict(which=torch.tensor([0, 1, 2])), "which must index the 2 target rows"),
        (dict(which=torch.tensor([0, -1, 1])), "which must index"),
        (dict(which=torch.tensor([0.0, 1.0, 1.0])), "which must be an integer"),
        (dict(which=torch.tensor([0, 1])), "which must be"),
        (dict(directions=torch.zeros(3, 0, 3, dtype=F64)), "N (directions.shape[1])"),
        (dict(directions=torch.zeros(3, 2, 2, dtype=F64)), "directions must be"),
        (dict(directions=torch.zeros(3, 2, 3, dtype=torch.int64)), "floating point"),
        (dict(normals=NORMALS[:0]), "P (normals.shape[0])"),
        (dict(targets=torch.zeros(2, 10, 3, dtype=F64)), "targets must be (T, P, 3)"),
        (dict(targets=torch.zeros(2, 320, 3, dtype=torch.complex128)), "floating point"),
        (dict(ka=math.nan), "ka must be finite"),
        (dict(tolerance=math.inf), "tolerance must be finite"),
        (dict(until=-1), "until must be in"),
        (dict(damping=torch.full((3,), -1.0, dtype=F64)), "damping must be finite"),
        (dict(damping=torch.ones(4, dtype=F64)), "damping must be"),
        (dict(iterations=torch.full((3,), -2)), "iterations must be >= 0"),
        (dict(constants=(1e-3, 2.0, 5.0, 1e-9, 1e10, 1e-2)), "damping_down < 1"),
        (dict(constants=(1e-3, 0.2)), "constants must be the 6"),
    ],
)
def test_run_lm_refuses_bad_arguments_before_the_kernel(change, message) -> None:
    arguments = _problem()
    arguments.update(change)
    with pytest.raises(ValueError, match=re.escape(message)):
        native.run_lm(**arguments)


def test_every_entry_point_validates_its_arguments() -> None:
    a = _problem()
    with pytest.raises(ValueError, match="which must index"):
        native.linearize(
            a["normals"], a["targets"], torch.tensor([0, 5, 1]), a["directions"], 1.0, False
        )
    scores, near = torch.rand(2, 5), torch.zeros(5, 5, dtype=torch.bool)
    with pytest.raises(ValueError, match=re.escape("near must be (Q, Q)")):
        native.first_lobes(scores, near[:4], 2)
    with pytest.raises(ValueError, match="n_starts must be"):
        native.first_lobes(scores, near, -1)
    tables = (torch.eye(5, dtype=F64), torch.ones(5, dtype=F64), torch.rand(5, 5), torch.rand(5))
    targets = (torch.rand(2, 5, dtype=F64), torch.ones(2, dtype=F64), torch.rand(2, 5))
    chosen = torch.zeros(3, 2, dtype=torch.int64)
    panorama = torch.tensor([0, 1, 1])
    assert native.greedy_lobes(chosen, panorama, tables, targets, 1.0, True, 8).shape == (3, 2)
    with pytest.raises(ValueError, match="panorama must index the 2 panoramas"):
        native.greedy_lobes(chosen, torch.tensor([0, 2, 1]), tables, targets, 1.0, True, 8)
    with pytest.raises(ValueError, match=re.escape("chosen[:, 0] must index the 5 lobes")):
        native.greedy_lobes(chosen + 5, panorama, tables, targets, 1.0, True, 8)
    short = (*targets[:2], torch.rand(2, 4))
    with pytest.raises(ValueError, match=re.escape("target_scores must be (B, Q)")):
        native.greedy_lobes(chosen, panorama, tables, short, 1.0, True, 8)
    # An empty batch is fine, and gives empty results.
    empty = {k: a[k][:0] for k in ("which", "directions", "damping", "iterations")}
    assert native.run_lm(**{**a, **empty})[0].shape == (0, 2, 3)


def _plan(**change):
    """A valid probe plan for 2 cells and 2 normals, with ``change``d arguments."""
    arguments = dict(
        n_cells=2, normals=torch.eye(3, dtype=F64)[:2], edge_start=torch.tensor([0, 1, 1, 2]),
        edges=torch.tensor([-1, 0]), crossed_start=torch.tensor([0, 1, 2]),
        crossed=torch.tensor([1, 1]),
    )  # fmt: skip
    arguments.update(change)
    return native.probe_plan(**arguments)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (dict(n_cells=0), "n_cells must be in"),
        (dict(normals=torch.ones(2, 4, dtype=F64)), "normals must be (P, 3)"),
        (dict(normals=torch.full((2, 3), math.nan, dtype=F64)), "normals must be finite"),
        (dict(edges=torch.tensor([-3, 0])), "edges must be in [-2, 2)"),
        (dict(edges=torch.tensor([-1, 2])), "edges must be in [-2, 2)"),
        (dict(edges=torch.tensor([-1.0, 0.0])), "edges must be an integer"),
        (dict(crossed=torch.tensor([1, -1])), "crossed must be in [0, 2)"),
        (dict(edge_start=torch.tensor([0, 1, 2])), "edge_start must be (4,)"),
        (dict(edge_start=torch.tensor([0, 2, 1, 2])), "edge_start must ascend from 0 to 2"),
        (dict(edge_start=torch.tensor([0, 1, 1, 1])), "edge_start must ascend from 0 to 2"),
        (dict(crossed_start=torch.tensor([1, 1, 2])), "crossed_start must ascend from 0 to 2"),
    ],
)
def test_probe_plan_refuses_bad_arguments(change, message) -> None:
    with pytest.raises(ValueError, match=re.escape(message)):
        _plan(**change)


def test_probe_sums_a_plan_by_hand() -> None:
    """Normal 0 (x): cell 0 wholly lit (edges -1 then 0 around it); normal 1 (y): both cells
    crossed, clamped one by one."""
    moments = torch.zeros(1, 2, 3, 3, dtype=F64)
    moments[0, 0, :, 0] = torch.tensor([1.0, 2.0, 3.0])  # cell 0: x = (1, 2, 3) per channel
    moments[0, 0, :, 1] = torch.tensor([1.0, -1.0, 0.5])  # cell 0: y
    moments[0, 1, :, 1] = torch.tensor([-2.0, 4.0, 1.0])  # cell 1: y
    out = native.probe(moments, _plan())
    expected = torch.tensor([[[1.0, 2.0, 3.0], [1.0, 4.0, 1.5]]], dtype=F64) / math.pi
    torch.testing.assert_close(out, expected, rtol=1e-15, atol=0)
    with pytest.raises(ValueError, match=re.escape("moments must be (B, 2, 3, 3) for the plan")):
        native.probe(torch.zeros(1, 3, 3, 3, dtype=F64), _plan())
    with pytest.raises(ValueError, match="plan must be a ProbePlan"):
        native.probe(moments, None)


def test_the_probe_step_never_compiles_the_library(tmp_path) -> None:
    """Readers call the probe step: it uses the library only where it is built, and leaves the
    compile to the command (a fresh process, an empty cache: no library appears)."""
    code = (
        "import torch\n"
        "from lightfit_torch import native\n"
        "from lightfit_torch.native import build\n"
        "from lightfit_torch.frames import probe_normals\n"
        "from lightfit_torch.ibl import probe_radiance, probe_radiance_exact\n"
        "assert not native.built() and native.needs_build()\n"
        "pano, normals = torch.rand(1, 16, 32, 3), probe_normals(20)\n"
        "radiance = probe_radiance(pano, normals, cells=(16, 32))  # every pixel a cell: exact\n"
        "assert torch.allclose(radiance, probe_radiance_exact(pano, normals), rtol=1e-5)\n"
        "assert 'library' not in build._loaded\n"
    )
    env = dict(os.environ, LIGHTFIT_CACHE=str(tmp_path / "cache"), TMPDIR=str(tmp_path))
    env.pop("LIGHTFIT_LIBRARY", None)
    done = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0, done.stderr
    assert not list(tmp_path.glob("**/*.so"))


# --- the sanitizer run ------------------------------------------------------------------------

SANITIZED = r"""
import torch
from lightfit_torch import native
from lightfit_torch.frames import probe_normals
assert native.available(), native.unavailable_reason()
g = torch.Generator().manual_seed(0)
f64 = torch.float64
normals = probe_normals(80, dtype=f64)[:37]  # P not a multiple of the vector width
targets = torch.rand(3, 37, 3, generator=g, dtype=f64)
which = torch.tensor([0, 1, 2, 2, 0])
for n_lights in (1, 2, 3, 4, 5, 6, 7, 8, 10):  # every fixed-N copy, and the generic path
    for ka, hold in ((1.0, False), (0.0, True)):
        d = torch.randn(5, n_lights, 3, generator=g, dtype=f64)
        d = d / d.norm(dim=-1, keepdim=True)
        damping, done = torch.full((5,), 1e-3, dtype=f64), torch.zeros(5, dtype=torch.int64)
        out = native.run_lm(normals, targets, which, d, damping, done, ka, hold, 30, 1e-6)
        assert torch.isfinite(out[2]).all()
        assert torch.isfinite(native.linearize(normals, targets, which, d, ka, hold)[1]).all()
scores = torch.rand(3, 29, generator=g)
near = torch.rand(29, 29, generator=g) < 0.2
first = native.first_lobes(scores, near, 4)
tables = (torch.rand(29, 29, dtype=f64) + 29 * torch.eye(29, dtype=f64),
          torch.rand(29, dtype=f64), torch.rand(29, 29), torch.rand(29))
per = (torch.rand(3, 29, dtype=f64), torch.rand(3, dtype=f64), torch.rand(3, 29))
for n_lights in (1, 4, 9):
    chosen = torch.zeros(12, n_lights, dtype=torch.int64)
    chosen[:, 0] = first.reshape(-1)
    panorama = torch.arange(3).repeat_interleave(4)
    lights = native.greedy_lobes(chosen, panorama, tables, per, 0.5, n_lights % 2 == 0, 37)
    assert ((lights >= 0) & (lights < 29)).all()
from lightfit_torch import ibl
for h, w, normals in ((64, 128, probe_normals(80)[:37]), (37, 70, probe_normals(20))):
    grid = ibl._grid_shape(h, w, ibl.DEFAULT_CELLS)
    operator = ibl._probe_operator(h, w, grid, normals.double(), f64, torch.device("cpu"))
    moments = torch.randn(3, grid[0] * grid[1], 3, 3, generator=g, dtype=f64)
    assert torch.allclose(operator.native_product(moments), operator.torch_product(moments))
from lightfit_torch.dense import dense_squared_error
at = probe_normals(80, dtype=f64)[:37]
truth = torch.rand(3, 37, 3, generator=g, dtype=f64)
lights = torch.randn(5, 3, 3, generator=g, dtype=f64)
lights = lights / lights.norm(dim=-1, keepdim=True)
linear = torch.rand(5, 4, 3, generator=g, dtype=f64)
errors = native.shade_errors(at, truth, which, linear, lights, 1.0)
assert torch.allclose(errors, dense_squared_error(
    truth[which], linear[:, 0], lights, linear[:, 1:], 1.0, at))
from lightfit_torch import split
from lightfit_torch.frames import equirect_directions
for h in (1, 2, 64):  # a sketch of one row, and sources through the poles and the seam
    sketch = split.PanoramaSketch(h, 2 * h)
    planes = torch.rand(3, h, 2 * h, generator=g).numpy()
    planes[:, 0, :3] = planes[:, -1, -1] = planes[:, -1, 0] = 500.0
    sketch.add(planes, 0)
    lum = sketch.image().mean(dim=-1)
    d = torch.randn(6, 3, generator=g, dtype=f64)
    at = equirect_directions(h, 2 * h, dtype=f64)
    d[0], d[1] = at[0, 1], at[-1, -1] + at[-1, 0]  # at the spots
    d = d / d.norm(dim=-1, keepdim=True)
    for a, b in zip(split.sketch_sizes(d, lum, compiled=True),
                    split.sketch_sizes(d, lum, compiled=False)):
        assert a.source == b.source and abs(a.angle_deg - b.angle_deg) <= 1e-9 * b.angle_deg
print("sanitized run clean")
"""


@pytest.mark.skipif(
    os.environ.get("LIGHTFIT_SANITIZE") != "1",
    reason="the AddressSanitizer/UBSan build and run of the kernel (minutes): make check-native",
)
def test_the_kernel_runs_clean_under_address_and_undefined_behaviour_sanitizers(tmp_path) -> None:
    """Every entry point, at every light count the kernel has a copy for and the generic path,
    under ASan and UBSan (any report aborts the run), loaded through the same checks."""
    compiler = os.environ.get("CC") or "cc"
    runtimes = []
    for name in ("libasan.so", "libubsan.so"):
        done = subprocess.run(
            [compiler, f"-print-file-name={name}"], capture_output=True, text=True
        )
        if not os.path.isabs(done.stdout.strip()):
            pytest.skip(f"{compiler} has no {name}")
        runtimes.append(done.stdout.strip())
    library = tmp_path / "projected-sanitized.so"
    flags = [f for f in build.FLAGS if f != "-O3"] + list(build.TUNING)
    command = [
        compiler, "-O1", "-g", "-fsanitize=address,undefined", "-fno-sanitize-recover=all",
        "-fno-omit-frame-pointer", "-Wall", "-Wextra", "-Werror", *flags,
        *map(str, build.SOURCES), "-o", str(library), "-lm",
    ]  # fmt: skip
    subprocess.run(command, check=True, timeout=1800)
    env = dict(
        os.environ,
        LD_PRELOAD=" ".join(runtimes),
        LIGHTFIT_LIBRARY=str(library),
        ASAN_OPTIONS="detect_leaks=0",
        UBSAN_OPTIONS="halt_on_error=1:print_stacktrace=1",
    )
    done = subprocess.run(
        [sys.executable, "-c", SANITIZED], env=env, capture_output=True, text=True, timeout=900
    )
    assert done.returncode == 0, done.stderr[-4000:]
    assert "sanitized run clean" in done.stdout
    assert "runtime error" not in done.stderr and "AddressSanitizer" not in done.stderr


def test_an_unwritable_cache_falls_back_to_a_temporary_directory(tmp_path) -> None:
    blocked = tmp_path / "a-file"
    blocked.write_text("not a directory")
    code = (
        "import warnings\n"
        "warnings.simplefilter('error')\n"
        "from lightfit_torch import native\n"
        "assert native.available()\n"
    )
    env = dict(os.environ, XDG_CACHE_HOME=str(blocked / "cache"), TMPDIR=str(tmp_path / "tmp"))
    env.update(QUICK_BUILD)
    env.pop("LIGHTFIT_CACHE", None)
    (tmp_path / "tmp").mkdir()
    done = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=900
    )
    assert done.returncode == 0, done.stderr
    assert len(list((tmp_path / "tmp").glob("lightfit-*/projected-*.so"))) == 1


def test_a_compiler_that_refuses_the_tuning_still_builds_it(tmp_path) -> None:
    """Some compilers reject -march=native: the build is retried without the tuning flags."""
    fake = tmp_path / "picky-cc"
    fake.write_text(
        "#!/bin/sh\n"
        'for a in "$@"; do\n'
        '  [ "$a" = "-march=native" ] && { echo "unsupported" >&2; exit 1; }\n'
        "done\n"
        'exec cc "$@"\n'
    )
    fake.chmod(0o755)
    code = (
        "import warnings\n"
        "warnings.simplefilter('error')\n"
        "import torch\n"
        "from lightfit_torch import native\n"
        "from lightfit_torch.fit import fit_lights\n"
        "from lightfit_torch.frames import probe_normals\n"
        "assert native.available()\n"
        "fit = fit_lights(torch.rand(4, 320, 3), probe_normals(320), 2)\n"
        "assert torch.isfinite(fit.rel_rmse).all()\n"
    )
    env = dict(os.environ, CC=str(fake), LIGHTFIT_CACHE=str(tmp_path / "cache"), **QUICK_BUILD)
    done = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=900
    )
    assert done.returncode == 0, done.stderr
    assert len(list((tmp_path / "cache").glob("projected-*.so"))) == 1
