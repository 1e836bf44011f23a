"""ONNX export of lightfit's stages, and their parity check in onnxruntime.

Four models, each with a JSON description of the same stem beside it (inputs, outputs, frame,
units, budgets), also stored in the model's metadata:

- ``probe.onnx`` and ``fit.onnx``: the probe step and the whole estimator (``onnx_fit``).
- ``shading.onnx``: :func:`lightfit_torch.model.shade`, traced, with B, N and P dynamic.
- ``refine.onnx``: :func:`lightfit_torch.fit.refine_lights`, traced for a light count and a
  number of Levenberg-Marquardt iterations fixed at export, with the damped normal equations
  solved by :func:`lightfit_torch.linalg.cholesky_solve_unrolled` (ONNX has no linear
  solver); B and P dynamic.

Both are the very torch functions the package runs, traced by the TorchScript-based exporter
(``dynamo=False``): it needs nothing beyond ``onnx`` (the dynamo exporter needs
``onnxscript``, and took 44 s for a fitter of two iterations where this one takes 15 s for
twenty), and unrolls the fixed loops of the fitter and of the Cholesky solve into a flat graph
of elementwise operators and MatMuls. Tracing records what runs, so the traced code must not
write in place through views (the tracer loses such writes); :func:`export_refine` runs the
exported fitter once against torch and refuses a model that disagrees.

Precision. refine.onnx takes and returns float32 but computes in float64 by default. Gauss-Newton
steps at small damping amplify rounding: two float32 runs of the same fitter that differ only
in the order of their sums (torch and onnxruntime, or torch with two linear solvers) end more
than 1e-3 apart on several percent of real panoramas after 20 iterations, while float64 runs
agree to 1e-10. The parity suite compares against the torch fitter run in the precision the
model was exported with.

:func:`check_models` is the parity suite behind ``lightfit check-onnx``: onnxruntime (CPU
execution provider) against torch, with the tolerances of :data:`TOLERANCES`.

Convention:
    Frame and units are those of ``frames`` and ``model``: world frame right-handed, +Y up;
    directions are unit vectors pointing towards the lights (never angles, so no atan2 and no
    branch cut enters a graph); radiances are linear RGB in the units of the panorama's pixels.
"""

from __future__ import annotations

import contextlib
import json
import math
import warnings
from collections.abc import Iterator
from dataclasses import dataclass
from importlib import metadata as importlib_metadata
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from lightfit_torch.dense import dense_normals
from lightfit_torch.errors import LightfitError
from lightfit_torch.fit import FITTING_FACES
from lightfit_torch.frames import probe_normals
from lightfit_torch.linalg import cholesky_solve_unrolled
from lightfit_torch.model import shade

if TYPE_CHECKING:
    import onnx
    import onnxruntime

__all__ = [
    "DEFAULT_ITERATIONS",
    "DEFAULT_LIGHTS",
    "DEFAULT_OPSET",
    "DEFAULT_PRECISION",
    "REFINE_FILE",
    "MAX_LIGHTS",
    "PRECISIONS",
    "SHADING_FILE",
    "SUPPORTED_OPSETS",
    "TOLERANCES",
    "RefineModel",
    "check_models",
    "convergence_check",
    "describe_model",
    "export_refine",
    "export_models",
    "export_shading",
    "refine_parity",
    "load_refine_model",
    "load_shading_model",
    "parity_problems",
    "reference_refine",
    "run_refine",
    "run_shading",
    "shading_parity",
    "start_lights",
]

SHADING_FILE = "shading.onnx"
REFINE_FILE = "refine.onnx"
FIT_FILE = "fit.onnx"
PROBE_FILE = "probe.onnx"
# Opset 17 (2022): run by onnxruntime since 1.11, onnxruntime-web and -mobile included.
DEFAULT_OPSET = 17
SUPPORTED_OPSETS = range(13, 21)
DEFAULT_LIGHTS = 4
DEFAULT_ITERATIONS = 20
MAX_LIGHTS = 10
PRECISIONS = {"float64": torch.float64, "float32": torch.float32}
DEFAULT_PRECISION = "float64"
FORMAT_VERSION = 1

# Parity tolerances, onnxruntime against torch (see the issue and export/README.md).
TOLERANCES = {
    # shading, float32: max |ort - torch| <= shading_rel * max |torch|
    "shading_rel": 1e-5,
    # fit, per problem: radiances (ambient included) relative, directions in degrees,
    # rel_rmse absolute
    "radiance_rel": 1e-3,
    "direction_deg": 0.05,
    "rel_rmse_abs": 1e-4,
    # fraction of the problems that must meet all three
    "fit_fraction": 0.99,
    # the others (an accept / reject decision flipped by rounding) end at most this far above
    # torch's rel_rmse
    "rel_rmse_excess": 1e-3,
    # refine.onnx from within 10 degrees of the true lights of exact model targets reaches this
    "converged_rel_rmse": 1e-3,
}
# A radiance is compared relative to max(|its torch value|, this fraction of the problem's
# largest radiance): a channel that fits to ~0 is not held to 1e-3 of a number near 0.
RADIANCE_FLOOR = 1e-2
SHADING_GRID = {"B": (1, 7, 64), "N": (1, 4, 10), "P": (20, 320, 1280)}
CONVERGENCE_START_DEG = 10.0
# Synthetic parity targets are made and fitted with this ambient coefficient (the real ones
# with 1), so that ka is seen to flow through the graph.
SYNTHETIC_KA = 0.5
# The probe the models take: that of `lightfit fit` (fit.FITTING_FACES).
PROBE_POINTS = FITTING_FACES

