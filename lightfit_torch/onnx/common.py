"""What the four ONNX models share: file names, opsets, the exporter, descriptions, sessions,
the checks of a loaded model's inputs and outputs, and the random inputs of the parity checks.

Every model is one of the very torch functions the package runs, traced by the
TorchScript-based exporter (``dynamo=False``): it needs nothing beyond ``onnx`` (the dynamo
exporter needs ``onnxscript``, and took 44 s for a fitter of two iterations where this one
takes 15 s for twenty), and unrolls the fixed loops of the fitters and of the Cholesky solves
into a flat graph of elementwise operators and MatMuls. Tracing records what runs, so the
traced code must not write in place through views (the tracer loses such writes); each
``export_*`` runs its model once against torch and refuses one that disagrees.

Each model has a JSON description of the same stem beside it (inputs, outputs, frame, units,
budgets), also stored in the model's metadata under the key ``lightfit``.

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
from importlib import metadata as importlib_metadata
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from lightfit_torch.errors import LightfitError
from lightfit_torch.ibl import probe_radiance
from lightfit_torch.io import load_panorama
from lightfit_torch.limits import FITTING_FACES
from lightfit_torch.model import shade

if TYPE_CHECKING:
    import onnx
    import onnxruntime

__all__ = [
    "DEFAULT_LIGHTS",
    "DEFAULT_OPSET",
    "DENSE_NORMALS",
    "FIT_FILE",
    "FORMAT_VERSION",
    "FRAME",
    "MAX_EXPORT_LIGHTS",
    "MODEL_EQUATION",
    "PROBE_FILE",
    "PROBE_POINTS",
    "REFINE_FILE",
    "SHADING_FILE",
    "SUPPORTED_OPSETS",
    "SYNTHETIC_KA",
    "TOLERANCES",
    "UNITS",
    "angle_deg",
    "as_float32",
    "bundled_panoramas",
    "check_opset",
    "check_io",
    "check_values",
    "dims",
    "export_model",
    "header",
    "load_checked_model",
    "panorama_files",
    "parity_problems",
    "random_light_sets",
    "random_rotations",
    "random_unit",
    "refuse_model",
    "relative_diff",
    "save_described",
    "open_session",
    "spec",
    "versions",
    "worst",
]

SHADING_FILE = "shading.onnx"
REFINE_FILE = "refine.onnx"
FIT_FILE = "fit.onnx"
PROBE_FILE = "probe.onnx"
# Opset 17 (2022): run by onnxruntime since 1.11, onnxruntime-web and -mobile included.
DEFAULT_OPSET = 17
SUPPORTED_OPSETS = range(13, 21)
# Light count of fit.onnx and refine.onnx.
DEFAULT_LIGHTS = 4
# The most lights an export takes: refine.onnx unrolls its Cholesky solve over 3 + 5N unknowns,
# a graph that grows as N^3. Not the fit's limit (lightfit_torch.limits.MAX_LIGHTS).
MAX_EXPORT_LIGHTS = 10
FORMAT_VERSION = 1
# The probe the models take: that of `lightfit fit` (limits.FITTING_FACES).
PROBE_POINTS = FITTING_FACES
# The dense normals of probe.onnx's second output and of fit.onnx's judge.
DENSE_NORMALS = "lightfit_torch.dense.dense_normals()"

# Parity tolerances of shading.onnx and refine.onnx, onnxruntime against torch (see
# export/README.md); fit.onnx's are ``fit.PARITY``.
TOLERANCES = {
    # shading, float32: max |ort - torch| <= shading_rel * max |torch|
    "shading_rel": 1e-5,
    # refine, per problem: radiances (ambient included) relative, directions in degrees,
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
# Synthetic parity targets are made and fitted with this ambient coefficient (the real ones
# with 1), so that ka is seen to flow through the graph.
SYNTHETIC_KA = 0.5

_ONNX_FLOAT = 1  # onnx.TensorProto.FLOAT; onnx and onnxruntime are imported where used

FRAME = (
    "right-handed world frame, +Y up; the centre column of an equirectangular panorama "
    "(u = 0.5) looks towards -Z and u = 0.75 towards +X; directions are unit vectors "
    "pointing from the surface towards the light"
)
UNITS = (
    "linear RGB radiance in the units of the panorama's pixel values (no gamma, no tone "
    "mapping); a light of radiance S facing a normal head-on shades it S; a uniform "
    "environment of radiance c gives c as ambient with ka = 1"
)
# The shading model, as shading.onnx computes it and refine.onnx fits it.
MODEL_EQUATION = (
    "probe_radiance[b, p] = ka * ambient[b] + sum_k radiance[b, k] * "
    "max(0, dot(normals[p], directions[b, k]))  (METHOD.md, eqs. 4-6)"
)


# ---------------------------------------------------------------------------------------------
# The contract: inputs, outputs and the JSON description


def spec(name: str, shape: tuple[int | str, ...], description: str) -> dict[str, Any]:
    """One float32 input or output of a description: its name, shape (named dynamic axes as
    strings) and meaning."""
    return {"name": name, "dtype": "float32", "shape": list(shape), "description": description}


def versions() -> dict[str, str]:
    """The versions of lightfit_torch, torch and onnx that export a model."""
    import onnx

    try:
        lightfit = importlib_metadata.version("lightfit-torch")
    except importlib_metadata.PackageNotFoundError:
        lightfit = "unknown"
    return {"lightfit_torch": lightfit, "torch": torch.__version__, "onnx": onnx.__version__}


def header(kind: str, model: str, opset: int) -> dict[str, Any]:
    """The first entries of every description: format, model file, kind, opset, versions,
    frame and units."""
    return {
        "format": "lightfit-onnx",
        "format_version": FORMAT_VERSION,
        "model": model,
        "kind": kind,
        "opset": int(opset),
        "exported_with": versions(),
        "frame": FRAME,
        "units": UNITS,
    }


def check_opset(opset: int) -> int:
    """``opset`` as an int.

    Raises:
        LightfitError: an opset outside :data:`SUPPORTED_OPSETS`.
    """
    if int(opset) not in SUPPORTED_OPSETS:
        raise LightfitError(
            f"expected an opset from {SUPPORTED_OPSETS.start} to {SUPPORTED_OPSETS.stop - 1}, "
            f"got {opset}"
        )
    return int(opset)


# ---------------------------------------------------------------------------------------------
# Export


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
        for value, value_spec in zip(values, specs, strict=True):
            value_dims = value.type.tensor_type.shape.dim
            del value_dims[:]
            for size in value_spec["shape"]:
                if isinstance(size, str):
                    value_dims.add().dim_param = size
                else:
                    value_dims.add().dim_value = size


def export_model(
    module: torch.nn.Module,
    example: tuple[torch.Tensor, ...],
    path: Path,
    description: dict[str, Any],
) -> Path:
    """Trace ``module`` on ``example`` into the ONNX file ``path``, its inputs, outputs and
    dynamic axes named as ``description`` says, and the description beside it and in its
    metadata (:func:`save_described`). Returns ``path``."""
    import onnx

    names_in = [value["name"] for value in description["inputs"]]
    names_out = [value["name"] for value in description["outputs"]]
    dynamic_axes = {
        value["name"]: {i: size for i, size in enumerate(value["shape"]) if isinstance(size, str)}
        for value in description["inputs"] + description["outputs"]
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
    model.doc_string = description["equation"]
    model.producer_name = "lightfit_torch"
    save_described(model, path, description)
    return path


def save_described(model: onnx.ModelProto, path: Path, description: dict[str, Any]) -> None:
    """Write ``description`` into the model's metadata (key ``lightfit``), save the model at
    ``path`` and the description beside it (``<stem>.json``)."""
    import onnx

    del model.metadata_props[:]
    entry = model.metadata_props.add()
    entry.key, entry.value = "lightfit", json.dumps(description, sort_keys=True)
    onnx.checker.check_model(model)
    onnx.save(model, str(path))
    path.with_suffix(".json").write_text(json.dumps(description, indent=2) + "\n")


def refuse_model(path: Path, agree: bool, what: str) -> None:
    """Delete a just exported model and its JSON, and raise, unless it ``agree``s with torch.

    Raises:
        LightfitError: ``agree`` is false.
    """
    if not agree:
        path.unlink()
        path.with_suffix(".json").unlink()
        raise LightfitError(
            f"{path}: the exported {what} disagrees with torch on its example; no model written"
        )


# ---------------------------------------------------------------------------------------------
# Loading, with the inputs and outputs checked


def _one_line(error: BaseException) -> str:
    text = " ".join(str(error).split())
    return text if len(text) <= 200 else text[:197] + "..."


def open_session(
    path: Path, threads: int | None, spinning: bool = False
) -> onnxruntime.InferenceSession:
    """An onnxruntime session (CPU execution provider) of the model at ``path``.

    Args:
        threads: onnxruntime intra-op threads (None: its own choice).
        spinning: let idle threads spin between operators (fastest when onnxruntime has the
            cores to itself, as in a benchmark; off by default so torch beside keeps them).

    Raises:
        LightfitError: onnxruntime cannot load it.
    """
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


def dims(value: onnx.ValueInfoProto) -> list[int | str]:
    """The declared shape of a graph input or output: sizes, names of dynamic axes, or "?"."""
    return [
        d.dim_value if d.HasField("dim_value") else (d.dim_param or "?")
        for d in value.type.tensor_type.shape.dim
    ]


def check_values(path: Path, what: str, values: Any, expected: list[dict[str, Any]]) -> None:
    """Check a graph's inputs or outputs (``what``: "input" or "output") against the specs of
    a description: names in order, float32, fixed sizes (named axes take any size).

    Raises:
        LightfitError: the first difference, in one line.
    """
    names = [value.name for value in values]
    wanted = [value_spec["name"] for value_spec in expected]
    if names != wanted:
        raise LightfitError(
            f"{path}: expected {what}s ({', '.join(wanted)}), got ({', '.join(names)})"
        )
    for value, value_spec in zip(values, expected, strict=True):
        if value.type.tensor_type.elem_type != _ONNX_FLOAT:
            raise LightfitError(f"{path}: expected {what} {value_spec['name']} to be float32")
        got, shape = dims(value), value_spec["shape"]
        if len(got) != len(shape) or any(
            not isinstance(want, str) and size != want
            for size, want in zip(got, shape, strict=True)
        ):
            raise LightfitError(
                f"{path}: expected {what} {value_spec['name']} of shape "
                f"({', '.join(map(str, shape))}), got ({', '.join(map(str, got))})"
            )


def load_checked_model(
    path: Path, kind: str | None = None
) -> tuple[onnx.ModelProto, dict[str, Any]]:
    """An ONNX file loaded (its weights not needed) and its lightfit metadata ({} if none).

    Args:
        kind: the model it must be, by its metadata's ``kind`` (``probe``, ``fit``); None:
            any.

    Raises:
        LightfitError: missing file, not ONNX, metadata that is not JSON, another kind.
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
    if kind is not None and description.get("kind") != kind:
        raise LightfitError(f"{path}: not a lightfit {kind} model (its metadata says otherwise)")
    return model, description


