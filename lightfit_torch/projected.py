r"""Levenberg-Marquardt by variable projection: the solver behind :func:`fit.fit_lights`.

The radiances enter the model linearly. For fixed directions :math:`d_k` the best ambient and
radiances solve a small linear least-squares problem, the same (1 + N) x (1 + N) one for
the three channels, since every channel sees the same design :math:`\Phi = [k_a \mathbf 1, C]`
(:math:`C_{pk} = \max(0, n_p \cdot d_k)`). Variable projection (Golub & Pereyra 1973) solves
it exactly at every trial point and lets Levenberg-Marquardt move only the 2N direction angles
(tangent coordinates, moved by the exponential map as in ``fit``), on the reduced cost

.. math:: f(d) = \tfrac12 \min_{X \ge 0} \lVert \Phi(d) X - L \rVert^2 .

Its gradient is the angle gradient of the full problem at the optimal X (the linear part
vanishes there). The Gauss-Newton matrix is Kaufman's (1975): the Schur complement of the
linear block in the full :math:`J^\top J`, so one step costs an (1 + N)² and a (2N)² solve
instead of the (3 + 5N)² of the full system. The projected problem converges in fewer
iterations than the full one, from a larger basin.

Everything an iteration needs comes from one Gram product: with :math:`E = [C; G_1; G_2]`
(the clamped cosines and the masked tangent cosines, 3N x P) and :math:`W = [L; \mathbf 1]`
(4 x P), :math:`E E^\top` and :math:`E W^\top` hold :math:`\Phi^\top\Phi`,
:math:`\Phi^\top L`, :math:`\Phi^\top G` and :math:`G^\top G`. The residual itself is formed
once (cost and gradient in full precision, which float32 needs near an exact fit).

Non-negativity: the linear problem is solved unconstrained, then again per channel with the
coefficients that came out negative held at zero (one active-set exchange: exact whenever the
second solve stays non-negative, and clipped at zero otherwise). With ``ka = 0`` the ambient is
held at zero throughout.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import torch

from lightfit_torch.frames import tangent_basis

__all__ = [
    "Problems",
    "Projected",
    "decide",
    "evaluate",
    "iterate",
    "jacobi_scale",
    "run",
    "solve",
    "where_accepted",
]

DAMPING_START = 1e-3
DAMPING_DOWN = 0.2
DAMPING_UP = 5.0
DAMPING_MIN = 1e-9
DAMPING_MAX = 1e10
DAMPING_CONVERGED = 1e-2


@dataclass
class Problems:
    """The data of B problems, laid out for the solver (P innermost).

    Attributes:
        weights_t: (B, 4, P): the targets of R, G, B and a row of ka (``W`` above).
        normals_t: (3, P) unit probe normals.
        outer: (P, 9) the products n n^T of each normal, flattened.
        weighted: (B, P, 12): the normals times each row of ``weights_t``, (4, 3) flattened.
        ka: (1, 1) ambient coefficient.
        target_sums: (B, 3) sums of the targets over the probe points.
        goal: (B,) cost below which a problem counts as fitted exactly.
    """

    weights_t: torch.Tensor
    normals_t: torch.Tensor
    outer: torch.Tensor
    weighted: torch.Tensor
    ka: torch.Tensor
    target_sums: torch.Tensor
    goal: torch.Tensor

    @staticmethod
    def of(targets: torch.Tensor, normals: torch.Tensor, ka: torch.Tensor, tolerance: float):
        """Problems from targets (B, P, 3), normals (P, 3) and ka (one value)."""
        ka = ka.reshape(1, 1).to(targets.dtype)
        targets_t = targets.transpose(-1, -2)
        ka_row = ka.expand(targets.shape[0], 1, targets.shape[1])
        squares = targets_t.square().sum(dim=(-1, -2))
        weights_t = torch.cat((targets_t, ka_row), dim=1).contiguous()
        normals = normals.to(targets.dtype)
        return Problems(
            weights_t=weights_t,
            normals_t=normals.T.contiguous(),
            outer=(normals.unsqueeze(-1) * normals.unsqueeze(-2)).reshape(-1, 9),
            weighted=(weights_t.mT.unsqueeze(-1) * normals.unsqueeze(-2)).reshape(
                targets.shape[0], -1, 12
            ),
            ka=ka,
            target_sums=targets_t.sum(dim=-1),
            goal=0.5 * tolerance**2 * squares,
        )

    def select(self, index: torch.Tensor) -> Problems:
        return Problems(
            self.weights_t[index], self.normals_t, self.outer, self.weighted[index], self.ka,
            self.target_sums[index], self.goal[index],
        )  # fmt: skip


@dataclass
class Projected:
    """Solver state of B problems.

    Attributes:
        directions: (B, N, 3) unit; linear: (B, 1 + N, 3) ambient and radiances (rows), >= 0.
        hessian: (B, 2N, 2N) reduced Gauss-Newton matrix; gradient: (B, 2N); cost: (B,).
        damping: (B,); converged: (B,) bool; iterations: (B,) int64.
    """

    directions: torch.Tensor
    linear: torch.Tensor
    hessian: torch.Tensor
    gradient: torch.Tensor
    cost: torch.Tensor
    damping: torch.Tensor
    converged: torch.Tensor
    iterations: torch.Tensor

    def select(self, index: torch.Tensor) -> Projected:
        return Projected(**{f.name: getattr(self, f.name)[index] for f in fields(self)})

    def update(self, index: torch.Tensor, part: Projected) -> Projected:
        """This state with the problems at ``index`` replaced by those of ``part``."""
        return Projected(
            **{
                f.name: getattr(self, f.name).index_copy(0, index, getattr(part, f.name))
                for f in fields(self)
            }
        )


_PAIRS: dict[tuple[int, torch.device], tuple[torch.Tensor, list[int]]] = {}


def _pairs(n_lights: int, device: torch.device) -> tuple[torch.Tensor, list[int]]:
    """Index of the pair (min(k, m), max(k, m)) for every (k, m), flattened, in the order
    k = 0 with m = 0..N-1, then k = 1 with m = 1..N-1, ...; and where each k's run starts."""
    key = (n_lights, device)
    if key not in _PAIRS:
        first = [0]
        for k in range(n_lights):
            first.append(first[-1] + n_lights - k)
        index = [first[min(k, m)] + abs(k - m) for k in range(n_lights) for m in range(n_lights)]
        _PAIRS[key] = (torch.tensor(index, device=device), first)
    return _PAIRS[key]


