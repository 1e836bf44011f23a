"""What ``torch.compile`` gives the torch backend: its linearization, eager against compiled.

The torch backend's hot spot is ``projection.Projected.linearize`` (the lobes and their
``torch.func.jvp`` slopes, one Gram product, the non-negative linear solve and Kaufman's
matrix). This script compiles it with ``torch.compile`` (Inductor, which needs a C++ compiler
on the CPU), with dynamic shapes since the driver's working batch shrinks as problems finish,
and times one linearization per problem and a whole ``fit_lights(backend="torch")`` both ways,
in the same run, after the compile (whose time is reported apart). Inductor's cache goes to a
fresh private directory, never a shared one. Both dynamic shapes and static ones (one
graph per batch size: the linearization alone) are tried; a refusal is reported, not raised.

    python bench/torch_compile.py [--lights 4] [--batch 1024] [--threads 2]

Prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ["TORCHINDUCTOR_CACHE_DIR"] = tempfile.mkdtemp(prefix="lightfit-inductor-")

import torch  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _targets  # noqa: E402
from _timing import best_seconds  # noqa: E402

from lightfit_torch.fit import fit_lights  # noqa: E402
from lightfit_torch.solver.varpro import Projected  # noqa: E402


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--lights", type=int, default=4)
    parser.add_argument("--batch", type=int, default=1024)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    targets, normals = _targets.rotated_targets(args.batch)
    n = args.lights
    generator = torch.Generator().manual_seed(0)
    directions = torch.nn.functional.normalize(
        torch.randn(4 * args.batch, n, 3, generator=generator), dim=-1
    )
    problems = Projected.of(targets.repeat(4, 1, 1), normals, 1.0, 1e-6)
    point = (directions, directions.new_zeros(4 * args.batch, n, 0), None)

    eager = Projected.linearize
    report = {"benchmark": "torch_compile", "threads": args.threads, "lights": n,
              "batch": args.batch, "torch": torch.__version__}  # fmt: skip
    report["eager_linearize_us_per_problem"] = (
        best_seconds(lambda: eager(problems, point), args.repeats) / (4 * args.batch) * 1e6
    )
    report["eager_fit_panoramas_per_second"] = args.batch / best_seconds(
        lambda: fit_lights(targets, normals, n, backend="torch"), args.repeats
    )
    for dynamic in (True, False):
        key = "dynamic" if dynamic else "static"
        try:
            torch._dynamo.reset()
            compiled = torch.compile(eager, dynamic=dynamic)
            start = time.perf_counter()
            compiled(problems, point)
            report[f"{key}_compile_seconds"] = time.perf_counter() - start
            seconds = best_seconds(lambda c=compiled: c(problems, point), args.repeats)
            report[f"{key}_compiled_linearize_us_per_problem"] = seconds / (4 * args.batch) * 1e6
            if not dynamic:
                continue  # a static graph recompiles for every working-batch size of a fit
            Projected.linearize = compiled
            start = time.perf_counter()
            fit_lights(targets[:8], normals, n, backend="torch")
            report["dynamic_compile_seconds_whole_fit_warmup"] = time.perf_counter() - start
            report["dynamic_compiled_fit_panoramas_per_second"] = args.batch / best_seconds(
                lambda: fit_lights(targets, normals, n, backend="torch"), args.repeats
            )
        except Exception as error:  # Inductor refused: say so, in the JSON
            report[f"{key}_compile_error"] = (
                f"{type(error).__name__}: " + (str(error).strip().splitlines() or [""])[0]
            )
        finally:
            Projected.linearize = eager
    print(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
