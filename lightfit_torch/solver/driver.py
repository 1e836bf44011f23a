r"""The one Levenberg-Marquardt driver: per-problem state, damping, decision and stopping rule.

Every solver of the package runs this loop: the variable-projection fit of every backend
(``projection`` in torch, ``native`` as a compiled accelerator of the same step) and the
fixed-iteration polish :func:`lightfit_torch.fit.refine_lights` that ``refine.onnx`` exports.
What differs between them is only the *problem*: how a point is linearized (cost, gradient
and Gauss-Newton matrix), how a step moves it, and which unknowns a step holds. The driver
owns the rest (METHOD.md, section 5):

Step. Levenberg-Marquardt on the Jacobi-scaled normal equations,
:math:`(\hat H + \lambda I)\,y = -\hat g` with :math:`\hat H = D H D`, :math:`D = \mathrm{diag}
(H)^{-1/2}` (floored), and one damping :math:`\lambda` per problem. Unknowns the problem holds
for the step (an active set) get a unit row and column and no step.

Decision. A step is kept if it lowers the cost (then :math:`\lambda \leftarrow
\lambda \cdot` ``damping_down``, floored at ``damping_min``), else dropped (:math:`\lambda
\leftarrow \lambda \cdot` ``damping_up``, capped at ``damping_max``); a failed factorisation
(a non-finite step) counts as a dropped step.

Stopping rule, per problem: converged when a kept step with little damping (:math:`\lambda \le`
``damping_converged``) lowers the cost by less than ``tolerance`` times the cost; when a
dropped step's predicted gain is below ``tolerance`` times the cost (nothing left to gain in
this precision); when the cost falls below the problem's ``goal`` (an exact fit:
``tolerance**2`` times :math:`\tfrac12\lVert L\rVert^2`); or when :math:`\lambda` reaches
``damping_max`` (no step lowers the cost: a stationary point). Otherwise after the iteration
limit. A converged problem stays put.

:func:`step` has no data-dependent Python control flow (it traces to ONNX as it is);
:func:`run` loops it, dropping finished problems from the working batch as they accumulate.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, fields, replace
from typing import NamedTuple, Protocol

import torch

from lightfit_torch.solver.linalg import cholesky_solve

__all__ = [
    "LM",
    "Constants",
    "Linearization",
    "Problem",
    "State",
    "decide",
    "jacobi_scale",
    "run",
    "start",
    "step",
    "where_accepted",
]

LinearSolve = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]


class Constants(NamedTuple):
    """The driver's constants; the compiled kernel receives them in this order (a double array).

    Attributes:
        damping_start: damping of a problem's first step.
        damping_down: factor on the damping after a kept step.
        damping_up: factor on the damping after a dropped step.
        damping_min: floor of the damping.
        damping_max: ceiling; a problem whose damping reaches it has converged (no step lowers
            its cost: a stationary point).
        damping_converged: damping at or below which a small gain means convergence.
    """

    damping_start: float = 1e-3
    damping_down: float = 0.2
    damping_up: float = 5.0
    damping_min: float = 1e-9
    damping_max: float = 1e10
    damping_converged: float = 1e-2


LM = Constants()


class Linearization(NamedTuple):
    """A problem linearized at a point: the point (completed by the problem, e.g. with its
    optimal linear part), cost (B,) = 0.5 ||r||^2, gradient (B, n) and Gauss-Newton matrix
    (B, n, n)."""

    point: tuple[torch.Tensor, ...]
    cost: torch.Tensor
    gradient: torch.Tensor
    hessian: torch.Tensor


class Problem(Protocol):
    """B least-squares problems as the driver sees them (``projection.Projected`` and
    ``refine.FullProblem`` implement it)."""

    goal: torch.Tensor  # (B,) cost at or below which a problem counts as fitted exactly

    def linearize(self, point: tuple[torch.Tensor, ...]) -> Linearization: ...

    def retract(
        self, point: tuple[torch.Tensor, ...], step: torch.Tensor
    ) -> tuple[torch.Tensor, ...]: ...

    def held(self, point: tuple[torch.Tensor, ...], gradient: torch.Tensor) -> torch.Tensor | None:
        """(B, n) bool, unknowns held for the next step (None: none)."""
        ...

    def select(self, index: torch.Tensor) -> Problem: ...


@dataclass
class State:
    """Driver state of B problems.

    Attributes:
        point: the problem's parameters, each tensor (B, ...) (the problem's own layout).
        cost: (B,); gradient: (B, n); hessian: (B, n, n): the linearization at ``point``.
        damping: (B,); converged: (B,) bool; iterations: (B,) int64, steps taken.
    """

    point: tuple[torch.Tensor, ...]
    cost: torch.Tensor
    gradient: torch.Tensor
    hessian: torch.Tensor
    damping: torch.Tensor
    converged: torch.Tensor
    iterations: torch.Tensor

    def select(self, index: torch.Tensor) -> State:
        return State(
            point=tuple(x[index] for x in self.point),
            **{f.name: getattr(self, f.name)[index] for f in fields(self) if f.name != "point"},
        )

    def update(self, index: torch.Tensor, part: State) -> State:
        """This state with the problems at ``index`` replaced by those of ``part``."""
        return State(
            point=tuple(
                x.index_copy(0, index, y) for x, y in zip(self.point, part.point, strict=True)
            ),
            **{
                f.name: getattr(self, f.name).index_copy(0, index, getattr(part, f.name))
                for f in fields(self)
                if f.name != "point"
            },
        )


def start(
    problem: Problem,
    point: tuple[torch.Tensor, ...],
    damping: torch.Tensor | None = None,
    iterations: torch.Tensor | None = None,
    constants: Constants = LM,
) -> State:
    """State at a start point; damping (B,) and iterations (B,) default to a fresh start."""
    lin = problem.linearize(point)
    batch, device = lin.cost.shape[0], lin.cost.device
    if damping is None:
        damping = torch.full((batch,), constants.damping_start, dtype=lin.cost.dtype, device=device)
    if iterations is None:
        iterations = torch.zeros(batch, dtype=torch.int64, device=device)
    return State(
        lin.point, lin.cost, lin.gradient, lin.hessian,
        damping=damping.to(lin.cost.dtype),
        converged=torch.zeros(batch, dtype=torch.bool, device=device),
        iterations=iterations,
    )  # fmt: skip


def jacobi_scale(hessian: torch.Tensor) -> torch.Tensor:
    """(B, n) 1 / sqrt(diag H), floored: Jacobi scaling keeps float32 well conditioned when
    radiances span many decades."""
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
    constants: Constants = LM,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """The decision after a trial step (module docstring).

    Args:
        step: (B, n) the step tried (non-finite where its solve failed).
        trial_cost: (B,) the cost there; cost, damping, converged: (B,) the state's.
        gradient: (B, n) and hessian (B, n, n) of the quadratic model at the state.
        goal: (B,) cost at or below which a fit counts as exact.

    Returns:
        accept (B,) bool, and the new cost, damping and converged.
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
    small_gain = ((cost - trial_cost) <= tolerance * cost) & (
        damping <= constants.damping_converged
    )
    new_damping = torch.where(
        accept,
        (damping * constants.damping_down).clamp_min(constants.damping_min),
        (damping * constants.damping_up).clamp_max(constants.damping_max),
    )
    new_damping = torch.where(converged, damping, new_damping)
    new_cost = torch.where(accept, trial_cost, cost)
    new_converged = (
        converged
        | (accept & small_gain)
        | (~accept & negligible)
        | (new_cost <= goal)
        | (new_damping >= constants.damping_max)
    )
    return accept, new_cost, new_damping, new_converged


