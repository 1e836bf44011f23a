"""The search over starts: screening, then refinement, of every start of every panorama.

Per block of panoramas: the starts (``starts``) are screened for ``prune_after`` iterations on
an even subset of the probe points (all of them until ``halve_after`` iterations, when there
are more than twice ``keep``; the better half after), then the ``keep`` best of each panorama
are refined on every point until ``max_iterations`` (screening included, counted per start,
each start keeping its damping). Where the effort narrows (``narrow_points``), the ``keep``
are first refined on a larger even subset until ``narrow_until`` iterations, and only the
``narrow_keep`` of lowest cost there go on to every point; where it narrows twice
(``pre_narrow_points``), the ``keep`` are refined on a subset between the two first, until
``pre_narrow_until``, and the ``pre_narrow_keep`` of lowest cost there go on to the
narrowing. The lowest cost wins, or, given the panoramas' true IBL at dense normals
(``judge``), the lowest dense error: a start that fits the probe points a little better can
shade worse between them. Every stage is one call of the driver (``backends.run_lm``) on all
the block's problems at once.

Blocks: the compiled kernel releases the GIL, so its blocks run side by side in as many Python
threads as torch has intra-op threads (read, never set); the torch backend runs its blocks
one after another, each as large as a bound on its working set allows, and lets torch spread
every operation over its threads (or the GPU).
"""

from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import NamedTuple

import torch

from lightfit_torch import native
from lightfit_torch.dense import dense_squared_error
from lightfit_torch.model import LightModel
from lightfit_torch.solver import driver
from lightfit_torch.solver.backends import Solved, run_lm
from lightfit_torch.solver.starts import screening_points, start_directions

__all__ = [
    "GROW_AFTER", "Effort", "Found", "Judge", "Narrowing", "SearchStage", "narrowings", "search",
    "search_effort", "stages",
]  # fmt: skip

# Panoramas per block of the compiled kernel: bounds the starts' (B, Q) score tables.
NATIVE_LARGEST_BLOCK = 256
# Beyond this many lights ``fit.fit_lights`` also starts a fit of N from the fit of N - 1 and
# one more light (``starts.grown_start``), so the error on the fitted points never rises with N.
GROW_AFTER = 8
# Elements of the torch backend's largest tensor (the rows of ``projection``) per block.
TORCH_BLOCK_ELEMENTS = 1 << 23


@dataclass(frozen=True)
class Effort:
    """How hard the search works (see the module docstring).

    Attributes:
        n_starts: greedy starts per panorama; n_random: scattered starts per panorama.
        screen_points: probe points (an even subset) on which the starts are screened.
        halve_after: screening iterations after which only the better half of the starts go
            on (0: all of them throughout); prune_after: screening iterations in all.
        keep: starts refined per panorama (0: all of them).
        pre_narrow_points: probe points (an even subset) on which the kept starts are refined
            first of all, until ``pre_narrow_until`` iterations, after which the
            ``pre_narrow_keep`` best of each panorama go on (0: no such stage).
        narrow_points: probe points (an even subset) on which the kept starts are refined
            next, until ``narrow_until`` iterations, after which the ``narrow_keep`` best of
            each panorama go on to every point (0: no such stage).
        max_iterations: iteration limit per start, screening included.
        tolerance: the driver's stopping tolerance.
        native_block: smallest block of the compiled kernel (panoramas).
    """

    n_starts: int = 8
    n_random: int = 0
    screen_points: int = 60
    halve_after: int = 2
    prune_after: int = 4
    keep: int = 2
    pre_narrow_points: int = 0
    pre_narrow_until: int = 0
    pre_narrow_keep: int = 0
    narrow_points: int = 0
    narrow_until: int = 0
    narrow_keep: int = 0
    max_iterations: int = 30
    tolerance: float = 1e-6
    native_block: int = 16


