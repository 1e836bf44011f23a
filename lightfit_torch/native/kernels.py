"""The bindings of the compiled kernels: the Python functions that check their arguments and
call the entry points of ``projected.c`` and ``probe.c`` (the library comes from
:mod:`lightfit_torch.native.build`).

Entry points: :func:`run_lm` (Levenberg-Marquardt to convergence or an iteration budget),
:func:`linearize` (cost, linear part, gradient and Gauss-Newton matrix at given directions),
:func:`first_lobes` and :func:`greedy_lobes` (the greedy starts of ``starts.start_directions``),
:func:`add_moments` (``probe.c``: a latlong block's cell moments, on a :func:`moment_plan`),
:func:`probe` (``probe.c``: probe radiance from cell moments, on a :func:`probe_plan`).
Every argument is checked here (dtype, shape, index ranges, finiteness; at most
:data:`lightfit_torch.limits.MAX_LIGHTS` lights, the bound the library is compiled for) before a
pointer goes to C, which checks its sizes again and returns a status rather than abort.
"""

from __future__ import annotations

import math
import operator
from collections.abc import Sequence
from dataclasses import dataclass

import torch

from lightfit_torch.limits import MAX_LIGHTS
from lightfit_torch.native.build import required
from lightfit_torch.solver.driver import LM

__all__ = [
    "MomentPlan",
    "ProbePlan",
    "add_moments",
    "box_sums",
    "first_lobes",
    "greedy_lobes",
    "linearize",
    "moment_plan",
    "probe",
    "probe_plan",
    "run_lm",
    "shade_errors",
    "sketch_sizes",
]

# Statuses of projected.c's entry points.
_NO_MEMORY, _BAD_ARGUMENT, _WORKSPACE = -1, -2, -3
_INT32_MAX = 2**31 - 1


def _check(status: int, name: str) -> None:
    if status == 0:
        return
    if status == _NO_MEMORY:
        raise MemoryError(f"native.{name}: the compiled solver ran out of memory")
    if status == _BAD_ARGUMENT:
        raise ValueError(f"native.{name}: the compiled solver refused its arguments")
    if status == _WORKSPACE:
        raise RuntimeError(f"native.{name}: workspace layout overflow (a bug in projected.c)")
    raise RuntimeError(f"native.{name}: the compiled solver returned status {status}")


# --- the boundary: everything checked before a pointer crosses --------------------------------


def _tensor(name: str, x: object, kind: str, dims: int) -> torch.Tensor:
    """``x`` as a tensor of ``kind`` ("float", "int" or "mask") and ``dims`` dimensions."""
    if not isinstance(x, torch.Tensor):
        raise ValueError(f"native: {name} must be a torch.Tensor, got {type(x).__name__}")
    if x.dim() != dims:
        raise ValueError(f"native: {name} must have {dims} dimensions, got {tuple(x.shape)}")
    if x.is_complex() or (kind == "float" and not x.is_floating_point()):
        raise ValueError(f"native: {name} must be floating point, got {x.dtype}")
    if kind == "int" and (x.is_floating_point() or x.dtype == torch.bool):
        raise ValueError(f"native: {name} must be an integer tensor, got {x.dtype}")
    if kind == "mask" and x.is_floating_point():
        raise ValueError(f"native: {name} must be bool or integer, got {x.dtype}")
    return x


def _shape(name: str, x: torch.Tensor, shape: tuple[int, ...], meaning: str) -> None:
    if tuple(x.shape) != shape:
        raise ValueError(f"native: {name} must be {meaning} = {shape}, got {tuple(x.shape)}")


def _integer(name: str, value: object) -> int:
    """``value`` as an int: an int or anything with ``__index__`` (not a bool, nor a float)."""
    if isinstance(value, bool):
        raise ValueError(f"native: {name} must be an int, got {value!r}")
    try:
        return operator.index(value)  # type: ignore[arg-type]
    except TypeError:
        raise ValueError(f"native: {name} must be an int, got {value!r}") from None


def _size(name: str, value: int, least: int) -> None:
    if not least <= value <= _INT32_MAX:
        raise ValueError(f"native: {name} must be in [{least}, {_INT32_MAX}], got {value}")


def _indices(name: str, x: torch.Tensor, bound: int, what: str) -> None:
    if x.numel() and not (int(x.min()) >= 0 and int(x.max()) < bound):
        raise ValueError(
            f"native: {name} must index the {bound} {what}, got values in "
            f"[{int(x.min())}, {int(x.max())}]"
        )


def _finite(name: str, value: object, least: float | None = None) -> float:
    try:
        number = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise ValueError(f"native: {name} must be a number, got {value!r}") from None
    if not math.isfinite(number) or (least is not None and number < least):
        at_least = "" if least is None else f" and >= {least}"
        raise ValueError(f"native: {name} must be finite{at_least}, got {value!r}")
    return number


def _copy(x: torch.Tensor, dtype: torch.dtype, own: bool = False) -> torch.Tensor:
    """A contiguous CPU copy (``own``: always a fresh one, for arrays C writes into)."""
    x = x.to(torch.device("cpu"), dtype)
    return x.clone(memory_format=torch.contiguous_format) if own else x.contiguous()


def _by_component(x: torch.Tensor) -> torch.Tensor:
    """(..., P, 3) as a contiguous float64 CPU (..., 3, P): one copy, whatever x's dtype."""
    out = torch.empty(*x.shape[:-2], x.shape[-1], x.shape[-2], dtype=torch.float64)
    return out.copy_(x.transpose(-1, -2))


