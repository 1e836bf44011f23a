r"""lightfit's whole estimator as a traceable module: what ``fit.onnx`` computes.

The torch backend's algorithm (METHOD.md, section 5.5; ``search``, ``starts``, ``driver``,
``projection``) for the default model, a light count, an ambient coefficient and probe normals
fixed at export, with the search effort of :func:`lightfit_torch.solver.search.search_effort`
(or any :class:`~lightfit_torch.solver.search.Effort`) turned into fixed budgets:

1. Starts (``starts.start_directions``): greedy matching pursuit over the 642-lobe dictionary
   on the screening points, and the seeded scattered directions of ``lightfit fit`` (drawn as
   for its float32 targets).
2. Screening (``search``): every start, on the ``screen_points`` even subset of the normals,
   for ``halve_after`` driver steps; the better half on for the rest of ``prune_after``; the
   ``keep`` best of each panorama (``TopK``).
3. Refinement on every normal until ``max_iterations`` steps per start, screening included;
   the start whose lights shade the panorama's true IBL at the dense normals best wins
   (``search._judged``: the squared error at ``dense.dense_normals()``, in float64; ``ArgMin``),
   as in ``lightfit fit``, which gives ``fit_lights`` the panoramas' dense targets.

Fixed budgets, the results of ``driver.run``: it stops when every problem has finished; here
each stage runs the largest number of steps any start can take in it (``until`` in the first
stage, ``until - 1`` after, since every start has taken at least one step before), and a
start that has converged or used its ``until`` steps stays put exactly as there.

Traceable maths. ``projection.Projected`` takes the lobes' derivatives by ``torch.func.jvp``
and solves its small systems with ``torch.linalg``. The TorchScript exporter takes neither
(torch 2.13: ``aten::_new_zeros_with_same_feature_meta``, which jvp records, has no ONNX
symbolic; ONNX has no factorisation), and the dynamo exporter needs ``onnxscript``.
:class:`TracedProjected` is the same problem with the default model's derivative written out
(the slope of :math:`\max(0, n\cdot d)` along tangent :math:`t_a` is :math:`[n\cdot d > 0]\,
(n\cdot t_a)`, eq. 13-14 and section 5.2) and every solve unrolled (``linalg``);
``tests/test_onnx.py`` checks it against the torch backend problem by problem.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import asdict, replace

import torch
from torch import Tensor

from lightfit_torch.dense import dense_normals as default_dense_normals
from lightfit_torch.dense import dense_squared_error
from lightfit_torch.frames import luminance, tangent_basis
from lightfit_torch.solver import driver
from lightfit_torch.solver.linalg import (
    UNROLLED,
    cholesky_solve_unrolled,
    lower_solve_unrolled,
    nonnegative_linear,
    ridge_least_squares,
)
from lightfit_torch.solver.search import (
    Effort,
    SearchStage,
    narrowings,
    search_effort,
    stages,
)
from lightfit_torch.solver.starts import ka_tensor, lobe_tables, screening_points
from lightfit_torch.solver.varpro import Projected

__all__ = ["Estimator", "TracedProjected", "scattered_directions", "stages"]


def scattered_directions(n_random: int, n_lights: int, seed: int = 0) -> torch.Tensor:
    """The scattered start directions (1, n_random, N, 3) of ``lightfit fit``: those of
    ``starts.start_directions`` for float32 targets (the draw depends on the dtype)."""
    generator = torch.Generator().manual_seed(seed)
    scattered = torch.randn(1, n_random, n_lights, 3, generator=generator, dtype=torch.float32)
    return scattered / scattered.norm(dim=-1, keepdim=True)


class TracedProjected(Projected):
    """``projection.Projected`` for the default model, traceable: the same cost, gradient and
    Kaufman matrix (module docstring) from analytic slopes and unrolled solves."""

    def rows(self, directions: torch.Tensor, shape: torch.Tensor) -> torch.Tensor:
        """(B, 3N, P): the clamped cosines, then their slopes along t1 and along t2."""
        n_lights = directions.shape[1]
        t1, t2 = tangent_basis(directions)
        design = torch.cat((directions, t1, t2), dim=1) @ self.normals.T  # (B, 3N, P)
        cosines = design[:, :n_lights]
        lit = (cosines > 0).to(design.dtype).repeat(1, 2, 1)
        return torch.cat((torch.relu(cosines), design[:, n_lights:] * lit), dim=1)

    def linearize(self, point) -> driver.Linearization:
        """As ``Projected.linearize`` (the same products, in the same order)."""
        directions, shape = point[0], point[1]
        targets_t, ka = self.targets_t, self.ka
        batch, n_lights, _ = directions.shape
        n_points = targets_t.shape[-1]
        rows = self.rows(directions, shape)
        lobes, slopes = rows[:, :n_lights], rows[:, n_lights:]
        gram = rows @ rows.transpose(-1, -2)
        sums = ka * rows.sum(dim=-1)
        corner = torch.full_like(gram[:, :1, :1], ka * ka * n_points)
        phi_phi = torch.cat(
            (
                torch.cat((corner, sums[:, None, :n_lights]), dim=-1),
                torch.cat((sums[:, :n_lights, None], gram[:, :n_lights, :n_lights]), dim=-1),
            ),
            dim=1,
        )
        rhs = torch.cat(
            ((ka * self.target_sums).unsqueeze(1), lobes @ targets_t.transpose(-1, -2)), dim=1
        )
        fixed = torch.zeros(phi_phi.shape[-1], dtype=torch.bool)
        if self.hold_ambient:
            fixed[0] = True
        linear, factor = nonnegative_linear(phi_phi, rhs, fixed, UNROLLED)
        radiance = linear[:, 1:]
        residual = torch.baddbmm(
            (ka * linear[:, 0]).unsqueeze(-1) - targets_t, radiance.transpose(-1, -2), lobes
        )
        cost = 0.5 * residual.square().sum(dim=(-1, -2))
        n_slots = slopes.shape[1] // n_lights
        radiance_rep = radiance.repeat(1, n_slots, 1)
        gradient = ((slopes @ residual.transpose(-1, -2)) * radiance_rep).sum(dim=-1)
        cross = torch.cat((sums[:, None, n_lights:], gram[:, :n_lights, n_lights:]), dim=1)
        if self.hold_ambient:
            cross = torch.cat((torch.zeros_like(cross[:, :1]), cross[:, 1:]), dim=1)
        whitened = lower_solve_unrolled(factor, cross)
        projected = whitened.transpose(-1, -2) @ whitened
        hessian = (gram[:, n_lights:, n_lights:] - projected) * (
            radiance_rep @ radiance_rep.transpose(-1, -2)
        )
        return driver.Linearization((directions, shape, linear), cost, gradient, hessian)


def _problems(
    targets: torch.Tensor, copies: int, tolerance: float
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``Projected.of``'s data for ``copies`` starts of each of the B panoramas
    (panorama-major): targets_t (B copies, 3, P), goal (B copies,), target_sums (B copies, 3)."""
    n_points = targets.shape[1]
    targets_t = targets.transpose(-1, -2).unsqueeze(1).expand(-1, copies, -1, -1)
    targets_t = targets_t.reshape(-1, 3, n_points)
    goal = 0.5 * tolerance**2 * targets_t.square().sum(dim=(-1, -2))
    return targets_t, goal, targets_t.sum(dim=-1)


