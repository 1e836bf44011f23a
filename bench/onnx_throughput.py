"""Throughput of fit.onnx in onnxruntime against the PyTorch fitter on the same targets.

Targets: B probe radiances (P = 320) of the bundled panoramas under random rotations and
exposures (``_targets.rotated_targets``, seeded). Both estimators start from the same start
(the fitter's first, ``onnx_export.start_lights``) and run the same number of iterations:
fit.onnx in onnxruntime (CPU execution provider), and ``refine_lights`` in torch, in float32
(the package's default) and in float64 (fit.onnx's arithmetic). Both on ``--threads``
threads; the best of ``--repeats`` timed runs is kept, after a warm-up.

    python bench/onnx_throughput.py [--model FOLDER] [--batch 1024] [--threads 2]

Without ``--model``, fit.onnx (N = 4, 20 iterations) is exported to a temporary folder first.
Prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import onnxruntime
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _targets  # noqa: E402
from _timing import best_seconds  # noqa: E402

from lightfit_torch.fit import fit_lights, refine_lights  # noqa: E402
from lightfit_torch.onnx_export import (  # noqa: E402
    DEFAULT_ITERATIONS,
    DEFAULT_LIGHTS,
    REFINE_FILE,
    export_refine,
    load_refine_model,
    run_refine,
    start_lights,
)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", help="folder holding a fit.onnx (default: export one)")
    parser.add_argument("--batch", type=int, default=1024)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--ka", type=float, default=1.0)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    with tempfile.TemporaryDirectory() as scratch:
        if args.model is None:
            start = time.perf_counter()
            path = export_refine(Path(scratch) / REFINE_FILE, DEFAULT_LIGHTS, DEFAULT_ITERATIONS)
            export_seconds = time.perf_counter() - start
        else:
            path, export_seconds = Path(args.model) / REFINE_FILE, None
        model = load_refine_model(path, threads=args.threads, spinning=True)

    targets, normals = _targets.rotated_targets(args.batch)
    start_time = time.perf_counter()
    start = start_lights(targets, normals, model.n_lights, args.ka)
    start_seconds = time.perf_counter() - start_time
    ka = torch.tensor([args.ka])

    outputs = {}

    def onnx_run() -> None:
        outputs["onnx"] = run_refine(model, targets, normals, *start, args.ka)

    def torch_run(dtype: torch.dtype) -> None:
        inputs = [x.to(dtype) for x in (targets, normals, *start, ka)]
        with torch.no_grad():
            result = refine_lights(*inputs, iterations=model.iterations)
        outputs[str(dtype)] = result.rel_rmse.double().numpy()

    def full_fit_run() -> None:
        outputs["fit_lights"] = fit_lights(targets, normals, model.n_lights, args.ka).rel_rmse

    onnx_seconds = best_seconds(onnx_run, args.repeats)
    full_fit_seconds = best_seconds(full_fit_run, 1)
    torch32_seconds = best_seconds(lambda: torch_run(torch.float32), args.repeats)
    torch64_seconds = best_seconds(lambda: torch_run(torch.float64), args.repeats)

    onnx_rel_rmse = outputs["onnx"][3].astype(np.float64)
    rate = args.batch / onnx_seconds
    torch_rate = args.batch / torch32_seconds
    report = {
        "benchmark": "onnx_throughput",
        "batch": args.batch,
        "lights": model.n_lights,
        "probe_points": int(normals.shape[0]),
        "iterations": model.iterations,
        "onnx_precision": model.precision,
        "threads": args.threads,
        "onnxruntime": onnxruntime.__version__,
        "torch": torch.__version__,
        "execution_provider": "CPUExecutionProvider",
        "onnx_panoramas_per_second": rate,
        "torch_float32_panoramas_per_second": torch_rate,
        "torch_float64_panoramas_per_second": args.batch / torch64_seconds,
        "onnx_over_torch_float32": rate / torch_rate,
        "onnx_at_least_a_quarter_of_torch": bool(rate >= 0.25 * torch_rate),
        # The whole PyTorch estimator (multi-start fit_lights, its own starts and stopping
        # rule), for scale: fit.onnx runs one start for a fixed number of iterations.
        "torch_fit_lights_panoramas_per_second": args.batch / full_fit_seconds,
        "onnx_over_torch_fit_lights": rate * full_fit_seconds / args.batch,
        "median_rel_rmse_torch_fit_lights": float(outputs["fit_lights"].median()),
        "start_seconds": start_seconds,
        "export_seconds": export_seconds,
        "median_rel_rmse_onnx": float(np.median(onnx_rel_rmse)),
        "median_rel_rmse_torch_float32": float(np.median(outputs[str(torch.float32)])),
        "max_abs_rel_rmse_diff_onnx_vs_torch_float64": float(
            np.abs(onnx_rel_rmse - outputs[str(torch.float64)]).max()
        ),
    }
    print(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
