"""The cost of ``--lights auto``: ``count.fit_light_count`` against the same count done by
fitting every N from scratch, and against one fit at the N it chose.

B probe targets of the sample panoramas under random rotations and exposures (seeded), with
their dense targets. Three ways to the same answer, timed in the same run:

- ``auto``: ``fit_light_count`` (each N + 1 warm-started from N's lights);
- ``scratch``: N = 1, 2, ... with ``fit_lights`` from its own starts, each panorama leaving
  the batch once its dense error meets the target (what a user without ``auto`` would do);
- ``chosen``: one ``fit_lights`` at the N ``auto`` chose for each panorama (grouped by N),
  the cost of knowing N beforehand.

    python bench/auto_lights.py [--batch 64] [--max-error 0.02] [--max-lights 16]

Prints one JSON object: seconds, lights chosen, and the dense errors of each way.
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
from _targets import SAMPLES, random_rotations  # noqa: E402

from lightfit_torch.count import ambient_only, fit_light_count  # noqa: E402
from lightfit_torch.dense import dense_normals, dense_rel_rmse  # noqa: E402
from lightfit_torch.fit import fit_lights  # noqa: E402
from lightfit_torch.frames import probe_normals  # noqa: E402
from lightfit_torch.ibl import probe_radiance  # noqa: E402
from lightfit_torch.io import find_panoramas, load_panorama  # noqa: E402


def rotated_with_dense(count: int, seed: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Probe targets (B, 320, 3), dense targets (B, D, 3) and the probe normals."""
    generator = torch.Generator().manual_seed(seed)
    files = [path for path, error in find_panoramas([str(SAMPLES)]) if error is None]
    panoramas = [load_panorama(path) for path in files]
    normals, dense = probe_normals(320), dense_normals()
    rotations = random_rotations(count, generator).float()
    exposure = torch.exp2(4.0 * torch.rand(count, generator=generator) - 2.0)
    targets, dense_targets = [], []
    for i in range(count):
        pixels = panoramas[i % len(panoramas)][None]
        targets.append(probe_radiance(pixels, normals @ rotations[i])[0] * exposure[i])
        dense_targets.append(probe_radiance(pixels, dense @ rotations[i])[0] * exposure[i])
    return torch.stack(targets), torch.stack(dense_targets), normals


def scratch_count(targets, normals, dense_targets, max_error, max_lights, ka):
    """The count by independent fits of N = 1, 2, ...: (lights chosen, dense error) lists."""
    batch = targets.shape[0]
    none = targets.new_zeros(batch, 0, 3)
    error = dense_rel_rmse(dense_targets, ambient_only(targets, ka), none, none, ka)
    chosen, errors = [0] * batch, error.tolist()
    active = torch.nonzero(error > max_error).flatten()
    for n_lights in range(1, max_lights + 1):
        if active.numel() == 0:
            break
        fit = fit_lights(targets[active], normals, n_lights, ka)
        error = dense_rel_rmse(dense_targets[active], fit.ambient, fit.directions, fit.radiance, ka)
        for index, value in zip(active.tolist(), error.tolist(), strict=True):
            chosen[index], errors[index] = n_lights, value
        active = active[error > max_error]
    return chosen, errors


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--max-error", type=float, default=0.02)
    parser.add_argument("--max-lights", type=int, default=16)
    parser.add_argument("--ka", type=float, default=1.0)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    # One thread for the probe step of every rotated set of normals (each builds its own
    # operator, small operations that two threads on a busy machine only slow down).
    torch.set_num_threads(1)
    targets, dense_targets, normals = rotated_with_dense(args.batch, args.seed)
    torch.set_num_threads(args.threads)
    fit_lights(targets[:2], normals, 2, args.ka)  # the kernel built and loaded, not timed

    start = time.perf_counter()
    counted = fit_light_count(
        targets, normals, dense_targets, args.max_error, args.max_lights, args.ka
    )
    auto_seconds = time.perf_counter() - start
    auto_lights = [c.n_lights for c in counted]
    auto_errors = [c.rel_rmse_dense for c in counted]

    start = time.perf_counter()
    scratch_lights, scratch_errors = scratch_count(
        targets, normals, dense_targets, args.max_error, args.max_lights, args.ka
    )
    scratch_seconds = time.perf_counter() - start

    start = time.perf_counter()
    chosen_errors = list(auto_errors)
    for n_lights in sorted(set(auto_lights) - {0}):
        rows = torch.tensor([i for i, n in enumerate(auto_lights) if n == n_lights])
        fit = fit_lights(targets[rows], normals, n_lights, args.ka)
        error = dense_rel_rmse(
            dense_targets[rows], fit.ambient, fit.directions, fit.radiance, args.ka
        )
        for index, value in zip(rows.tolist(), error.tolist(), strict=True):
            chosen_errors[index] = value
    chosen_seconds = time.perf_counter() - start

    def errors(values: list[float]) -> dict:
        return {"median": statistics.median(values), "max": max(values)}

    report = {
        "benchmark": "auto_lights",
        "batch": args.batch,
        "max_error": args.max_error,
        "max_lights": args.max_lights,
        "threads": args.threads,
        "seconds": {"auto": auto_seconds, "scratch": scratch_seconds, "chosen": chosen_seconds},
        "auto_over_scratch": auto_seconds / scratch_seconds,
        "auto_over_chosen": auto_seconds / chosen_seconds if chosen_seconds > 0 else None,
        "lights": {
            "auto_mean": statistics.mean(auto_lights),
            "scratch_mean": statistics.mean(scratch_lights),
            "auto_fewer": sum(a < s for a, s in zip(auto_lights, scratch_lights, strict=True)),
            "auto_more": sum(a > s for a, s in zip(auto_lights, scratch_lights, strict=True)),
            "auto_histogram": {n: auto_lights.count(n) for n in sorted(set(auto_lights))},
        },
        "met": {"auto": sum(c.met for c in counted), "of": len(counted)},
        "dense_error": {
            "auto": errors(auto_errors),
            "scratch": errors(scratch_errors),
            "chosen_from_scratch": errors(chosen_errors),
        },
    }
    print(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