class Estimator(torch.nn.Module):
    """Probe radiances (B, P, 3) and dense targets (B, D, 3) float32 -> ambient (B, 3),
    directions (B, N, 3), radiance (B, N, 3) and rel_rmse (B,), float32, by lightfit's search
    (module docstring).

    Args:
        normals: (P, 3) unit probe normals the targets are given at.
        n_lights: N; ka: ambient coefficient (0: no ambient).
        effort: the search effort (default ``search_effort(n_lights)``).
        dtype: the arithmetic inside (float64: the torch backend's reference precision); the
            judge is float64 whatever it is, as ``search._judged``.
        dense_normals: (D, 3) unit normals the dense targets are given at (default
            ``dense.dense_normals()``).
    """

    def __init__(
        self,
        normals: torch.Tensor,
        n_lights: int,
        ka: float = 1.0,
        effort: Effort | None = None,
        dtype: torch.dtype = torch.float64,
        dense_normals: torch.Tensor | None = None,
    ) -> None:
        super().__init__()
        self.effort = search_effort(n_lights) if effort is None else effort
        self.n_lights, self.ka, self.dtype = n_lights, float(ka), dtype
        if dense_normals is None:
            dense_normals = default_dense_normals(torch.float64)
        self.register_buffer("dense_normals", dense_normals.to(torch.float64))
        normals = normals.to(dtype)
        # Each subset a copy of its own: screening_points caches its subsets (one tensor for
        # every stage of one count), and a traced module refuses two buffers that are one.
        subset = screening_points(normals, self.effort.screen_points).clone()
        coarse = normals[subset]
        tables = lobe_tables(coarse, ka_tensor(self.ka, coarse))
        self.register_buffer("subset", subset)
        self.register_buffer("normals", normals)
        self.register_buffer("coarse_normals", coarse)
        # Each narrowing stage's subset (one point where the effort has no such stage).
        for narrowing in narrowings(self.effort):
            narrow = screening_points(normals, max(1, narrowing.points)).clone()
            self.register_buffer(narrowing.name, narrow)
            self.register_buffer(f"{narrowing.name}_normals", normals[narrow])
        for name in ("candidates", "basis", "lobes", "lobe_scores", "ambient_scores", "near"):
            self.register_buffer(name, getattr(tables, name).clone())
        self.register_buffer(
            "scattered", scattered_directions(self.effort.n_random, n_lights).to(dtype)
        )
        self.n_starts = self.effort.n_starts + self.effort.n_random
        self.plan = stages(self.effort, self.n_starts)

    def describe(self) -> dict:
        """Effort and budgets, for the JSON description."""
        return {
            "effort": asdict(self.effort),
            "starts": {"greedy": self.effort.n_starts, "scattered": self.effort.n_random},
            "stages": [
                dict(stage._asdict(), points=self.stage_points(stage)) for stage in self.plan
            ],
        }

    def start_directions(self, coarse: torch.Tensor) -> torch.Tensor:
        """``starts.start_directions`` on coarse targets (B, Pc, 3): (B, S, N, 3)."""
        n_starts, n_lights, ka = self.effort.n_starts, self.n_lights, self.ka
        batch_points = coarse.shape[1]
        lum = luminance(coarse)  # (B, Pc)
        first_scores = lum @ self.basis  # (B, Q)
        masked, firsts = first_scores, []
        for _ in range(n_starts):
            best = masked.argmax(dim=-1)  # (B,)
            firsts.append(best)
            masked = masked.masked_fill(self.near[best], -math.inf)
        chosen = torch.stack(firsts, dim=1).reshape(-1, 1)  # (B*S, 1)
        if n_lights > 1:
            lum_rep = lum.unsqueeze(1).expand(-1, n_starts, -1).reshape(-1, batch_points, 1)
            base_scores = first_scores.unsqueeze(1).expand(-1, n_starts, -1)
            base_scores = base_scores.reshape(-1, first_scores.shape[-1])
            ones = ka * torch.ones_like(lum_rep)
            for _ in range(1, n_lights):
                columns = self.lobes.T[chosen].transpose(-1, -2)  # (B*S, Pc, k)
                design = torch.cat((ones, columns), dim=-1) if ka > 0 else columns
                coeff = ridge_least_squares(design, lum_rep, UNROLLED)[..., 0]
                scores = base_scores
                if ka > 0:
                    scores = scores - coeff[:, :1] * self.ambient_scores
                    coeff = coeff[:, 1:]
                scores = scores - (coeff.unsqueeze(1) @ self.lobe_scores[chosen])[:, 0]
                scores = scores.scatter(1, chosen, -math.inf)
                chosen = torch.cat((chosen, scores.argmax(dim=-1, keepdim=True)), dim=1)
        directions = self.candidates[chosen].reshape(-1, n_starts, n_lights, 3)
        if self.effort.n_random:
            scattered = self.scattered.expand(directions.shape[0], -1, -1, -1)
            directions = torch.cat((directions, scattered), dim=1)
        return directions

    # The pieces below take and return plain tensors, so that each traces on its own and a
    # scripted loop (:func:`loop_module`) can run a stage's steps as one ONNX Loop.

    def begin(self, targets: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """targets (B, P, 3) -> the targets and their screening subset in the arithmetic's
        dtype, the start directions (B S, N, 3), damping (B S,) and iterations (B S,)."""
        full = targets.to(self.dtype)
        coarse = full[:, self.subset]
        directions = self.start_directions(coarse).reshape(-1, self.n_lights, 3)
        damping = torch.full_like(directions[:, 0, 0], driver.LM.damping_start)
        iterations = torch.zeros_like(directions[:, 0, 0], dtype=torch.int64)
        return full, coarse, directions, damping, iterations

    def stage_points(self, stage: SearchStage) -> str | int:
        """The points a stage fits, for the description: ``all`` or how many."""
        if stage.points == "all":
            return "all"
        subset = self.subset if stage.points == "screen" else getattr(self, stage.points)
        return int(subset.numel())

    def stage_targets(self, index: int, full: torch.Tensor, coarse: torch.Tensor):
        """The targets stage ``index`` fits, from those of :meth:`begin`."""
        points = self.plan[index].points
        if points in ("screen", "all"):
            return coarse if points == "screen" else full
        return full[:, getattr(self, points)]  # a narrowing stage's subset

    def _problem(self, stage: SearchStage, targets_t, goal, target_sums) -> TracedProjected:
        if stage.points in ("screen", "all"):
            normals = self.coarse_normals if stage.points == "screen" else self.normals
        else:  # a narrowing stage's subset
            normals = getattr(self, f"{stage.points}_normals")
        return TracedProjected(normals, targets_t, self.ka, self.ka == 0.0, goal, target_sums)

    def stage_start(
        self, index: int, points: torch.Tensor, directions, damping, iterations
    ) -> tuple[torch.Tensor, ...]:
        """Stage ``index``'s problems (targets_t, goal, target_sums) and the driver state
        (directions, linear, cost, gradient, hessian, damping, converged, iterations) at its
        start; ``points``: (B, P or Pc, 3) the targets the stage fits."""
        stage = self.plan[index]
        problem = self._problem(stage, *_problems(points, stage.starts, self.effort.tolerance))
        shape = directions[..., :0]
        state = driver.start(problem, (directions, shape, None), damping, iterations)
        return (problem.targets_t, problem.goal, problem.target_sums, *_flat(state))

    def stage_step(self, index: int, targets_t, goal, target_sums, *flat) -> tuple:
        """One driver step of stage ``index``: a start that has converged or taken the stage's
        ``until`` steps in all stays put (as in ``driver.run``). Returns the state, flat."""
        stage = self.plan[index]
        problem = self._problem(stage, targets_t, goal, target_sums)
        state = _state(flat)
        capped = state.iterations >= stage.until
        really = state.converged
        state = driver.step(
            replace(state, converged=really | capped), problem, self.effort.tolerance,
            cholesky_solve_unrolled,
        )  # fmt: skip
        state.converged = state.converged & ~(capped & ~really)
        return _flat(state)

    def judged(self, dense: torch.Tensor, directions, linear) -> torch.Tensor:
        """``search._judged``: (B, S) squared error (``dense.dense_squared_error``), in float64,
        of each refined start's lights on the dense normals against the dense targets
        ``dense`` (B, D, 3) of its panorama;
        ``directions`` (B S, N, 3), ``linear`` (B S, 1 + N, 3), panorama-major."""
        batch = dense.shape[0]
        linear = linear.view(batch, -1, *linear.shape[1:])  # (B, S, 1 + N, 3)
        directions = directions.view(batch, -1, *directions.shape[1:])  # (B, S, N, 3)
        return dense_squared_error(
            dense.unsqueeze(1), linear[:, :, 0], directions, linear[:, :, 1:], self.ka,
            self.dense_normals,
        )  # fmt: skip

    def stage_end(self, index: int, dense: torch.Tensor, *flat) -> tuple[torch.Tensor, ...]:
        """The survivors of stage ``index`` (after the refinement, the best start of each
        panorama by :meth:`judged` on the dense targets ``dense`` (B, D, 3), which the
        screening stages ignore): directions, damping, iterations, linear (B', 1 + N, 3) and
        cost."""
        stage = self.plan[index]
        state = _state(flat)
        costs = state.cost.view(-1, stage.starts)
        if index == len(self.plan) - 1:
            directions, _, linear = state.point
            best = self.judged(dense, directions, linear).argmin(dim=-1, keepdim=True)
        else:
            best = torch.topk(costs, stage.survivors, dim=1, largest=False).indices
        panorama = torch.arange(costs.shape[0]).unsqueeze(1)
        chosen = state.select((best + stage.starts * panorama).reshape(-1))
        directions, _, linear = chosen.point
        return directions, chosen.damping, chosen.iterations, linear, chosen.cost

    def finish(self, full: torch.Tensor, directions, linear, cost) -> tuple[torch.Tensor, ...]:
        """The outputs, float32: ambient (B, 3), directions, radiance (B, N, 3), rel_rmse."""
        error = (2.0 * cost).clamp_min(0.0).sqrt()
        scale = full.square().sum(dim=(-1, -2)).sqrt()
        tiny = torch.finfo(torch.float32).tiny
        rel_rmse = torch.where(scale > tiny, error / scale.clamp_min(tiny), error)
        return tuple(
            x.to(torch.float32) for x in (linear[:, 0], directions, linear[:, 1:], rel_rmse)
        )

    def forward(self, targets: torch.Tensor, dense: torch.Tensor) -> tuple[torch.Tensor, ...]:
        full, coarse, directions, damping, iterations = self.begin(targets)
        for index, stage in enumerate(self.plan):
            problem_and_state = self.stage_start(
                index, self.stage_targets(index, full, coarse), directions, damping, iterations
            )
            problem, flat = problem_and_state[:3], problem_and_state[3:]
            for _ in range(stage.steps):
                flat = self.stage_step(index, *problem, *flat)
            directions, damping, iterations, linear, cost = self.stage_end(index, dense, *flat)
        return self.finish(full, directions, linear, cost)


def _flat(state: driver.State) -> tuple[torch.Tensor, ...]:
    directions, _, linear = state.point
    return (
        directions, linear, state.cost, state.gradient, state.hessian, state.damping,
        state.converged, state.iterations,
    )  # fmt: skip


def _state(flat) -> driver.State:
    directions, linear, cost, gradient, hessian, damping, converged, iterations = flat
    return driver.State(
        (directions, directions[..., :0], linear), cost, gradient, hessian, damping, converged,
        iterations,
    )  # fmt: skip


class _Piece(torch.nn.Module):
    """One method of an :class:`Estimator` as a module of its own, to be traced."""

    def __init__(self, estimator: Estimator, method: str, index: int | None = None) -> None:
        super().__init__()
        self.estimator, self.method, self.index = estimator, method, index

    def forward(self, *args):
        if self.method == "stage_start":
            full, coarse, *rest = args
            points = self.estimator.stage_targets(self.index, full, coarse)
            return self.estimator.stage_start(self.index, points, *rest)
        method = getattr(self.estimator, self.method)
        return method(*args) if self.index is None else method(self.index, *args)


class _StageLoop(torch.nn.Module):
    """A stage: its start, its steps as one loop (an ONNX Loop once exported), its survivors."""

    def __init__(self, start, step, end, steps: int) -> None:
        super().__init__()
        self.start, self.step, self.end = start, step, end
        # A tensor, not an int: a loop over a constant count would be unrolled by the exporter.
        self.register_buffer("steps", torch.tensor(steps))

    def forward(
        self,
        full: Tensor,
        coarse: Tensor,
        dense: Tensor,
        directions: Tensor,
        damping: Tensor,
        iterations: Tensor,
    ) -> tuple[Tensor, Tensor, Tensor, Tensor, Tensor]:
        begun = self.start(full, coarse, directions, damping, iterations)
        targets_t, goal, sums = begun[0], begun[1], begun[2]
        d, lin, c, g, h, dm, cv, it = (
            begun[3], begun[4], begun[5], begun[6], begun[7], begun[8], begun[9], begun[10]
        )  # fmt: skip
        for _ in range(int(self.steps)):
            d, lin, c, g, h, dm, cv, it = self.step(
                targets_t, goal, sums, d, lin, c, g, h, dm, cv, it
            )
        return self.end(dense, d, lin, c, g, h, dm, cv, it)


class _Looped(torch.nn.Module):
    """The whole estimator from traced pieces, each stage's steps in a loop."""

    def __init__(self, begin, stages: list[_StageLoop], finish) -> None:
        super().__init__()
        self.begin, self.stages, self.finish = begin, torch.nn.ModuleList(stages), finish

    def forward(self, targets: Tensor, dense: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        full, coarse, directions, damping, iterations = self.begin(targets)
        linear, cost = directions, damping
        for stage in self.stages:
            directions, damping, iterations, linear, cost = stage(
                full, coarse, dense, directions, damping, iterations
            )
        return self.finish(full, directions, linear, cost)


def looped(
    estimator: Estimator, example: torch.Tensor, dense: torch.Tensor
) -> torch.jit.ScriptModule:
    """The estimator as a script module whose stages loop over traced driver steps.

    Each piece is traced on the intermediate values of an eager run on ``example`` (B, P, 3)
    and its dense targets ``dense`` (B, D, 3); the loops stay loops, so the exported graph
    holds one copy of each stage's step.
    """

    def trace(piece: _Piece, inputs: tuple) -> torch.jit.ScriptModule:
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", category=torch.jit.TracerWarning)
            warnings.filterwarnings("ignore", category=DeprecationWarning)
            return torch.jit.trace(piece, inputs, check_trace=False)

    with torch.no_grad():
        begun = estimator.begin(example)
        begin = trace(_Piece(estimator, "begin"), (example,))
        full, coarse, directions, damping, iterations = begun
        loops = []
        for index, stage in enumerate(estimator.plan):
            inputs = (full, coarse, directions, damping, iterations)
            start = trace(_Piece(estimator, "stage_start", index), inputs)
            started = _Piece(estimator, "stage_start", index)(*inputs)
            problem, flat = started[:3], started[3:]
            step = trace(_Piece(estimator, "stage_step", index), (*problem, *flat))
            for _ in range(stage.steps):
                flat = estimator.stage_step(index, *problem, *flat)
            end = trace(_Piece(estimator, "stage_end", index), (dense, *flat))
            directions, damping, iterations, linear, cost = estimator.stage_end(index, dense, *flat)
            loops.append(_StageLoop(start, step, end, stage.steps))
        finish = trace(_Piece(estimator, "finish"), (full, directions, linear, cost))
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", category=DeprecationWarning)
        return torch.jit.script(_Looped(begin, loops, finish))
