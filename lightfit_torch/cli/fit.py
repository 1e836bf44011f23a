"""``lightfit fit``: panoramas in, one JSON record per file out (see ``records``)."""

from __future__ import annotations

import argparse
import sys
import time
from contextlib import nullcontext
from pathlib import Path

from lightfit_torch.errors import LightfitError, UsageError
from lightfit_torch.pipeline import FitOptions, fit_files
from lightfit_torch.records import dumps


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "fit",
        help="fit ambient + N directional lights to panoramas, one JSON line per file",
        description="Fit ambient + N directional lights to HDR panoramas (.exr, .hdr). "
        "Directories are searched recursively. One JSON record per file, in input order.",
    )
    parser.add_argument("paths", nargs="+", metavar="PATH", help="panorama files or directories")
    parser.add_argument(
        "--lights", type=int, default=4, metavar="N", help="lights per panorama (default 4)"
    )
    parser.add_argument(
        "--ka", type=float, default=1.0, help="ambient coefficient of the renderer (default 1.0)"
    )
    parser.add_argument(
        "--out", default="-", help="JSON-lines output file, - for standard output (default)"
    )
    parser.add_argument(
        "--probe-faces", type=int, default=320, metavar="F",
        help="faces of the probe icosphere, 20*4^k (default 320, as in the paper)",
    )  # fmt: skip
    parser.add_argument(
        "--batch-size", type=int, default=64, help="panoramas fitted together (default 64)"
    )
    parser.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    options = FitOptions(
        n_lights=args.lights, ka=args.ka, probe_faces=args.probe_faces, batch_size=args.batch_size
    )
    start = time.perf_counter()
    fitted = failed = 0
    if args.out == "-":
        sink = nullcontext(sys.stdout)
    else:
        out = Path(args.out)
        if out.is_dir():
            raise UsageError(f"--out {out}: is a directory")
        try:
            out.parent.mkdir(parents=True, exist_ok=True)
            sink = out.open("w", encoding="utf-8")
        except OSError as error:
            raise LightfitError(f"--out {out}: cannot write ({error.strerror})") from None
    with sink as stream:
        for record in fit_files(args.paths, options):
            line = dumps(record)
            stream.write(line + "\n")
            stream.flush()
            if "error" in record:
                failed += 1
                print(f"lightfit fit: {record['error']}", file=sys.stderr)
            else:
                fitted += 1
    seconds = time.perf_counter() - start
    print(
        f"lightfit fit: {fitted} fitted, {failed} failed, in {seconds:.2f} s",
        file=sys.stderr,
    )
    return 1 if failed else 0
