"""``lightfit fit DIR`` on a folder of 16384 x 8192 panoramas: peak memory and time per file.

Writes a few 16384 x 8192 half-float EXRs (ZIP, PIZ, DWAB) and one RLE .hdr into a scratch
folder, a strip of rows at a time (the generator never holds a whole image): a bundled 1K
sample scaled up bilinearly with 2 % per-pixel noise, so the codecs see realistic data. Then

- ``pipeline.prepare`` on each file, alone in a fresh process on one thread, as a reader
  runs it: its seconds and the process's peak resident memory (beside that of a process
  that only imports the package);
- ``lightfit fit`` on the folder, sampling the resident memory of its whole process tree
  (``_memory.TreeMemory``: the command, its reader processes and their forkserver).

The folder is deleted afterwards (about 0.4 GB a file while it exists).

    python bench/large_panoramas.py [--height 8192] [--exr zip piz dwab] [--no-hdr]
                                    [--copies N] [--readers K] [--dir SCRATCH] [--residual]

``--residual`` fits in residual mode: each file split in four streamed passes, its residual
written a block of rows at a time into the scratch folder.

``--copies N`` fits every file N times (hard links, no more disk), so that a folder large
enough for all the readers (the pool is used from 2 files per reader) costs no more to make.

Prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import Imath
import numpy as np
import OpenEXR

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from _memory import run_measured  # noqa: E402

from lightfit_torch import io as lio  # noqa: E402
from lightfit_torch.io.write import float_to_rgbe, rle_encode  # noqa: E402

SAMPLE = ROOT / "examples" / "hdri" / "courtyard.exr"
# A reader's work on one file (or, given "", only the imports), in a process of its own.
_PREPARE = """
import json, sys, time
import torch
from lightfit_torch.batch.pipeline import Prepared, prepare
torch.set_num_threads(1)
if sys.argv[1]:
    start = time.perf_counter()
    result = prepare(sys.argv[1])
    if not isinstance(result, Prepared):
        sys.exit(f"{result}")
    print(json.dumps({"seconds": time.perf_counter() - start}))
"""
STRIP_ROWS = 256
NOISE = 0.02


def _strips(height: int, seed: int) -> Iterator[np.ndarray]:
    """(rows, 2 * height, 3) float32 strips, top to bottom, of the scaled-up sample."""
    source = lio.load_panorama(SAMPLE).numpy()
    src_h, src_w = source.shape[:2]
    width = 2 * height
    x = (np.arange(width) + 0.5) * (src_w / width) - 0.5
    x_lo = np.floor(x).astype(np.int64)
    fx = (x - x_lo).astype(np.float32)[None, :, None]
    x_lo, x_hi = x_lo % src_w, (x_lo + 1) % src_w  # the panorama wraps around
    rng = np.random.default_rng(seed)
    for top in range(0, height, STRIP_ROWS):
        y = np.clip(
            (np.arange(top, min(top + STRIP_ROWS, height)) + 0.5) * (src_h / height) - 0.5,
            0,
            src_h - 1,
        )
        y_lo = np.minimum(np.floor(y).astype(np.int64), src_h - 2)
        fy = (y - y_lo).astype(np.float32)[:, None, None]
        rows = source[y_lo] * (1 - fy) + source[y_lo + 1] * fy
        strip = rows[:, x_lo] * (1 - fx) + rows[:, x_hi] * fx
        strip *= 1 + NOISE * rng.standard_normal((len(y), width, 1), dtype=np.float32)
        yield np.maximum(strip, 0, out=strip)


def _write_exr(path: Path, height: int, compression: str, seed: int) -> None:
    header = OpenEXR.Header(2 * height, height)
    codec = getattr(Imath.Compression, f"{compression.upper()}_COMPRESSION")
    header["compression"] = Imath.Compression(codec)
    half = Imath.Channel(Imath.PixelType(Imath.PixelType.HALF))
    header["channels"] = {channel: half for channel in "RGB"}
    output = OpenEXR.OutputFile(str(path), header)
    for strip in _strips(height, seed):
        planes = strip.astype(np.float16)
        output.writePixels(
            {c: np.ascontiguousarray(planes[:, :, i]).tobytes() for i, c in enumerate("RGB")},
            len(strip),
        )
    output.close()


def _write_hdr(path: Path, height: int, seed: int) -> None:
    with open(path, "wb") as file:
        file.write(f"#?RADIANCE\nFORMAT=32-bit_rle_rgbe\n\n-Y {height} +X {2 * height}\n".encode())
        for strip in _strips(height, seed):
            file.write(rle_encode(float_to_rgbe(strip, str(path))))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--height", type=int, default=8192)
    parser.add_argument("--exr", nargs="*", default=["zip", "piz", "dwab"])
    parser.add_argument("--no-hdr", action="store_true")
    parser.add_argument("--copies", type=int, default=1)
    parser.add_argument("--readers", type=int, default=None)
    parser.add_argument("--dir", default=None, help="scratch folder (default: system temp)")
    parser.add_argument(
        "--residual", action="store_true",
        help="fit in residual mode (--residual into the scratch folder): streamed splits",
    )  # fmt: skip
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(dir=args.dir) as scratch:
        folder = Path(scratch) / "library"
        folder.mkdir()
        start = time.perf_counter()
        files = []
        for i, compression in enumerate(args.exr):
            files.append(folder / f"pano_{i}_{compression}.exr")
            _write_exr(files[-1], args.height, compression, seed=i)
        if not args.no_hdr:
            files.append(folder / "pano_rle.hdr")
            _write_hdr(files[-1], args.height, seed=len(files))
        generate_seconds = time.perf_counter() - start

        _, imported, _ = run_measured([sys.executable, "-c", _PREPARE, ""])
        prepared = {}
        for path in files:
            _, memory, stdout = run_measured([sys.executable, "-c", _PREPARE, str(path)])
            prepared[path.name] = {
                "seconds": json.loads(stdout)["seconds"],
                "peak_rss_mib": memory["largest_process_peak_rss_mib"],
            }

        for copy in range(1, args.copies):
            for path in files:
                os.link(path, folder / f"{path.stem}_copy{copy}{path.suffix}")
        fitted = len(files) * args.copies

        command = [sys.executable, "-m", "lightfit_torch", "fit", str(folder)]
        command += ["--out", str(Path(scratch) / "lights.jsonl"), "--no-progress"]
        if args.readers is not None:
            command += ["--readers", str(args.readers)]
        if args.residual:
            command += ["--residual", str(Path(scratch) / "residual")]
        fit_seconds, memory, _ = run_measured(command)
        records = [json.loads(line) for line in open(Path(scratch) / "lights.jsonl")]
        sizes = {path.name: path.stat().st_size / 2**20 for path in files}
    report = {
        "benchmark": "large_panoramas",
        "size": [2 * args.height, args.height],
        "cores": os.cpu_count(),
        "readers": args.readers or os.cpu_count(),
        "residual": args.residual,
        "file_mib": sizes,
        "generate_seconds": generate_seconds,
        "files_fitted": fitted,
        "fit_seconds": fit_seconds,
        "fit_seconds_per_file": fit_seconds / fitted,
        "fit_errors": [record["error"] for record in records if "error" in record],
        "fit_memory": memory,
        "prepare_alone_one_thread": prepared,
        "import_only_peak_rss_mib": imported["largest_process_peak_rss_mib"],
        "block_pixels": lio.BLOCK_PIXELS,
    }
    print(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
