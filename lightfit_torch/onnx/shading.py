"""shading.onnx: :func:`lightfit_torch.model.shade` traced, with B, N and P dynamic, and its
parity check in onnxruntime.

Convention:
    Normals and directions are unit vectors in the world frame (+Y up), directions pointing
    towards the lights; radiances are linear RGB in the units of the panorama's pixels.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from lightfit_torch.errors import LightfitError
from lightfit_torch.frames import probe_normals
from lightfit_torch.model import shade
from lightfit_torch.onnx.common import (
    DEFAULT_OPSET,
    MODEL_EQUATION,
    SHADING_FILE,
    TOLERANCES,
    as_float32,
    check_io,
    check_opset,
    export_model,
    header,
    load_checked_model,
    open_session,
    random_light_sets,
    random_unit,
    spec,
)

if TYPE_CHECKING:
    import onnxruntime

__all__ = [
    "SHADING_GRID",
    "describe_shading",
    "export_shading",
    "load_shading_model",
    "run_shading",
    "shading_parity",
]

SHADING_GRID = {"B": (1, 7, 64), "N": (1, 4, 10), "P": (20, 320, 1280)}


def _shading_io() -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    inputs = [
        spec("normals", ("P", 3), "unit surface normals"),
        spec("ambient", ("B", 3), "ambient RGB radiance"),
        spec("directions", ("B", "N", 3), "unit vectors towards the lights"),
        spec("radiance", ("B", "N", 3), "RGB radiance of each light"),
        spec("ka", (1,), "ambient reflection coefficient"),
    ]
    outputs = [spec("probe_radiance", ("B", "P", 3), "RGB radiance of a white Lambertian surface")]
    return inputs, outputs


def describe_shading(opset: int) -> dict[str, Any]:
    """The JSON description of shading.onnx: inputs and outputs (name, dtype, shape with named
    dynamic axes, meaning), frame, units, equation, opset and versions."""
    inputs, outputs = _shading_io()
    return dict(
        header("shading", SHADING_FILE, opset),
        equation=MODEL_EQUATION,
        inputs=inputs,
        outputs=outputs,
        dynamic_axes={"B": "light sets", "N": "lights per set", "P": "surface normals"},
    )


class _Shading(torch.nn.Module):
    def forward(self, normals, ambient, directions, radiance, ka):
        return shade(normals, ambient, directions, radiance, ka)


def export_shading(path: str | Path, opset: int = DEFAULT_OPSET) -> Path:
    """Export :func:`lightfit_torch.model.shade` to ONNX, with ``<stem>.json`` beside it.

    Inputs float32 ``normals`` (P, 3), ``ambient`` (B, 3), ``directions`` (B, N, 3) unit,
    ``radiance`` (B, N, 3), ``ka`` (1,); output ``probe_radiance`` (B, P, 3). B, N and P are
    dynamic axes.

    Returns:
        The path of the ONNX file.
    """
    opset = check_opset(opset)
    generator = torch.Generator().manual_seed(0)
    lights = random_light_sets(2, 3, generator)
    example = (probe_normals(80), *lights, torch.ones(1))
    return export_model(_Shading().eval(), example, Path(path), describe_shading(opset))


def load_shading_model(
    path: str | Path, threads: int | None = None
) -> onnxruntime.InferenceSession:
    """An onnxruntime session (CPU) of a shading.onnx whose inputs and outputs are checked.

    Raises:
        LightfitError: missing file, not ONNX, wrong inputs or outputs.
    """
    path = Path(path)
    model, _ = load_checked_model(path)
    expected_in, expected_out = _shading_io()
    check_io(path, model, expected_in, expected_out)
    return open_session(path, threads)


def run_shading(
    session: onnxruntime.InferenceSession, normals, ambient, directions, radiance, ka: float
) -> np.ndarray:
    """Run a shading.onnx; arguments as :func:`lightfit_torch.model.shade`, ka a float.

    Returns:
        (B, P, 3) float32 probe radiance.
    """
    feeds = {
        "normals": as_float32(normals),
        "ambient": as_float32(ambient),
        "directions": as_float32(directions),
        "radiance": as_float32(radiance),
        "ka": np.array([ka], dtype=np.float32),
    }
    return session.run(["probe_radiance"], feeds)[0]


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
                normals = random_unit((points,), generator)
                lights = random_light_sets(batch, n_lights, generator)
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
