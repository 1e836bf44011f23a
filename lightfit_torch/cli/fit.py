"""``lightfit fit``: panoramas in, one JSON record per file out (see ``records``)."""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
import warnings
from pathlib import Path
from typing import TextIO

from lightfit_torch.batch.interrupts import interrupt_after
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
        "--force", action="store_true",
        help="replace the records already in --out (they stay until this run is done)",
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
        "--residual", default=None, metavar="DIR",
        help="residual mode: split each panorama into its compact light sources (the lights: "
        "at most --lights N, fewer where fewer qualify; auto: every one, up to --max-lights) "
        "and a residual environment, the panorama less those sources, written to "
        "DIR/NAME.exr (OpenEXR at the input's size and pixel type; never over a file it did "
        "not make): lights + the residual's IBL give the panorama's light; latlong only",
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
    """A one-line progress bar on standard error, drawn from the start ("starting").

    It advances per file. The rate is measured from the first file done, so that the
    start-up (imports, the readers' first files) is not averaged into it, and shown once
    that has lasted long enough to mean something; the time left is at that rate.
    """

    WIDTH = 30
    SETTLE_SECONDS = 0.5  # files done within this of the first give no rate yet

    def __init__(self, enabled: bool) -> None:
        self.enabled, self.total, self.done = enabled, 0, 0
        self.first: float | None = None
        self.note, self.drawn = "starting", False
        self._draw()

    def start(self, total: int) -> None:
        self.total = total
        self._draw()

    def step(self) -> None:
        self.done += 1
        now = time.perf_counter()
        if self.first is None:
            self.first = now
        elapsed = now - self.first
        self.note = ""
        if elapsed >= self.SETTLE_SECONDS:
            rate = (self.done - 1) / elapsed
            self.note = f"{rate:.1f} files/s, {(self.total - self.done) / rate:.0f} s left"
        self._draw()

    def say(self, message: str) -> None:
        """One line ``lightfit fit: <message>`` on standard error, above the bar."""
        if self.drawn:
            sys.stderr.write("\r\033[K")
        print(f"lightfit fit: {message}", file=sys.stderr)
        self._draw()

    def _draw(self) -> None:
        if not self.enabled:
            return
        filled = self.WIDTH * self.done // max(self.total, 1)
        count = f" {self.done}/{self.total}" if self.total else ""
        bar = f"[{'#' * filled}{'-' * (self.WIDTH - filled)}]{count} {self.note}"
        sys.stderr.write(f"\r{bar}\033[K")
        sys.stderr.flush()
        self.drawn = True

    def close(self) -> None:
        if self.drawn:
            sys.stderr.write("\n")
            sys.stderr.flush()
            self.drawn = False


class _Inputs:
    """The files a run reads, to tell whether a path it would write names one of them: by
    the same resolved path, or by the same file (a hard link, another mount of it)."""

    def __init__(self, paths: list[str]) -> None:
        self.by_path = {os.path.realpath(path): path for path in paths}
        self.by_file: dict[tuple[int, int], str] = {}
        for path in paths:
            try:
                status = os.stat(path)
            except OSError:
                continue  # unreadable: its record will say so; nothing to protect by inode
            self.by_file[(status.st_dev, status.st_ino)] = path

    def named_by(self, path: str | os.PathLike[str]) -> str | None:
        """The input ``path`` names (through any link or spelling), or None."""
        found = self.by_path.get(os.path.realpath(path))
        if found is not None:
            return found
        try:
            status = os.stat(path)
        except OSError:
            return None
        return self.by_file.get((status.st_dev, status.st_ino))


# Beside --out, where a --force run over earlier records writes until it is done.
PARTIAL_SUFFIX = ".partial"


