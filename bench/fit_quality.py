"""Fit quality against scipy.optimize.least_squares from 8 starts, on real panoramas.

For every panorama and N in (1, 2, 4, 8): lightfit's fit (on its own probe, ``--faces``,
default ``fit.FITTING_FACES``) and the best of 8 scipy fits of the same model (probe
targets on ``--scipy-faces``, default 1280, same ka) are both scored by rel_rmse on a dense,
even set of normals (a Fibonacci lattice) against the exact pixel-level IBL of the panorama.
The bar (per N and over all): lightfit at most 5 % above scipy's best on at least 97 % of
the (panorama, N) pairs, and a median ratio of at most 1.00 (``MEDIAN_BAR``); a table per N
goes to stderr. lightfit gets the dense targets ``lightfit fit`` gives its fits (the true
IBL at the icosphere's 2562 vertices, which choose between its refined starts); the scoring
set is another (a Fibonacci lattice), with the exact pixel-level IBL.
scipy's best is its run with the lowest value of its own objective; the ratio to the
lowest dense score over all 8 of its runs (a selection scipy cannot make, as it never sees
the dense set) is reported as well.

    python bench/fit_quality.py [PATH ...] [--lights 1,2,4,8] [--ka 1.0] [--dense 2562]
        [--faces 1280] [--scipy-faces 1280] [--rotations K]

PATHs default to examples/hdri. ``--rotations K`` also scores every panorama under K random
rotations (seeded), views of the scene that no default was tuned on. Prints one JSON object
on stdout, a table on stderr.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _reference  # noqa: E402
from _targets import random_rotations  # noqa: E402

from lightfit_torch.dense import dense_normals  # noqa: E402
from lightfit_torch.fit import fit_lights, rel_rmse  # noqa: E402
from lightfit_torch.frames import fibonacci_sphere, probe_normals  # noqa: E402
from lightfit_torch.ibl import probe_radiance, probe_radiance_exact  # noqa: E402
from lightfit_torch.io import find_panoramas, load_panorama  # noqa: E402
from lightfit_torch.limits import FITTING_FACES  # noqa: E402
from lightfit_torch.model import shade  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
# "A median ratio of at most 1.00", at the bar's own precision: two solvers that reach the
# same optimum from float32 targets differ by ~1e-7, which a strict 1.00 would count a miss.
MEDIAN_BAR = 1.0005


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("paths", nargs="*", default=[str(ROOT / "examples" / "hdri")])
    parser.add_argument("--lights", default="1,2,4,8")
    parser.add_argument("--ka", type=float, default=1.0)
    parser.add_argument("--dense", type=int, default=2562, help="normals of the scoring set")
    parser.add_argument("--scipy-starts", type=int, default=8)
    parser.add_argument(
        "--faces", type=int, default=FITTING_FACES, help="probe faces lightfit fits on"
    )
    parser.add_argument("--scipy-faces", type=int, default=1280, help="probe faces scipy fits on")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument(
        "--rotations", type=int, default=0,
        help="also score each panorama under this many random rotations (unseen views)",
    )  # fmt: skip
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    light_counts = [int(x) for x in args.lights.split(",")]

    files = [path for path, error in find_panoramas(args.paths) if error is None]
    normals, scipy_normals = probe_normals(args.faces), probe_normals(args.scipy_faces)
    dense = fibonacci_sphere(args.dense, dtype=torch.float64)
    rows = []
    generator = torch.Generator().manual_seed(args.seed)
    rotations = torch.cat(
        (torch.eye(3, dtype=torch.float64)[None], random_rotations(args.rotations, generator))
    )
    cases = [(path, r) for path in files for r in range(len(rotations))]
    for path, turn in cases:
        pixels = load_panorama(path)
        # The environment turned by rotation R is seen by a normal n as the original at R^T n.
        rotation = rotations[turn]
        targets = probe_radiance(pixels[None], normals @ rotation.float())  # (1, P, 3)
        scipy_targets = probe_radiance(pixels[None], scipy_normals @ rotation.float())
        # What lightfit fit passes its fits (pipeline.Prepared.dense_targets): the true IBL at
        # the icosphere's dense normals, not at this bench's Fibonacci scoring set.
        judge_targets = probe_radiance(pixels[None], dense_normals() @ rotation.float())
        exact_dense = probe_radiance_exact(pixels[None].double(), dense @ rotation)[0]
        for n_lights in light_counts:
            start = time.perf_counter()
            fit = fit_lights(targets, normals, n_lights, args.ka, dense_targets=judge_targets)
            ours_seconds = time.perf_counter() - start
            ours = float(
                rel_rmse(
                    shade(dense, fit.ambient[0].double(), fit.directions[0].double(),
                          fit.radiance[0].double(), args.ka),
                    exact_dense,
                )
            )  # fmt: skip
            runs, start = [], time.perf_counter()
            t_np, n_np = scipy_targets[0].double().numpy(), scipy_normals.double().numpy()
            for x0 in _reference.starts(t_np, n_lights, args.scipy_starts):
                x, _ = _reference.solve(t_np, n_np, x0, n_lights, args.ka)
                lights = [torch.from_numpy(v) for v in _reference.unpack(x, n_lights)]
                objective = float(
                    rel_rmse(shade(scipy_normals.double(), *lights, args.ka),
                             scipy_targets[0].double())
                )  # fmt: skip
                score = float(rel_rmse(shade(dense, *lights, args.ka), exact_dense))
                runs.append((objective, score))
            scipy_seconds = time.perf_counter() - start
            # scipy's best run is the one with the lowest value of its own objective (the
            # probe points it fitted); the lowest dense score over its runs is reported too.
            by_objective = min(runs)[1]
            lowest_dense = min(score for _, score in runs)
            rows.append(
                {
                    "file": Path(path).name,
                    "rotation": turn,
                    "lights": n_lights,
                    "lightfit_rel_rmse": ours,
                    "lightfit_probe_rel_rmse": float(fit.rel_rmse[0]),
                    "scipy_best_rel_rmse": by_objective,
                    "scipy_best_probe_rel_rmse": min(runs)[0],
                    "scipy_lowest_dense_rel_rmse": lowest_dense,
                    "ratio": ours / by_objective if by_objective > 0 else 1.0,
                    "ratio_to_lowest_dense": ours / lowest_dense if lowest_dense > 0 else 1.0,
                    "lightfit_seconds": ours_seconds,
                    "scipy_seconds": scipy_seconds,
                }
            )
            r = rows[-1]
            print(
                f"{r['file']:<20} rot {r['rotation']} N={n_lights:<2} lightfit {ours:.5f}"
                f"  scipy best {by_objective:.5f} (lowest {lowest_dense:.5f})"
                f"  ratio {r['ratio']:.4f} ({r['ratio_to_lowest_dense']:.4f})",
                file=sys.stderr,
            )

    def summary(key: str, n_lights: int | None = None) -> dict:
        ratios = [r[key] for r in rows if n_lights is None or r["lights"] == n_lights]
        within = sum(x <= 1.05 for x in ratios) / max(len(ratios), 1)
        median = statistics.median(ratios) if ratios else float("nan")
        return {
            "pairs": len(ratios),
            "fraction_within_5_percent": within,
            "median_ratio": median,
            "worst_ratio": max(ratios) if ratios else float("nan"),
            "passes": bool(within >= 0.97 and median <= MEDIAN_BAR),
        }

    print(f"{'N':>3} {'pairs':>5} {'within 5 %':>10} {'median':>7} {'worst':>7}", file=sys.stderr)
    for n_lights in [*light_counts, None]:
        row = summary("ratio", n_lights)
        print(
            f"{'all' if n_lights is None else n_lights:>3} {row['pairs']:>5} "
            f"{row['fraction_within_5_percent']:>10.3f} {row['median_ratio']:>7.4f} "
            f"{row['worst_ratio']:>7.4f}",
            file=sys.stderr,
        )

    report = {
        "benchmark": "fit_quality",
        "panoramas": len(files),
        "rotations_per_panorama": args.rotations,
        "light_counts": light_counts,
        "ka": args.ka,
        "dense_normals": args.dense,
        "scipy_starts": args.scipy_starts,
        "lightfit_probe_faces": args.faces,
        "scipy_probe_faces": args.scipy_faces,
        "against_scipy_best_by_objective": summary("ratio"),
        "by_lights": {str(n): summary("ratio", n) for n in light_counts},
        "against_scipy_lowest_dense_score": summary("ratio_to_lowest_dense"),
        "rows": rows,
    }
    print(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