def _pointers(*arrays: tuple[torch.Tensor, torch.dtype, tuple[int, ...]]) -> list[int]:
    """The data pointers, each array checked last for the layout C assumes."""
    for x, dtype, shape in arrays:
        if x.dtype != dtype or tuple(x.shape) != shape or not x.is_contiguous() or x.is_cuda:
            raise AssertionError(f"native: internal layout error {x.dtype} {tuple(x.shape)}")
    return [x.data_ptr() for x, _, _ in arrays]


def _problems(normals, targets, which, directions, ka):
    """The arguments shared by :func:`run_lm` and :func:`linearize`, checked and copied."""
    normals = _tensor("normals", normals, "float", 2)
    targets = _tensor("targets", targets, "float", 3)
    which = _tensor("which", which, "int", 1)
    directions = _tensor("directions", directions, "float", 3)
    n_points = normals.shape[0]
    _size("P (normals.shape[0])", n_points, 1)
    _shape("normals", normals, (n_points, 3), "(P, 3)")
    _shape("targets", targets, (targets.shape[0], n_points, 3), "(T, P, 3)")
    count, n_lights = directions.shape[0], directions.shape[1]
    if not 1 <= n_lights <= MAX_LIGHTS:
        raise ValueError(f"native: N (directions.shape[1]) must be in [1, {MAX_LIGHTS}], "
                         f"got {n_lights}")  # fmt: skip
    _shape("directions", directions, (count, n_lights, 3), "(count, N, 3)")
    _shape("which", which, (count,), "(count,) for directions (count, N, 3)")
    _indices("which", which, targets.shape[0], "target rows")
    ka = _finite("ka", ka)
    normals, targets = _copy(normals, torch.float64), _copy(targets, torch.float64)
    if not bool(torch.isfinite(normals).all()):
        raise ValueError("native: normals must be finite")
    which = _copy(which, torch.int64)
    return normals, targets, which, directions, ka, count, n_lights, n_points


def _constants(constants: Sequence[float]) -> torch.Tensor:
    """The driver's constants as the contiguous float64 array C reads (Constants' order)."""
    values = tuple(constants)
    if len(values) != len(LM):
        raise ValueError(f"native: constants must be the {len(LM)} of driver.Constants")
    down, up, low, high, converged = (
        _finite(f"constants.{field}", value)
        for field, value in zip(LM._fields[1:], values[1:], strict=True)
    )
    if not (0 < down < 1 < up and 0 < low < high and converged >= 0):
        raise ValueError(
            "native: constants must have 0 < damping_down < 1 < damping_up, "
            f"0 < damping_min < damping_max and damping_converged >= 0, got {values}"
        )
    return torch.tensor(values, dtype=torch.float64)


