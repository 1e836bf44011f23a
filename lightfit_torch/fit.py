r"""Fitting ambient + N lights to probe radiances (step 2): the public API.

Problem, per panorama (METHOD.md eqs. 4-9), with the model of :mod:`lightfit_torch.model`:

.. math::

    \min_{A \ge 0,\, S \ge 0,\, d_k \in S^2}\;
        \tfrac12 \sum_{p,c} \big(k_a A_c + \textstyle\sum_k S_{kc}\, \ell(n_p; d_k)
        - L_{pc}\big)^2

with :math:`\ell(n; d) = \max(0, n \cdot d)` for the default model. The stages, one module
each:

- ``starts``: start directions from the targets (greedy matching pursuit, scattered starts);
- ``search``: screening of every start on a subset of the probe points, refinement of the
  best on every point, the best of each panorama kept;
- ``driver``: the one Levenberg-Marquardt loop (damping, decision, stopping rule);
- ``projection``: the variable-projection problem the search solves (the radiances from a
  non-negative least-squares solve at every point, the driver moving the directions), its
  derivatives by ``torch.func``;
- ``backends``: ``torch`` (the definition, on the targets' device) or ``native`` (a compiled
  kernel of the same step, on the CPU);
- ``refine``: the full problem of the paper (all 3 + 5N unknowns), for :func:`refine_lights`,
  the fixed-iteration polish that ``refine.onnx`` exports.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import NamedTuple

import torch

from lightfit_torch.dense import dense_normals as default_dense_normals
from lightfit_torch.dense import dense_rel_rmse
from lightfit_torch.errors import LightfitError
from lightfit_torch.limits import MAX_LIGHTS
from lightfit_torch.model import DIRECTIONAL, LightModel, shade
from lightfit_torch.solver import driver
from lightfit_torch.solver.backends import choose
from lightfit_torch.solver.full import FullProblem
from lightfit_torch.solver.linalg import cholesky_solve
from lightfit_torch.solver.search import GROW_AFTER, Effort, Judge, search, search_effort
from lightfit_torch.solver.starts import grown_start, initial_lights, ka_tensor

__all__ = [
    "LightFit",
    "RefineResult",
    "fit_lights",
    "initial_lights",
    "refine_lights",
    "rel_rmse",
]


@dataclass
class LightFit:
    """Fitted lights of B panoramas.

    Attributes:
        ambient: (B, 3) ambient RGB radiance, >= 0.
        directions: (B, N, 3) unit vectors towards the lights, world frame (+Y up).
        radiance: (B, N, 3) RGB radiance of each light, >= 0 (unsorted).
        rel_rmse: (B,) ||shade - targets|| / ||targets|| over probe points and channels.
        iterations: (B,) Levenberg-Marquardt iterations run for the chosen start.
        converged: (B,) whether the stopping rule was met before ``max_iterations``.
        shape: (B, N, E) the shape parameters of a model that has them (E = 0 by default).
        backend: the backend that ran (``torch`` or ``native``).
    """

    ambient: torch.Tensor
    directions: torch.Tensor
    radiance: torch.Tensor
    rel_rmse: torch.Tensor
    iterations: torch.Tensor
    converged: torch.Tensor
    shape: torch.Tensor | None = None
    backend: str = "torch"


class RefineResult(NamedTuple):
    """Result of :func:`refine_lights`: shapes as in :class:`LightFit`."""

    ambient: torch.Tensor
    directions: torch.Tensor
    radiance: torch.Tensor
    rel_rmse: torch.Tensor


def rel_rmse(prediction: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
    """||prediction - targets|| / ||targets|| over the last two dims; 0 where both are 0.

    Args:
        prediction, targets: (..., P, 3).

    Returns:
        (...) relative RMS error.
    """
    return _relative((prediction - targets).square().sum(dim=(-1, -2)).sqrt(), targets)


def _relative(error: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
    """error / ||targets|| (norms over the last two dims, in error's dtype); error where the
    targets are 0."""
    scale = targets.to(error.dtype).square().sum(dim=(-1, -2)).sqrt()
    tiny = torch.finfo(targets.dtype).tiny
    return torch.where(scale > tiny, error / scale.clamp_min(tiny), error)


def fit_lights(
    targets: torch.Tensor,
    normals: torch.Tensor,
    n_lights: int,
    ka: float | torch.Tensor = 1.0,
    *,
    backend: str = "auto",
    model: LightModel = DIRECTIONAL,
    effort: Effort | None = None,
    starts: torch.Tensor | None = None,
    warm_starts: torch.Tensor | None = None,
    dense_targets: torch.Tensor | None = None,
    dense_normals: torch.Tensor | None = None,
    **overrides: int | float,
) -> LightFit:
    """Fit ambient + N lights to the probe radiances of B panoramas at once.

    Args:
        targets: (B, P, 3) true probe radiances (``ibl.probe_radiance``), linear, on any
            device; the fit runs there (``backend="torch"``) and in their dtype.
        normals: (P, 3) unit probe normals, world frame (``frames.probe_normals``).
        n_lights: N >= 1.
        ka: ambient coefficient (METHOD.md); 0 fits lights only, and the ambient is 0.
        backend: ``auto`` (the compiled kernel for the default model on CPU targets where it
            builds, else torch), ``torch`` or ``native`` (see ``backends``).
        model: the light model (``model.LightModel``); the default is directional lights.
        effort: the search effort (default :func:`search.search_effort` of N). Beyond
            ``GROW_AFTER`` lights of the default model, without explicit starts, the fit of
            N - 1 lights is made first and grown by one (``starts.grown_start``) as a further
            start, so the fitted error falls with N (the fits of fewer lights use the default
            effort of their N).
        starts: optional explicit start directions (B, S, N, 3) instead of the greedy and
            scattered starts.
        warm_starts: optional start directions (B, W, N, 3) searched besides the others
            (``count`` passes the lights of N - 1 and one more where the residual is largest).
        dense_targets: optional (B, D, 3) true probe radiances at ``dense_normals`` (D, 3),
            default ``dense.dense_normals()`` (``pipeline.Prepared.dense_targets``). The
            refined start with the lowest dense error wins (``search.Judge``), and where a fit
            of N is grown from N - 1, it is kept only if its dense error is no higher either;
            so the dense error, too, never rises with N.
        overrides: fields of :class:`search.Effort` to change (e.g. ``keep=8``).

    Returns:
        :class:`LightFit` of the best start of each panorama.

    Raises:
        LightfitError: shapes, light count, ka or backend out of range, or non-finite targets.
    """
    _check_problem(targets, normals, n_lights)
    ka = ka_tensor(ka, targets)
    ran = choose(backend, targets, model)
    effort = search_effort(n_lights) if effort is None else effort
    try:
        effort = replace(effort, **overrides)
    except TypeError as error:
        raise LightfitError(f"fit_lights: {error}") from None
    judge = None
    if dense_targets is not None:
        if dense_normals is None:
            dense_normals = default_dense_normals(targets.dtype).to(targets.device)
        want = (targets.shape[0], dense_normals.shape[0], 3)
        if dense_normals.dim() != 2 or dense_targets.shape != want:
            raise LightfitError(
                f"expected dense_targets of shape {want} and dense_normals (D, 3), got "
                f"{tuple(dense_targets.shape)} and {tuple(dense_normals.shape)}"
            )
        judge = Judge(dense_normals, dense_targets)
    for name, given in (("starts", starts), ("warm_starts", warm_starts)):
        if given is not None and (given.dim() != 4 or given.shape[0] != targets.shape[0]
                                  or given.shape[2:] != (n_lights, 3)):  # fmt: skip
            raise LightfitError(
                f"expected {name} of shape ({targets.shape[0]}, S, {n_lights}, 3), "
                f"got {tuple(given.shape)}"
            )
    normals = normals.to(targets.dtype)
    fewer = None
    if n_lights > GROW_AFTER and starts is None and warm_starts is None and model is DIRECTIONAL:
        fewer = fit_lights(
            targets, normals, n_lights - 1, ka, backend=ran, dense_targets=dense_targets,
            dense_normals=dense_normals, **overrides,
        )  # fmt: skip
        warm_starts = grown_start(
            targets, normals, fewer.ambient, fewer.directions, fewer.radiance, ka
        )
    found = search(
        ran, targets, normals, n_lights, ka, effort, model, starts, warm_starts, judge
    )  # fmt: skip
    dtype = targets.dtype
    # The driver's cost is half the squared residual on every point (in double precision in
    # the kernel): the error without shading the panoramas again.
    error = (2.0 * found.cost.double()).clamp_min(0.0).sqrt()
    fit = LightFit(
        ambient=found.linear[:, 0].to(dtype),
        directions=found.directions.to(dtype),
        radiance=found.linear[:, 1:].to(dtype),
        rel_rmse=_relative(error, targets).to(dtype),
        iterations=found.iterations,
        converged=found.converged,
        shape=found.shape.to(dtype),
        backend=ran,
    )
    if fewer is None:
        return fit
    worse = _worse(fit.rel_rmse, fewer.rel_rmse)  # (B,)
    if judge is not None:
        worse |= _worse(_dense(fit, judge, ka), _dense(fewer, judge, ka))
    return _no_worse(fit, fewer, warm_starts[:, 0, -1], worse)


def _worse(error: torch.Tensor, before: torch.Tensor) -> torch.Tensor:
    """Where ``error`` is above ``before``, or failed (NaN) where ``before`` did not."""
    return (error > before) | (error.isnan() & ~before.isnan())


def _dense(fit: LightFit, judge: Judge, ka: torch.Tensor) -> torch.Tensor:
    return dense_rel_rmse(
        judge.targets, fit.ambient, fit.directions, fit.radiance, ka, judge.normals
    )  # fmt: skip


def _no_worse(
    fit: LightFit, fewer: LightFit, new_direction: torch.Tensor, worse: torch.Tensor
) -> LightFit:
    """The fit of N, or where it is ``worse`` (B,) (on the fitting points: the grown start
    lost its lead in the screening on a subset of them; or between them, by the dense error),
    the fit of N - 1 with one more light at zero radiance, which has exactly its errors: the
    errors never rise with N."""
    directions = torch.cat((fewer.directions, new_direction.unsqueeze(1)), dim=1)
    radiance = torch.cat((fewer.radiance, torch.zeros_like(fewer.radiance[:, :1])), dim=1)
    pick = worse.view(-1, 1, 1)
    return LightFit(
        ambient=torch.where(worse.view(-1, 1), fewer.ambient, fit.ambient),
        directions=torch.where(pick, directions.to(fit.directions.dtype), fit.directions),
        radiance=torch.where(pick, radiance, fit.radiance),
        rel_rmse=torch.where(worse, fewer.rel_rmse, fit.rel_rmse),
        iterations=torch.where(worse, fewer.iterations, fit.iterations),
        converged=torch.where(worse, fewer.converged, fit.converged),
        shape=fit.shape,
        backend=fit.backend,
    )


def _check_problem(targets: torch.Tensor, normals: torch.Tensor, n_lights: int) -> None:
    if targets.dim() != 3 or targets.shape[-1] != 3:
        raise LightfitError(f"expected targets of shape (B, P, 3), got {tuple(targets.shape)}")
    if normals.dim() != 2 or normals.shape != (targets.shape[1], 3):
        raise LightfitError(
            f"expected normals of shape ({targets.shape[1]}, 3), got {tuple(normals.shape)}"
        )
    if normals.device != targets.device:
        raise LightfitError(
            f"expected normals on the targets' device {targets.device}, got {normals.device}"
        )
    if not isinstance(n_lights, int) or not 1 <= n_lights <= MAX_LIGHTS:
        raise LightfitError(f"expected n_lights from 1 to {MAX_LIGHTS}, got {n_lights}")
    if not targets.is_floating_point():
        raise LightfitError(f"expected floating-point targets, got {targets.dtype}")
    # Extremes, not an elementwise mask: NaN propagates through both, and a tenth of the cost.
    if targets.numel() and not bool(
        torch.isfinite(targets.amax()) & torch.isfinite(targets.amin())
    ):
        raise LightfitError("targets hold NaN or infinite values")


def refine_lights(
    targets: torch.Tensor,
    normals: torch.Tensor,
    ambient: torch.Tensor,
    directions: torch.Tensor,
    radiance: torch.Tensor,
    ka: float | torch.Tensor = 1.0,
    iterations: int = 20,
    solve: driver.LinearSolve = cholesky_solve,
) -> RefineResult:
    """A fixed number of driver steps on all 3 + 5N unknowns from a given start.

    No data-dependent Python control flow: the function traces as it is (the ONNX
    estimator exports it with an unrolled Cholesky ``solve``). The stopping rule of the
    driver freezes a problem once it has converged (tolerance 1e-6; no exact-fit goal).

    Args:
        targets: (B, P, 3) probe radiances; normals: (P, 3) unit probe normals.
        ambient: (B, 3), directions: (B, N, 3) unit vectors, radiance: (B, N, 3): the start.
        ka: ambient coefficient, a float or a (1,) tensor.
        iterations: number of iterations.
        solve: ``solve(A (B, n, n), rhs (B, n)) -> x (B, n)`` for SPD A, non-finite where
            it fails (the ONNX export passes an unrolled Cholesky).

    Returns:
        the refined lights and their rel_rmse (B,).
    """
    ka = torch.as_tensor(ka, dtype=targets.dtype, device=targets.device).reshape(1, 1)
    targets_t = targets.transpose(-1, -2)
    problem = FullProblem(targets_t, normals.T, ka, torch.zeros_like(targets_t[:, 0, 0]))
    start = (ambient.clamp_min(0.0), directions, radiance.clamp_min(0.0))
    state = driver.start(problem, start)
    for _ in range(iterations):
        state = driver.step(state, problem, 1e-6, solve)
    ambient, directions, radiance = state.point
    prediction = shade(normals, ambient, directions, radiance, ka)
    return RefineResult(ambient, directions, radiance, rel_rmse(prediction, targets))