def step(
    state: State,
    problem: Problem,
    tolerance: float,
    solve: LinearSolve = cholesky_solve,
    constants: Constants = LM,
) -> State:
    """One Levenberg-Marquardt iteration for every problem; converged problems stay put.

    Args:
        state: the B problems' state; problem: their data.
        tolerance: relative cost decrease below which a problem has converged.
        solve: ``solve(A (B, n, n), rhs (B, n)) -> x (B, n)`` for SPD A, non-finite where it
            fails (default :func:`lightfit_torch.solver.linalg.cholesky_solve`).
    """
    hessian, gradient = state.hessian, state.gradient
    batch, n = gradient.shape
    eye = torch.eye(n, dtype=hessian.dtype, device=hessian.device)
    scale = jacobi_scale(hessian)
    diagonal = state.damping.view(batch, 1, 1)
    held = problem.held(state.point, gradient)
    if held is not None:
        scale = scale * (~held).to(scale.dtype)  # held unknowns: a unit row, no step
        diagonal = diagonal + held.to(scale.dtype).unsqueeze(-1)
    system = hessian * scale.unsqueeze(-1) * scale.unsqueeze(-2) + eye * diagonal
    trial_step = -scale * solve(system, scale * gradient)
    trial = problem.linearize(problem.retract(state.point, trial_step))
    accept, cost, damping, converged = decide(
        trial_step, trial.cost, state.cost, gradient, hessian, state.damping, state.converged,
        problem.goal, tolerance, constants,
    )  # fmt: skip
    return State(
        point=tuple(
            where_accepted(accept, t, p) for t, p in zip(trial.point, state.point, strict=True)
        ),
        cost=cost,
        gradient=where_accepted(accept, trial.gradient, gradient),
        hessian=where_accepted(accept, trial.hessian, hessian),
        damping=damping,
        converged=converged,
        iterations=state.iterations + (~state.converged).to(state.iterations.dtype),
    )


def run(
    state: State,
    problem: Problem,
    until: int,
    tolerance: float,
    solve: LinearSolve = cholesky_solve,
    constants: Constants = LM,
) -> State:
    """Iterate until every problem has converged or taken ``until`` steps in all.

    A problem whose iteration count (``state.iterations``, earlier runs included) reaches
    ``until`` is held, not marked converged. Finished problems are dropped from the working
    batch once a quarter of it has finished, so the cost of an iteration follows the problems
    still moving.
    """
    full, active = state, None
    remaining = until - int(state.iterations.min()) if state.iterations.numel() else 0
    for _ in range(max(0, remaining)):
        capped = state.iterations >= until
        done = state.converged | capped
        if bool(done.all()):
            break
        if int(done.sum()) * 4 >= done.numel():
            keep = torch.nonzero(~done).squeeze(1)
            if active is None:
                full, active = state, keep
            else:
                full = full.update(active, state)
                active = active[keep]
            state, problem = state.select(keep), problem.select(keep)
            capped = capped[keep]
        really = state.converged
        held = replace(state, converged=really | capped)
        state = step(held, problem, tolerance, solve, constants)
        state.converged = state.converged & ~(capped & ~really)
    return state if active is None else full.update(active, state)