def linearize(
    normals: torch.Tensor,
    targets: torch.Tensor,
    which: torch.Tensor,
    directions: torch.Tensor,
    ka: float,
    hold_ambient: bool,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """The variable-projection linearisation at ``directions``, problem by problem
    (``projected.evaluate`` by the compiled kernel; arguments as :func:`run_lm`).

    Returns:
        float64 CPU tensors: linear (count, 1 + N, 3), cost (count,), gradient (count, 2N) and
        Kaufman's Gauss-Newton matrix (count, 2N, 2N).

    Raises:
        ValueError: an argument of the wrong dtype, shape, range or finiteness.
    """
    checked = _problems(normals, targets, which, directions, ka)
    normals, targets, which, directions, ka, count, n_lights, n_points = checked
    directions = _copy(directions, torch.float64)
    library = required()
    m, n = 1 + n_lights, 2 * n_lights
    linear = torch.empty(count, m, 3, dtype=torch.float64)
    cost = torch.empty(count, dtype=torch.float64)
    gradient = torch.empty(count, n, dtype=torch.float64)
    hessian = torch.empty(count, n, n, dtype=torch.float64)
    f64 = torch.float64
    pointers = _pointers(
        (normals, f64, (n_points, 3)), (targets, f64, (targets.shape[0], n_points, 3)),
        (which, torch.int64, (count,)), (directions, f64, (count, n_lights, 3)),
        (linear, f64, (count, m, 3)), (cost, f64, (count,)), (gradient, f64, (count, n)),
        (hessian, f64, (count, n, n)),
    )  # fmt: skip
    _check(library.lf_linearize(
        count, n_lights, n_points, targets.shape[0], *pointers[:3], ka,
        int(bool(hold_ambient)), *pointers[3:],
    ), "linearize")  # fmt: skip
    return linear, cost, gradient, hessian


def run_lm(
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
    constants: Sequence[float] = LM,
) -> tuple[torch.Tensor, ...]:
    """Variable-projection Levenberg-Marquardt on ``count`` problems, each to convergence or
    ``until`` iterations (the driver's step and stopping rule, ``projected.decide``).

    Args:
        normals: (P, 3) unit probe normals, P >= 1; targets: (T, P, 3) probe radiances.
        which: (count,) int, the target row of each problem, in [0, T).
        directions: (count, N, 3) unit start directions, 1 <= N <= ``limits.MAX_LIGHTS``.
        damping: (count,) start damping, finite and >= 0; iterations: (count,) int >= 0,
            iterations already run (they count towards ``until``).
        ka: ambient coefficient (finite); hold_ambient: ambient held at zero (ka = 0).
        until: iteration budget >= 0; tolerance: stopping tolerance, finite and >= 0.
        constants: the driver's constants (:class:`lightfit_torch.solver.driver.Constants`).

    Returns:
        float64 / int64 / bool CPU tensors: directions (count, N, 3), linear (count, 1 + N, 3)
        (ambient row, then radiances), cost (count,), damping (count,), iterations (count,)
        and converged (count,).

    Raises:
        ValueError: an argument of the wrong dtype, shape, range or finiteness.
    """
    checked = _problems(normals, targets, which, directions, ka)
    normals, targets, which, directions, ka, count, n_lights, n_points = checked
    damping = _tensor("damping", damping, "float", 1)
    iterations = _tensor("iterations", iterations, "int", 1)
    _shape("damping", damping, (count,), "(count,)")
    _shape("iterations", iterations, (count,), "(count,)")
    damping, iterations = _copy(damping, torch.float64, True), _copy(iterations, torch.int64, True)
    if count and not (bool(torch.isfinite(damping).all()) and float(damping.min()) >= 0):
        raise ValueError("native: damping must be finite and >= 0")
    if count and int(iterations.min()) < 0:
        raise ValueError("native: iterations must be >= 0")
    until = _integer("until", until)
    _size("until", until, 0)
    tolerance = _finite("tolerance", tolerance, 0.0)
    lm = _constants(constants)
    directions = _copy(directions, torch.float64, True)
    library = required()
    m = 1 + n_lights
    linear = torch.empty(count, m, 3, dtype=torch.float64)
    cost = torch.empty(count, dtype=torch.float64)
    converged = torch.empty(count, dtype=torch.uint8)
    f64 = torch.float64
    pointers = _pointers(
        (normals, f64, (n_points, 3)), (targets, f64, (targets.shape[0], n_points, 3)),
        (which, torch.int64, (count,)), (lm, f64, (len(LM),)),
        (directions, f64, (count, n_lights, 3)), (linear, f64, (count, m, 3)),
        (cost, f64, (count,)), (damping, f64, (count,)), (iterations, torch.int64, (count,)),
        (converged, torch.uint8, (count,)),
    )  # fmt: skip
    _check(library.lf_run_lm(
        count, n_lights, n_points, targets.shape[0], *pointers[:3], ka,
        int(bool(hold_ambient)), until, tolerance, *pointers[3:],
    ), "run_lm")  # fmt: skip
    return directions, linear, cost, damping, iterations, converged.bool()


def first_lobes(first_scores: torch.Tensor, near: torch.Tensor, n_starts: int) -> torch.Tensor:
    """The first lobes of ``starts.start_directions`` by the compiled kernel.

    Args:
        first_scores: (B, Q) score of every lobe for every panorama (used in float32), Q >= 1.
        near: (Q, Q) bool, the lobes a chosen lobe rules out.
        n_starts: how many lobes to pick per panorama, >= 0.

    Returns:
        (B, n_starts) int64 lobe indices: the best lobe, then the best not ruled out, ...

    Raises:
        ValueError: an argument of the wrong dtype, shape or range.
    """
    scores = _tensor("first_scores", first_scores, "float", 2)
    near = _tensor("near", near, "mask", 2)
    count, n_lobes = scores.shape
    _size("Q (first_scores.shape[1])", n_lobes, 1)
    _shape("near", near, (n_lobes, n_lobes), "(Q, Q) for first_scores (B, Q)")
    n_starts = _integer("n_starts", n_starts)
    _size("n_starts", n_starts, 0)
    scores = _copy(scores, torch.float32)
    near = _copy(near != 0, torch.uint8)
    library = required()
    chosen = torch.empty(count, n_starts, dtype=torch.int64)
    pointers = _pointers(
        (scores, torch.float32, (count, n_lobes)), (near, torch.uint8, (n_lobes, n_lobes)),
        (chosen, torch.int64, (count, n_starts)),
    )  # fmt: skip
    _check(library.lf_first_lobes(count, n_starts, n_lobes, *pointers), "first_lobes")
    return chosen


def greedy_lobes(
    chosen: torch.Tensor,
    panorama: torch.Tensor,
    tables: tuple[torch.Tensor, ...],
    targets: tuple[torch.Tensor, ...],
    ka: float,
    with_ambient: bool,
    n_points: int,
) -> torch.Tensor:
    """The greedy steps of ``starts.start_directions`` by the compiled kernel.

    Args:
        chosen: (count, N) int, each start's first lobe in column 0 (in [0, Q)), N >= 1.
        panorama: (count,) int, the panorama of each start (in [0, B)).
        tables: lobe_gram (Q, Q), lobe_sums (Q,), lobe_scores (Q, Q), ambient_scores (Q,).
        targets: target_lobes (B, Q), target_sums (B,), target_scores (B, Q).
        (The score arrays are used in float32, the others in float64.)
        ka: ambient coefficient (finite); with_ambient: fit an ambient term.
        n_points: P >= 1, the screening normals the tables were made on.

    Returns:
        (count, N) int64 lobe indices of every light.

    Raises:
        ValueError: an argument of the wrong dtype, shape or range.
    """
    chosen = _tensor("chosen", chosen, "int", 2)
    panorama = _tensor("panorama", panorama, "int", 1)
    if len(tables) != 4 or len(targets) != 3:
        raise ValueError("native: tables must be 4 tensors and targets 3")
    names = (
        "lobe_gram", "lobe_sums", "lobe_scores", "ambient_scores",
        "target_lobes", "target_sums", "target_scores",
    )  # fmt: skip
    dims = (2, 1, 2, 1, 2, 1, 2)
    arrays = [
        _tensor(name, x, "float", d)
        for name, x, d in zip(names, (*tables, *targets), dims, strict=True)
    ]
    count, n_lights = chosen.shape
    n_lobes, n_panoramas = arrays[0].shape[0], arrays[4].shape[0]
    if not 1 <= n_lights <= MAX_LIGHTS:
        raise ValueError(f"native: N (chosen.shape[1]) must be in [1, {MAX_LIGHTS}], "
                         f"got {n_lights}")  # fmt: skip
    _size("Q (lobe_gram.shape[0])", n_lobes, 1)
    n_points = _integer("n_points", n_points)
    _size("n_points", n_points, 1)
    shapes = (
        (n_lobes, n_lobes), (n_lobes,), (n_lobes, n_lobes), (n_lobes,),
        (n_panoramas, n_lobes), (n_panoramas,), (n_panoramas, n_lobes),
    )  # fmt: skip
    meanings = ("(Q, Q)", "(Q,)", "(Q, Q)", "(Q,)", "(B, Q)", "(B,)", "(B, Q)")
    for name, x, shape, meaning in zip(names, arrays, shapes, meanings, strict=True):
        _shape(name, x, shape, meaning)
    _shape("panorama", panorama, (count,), "(count,) for chosen (count, N)")
    _indices("panorama", panorama, n_panoramas, "panoramas")
    _indices("chosen[:, 0]", chosen[:, 0], n_lobes, "lobes")
    ka = _finite("ka", ka)
    f64, f32 = torch.float64, torch.float32
    kinds = (f64, f64, f32, f32, f64, f64, f32)
    arrays = [_copy(x, kind) for x, kind in zip(arrays, kinds, strict=True)]
    chosen = _copy(chosen, torch.int64, True)
    panorama = _copy(panorama, torch.int64)
    library = required()
    pointers = _pointers(
        (panorama, torch.int64, (count,)),
        *zip(arrays, kinds, shapes, strict=True),
        (chosen, torch.int64, (count, n_lights)),
    )  # fmt: skip
    _check(library.lf_greedy_lobes(
        count, n_lights, n_lobes, n_points, n_panoramas, ka, int(bool(with_ambient)), *pointers,
    ), "greedy_lobes")  # fmt: skip
    return chosen


@dataclass(frozen=True)
class MomentPlan:
    """Where :func:`add_moments` puts each pixel of an equirectangular image, checked once
    (:func:`moment_plan`) and kept as private contiguous float32 / int32 copies."""

    grid: tuple[int, int]  # (rows, columns) of cells
    row_weights: torch.Tensor  # (2, H) float32: omega sin(theta), omega cos(theta)
    row_cell: torch.Tensor  # (H,) int32, ascending in [0, rows)
    col_weights: torch.Tensor  # (2, W) float32: sin(phi), -cos(phi)
    col_cell: torch.Tensor  # (W,) int32, ascending in [0, columns)


def moment_plan(
    grid: tuple[int, int],
    row_weights: torch.Tensor,
    row_cell: torch.Tensor,
    col_weights: torch.Tensor,
    col_cell: torch.Tensor,
) -> MomentPlan:
    """The sums of ``ibl.MomentAccumulator`` for :func:`add_moments`, checked.

    Args:
        grid: (rows, columns) >= 1 of the cell grid.
        row_weights: (2, H) weights of the pixel rows, omega sin(theta) and omega cos(theta)
            (omega the row's pixel solid angle in sr, theta its polar angle); used in float32.
        row_cell: (H,) int, ascending in [0, rows): the cell row of each pixel row.
        col_weights: (2, W) sin(phi) and -cos(phi) of the pixel columns (azimuth phi);
            used in float32.
        col_cell: (W,) int, ascending in [0, columns): the cell column of each pixel column.

    Raises:
        ValueError: an argument of the wrong dtype, shape or range.
    """
    if len(grid) != 2:
        raise ValueError(f"native: grid must be (rows, columns), got {grid!r}")
    rows, cols = (_integer("grid", size) for size in grid)
    _size("grid rows", rows, 1)
    _size("grid columns", cols, 1)
    arrays = []
    for name, weights, cell, bound in (
        ("row", row_weights, row_cell, rows), ("col", col_weights, col_cell, cols),
    ):  # fmt: skip
        weights = _tensor(f"{name}_weights", weights, "float", 2)
        cell = _tensor(f"{name}_cell", cell, "int", 1)
        _size(f"{name}_cell's length", cell.shape[0], 1)
        _shape(f"{name}_weights", weights, (2, cell.shape[0]), f"(2, {cell.shape[0]})")
        weights = _copy(weights, torch.float32, own=True)
        if not bool(torch.isfinite(weights).all()):
            raise ValueError(f"native: {name}_weights must be finite")
        _indices(f"{name}_cell", cell, bound, "cells")
        if bool((cell.diff() < 0).any()):
            raise ValueError(f"native: {name}_cell must ascend")
        arrays += [weights, _copy(cell, torch.int32, own=True)]
    return MomentPlan((rows, cols), *arrays)


def add_moments(
    sums: torch.Tensor, planes: torch.Tensor, plan: MomentPlan, row: int, col: int
) -> None:
    """Add the cell moments of a block of pixels to ``sums`` by ``probe.c``.

    Args:
        sums: (B, C, 3xyz, 4) float64, contiguous, C = rows * columns of ``plan.grid``: the
            moments so far, ``sums[b, cell, :, c] = sum_j L_j omega_j l_j`` of channel c < 3
            (lane 3 is left alone); written in place.
        planes: (B, 3, n, k) float32 contiguous channel planes (R, G, B) of linear radiance,
            pixel rows [row, row + n) and columns [col, col + k) of the image ``plan`` is for.
        plan: the image's grid and weights (:func:`moment_plan`).
        row, col: where the block's first pixel sits.

    Raises:
        ValueError: an argument of the wrong dtype, shape or range.
    """
    if not isinstance(plan, MomentPlan):
        raise ValueError(f"native: plan must be a MomentPlan, got {type(plan).__name__}")
    sums, planes = _tensor("sums", sums, "float", 4), _tensor("planes", planes, "float", 4)
    batch, n_cells = sums.shape[0], plan.grid[0] * plan.grid[1]
    height, width = plan.row_cell.shape[0], plan.col_cell.shape[0]
    _shape("sums", sums, (batch, n_cells, 3, 4), f"(B, {n_cells}, 3, 4) for the plan")
    n, k = planes.shape[2:]
    _shape("planes", planes, (batch, 3, n, k), "(B, 3, n, k) for sums (B, C, 3, 4)")
    row, col = _integer("row", row), _integer("col", col)
    if not (n >= 1 and k >= 1 and 0 <= row <= height - n and 0 <= col <= width - k):
        raise ValueError(
            f"native: a block of {k}x{n} pixels at row {row}, column {col} does not fit in "
            f"the plan's {width}x{height} image"
        )
    if sums.dtype != torch.float64 or not sums.is_contiguous() or sums.is_cuda:
        raise ValueError("native: sums must be contiguous float64 on the CPU (written in place)")
    if planes.dtype != torch.float32 or not planes.is_contiguous() or planes.is_cuda:
        raise ValueError("native: planes must be contiguous float32 on the CPU")
    pointers = _pointers(
        (planes, torch.float32, (batch, 3, n, k)),
        (plan.row_weights, torch.float32, (2, height)), (plan.row_cell, torch.int32, (height,)),
        (plan.col_weights, torch.float32, (2, width)), (plan.col_cell, torch.int32, (width,)),
        (sums, torch.float64, (batch, n_cells, 3, 4)),
    )  # fmt: skip
    _check(required().lf_moments(
        batch, n, k, pointers[0], height, width, row, col, *pointers[1:5], *plan.grid,
        pointers[5],
    ), "moments")  # fmt: skip


def box_sums(
    sums: torch.Tensor, planes: torch.Tensor, row_bin: torch.Tensor, col_bin: torch.Tensor
) -> None:
    """Add the box sums of a block of pixels to a sketch's bins by ``probe.c``.

    Args:
        sums: (3, R, C) float64, contiguous: the bins' sums so far, written in place.
        planes: (3, n, k) float32 contiguous channel planes of the block.
        row_bin: (n,) int32, ascending in [0, R): each pixel row's bin row.
        col_bin: (k,) int32, ascending in [0, C): each pixel column's bin column.

    Raises:
        ValueError: an argument of the wrong dtype, shape or range (bins out of range or
            not ascending: refused by ``probe.c``).
    """
    sums, planes = _tensor("sums", sums, "float", 3), _tensor("planes", planes, "float", 3)
    row_bin, col_bin = _tensor("row_bin", row_bin, "int", 1), _tensor("col_bin", col_bin, "int", 1)
    bins_rows, bins_cols = sums.shape[1:]
    n, k = planes.shape[1:]
    _shape("sums", sums, (3, bins_rows, bins_cols), "(3, R, C)")
    _shape("planes", planes, (3, n, k), "(3, n, k)")
    _shape("row_bin", row_bin, (n,), f"({n},) for the planes")
    _shape("col_bin", col_bin, (k,), f"({k},) for the planes")
    _size("planes' rows", n, 1)
    _size("planes' columns", k, 1)
    if sums.dtype != torch.float64 or not sums.is_contiguous() or sums.is_cuda:
        raise ValueError("native: sums must be contiguous float64 on the CPU (written in place)")
    if planes.dtype != torch.float32 or not planes.is_contiguous() or planes.is_cuda:
        raise ValueError("native: planes must be contiguous float32 on the CPU")
    # probe.c checks that the bins ascend within [0, R) and [0, C) before it sums.
    row_bin, col_bin = _copy(row_bin, torch.int32), _copy(col_bin, torch.int32)
    pointers = _pointers(
        (planes, torch.float32, (3, n, k)), (row_bin, torch.int32, (n,)),
        (col_bin, torch.int32, (k,)), (sums, torch.float64, (3, bins_rows, bins_cols)),
    )  # fmt: skip
    _check(required().lf_box_sums(
        n, k, pointers[0], pointers[1], pointers[2], bins_rows, bins_cols, pointers[3]
    ), "box_sums")  # fmt: skip


def shade_errors(
    normals: torch.Tensor,
    targets: torch.Tensor,
    which: torch.Tensor,
    linear: torch.Tensor,
    directions: torch.Tensor,
    ka: float,
) -> torch.Tensor:
    """``dense.dense_squared_error`` of the default model by ``shade.c``, for many lights.

    Args:
        normals: (P, 3) unit normals; targets: (T, P, 3) true probe radiances at them.
        which: (count,) integer, the targets of each problem (in [0, T)).
        linear: (count, 1 + N, 3) each problem's ambient, then its lights' radiance.
        directions: (count, N, 3) unit vectors towards its lights.
        ka: the ambient coefficient.

    Returns:
        (count,) float64: each problem's squared error, summed over normals and channels.

    Raises:
        ValueError: an argument of the wrong dtype, shape or range.
    """
    normals = _tensor("normals", normals, "float", 2)
    targets, which = _tensor("targets", targets, "float", 3), _tensor("which", which, "int", 1)
    linear = _tensor("linear", linear, "float", 3)
    directions = _tensor("directions", directions, "float", 3)
    n_points, count, n_lights = normals.shape[0], which.shape[0], directions.shape[1]
    _size("P (normals.shape[0])", n_points, 1)
    _shape("normals", normals, (n_points, 3), "(P, 3)")
    n_targets = targets.shape[0]
    _size("T (targets.shape[0])", n_targets, 1)
    _shape("targets", targets, (n_targets, n_points, 3), "(T, P, 3)")
    _shape("directions", directions, (count, n_lights, 3), "(count, N, 3)")
    _shape("linear", linear, (count, 1 + n_lights, 3), "(count, 1 + N, 3)")
    _indices("which", which, n_targets, "targets")
    ka = _finite("ka", ka)
    if n_lights > MAX_LIGHTS:
        raise ValueError(f"native: at most {MAX_LIGHTS} lights, got {n_lights}")
    # shade.c reads the normals and targets by component (four normals a load).
    normals = _by_component(normals)
    targets = _by_component(targets)
    which, linear = _copy(which, torch.int64), _copy(linear, torch.float64)
    directions = _copy(directions, torch.float64)
    out = torch.empty(count, dtype=torch.float64)
    pointers = _pointers(
        (normals, torch.float64, (3, n_points)), (targets, torch.float64, (n_targets, 3, n_points)),
        (which, torch.int64, (count,)), (linear, torch.float64, (count, 1 + n_lights, 3)),
        (directions, torch.float64, (count, n_lights, 3)), (out, torch.float64, (count,)),
    )  # fmt: skip
    _check(required().lf_shade_errors(
        count, n_points, n_lights, n_targets, *pointers[:5], ka, pointers[5]
    ), "shade_errors")  # fmt: skip
    return out


def sketch_sizes(
    lum: torch.Tensor,
    grid: torch.Tensor,
    omega: torch.Tensor,
    total: float,
    directions: torch.Tensor,
    rule: tuple[float, float, float, float, float, float],
) -> torch.Tensor:
    """``split.sketch_sizes`` by ``sizes.c``: the sizes of N lights on a sketch.

    Args:
        lum: (H, W) float64 luminance of the sketch (W = 2 H); grid: (3, H W) float64 its
            pixel directions by component (x, y, z rows); omega: (H,) float64 the solid
            angle of a pixel of each row.
        total: the sketch's sum of luminance times solid angle (>= 0).
        directions: (N, 3) float64 unit vectors towards the lights.
        rule: the split's constants: contrast, floor, min_share, the largest source's
            diameter (radians), and the cosines of the reach and of the surroundings.

    Returns:
        (N, 4) float64: per light angle_deg, solid_angle_sr, clipped (0 or 1) and the index
        of its source in the sketch's table of sources (-1: none).

    Raises:
        ValueError: an argument of the wrong dtype, shape or range.
    """
    lum = _tensor("lum", lum, "float", 2)
    grid, omega = _tensor("grid", grid, "float", 2), _tensor("omega", omega, "float", 1)
    directions = _tensor("directions", directions, "float", 2)
    height, width = lum.shape
    _size("the sketch's rows", height, 1)
    if width < 2 or width % 2 or height * width > _INT32_MAX:
        raise ValueError(f"native: the sketch must be (H, W) with W even, got {tuple(lum.shape)}")
    _shape("grid", grid, (3, height * width), "(3, H W)")
    _shape("omega", omega, (height,), "(H,)")
    n_lights = directions.shape[0]
    _shape("directions", directions, (n_lights, 3), "(N, 3)")
    constants = [_finite("rule", value) for value in rule]
    total = _finite("total", total, 0.0)
    lum, grid = _copy(lum, torch.float64), _copy(grid, torch.float64)
    omega, directions = _copy(omega, torch.float64), _copy(directions, torch.float64)
    out = torch.empty(n_lights, 4, dtype=torch.float64)
    pointers = _pointers(
        (lum, torch.float64, (height, width)), (grid, torch.float64, (3, height * width)),
        (omega, torch.float64, (height,)), (directions, torch.float64, (n_lights, 3)),
        (out, torch.float64, (n_lights, 4)),
    )  # fmt: skip
    _check(required().lf_sketch_sizes(
        height, width, pointers[0], pointers[1], pointers[2], total, n_lights, pointers[3],
        *constants, pointers[4],
    ), "sketch_sizes")  # fmt: skip
    return out


@dataclass(frozen=True)
class ProbePlan:
    """Which sums :func:`probe` makes, checked once (:func:`probe_plan`) and kept as private
    contiguous int32 / float64 copies, cell by cell (``probe.c``'s layout)."""

    n_cells: int
    normals: torch.Tensor  # (P, 3) float64
    antipodes: torch.Tensor  # (P,) int32: -1, or the summed normal this one is the antipode of
    summed: torch.Tensor  # (S,) int32: the normals summed (antipodes -1), ascending
    summed_normals: torch.Tensor  # (S, 4) float64: them, the fourth lane 0
    end_start: torch.Tensor  # (C + 2,) int32: per cell boundary, into ends
    ends: torch.Tensor  # (E,) int32 in [0, S): the summed normals a run of ends at
    begin_start: torch.Tensor  # (C + 2,) int32, likewise into begins
    begins: torch.Tensor  # (B,) int32 in [0, S): the summed normals a run of starts at
    cross_start: torch.Tensor  # (C + 1,) int32: per cell, into crossed
    crossed: torch.Tensor  # (K,) int32: 2 s + h, summed normal s's partial sum h in {0, 1}


def probe_plan(
    n_cells: int,
    normals: torch.Tensor,
    edge_start: torch.Tensor,
    edges: torch.Tensor,
    crossed_start: torch.Tensor,
    crossed: torch.Tensor,
    antipodes: torch.Tensor | None = None,
) -> ProbePlan:
    """The sums of ``ibl._ProbeOperator`` for :func:`probe`, checked.

    Args:
        n_cells: C >= 1, the cells of the moments.
        normals: (P, 3) probe normals (used in float64, finite).
        edge_start: (C + 2,) int, where each cell boundary's entries begin in ``edges`` (0
            first, the length last, ascending); edges: int entries in [-P, P): p where a run
            of normal p's wholly lit cells ends, -1 - p where one starts.
        crossed_start: (C + 1,) int, likewise for each cell into ``crossed``; crossed: int
            normals in [0, P) whose terminator crosses the cell.
        antipodes: (P,) int, -1 for a normal to sum, else the normal q (one to sum) whose
            exact negation it is: it is given ``L(q) - n_q . M / pi`` (M the sum of the
            moments), which equals its own sums where its terminator split mirrors q's (the
            same crossed cells, its lit cells q's others), as the caller checks; its entries
            are ignored. Default: every normal summed.

    Raises:
        ValueError: an argument of the wrong dtype, shape or range.
    """
    n_cells = _integer("n_cells", n_cells)
    _size("n_cells", n_cells, 1)
    normals = _tensor("normals", normals, "float", 2)
    n_normals = normals.shape[0]
    _size("P (normals.shape[0])", n_normals, 0)
    _shape("normals", normals, (n_normals, 3), "(P, 3)")
    normals = _copy(normals, torch.float64, own=True)
    if not bool(torch.isfinite(normals).all()):
        raise ValueError("native: normals must be finite")
    antipodes = _antipodes(antipodes, normals)
    checked = {}
    for name, x, start, boundaries, low in (
        ("edges", edges, edge_start, n_cells + 1, -n_normals),
        ("crossed", crossed, crossed_start, n_cells, 0),
    ):
        start_name = "edge_start" if name == "edges" else "crossed_start"
        x, start = _tensor(name, x, "int", 1), _tensor(start_name, start, "int", 1)
        _size(f"{name}'s length", x.shape[0], 0)
        _shape(start_name, start, (boundaries + 1,), f"({boundaries + 1},) for {n_cells} cells")
        if x.numel() and not (int(x.min()) >= low and int(x.max()) < n_normals):
            raise ValueError(f"native: {name} must be in [{low}, {n_normals}) for P normals")
        if start[0] != 0 or start[-1] != x.shape[0] or bool((start.diff() < 0).any()):
            raise ValueError(f"native: {start_name} must ascend from 0 to {x.shape[0]}")
        x, start = x.long(), start.long()
        checked[name] = (x, torch.repeat_interleave(torch.arange(boundaries), start.diff()))
    # probe.c goes cell by cell and adds each entry to its normal's sums, the antipodes'
    # entries dropped; the normals become indices s among the summed ones.
    is_summed = antipodes.long() < 0
    summed = torch.nonzero(is_summed).view(-1)
    index = torch.cumsum(is_summed.long(), dim=0) - 1  # normal -> s, where summed
    summed_normals = torch.zeros(len(summed), 4, dtype=torch.float64)
    summed_normals[:, :3] = normals[summed]
    x, cell = checked["edges"]
    normal = torch.where(x < 0, -1 - x, x)
    keep = is_summed[normal]
    runs = []
    for starts_here in (False, True):  # the ends, then the starts
        chosen = keep & ((x < 0) == starts_here)
        runs += list(_by_cell(cell[chosen], index[normal[chosen]], n_cells + 1))
    x, cell = checked["crossed"]
    keep = is_summed[x]
    x, cell = x[keep], cell[keep]
    # Which of its two partial sums each of a normal's crossed cells goes to, as normal by
    # normal: its cells in ascending order alternately into sum 0 and sum 1, the last of an
    # odd count into sum 1. The entries come cell by cell, so a normal's come in its order.
    order = torch.sort(x, stable=True).indices
    counts = torch.bincount(x, minlength=n_normals)
    first = torch.cumsum(counts, dim=0) - counts
    rank = torch.empty_like(x)
    rank[order] = torch.arange(len(x)) - first[x[order]]
    half = (rank % 2 == 1) | ((counts[x] % 2 == 1) & (rank == counts[x] - 1))
    cross_start, crossed = _by_cell(cell, 2 * index[x] + half.long(), n_cells)
    return ProbePlan(
        n_cells, normals, antipodes, _copy(summed, torch.int32, own=True), summed_normals,
        *runs, cross_start, crossed,
    )  # fmt: skip


def _by_cell(cell: torch.Tensor, entry: torch.Tensor, n_cells: int) -> tuple[torch.Tensor, ...]:
    """Entries grouped by ``cell`` (ascending, in [0, n_cells)), keeping their order within a
    cell: the (n_cells + 1,) int32 starts and the int32 entries."""
    order = torch.sort(cell, stable=True).indices
    start = torch.zeros(n_cells + 1, dtype=torch.int32)
    torch.cumsum(torch.bincount(cell, minlength=n_cells), dim=0, out=start[1:])
    return start, _copy(entry[order], torch.int32, own=True)


def _antipodes(antipodes: torch.Tensor | None, normals: torch.Tensor) -> torch.Tensor:
    """:func:`probe_plan`'s ``antipodes`` checked: int32 (P,) copy, -1 where None."""
    n_normals = normals.shape[0]
    if antipodes is None:
        return torch.full((n_normals,), -1, dtype=torch.int32)
    antipodes = _tensor("antipodes", antipodes, "int", 1)
    _shape("antipodes", antipodes, (n_normals,), "(P,)")
    antipodes = _copy(antipodes, torch.int64)
    mirrored = torch.nonzero(antipodes >= 0).view(-1)
    sources = antipodes[mirrored]
    if bool((antipodes < -1).any()) or (len(sources) and int(sources.max()) >= n_normals):
        raise ValueError(f"native: antipodes must be in [-1, {n_normals})")
    if bool((antipodes[sources] != -1).any()):
        raise ValueError("native: antipodes must name normals that are summed (-1)")
    if not torch.equal(normals[mirrored], -normals[sources]):
        raise ValueError("native: antipodes must name the exact negation of each normal")
    return _copy(antipodes, torch.int32, own=True)


def probe(moments: torch.Tensor, plan: ProbePlan) -> torch.Tensor:
    """Probe radiance from cell moments by ``probe.c`` (``ibl._ProbeOperator``'s sums).

    Args:
        moments: (B, C, 3c, 3xyz) cell moments (used in float64), C = ``plan.n_cells``.
            Float64 moments already laid out as ``probe.c`` reads them (the channels a
            transposed view of a (B, C, 3xyz, 4) buffer, as ``ibl.MomentAccumulator`` keeps
            them) are read in place, others copied into that layout.
        plan: the sums to make (:func:`probe_plan`).

    Returns:
        (B, P, 3) float64 probe radiance.

    Raises:
        ValueError: moments of the wrong dtype or shape.
    """
    if not isinstance(plan, ProbePlan):
        raise ValueError(f"native: plan must be a ProbePlan, got {type(plan).__name__}")
    moments = _tensor("moments", moments, "float", 4)
    batch, n_cells, n_normals = moments.shape[0], plan.n_cells, plan.normals.shape[0]
    _shape("moments", moments, (batch, n_cells, 3, 3), f"(B, {n_cells}, 3, 3) for the plan")
    lanes = _lanes(moments)
    library = required()
    out = torch.empty(batch, n_normals, 3, dtype=torch.float64)
    n_summed, n_ends = plan.summed.shape[0], plan.ends.shape[0]
    n_begins, n_crossed = plan.begins.shape[0], plan.crossed.shape[0]
    boundaries = n_cells + 2
    pointers = _pointers(
        (lanes, torch.float64, (batch, n_cells, 3, 4)),
        (plan.normals, torch.float64, (n_normals, 3)),
        (plan.antipodes, torch.int32, (n_normals,)), (plan.summed, torch.int32, (n_summed,)),
        (plan.summed_normals, torch.float64, (n_summed, 4)),
        (plan.end_start, torch.int32, (boundaries,)), (plan.ends, torch.int32, (n_ends,)),
        (plan.begin_start, torch.int32, (boundaries,)), (plan.begins, torch.int32, (n_begins,)),
        (plan.cross_start, torch.int32, (n_cells + 1,)),
        (plan.crossed, torch.int32, (n_crossed,)), (out, torch.float64, (batch, n_normals, 3)),
    )  # fmt: skip
    _check(library.lf_probe(
        batch, n_cells, n_normals, *pointers[:3], n_summed, *pointers[3:5], n_ends,
        *pointers[5:7], n_begins, *pointers[7:9], n_crossed, *pointers[9:],
    ), "probe")  # fmt: skip
    return out


def _lanes(moments: torch.Tensor) -> torch.Tensor:
    """(B, C, 3xyz, 4) float64 moments with the channels in the first three lanes: the buffer
    that ``moments`` (B, C, 3c, 3xyz) is a view of where it is one, else a copy."""
    batch, n_cells = moments.shape[:2]
    shape, strides = (batch, n_cells, 3, 4), (12 * n_cells, 12, 4, 1)
    in_place = (
        moments.dtype == torch.float64
        and not moments.is_cuda
        and moments.stride()[1:] == (12, 1, 4)
        and (batch == 1 or moments.stride(0) == strides[0])
        and moments.storage_offset() + 12 * n_cells * batch
        <= moments.untyped_storage().nbytes() // moments.element_size()
    )
    if in_place:
        return moments.as_strided(shape, strides)
    lanes = torch.zeros(shape, dtype=torch.float64)
    lanes[..., :3] = moments.transpose(-1, -2)
    return lanes
