"""Time per driver step of the compiled kernel against the number of probe points.

A step's time is a fixed part (the small solves, the tiles' lane sums, the step's
bookkeeping, independent of P) plus a part per point (the rows and their Gram products).
At N = 5-8 the search screens on 120 points, narrows on 240 and 480 and refines on 1280,
so the fixed part weighs most where most steps are taken. This script runs the same
problems (greedy starts of rotated sample panoramas) for ``--steps`` steps each with the
stopping tolerance at zero, on even subsets of the 1280-point probe, one thread, and prints
the best of ``--rounds`` passes per P as JSON.

    python bench/step_cost.py [--lights 8] [--points 16,120,320,1280] [--panoramas 32]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _targets  # noqa: E402

from lightfit_torch import native  # noqa: E402
from lightfit_torch.limits import FITTING_FACES  # noqa: E402
from lightfit_torch.solver.backends import run_lm  # noqa: E402
from lightfit_torch.solver.starts import screening_points, start_directions  # noqa: E402


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--lights", type=int, default=8)
    parser.add_argument("--points", default="16,120,320,1280", help="comma-separated P")
    parser.add_argument("--panoramas", type=int, default=32)
    parser.add_argument("--starts", type=int, default=8, help="greedy starts per panorama")
    parser.add_argument("--steps", type=int, default=10)
    parser.add_argument("--rounds", type=int, default=7, help="passes per P (the best is kept)")
    args = parser.parse_args()
    if not native.available():
        print(json.dumps({"benchmark": "step_cost", "error": native.unavailable_reason()}))
        return 1
    torch.set_num_threads(1)
    targets, normals = _targets.rotated_targets(args.panoramas, n_faces=FITTING_FACES)
    targets, normals = targets.double(), normals.double()
    ka = torch.ones(1, dtype=torch.float64)
    coarse = screening_points(normals, 120)
    starts = start_directions(
        targets[:, coarse], normals[coarse], args.lights, ka, args.starts, compiled=True
    )
    count = starts.shape[0] * starts.shape[1]
    directions = starts.reshape(count, args.lights, 3).double()
    which = torch.arange(starts.shape[0]).repeat_interleave(starts.shape[1])
    rows = []
    for points in (int(p) for p in args.points.split(",")):
        subset = screening_points(normals, points)
        part_normals, part_targets = normals[subset].contiguous(), targets[:, subset].contiguous()
        best, steps = float("inf"), 0
        for _ in range(args.rounds):
            start = time.perf_counter()
            solved = run_lm(
                "native", part_normals, part_targets, which, directions.clone(),
                torch.zeros(count, args.lights, 0, dtype=torch.float64),
                torch.full((count,), 1e-3, dtype=torch.float64),
                torch.zeros(count, dtype=torch.int64), 1.0, args.steps, 0.0,
            )  # fmt: skip
            seconds = time.perf_counter() - start
            steps = int(solved.iterations.sum())
            best = min(best, seconds / max(steps, 1))
        rows.append({"points": points, "steps": steps, "microseconds_per_step": 1e6 * best})
    print(json.dumps({
        "benchmark": "step_cost", "lights": args.lights, "threads": 1,
        "torch": torch.__version__, "results": rows,
    }, indent=1))  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
