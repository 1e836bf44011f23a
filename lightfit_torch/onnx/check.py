"""All four models at once: :func:`export_models` and :func:`check_models`, the work of
``lightfit export-onnx`` and ``lightfit check-onnx``.

:func:`check_models` is the parity suite: onnxruntime (CPU execution provider) against torch,
each model by its own module's check (``probe``, ``fit``, ``shading``, ``polish``), the
report JSON-ready and ``passed`` only where every part passed.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import torch

from lightfit_torch.dense import dense_normals
from lightfit_torch.errors import LightfitError, UsageError
from lightfit_torch.frames import probe_normals
from lightfit_torch.io import writable_folder
from lightfit_torch.onnx.common import (
    DEFAULT_LIGHTS,
    DEFAULT_OPSET,
    FIT_FILE,
    PROBE_FILE,
    PROBE_POINTS,
    REFINE_FILE,
    SHADING_FILE,
    SYNTHETIC_KA,
    TOLERANCES,
    bundled_panoramas,
    check_opset,
    panorama_files,
    parity_problems,
)
from lightfit_torch.onnx.fit import (
    estimator_parity,
    estimator_quality,
    export_estimator,
    load_estimator,
    record_quality,
)
from lightfit_torch.onnx.polish import (
    DEFAULT_ITERATIONS,
    DEFAULT_PRECISION,
    RADIANCE_FLOOR,
    convergence_check,
    export_refine,
    load_refine_model,
    refine_parity,
)
from lightfit_torch.onnx.probe import export_probe, load_probe, probe_parity
from lightfit_torch.onnx.shading import export_shading, load_shading_model, shading_parity

__all__ = ["check_models", "export_models", "json_safe"]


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
    (``fit.record_quality``); 0: not measured, and fit.json says nothing of it.

    Returns:
        The eight paths written.

    Raises:
        UsageError: a bad ``ka``.
        LightfitError: an unsupported ``opset``, or ``folder`` cannot be written (said before
            any work).
    """
    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise LightfitError(f"{folder}: exists and is not a folder")
    opset = check_opset(opset)
    if isinstance(ka, bool) or not math.isfinite(float(ka)) or float(ka) < 0:
        raise UsageError(f"--ka: expected a finite number >= 0, got {ka}")
    writable_folder(folder)
    samples = []
    if quality_rotations:
        bundled = bundled_panoramas()
        samples = panorama_files(bundled) if bundled.is_dir() else []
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
        panoramas = bundled_panoramas()
        if not panoramas.is_dir() or not panorama_files(panoramas):
            notes.append(f"no bundled panoramas at {panoramas}: synthetic targets only")
            panoramas = None
    elif not Path(panoramas).is_dir() or not panorama_files(Path(panoramas)):
        raise LightfitError(f"{panoramas}: not a folder of .exr or .hdr panoramas")
    probe = load_probe(folder / PROBE_FILE, threads)
    estimator = load_estimator(folder / FIT_FILE, threads)
    shading = load_shading_model(folder / SHADING_FILE, threads)
    fit = load_refine_model(folder / REFINE_FILE, threads)

    files = panorama_files(Path(panoramas)) if panoramas is not None else []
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
        "probe": probe_parity(probe, files),
        "fit": {
            "parity": estimator_parity(
                estimator,
                torch.cat((problems["real"], problems["synthetic"])),
                torch.cat((problems["real_dense"], problems["synthetic_dense"])),
            ),
            "quality": estimator_quality(estimator, files, rotations)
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
    return json_safe(report)


def json_safe(value: Any) -> Any:
    """The report with NaN and infinities written as strings: JSON has no numbers for them."""
    if isinstance(value, dict):
        return {key: json_safe(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(item) for item in value]
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    return value
