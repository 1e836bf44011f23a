"""refine.onnx: the full-parameter polish (:func:`lightfit_torch.fit.refine_lights`) traced,
and its parity checks in onnxruntime.

The model runs a number of Levenberg-Marquardt iterations fixed at export on all 3 + 5N
unknowns from a given start, with the damped normal equations solved by
:func:`lightfit_torch.solver.linalg.cholesky_solve_unrolled` (ONNX has no linear solver); B and
P are dynamic, N is fixed.

Precision. refine.onnx takes and returns float32 but computes in float64 by default. Gauss-Newton
steps at small damping amplify rounding: two float32 runs of the same fitter that differ only
in the order of their sums (torch and onnxruntime, or torch with two linear solvers) end more
than 1e-3 apart on several percent of real panoramas after 20 iterations, while float64 runs
agree to 1e-10. The parity check compares against the torch fitter run in the precision the
model was exported with.

Convention:
    World frame, +Y up; directions are unit vectors towards the lights; radiances are linear
    RGB in the units of the targets.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from lightfit_torch.errors import LightfitError
from lightfit_torch.fit import refine_lights
from lightfit_torch.frames import probe_normals
from lightfit_torch.model import shade
from lightfit_torch.onnx.common import (
    DEFAULT_LIGHTS,
    DEFAULT_OPSET,
    MAX_EXPORT_LIGHTS,
    MODEL_EQUATION,
    REFINE_FILE,
    TOLERANCES,
    angle_deg,
    as_float32,
    check_io,
    check_opset,
    dims,
    export_model,
    header,
    load_checked_model,
    open_session,
    random_light_sets,
    random_unit,
    spec,
    worst,
)
from lightfit_torch.solver.linalg import cholesky_solve_unrolled
from lightfit_torch.solver.starts import initial_lights

if TYPE_CHECKING:
    import onnxruntime

__all__ = [
    "CONVERGENCE_START_DEG",
    "DEFAULT_ITERATIONS",
    "DEFAULT_PRECISION",
    "PRECISIONS",
    "RADIANCE_FLOOR",
    "RefineModel",
    "convergence_check",
    "describe_refine",
    "export_refine",
    "load_refine_model",
    "reference_refine",
    "refine_parity",
    "run_refine",
    "start_lights",
]

DEFAULT_ITERATIONS = 20
PRECISIONS = {"float64": torch.float64, "float32": torch.float32}
DEFAULT_PRECISION = "float64"
# A radiance is compared relative to max(|its torch value|, this fraction of the problem's
# largest radiance): a channel that fits to ~0 is not held to 1e-3 of a number near 0.
RADIANCE_FLOOR = 1e-2
CONVERGENCE_START_DEG = 10.0


def _refine_io(n_lights: int | str) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    # ONNX names a value once, so the outputs cannot share the names of the start's inputs.
    inputs = [
        spec("targets", ("B", "P", 3), "probe radiances to fit (e.g. ibl.probe_radiance)"),
        spec("normals", ("P", 3), "unit probe normals the targets are given at"),
        spec("ambient", ("B", 3), "start: ambient RGB radiance"),
        spec("directions", ("B", n_lights, 3), "start: unit vectors towards the lights"),
        spec("radiance", ("B", n_lights, 3), "start: RGB radiance of each light"),
        spec("ka", (1,), "ambient reflection coefficient of the renderer, >= 0"),
    ]
    outputs = [
        spec("fitted_ambient", ("B", 3), "fitted ambient RGB radiance, >= 0"),
        spec("fitted_directions", ("B", n_lights, 3), "fitted unit vectors towards the lights"),
        spec("fitted_radiance", ("B", n_lights, 3), "fitted RGB radiance of each light, >= 0"),
        spec("rel_rmse", ("B",), "||model - targets|| / ||targets|| of the fitted lights"),
    ]
    return inputs, outputs


def describe_refine(
    opset: int, n_lights: int, iterations: int, precision: str = DEFAULT_PRECISION
) -> dict[str, Any]:
    """The JSON description of refine.onnx: all a user of another language needs.

    Args:
        opset: ONNX opset the model is exported with.
        n_lights, iterations, precision: the light count, the number of LM iterations and
            the arithmetic fixed at export.

    Returns:
        A JSON-ready dict: inputs and outputs (name, dtype, shape with named dynamic axes,
        meaning), frame, units, equation, opset, versions, budgets and method.
    """
    inputs, outputs = _refine_io(int(n_lights))
    return dict(
        header("refine", REFINE_FILE, opset),
        equation=MODEL_EQUATION,
        inputs=inputs,
        outputs=outputs,
        dynamic_axes={"B": "problems (panoramas)", "P": "probe normals"},
        lights=int(n_lights),
        iterations=int(iterations),
        unknowns=3 + 5 * int(n_lights),
        precision=precision,
        method=(
            f"{int(iterations)} damped Gauss-Newton (Levenberg-Marquardt) iterations from "
            "the given start, each damped normal-equation solve by an unrolled Cholesky "
            f"factorisation, computed in {precision}; radiances are kept >= 0; a problem "
            "stops moving once a step gains less than 1e-6 of its cost"
        ),
        start=(
            "any start works; lightfit's own is the first of "
            "lightfit_torch.fit.initial_lights (matching pursuit over clamped-cosine lobes)"
        ),
    )


class _Refine(torch.nn.Module):
    def __init__(self, iterations: int, dtype: torch.dtype) -> None:
        super().__init__()
        self.iterations = iterations
        self.dtype = dtype

    def forward(self, targets, normals, ambient, directions, radiance, ka):
        inputs = [x.to(self.dtype) for x in (targets, normals, ambient, directions, radiance, ka)]
        result = refine_lights(*inputs, iterations=self.iterations, solve=cholesky_solve_unrolled)
        return tuple(x.to(torch.float32) for x in result)


def export_refine(
    path: str | Path,
    n_lights: int = DEFAULT_LIGHTS,
    iterations: int = DEFAULT_ITERATIONS,
    opset: int = DEFAULT_OPSET,
    precision: str = DEFAULT_PRECISION,
) -> Path:
    """Export the fitter (:func:`lightfit_torch.fit.refine_lights`) to ONNX, with its JSON.

    Inputs float32 ``targets`` (B, P, 3), ``normals`` (P, 3), a start ``ambient`` (B, 3),
    ``directions`` (B, n_lights, 3) unit, ``radiance`` (B, n_lights, 3) and ``ka`` (1,);
    outputs float32 ``fitted_ambient``, ``fitted_directions``, ``fitted_radiance`` (shapes of
    the start) and ``rel_rmse`` (B,) after exactly ``iterations`` LM iterations. B and P are
    dynamic; the light count is fixed (the unrolled solve has 3 + 5 n_lights unknowns).

    Args:
        n_lights: 1 to :data:`~lightfit_torch.onnx.common.MAX_EXPORT_LIGHTS`.
        precision: ``"float64"`` (default) or ``"float32"``: the arithmetic inside the graph
            (module docstring).

    Returns:
        The path of the ONNX file.

    Raises:
        LightfitError: an argument out of range, or an exported fitter that disagrees with
            torch (then no file is left).
    """
    opset = check_opset(opset)
    if (
        isinstance(n_lights, bool)
        or not isinstance(n_lights, int)
        or not 1 <= n_lights <= MAX_EXPORT_LIGHTS
    ):
        raise LightfitError(f"expected 1 to {MAX_EXPORT_LIGHTS} lights, got {n_lights}")
    if isinstance(iterations, bool) or not isinstance(iterations, int) or iterations < 1:
        raise LightfitError(f"expected at least 1 iteration, got {iterations}")
    if precision not in PRECISIONS:
        raise LightfitError(f"expected precision {' or '.join(PRECISIONS)}, got {precision!r}")
    normals = probe_normals(80)
    generator = torch.Generator().manual_seed(0)
    targets = shade(normals, *random_light_sets(2, n_lights, generator))
    example = (targets, normals, *start_lights(targets, normals, n_lights), torch.ones(1))
    description = describe_refine(opset, n_lights, iterations, precision)
    module = _Refine(iterations, PRECISIONS[precision]).eval()
    path = export_model(module, example, Path(path), description)
    _verify_refine(path, example)
    return path


def _verify_refine(path: Path, example: tuple[torch.Tensor, ...]) -> None:
    """Refuse a refine.onnx that does not fit: the TorchScript tracer records some torch code
    wrongly without a word (an in-place write through a view is lost, for one)."""
    model = load_refine_model(path)
    got = run_refine(model, *example[:-1], float(example[-1]))[3]
    want = reference_refine(model, *example[:-1], float(example[-1]))[3]
    excess = float(np.nan_to_num(got - want, nan=np.inf).max())
    if excess > TOLERANCES["rel_rmse_excess"]:
        path.unlink()
        path.with_suffix(".json").unlink()
        raise LightfitError(
            f"{path}: the exported fitter disagrees with torch (rel_rmse {got.max():.3g} "
            f"against {want.max():.3g}); some code of lightfit_torch.fit does not trace "
            "(an in-place write through a view, say); no model written"
        )


@dataclass(frozen=True)
class RefineModel:
    """An onnxruntime session of a refine.onnx and what its metadata says of it."""

    session: onnxruntime.InferenceSession
    n_lights: int
    iterations: int
    precision: str
    path: Path


def load_refine_model(
    path: str | Path, threads: int | None = None, spinning: bool = False
) -> RefineModel:
    """An onnxruntime session (CPU) of a refine.onnx, its inputs, outputs and metadata checked.

    Args:
        threads: onnxruntime intra-op threads (default: its own choice).
        spinning: let idle threads spin between operators (``common.open_session``).

    Raises:
        LightfitError: missing file, not ONNX, wrong inputs or outputs, no lightfit metadata.
    """
    path = Path(path)
    model, description = load_checked_model(path)
    directions = [v for v in model.graph.input if v.name == "directions"]
    fixed = directions and len(dims(directions[0])) == 3 and isinstance(dims(directions[0])[1], int)
    expected_in, expected_out = _refine_io(dims(directions[0])[1] if fixed else "N")
    check_io(path, model, expected_in, expected_out)
    if not fixed:
        raise LightfitError(f"{path}: expected input directions with a fixed light count")
    lights, iterations = description.get("lights"), description.get("iterations")
    precision = description.get("precision")
    if description.get("kind") != "refine" or not isinstance(iterations, int):
        raise LightfitError(f"{path}: no lightfit metadata (write it with lightfit export-onnx)")
    if precision not in PRECISIONS:
        raise LightfitError(f"{path}: unknown precision {precision!r} in its metadata")
    session = open_session(path, threads, spinning)
    n_lights = session.get_inputs()[3].shape[1]
    if lights != n_lights:
        raise LightfitError(f"{path}: its metadata says {lights} lights, its inputs {n_lights}")
    return RefineModel(session, n_lights, iterations, precision, path)


def run_refine(
    model: RefineModel, targets, normals, ambient, directions, radiance, ka: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Run a refine.onnx; arguments as :func:`lightfit_torch.fit.refine_lights`, ka a float.

    Returns:
        fitted ambient (B, 3), directions (B, N, 3), radiance (B, N, 3) and rel_rmse (B,),
        float32.
    """
    feeds = {
        "targets": as_float32(targets),
        "normals": as_float32(normals),
        "ambient": as_float32(ambient),
        "directions": as_float32(directions),
        "radiance": as_float32(radiance),
        "ka": np.array([ka], dtype=np.float32),
    }
    names = [value["name"] for value in _refine_io(model.n_lights)[1]]
    return tuple(model.session.run(names, feeds))


