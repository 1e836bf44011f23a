r"""The batched solver: ambient + N directional lights fitted to probe radiances (step 2).

Problem, per panorama (METHOD.md eqs. 4-9), with the model of :func:`lightfit_torch.model.shade`:

.. math::

    \min_{A \ge 0,\, S \ge 0,\, d_k \in S^2}\;
        \tfrac12 \sum_{p,c} \big(k_a A_c + \textstyle\sum_k S_{kc} \max(0, n_p \cdot d_k)
        - L_{pc}\big)^2

Unknowns: the ambient A (3), the light radiances S (N x 3) and the directions d_k, each moved
on the sphere through two tangent coordinates (an exponential map about the current d_k, so
there is no pole singularity): 3 + 5N in all, as in the paper.

Jacobian. Write :math:`\Phi = [k_a \mathbf 1, C]` (P x (1+N)) with
:math:`C_{pk} = \max(0, n_p\cdot d_k)`, and :math:`G_{p,(a,k)} = [n_p \cdot d_k > 0]\,
(n_p \cdot t_{ka})` for the tangents :math:`t_{k1}, t_{k2}` of :math:`d_k`. The residual of
channel c is linear in :math:`(A_c, S_{\cdot c})` with Jacobian :math:`\Phi`, and its
derivative in tangent coordinate (a, k) is :math:`S_{kc} G_{\cdot,(a,k)}`. Every block of
:math:`J^\top J` and :math:`J^\top r` therefore comes from the small Gram matrix of
:math:`X = [\Phi, G]` (P x (1 + 3N)) and from :math:`X^\top R`: the 3P x (3 + 5N) Jacobian is
never formed (:func:`normal_equations`; ``tests/test_fit.py`` checks it against
``torch.func.jacfwd`` in float64).

Solvers. :func:`fit_lights` solves by variable projection (``projected``): the ambient and
radiances come from a non-negative least-squares solve at every trial point, and
Levenberg-Marquardt moves only the 2N direction angles, with Kaufman's Gauss-Newton matrix
(the Schur complement of the linear block of the system below). It runs as a compiled kernel
(``native``: the same solver problem by problem, several times faster) where a C compiler is
at hand, else batched in torch (``projected.solve``, the reference the kernel is tested
against). :func:`refine_lights`, the fixed-iteration polish that ``fit.onnx`` exports, runs
Levenberg-Marquardt on all 3 + 5N unknowns, as the paper does; all share the stopping rule
and the damping schedule.

Step (of :func:`refine_lights`). Levenberg-Marquardt on the Jacobi-scaled normal equations,
:math:`(\hat H + \lambda I)\,y = -\hat g`, with one damping :math:`\lambda` per panorama.
Non-negativity by projection with an active set: a radiance at zero whose gradient points
below zero is held fixed for the step, and every step is clipped at zero. A step is kept if
it lowers the cost (then :math:`\lambda \leftarrow \lambda/5`), else it is dropped
(:math:`\lambda \leftarrow 5\lambda`); a failed Cholesky factorisation counts as a dropped
step.

Stopping rule, per panorama: converged when a kept step with little damping
(:math:`\lambda \le 10^{-2}`) lowers the cost by less than ``tolerance`` times the cost; when
a dropped step's predicted gain is below ``tolerance`` times the cost (nothing left to gain in
this precision); when the cost falls below ``tolerance**2`` times
:math:`\tfrac12\lVert L\rVert^2` (an exact fit); or when :math:`\lambda` exceeds 1e10 (no
step lowers the cost: a stationary point). Otherwise after ``max_iterations``.

Starts. The problem has local minima (several windows, several softboxes). Starts come from
the targets themselves by a greedy matching pursuit over a dictionary of clamped-cosine
lobes (642 candidate directions): start s takes the s-th strongest lobe (at least 25 degrees
from the lobes of earlier starts) as its first light and adds the others greedily; more starts
scatter their directions at random (seeded). Every light starts with some radiance, or it
would have no direction gradient. The starts are screened for ``prune_after`` iterations on
an even subset of the probe points (only the better half after ``halve_after``), then the
``keep`` best of each panorama are refined on every point (:func:`_search`).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass, fields
from typing import NamedTuple

import torch

from lightfit_torch import native
from lightfit_torch.errors import LightfitError
from lightfit_torch.frames import icosphere, luminance, tangent_basis
from lightfit_torch.model import shade
from lightfit_torch.projected import (
    DAMPING_START,
    decide,
    jacobi_scale,
    where_accepted,
)
from lightfit_torch.projected import rotate as _rotate
from lightfit_torch.projected import solve as projected_solve

__all__ = [
    "LightFit",
    "RefineResult",
    "fit_lights",
    "initial_lights",
    "normal_equations",
    "refine_lights",
    "rel_rmse",
]

Solver = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]

# Lobes of the start dictionary: vertices of a 3-times subdivided icosahedron (~8 degrees apart).
START_DICTIONARY_SUBDIVISIONS = 3
START_SEPARATION_COS = 0.906  # cos(25 degrees)
ALIVE_FRACTION = 2.0
_SMALLEST_BLOCK = 32  # panoramas (torch solver)
_NATIVE_BLOCK = 256  # panoramas (compiled solver): bounds the starts' (B, Q) score tables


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
    """

    ambient: torch.Tensor
    directions: torch.Tensor
    radiance: torch.Tensor
    rel_rmse: torch.Tensor
    iterations: torch.Tensor
    converged: torch.Tensor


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