_ONNX_FLOAT = 1  # onnx.TensorProto.FLOAT; onnx and onnxruntime are imported where used

_FRAME = (
    "right-handed world frame, +Y up; the centre column of an equirectangular panorama "
    "(u = 0.5) looks towards -Z and u = 0.75 towards +X; directions are unit vectors "
    "pointing from the surface towards the light"
)
_UNITS = (
    "linear RGB radiance in the units of the panorama's pixel values (no gamma, no tone "
    "mapping); a light of radiance S facing a normal head-on shades it S; a uniform "
    "environment of radiance c gives c as ambient with ka = 1"
)
_EQUATION = (
    "probe_radiance[b, p] = ka * ambient[b] + sum_k radiance[b, k] * "
    "max(0, dot(normals[p], directions[b, k]))  (METHOD.md, eqs. 4-6)"
)


# ---------------------------------------------------------------------------------------------
# The contract: inputs, outputs and the JSON description


def _spec(name: str, shape: tuple[int | str, ...], description: str) -> dict[str, Any]:
    return {"name": name, "dtype": "float32", "shape": list(shape), "description": description}


def _shading_io() -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    inputs = [
        _spec("normals", ("P", 3), "unit surface normals"),
        _spec("ambient", ("B", 3), "ambient RGB radiance"),
        _spec("directions", ("B", "N", 3), "unit vectors towards the lights"),
        _spec("radiance", ("B", "N", 3), "RGB radiance of each light"),
        _spec("ka", (1,), "ambient reflection coefficient"),
    ]
    outputs = [_spec("probe_radiance", ("B", "P", 3), "RGB radiance of a white Lambertian surface")]
    return inputs, outputs


def _refine_io(n_lights: int | str) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    # ONNX names a value once, so the outputs cannot share the names of the start's inputs.
    inputs = [
        _spec("targets", ("B", "P", 3), "probe radiances to fit (e.g. ibl.probe_radiance)"),
        _spec("normals", ("P", 3), "unit probe normals the targets are given at"),
        _spec("ambient", ("B", 3), "start: ambient RGB radiance"),
        _spec("directions", ("B", n_lights, 3), "start: unit vectors towards the lights"),
        _spec("radiance", ("B", n_lights, 3), "start: RGB radiance of each light"),
        _spec("ka", (1,), "ambient reflection coefficient of the renderer, >= 0"),
    ]
    outputs = [
        _spec("fitted_ambient", ("B", 3), "fitted ambient RGB radiance, >= 0"),
        _spec("fitted_directions", ("B", n_lights, 3), "fitted unit vectors towards the lights"),
        _spec("fitted_radiance", ("B", n_lights, 3), "fitted RGB radiance of each light, >= 0"),
        _spec("rel_rmse", ("B",), "||model - targets|| / ||targets|| of the fitted lights"),
    ]
    return inputs, outputs