def search_effort(n_lights: int) -> Effort:
    """Default search effort by light count, measured on rotated sample panoramas against
    scipy's best of 8 (see the README): one or two lights find their optimum from the greedy
    starts alone; three or four need scattered starts too and five survivors of the screening;
    with more lights the landscape holds many near-equal minima whose order changes late, so
    many starts are screened longer and 16 of them refined."""
    # Screening halves the starts after 2 of its 4 iterations: 10 % fewer evaluations, the same
    # quality (after 1 iteration, a start that only wins late is lost in one sample case).
    if n_lights <= 2:
        return Effort()
    # Measured on the 1280-point probe (limits.FITTING_FACES), choosing by the dense error
    # (Judge), against scipy's best of 8 on 1280 points, scored densely (bench/fit_quality.py):
    # the samples and seeded rotations of them, 24 + 32 + 24 views (--seed 0, 1, 2).
    if n_lights <= 4:
        # Five survivors, not four: at N = 4 on the first 56 views the worst ratio fell from
        # 1.10 to 1.009 (one pair had been 10 % above scipy's best, one other 5 %); all 80
        # within 5 % (worst 1.011), as with six, for a tenth less time.
        # The five are narrowed on 320 points until 25 iterations and the best two finish on
        # all 1280 (at most 5 iterations more; the five's refinement on 1280 had been 98 %
        # of the work): 0.86 against 1.58 ms a fit (24 views in one batch, one thread), on
        # the 24 views of seed 0 the same worst ratio (1.009) and median (1.0000), and on the
        # 24 of seed 1 all within 5 % (worst 1.013, median 1.0000).
        # The five are narrowed on 160 points until 15 iterations first, the best three going
        # on to the 320: 10 % less driver work (0.58-0.63 -> 0.52-0.55 ms a fit by the
        # kernel's step cost), every view of seeds 0, 1 and 2 (the last not tuned on) within
        # 5 % (worst 1.006, 1.020, 1.014 against 1.009, 1.013, 1.011), medians 1.0000,
        # 1.0000, 0.99995; at N = 3 on the 24 of seed 0, 8 % less work and the same worst
        # (1.004) and median (1.0000).
        return Effort(
            n_random=8, keep=5, pre_narrow_points=160, pre_narrow_until=15, pre_narrow_keep=3,
            narrow_points=320, narrow_until=25, narrow_keep=2,
        )  # fmt: skip
    if n_lights > GROW_AFTER:
        # fit.fit_lights adds the fit of N - 1 grown by one light as a start: that start
        # carries the search, and the 16 starts of N = 4 look for a better basin besides.
        return Effort(n_random=8, keep=4)
    # Many near-equal minima whose order changes late: a start 50 % above the best after 30
    # iterations still ends best on 2 % of the panoramas (N = 8), so the screening cannot
    # decide early, and more starts find the lower basins. 48 scattered starts screened for
    # 10 iterations on 120 points, the best 16 refined: at N = 8, all 80 views (three seeded
    # sets) within 5 % of scipy's best (worst 1.047, medians 0.996-0.998); refining 12 of 40,
    # 79 of 80 (one at 1.094). 16 of 40 also gave 80 of 80, but fit.onnx, whose float64
    # search flips between near-equal minima, then met its 2 % bar on 121 of 128 views (123
    # with 56 starts; the bar is 122). The 16 are narrowed on 320 points until 50 iterations
    # and 5 go on to all 1280: 2.4 times as fast (the refinement on 1280 was 80 % of the
    # work). On 144 views (8 samples x 18 rotations, seeds 0-5) 142 within 5 % of scipy's
    # best of 8, as without the narrowing; medians 0.9990, 0.9987, 0.9996 on the three sets
    # (0.9975, 1.0000, 0.9984 without). 4 kept until 40, 15 % faster, also gave 142, but a
    # median of 1.0007 on the seed-5 views (the bench's bar is 1.0005); 6 kept until 60
    # gave 141. Choosing the kept by their dense error was no better than by their cost on
    # the 320 points (61 of the first 64 views against 62, 4 kept).
    # Long runs of few starts: the kernel's blocks are single panoramas, which share out
    # evenly.
    # Narrowed on 480 points instead, 3 going on to all 1280 rather than 5: on the 24 views of
    # seed 0 all within 5 % (worst 1.047, median 0.998) where the 320 and 5 had one at 1.067
    # (median 0.999), on the 24 of seed 1 all within 5 % (worst 1.040, median 0.997), and
    # 6 % faster (9.1 against 9.7 ms a fit in a batch, one thread).
    # Narrowed twice, and the screening halved late: the 16 on 240 points until 20 iterations,
    # the best 8 on 480 until 40, the best 3 on all 1280; the best 32 of the 56 screened
    # after 7 of the 10 iterations. The driver's work (start-iterations times the kernel's
    # cost at each stage's points) fell from 9.6-9.9 to 6.8-6.9 ms a fit; on the 24 views of
    # seed 0 all within 5 % (worst 1.049, median 0.999), on the 24 of seed 1 all within 5 %
    # (worst 1.029, median 0.9995), the same as or nearer scipy's best than before. Halving
    # after 5 iterations lost one view of seed 0 (1.097), as did pre-narrowing on 200 points
    # (1.099); in a scratch copy of the search, keeping 6 of the 16 lost one too (1.107).
    return Effort(
        n_random=48, screen_points=120, halve_after=7, prune_after=10, keep=16,
        pre_narrow_points=240, pre_narrow_until=20, pre_narrow_keep=8,
        narrow_points=480, narrow_until=40, narrow_keep=3, max_iterations=120, native_block=1,
    )  # fmt: skip