class _Output:
    """``--out FILE``: where the records go, chosen and checked before anything is written.

    The records go to FILE itself when it holds none yet (new, empty, or only a record cut
    short by a kill) and with ``--resume``. With ``--force`` over earlier records they go to
    ``FILE.partial`` beside it, renamed over FILE once the run is done: until then FILE keeps
    the earlier records whole, and a run cut short leaves its own in FILE.partial, which
    ``--resume`` continues (and then renames over FILE). A link named by ``--out`` stays: its
    target is written.
    """

    def __init__(self, args: argparse.Namespace, inputs: _Inputs, asked: dict) -> None:
        from lightfit_torch.records import read_output

        self.flag = f"--out {args.out}"
        self.target = Path(os.path.realpath(args.out))
        self.partial = self.target.with_name(self.target.name + PARTIAL_SUFFIX)
        for path in (self.target, self.partial):
            victim = inputs.named_by(path)
            if victim is not None:
                where = "" if path == self.target else f" (through {path.name}, its partial file)"
                raise UsageError(f"{self.flag}: is the input file {victim}{where}: not written")
        self.retry_errors = args.retry_errors
        self.resumed = self.stale = self.stream = None
        self.earlier: list[dict] = []  # the records already there (their residuals are ours)
        self.replaces = False
        self.path = self.target
        if self.target.exists() and not (self.target.is_file() or self.target.is_dir()):
            # A device or a pipe (/dev/stdout, a FIFO): written to as it is, holding nothing.
            if args.resume:
                raise UsageError(f"{self.flag}: --resume needs a regular file")
            return
        existing = read_output(self.target, self.flag)
        partial = read_output(self.partial, f"{self.flag}: {self.partial}")
        for held in (existing, partial):
            self.earlier += [] if held is None else held.records
        if args.resume:
            self.resumed = partial or existing
            self.replaces = partial is not None
            if self.resumed is not None:
                self.resumed.check_options(asked, args.retry_errors)
        else:
            held = len(existing.records) if existing is not None else 0
            if held and not args.force:
                raise UsageError(
                    f"{self.flag}: holds {held} records of an earlier run: --resume continues "
                    "it, --force replaces it (once this run is done)"
                )
            self.replaces = bool(held)
            if partial is not None and not self.replaces:
                self.stale = self.partial  # of a --force run over records no longer there
        if self.replaces:
            self.path = self.partial

    def done(self) -> set[str]:
        """The files the records kept are of (those a resumed run skips)."""
        return set() if self.resumed is None else self.resumed.done(self.retry_errors)

    def open(self) -> TextIO:
        """The stream to write records to (appending where resumed).

        Raises:
            LightfitError: the file or its folder cannot be written, one line.
        """
        try:
            self.target.parent.mkdir(parents=True, exist_ok=True)
            if self.resumed is not None:
                self.resumed.resume(self.retry_errors)
            if self.stale is not None:
                self.stale.unlink()
            self.stream = self.path.open("a" if self.resumed else "w", encoding="utf-8")
        except OSError as error:
            reason = error.strerror or type(error).__name__
            raise LightfitError(f"{self.flag}: cannot write {self.path} ({reason})") from None
        return self.stream

    def close(self) -> None:
        if self.stream is not None:
            stream, self.stream = self.stream, None
            try:
                stream.close()
            except OSError as error:  # what a failed write left in the buffer
                raise LightfitError(f"{self.flag}: cannot write ({error.strerror})") from None

    def finish(self) -> None:
        """The run is done: its records become --out's."""
        self.close()
        if self.replaces:
            try:
                os.replace(self.partial, self.target)
            except OSError as error:
                raise LightfitError(
                    f"{self.flag}: cannot replace it by {self.partial} ({error.strerror})"
                ) from None


def _refuse_export_over(
    args: argparse.Namespace, inputs: _Inputs, output: _Output | None
) -> None:
    """``--export-dir`` gets ``STEM[-N]SUFFIX`` files, each renamed into place: refuse where a
    file of this run (an input, ``--out``) is such a name in that folder."""
    from lightfit_torch.engines import FORMATS, check_format

    suffix = FORMATS[check_format(args.export)][0]
    folder = Path(args.export_dir)
    if not folder.is_dir():
        return  # a new folder holds nothing to write over
    names = list(inputs.by_path.values())
    if output is not None:
        names.append(str(output.target))
    for name in names:
        for spelled in {os.path.abspath(name), os.path.realpath(name)}:
            path = Path(spelled)
            if path.name.casefold().endswith(suffix) and os.path.samefile(path.parent, folder):
                raise UsageError(
                    f"--export-dir {folder}: holds {name}, a file of this run that an export "
                    f"(STEM{suffix}) could replace: choose another folder"
                )


def run(args: argparse.Namespace) -> int:
    show = sys.stderr.isatty() if args.progress is None else args.progress
    progress = _Progress(show)  # before the imports: they take seconds
    try:
        return _fit(args, progress)
    finally:
        progress.close()


