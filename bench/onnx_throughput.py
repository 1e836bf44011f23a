"""Throughput of fit.onnx and probe.onnx in onnxruntime against the package, in the same run.

Estimator: B probe radiances (P = 1280, the models' probe) of the bundled panoramas under
random rotations and exposures and their dense targets
(``_targets.rotated_targets_with_dense``, seeded), fitted by fit.onnx (lightfit's search at
``search_effort(N)``'s budgets, judged by the dense targets) in onnxruntime (CPU execution
provider), and by ``fit_lights`` with the same dense targets and the torch backend, in float32
(the package's default dtype) and in float64 (fit.onnx's arithmetic), and with the compiled
kernel (``native``) for scale. Probe step: probe.onnx (both its outputs) on one bundled
1024 x 512 panorama against ``ibl.probe_radiance`` at the probe and the dense normals (its
operators cached, as in a run over many files). Everything on
``--threads`` threads; the best of ``--repeats`` timed runs after a warm-up.

    python bench/onnx_throughput.py [--model FOLDER] [--batch 1024] [--threads 2]

Without ``--model``, probe.onnx and fit.onnx (N = 4) are exported to a temporary folder first.
Prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from functools import partial
from pathlib import Path

import numpy as np
import onnxruntime
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _targets  # noqa: E402
from _timing import best_seconds  # noqa: E402

from lightfit_torch.dense import dense_normals  # noqa: E402
from lightfit_torch.fit import fit_lights  # noqa: E402
from lightfit_torch.ibl import probe_radiance  # noqa: E402
from lightfit_torch.io import load_panorama  # noqa: E402
from lightfit_torch.onnx.common import (  # noqa: E402
    DEFAULT_LIGHTS,
    FIT_FILE,
    PROBE_FILE,
    PROBE_POINTS,
)
from lightfit_torch.onnx.fit import export_estimator, load_estimator, run_estimator  # noqa: E402
from lightfit_torch.onnx.probe import export_probe, load_probe, run_probe  # noqa: E402


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", help="folder holding probe.onnx and fit.onnx (default: export)")
    parser.add_argument("--batch", type=int, default=1024)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)

    with tempfile.TemporaryDirectory() as scratch:
        folder, export_seconds = Path(args.model or scratch), None
        if args.model is None:
            start = time.perf_counter()
            export_probe(folder / PROBE_FILE, 17)
            export_estimator(folder / FIT_FILE, DEFAULT_LIGHTS, 1.0, 17)
            export_seconds = time.perf_counter() - start
        model = load_estimator(folder / FIT_FILE, threads=args.threads, spinning=True)
        probe = load_probe(folder / PROBE_FILE, threads=args.threads)

    targets, dense_targets, normals = _targets.rotated_targets_with_dense(args.batch, PROBE_POINTS)
    ka = float(model.description["ka"])
    outputs = {}

    def onnx_run() -> None:
        outputs["onnx"] = run_estimator(model, targets, dense_targets).rel_rmse.astype(np.float64)

    def package_run(name: str, dtype: torch.dtype, backend: str) -> None:
        fit = fit_lights(
            targets.to(dtype), normals.to(dtype), model.n_lights, ka, backend=backend,
            dense_targets=dense_targets.to(dtype),
        )  # fmt: skip
        outputs[name] = fit.rel_rmse.double().numpy()

    seconds = {"onnx": best_seconds(onnx_run, args.repeats)}
    for name, dtype, backend in (
        ("torch_float32", torch.float32, "torch"),
        ("torch_float64", torch.float64, "torch"),
        ("native", torch.float32, "native"),
    ):
        seconds[name] = best_seconds(partial(package_run, name, dtype, backend), args.repeats)
    rates = {name: args.batch / value for name, value in seconds.items()}

    pixels = load_panorama(sorted(_targets.SAMPLES.glob("*.exr"))[0])
    probe_seconds = best_seconds(lambda: run_probe(probe, pixels), 5)
    package_probe_seconds = best_seconds(
        lambda: [probe_radiance(pixels[None], at) for at in (normals, dense_normals())], 5
    )
    report = {
        "benchmark": "onnx_throughput",
        "batch": args.batch,
        "lights": model.n_lights,
        "probe_points": int(normals.shape[0]),
        "effort": model.description["effort"],
        "threads": args.threads,
        "onnxruntime": onnxruntime.__version__,
        "torch": torch.__version__,
        "execution_provider": "CPUExecutionProvider",
        "panoramas_per_second": rates,
        "onnx_over_torch_float32": rates["onnx"] / rates["torch_float32"],
        "onnx_over_torch_float64": rates["onnx"] / rates["torch_float64"],
        "onnx_over_native": rates["onnx"] / rates["native"],
        "onnx_at_least_half_of_torch_float32": bool(rates["onnx"] >= 0.5 * rates["torch_float32"]),
        "median_rel_rmse": {name: float(np.median(value)) for name, value in outputs.items()},
        "probe_panorama": f"{pixels.shape[1]} x {pixels.shape[0]}",
        "probe_onnx_seconds": probe_seconds,
        "probe_radiance_seconds": package_probe_seconds,
        "probe_onnx_over_package_rate": package_probe_seconds / probe_seconds,
        "export_seconds": export_seconds,
    }
    print(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
