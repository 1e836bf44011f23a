"""``lightfit fit``: panoramas in, one JSON record per file out (see ``records``)."""

from __future__ import annotations

import argparse
import json
import sys
import time
import warnings
from contextlib import nullcontext
from pathlib import Path

from lightfit_torch.cli.options import (
    add_command,
    add_light_count_arguments,
    add_projection_argument,
)
from lightfit_torch.errors import LightfitError, UsageError
from lightfit_torch.limits import AUTO_LIGHTS, BACKENDS, EXPORT_FORMATS, FITTING_FACES, MAX_LIGHTS


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = add_command(
        subparsers, "fit",
        description="Fit ambient + N directional lights to HDR panoramas (.exr, .hdr). "
        "Directories are searched recursively. One JSON record per file, in input order "
        "(with --engine ray, in the order the files are done).",
    )
    parser.add_argument("paths", nargs="+", metavar="PATH", help="panorama files or directories")
    parser.add_argument(
        "--lights", type=_light_count, default=4, metavar="N",
        help=f"lights per panorama, 1 to {MAX_LIGHTS} (default 4), or auto: per panorama the "
        "fewest whose dense error (rel_rmse_dense) is at most --max-error",
    )  # fmt: skip
    add_light_count_arguments(parser)
    parser.add_argument(
        "--ka", type=float, default=1.0, help="ambient coefficient of the renderer (default 1.0)"
    )
    parser.add_argument(
        "--out", default="-", help="JSON-lines output file, - for standard output (default)"
    )
    parser.add_argument(
        "--probe-faces", type=int, default=FITTING_FACES, metavar="F",
        help=f"faces of the probe icosphere the lights are fitted on, 20*4^k (default "
        f"{FITTING_FACES}; the paper's is 320)",
    )  # fmt: skip
    parser.add_argument(
        "--batch-size", type=int, default=64, help="panoramas fitted together (default 64)"
    )
    add_projection_argument(parser)
    parser.add_argument(
        "--solver", choices=BACKENDS, default="auto",
        help="auto: the compiled kernel where it builds (CPU), else torch (default); torch: "
        "the PyTorch backend (torch.func derivatives; runs where the data is); native: the "
        "compiled kernel, an error where it cannot be built",
    )  # fmt: skip
    parser.add_argument(
        "--readers", type=int, default=None, metavar="K",
        help="processes reading files and computing probe radiances (default: one per core)",
    )  # fmt: skip
    parser.add_argument(
        "--engine", choices=("local", "ray"), default="local",
        help="local: processes of this machine (default); ray: a Ray cluster "
        "(pip install 'lightfit-torch[ray]')",
    )  # fmt: skip
    parser.add_argument(
        "--ray-address", default=None, metavar="ADDR",
        help="with --engine ray, the cluster to join (e.g. auto, ray://head:10001; "
        "default: a local Ray)",
    )  # fmt: skip
    parser.add_argument(
        "--workers", type=int, default=None, metavar="K",
        help="with --engine ray, fitting actors (default: one per CPU of the cluster)",
    )  # fmt: skip
    parser.add_argument(
        "--resume", action="store_true",
        help="keep the records already in --out, fit only the files without one, append",
    )  # fmt: skip
    parser.add_argument(
        "--retry-errors",
        action="store_true",
        help="with --resume, fit files with an error record again",
    )
    parser.add_argument(
        "--progress", action=argparse.BooleanOptionalAction, default=None,
        help="progress bar on standard error (default: when it is a terminal)",
    )  # fmt: skip
    parser.add_argument(
        "--export", default=None, metavar="FORMAT",
        help=f"also write each fitted record to --export-dir as {', '.join(EXPORT_FORMATS)} "
        "(see `lightfit export`)",
    )  # fmt: skip
    parser.add_argument(
        "--export-dir", default=None, metavar="DIR", help="with --export, the folder to write to"
    )
    parser.set_defaults(run=run)


def _light_count(text: str) -> int | str:
    """``--lights``: a whole number (checked by ``FitOptions``) or ``auto``."""
    if text == AUTO_LIGHTS:
        return text
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected a whole number or {AUTO_LIGHTS}, got {text!r}"
        ) from None