def _fit(args: argparse.Namespace, progress: _Progress) -> int:
    # Loaded here, not at the top: parsing the command line (and --help) needs none of it.
    with interrupt_after():  # a Ctrl-C meanwhile is raised once they are done
        from lightfit_torch import native
        from lightfit_torch.batch.pipeline import FitOptions, find_work, fit_entries, unfinished
        from lightfit_torch.batch.ray import connect, fit_entries_on_ray
        from lightfit_torch.engines import Exporter, NoLightsError
        from lightfit_torch.io import writable_folder
        from lightfit_torch.records import dumps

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
        residual=args.residual,
    )
    if (args.resume or args.retry_errors) and args.out == "-":
        raise UsageError("--resume and --retry-errors need --out FILE")
    if args.retry_errors and not args.resume:
        raise UsageError("--retry-errors goes with --resume")
    if args.resume and args.force:
        raise UsageError(
            "--resume keeps the records in --out, --force replaces them: give one of them"
        )
    if args.engine == "ray":
        if args.residual is not None:
            raise UsageError("--residual goes with --engine local (the readers write it)")
        if args.readers is not None:
            raise UsageError("--readers goes with --engine local (on Ray the fitting actors read)")
    elif args.ray_address is not None or args.workers is not None:
        raise UsageError("--ray-address and --workers go with --engine ray")
    if (args.export is None) != (args.export_dir is None):
        raise UsageError("--export and --export-dir go together")
    found = find_work(args.paths)
    inputs = _Inputs([path for path, message in found if message is None])
    # Every refusal before anything is written: --out, then --export-dir.
    output = None if args.out == "-" else _Output(args, inputs, options.asked)
    if args.export is not None:
        _refuse_export_over(args, inputs, output)
    if args.residual is not None:
        writable_folder(args.residual)  # before any fit: an unwritable folder costs none
    entries = found if output is None else unfinished(found, output.done())
    cluster = connect(args.ray_address, args.workers) if args.engine == "ray" else None
    if cluster is None and entries and args.solver != "torch":
        if native.needs_build():
            progress.say("building the compiled solver (once per machine)")
        with warnings.catch_warnings():  # said below, in one line
            warnings.simplefilter("ignore", RuntimeWarning)
            usable = native.available()
        if not usable:
            if args.solver == "native":
                raise LightfitError(
                    f"--solver native: the compiled solver is unavailable "
                    f"({native.unavailable_reason()})"
                )
            progress.say(
                f"compiled solver unavailable ({native.unavailable_reason()}); "
                "fitting with the torch backend"
            )
    exporter = Exporter(args.export, args.export_dir) if args.export is not None else None
    stream = sys.stdout if output is None else output.open()
    start = time.perf_counter()
    fitted = failed = 0
    progress.start(len(entries))
    if cluster is None:
        records = fit_entries(entries, options, [] if output is None else output.earlier)
    else:
        said: set[str] = set()

        def notify(notice: str) -> None:
            if notice not in said:
                said.add(notice)
                progress.say(notice)

        records = fit_entries_on_ray(entries, options, cluster, notify=notify)
    try:
        for record in records:
            line = dumps(record)
            try:
                stream.write(line + "\n")
                stream.flush()  # every record is on disk before the next is fitted
            except BrokenPipeError:
                raise  # the reader went away (`| head`): ``cli.main`` stops quietly
            except OSError as error:
                raise LightfitError(f"--out {args.out}: cannot write ({error.strerror})") from None
            if exporter is not None:  # as written: a non-finite fit is an error record
                try:
                    exporter.export(json.loads(line), str(record.get("file")))
                except NoLightsError as error:  # a record of no light
                    progress.say(f"not exported: {error}")
            progress.step()
            if "error" in record:
                failed += 1
                if not progress.enabled:
                    progress.say(record["error"])
            else:
                fitted += 1
    finally:
        records.close()  # an interrupt ends the readers now
        if output is not None:
            output.close()
    if output is not None:
        output.finish()
    progress.close()
    seconds = time.perf_counter() - start
    resumed = f", {len(found) - len(entries)} already done" if args.resume else ""
    print(
        f"lightfit fit: {fitted} fitted, {failed} failed{resumed}, in {seconds:.2f} s",
        file=sys.stderr,
    )
    return 1 if failed else 0