def describe_model(
    kind: str,
    opset: int,
    n_lights: int | None = None,
    iterations: int | None = None,
    precision: str = DEFAULT_PRECISION,
) -> dict[str, Any]:
    """The JSON description written beside each model: all a user of another language needs.

    Args:
        kind: ``"shading"`` or ``"refine"`` (probe.onnx and fit.onnx: ``onnx_fit``).
        opset: ONNX opset the model is exported with.
        n_lights, iterations, precision: for ``"refine"``, the light count, the number of LM
            iterations and the arithmetic fixed at export.

    Returns:
        A JSON-ready dict: inputs and outputs (name, dtype, shape with named dynamic axes,
        meaning), frame, units, equation, opset and versions.
    """
    if kind == "shading":
        inputs, outputs = _shading_io()
        dynamic = {"B": "light sets", "N": "lights per set", "P": "surface normals"}
    elif kind == "refine":
        inputs, outputs = _refine_io(int(n_lights))
        dynamic = {"B": "problems (panoramas)", "P": "probe normals"}
    else:
        raise ValueError(f"expected kind 'shading' or 'refine', got {kind!r}")
    description: dict[str, Any] = {
        "format": "lightfit-onnx",
        "format_version": FORMAT_VERSION,
        "model": SHADING_FILE if kind == "shading" else REFINE_FILE,
        "kind": kind,
        "opset": int(opset),
        "exported_with": _versions(),
        "frame": _FRAME,
        "units": _UNITS,
        "equation": _EQUATION,
        "inputs": inputs,
        "outputs": outputs,
        "dynamic_axes": dynamic,
    }
    if kind == "refine":
        description.update(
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
    return description


def _versions() -> dict[str, str]:
    import onnx

    try:
        lightfit = importlib_metadata.version("lightfit-torch")
    except importlib_metadata.PackageNotFoundError:
        lightfit = "unknown"
    return {"lightfit_torch": lightfit, "torch": torch.__version__, "onnx": onnx.__version__}


# ---------------------------------------------------------------------------------------------
# Export


class _Shading(torch.nn.Module):
    def forward(self, normals, ambient, directions, radiance, ka):
        return shade(normals, ambient, directions, radiance, ka)


class _Refine(torch.nn.Module):
    def __init__(self, iterations: int, dtype: torch.dtype) -> None:
        super().__init__()
        self.iterations = iterations
        self.dtype = dtype

    def forward(self, targets, normals, ambient, directions, radiance, ka):
        from lightfit_torch.fit import refine_lights

        inputs = [x.to(self.dtype) for x in (targets, normals, ambient, directions, radiance, ka)]
        result = refine_lights(*inputs, iterations=self.iterations, solve=cholesky_solve_unrolled)
        return tuple(x.to(torch.float32) for x in result)


def _check_opset(opset: int) -> int:
    if int(opset) not in SUPPORTED_OPSETS:
        raise LightfitError(
            f"expected an opset from {SUPPORTED_OPSETS.start} to {SUPPORTED_OPSETS.stop - 1}, "
            f"got {opset}"
        )
    return int(opset)


_SCALAR_TYPES = {"Double": torch.float64, "Float": torch.float32, "Half": torch.float16}


@torch.onnx.symbolic_helper.parse_args("v", "i", "i", "i")
def _diagonal_symbolic(g, matrices, offset, dim1, dim2):
    """aten::diagonal (offset 0) as Mul by an EyeLike mask of the input's own dtype.

    The stock symbolic builds its masks and its empty-diagonal branch as float32 whatever
    the input, so a float64 graph fails onnxruntime's type check.
    """
    rank = matrices.type().dim()
    dtype = _SCALAR_TYPES.get(matrices.type().scalarType())
    if rank is None or dtype is None or offset != 0:
        raise RuntimeError("lightfit's ONNX diagonal handles offset 0 of known rank only")
    dim1, dim2 = dim1 % rank, dim2 % rank
    others = [axis for axis in range(rank) if axis not in (dim1, dim2)]
    moved = g.op("Transpose", matrices, perm_i=others + [dim1, dim2])

    def ints(*values: int):
        return g.op("Constant", value_t=torch.tensor(values, dtype=torch.int64))

    shape = g.op("Shape", moved)
    rows = g.op("Slice", shape, ints(rank - 2), ints(rank - 1))
    cols = g.op("Slice", shape, ints(rank - 1), ints(rank))
    zeros = g.op(
        "ConstantOfShape", g.op("Concat", rows, cols, axis_i=0), value_t=torch.zeros(1, dtype=dtype)
    )
    masked = g.op("Mul", moved, g.op("EyeLike", zeros))
    summed = g.op("ReduceSum", masked, ints(-1), keepdims_i=0)  # (..., rows)
    return g.op("Slice", summed, ints(0), g.op("Min", rows, cols), ints(-1))


@contextlib.contextmanager
def _exporter_fixes(opset: int) -> Iterator[None]:
    """Work around two faults of the TorchScript exporter (torch 2.13) while exporting.

    - Its common-subexpression pass merges equal ``dim`` constants of different operators
      (the ``-1`` of a cat of rank-3 tensors and the ``-1`` of a cat of rank-2 ones, as in
      the fitter's normal equations); a later pass rewrites the shared constant to the
      positive axis of one of them and the other Concat gets an axis out of range, which
      onnxruntime refuses. The pass is turned off: onnxruntime eliminates common
      subexpressions itself when it loads a model.
    - Its ``diagonal`` is float32-only (:func:`_diagonal_symbolic` replaces it).
    """
    original_cse = getattr(torch._C, "_jit_pass_cse", None)
    if original_cse is not None:
        torch._C._jit_pass_cse = lambda graph: False
    torch.onnx.register_custom_op_symbolic("aten::diagonal", _diagonal_symbolic, opset)
    try:
        yield
    finally:
        torch.onnx.unregister_custom_op_symbolic("aten::diagonal", opset)
        if original_cse is not None:
            torch._C._jit_pass_cse = original_cse


def _declare_shapes(model: onnx.ModelProto, description: dict[str, Any]) -> None:
    """Write the contract's shapes on the graph's inputs and outputs.

    The exporter's shape inference can leave a fixed size symbolic (through a Where, say);
    the declared shapes name the dynamic axes as the description does.
    """
    pairs = (
        (model.graph.input, description["inputs"]),
        (model.graph.output, description["outputs"]),
    )
    for values, specs in pairs:
        for value, spec in zip(values, specs, strict=True):
            dims = value.type.tensor_type.shape.dim
            del dims[:]
            for size in spec["shape"]:
                if isinstance(size, str):
                    dims.add().dim_param = size
                else:
                    dims.add().dim_value = size


def _export(
    module: torch.nn.Module,
    example: tuple[torch.Tensor, ...],
    path: Path,
    description: dict[str, Any],
) -> Path:
    import onnx

    names_in = [spec["name"] for spec in description["inputs"]]
    names_out = [spec["name"] for spec in description["outputs"]]
    dynamic_axes = {
        spec["name"]: {i: size for i, size in enumerate(spec["shape"]) if isinstance(size, str)}
        for spec in description["inputs"] + description["outputs"]
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    with warnings.catch_warnings(), _exporter_fixes(description["opset"]):
        # The TorchScript-based exporter is chosen on purpose (module docstring); tensors made
        # from Python numbers while tracing are meant to be constants of the graph.
        warnings.filterwarnings("ignore", category=DeprecationWarning)
        warnings.filterwarnings("ignore", message=".*registered as constants in the trace.*")
        torch.onnx.export(
            module,
            example,
            str(path),
            dynamo=False,
            opset_version=description["opset"],
            input_names=names_in,
            output_names=names_out,
            dynamic_axes=dynamic_axes,
            do_constant_folding=True,
        )
    model = onnx.load(str(path))
    _declare_shapes(model, description)
    model.doc_string = description.get("equation", _EQUATION)
    model.producer_name = "lightfit_torch"
    _describe(model, path, description)
    return path


def _describe(model: onnx.ModelProto, path: Path, description: dict[str, Any]) -> None:
    """Write ``description`` into the model's metadata (key ``lightfit``), save the model at
    ``path`` and the description beside it (``<stem>.json``)."""
    import onnx

    del model.metadata_props[:]
    entry = model.metadata_props.add()
    entry.key, entry.value = "lightfit", json.dumps(description, sort_keys=True)
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    path.with_suffix(".json").write_text(json.dumps(description, indent=2) + "\n")


def export_shading(path: str | Path, opset: int = DEFAULT_OPSET) -> Path:
    """Export :func:`lightfit_torch.model.shade` to ONNX, with ``<stem>.json`` beside it.

    Inputs float32 ``normals`` (P, 3), ``ambient`` (B, 3), ``directions`` (B, N, 3) unit,
    ``radiance`` (B, N, 3), ``ka`` (1,); output ``probe_radiance`` (B, P, 3). B, N and P are
    dynamic axes.

    Returns:
        The path of the ONNX file.
    """
    opset = _check_opset(opset)
    generator = torch.Generator().manual_seed(0)
    lights = _random_light_sets(2, 3, generator)
    example = (probe_normals(80), *lights, torch.ones(1))
    return _export(_Shading().eval(), example, Path(path), describe_model("shading", opset))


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
        precision: ``"float64"`` (default) or ``"float32"``: the arithmetic inside the graph
            (module docstring).

    Returns:
        The path of the ONNX file.
    """
    opset = _check_opset(opset)
    if (
        isinstance(n_lights, bool)
        or not isinstance(n_lights, int)
        or not 1 <= n_lights <= MAX_LIGHTS
    ):
        raise LightfitError(f"expected 1 to {MAX_LIGHTS} lights, got {n_lights}")
    if isinstance(iterations, bool) or not isinstance(iterations, int) or iterations < 1:
        raise LightfitError(f"expected at least 1 iteration, got {iterations}")
    if precision not in PRECISIONS:
        raise LightfitError(f"expected precision {' or '.join(PRECISIONS)}, got {precision!r}")
    normals = probe_normals(80)
    generator = torch.Generator().manual_seed(0)
    targets = shade(normals, *_random_light_sets(2, n_lights, generator))
    example = (targets, normals, *start_lights(targets, normals, n_lights), torch.ones(1))
    description = describe_model("refine", opset, n_lights, iterations, precision)
    module = _Refine(iterations, PRECISIONS[precision]).eval()
    path = _export(module, example, Path(path), description)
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


def export_models(
    folder: str | Path,
    n_lights: int = DEFAULT_LIGHTS,
    iterations: int = DEFAULT_ITERATIONS,
    opset: int = DEFAULT_OPSET,
    precision: str = DEFAULT_PRECISION,
    ka: float = 1.0,
    quality_rotations: int = 0,
) -> list[Path]:
    """Write ``probe.onnx``, ``fit.onnx`` (the estimator, ``n_lights`` lights, ambient
    coefficient ``ka``, the search effort of ``search.search_effort``), ``refine.onnx`` (the
    polish: ``iterations``, ``precision``), ``shading.onnx`` and their JSON into ``folder``.

    With ``quality_rotations`` > 0, fit.onnx's quality bar is measured on the bundled
    panoramas under that many rotations and written in its description
    (``onnx_fit.record_quality``); 0: not measured, and fit.json says nothing of it.

    Returns:
        The eight paths written.
    """
    from lightfit_torch.onnx_fit import export_estimator, export_probe, record_quality

    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise LightfitError(f"{folder}: exists and is not a folder")
    opset = _check_opset(opset)
    if isinstance(ka, bool) or not math.isfinite(float(ka)) or float(ka) < 0:
        raise LightfitError(f"expected ka to be a finite number >= 0, got {ka}")
    samples = []
    if quality_rotations:
        bundled = _bundled_panoramas()
        samples = _panorama_files(bundled) if bundled.is_dir() else []
        if not samples:
            raise LightfitError(
                f"no bundled panoramas at {bundled} to measure fit.onnx's quality on"
            )
    refine = export_refine(folder / REFINE_FILE, n_lights, iterations, opset, precision)
    probe = export_probe(folder / PROBE_FILE, opset)
    fit = export_estimator(folder / FIT_FILE, n_lights, float(ka), opset)
    if quality_rotations:
        record_quality(fit, samples, quality_rotations)
    shading = export_shading(folder / SHADING_FILE, opset)
    return [
        path
        for model in (probe, fit, refine, shading)
        for path in (model, model.with_suffix(".json"))
    ]


# ---------------------------------------------------------------------------------------------
# Loading, with the inputs and outputs checked, and running


@dataclass(frozen=True)
class RefineModel:
    """An onnxruntime session of a refine.onnx and what its metadata says of it."""

    session: onnxruntime.InferenceSession
    n_lights: int
    iterations: int
    precision: str
    path: Path


def _one_line(error: BaseException) -> str:
    text = " ".join(str(error).split())
    return text if len(text) <= 200 else text[:197] + "..."


def _session(
    path: Path, threads: int | None, spinning: bool = False
) -> onnxruntime.InferenceSession:
    import onnxruntime

    options = onnxruntime.SessionOptions()
    options.log_severity_level = 3
    if not spinning:
        # Idle threads sleep instead of spinning, so they leave the cores to torch beside.
        options.add_session_config_entry("session.intra_op.allow_spinning", "0")
    if threads is not None:
        options.intra_op_num_threads = threads
        options.inter_op_num_threads = 1
    try:
        return onnxruntime.InferenceSession(
            str(path), sess_options=options, providers=["CPUExecutionProvider"]
        )
    except Exception as error:  # onnxruntime's own exception types; one line says enough
        raise LightfitError(f"{path}: onnxruntime cannot load it ({_one_line(error)})") from None


def _dims(value: onnx.ValueInfoProto) -> list[int | str]:
    return [
        d.dim_value if d.HasField("dim_value") else (d.dim_param or "?")
        for d in value.type.tensor_type.shape.dim
    ]


def _check_values(path: Path, what: str, values: Any, expected: list[dict[str, Any]]) -> None:
    names = [value.name for value in values]
    wanted = [spec["name"] for spec in expected]
    if names != wanted:
        raise LightfitError(
            f"{path}: expected {what}s ({', '.join(wanted)}), got ({', '.join(names)})"
        )
    for value, spec in zip(values, expected, strict=True):
        if value.type.tensor_type.elem_type != _ONNX_FLOAT:
            raise LightfitError(f"{path}: expected {what} {spec['name']} to be float32")
        dims, shape = _dims(value), spec["shape"]
        if len(dims) != len(shape) or any(
            not isinstance(want, str) and got != want for got, want in zip(dims, shape, strict=True)
        ):
            raise LightfitError(
                f"{path}: expected {what} {spec['name']} of shape "
                f"({', '.join(map(str, shape))}), got ({', '.join(map(str, dims))})"
            )


def _load_checked_model(path: Path) -> tuple[onnx.ModelProto, dict[str, Any]]:
    """An ONNX file loaded (its weights not needed) and its lightfit metadata ({} if none).

    Raises:
        LightfitError: missing file, not ONNX, metadata that is not JSON.
    """
    import onnx

    if not path.is_file():
        raise LightfitError(f"{path}: no such file (write it with lightfit export-onnx)")
    try:
        model = onnx.load(str(path), load_external_data=False)
    except Exception as error:  # protobuf's DecodeError and the like
        raise LightfitError(f"{path}: not an ONNX model ({_one_line(error)})") from None
    if not model.graph.node or not model.opset_import:
        raise LightfitError(f"{path}: not an ONNX model (no graph)")
    description: dict[str, Any] = {}
    for entry in model.metadata_props:
        if entry.key == "lightfit":
            try:
                description = json.loads(entry.value)
            except json.JSONDecodeError:
                raise LightfitError(f"{path}: its lightfit metadata is not JSON") from None
    return model, description


def _load_checked(path: Path, kind: str) -> dict[str, Any]:
    """Check an ONNX file against the lightfit contract of ``kind``; returns its metadata."""
    model, description = _load_checked_model(path)
    if kind == "refine":
        directions = [v for v in model.graph.input if v.name == "directions"]
        fixed = (
            directions
            and len(_dims(directions[0])) == 3
            and isinstance(_dims(directions[0])[1], int)
        )
        expected_in, expected_out = _refine_io(_dims(directions[0])[1] if fixed else "N")
    else:
        expected_in, expected_out = _shading_io()
    _check_values(path, "input", model.graph.input, expected_in)
    _check_values(path, "output", model.graph.output, expected_out)
    if kind == "refine" and not fixed:
        raise LightfitError(f"{path}: expected input directions with a fixed light count")
    return description


def load_shading_model(
    path: str | Path, threads: int | None = None
) -> onnxruntime.InferenceSession:
    """An onnxruntime session (CPU) of a shading.onnx whose inputs and outputs are checked.

    Raises:
        LightfitError: missing file, not ONNX, wrong inputs or outputs.
    """
    path = Path(path)
    _load_checked(path, "shading")
    return _session(path, threads)


def load_refine_model(
    path: str | Path, threads: int | None = None, spinning: bool = False
) -> RefineModel:
    """An onnxruntime session (CPU) of a refine.onnx, its inputs, outputs and metadata checked.

    Args:
        threads: onnxruntime intra-op threads (default: its own choice).
        spinning: let idle threads spin between operators (fastest when onnxruntime has the
            cores to itself, as in a benchmark; off by default so torch beside keeps them).

    Raises:
        LightfitError: missing file, not ONNX, wrong inputs or outputs, no lightfit metadata.
    """
    path = Path(path)
    description = _load_checked(path, "refine")
    lights, iterations = description.get("lights"), description.get("iterations")
    precision = description.get("precision")
    if description.get("kind") != "refine" or not isinstance(iterations, int):
        raise LightfitError(f"{path}: no lightfit metadata (write it with lightfit export-onnx)")
    if precision not in PRECISIONS:
        raise LightfitError(f"{path}: unknown precision {precision!r} in its metadata")
    session = _session(path, threads, spinning)
    n_lights = session.get_inputs()[3].shape[1]
    if lights != n_lights:
        raise LightfitError(f"{path}: its metadata says {lights} lights, its inputs {n_lights}")
    return RefineModel(session, n_lights, iterations, precision, path)


def _numpy(value: Any) -> np.ndarray:
    if isinstance(value, torch.Tensor):
        value = value.detach().cpu().numpy()
    return np.ascontiguousarray(value, dtype=np.float32)


def run_shading(
    session: onnxruntime.InferenceSession, normals, ambient, directions, radiance, ka: float
) -> np.ndarray:
    """Run a shading.onnx; arguments as :func:`lightfit_torch.model.shade`, ka a float.

    Returns:
        (B, P, 3) float32 probe radiance.
    """
    feeds = {
        "normals": _numpy(normals),
        "ambient": _numpy(ambient),
        "directions": _numpy(directions),
        "radiance": _numpy(radiance),
        "ka": np.array([ka], dtype=np.float32),
    }
    return session.run(["probe_radiance"], feeds)[0]


def run_refine(
    model: RefineModel, targets, normals, ambient, directions, radiance, ka: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Run a refine.onnx; arguments as :func:`lightfit_torch.fit.refine_lights`, ka a float.

    Returns:
        fitted ambient (B, 3), directions (B, N, 3), radiance (B, N, 3) and rel_rmse (B,),
        float32.
    """
    feeds = {
        "targets": _numpy(targets),
        "normals": _numpy(normals),
        "ambient": _numpy(ambient),
        "directions": _numpy(directions),
        "radiance": _numpy(radiance),
        "ka": np.array([ka], dtype=np.float32),
    }
    names = [spec["name"] for spec in _refine_io(model.n_lights)[1]]
    return tuple(model.session.run(names, feeds))


def reference_refine(
    model: RefineModel, targets, normals, ambient, directions, radiance, ka: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """What refine.onnx should give: the torch fitter on the same float32 inputs, in the model's
    precision, with its own (torch.linalg) solver. Returns as :func:`run_refine`."""
    dtype = PRECISIONS[model.precision]
    inputs = [
        torch.as_tensor(_numpy(x)).to(dtype)
        for x in (targets, normals, ambient, directions, radiance, [ka])
    ]
    from lightfit_torch.fit import refine_lights

    with torch.no_grad():
        result = refine_lights(*inputs, iterations=model.iterations)
    return tuple(x.to(torch.float32).numpy() for x in result)


# ---------------------------------------------------------------------------------------------
# Problems


def _random_unit(shape: tuple[int, ...], generator: torch.Generator) -> torch.Tensor:
    vectors = torch.randn(*shape, 3, generator=generator, dtype=torch.float64)
    return (vectors / vectors.norm(dim=-1, keepdim=True)).float()


def _random_light_sets(
    batch: int, n_lights: int, generator: torch.Generator
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Random valid light sets: ambient (B, 3) in [0, 1), directions (B, N, 3) unit, radiance
    (B, N, 3) from 0.05 to 4, tinted."""
    ambient = torch.rand(batch, 3, generator=generator)
    directions = _random_unit((batch, n_lights), generator)
    colour = 0.5 + 0.5 * torch.rand(batch, n_lights, 3, generator=generator)
    intensity = torch.exp(math.log(20.0) * torch.rand(batch, n_lights, 1, generator=generator))
    return ambient, directions, 0.2 * intensity * colour


def _random_rotations(count: int, generator: torch.Generator) -> torch.Tensor:
    """(count, 3, 3) rotation matrices, the first the identity, the others uniformly random."""
    q, r = torch.linalg.qr(torch.randn(count, 3, 3, generator=generator, dtype=torch.float64))
    q = q * torch.sign(torch.diagonal(r, dim1=-2, dim2=-1)).unsqueeze(-2)
    q = q * torch.sign(torch.linalg.det(q)).view(count, 1, 1)
    q[0] = torch.eye(3, dtype=torch.float64)
    return q


def _tilt(directions: torch.Tensor, max_deg: float, generator: torch.Generator) -> torch.Tensor:
    """Tilt unit directions (..., 3) by angles from max_deg / 2 to max_deg, random azimuths."""
    helper = _random_unit(directions.shape[:-1], generator)
    tangent = helper - (helper * directions).sum(-1, keepdim=True) * directions
    tangent = tangent / tangent.norm(dim=-1, keepdim=True)
    fraction = torch.rand(directions.shape[:-1] + (1,), generator=generator)
    angle = torch.deg2rad(max_deg * (0.5 + 0.5 * fraction))
    return torch.cos(angle) * directions + torch.sin(angle) * tangent


def start_lights(
    targets: torch.Tensor, normals: torch.Tensor, n_lights: int, ka: float = 1.0
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The start the parity suite gives both estimators: the fitter's first start.

    That is the first start of :func:`lightfit_torch.fit.initial_lights` (matching pursuit
    from the strongest clamped-cosine lobe of the targets).

    Args:
        targets: (B, P, 3) probe radiances; normals: (P, 3) unit probe normals; n_lights: N.

    Returns:
        ambient (B, 3), directions (B, N, 3) unit, radiance (B, N, 3).
    """
    from lightfit_torch.fit import initial_lights

    ambient, directions, radiance = initial_lights(targets, normals, n_lights, ka, n_starts=1)
    return ambient[:, 0], directions[:, 0], radiance[:, 0]


def _panorama_files(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.suffix.lower() in (".exr", ".hdr"))


def parity_problems(
    normals: torch.Tensor,
    n_lights: int,
    panoramas: str | Path | None = None,
    rotations: int = 16,
    synthetic: int = 128,
    seed: int = 0,
    dense_normals: torch.Tensor | None = None,
) -> dict[str, torch.Tensor]:
    """Probe targets for the fit parity: real panoramas under rotations, and synthetic ones.

    Args:
        normals: (P, 3) unit probe normals.
        n_lights: N of the model under test; synthetic targets hold 1 to 2N lights, so some
            are fitted exactly and some not.
        panoramas: a folder of .exr / .hdr panoramas, or None for none. Each panorama gives
            ``rotations`` problems: its probe radiances (``ibl.probe_radiance``) at the
            normals turned by random rotations, the first the identity, as if the panorama
            were turned about the probe.
        synthetic: number of synthetic problems: ambient (with ``SYNTHETIC_KA``) plus random
            lights through :func:`shade`.
        dense_normals: optional (D, 3) unit normals at which the same problems' dense targets
            are given too (``dense.dense_normals()``, for fit.onnx's judge).

    Returns:
        ``{"real": (R, P, 3), "synthetic": (S, P, 3)}`` float32 targets, and with
        ``dense_normals`` also ``"real_dense"`` (R, D, 3) and ``"synthetic_dense"`` (S, D, 3).
    """
    generator = torch.Generator().manual_seed(seed)
    kinds = {"": normals} if dense_normals is None else {"": normals, "_dense": dense_normals}
    real: dict[str, list[torch.Tensor]] = {kind: [] for kind in kinds}
    if panoramas is not None:
        from lightfit_torch.ibl import probe_radiance
        from lightfit_torch.io import load_panorama

        turns = _random_rotations(rotations, generator)
        for path in _panorama_files(Path(panoramas)):
            pixels = load_panorama(path).unsqueeze(0)
            for kind, at in kinds.items():
                turned = (at.double() @ turns.transpose(-1, -2)).reshape(-1, 3).float()
                targets = probe_radiance(pixels, turned)
                real[kind].append(targets.reshape(rotations, at.shape[0], 3))
    max_lights = 2 * n_lights
    ambient, directions, radiance = _random_light_sets(synthetic, max_lights, generator)
    used = torch.randint(1, max_lights + 1, (synthetic, 1, 1), generator=generator)
    radiance = radiance * (torch.arange(max_lights).view(1, -1, 1) < used)
    problems = {}
    for kind, at in kinds.items():
        problems["real" + kind] = (
            torch.cat(real[kind]) if real[kind] else torch.zeros(0, at.shape[0], 3)
        )
        problems["synthetic" + kind] = shade(at, ambient, directions, radiance, SYNTHETIC_KA)
    return problems


# ---------------------------------------------------------------------------------------------
# The parity suite


def _angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    a, b = a.astype(np.float64), b.astype(np.float64)
    return np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), (a * b).sum(-1)))


def _worst(values: np.ndarray) -> float | None:
    """Largest value, inf if any is NaN or infinite, None if there are none."""
    if values.size == 0:
        return None
    return float(values.max()) if np.isfinite(values).all() else math.inf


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
        :data:`TOLERANCES` says.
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
    direction_deg = _angle_deg(got[1], want[1]).max(axis=1)
    rel_rmse_abs = np.abs(got[3] - want[3])
    limits = (TOLERANCES["radiance_rel"], TOLERANCES["direction_deg"], TOLERANCES["rel_rmse_abs"])
    within = (
        (radiance_rel <= limits[0]) & (direction_deg <= limits[1]) & (rel_rmse_abs <= limits[2])
    )  # NaN compares False: out of tolerance
    excess = np.nan_to_num(got[3] - want[3], nan=np.inf)[~within]
    worst_excess = _worst(excess)
    fraction = float(within.mean())
    passed = fraction >= TOLERANCES["fit_fraction"] and (
        worst_excess is None or worst_excess <= TOLERANCES["rel_rmse_excess"]
    )
    return {
        "problems": int(count),
        "ka": float(ka),
        "within_tolerance": int(within.sum()),
        "fraction_within_tolerance": fraction,
        "max_radiance_rel_diff": _worst(radiance_rel),
        "max_direction_diff_deg": _worst(direction_deg),
        "max_rel_rmse_abs_diff": _worst(rel_rmse_abs),
        "max_rel_rmse_excess_out_of_tolerance": worst_excess,
        "median_rel_rmse": float(np.median(want[3])),
        "passed": bool(passed),
    }


def shading_parity(session: onnxruntime.InferenceSession, seed: int = 0) -> dict[str, Any]:
    """shading.onnx against :func:`shade` (float32) on random valid inputs, every case of
    :data:`SHADING_GRID`.

    Returns:
        ``cases``, the worst ``max |ort - torch| / max |torch|`` and its case, ``passed``.
    """
    generator = torch.Generator().manual_seed(seed)
    worst, worst_case, cases = 0.0, None, 0
    for batch in SHADING_GRID["B"]:
        for n_lights in SHADING_GRID["N"]:
            for points in SHADING_GRID["P"]:
                normals = _random_unit((points,), generator)
                lights = _random_light_sets(batch, n_lights, generator)
                ka = float(torch.rand((), generator=generator))
                want = shade(normals, *lights, ka).numpy().astype(np.float64)
                got = run_shading(session, normals, *lights, ka)
                if got.shape != want.shape:
                    raise LightfitError(
                        f"the shading model gave shape {got.shape} for B={batch}, "
                        f"N={n_lights}, P={points}; expected {want.shape}"
                    )
                error = float(np.abs(got - want).max() / np.abs(want).max())
                error = error if math.isfinite(error) else math.inf
                cases += 1
                if error >= worst:
                    worst, worst_case = error, {"B": batch, "N": n_lights, "P": points}
    return {
        "cases": cases,
        "grid": {axis: list(sizes) for axis, sizes in SHADING_GRID.items()},
        "max_rel_error": worst,
        "worst_case": worst_case,
        "passed": worst <= TOLERANCES["shading_rel"],
    }


def convergence_check(
    model: RefineModel, normals: torch.Tensor, problems: int = 64, seed: int = 1
) -> dict[str, Any]:
    """refine.onnx on exact model targets, started within 10 degrees of the true lights.

    The true lights are random (:func:`_random_light_sets`, ka = 1); the start has the true
    ambient and radiances and each true direction tilted by 5 to 10 degrees.

    Returns:
        ``problems``, the worst and the median ``rel_rmse`` reached, ``passed``.
    """
    generator = torch.Generator().manual_seed(seed)
    ambient, directions, radiance = _random_light_sets(problems, model.n_lights, generator)
    targets = shade(normals, ambient, directions, radiance)
    start = _tilt(directions, CONVERGENCE_START_DEG, generator)
    rel_rmse = run_refine(model, targets, normals, ambient, start, radiance, 1.0)[3]
    worst = _worst(rel_rmse.astype(np.float64))
    return {
        "problems": problems,
        "start_within_deg": CONVERGENCE_START_DEG,
        "max_rel_rmse": worst,
        "median_rel_rmse": float(np.median(rel_rmse)),
        "passed": worst is not None and worst <= TOLERANCES["converged_rel_rmse"],
    }


def _bundled_panoramas() -> Path:
    return Path(__file__).resolve().parents[1] / "examples" / "hdri"


def check_models(
    folder: str | Path,
    panoramas: str | Path | None = None,
    rotations: int = 16,
    synthetic: int = 128,
    threads: int | None = None,
) -> dict[str, Any]:
    """The parity suite of ``lightfit check-onnx``: onnxruntime (CPU) against torch.

    Args:
        folder: holds ``probe.onnx``, ``fit.onnx``, ``refine.onnx`` and ``shading.onnx`` as
            :func:`export_models` writes them.
        panoramas: folder of real panoramas for fit targets; None: the bundled samples
            (``examples/hdri``), or synthetic targets only, with a warning, where the
            installed package has no copy of them.
        rotations, synthetic: problem counts (:func:`parity_problems`).
        threads: onnxruntime intra-op threads (None: its default).

    Returns:
        The JSON-ready report: versions, tolerances, ``probe`` (against
        ``ibl.probe_radiance``), ``fit`` (``parity`` against the torch backend's search,
        ``quality``: the dense-error bar against ``lightfit fit``), ``shading``, ``refine``
        (per kind of target and ``all``), ``convergence`` and ``passed`` (all of them).

    Raises:
        LightfitError: the folder or a model is missing, is not ONNX or has wrong inputs.
    """
    import onnx
    import onnxruntime

    folder = Path(folder)
    if not folder.is_dir():
        raise LightfitError(f"{folder}: no such folder")
    notes = []
    if panoramas is None:
        panoramas = _bundled_panoramas()
        if not panoramas.is_dir() or not _panorama_files(panoramas):
            notes.append(f"no bundled panoramas at {panoramas}: synthetic targets only")
            panoramas = None
    elif not Path(panoramas).is_dir() or not _panorama_files(Path(panoramas)):
        raise LightfitError(f"{panoramas}: not a folder of .exr or .hdr panoramas")
    from lightfit_torch import onnx_fit

    probe = onnx_fit.load_probe(folder / PROBE_FILE, threads)
    estimator = onnx_fit.load_estimator(folder / FIT_FILE, threads)
    shading = load_shading_model(folder / SHADING_FILE, threads)
    fit = load_refine_model(folder / REFINE_FILE, threads)

    files = _panorama_files(Path(panoramas)) if panoramas is not None else []
    normals = probe_normals(PROBE_POINTS)
    problems = parity_problems(
        normals, fit.n_lights, panoramas, rotations, synthetic, dense_normals=dense_normals()
    )
    real = refine_parity(fit, problems["real"], normals, 1.0)
    synthetic_report = refine_parity(fit, problems["synthetic"], normals, SYNTHETIC_KA)
    total = real["problems"] + synthetic_report["problems"]
    within = real.get("within_tolerance", 0) + synthetic_report.get("within_tolerance", 0)
    excess = [
        part["max_rel_rmse_excess_out_of_tolerance"]
        for part in (real, synthetic_report)
        if part.get("max_rel_rmse_excess_out_of_tolerance") is not None
    ]
    fraction = within / total if total else 1.0
    overall = {
        "problems": total,
        "within_tolerance": within,
        "fraction_within_tolerance": fraction,
        "max_rel_rmse_excess_out_of_tolerance": max(excess) if excess else None,
        "passed": fraction >= TOLERANCES["fit_fraction"]
        and all(x <= TOLERANCES["rel_rmse_excess"] for x in excess),
    }
    report: dict[str, Any] = {
        "folder": str(folder),
        "versions": {
            "onnxruntime": onnxruntime.__version__,
            "torch": torch.__version__,
            "onnx": onnx.__version__,
        },
        "execution_provider": "CPUExecutionProvider",
        "tolerances": dict(TOLERANCES, radiance_floor=RADIANCE_FLOOR),
        "refine_model": {
            "lights": fit.n_lights,
            "iterations": fit.iterations,
            "precision": fit.precision,
            "probe_normals": PROBE_POINTS,
        },
        "fit_model": {
            key: estimator.description[key] for key in ("lights", "ka", "effort", "stages")
        },
        "probe": onnx_fit.probe_parity(probe, files),
        "fit": {
            "parity": onnx_fit.estimator_parity(
                estimator,
                torch.cat((problems["real"], problems["synthetic"])),
                torch.cat((problems["real_dense"], problems["synthetic_dense"])),
            ),
            "quality": onnx_fit.estimator_quality(estimator, files, rotations)
            if files
            else {"passed": False, "reason": "no panoramas"},
        },
        "shading": shading_parity(shading),
        "refine": {"real": real, "synthetic": synthetic_report, "all": overall},
        "convergence": convergence_check(fit, normals),
    }
    if notes:
        report["notes"] = notes
    parts = (
        report["probe"], report["fit"]["parity"], report["fit"]["quality"], report["shading"],
        overall, report["convergence"],
    )  # fmt: skip
    report["passed"] = all(part["passed"] for part in parts)
    return _json_safe(report)


def _json_safe(value: Any) -> Any:
    """The report with NaN and infinities written as strings: JSON has no numbers for them."""
    if isinstance(value, dict):
        return {key: _json_safe(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(item) for item in value]
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    return value