def check_io(
    path: Path, model: onnx.ModelProto, inputs: list[dict[str, Any]], outputs: list[dict[str, Any]]
) -> None:
    """The model's graph inputs and outputs checked against their specs (:func:`check_values`)."""
    check_values(path, "input", model.graph.input, inputs)
    check_values(path, "output", model.graph.output, outputs)


def as_float32(value: Any) -> np.ndarray:
    """A tensor, array or list as a contiguous float32 array, an onnxruntime feed."""
    if isinstance(value, torch.Tensor):
        value = value.detach().cpu().numpy()
    return np.ascontiguousarray(value, dtype=np.float32)


# ---------------------------------------------------------------------------------------------
# Random inputs and problems of the checks


def random_unit(shape: tuple[int, ...], generator: torch.Generator) -> torch.Tensor:
    """(*shape, 3) float32 unit vectors, uniform on the sphere."""
    vectors = torch.randn(*shape, 3, generator=generator, dtype=torch.float64)
    return (vectors / vectors.norm(dim=-1, keepdim=True)).float()


def random_light_sets(
    batch: int, n_lights: int, generator: torch.Generator
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Random valid light sets: ambient (B, 3) in [0, 1), directions (B, N, 3) unit, radiance
    (B, N, 3) from 0.05 to 4, tinted; float32."""
    ambient = torch.rand(batch, 3, generator=generator)
    directions = random_unit((batch, n_lights), generator)
    colour = 0.5 + 0.5 * torch.rand(batch, n_lights, 3, generator=generator)
    intensity = torch.exp(math.log(20.0) * torch.rand(batch, n_lights, 1, generator=generator))
    return ambient, directions, 0.2 * intensity * colour


def random_rotations(count: int, generator: torch.Generator) -> torch.Tensor:
    """(count, 3, 3) float64 rotation matrices, the first the identity, the others uniformly
    random."""
    q, r = torch.linalg.qr(torch.randn(count, 3, 3, generator=generator, dtype=torch.float64))
    q = q * torch.sign(torch.diagonal(r, dim1=-2, dim2=-1)).unsqueeze(-2)
    q = q * torch.sign(torch.linalg.det(q)).view(count, 1, 1)
    q[0] = torch.eye(3, dtype=torch.float64)
    return q


def panorama_files(folder: Path) -> list[Path]:
    """The .exr and .hdr files of a folder, sorted."""
    return sorted(p for p in folder.iterdir() if p.suffix.lower() in (".exr", ".hdr"))


def bundled_panoramas() -> Path:
    """The folder of the sample panoramas (``examples/hdri`` of a source checkout; it may be
    missing from an installed package)."""
    return Path(__file__).resolve().parents[2] / "examples" / "hdri"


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
        turns = random_rotations(rotations, generator)
        for path in panorama_files(Path(panoramas)):
            pixels = load_panorama(path).unsqueeze(0)
            for kind, at in kinds.items():
                turned = (at.double() @ turns.transpose(-1, -2)).reshape(-1, 3).float()
                targets = probe_radiance(pixels, turned)
                real[kind].append(targets.reshape(rotations, at.shape[0], 3))
    max_lights = 2 * n_lights
    ambient, directions, radiance = random_light_sets(synthetic, max_lights, generator)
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
# Comparisons


def angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(...) angles in degrees between unit vectors a and b (..., 3), in float64."""
    a, b = a.astype(np.float64), b.astype(np.float64)
    return np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), (a * b).sum(-1)))


def worst(values: np.ndarray) -> float | None:
    """Largest value, inf if any is NaN or infinite, None if there are none."""
    if values.size == 0:
        return None
    return float(values.max()) if np.isfinite(values).all() else math.inf


def relative_diff(got: np.ndarray, want: np.ndarray) -> float:
    """Largest elementwise |got - want| / |want| (inf where the shapes differ or got is not
    finite)."""
    got, want = got.astype(np.float64), want.astype(np.float64)
    if got.shape != want.shape or not np.isfinite(got).all():
        return math.inf
    scale = np.maximum(np.abs(want), np.finfo(np.float32).tiny)
    return float((np.abs(got - want) / scale).max())
