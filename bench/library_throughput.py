"""End-to-end throughput of ``lightfit fit DIR`` against decoding alone, and its peak memory.

Builds two directories of 1024 x 512 EXRs (copies of the bundled samples), runs the command on
each and takes the marginal rate (files per second between the two sizes, so start-up cancels
out). The reference is the marginal rate at which the same number of processes (one per core,
one torch thread each, as the command's readers) only decode the same files
(``io.load_panorama``: pixels read and validated, nothing computed from them). Peak resident
memory is that of the command's whole process tree (itself, its reader processes, their
forkserver), sampled from /proc (``_memory.py``) in one more run of the large directory: the
timed runs sample nothing, since the sampling takes a quarter of a core.

    python bench/library_throughput.py [--small 64] [--large 512] [--repeats 3]
        [--lights 4 [--lights 8 | --lights 'auto --max-error 0.02' ...]] [--height 2048]
        [--readers K]

``--height 2048`` makes the files 4K (the samples scaled, half-float PIZ). Per ``--lights``
(each flag one light count; default 4) it prints the rates, their ratio and the CPU seconds
per file of each stage on one thread (decode, probe step, fit). ``--readers K`` is passed to
the command (default: its own, one per core).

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

from _memory import run_measured, run_timed  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
SAMPLES = sorted((ROOT / "examples" / "hdri").glob("*.exr"))


def _library(folder: Path, count: int, sources: list[Path] = SAMPLES) -> list[Path]:
    folder.mkdir(parents=True)
    files = []
    for i in range(count):
        files.append(folder / f"{i:05d}_{sources[i % len(sources)].name}")
        shutil.copyfile(sources[i % len(sources)], files[-1])
    return files


def _scaled_samples(folder: Path, height: int) -> list[Path]:
    """The samples scaled to ``height`` x 2 ``height`` (bilinear), as half-float PIZ EXRs: the
    usual form of a real library's 4K files."""
    import torch

    from lightfit_torch.io import load_panorama, write_exr

    folder.mkdir(parents=True)
    out = []
    for sample in SAMPLES:
        pixels = load_panorama(sample).permute(2, 0, 1)[None]
        scaled = torch.nn.functional.interpolate(
            pixels, size=(height, 2 * height), mode="bilinear", align_corners=False
        )[0].permute(1, 2, 0)
        out.append(folder / sample.name)
        write_exr(out[-1], scaled, half=True, compression="piz")
    return out


def _stage_seconds(files: list[Path], lights: list[str]) -> dict[str, float]:
    """CPU seconds per file of each stage of a reader and of the fit, one thread, in this
    process: decode (blocks read and validated), probe (cell moments and both sets of probe
    radiances, beyond the decode) and the fit (``fit_prepared`` of all of them at once)."""
    import torch

    from lightfit_torch import native
    from lightfit_torch.batch.pipeline import FitOptions, fit_prepared, prepare
    from lightfit_torch.io import open_panorama

    torch.set_num_threads(1)
    native.available()  # built before the clock starts
    n_lights = lights[0] if lights[0] == "auto" else int(lights[0])
    options = FitOptions(n_lights=n_lights, max_error=0.02 if n_lights == "auto" else None)
    prepare(str(files[0]))  # warm: the normals, the probe plan
    start = time.process_time()
    for path in files:
        with open_panorama(path) as reader:
            for _ in reader.blocks():
                pass
    decode = (time.process_time() - start) / len(files)
    start = time.process_time()
    prepared = [prepare(str(path)) for path in files]
    prepare_seconds = (time.process_time() - start) / len(files)
    start = time.process_time()
    fit_prepared(prepared, options)
    fit = (time.process_time() - start) / len(files)
    return {"decode": decode, "probe": prepare_seconds - decode, "fit": fit}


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


def _fit_command(folder: Path, out: Path, lights: list[str], readers: int | None) -> list[str]:
    """``lightfit fit folder --lights ...``, its records written anew (this bench's own of the
    last run are removed)."""
    out.unlink(missing_ok=True)
    command = [sys.executable, "-m", "lightfit_torch", "fit", str(folder), "--out", str(out),
               "--lights", *lights, "--no-progress"]  # fmt: skip
    return command + ([] if readers is None else ["--readers", str(readers)])


def _measure(
    asked: str, args: argparse.Namespace, cores: int, sources: list[Path], small: list[Path],
    large: list[Path], scratch: Path,
) -> dict:
    """The rates of ``lightfit fit --lights asked`` against decoding, as ``main`` prints them."""
    lights = asked.split()
    runs: dict[str, list[float]] = {
        "fit_small": [], "fit_large": [], "decode_small": [], "decode_large": []
    }  # fmt: skip
    stages = _stage_seconds(sources, lights)
    small_out, large_out = scratch / "small.jsonl", scratch / "large.jsonl"
    for _ in range(args.repeats):
        runs["fit_small"].append(
            run_timed(_fit_command(small[0].parent, small_out, lights, args.readers))
        )
        runs["fit_large"].append(
            run_timed(_fit_command(large[0].parent, large_out, lights, args.readers))
        )
        runs["decode_small"].append(_decode_seconds(small, cores))
        runs["decode_large"].append(_decode_seconds(large, cores))
    _, memory, _ = run_measured(_fit_command(large[0].parent, large_out, lights, args.readers))
    extra = args.large - args.small

    def rates(pick) -> tuple[float, float]:
        fit_small, fit_large, decode_small, decode_large = (pick(v) for v in runs.values())
        fit = extra / max(fit_large - fit_small, 1e-9)
        return fit, extra / max(decode_large - decode_small, 1e-9)

    fit_rate, decode_rate = rates(statistics.median)
    best_fit, best_decode = rates(min)
    return {
        "benchmark": "library_throughput",
        "cores": cores,
        "readers": args.readers,
        "files": [args.small, args.large],
        "size": [2 * args.height, args.height],
        "lights": asked,
        "cpu_seconds_per_file_one_thread": stages,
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


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--small", type=int, default=64)
    parser.add_argument("--large", type=int, default=512)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument(
        "--lights", action="append", help="what follows the command's --lights, e.g. 8 or "
        "'auto --max-error 0.02' (repeat the flag for several; default 4)",
    )  # fmt: skip
    parser.add_argument("--readers", type=int, default=None, help="the command's --readers")
    parser.add_argument(
        "--height", type=int, default=512,
        help="the files' height: 512 copies the 1K samples, more scales them (2048: 4K)",
    )  # fmt: skip
    args = parser.parse_args()
    cores = os.cpu_count() or 1
    reports = []
    with tempfile.TemporaryDirectory() as scratch:
        sources = SAMPLES
        if args.height != 512:
            sources = _scaled_samples(Path(scratch) / "scaled", args.height)
        small = _library(Path(scratch) / "small", args.small, sources)
        large = _library(Path(scratch) / "large", args.large, sources)
        for asked in args.lights or ["4"]:
            reports.append(_measure(asked, args, cores, sources, small, large, Path(scratch)))
    report = reports[0] if len(reports) == 1 else {
        "benchmark": "library_throughput", "by_lights": reports
    }  # fmt: skip
    print(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