def _sweep_inverse(matrices: torch.Tensor) -> torch.Tensor:
    """Inverses of small symmetric positive definite matrices, batch last: (m, m, ...).

    The sweep operator (Goodnight 1979) on every pivot in turn leaves -A^-1. Written over
    the batch as the innermost dimension, each of its few elementwise operations runs over
    every problem at once: on thousands of 5 x 5 or 8 x 8 matrices this is many times faster
    than batched LAPACK calls, which pay their overhead per matrix. Without pivoting it is
    as stable as Cholesky on positive definite matrices.

    Returns:
        (m, m, ...) inverses; NaN where a pivot is not positive (not positive definite).
    """
    size = matrices.shape[0]
    work = matrices
    pivots = []
    for k in range(size):
        pivot = work[k, k]
        pivots.append(pivot)
        row = work[k] / pivot  # (m, ...): row k over the pivot (= column k, by symmetry)
        work = work - work[:, k : k + 1] * row.unsqueeze(0)
        work[k] = row
        work[:, k] = row
        work[k, k] = -1.0 / pivot
    positive = (torch.stack(pivots) > 0).all(dim=0)
    return torch.where(positive, -work, torch.nan)


def _solve_linear(
    gram: torch.Tensor, rhs: torch.Tensor, fixed: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Non-negative least squares for the ambient and radiances of every channel (batch last).

    Args:
        gram: (m, m, B) = Phi^T Phi, shared by the channels; rhs: (m, 3, B) = Phi^T L.
        fixed: (m,) bool, unknowns held at zero for every problem (the ambient when ka = 0).

    Returns:
        linear (m, 3, B) >= 0, and the inverse of the Gram matrix with only the ``fixed``
        unknowns held (m, m, B), from which the Gauss-Newton matrix is made.
    """
    m = gram.shape[0]
    eye = torch.eye(m, dtype=gram.dtype, device=gram.device)
    free0 = (~fixed).to(gram.dtype)
    mask0 = (free0[:, None] * free0).unsqueeze(-1)
    shared = gram * mask0 + (eye * (1.0 - free0)).unsqueeze(-1)
    inverse0 = _sweep_inverse(shared) * mask0
    first = (inverse0.unsqueeze(2) * rhs.unsqueeze(0)).sum(dim=1)  # (m, 3, B) unconstrained
    free = ((first >= 0) & ~fixed[:, None, None]).to(gram.dtype)  # (m, 3, B)
    mask = free.unsqueeze(1) * free.unsqueeze(0)  # (m, m, 3, B)
    per_channel = gram.unsqueeze(2) * mask + eye[:, :, None, None] * (1.0 - free).unsqueeze(0)
    inverse = _sweep_inverse(per_channel) * mask
    linear = (inverse * rhs.unsqueeze(0)).sum(dim=1)  # (m, 3, B)
    return linear.clamp_min(0.0), inverse0


def evaluate(
    directions: torch.Tensor, problems: Problems, fixed: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Optimal linear part, reduced cost, its gradient and Gauss-Newton matrix at ``directions``.

    Args:
        directions: (B, N, 3) unit.
        problems: the B problems.
        fixed: (1 + N,) bool, linear unknowns held at zero.

    Returns:
        linear (B, 1 + N, 3), cost (B,), gradient (B, 2N) and hessian (B, 2N, 2N); angle
        unknowns ordered as in ``fit.normal_equations``: along t1 of every light, then t2.
    """
    batch, n_lights, _ = directions.shape
    weights_t, ka = problems.weights_t, problems.ka
    n_points = weights_t.shape[-1]
    cosines = directions @ problems.normals_t  # (B, N, P)
    lit = (cosines > 0).to(cosines.dtype)
    cosines = cosines * lit
    # Every product of two masked cosines (of d_k, t1_k or t2_k) is a quadratic form of the
    # second moment of the normals lit by both lights, M_km = sum_p lit_kp lit_mp n_p n_p^T:
    # one product of N^2 masks with the P x 9 normal products instead of a 3N x 3N Gram.
    # Only the N (N + 1) / 2 distinct pairs, written straight into one buffer.
    pairs, first = _pairs(n_lights, directions.device)
    both = torch.empty(batch, first[-1], n_points, dtype=lit.dtype, device=lit.device)
    for k in range(n_lights):
        torch.mul(lit[:, k : k + 1], lit[:, k:], out=both[:, first[k] : first[k + 1]])
    moments = both.view(-1, n_points) @ problems.outer
    moments = moments.view(batch, -1, 3, 3)[:, pairs].view(batch, n_lights, n_lights, 3, 3)
    lit_weighted = (lit @ problems.weighted).view(batch, n_lights, 4, 3)

    # The small algebra runs batch last (see _sweep_inverse).
    t1, t2 = tangent_basis(directions)
    frames = torch.stack((directions, t1, t2)).permute(0, 2, 3, 1)  # (3g, N, 3, B)
    moments = moments.permute(1, 2, 3, 4, 0)  # (N, N, 3, 3, B)
    # gram[g, k, h, m] = f_gk^T M_km f_hm: products of the rows [C; G1; G2].
    moved = (moments.unsqueeze(3) * frames.transpose(0, 1)[None, :, None]).sum(dim=-2)
    gram = (frames[:, :, None, :, None] * moved.unsqueeze(0)).sum(dim=3)  # (g, k, m, h, B)
    gram = gram.permute(0, 1, 3, 2, 4)  # (g, k, h, m, B)
    # cross[g, k, c] = f_gk . sum_p lit_kp W_cp n_p: products with [L_R, L_G, L_B, ka 1].
    weighted_t = lit_weighted.permute(1, 2, 3, 0)  # (N, 4, 3, B)
    cross = (frames.unsqueeze(2) * weighted_t.unsqueeze(0)).sum(dim=3)  # (g, k, 4, B)

    ka_value = ka.reshape(())
    ka_sums = cross[:, :, 3]  # (g, N, B): ka times the column sums
    corner = (ka_value**2 * n_points).expand(1, 1, batch)
    k_ll = torch.cat(
        (
            torch.cat((corner, ka_sums[0].unsqueeze(0)), dim=1),
            torch.cat((ka_sums[0].unsqueeze(1), gram[0, :, 0]), dim=1),
        ),
        dim=0,
    )  # (1+N, 1+N, B) = Phi^T Phi
    rhs = torch.cat(((ka_value * problems.target_sums.T).unsqueeze(0), cross[0, :, :3]), dim=0)
    linear, inverse = _solve_linear(k_ll, rhs, fixed)  # (1+N, 3, B), (1+N, 1+N, 3, B)

    # Residual r = Phi X - L, channels in rows (B, 3, P); cost and gradient from it.
    linear_b = linear.permute(2, 0, 1)  # (B, 1+N, 3)
    radiance = linear[1:]  # (N, 3, B)
    # (A contiguous radiance matrix: baddbmm loops over the batch for a transposed one.)
    residual = torch.baddbmm(
        (ka * linear_b[:, 0]).unsqueeze(-1) - weights_t[:, :3],
        radiance.permute(2, 1, 0).contiguous(),
        cosines,
    )
    cost = 0.5 * residual.square().sum(dim=(-1, -2))
    # The angle gradient G^T r = G^T Phi X - G^T L, from the products above.
    k_la = torch.cat(
        (ka_sums[1:].reshape(1, 2 * n_lights, batch), gram[0, :, 1:].reshape(n_lights, -1, batch)),
        dim=0,
    )  # (1+N, 2N, B) = Phi^T G
    angle_r = (k_la.unsqueeze(2) * linear.unsqueeze(1)).sum(dim=0) - cross[1:, :, :3].reshape(
        2 * n_lights, 3, batch
    )  # (2N, 3c, B)
    s_rep = radiance.repeat(2, 1, 1)  # (2N, 3, B): S_k for each angle unknown
    gradient = (angle_r * s_rep).sum(dim=1)

    # Kaufman's Gauss-Newton matrix: the Schur complement of the linear block. It is made with
    # every radiance free (a radiance held at zero in one channel only would need a channel's
    # own inverse): still positive semi-definite, and exact wherever nothing is held.
    solved = (inverse.unsqueeze(2) * k_la.unsqueeze(0)).sum(dim=1)  # (1+N, 2N, B)
    projected = (k_la.unsqueeze(2) * solved.unsqueeze(1)).sum(dim=0)  # (2N, 2N, B)
    g_g = gram[1:, :, 1:].reshape(2 * n_lights, 2 * n_lights, batch)
    s_s = (s_rep.unsqueeze(1) * s_rep.unsqueeze(0)).sum(dim=2)
    hessian = (g_g - projected) * s_s
    return linear_b, cost, gradient.T, hessian.permute(2, 0, 1)


def start(directions: torch.Tensor, problems: Problems, fixed: torch.Tensor) -> Projected:
    """State at start directions (B, N, 3): the linear part comes from the fit itself."""
    linear, cost, gradient, hessian = evaluate(directions, problems, fixed)
    batch = directions.shape[0]
    dtype, device = directions.dtype, directions.device
    return Projected(
        directions, linear, hessian, gradient, cost,
        damping=torch.full((batch,), DAMPING_START, dtype=dtype, device=device),
        converged=torch.zeros(batch, dtype=torch.bool, device=device),
        iterations=torch.zeros(batch, dtype=torch.int64, device=device),
    )  # fmt: skip


def rotate(directions: torch.Tensor, step: torch.Tensor) -> torch.Tensor:
    """Exponential map: move unit (B, N, 3) directions by tangent steps (B, 2, N)."""
    t1, t2 = tangent_basis(directions)
    tangent = step[:, 0].unsqueeze(-1) * t1 + step[:, 1].unsqueeze(-1) * t2
    angle = tangent.norm(dim=-1, keepdim=True)
    safe = angle.clamp_min(1e-12)
    moved = torch.cos(angle) * directions + torch.sin(angle) * tangent / safe
    moved = torch.where(angle > 1e-12, moved, directions + tangent)
    return moved / moved.norm(dim=-1, keepdim=True)


def jacobi_scale(hessian: torch.Tensor) -> torch.Tensor:
    """(B, n) 1 / sqrt(diag H), floored: Jacobi scaling keeps float32 well conditioned when
    radiances span many decades (both solvers scale their damped systems by it)."""
    diag = torch.diagonal(hessian, dim1=-2, dim2=-1)
    floor = diag.amax(dim=-1, keepdim=True) * 1e-12 + torch.finfo(hessian.dtype).tiny
    return torch.rsqrt(torch.maximum(diag, floor))


def where_accepted(accept: torch.Tensor, new: torch.Tensor, old: torch.Tensor) -> torch.Tensor:
    """``new`` for the problems whose step was accepted (B,), ``old`` for the others."""
    return torch.where(accept.view((-1,) + (1,) * (new.dim() - 1)), new, old)


def decide(
    step: torch.Tensor,
    trial_cost: torch.Tensor,
    cost: torch.Tensor,
    gradient: torch.Tensor,
    hessian: torch.Tensor,
    damping: torch.Tensor,
    converged: torch.Tensor,
    goal: torch.Tensor,
    tolerance: float,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Levenberg-Marquardt bookkeeping after a trial step, the same for both solvers.

    Args:
        step: (B, n) the step tried (non-finite where its solve failed).
        trial_cost: (B,) the cost there; cost, damping, converged: (B,) the state's.
        gradient: (B, n) and hessian (B, n, n) of the quadratic model at the state.
        goal: (B,) cost below which a fit counts as exact.

    Returns:
        accept (B,) bool, and the new cost, damping and converged (stopping rule of ``fit``).
    """
    finite = torch.isfinite(step).all(dim=-1) & torch.isfinite(trial_cost)
    accept = finite & (trial_cost < cost) & ~converged
    # Gain the quadratic model predicts for the step: when even that is negligible, the cost
    # cannot fall further in this precision, however the step is damped.
    clean = torch.nan_to_num(step)
    h_step = (hessian * clean.unsqueeze(-2)).sum(dim=-1)
    predicted = -(clean * (gradient + 0.5 * h_step)).sum(dim=-1)
    negligible = finite & (predicted <= tolerance * cost)
    # A small gain only means convergence for a nearly undamped (Gauss-Newton) step: a
    # heavily damped step gains little however far the optimum is.
    small_gain = ((cost - trial_cost) <= tolerance * cost) & (damping <= DAMPING_CONVERGED)
    new_damping = torch.where(
        accept,
        (damping * DAMPING_DOWN).clamp_min(DAMPING_MIN),
        (damping * DAMPING_UP).clamp_max(DAMPING_MAX),
    )
    new_damping = torch.where(converged, damping, new_damping)
    new_cost = torch.where(accept, trial_cost, cost)
    new_converged = (
        converged
        | (accept & small_gain)
        | (~accept & negligible)
        | (new_cost <= goal)
        | (new_damping >= DAMPING_MAX)
    )
    return accept, new_cost, new_damping, new_converged


def iterate(
    state: Projected, problems: Problems, fixed: torch.Tensor, tolerance: float
) -> Projected:
    """One Levenberg-Marquardt step on the angles of every problem; converged ones stay put.

    The stopping rule is that of ``fit`` (module docstring), on the reduced cost.
    """
    batch, n_lights, _ = state.directions.shape
    dtype = state.cost.dtype
    hessian, gradient = state.hessian, state.gradient
    n = hessian.shape[-1]
    eye = torch.eye(n, dtype=dtype, device=hessian.device)
    scale = jacobi_scale(hessian)
    system = hessian * scale.unsqueeze(-1) * scale.unsqueeze(-2) + eye * state.damping.view(
        batch, 1, 1
    )
    inverse = _sweep_inverse(system.permute(1, 2, 0))  # (n, n, B)
    scaled_gradient = (scale * gradient).T  # (n, B)
    step = -scale * (inverse * scaled_gradient.unsqueeze(0)).sum(dim=1).T

    trial_directions = rotate(state.directions, step.reshape(batch, 2, n_lights))
    t_linear, t_cost, t_gradient, t_hessian = evaluate(trial_directions, problems, fixed)

    accept, cost, damping, converged = decide(
        step, t_cost, state.cost, gradient, hessian, state.damping, state.converged,
        problems.goal, tolerance,
    )  # fmt: skip

    return Projected(
        directions=where_accepted(accept, trial_directions, state.directions),
        linear=where_accepted(accept, t_linear, state.linear),
        hessian=where_accepted(accept, t_hessian, hessian),
        gradient=where_accepted(accept, t_gradient, gradient),
        cost=cost,
        damping=damping,
        converged=converged,
        iterations=state.iterations + (~state.converged).to(state.iterations.dtype),
    )


def run(
    state: Projected,
    problems: Problems,
    fixed: torch.Tensor,
    until: int,
    tolerance: float,
    cap: torch.Tensor | None = None,
) -> Projected:
    """Iterate until every problem has converged or ``until`` iterations have run.

    Converged problems are dropped from the working batch as they accumulate, so the cost of
    an iteration follows the problems still moving. ``cap`` (B,) optionally stops each problem
    once its iteration count (``state.iterations``, earlier runs included) reaches it; such a
    problem is held, not marked converged.
    """
    full, active = state, None
    for _ in range(until):
        capped = None if cap is None else state.iterations >= cap
        done = state.converged if capped is None else state.converged | capped
        if bool(done.all()):
            break
        if int(done.sum()) * 4 >= done.numel():  # compact once a quarter has finished
            keep_index = torch.nonzero(~done).squeeze(1)
            if active is None:
                full, active = state, keep_index
            else:
                full = full.update(active, state)
                active = active[keep_index]
            state = state.select(keep_index)
            problems = problems.select(keep_index)
            cap = None if cap is None else cap[keep_index]
            capped = None if capped is None else capped[keep_index]
        if capped is None or not bool(capped.any()):
            state = iterate(state, problems, fixed, tolerance)
        else:
            really = state.converged
            state.converged = really | capped  # held for this step
            state = iterate(state, problems, fixed, tolerance)
            state.converged = state.converged & ~(capped & ~really)
    return state if active is None else full.update(active, state)


def solve(
    normals: torch.Tensor,
    targets: torch.Tensor,
    which: torch.Tensor,
    directions: torch.Tensor,
    damping: torch.Tensor,
    iterations: torch.Tensor,
    ka: float,
    hold_ambient: bool,
    until: int,
    tolerance: float,
) -> tuple[torch.Tensor, ...]:
    """``native.solve`` by this module's batched solver, in the targets' dtype: the same
    arguments and results (start evaluated, then each problem run to convergence or until its
    iteration count, earlier iterations included, reaches ``until``)."""
    dtype, device = targets.dtype, targets.device
    n_lights = directions.shape[1]
    fixed = torch.zeros(1 + n_lights, dtype=torch.bool, device=device)
    fixed[0] = bool(hold_ambient)
    ka_t = torch.as_tensor(ka, dtype=dtype, device=device)
    problems = Problems.of(targets, normals.to(dtype), ka_t, tolerance).select(which.to(device))
    state = start(directions.to(device, dtype), problems, fixed)
    state.damping = damping.to(device, dtype)
    state.iterations = iterations.to(device, torch.int64).clone()
    remaining = until - int(state.iterations.min()) if state.iterations.numel() else 0
    cap = torch.full_like(state.iterations, until)
    state = run(state, problems, fixed, max(remaining, 0), tolerance, cap)
    return (
        state.directions, state.linear, state.cost, state.damping, state.iterations,
        state.converged,
    )  # fmt: skip