class Narrowing(NamedTuple):
    """One of an effort's narrowing stages: its name (a :class:`SearchStage`'s ``points``),
    its points (0: the effort has no such stage), ``until`` and ``keep``."""

    name: str
    points: int
    until: int
    keep: int


def narrowings(effort: Effort) -> tuple[Narrowing, ...]:
    """The effort's narrowing stages, in the order :func:`stages` runs them."""
    return (
        Narrowing(
            "pre_narrow", effort.pre_narrow_points, effort.pre_narrow_until,
            effort.pre_narrow_keep,
        ),
        Narrowing("narrow", effort.narrow_points, effort.narrow_until, effort.narrow_keep),
    )  # fmt: skip


class SearchStage(NamedTuple):
    """One stage of the search: its starts per panorama run ``steps`` driver steps (each start
    at most until its count reaches ``until``) on ``points`` (``screen``: the screening
    points; ``pre_narrow``, ``narrow``: the narrowing stages'; ``all``), and the
    ``survivors`` best of each panorama go on (after the last stage, the one the judge
    prefers)."""

    points: str
    starts: int
    until: int
    steps: int
    survivors: int


def stages(effort: Effort, n_starts: int) -> list[SearchStage]:
    """The stages of :func:`_search_block` (and of fit.onnx) for this effort, as fixed budgets.

    A stage runs the most steps any start can take in it: ``until`` in the first, ``until - 1``
    after a stage of at least one step (every start has then taken one)."""
    n_alive = min(effort.keep or n_starts, n_starts)
    screening = [(min(effort.prune_after, effort.max_iterations), n_alive)]
    if 0 < effort.halve_after < screening[0][0] and n_starts > 2 * n_alive:
        screening.insert(0, (effort.halve_after, 2 * n_alive))
    plan, alive, taken = [], n_starts, 0
    for until, survivors in screening:
        if until == 0 and survivors >= alive:
            break  # nothing to screen
        plan.append(SearchStage("screen", alive, until, max(0, until - taken), survivors))
        alive, taken = survivors, max(taken, min(until, 1))
    for name, points, until, keep in narrowings(effort):
        if points and 0 < keep < alive:
            until = min(until, effort.max_iterations)
            plan.append(SearchStage(name, alive, until, max(0, until - taken), keep))
            alive, taken = keep, max(taken, min(until, 1))
    until = effort.max_iterations
    return plan + [SearchStage("all", alive, until, max(0, until - taken), 1)]