class _Progress:
    """A one-line progress bar with rate and time left, redrawn on standard error."""

    def __init__(self, total: int, enabled: bool) -> None:
        self.total, self.enabled, self.done = total, enabled, 0
        self.start = time.perf_counter()

    def step(self) -> None:
        self.done += 1
        if not self.enabled:
            return
        elapsed = time.perf_counter() - self.start
        rate = self.done / elapsed if elapsed > 0 else 0.0
        left = (self.total - self.done) / rate if rate > 0 else 0.0
        width = 30
        filled = width * self.done // max(self.total, 1)
        bar = "#" * filled + "-" * (width - filled)
        sys.stderr.write(
            f"\r[{bar}] {self.done}/{self.total} {rate:.1f} files/s, {left:.0f} s left "
        )
        sys.stderr.flush()

    def close(self) -> None:
        if self.enabled:
            sys.stderr.write("\n")


def run(args: argparse.Namespace) -> int:
    # Loaded here, not at the top: parsing the command line (and --help) needs none of it.
    from lightfit_torch import native
    from lightfit_torch.batch.pipeline import FitOptions, find_work, fit_entries
    from lightfit_torch.batch.ray import connect, fit_entries_on_ray
    from lightfit_torch.engines import Exporter, NoLightsError
    from lightfit_torch.records import dumps, resume_output

    options = FitOptions(
        n_lights=args.lights,
        ka=args.ka,
        probe_faces=args.probe_faces,
        batch_size=args.batch_size,
        readers=args.readers,
        solver=args.solver,
        projection=args.projection,
        max_error=args.max_error,
        max_lights=args.max_lights,
    )
    if (args.resume or args.retry_errors) and args.out == "-":
        raise UsageError("--resume and --retry-errors need --out FILE")
    if args.retry_errors and not args.resume:
        raise UsageError("--retry-errors goes with --resume")
    cluster = None
    if args.engine == "ray":
        if args.readers is not None:
            raise UsageError("--readers goes with --engine local (on Ray the fitting actors read)")
        cluster = connect(args.ray_address, args.workers)  # before --out is touched
    elif args.ray_address is not None or args.workers is not None:
        raise UsageError("--ray-address and --workers go with --engine ray")
    if (args.export is None) != (args.export_dir is None):
        raise UsageError("--export and --export-dir go together")
    exporter = Exporter(args.export, args.export_dir) if args.export is not None else None
    start = time.perf_counter()
    fitted = failed = 0
    skip: set[str] = set()
    if args.out == "-":
        sink = nullcontext(sys.stdout)
    else:
        out = Path(args.out)
        if out.is_dir():
            raise UsageError(f"--out {out}: is a directory")
        if args.resume:
            skip = resume_output(out, args.retry_errors)
        try:
            out.parent.mkdir(parents=True, exist_ok=True)
            sink = out.open("a" if args.resume else "w", encoding="utf-8")
        except OSError as error:
            raise LightfitError(f"--out {out}: cannot write ({error.strerror})") from None
    entries = find_work(args.paths, skip)
    show = sys.stderr.isatty() if args.progress is None else args.progress
    progress = _Progress(len(entries), show)
    if cluster is None and entries and args.solver != "torch":
        if native.needs_build():
            print("lightfit fit: building the compiled solver (once per machine)", file=sys.stderr)
        with warnings.catch_warnings():  # said below, in one line
            warnings.simplefilter("ignore", RuntimeWarning)
            usable = native.available()
        if not usable:
            if args.solver == "native":
                raise LightfitError(
                    f"--solver native: the compiled solver is unavailable "
                    f"({native.unavailable_reason()})"
                )
            print(
                f"lightfit fit: compiled solver unavailable ({native.unavailable_reason()}); "
                "fitting with the torch backend",
                file=sys.stderr,
            )
    with sink as stream:
        if cluster is None:
            records = fit_entries(entries, options)
        else:
            said: set[str] = set()

            def notify(notice: str) -> None:
                if notice not in said:
                    said.add(notice)
                    print(f"lightfit fit: {notice}", file=sys.stderr)

            records = fit_entries_on_ray(entries, options, cluster, notify=notify)
        for record in records:
            stream.write(dumps(record) + "\n")
            stream.flush()  # every record is on disk before the next is fitted
            if exporter is not None:  # as written: a non-finite fit is an error record
                try:
                    exporter.export(json.loads(dumps(record)), str(record.get("file")))
                except NoLightsError as error:  # an ambient-only record of --lights auto
                    print(f"lightfit fit: not exported: {error}", file=sys.stderr)
            progress.step()
            if "error" in record:
                failed += 1
                if not show:
                    print(f"lightfit fit: {record['error']}", file=sys.stderr)
            else:
                fitted += 1
    progress.close()
    seconds = time.perf_counter() - start
    resumed = f", {len(skip)} already done" if args.resume else ""
    print(
        f"lightfit fit: {fitted} fitted, {failed} failed{resumed}, in {seconds:.2f} s",
        file=sys.stderr,
    )
    return 1 if failed else 0