def reference_refine(
    model: RefineModel, targets, normals, ambient, directions, radiance, ka: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """What refine.onnx should give: the torch fitter on the same float32 inputs, in the model's
    precision, with its own (torch.linalg) solver. Returns as :func:`run_refine`."""
    dtype = PRECISIONS[model.precision]
    inputs = [
        torch.as_tensor(as_float32(x)).to(dtype)
        for x in (targets, normals, ambient, directions, radiance, [ka])
    ]
    with torch.no_grad():
        result = refine_lights(*inputs, iterations=model.iterations)
    return tuple(x.to(torch.float32).numpy() for x in result)


def start_lights(
    targets: torch.Tensor, normals: torch.Tensor, n_lights: int, ka: float = 1.0
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The start the parity check gives both fitters: the fitter's first start.

    That is the first start of :func:`lightfit_torch.fit.initial_lights` (matching pursuit
    from the strongest clamped-cosine lobe of the targets).

    Args:
        targets: (B, P, 3) probe radiances; normals: (P, 3) unit probe normals; n_lights: N.

    Returns:
        ambient (B, 3), directions (B, N, 3) unit, radiance (B, N, 3).
    """
    ambient, directions, radiance = initial_lights(targets, normals, n_lights, ka, n_starts=1)
    return ambient[:, 0], directions[:, 0], radiance[:, 0]


def refine_parity(
    model: RefineModel, targets: torch.Tensor, normals: torch.Tensor, ka: float = 1.0
) -> dict[str, Any]:
    """refine.onnx against the torch fitter, from the same start for the same iterations.

    Args:
        model: a loaded refine.onnx.
        targets: (B, P, 3) probe radiances; normals: (P, 3) unit probe normals.
        ka: ambient coefficient of both fits.

    Returns:
        ``problems``; ``within_tolerance``, the number that meet all of radiance (ambient
        included), direction and rel_rmse tolerances; the worst of each difference; the
        largest rel_rmse excess of onnxruntime over torch among the others; ``passed`` as
        :data:`~lightfit_torch.onnx.common.TOLERANCES` says.
    """
    targets, normals = targets.float(), normals.float()
    count = targets.shape[0]
    start = start_lights(targets, normals, model.n_lights, ka) if count else None
    if not count:
        return {"problems": 0, "passed": True}
    want = [x.astype(np.float64) for x in reference_refine(model, targets, normals, *start, ka)]
    got = [x.astype(np.float64) for x in run_refine(model, targets, normals, *start, ka)]

    values_want = np.concatenate((want[0], want[2].reshape(count, -1)), axis=1)
    values_got = np.concatenate((got[0], got[2].reshape(count, -1)), axis=1)
    floor = RADIANCE_FLOOR * np.abs(values_want).max(axis=1, keepdims=True)
    scale = np.maximum(np.maximum(np.abs(values_want), floor), np.finfo(np.float64).tiny)
    radiance_rel = (np.abs(values_got - values_want) / scale).max(axis=1)
    direction_deg = angle_deg(got[1], want[1]).max(axis=1)
    rel_rmse_abs = np.abs(got[3] - want[3])
    limits = (TOLERANCES["radiance_rel"], TOLERANCES["direction_deg"], TOLERANCES["rel_rmse_abs"])
    within = (
        (radiance_rel <= limits[0]) & (direction_deg <= limits[1]) & (rel_rmse_abs <= limits[2])
    )  # NaN compares False: out of tolerance
    excess = np.nan_to_num(got[3] - want[3], nan=np.inf)[~within]
    worst_excess = worst(excess)
    fraction = float(within.mean())
    passed = fraction >= TOLERANCES["fit_fraction"] and (
        worst_excess is None or worst_excess <= TOLERANCES["rel_rmse_excess"]
    )
    return {
        "problems": int(count),
        "ka": float(ka),
        "within_tolerance": int(within.sum()),
        "fraction_within_tolerance": fraction,
        "max_radiance_rel_diff": worst(radiance_rel),
        "max_direction_diff_deg": worst(direction_deg),
        "max_rel_rmse_abs_diff": worst(rel_rmse_abs),
        "max_rel_rmse_excess_out_of_tolerance": worst_excess,
        "median_rel_rmse": float(np.median(want[3])),
        "passed": bool(passed),
    }


def _tilt(directions: torch.Tensor, max_deg: float, generator: torch.Generator) -> torch.Tensor:
    """Tilt unit directions (..., 3) by angles from max_deg / 2 to max_deg, random azimuths."""
    helper = random_unit(directions.shape[:-1], generator)
    tangent = helper - (helper * directions).sum(-1, keepdim=True) * directions
    tangent = tangent / tangent.norm(dim=-1, keepdim=True)
    fraction = torch.rand(directions.shape[:-1] + (1,), generator=generator)
    angle = torch.deg2rad(max_deg * (0.5 + 0.5 * fraction))
    return torch.cos(angle) * directions + torch.sin(angle) * tangent


def convergence_check(
    model: RefineModel, normals: torch.Tensor, problems: int = 64, seed: int = 1
) -> dict[str, Any]:
    """refine.onnx on exact model targets, started within 10 degrees of the true lights.

    The true lights are random (``common.random_light_sets``, ka = 1); the start has the true
    ambient and radiances and each true direction tilted by 5 to 10 degrees.

    Returns:
        ``problems``, the worst and the median ``rel_rmse`` reached, ``passed``.
    """
    generator = torch.Generator().manual_seed(seed)
    ambient, directions, radiance = random_light_sets(problems, model.n_lights, generator)
    targets = shade(normals, ambient, directions, radiance)
    start = _tilt(directions, CONVERGENCE_START_DEG, generator)
    rel_rmse = run_refine(model, targets, normals, ambient, start, radiance, 1.0)[3]
    highest = worst(rel_rmse.astype(np.float64))
    return {
        "problems": problems,
        "start_within_deg": CONVERGENCE_START_DEG,
        "max_rel_rmse": highest,
        "median_rel_rmse": float(np.median(rel_rmse)),
        "passed": highest is not None and highest <= TOLERANCES["converged_rel_rmse"],
    }