class Judge(NamedTuple):
    """What the refined starts are judged by instead of their cost on the probe points: the
    true probe radiances ``targets`` (B, D, 3) at ``normals`` (D, 3), e.g. the dense targets of
    ``pipeline.Prepared`` at ``dense.dense_normals()``."""

    normals: torch.Tensor
    targets: torch.Tensor


class Found(NamedTuple):
    """The best start of each panorama of a batch: directions (B, N, 3), shape (B, N, E),
    linear (B, 1 + N, 3), cost (B,), iterations (B,), converged (B,)."""

    directions: torch.Tensor
    shape: torch.Tensor
    linear: torch.Tensor
    cost: torch.Tensor
    iterations: torch.Tensor
    converged: torch.Tensor


def search(
    backend: str,
    targets: torch.Tensor,
    normals: torch.Tensor,
    n_lights: int,
    ka: torch.Tensor,
    effort: Effort,
    model: LightModel,
    starts: torch.Tensor | None = None,
    warm_starts: torch.Tensor | None = None,
    judge: Judge | None = None,
) -> Found:
    """The search on B panoramas, in blocks (module docstring).

    Args:
        backend: ``torch`` or ``native``; targets: (B, P, 3); normals: (P, 3), same dtype.
        ka: (1,) ambient coefficient.
        starts: optional explicit start directions (B, S, N, 3) instead of ``starts``'s.
        warm_starts: optional start directions (B, W, N, 3) searched before the others
            (``starts``'s or the explicit ones), e.g. a fit of N - 1 lights and one more.
        judge: optional :class:`Judge`: the refined start with the lowest error on its points
            wins (module docstring).

    Returns:
        :class:`Found`, on the targets' device.
    """
    batch = targets.shape[0]
    if backend == "native":
        threads = max(1, torch.get_num_threads())
        size = max(effort.native_block, min(NATIVE_LARGEST_BLOCK, -(-batch // threads)))
    else:
        threads = 1
        n_starts = effort.n_starts + effort.n_random if starts is None else starts.shape[1]
        n_starts += 0 if warm_starts is None else warm_starts.shape[1]
        kept = min(effort.keep or n_starts, n_starts)
        rows = (3 + model.shape_size) * n_lights * normals.shape[0]
        size = max(1, TORCH_BLOCK_ELEMENTS // (rows * kept))

    def one_block(first: int) -> Found:
        block = slice(first, first + size)
        block_starts = None if starts is None else starts[block]
        block_warm = None if warm_starts is None else warm_starts[block]
        block_judge = None if judge is None else Judge(judge.normals, judge.targets[block])
        return _search_block(
            backend, targets[block], normals, n_lights, ka, effort, model, block_starts,
            block_warm, block_judge,
        )  # fmt: skip

    firsts = range(0, batch, size)
    parts = _in_threads(one_block, firsts, min(threads, len(firsts)))
    return Found(*(torch.cat(column) for column in zip(*parts, strict=True)))


# Problems shaded at once on the judge's normals: bounds a (count, D, 3) float64 tensor.
JUDGE_CHUNK = 64


def _judged(
    refined: Solved, judge: Judge, ka: torch.Tensor, model: LightModel, alive: int, backend: str
) -> torch.Tensor:
    """(count,) squared error of each refined start's lights (the linear part optimal on the
    probe points) on the judge's normals against its targets (``dense.dense_squared_error``;
    with the compiled kernel, its copy ``native.shade_errors``)."""
    which = torch.arange(refined.cost.shape[0], device=refined.cost.device) // alive
    if backend == "native":  # the default model (backends.choose)
        return native.shade_errors(
            judge.normals, judge.targets, which, refined.linear, refined.directions,
            float(ka.item()),
        )  # fmt: skip
    scores = []
    for first in range(0, which.shape[0], JUDGE_CHUNK):
        part = slice(first, first + JUDGE_CHUNK)
        linear = refined.linear[part]
        scores.append(
            dense_squared_error(
                judge.targets[which[part]], linear[:, 0], refined.directions[part],
                linear[:, 1:], ka, judge.normals, refined.shape[part], model,
            )  # fmt: skip
        )
    return torch.cat(scores)


def _in_threads(work: Callable[[int], Found], firsts: range, threads: int) -> list[Found]:
    """Blocks solved side by side, one Python thread each (the kernel releases the GIL)."""
    if threads <= 1:
        return [work(first) for first in firsts]
    with ThreadPoolExecutor(threads) as pool:
        return list(pool.map(work, firsts))


def _search_block(
    backend, targets, normals, n_lights, ka, effort, model, starts, warm, judge
) -> Found:
    batch, device = targets.shape[0], targets.device
    subset = screening_points(normals, effort.screen_points)
    coarse_targets, coarse_normals = targets[:, subset], normals[subset]
    if starts is None:
        starts = start_directions(
            coarse_targets, coarse_normals, n_lights, ka, effort.n_starts, effort.n_random,
            compiled=backend == "native",
        )  # fmt: skip
    if warm is not None:
        starts = torch.cat((warm.to(starts.dtype), starts), dim=1)
    n_starts = starts.shape[1]
    count = batch * n_starts
    panorama = torch.arange(batch, device=device)
    dtype = torch.float64 if backend == "native" else targets.dtype
    directions = starts.reshape(count, n_lights, 3)
    shape = torch.tensor(model.shape_start, dtype=dtype, device=device).expand(
        count, n_lights, model.shape_size
    )
    damping = torch.full((count,), driver.LM.damping_start, dtype=dtype, device=device)
    iterations = torch.zeros(count, dtype=torch.int64, device=device)
    ka_value = float(ka.item())

    plan = stages(effort, n_starts)
    points = {"screen": (coarse_normals, coarse_targets)}
    for narrowing in narrowings(effort):
        if any(stage.points == narrowing.name for stage in plan):
            narrow = screening_points(normals, narrowing.points)
            points[narrowing.name] = (normals[narrow], targets[:, narrow])
    for stage in plan[:-1]:
        stage_normals, stage_targets = points[stage.points]
        screened = run_lm(
            backend, stage_normals, stage_targets, panorama.repeat_interleave(stage.starts),
            directions, shape, damping, iterations, ka_value, stage.until, effort.tolerance,
            model,
        )  # fmt: skip
        costs = screened.cost.view(batch, stage.starts)
        best = torch.topk(costs, stage.survivors, dim=1, largest=False)
        index = (best.indices + stage.starts * panorama.unsqueeze(1)).reshape(-1)
        chosen = screened.select(index)
        directions, shape = chosen.directions, chosen.shape
        damping, iterations = chosen.damping, chosen.iterations
    alive = plan[-1].starts
    refined: Solved = run_lm(
        backend, normals, targets, panorama.repeat_interleave(alive), directions, shape,
        damping, iterations, ka_value, plan[-1].until, effort.tolerance, model,
    )  # fmt: skip
    scores = refined.cost if judge is None else _judged(refined, judge, ka, model, alive, backend)
    # A failed start (NaN: its linear solve broke down) never wins: argmin would take a NaN.
    scores = torch.where(scores.isnan(), torch.inf, scores)
    winner = scores.view(batch, alive).argmin(dim=1) + alive * panorama
    best = refined.select(winner)
    return Found(
        best.directions, best.shape, best.linear, best.cost, best.iterations, best.converged
    )
