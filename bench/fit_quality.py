"""Fit quality against scipy.optimize.least_squares from 8 starts, on real panoramas.

For every panorama and N in (1, 2, 4, 8): lightfit's fit and the best of 8 scipy fits of the
same model (same 320 probe targets, same ka) are both scored by rel_rmse on a dense, even set
of normals (a Fibonacci lattice) against the exact pixel-level IBL of the panorama.
The bar: lightfit at most 5 % above scipy's best on at least 9 panoramas in 10, and at most
2 % above it in the median.

    python bench/fit_quality.py [PATH ...] [--lights 1,2,4,8] [--ka 1.0] [--dense 2562]

PATHs default to examples/hdri. Prints one JSON object on stdout, a table on stderr.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _reference  # noqa: E402

from lightfit_torch.fit import fit_lights, rel_rmse  # noqa: E402
from lightfit_torch.frames import fibonacci_sphere, probe_normals  # noqa: E402
from lightfit_torch.ibl import probe_radiance, probe_radiance_exact  # noqa: E402
from lightfit_torch.io import find_panoramas, load_panorama  # noqa: E402
from lightfit_torch.model import shade  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("paths", nargs="*", default=[str(ROOT / "examples" / "hdri")])
    parser.add_argument("--lights", default="1,2,4,8")
    parser.add_argument("--ka", type=float, default=1.0)
    parser.add_argument("--dense", type=int, default=2562, help="normals of the scoring set")
    parser.add_argument("--scipy-starts", type=int, default=8)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    light_counts = [int(x) for x in args.lights.split(",")]

    files = [path for path, error in find_panoramas(args.paths) if error is None]
    normals = probe_normals(320)
    dense = fibonacci_sphere(args.dense, dtype=torch.float64)
    rows = []
    for path in files:
        pixels = load_panorama(path)
        targets = probe_radiance(pixels[None], normals)  # (1, P, 3)
        exact_dense = probe_radiance_exact(pixels[None].double(), dense)[0]
        for n_lights in light_counts:
            start = time.perf_counter()
            fit = fit_lights(targets, normals, n_lights, args.ka)
            ours_seconds = time.perf_counter() - start
            ours = float(
                rel_rmse(
                    shade(dense, fit.ambient[0].double(), fit.directions[0].double(),
                          fit.radiance[0].double(), args.ka),
                    exact_dense,
                )
            )  # fmt: skip
            best, start = float("inf"), time.perf_counter()
            t_np, n_np = targets[0].double().numpy(), normals.double().numpy()
            for x0 in _reference.starts(t_np, n_lights, args.scipy_starts):
                x, _ = _reference.solve(t_np, n_np, x0, n_lights, args.ka)
                ambient, directions, radiance = (torch.from_numpy(v) for v in _reference.unpack(x, n_lights))
                score = float(rel_rmse(shade(dense, ambient, directions, radiance, args.ka), exact_dense))
                best = min(best, score)
            scipy_seconds = time.perf_counter() - start
            rows.append(
                {
                    "file": Path(path).name,
                    "lights": n_lights,
                    "lightfit_rel_rmse": ours,
                    "scipy_best_rel_rmse": best,
                    "ratio": ours / best if best > 0 else 1.0,
                    "lightfit_seconds": ours_seconds,
                    "scipy_seconds": scipy_seconds,
                }
            )
            r = rows[-1]
            print(
                f"{r['file']:<24} N={n_lights:<2} lightfit {ours:.5f}  scipy best {best:.5f}"
                f"  ratio {r['ratio']:.4f}",
                file=sys.stderr,
            )
    ratios = [r["ratio"] for r in rows]
    within_5 = sum(x <= 1.05 for x in ratios) / max(len(ratios), 1)
    median = statistics.median(ratios) if ratios else float("nan")
    report = {
        "benchmark": "fit_quality",
        "panoramas": len(files),
        "light_counts": light_counts,
        "ka": args.ka,
        "dense_normals": args.dense,
        "scipy_starts": args.scipy_starts,
        "fraction_within_5_percent": within_5,
        "median_ratio": median,
        "worst_ratio": max(ratios) if ratios else float("nan"),
        "passes": bool(within_5 >= 0.9 and median <= 1.02),
        "rows": rows,
    }
    print(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
