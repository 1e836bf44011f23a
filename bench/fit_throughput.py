"""Throughput of the batched fit against scipy.optimize.least_squares one problem at a time.

Targets: probe radiances (P = 320) of the bundled panoramas under random rotations and
exposures (seeded). The torch fit runs on ``--threads`` threads; scipy runs with one BLAS
thread and its rate is multiplied by the core count (as if one scipy process ran on every
core). scipy solves a subset of the same problems from three kinds of start: the paper's
(radiances 0.5 x the mean target, directions spread evenly), lightfit's own first start, and
the best of 8 (the paper's and 7 random ones: what scipy needs to reach lightfit's error).
Both rates are the best of ``--repeats`` timed passes. Errors are rel_rmse on the probe
points; medians are over the same subset.

    python bench/fit_throughput.py [--lights 4] [--batches 1024] [--scipy-problems 32]

``LIGHTFIT_NATIVE=0`` measures the torch solver instead of the compiled kernel (the report's
"solver" says which ran). Prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

import torch
from threadpoolctl import threadpool_limits

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _reference  # noqa: E402
import _targets  # noqa: E402

from lightfit_torch import native  # noqa: E402
from lightfit_torch.fit import fit_lights, initial_lights, rel_rmse  # noqa: E402
from lightfit_torch.model import shade  # noqa: E402


def scipy_run(targets, normals, n_lights, ka, start_kind, repeats=1):
    """scipy's rate (problems per second, the best of ``repeats`` passes) and its errors."""
    rates = []
    for _ in range(repeats):
        rate, errors = _scipy_pass(targets, normals, n_lights, ka, start_kind)
        rates.append(rate)
    return max(rates), errors


def _scipy_pass(targets, normals, n_lights, ka, start_kind):
    errors, start = [], time.perf_counter()
    t64, n64 = targets.double(), normals.double()
    with threadpool_limits(1):
        for b in range(targets.shape[0]):
            if start_kind == "paper":
                x0s = _reference.starts(t64[b].numpy(), n_lights, 1)
            elif start_kind == "best_of_8":
                x0s = _reference.starts(t64[b].numpy(), n_lights, 8, seed=b)
            else:
                a, d, s = initial_lights(targets[b : b + 1], normals, n_lights, ka, 1)
                x0s = [
                    _reference.pack(
                        a[0, 0].double().numpy(), d[0, 0].double().numpy(), s[0, 0].double().numpy()
                    )
                ]
            best = float("inf")
            for x0 in x0s:
                x, _ = _reference.solve(t64[b].numpy(), n64.numpy(), x0, n_lights, ka)
                lights = [torch.from_numpy(v) for v in _reference.unpack(x, n_lights)]
                best = min(best, float(rel_rmse(shade(n64, *lights, ka), t64[b])))
            errors.append(best)
    seconds = time.perf_counter() - start
    return targets.shape[0] / seconds, errors


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--lights", default="4", help="comma-separated light counts")
    parser.add_argument("--batches", default="1024", help="comma-separated batch sizes")
    parser.add_argument("--ka", type=float, default=1.0)
    parser.add_argument(
        "--threads", type=int, default=2, help="torch threads = cores counted for scipy"
    )
    parser.add_argument("--scipy-problems", type=int, default=32)
    parser.add_argument(
        "--repeats", type=int, default=3, help="timed runs of each solver (the best is kept)"
    )
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    light_counts = [int(x) for x in args.lights.split(",")]
    batches = [int(x) for x in args.batches.split(",")]
    all_targets, normals = _targets.rotated_targets(max(batches))

    results = []
    for n_lights in light_counts:
        fit_lights(all_targets[:8], normals, n_lights, args.ka)  # warm-up
        subset = all_targets[: args.scipy_problems]
        scipy = {}
        for kind in ("paper", "lightfit_start", "best_of_8"):
            rate, errors = scipy_run(subset, normals, n_lights, args.ka, kind, args.repeats)
            scipy[kind] = {
                "panoramas_per_second_one_core": rate,
                "panoramas_per_second_all_cores": rate * args.threads,
                "median_rel_rmse": statistics.median(errors),
            }
        for batch in batches:
            targets = all_targets[:batch]
            best = float("inf")
            for _ in range(args.repeats):
                start = time.perf_counter()
                fit = fit_lights(targets, normals, n_lights, args.ka)
                best = min(best, time.perf_counter() - start)
            rate = batch / best
            sub = fit.rel_rmse[: args.scipy_problems]
            row = {
                "lights": n_lights,
                "batch": batch,
                "torch_panoramas_per_second": rate,
                "torch_seconds": best,
                "torch_median_rel_rmse": float(fit.rel_rmse.median()),
                "torch_median_rel_rmse_on_scipy_subset": float(sub.median()),
                "torch_mean_iterations": float(fit.iterations.double().mean()),
                "scipy": scipy,
            }
            for kind, s in scipy.items():
                row[f"speedup_vs_scipy_{kind}"] = rate / s["panoramas_per_second_all_cores"]
                row[f"error_equal_or_better_than_scipy_{kind}"] = bool(
                    float(sub.median()) <= s["median_rel_rmse"] * (1 + 1e-6)
                )
            results.append(row)
            print(
                f"N={n_lights} B={batch}: torch {rate:.0f}/s, scipy(paper) "
                f"{scipy['paper']['panoramas_per_second_all_cores']:.1f}/s, scipy(lightfit start) "
                f"{scipy['lightfit_start']['panoramas_per_second_all_cores']:.1f}/s",
                file=sys.stderr,
            )
    report = {
        "benchmark": "fit_throughput",
        "threads": args.threads,
        "cpu_count": os.cpu_count(),
        "torch": torch.__version__,
        # The compiled kernel, or the torch solver (LIGHTFIT_NATIVE=0, or no C compiler).
        "solver": "native" if native.available() else "torch",
        "probe_points": int(normals.shape[0]),
        "scipy_problems": args.scipy_problems,
        "results": results,
    }
    print(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
