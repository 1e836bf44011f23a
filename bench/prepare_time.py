"""Per-file cost of step 1 on one thread: decoding a 1024 x 512 panorama against reducing it.

``pipeline.prepare`` streams a file through ``io.PanoramaReader.blocks`` (decode and
validation) into ``ibl.MomentAccumulator`` (cell moments: ``moments_ms``), then takes its
``probe_radiance`` (the probe step's end: ``probe_end_ms``) at the fitting normals
(``fit.FITTING_FACES``) and the dense ones (``dense.dense_normals``) at once. Each part is
timed on its own (the probe step's end also by the torch operator, which the compiled loops
stand in for where the library is built: ``probe_end_torch_ms``), as is the whole ``prepare``
and the whole-image API (``read_panorama`` + ``probe_radiance``), on
the bundled samples (float DWAB) and on half-float ZIP and PIZ copies of them. Times are the
best of ``--repeats`` runs per file, the parts taking turns (the machine may be shared),
averaged over the files, in milliseconds, with ``torch.set_num_threads(1)`` as in the reader
processes.

    python bench/prepare_time.py [--repeats 15]

Prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from lightfit_torch import ibl, native  # noqa: E402
from lightfit_torch.batch.pipeline import prepare  # noqa: E402
from lightfit_torch.dense import dense_normals  # noqa: E402
from lightfit_torch.frames import probe_normals  # noqa: E402
from lightfit_torch.ibl import MomentAccumulator, probe_radiance  # noqa: E402
from lightfit_torch.io import load_panorama, open_panorama, read_panorama, write_exr  # noqa: E402
from lightfit_torch.limits import FITTING_FACES  # noqa: E402

SAMPLES = sorted((ROOT / "examples" / "hdri").glob("*.exr"))


def _best_ms(parts: dict[str, Callable[[Path], object]], files: list[Path], repeats: int):
    """Per part, the mean over files of the best of ``repeats`` wall-clock times.

    The parts take turns within each repeat, so that all see the same machine (clock
    frequency, caches, other load).
    """
    best: dict[str, list[float]] = {name: [] for name in parts}
    for path in files:
        times = {name: math.inf for name in parts}
        for work in parts.values():
            work(path)  # warm caches (operator, file pages)
        for _ in range(repeats):
            for name, work in parts.items():
                start = time.perf_counter()
                work(path)
                times[name] = min(times[name], time.perf_counter() - start)
        for name in parts:
            best[name].append(times[name])
    return {name: 1e3 * statistics.mean(values) for name, values in best.items()}


def _decode(path: Path) -> None:
    """Decode and validate, dropping each block as ``prepare`` does."""
    with open_panorama(path) as reader:
        for block in reader.blocks():
            del block


def _decoded(path: Path) -> list:
    with open_panorama(path) as reader:
        return list(reader.blocks())


def _moments(blocks: list, height: int, width: int) -> MomentAccumulator:
    """The cell moments as ``prepare`` takes them."""
    accumulator = MomentAccumulator(height, width)
    for block in blocks:
        accumulator.add(block.planes, block.row, block.col)
    return accumulator


def _by_torch(moments: torch.Tensor, height: int, width: int, normals: torch.Tensor) -> None:
    """The probe step's end by the torch operator, whatever the library."""
    grid = ibl._grid_shape(height, width, ibl.DEFAULT_CELLS)
    ibl._probe_operator(height, width, grid, normals, moments.dtype, moments.device).torch_product(
        moments
    )


def _measure(files: list[Path], repeats: int) -> dict[str, float]:
    normal_sets = (probe_normals(FITTING_FACES), dense_normals())
    decoded = {path: _decoded(path) for path in files}
    size = {path: read_panorama(path).pixels.shape[:2] for path in files}
    accumulators = {path: _moments(decoded[path], *size[path]) for path in files}
    moments = {path: accumulators[path].moments()[None] for path in files}
    pixels = {path: load_panorama(path)[None] for path in files}
    parts = {
        "decode_ms": _decode,
        "moments_ms": lambda p: _moments(decoded[p], *size[p]),
        "probe_end_ms": lambda p: accumulators[p].probe_radiance(*normal_sets),
        "probe_end_torch_ms": lambda p: [
            _by_torch(moments[p], *size[p], normals) for normals in normal_sets
        ],
        "prepare_ms": lambda p: prepare(str(p)),
        "read_panorama_ms": lambda p: read_panorama(p),
        "probe_radiance_ms": lambda p: [
            probe_radiance(pixels[p], normals) for normals in normal_sets
        ],
    }
    report = _best_ms(parts, files, repeats)
    report["probe_step_ms"] = report["moments_ms"] + report["probe_end_ms"]
    return report


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=15)
    args = parser.parse_args()
    torch.set_num_threads(1)
    report: dict[str, object] = {
        "benchmark": "prepare_time",
        "torch_threads": 1,
        "probe_normals": [FITTING_FACES, len(dense_normals())],
        "compiled_probe_step": native.built(),
    }
    with tempfile.TemporaryDirectory() as scratch:
        sets = {"float_dwab": SAMPLES}
        for compression in ("zip", "piz"):
            copies = []
            for path in SAMPLES:
                copies.append(Path(scratch) / f"{path.stem}_{compression}.exr")
                write_exr(copies[-1], load_panorama(path), half=True, compression=compression)
            sets[f"half_{compression}"] = copies
        for name, files in sets.items():
            report[name] = _measure(files, args.repeats)
    print(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
