"""End-to-end throughput of ``lightfit fit DIR`` against decoding alone, and its peak memory.

Builds two directories of 1024 x 512 EXRs (copies of the bundled samples), runs the command on
each and takes the marginal rate (files per second between the two sizes, so start-up cancels
out). The reference is the marginal rate at which the same number of processes (one per core,
one torch thread each, as the command's readers) only decode the same files
(``io.load_panorama``: pixels read and validated, nothing computed from them). Peak resident
memory is that of the command's whole process tree (itself, its reader processes, their
forkserver), sampled from /proc (``_memory.py``).

    python bench/library_throughput.py [--small 64] [--large 512] [--repeats 3]
        [--lights 4 | --lights 'auto --max-error 0.02']

Each of the four timings is the median of ``--repeats`` runs, taken in turns (fit small, fit
large, decode small, decode large, again), so a machine shared with other work disturbs the
two rates alike; the command's start-up varies by a second or so from run to run, which the
median of each size absorbs better than its best (rates from the best runs are printed too).

Prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import sys
import tempfile
import time
from multiprocessing import Pool
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _memory import run_measured  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
SAMPLES = sorted((ROOT / "examples" / "hdri").glob("*.exr"))


def _library(folder: Path, count: int) -> list[Path]:
    folder.mkdir(parents=True)
    files = []
    for i in range(count):
        files.append(folder / f"{i:05d}_{SAMPLES[i % len(SAMPLES)].name}")
        shutil.copyfile(SAMPLES[i % len(SAMPLES)], files[-1])
    return files


def _decode(path: Path) -> tuple[int, ...]:
    from lightfit_torch.io import load_panorama

    return tuple(load_panorama(path).shape)


def _one_thread() -> None:
    # As in the command's reader processes: the processes already fill the cores.
    import torch

    torch.set_num_threads(1)


def _decode_seconds(files: list[Path], processes: int) -> float:
    with Pool(processes, initializer=_one_thread) as pool:
        pool.map(_decode, files[:processes])  # warm the workers' imports
        start = time.perf_counter()
        pool.map(_decode, files, chunksize=1)
        return time.perf_counter() - start


def _fit(folder: Path, out: Path, lights: list[str]) -> tuple[float, dict]:
    """Seconds of ``lightfit fit folder --lights ...`` and the peak memory of its process
    tree."""
    command = [sys.executable, "-m", "lightfit_torch", "fit", str(folder), "--out", str(out),
               "--lights", *lights]  # fmt: skip
    seconds, memory, _ = run_measured([*command, "--no-progress"])
    return seconds, memory


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--small", type=int, default=64)
    parser.add_argument("--large", type=int, default=512)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument(
        "--lights", default="4", help="what follows the command's --lights, e.g. 8 or "
        "'auto --max-error 0.02'",
    )  # fmt: skip
    args = parser.parse_args()
    lights = args.lights.split()
    cores = os.cpu_count() or 1
    runs: dict[str, list[float]] = {
        "fit_small": [], "fit_large": [], "decode_small": [], "decode_large": []
    }  # fmt: skip
    with tempfile.TemporaryDirectory() as scratch:
        small = _library(Path(scratch) / "small", args.small)
        large = _library(Path(scratch) / "large", args.large)
        for _ in range(args.repeats):
            small_out, large_out = Path(scratch) / "small.jsonl", Path(scratch) / "large.jsonl"
            runs["fit_small"].append(_fit(small[0].parent, small_out, lights)[0])
            seconds, memory = _fit(large[0].parent, large_out, lights)
            runs["fit_large"].append(seconds)
            runs["decode_small"].append(_decode_seconds(small, cores))
            runs["decode_large"].append(_decode_seconds(large, cores))
    extra = args.large - args.small

    def rates(pick) -> tuple[float, float]:
        fit_small, fit_large, decode_small, decode_large = (pick(v) for v in runs.values())
        fit = extra / max(fit_large - fit_small, 1e-9)
        return fit, extra / max(decode_large - decode_small, 1e-9)

    fit_rate, decode_rate = rates(statistics.median)
    best_fit, best_decode = rates(min)
    report = {
        "benchmark": "library_throughput",
        "cores": cores,
        "files": [args.small, args.large],
        "lights": args.lights,
        "fit_marginal_files_per_second": fit_rate,
        "decode_only_marginal_files_per_second": decode_rate,
        "fit_over_decode": fit_rate / decode_rate,
        "from_best_runs": {
            "fit_marginal_files_per_second": best_fit,
            "decode_only_marginal_files_per_second": best_decode,
            "fit_over_decode": best_fit / best_decode,
        },
        "fit_memory_large": memory,
        "runs_seconds": runs,
    }
    print(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
