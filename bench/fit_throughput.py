"""Throughput of the batched fit against scipy.optimize.least_squares one problem at a time.

Targets: probe radiances (P = ``--faces``, default the product's ``fit.FITTING_FACES``) of
the bundled panoramas under random rotations and
exposures (seeded). The torch fit runs on ``--threads`` threads; scipy runs with one BLAS
thread and its rate is multiplied by the core count (as if one scipy process ran on every
core). scipy solves a subset of the same problems from three kinds of start: the paper's
(radiances 0.5 x the mean target, directions spread evenly), lightfit's own first start, and
the best of 8 (the paper's and 7 random ones: what scipy needs to reach lightfit's error).
Both rates are the best of ``--repeats`` timed passes, scipy's and the fit's taken in turn
(so that a drift of the machine's speed during the run falls on both). Errors are rel_rmse
on the probe points; medians are over the same subset. Every backend of ``fit_lights`` is
timed on the same problems in the same run (``--backends``; ``native`` is skipped where the
kernel cannot be built), and their records are compared: the largest relative difference of
the rel_rmse and the share of panoramas whose lights agree within 1e-4 relative.

    python bench/fit_throughput.py [--lights 4] [--batches 1024] [--scipy-problems 32]
        [--backends native,torch]

Prints one JSON object.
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
from lightfit_torch.frames import luminance  # noqa: E402
from lightfit_torch.limits import FITTING_FACES  # noqa: E402
from lightfit_torch.model import shade  # noqa: E402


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


def _agreement(first, second) -> dict:
    """How far two fits of the same panoramas are apart: the rel_rmse's largest relative
    difference, the radiances' and directions' differences (lights matched brightest first),
    and the share of panoramas whose ambient, radiances and directions all agree within 1e-4
    relative (directions: 1e-4 rad)."""
    a, b = first.rel_rmse.double(), second.rel_rmse.double()
    rel = ((a - b).abs() / torch.maximum(a, b).clamp_min(1e-12)).max()
    order_a, order_b = _order(first), _order(second)
    ambient = _relative_difference(first.ambient.double(), second.ambient.double())
    radiance = _relative_difference(_take(first.radiance, order_a), _take(second.radiance, order_b))
    d_a, d_b = _take(first.directions, order_a), _take(second.directions, order_b)
    # atan2 of sine and cosine, not acos: float32 unit vectors are unit to ~6e-8 only, which
    # acos turns into 3e-4 rad between a direction and itself.
    angle = torch.atan2(torch.linalg.cross(d_a, d_b).norm(dim=-1), (d_a * d_b).sum(-1))
    angle = angle.amax(1)  # (B,) radians
    same = (ambient <= 1e-4) & (radiance <= 1e-4) & (angle <= 1e-4)
    return {
        "max_relative_rel_rmse_difference": float(rel),
        "median_relative_radiance_difference": float(radiance.median()),
        "max_relative_radiance_difference": float(radiance.max()),
        "median_direction_difference_deg": float(angle.rad2deg().median()),
        "max_direction_difference_deg": float(angle.rad2deg().max()),
        "share_of_records_within_1e-4": float(same.double().mean()),
        "share_with_lower_rel_rmse_second": float((b < a).double().mean()),
    }


def _relative_difference(x, y):
    """(B,) largest difference of each panorama's values over the larger of their largest."""
    scale = torch.maximum(x.abs(), y.abs()).flatten(1).amax(1).clamp_min(1e-12)
    return (x - y).abs().flatten(1).amax(1) / scale


def _order(fit):
    return luminance(fit.radiance.double()).argsort(dim=1, descending=True)


def _take(x, order):
    return torch.gather(x.double(), 1, order.unsqueeze(-1).expand(-1, -1, 3))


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
        "--faces", type=int, default=FITTING_FACES, help="probe faces (both solvers fit on them)"
    )
    parser.add_argument(
        "--repeats", type=int, default=3, help="timed runs of each solver (the best is kept)"
    )
    parser.add_argument("--backends", default="native,torch", help="comma-separated backends")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    light_counts = [int(x) for x in args.lights.split(",")]
    batches = [int(x) for x in args.batches.split(",")]
    all_targets, normals = _targets.rotated_targets(max(batches), n_faces=args.faces)

    results = []
    kinds = ("paper", "lightfit_start", "best_of_8")
    for n_lights in light_counts:
        subset = all_targets[: args.scipy_problems]
        backends = [b for b in args.backends.split(",") if b != "native" or native.available()]
        for backend in backends:  # warm-up
            fit_lights(all_targets[:8], normals, n_lights, args.ka, backend=backend)
        # The passes alternate, scipy's and then each fit's, and each rate is the best of its
        # passes: a change of the machine's speed during the run (a shared VM's moved scipy's
        # rate by 30 % between runs) falls on both sides of a ratio alike.
        scipy_rates = {kind: [] for kind in kinds}
        scipy_errors, seconds, fits = {}, {}, {}
        for _ in range(args.repeats):
            for kind in kinds:
                rate, scipy_errors[kind] = _scipy_pass(subset, normals, n_lights, args.ka, kind)
                scipy_rates[kind].append(rate)
            for batch in batches:
                for backend in backends:
                    start = time.perf_counter()
                    fit = fit_lights(all_targets[:batch], normals, n_lights, args.ka,
                                     backend=backend)  # fmt: skip
                    elapsed = time.perf_counter() - start
                    seconds[batch, backend] = min(seconds.get((batch, backend), elapsed), elapsed)
                    fits[batch, backend] = fit
        scipy = {
            kind: {
                "panoramas_per_second_one_core": max(scipy_rates[kind]),
                "panoramas_per_second_all_cores": max(scipy_rates[kind]) * args.threads,
                "median_rel_rmse": statistics.median(scipy_errors[kind]),
            }
            for kind in kinds
        }
        for batch in batches:
            row = {"lights": n_lights, "batch": batch, "scipy": scipy, "backends": {}}
            for backend in backends:
                fit, best = fits[batch, backend], seconds[batch, backend]
                rate = batch / best
                sub = fit.rel_rmse[: args.scipy_problems]
                entry = {
                    "panoramas_per_second": rate,
                    "seconds": best,
                    "median_rel_rmse": float(fit.rel_rmse.median()),
                    "median_rel_rmse_on_scipy_subset": float(sub.median()),
                    "mean_iterations": float(fit.iterations.double().mean()),
                }
                for kind, s in scipy.items():
                    entry[f"speedup_vs_scipy_{kind}"] = rate / s["panoramas_per_second_all_cores"]
                    entry[f"error_equal_or_better_than_scipy_{kind}"] = bool(
                        float(sub.median()) <= s["median_rel_rmse"] * (1 + 1e-6)
                    )
                row["backends"][backend] = entry
                print(
                    f"N={n_lights} B={batch} {backend}: {rate:.0f}/s, "
                    f"{entry['speedup_vs_scipy_lightfit_start']:.1f}x scipy (lightfit start)",
                    file=sys.stderr,
                )
            if len(backends) > 1:
                row["agreement"] = _agreement(*(fits[batch, b] for b in backends))
            results.append(row)
    report = {
        "benchmark": "fit_throughput",
        "threads": args.threads,
        "cpu_count": os.cpu_count(),
        "torch": torch.__version__,
        "native_available": native.available(),
        "probe_points": int(normals.shape[0]),
        "scipy_problems": args.scipy_problems,
        "results": results,
    }
    print(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