def normal_equations(
    targets: torch.Tensor,
    normals: torch.Tensor,
    ambient: torch.Tensor,
    directions: torch.Tensor,
    radiance: torch.Tensor,
    ka: float | torch.Tensor = 1.0,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Gauss-Newton normal equations of the fit at the given lights, without forming J.

    Unknowns are ordered channel by channel, ``[A_c, S_1c .. S_Nc]`` for c = R, G, B, then the
    tangent coordinates of the directions, first along ``t1`` of every light, then along
    ``t2`` (tangents from ``frames.tangent_basis``, moved by the exponential map ``_rotate``).

    Args:
        targets: (B, P, 3) probe radiances to match.
        normals: (P, 3) unit probe normals.
        ambient: (B, 3); directions: (B, N, 3) unit; radiance: (B, N, 3).
        ka: ambient coefficient.

    Returns:
        hessian (B, 3 + 5N, 3 + 5N) = J^T J, gradient (B, 3 + 5N) = J^T r and
        cost (B,) = 0.5 ||r||^2, with r = shade(...) - targets.
    """
    ka = torch.as_tensor(ka, dtype=targets.dtype, device=targets.device).reshape(1, 1)
    return _normal_equations(
        targets.transpose(-1, -2), normals.T, ambient, directions, radiance, ka
    )


def _normal_equations(
    targets_t: torch.Tensor,
    normals_t: torch.Tensor,
    ambient: torch.Tensor,
    directions: torch.Tensor,
    radiance: torch.Tensor,
    ka: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """:func:`normal_equations` on transposed targets (B, 3, P) and normals (3, P), ka (1, 1).

    Everything large is laid out with the P probe points innermost, so that the masks and
    products run over long contiguous rows.
    """
    batch, n_lights, _ = directions.shape
    n_points = normals_t.shape[-1]
    t1, t2 = tangent_basis(directions)
    # One product gives n.d, n.t1 and n.t2; one mask makes X^T = [C, G1, G2]^T (B, 3N, P).
    design = torch.cat((directions, t1, t2), dim=1) @ normals_t
    lit = (design[:, :n_lights] > 0).to(targets_t.dtype)
    # Out of place: the ONNX tracer drops an in-place product through a view.
    design = (
        design.view(batch, 3, n_lights * n_points) * lit.view(batch, 1, n_lights * n_points)
    ).view(batch, 3 * n_lights, n_points)
    cosines = design[:, :n_lights]
    residual = torch.baddbmm(
        (ka * ambient).unsqueeze(-1) - targets_t, radiance.transpose(-1, -2), cosines
    )  # (B, 3, P) = shade(...) - targets, transposed
    gram = design @ design.transpose(-1, -2)  # (B, 3N, 3N)
    design_r = design @ residual.transpose(-1, -2)  # (B, 3N, 3)
    column_sums = design.sum(dim=-1)  # (B, 3N): the ambient column's products, over ka
    residual_sums = residual.sum(dim=-1)  # (B, 3)

    n_lin = 1 + n_lights
    k_ll = torch.cat(
        (
            torch.cat(
                (ka.expand(batch, 1, 1) ** 2 * n_points, ka * column_sums[:, None, :n_lights]), -1
            ),
            torch.cat((ka * column_sums[:, :n_lights, None], gram[:, :n_lights, :n_lights]), -1),
        ),
        dim=1,
    )  # (B, 1+N, 1+N): Gram of [ka 1, C]
    k_la = torch.cat((ka * column_sums[:, None, n_lights:], gram[:, :n_lights, n_lights:]), dim=1)
    s_rep = radiance.repeat(1, 2, 1)  # (B, 2N, 3): S_k for each angle unknown
    eye3 = torch.eye(3, dtype=targets_t.dtype, device=targets_t.device)
    h_ll = torch.einsum("cd,bij->bcidj", eye3, k_ll).reshape(batch, 3 * n_lin, 3 * n_lin)
    h_la = (k_la.unsqueeze(1) * s_rep.transpose(-1, -2).unsqueeze(-2)).reshape(
        batch, 3 * n_lin, 2 * n_lights
    )
    h_aa = gram[:, n_lights:, n_lights:] * (s_rep @ s_rep.transpose(-1, -2))
    hessian = torch.cat(
        (torch.cat((h_ll, h_la), dim=-1), torch.cat((h_la.transpose(-1, -2), h_aa), dim=-1)),
        dim=-2,
    )
    g_lin = (
        torch.cat(((ka * residual_sums).unsqueeze(1), design_r[:, :n_lights]), dim=1)
        .transpose(-1, -2)
        .reshape(batch, 3 * n_lin)
    )
    g_ang = (design_r[:, n_lights:] * s_rep).sum(dim=-1)
    gradient = torch.cat((g_lin, g_ang), dim=-1)
    cost = 0.5 * residual.square().sum(dim=(-1, -2))
    return hessian, gradient, cost


def cholesky_solve(matrix: torch.Tensor, rhs: torch.Tensor) -> torch.Tensor:
    """Solve SPD systems (B, n, n) x = (B, n); NaN where the factorisation fails."""
    factor, info = torch.linalg.cholesky_ex(matrix)
    x = torch.cholesky_solve(rhs.unsqueeze(-1), factor).squeeze(-1)
    return torch.where((info == 0).unsqueeze(-1), x, torch.full_like(x, float("nan")))


@dataclass
class _State:
    ambient: torch.Tensor  # (B, 3)
    directions: torch.Tensor  # (B, N, 3)
    radiance: torch.Tensor  # (B, N, 3)
    hessian: torch.Tensor  # (B, n, n)
    gradient: torch.Tensor  # (B, n)
    cost: torch.Tensor  # (B,)
    damping: torch.Tensor  # (B,)
    converged: torch.Tensor  # (B,) bool
    iterations: torch.Tensor  # (B,) int


def _start_state(targets, normals, ambient, directions, radiance, ka) -> _State:
    """State at a start; targets (B, 3, P) and normals (3, P) transposed, ka (1, 1)."""
    hessian, gradient, cost = _normal_equations(targets, normals, ambient, directions, radiance, ka)
    batch = targets.shape[0]
    return _State(
        ambient, directions, radiance, hessian, gradient, cost,
        damping=torch.full((batch,), DAMPING_START, dtype=targets.dtype, device=targets.device),
        converged=torch.zeros(batch, dtype=torch.bool, device=targets.device),
        iterations=torch.zeros(batch, dtype=torch.int64, device=targets.device),
    )  # fmt: skip


def _iterate(
    state: _State,
    targets: torch.Tensor,
    normals: torch.Tensor,
    ka: torch.Tensor,
    solve: Solver,
    tolerance: float,
    target_cost: torch.Tensor,
) -> _State:
    """One Levenberg-Marquardt iteration for every problem; converged problems stay put.

    Takes targets (B, 3, P) and normals (3, P) transposed, ka (1, 1), as ``_start_state``.
    """
    batch, n_lights, _ = state.directions.shape
    n_lin = 3 * (1 + n_lights)
    dtype = targets.dtype
    linear = torch.cat((state.ambient.unsqueeze(-2), state.radiance), dim=-2)  # (B, 1+N, 3)
    x_lin = linear.transpose(-1, -2).reshape(batch, n_lin)  # channel-major, as the unknowns
    hessian, gradient = state.hessian, state.gradient

    # Active set: a radiance at zero whose gradient pushes it below zero is held; with ka = 0
    # the ambient is not an unknown at all.
    held_lin = (x_lin <= 0) & (gradient[:, :n_lin] > 0)
    ambient_slot = torch.arange(n_lin, device=targets.device) % (1 + n_lights) == 0
    held_lin = held_lin | (ambient_slot & (ka.reshape(-1, 1) == 0))
    free = torch.cat((~held_lin, torch.ones_like(gradient[:, n_lin:], dtype=torch.bool)), dim=-1)
    free_f = free.to(dtype)
    eye = torch.eye(hessian.shape[-1], dtype=dtype, device=targets.device)

    scale = jacobi_scale(hessian) * free_f
    scaled = hessian * scale.unsqueeze(-1) * scale.unsqueeze(-2)
    system = scaled + eye * (state.damping.view(batch, 1, 1) + (1.0 - free_f).unsqueeze(-1))
    step = -scale * solve(system, scale * gradient)

    trial_lin = (x_lin + step[:, :n_lin]).clamp_min(0.0)
    trial_linear = trial_lin.reshape(batch, 3, 1 + n_lights).transpose(-1, -2)
    trial_ambient, trial_radiance = trial_linear[:, 0], trial_linear[:, 1:]
    trial_directions = _rotate(state.directions, step[:, n_lin:].reshape(batch, 2, n_lights))
    t_hessian, t_gradient, t_cost = _normal_equations(
        targets, normals, trial_ambient, trial_directions, trial_radiance, ka
    )

    accept, cost, damping, converged = decide(
        step, t_cost, state.cost, gradient, hessian, state.damping, state.converged,
        target_cost, tolerance,
    )  # fmt: skip

    return _State(
        ambient=where_accepted(accept, trial_ambient, state.ambient),
        directions=where_accepted(accept, trial_directions, state.directions),
        radiance=where_accepted(accept, trial_radiance, state.radiance),
        hessian=where_accepted(accept, t_hessian, hessian),
        gradient=where_accepted(accept, t_gradient, gradient),
        cost=cost,
        damping=damping,
        converged=converged,
        iterations=state.iterations + (~state.converged).to(state.iterations.dtype),
    )


def _check_problem(targets: torch.Tensor, normals: torch.Tensor, n_lights: int) -> None:
    if targets.dim() != 3 or targets.shape[-1] != 3:
        raise LightfitError(f"expected targets of shape (B, P, 3), got {tuple(targets.shape)}")
    if normals.dim() != 2 or normals.shape != (targets.shape[1], 3):
        raise LightfitError(
            f"expected normals of shape ({targets.shape[1]}, 3), got {tuple(normals.shape)}"
        )
    if not isinstance(n_lights, int) or n_lights < 1:
        raise LightfitError(f"expected n_lights >= 1, got {n_lights}")
    # Extremes, not an elementwise mask: NaN propagates through both, and a tenth of the cost.
    if targets.numel() and not (torch.isfinite(targets.amax()) & torch.isfinite(targets.amin())):
        raise LightfitError("targets hold NaN or infinite values")


def _ka_tensor(ka: float | torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    ka = torch.as_tensor(ka, dtype=like.dtype, device=like.device).reshape(-1)
    if ka.numel() != 1 or not torch.isfinite(ka).all() or (ka < 0).any():
        raise LightfitError(f"expected ka to be one finite number >= 0, got {ka.tolist()}")
    return ka


def refine_lights(
    targets: torch.Tensor,
    normals: torch.Tensor,
    ambient: torch.Tensor,
    directions: torch.Tensor,
    radiance: torch.Tensor,
    ka: float | torch.Tensor = 1.0,
    iterations: int = 20,
    solve: Solver | None = None,
) -> RefineResult:
    """A fixed number of Levenberg-Marquardt iterations from a given start.

    No data-dependent Python control flow: the function traces as it is (the ONNX
    estimator exports it with an unrolled Cholesky ``solve``). The stopping rule only
    freezes a problem once its cost stops falling by more than 1e-6 of itself.

    Args:
        targets: (B, P, 3) probe radiances; normals: (P, 3) unit probe normals.
        ambient: (B, 3), directions: (B, N, 3) unit vectors, radiance: (B, N, 3): the start.
        ka: ambient coefficient, a float or a (1,) tensor.
        iterations: number of iterations.
        solve: ``solve(A (B, n, n), rhs (B, n)) -> x (B, n)`` for SPD A, non-finite where
            it fails; default :func:`cholesky_solve`.

    Returns:
        the refined lights and their rel_rmse (B,).
    """
    solve = cholesky_solve if solve is None else solve
    ka = torch.as_tensor(ka, dtype=targets.dtype, device=targets.device).reshape(1, 1)
    targets_t, normals_t = targets.transpose(-1, -2), normals.T
    start = (ambient.clamp_min(0.0), directions, radiance.clamp_min(0.0))
    state = _start_state(targets_t, normals_t, *start, ka)
    target_cost = torch.zeros_like(state.cost)
    for _ in range(iterations):
        state = _iterate(state, targets_t, normals_t, ka, solve, 1e-6, target_cost)
    prediction = shade(normals, state.ambient, state.directions, state.radiance, ka)
    return RefineResult(
        state.ambient, state.directions, state.radiance, rel_rmse(prediction, targets)
    )


def _nonnegative_least_squares(design: torch.Tensor, targets: torch.Tensor) -> torch.Tensor:
    """Approximate NNLS: ridge-stabilised least squares, then clipped at zero.

    Args:
        design: (B, P, K); targets: (B, P, C).

    Returns:
        (B, K, C) coefficients >= 0.
    """
    gram = design.transpose(-1, -2) @ design
    ridge = 1e-6 * torch.diagonal(gram, dim1=-2, dim2=-1).mean(-1).clamp_min(1e-30)
    gram = gram + ridge.view(-1, 1, 1) * torch.eye(
        gram.shape[-1], dtype=gram.dtype, device=gram.device
    )
    coefficients = torch.linalg.solve(gram, design.transpose(-1, -2) @ targets)
    return coefficients.clamp_min(0.0)


def initial_lights(
    targets: torch.Tensor,
    normals: torch.Tensor,
    n_lights: int,
    ka: float | torch.Tensor = 1.0,
    n_starts: int = 8,
    n_random: int = 0,
    seed: int = 0,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Starts for the fit, from the targets alone, by greedy matching pursuit.

    The dictionary holds clamped-cosine lobes ``max(0, n . c_q)`` about 642 candidate
    directions. Start s puts its first light on the s-th strongest lobe (each at least 25
    degrees from those of earlier starts); each further light goes on the lobe that best
    explains what the ambient and earlier lights leave unexplained (luminance, after a
    non-negative least-squares refit of all of them). Radiances then come from a
    per-channel least-squares fit, clipped at zero.

    Args:
        targets: (B, P, 3) probe radiances; normals: (P, 3).
        n_lights: N; n_starts: S starts per panorama.

    Returns:
        ambient (B, S, 3), directions (B, S, N, 3), radiance (B, S, N, 3).
    """
    ka = _ka_tensor(ka, targets)
    directions = start_directions(targets, normals, n_lights, ka, n_starts, n_random, seed)
    batch, n_points, _ = targets.shape
    n_starts = directions.shape[1]
    directions = directions.reshape(batch * n_starts, n_lights, 3)
    rgb = targets.repeat_interleave(n_starts, dim=0)
    cos = torch.relu(normals @ directions.transpose(-1, -2))  # (B*S, P, N)
    with_ambient = bool(ka.item() > 0)
    ones = ka * torch.ones_like(rgb[..., :1])
    design = torch.cat((ones, cos), dim=-1) if with_ambient else cos
    coeff = _nonnegative_least_squares(design, rgb)
    if with_ambient:
        ambient, radiance = coeff[:, 0], coeff[:, 1:]
    else:
        ambient, radiance = torch.zeros_like(coeff[:, 0]), coeff
    # A light at zero radiance has no direction gradient and would never move: every light
    # starts with a fair share of the mean target radiance (as the paper's start of 0.5 does).
    floor = (ALIVE_FRACTION / n_lights) * rgb.mean(dim=1, keepdim=True)  # (B*S, 1, 3)
    radiance = torch.maximum(radiance, floor)
    return (
        ambient.reshape(batch, n_starts, 3),
        directions.reshape(batch, n_starts, n_lights, 3),
        radiance.reshape(batch, n_starts, n_lights, 3),
    )


class _Dictionary(NamedTuple):
    """The start dictionary on a set of normals (see :func:`_lobe_tables`)."""

    candidates: torch.Tensor  # (Q, 3) unit directions
    basis: torch.Tensor  # (P, Q) lobes, centred (with an ambient) and normalised: the scores
    lobes: torch.Tensor  # (P, Q) max(0, n . c_q)
    lobe_scores: torch.Tensor  # (Q, Q) score of every lobe against the basis
    ambient_scores: torch.Tensor  # (Q,) score of the ambient column
    lobe_gram: torch.Tensor  # (Q, Q) lobes^T lobes
    lobe_sums: torch.Tensor  # (Q,)
    near: torch.Tensor  # (Q, Q) bool, within the start separation of each other
    native: tuple[torch.Tensor, ...]  # float64 lobe_gram, lobe_sums; float32 the two scores


def _cached(cache: dict, key: tuple, build: Callable[[], object]):
    """``cache[key]``, built on first use; the oldest of more than 16 entries is dropped."""
    if key not in cache:
        if len(cache) >= 16:
            cache.pop(next(iter(cache)))
        cache[key] = build()
    return cache[key]


def _by_value(normals: torch.Tensor, *rest) -> tuple:
    """A cache key for a set of normals by their values (blocks slice fresh tensors)."""
    return (normals.cpu().numpy().tobytes(), normals.dtype, normals.device, *rest)


_LOBES: dict[tuple, _Dictionary] = {}


def _lobe_tables(normals: torch.Tensor, ka: torch.Tensor) -> _Dictionary:
    """The start dictionary on these normals (cached by their values)."""

    def build() -> _Dictionary:
        candidates, _ = icosphere(START_DICTIONARY_SUBDIVISIONS, dtype=normals.dtype)
        candidates = candidates.to(normals.device)
        lobes = torch.relu(normals @ candidates.T)  # (P, Q)
        basis = lobes - lobes.mean(dim=0, keepdim=True) if ka.item() > 0 else lobes
        basis = basis / basis.norm(dim=0).clamp_min(1e-12)
        lobe_scores, ambient_scores = lobes.T @ basis, ka * basis.sum(dim=0)
        lobe_gram, lobe_sums = lobes.T @ lobes, lobes.sum(dim=0)
        return _Dictionary(
            candidates, basis, lobes, lobe_scores, ambient_scores, lobe_gram, lobe_sums,
            (candidates @ candidates.T) > START_SEPARATION_COS,
            (lobe_gram.double(), lobe_sums.double(), lobe_scores.float(), ambient_scores.float()),
        )  # fmt: skip

    return _cached(_LOBES, _by_value(normals, float(ka.item())), build)


def start_directions(
    targets: torch.Tensor,
    normals: torch.Tensor,
    n_lights: int,
    ka: torch.Tensor,
    n_starts: int,
    n_random: int = 0,
    seed: int = 0,
) -> torch.Tensor:
    """The start directions of :func:`initial_lights` alone, (B, S + n_random, N, 3).

    The score of lobe q against what a least-squares fit leaves unexplained is linear in the
    residual, so it is the score against the targets less the fitted coefficients times the
    scores of the fitted columns themselves (a Q x Q table of the dictionary): each greedy
    step costs one pass over the candidates, not a product with the P targets.
    """
    dtype, device = targets.dtype, targets.device
    batch, n_points, _ = targets.shape
    tables = _lobe_tables(normals, ka)
    candidates, basis, near = tables.candidates, tables.basis, tables.near
    lum = luminance(targets).unsqueeze(-1)  # (B, P, 1)
    # The residual of the ambient alone is orthogonal to the centred basis: the first scores
    # are those of the targets.
    first_scores = lum[..., 0] @ basis  # (B, Q)

    compiled = native.available()
    if compiled:
        chosen = native.first_lobes(first_scores, near, n_starts).to(device)
    else:
        chosen = _firsts_torch(first_scores, near, n_starts)
    chosen = chosen.reshape(batch * n_starts, 1)
    if n_lights > 1:
        greedy = _greedy_native if compiled else _greedy_torch
        chosen = greedy(chosen, lum, first_scores, tables, n_lights, ka, n_starts)
    directions = candidates[chosen].reshape(batch, n_starts, n_lights, 3)
    if n_random:
        # The same scattered directions for every panorama: a panorama's fit does not depend
        # on the batch it is in.
        generator = torch.Generator().manual_seed(seed)
        scattered = torch.randn(1, n_random, n_lights, 3, generator=generator, dtype=dtype)
        scattered = (scattered / scattered.norm(dim=-1, keepdim=True)).to(device)
        directions = torch.cat((directions, scattered.expand(batch, -1, -1, -1)), dim=1)
    return directions


def _firsts_torch(first_scores: torch.Tensor, near: torch.Tensor, n_starts: int) -> torch.Tensor:
    """First lobes of :func:`start_directions`, (B, n_starts): the best lobe, then the best
    not near one chosen before."""
    masked = first_scores.clone()
    firsts = []
    for _ in range(n_starts):
        best = masked.max(dim=-1).indices  # (B,)
        firsts.append(best)
        masked.masked_fill_(near[best], float("-inf"))
        # If everything is masked, the first candidate wins: starts then repeat, harmlessly.
    return torch.stack(firsts, dim=1)


def _greedy_torch(chosen, lum, first_scores, tables, n_lights, ka, n_starts) -> torch.Tensor:
    """Greedy steps of :func:`start_directions`, batched: (B*S, 1) first lobes -> (B*S, N)."""
    lobes, lobe_scores, ambient_scores = tables.lobes, tables.lobe_scores, tables.ambient_scores
    with_ambient = bool(ka.item() > 0)
    lum_rep = lum.repeat_interleave(n_starts, dim=0)  # (B*S, P, 1)
    base_scores = first_scores.repeat_interleave(n_starts, dim=0)  # (B*S, Q)
    ones = ka * torch.ones_like(lum_rep)
    for _ in range(1, n_lights):
        columns = lobes.T[chosen].transpose(-1, -2)  # (B*S, P, k)
        design = torch.cat((ones, columns), dim=-1) if with_ambient else columns
        coeff = _nonnegative_least_squares(design, lum_rep)[..., 0]  # (B*S, [1 +] k)
        scores = base_scores
        if with_ambient:
            scores = scores - coeff[:, :1] * ambient_scores
            coeff = coeff[:, 1:]
        scores = scores - (coeff.unsqueeze(1) @ lobe_scores[chosen]).squeeze(1)
        scores.scatter_(1, chosen, float("-inf"))
        chosen = torch.cat((chosen, scores.max(dim=-1).indices.unsqueeze(1)), dim=1)
    return chosen


def _greedy_native(chosen, lum, first_scores, tables, n_lights, ka, n_starts) -> torch.Tensor:
    """:func:`_greedy_torch` by the compiled kernel, start by start."""
    lobes, tables64 = tables.lobes, tables.native
    batch, n_points, _ = lum.shape
    lights = torch.zeros(chosen.shape[0], n_lights, dtype=torch.int64)
    lights[:, :1] = chosen
    panorama = torch.arange(batch).repeat_interleave(n_starts)
    lights = native.greedy_lobes(
        lights, panorama, tables64, (lum[..., 0] @ lobes, lum[..., 0].sum(dim=-1), first_scores),
        float(ka.item()), bool(ka.item() > 0), n_points,
    )  # fmt: skip
    return lights.to(chosen.device)


def _search_effort(n_lights: int) -> dict[str, int]:
    """Default search effort by light count (and block sizes, see ``fit_lights``), measured on
    rotated sample panoramas against scipy's best of 8 (see the README): one or two lights
    find their optimum from the greedy starts alone; three or four need scattered starts too
    and four survivors of the screening;
    with more lights the landscape holds many near-equal minima whose order changes late, so
    every start of many is refined (``keep`` 0 means all)."""
    # Screening halves the starts after 2 of its 4 iterations: 10 % fewer evaluations, the same
    # quality (after 1 iteration, a start that only wins late is lost in one sample case).
    if n_lights <= 2:
        return {"n_random": 0, "halve_after": 2, "prune_after": 4, "keep": 2,
                "max_iterations": 30, "block": 256, "native_block": 16}  # fmt: skip
    if n_lights <= 4:
        return {"n_random": 8, "halve_after": 2, "prune_after": 4, "keep": 4,
                "max_iterations": 30, "block": 256, "native_block": 16}  # fmt: skip
    # Long runs of many starts: small blocks keep their working set in cache (torch solver).
    # 32 scattered starts, not 16, since the compiled solver made them cheap: on rotated
    # samples at N = 8 the worst ratio to scipy's best of 8 fell from 1.30 to 1.16.
    return {"n_random": 32, "halve_after": 0, "prune_after": 0, "keep": 0,
            "max_iterations": 120, "block": 16, "native_block": 1}  # fmt: skip


def fit_lights(
    targets: torch.Tensor,
    normals: torch.Tensor,
    n_lights: int,
    ka: float | torch.Tensor = 1.0,
    *,
    n_starts: int = 8,
    n_random: int | None = None,
    screen_points: int = 60,
    halve_after: int | None = None,
    prune_after: int | None = None,
    keep: int | None = None,
    max_iterations: int | None = None,
    tolerance: float = 1e-6,
    starts: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None,
) -> LightFit:
    """Fit ambient + N directional lights to the probe radiances of B panoramas at once.

    Args:
        targets: (B, P, 3) true probe radiances (``ibl.probe_radiance``), linear.
        normals: (P, 3) unit probe normals, world frame (``frames.probe_normals``).
        n_lights: N >= 1.
        ka: ambient coefficient (METHOD.md); 0 fits lights only, and the ambient is 0.
        n_starts: greedy starts per panorama (see the module docstring).
        n_random: scattered starts per panorama (default by N, see ``_search_effort``).
        screen_points: probe points (an even subset) on which all starts are screened.
        halve_after: screening iterations after which only the better half of the starts
            (twice ``keep``) go on screening; 0 screens all of them throughout.
        prune_after: screening iterations, after which only the ``keep`` best starts go on,
            on every probe point.
        keep: starts kept per panorama after screening.
        max_iterations: iteration limit per start, screening included.
        tolerance: relative cost decrease below which a problem has converged.
        starts: optional explicit starts ``(ambient (B, S, 3), directions (B, S, N, 3),
            radiance (B, S, N, 3))`` instead of :func:`initial_lights`.

    Returns:
        :class:`LightFit` of the best start of each panorama.

    Raises:
        LightfitError: shapes, light count or ka out of range, or non-finite targets.
    """
    # Every operation of the call on one intra-op thread (the blocks are shared among Python
    # threads instead): a parallel region would leave OpenMP threads spinning on the cores
    # the blocks need (4 % of a two-thread fit, the check of the targets alone).
    threads = torch.get_num_threads()
    with _one_intra_op_thread():
        _check_problem(targets, normals, n_lights)
        ka = _ka_tensor(ka, targets)
        tier = _search_effort(n_lights)
        n_random = tier["n_random"] if n_random is None else n_random
        halve_after = tier["halve_after"] if halve_after is None else halve_after
        prune_after = tier["prune_after"] if prune_after is None else prune_after
        keep = (tier["keep"] or n_starts + n_random) if keep is None else keep
        max_iterations = tier["max_iterations"] if max_iterations is None else max_iterations
        normals = normals.to(targets.dtype)
        options = dict(
            n_lights=n_lights, n_starts=n_starts, n_random=n_random,
            screen_points=screen_points,
            halve_after=halve_after, prune_after=prune_after, keep=keep,
            max_iterations=max_iterations, tolerance=tolerance,
        )  # fmt: skip
        # Solve in blocks of panoramas: large enough that the per-operation overhead is shared
        # by many problems, small enough that the working set stays in cache, and one per
        # thread where the batch allows. Each block runs on one intra-op thread, so a
        # panorama's result does not depend on the thread count (reductions split over threads
        # round differently, and a flat minimum turns that into differences of 1e-4).
        # A block under about 64 panoramas is bound by Python and dispatch overhead, which
        # threads cannot share (the GIL): small batches stay one block.
        # The compiled solver has far less (a block is a few calls that release the GIL):
        # blocks of at least tier["native_block"] panoramas (16 where a panorama is cheap, 1
        # where it is not), of at most _NATIVE_BLOCK.
        if native.available():
            smallest, largest = tier["native_block"], _NATIVE_BLOCK
        else:
            smallest, largest = min(_SMALLEST_BLOCK, tier["block"]), tier["block"]
        step = max(smallest, min(largest, -(-targets.shape[0] // threads)))

        def solve(first: int) -> LightFit:
            block = slice(first, first + step)
            block_starts = None if starts is None else tuple(x[block] for x in starts)
            return _fit_block(targets[block], normals, ka, block_starts, **options)

        firsts = range(0, targets.shape[0], step)
        parts = _solve_in_threads(solve, firsts, min(threads, len(firsts)))
        merged = (torch.cat([getattr(p, f.name) for p in parts]) for f in fields(LightFit))
        return LightFit(*merged)


@contextmanager
def _one_intra_op_thread() -> Iterator[None]:
    """The process-wide intra-op thread count is 1 inside, and restored after."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(previous)


def _solve_in_threads(solve: Callable[[int], LightFit], firsts: range, threads: int):
    """Blocks solved side by side, one Python thread each (with one intra-op thread).

    The solver's operations are many and small: one thread's Python and dispatch overhead
    overlaps another's arithmetic, which beats splitting each operation over the cores (and
    degrades far less when other processes hold a core).
    """
    if threads <= 1:
        return [solve(first) for first in firsts]
    with ThreadPoolExecutor(threads) as pool:
        return list(pool.map(solve, firsts))


_SCREENING: dict[tuple, torch.Tensor] = {}


def screening_points(normals: torch.Tensor, count: int) -> torch.Tensor:
    """Indices of ``count`` of the normals spread evenly (farthest-point sampling from the first).

    Args:
        normals: (P, 3) unit normals.

    Returns:
        (min(count, P),) int64 indices.
    """
    count = min(count, normals.shape[0])
    return _cached(_SCREENING, _by_value(normals, count), lambda: _farthest_points(normals, count))


def _farthest_points(normals: torch.Tensor, count: int) -> torch.Tensor:
    chosen = [0]
    nearest = normals @ normals[0]  # cosine to the nearest chosen point
    for _ in range(count - 1):
        index = int(nearest.argmin())
        chosen.append(index)
        nearest = torch.maximum(nearest, normals @ normals[index])
    return torch.tensor(sorted(chosen), dtype=torch.int64, device=normals.device)


def _fit_block(
    targets: torch.Tensor,
    normals: torch.Tensor,
    ka: torch.Tensor,
    starts: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None,
    *,
    n_lights: int,
    n_starts: int,
    n_random: int,
    screen_points: int,
    halve_after: int,
    prune_after: int,
    keep: int,
    max_iterations: int,
    tolerance: float,
) -> LightFit:
    batch = targets.shape[0]
    subset = screening_points(normals, screen_points)
    coarse_targets, coarse_normals = targets[:, subset], normals[subset]
    if starts is None:
        directions = start_directions(
            coarse_targets, coarse_normals, n_lights, ka, n_starts, n_random
        )
    else:
        directions = starts[1]
    n_starts = directions.shape[1]
    flat = directions.reshape(batch * n_starts, n_lights, 3)
    n_alive = min(keep, n_starts)
    panorama = torch.arange(batch, device=targets.device)
    state = _search(
        targets, normals, coarse_targets, coarse_normals, ka, flat, n_starts, n_alive,
        prune_after, halve_after, max_iterations, tolerance,
    )  # fmt: skip
    winner = state.cost.view(batch, n_alive).argmin(dim=1)
    best = state.select(winner + n_alive * panorama)
    dtype = targets.dtype
    ambient, radiance = best.linear[:, 0].to(dtype), best.linear[:, 1:].to(dtype)
    directions = best.directions.to(dtype)
    # The solver's cost is half the squared residual on every point, in double precision: the
    # error without shading the panoramas again (the lights' rounding to dtype aside).
    error = (2.0 * best.cost.double()).clamp_min(0.0).sqrt()
    return LightFit(
        ambient=ambient,
        directions=directions,
        radiance=radiance,
        rel_rmse=_relative(error, targets).to(dtype),
        iterations=best.iterations,
        converged=best.converged,
    )


class _Searched(NamedTuple):
    """Refined starts of a block, ``n_alive`` per panorama (panorama-major)."""

    directions: torch.Tensor  # (B * n_alive, N, 3)
    linear: torch.Tensor  # (B * n_alive, 1 + N, 3)
    cost: torch.Tensor  # (B * n_alive,)
    iterations: torch.Tensor
    converged: torch.Tensor

    def select(self, index: torch.Tensor) -> _Searched:
        return _Searched(*(x[index] for x in self))


def _search(
    targets, normals, coarse_targets, coarse_normals, ka, flat, n_starts, n_alive,
    prune_after, halve_after, max_iterations, tolerance,
) -> _Searched:  # fmt: skip
    """Screening, then refinement, of every start of a block (panorama-major in ``flat``).

    Screening runs on the coarse points: all starts until ``halve_after`` iterations (when
    more than twice ``n_alive`` starts), the better half of them until ``prune_after``; then
    the ``n_alive`` best of each panorama are refined on every point until ``max_iterations``
    (screening included, counted per start). One solver does it all: the compiled kernel
    (``native.run_lm``) where it is available, else the torch one (``projected.solve``).
    """
    solve = native.run_lm if native.available() else projected_solve
    batch, device = targets.shape[0], targets.device
    ka_value, hold = float(ka.item()), bool(ka.item() == 0)
    panorama = torch.arange(batch, device=device)
    directions = flat
    damping = torch.full((flat.shape[0],), DAMPING_START, dtype=torch.float64, device=device)
    iterations = torch.zeros(flat.shape[0], dtype=torch.int64, device=device)
    stages = [(min(prune_after, max_iterations), n_alive)]
    if 0 < halve_after < stages[0][0] and n_starts > 2 * n_alive:
        stages.insert(0, (halve_after, 2 * n_alive))
    count = n_starts
    for until, survivors in stages:
        if until == 0 and survivors >= count:
            break  # nothing to screen
        out = solve(
            coarse_normals, coarse_targets, panorama.repeat_interleave(count), directions,
            damping, iterations, ka_value, hold, until, tolerance,
        )  # fmt: skip
        cost = out[2].to(device).view(batch, count)
        best = torch.topk(cost, survivors, dim=1, largest=False).indices
        index = (best + count * panorama.unsqueeze(1)).reshape(-1)
        directions, damping, iterations = (out[i].to(device)[index] for i in (0, 3, 4))
        count = survivors
    refined = solve(
        normals, targets, panorama.repeat_interleave(count), directions, damping, iterations,
        ka_value, hold, max_iterations, tolerance,
    )  # fmt: skip
    directions, linear, cost, _, iterations, converged = refined
    return _Searched(*(x.to(device) for x in (directions, linear, cost, iterations, converged)))
