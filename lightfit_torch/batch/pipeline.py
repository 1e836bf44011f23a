"""From panorama files to records: reading, probe radiances, batched fitting, in input order.

The whole flow of the package in one place, used by the ``lightfit fit`` command, the
benchmarks and any Python user::

    for record in fit_files(["studio.exr", "library/"], FitOptions(n_lights=4)):
        print(records.dumps(record))

A file that cannot be read or fitted yields an error record in its place; the run goes on.
"""

from __future__ import annotations

import contextlib
import dataclasses
import multiprocessing
import multiprocessing.forkserver
import os
import signal
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from functools import lru_cache, partial
from typing import Any

import numpy as np
import torch

from lightfit_torch.batch.interrupts import interrupt_after
from lightfit_torch.batch.residual import ResidualNames, prepare_residual
from lightfit_torch.count import fit_light_count
from lightfit_torch.dense import ambient_sh, dense_normals, dense_rel_rmse
from lightfit_torch.errors import LightfitError, UsageError
from lightfit_torch.fit import fit_lights
from lightfit_torch.frames import luminance, probe_normals
from lightfit_torch.ibl import LayoutMomentAccumulator, MomentAccumulator, probe_radiance
from lightfit_torch.io import Panorama, find_panoramas, open_panorama, writable_folder
from lightfit_torch.limits import (
    AUTO_LIGHTS,
    AUTO_PROJECTION,
    BACKENDS,
    DEFAULT_MAX_LIGHTS,
    FITTING_FACES,
    MAX_LIGHTS,
    PROJECTION_CHOICES,
)
from lightfit_torch.model import shade
from lightfit_torch.records import (
    BLACK_PANORAMA,
    error_record,
    file_identity,
    fit_record,
    identified,
)
from lightfit_torch.split import PanoramaSketch, sketch_sizes

__all__ = [
    "FitOptions",
    "Group",
    "Prepared",
    "find_work",
    "fit_entries",
    "fit_files",
    "fit_panoramas",
    "fit_prepared",
    "prepare",
    "prepared_groups",
    "prepared_in_order",
    "reader_for",
    "unfinished",
]


@dataclass(frozen=True)
class FitOptions:
    """What to fit and how.

    Attributes:
        n_lights: N directional lights per panorama (1 to ``limits.MAX_LIGHTS``), or ``auto``:
            per panorama the fewest whose dense error is at most ``max_error``
            (``count.fit_light_count``), at most ``max_lights``.
        max_error: with ``auto``, the dense relative error to meet, in (0, 1).
        max_lights: with ``auto``, the most lights tried (1 to ``limits.MAX_LIGHTS``; default
            ``limits.DEFAULT_MAX_LIGHTS``).
        ka: ambient coefficient of the renderer that will use the lights (>= 0).
        probe_faces: faces of the probe icosphere (20 * 4**k); default
            ``limits.FITTING_FACES`` (1280; 320 is the paper's probe).
        batch_size: panoramas fitted together in one batch.
        readers: processes reading files and computing their probe radiances ahead of the
            fit (default: the CPU count; 1 reads in this process).
        solver: the fit's backend, ``auto``, ``torch`` or ``native`` (``fit.fit_lights``).
        projection: the files' layout (``limits.PROJECTION_CHOICES``); ``auto`` tells each file's
            by its shape (2:1 latlong, 3:4 and 4:3 crosses, 6:1 strip).
        residual: residual mode (``batch.residual``): the folder the residual environments
            go to. Each panorama's lights are then its compact sources, at most ``n_lights``
            (``auto``: all that qualify, at most ``max_lights``; no ``max_error``), beside its
            residual; ``ka`` must be > 0. None: the paper's mode.
    """

    n_lights: int | str = 4
    ka: float = 1.0
    probe_faces: int = FITTING_FACES
    batch_size: int = 64
    readers: int | None = None
    solver: str = "auto"
    projection: str = AUTO_PROJECTION
    max_error: float | None = None
    max_lights: int | None = None
    residual: str | None = None

    def __post_init__(self) -> None:
        if self.solver not in BACKENDS:
            raise UsageError(f"--solver must be one of {', '.join(BACKENDS)}, got {self.solver!r}")
        if self.residual is not None:
            if self.max_error is not None:
                raise UsageError(
                    "--max-error has no use with --residual: the residual holds whatever the "
                    "lights leave (--lights auto takes every source, up to --max-lights)"
                )
            if not (isinstance(self.ka, (int, float)) and self.ka > 0):
                raise UsageError(
                    f"--residual needs --ka > 0 (for its constant ambient), got {self.ka}"
                )
        if self.n_lights == AUTO_LIGHTS:
            if self.max_error is None and self.residual is None:
                raise UsageError("--lights auto needs --max-error E")
            if self.residual is None and not (
                isinstance(self.max_error, (int, float)) and 0.0 < self.max_error < 1.0
            ):
                raise UsageError(f"--max-error must be in (0, 1), got {self.max_error}")
            if self.max_lights is not None and not _whole_in(self.max_lights, 1, MAX_LIGHTS):
                raise UsageError(
                    f"--max-lights must be a whole number from 1 to {MAX_LIGHTS}, "
                    f"got {self.max_lights}"
                )
        elif not _whole_in(self.n_lights, 1, MAX_LIGHTS):
            raise UsageError(
                f"--lights must be a whole number from 1 to {MAX_LIGHTS} or auto, "
                f"got {self.n_lights}"
            )
        elif self.max_error is not None or self.max_lights is not None:
            raise UsageError("--max-error and --max-lights go with --lights auto")
        if not (isinstance(self.ka, (int, float)) and self.ka >= 0 and self.ka < float("inf")):
            raise UsageError(f"--ka must be a finite number >= 0, got {self.ka}")
        try:
            probe_normals(self.probe_faces)
        except ValueError:
            raise UsageError(
                f"--probe-faces must be 20 * 4**k (20, 80, 320, 1280, ...), got {self.probe_faces}"
            ) from None
        if self.batch_size < 1:
            raise UsageError(f"--batch-size must be >= 1, got {self.batch_size}")
        if self.readers is not None and self.readers < 1:
            raise UsageError(f"--readers must be >= 1, got {self.readers}")
        if self.projection not in PROJECTION_CHOICES:
            raise UsageError(
                f"--projection must be one of {', '.join(PROJECTION_CHOICES)}, "
                f"got {self.projection!r}"
            )

    @property
    def asked(self) -> dict[str, Any]:
        """What these options ask of a fit, as every record of ``fit_entries`` carries it
        (``"options"``), named as the command line's flags: ``lights`` (N or ``auto``, with
        its ``max_error`` and ``max_lights``), ``ka``, ``probe_faces``, ``projection``, and
        ``residual`` (whether in residual mode; where its folder is is not a choice of fit).
        Two runs that ask the same give the same records; the solver, batch size and readers
        change how, not what, and are left out."""
        asked: dict[str, Any] = {"lights": self.n_lights}
        if self.n_lights == AUTO_LIGHTS:
            if self.max_error is not None:
                asked["max_error"] = float(self.max_error)
            asked["max_lights"] = self.max_lights or DEFAULT_MAX_LIGHTS
        asked.update(ka=float(self.ka), probe_faces=self.probe_faces, projection=self.projection)
        asked["residual"] = self.residual is not None
        return asked


def _whole_in(value: object, low: int, high: int) -> bool:
    return isinstance(value, int) and not isinstance(value, bool) and low <= value <= high


@dataclass(frozen=True)
class Prepared:
    """A panorama reduced to what the fit needs: its probe radiances (step 1 done).

    Attributes:
        path: the file as found; width, height: its size in pixels.
        targets: (P, 3) true probe radiances; warnings: notes from reading it.
        dense_targets: (D, 3) true probe radiances at ``dense.dense_normals()``, from the same
            moments: what the dense error is scored against.
        projection: its layout (``projections.PROJECTIONS``).
        sketch: (h, 2h) float32 array, the luminance of its ``split.PanoramaSketch``: what
            the lights' sizes are measured on (latlong only; None for the other layouts,
            whose lights get no size).
    """

    path: str
    width: int
    height: int
    targets: torch.Tensor
    dense_targets: torch.Tensor
    warnings: list[str] = field(default_factory=list)
    projection: str = "latlong"
    sketch: np.ndarray | None = None


@lru_cache(maxsize=4)
def _probe_normals(probe_faces: int) -> torch.Tensor:
    """``frames.probe_normals``, made once per reader process (not once per file)."""
    return probe_normals(probe_faces)


@lru_cache(maxsize=1)
def _dense_normals() -> torch.Tensor:
    return dense_normals()


def prepare(
    path: str, probe_faces: int = FITTING_FACES, projection: str = AUTO_PROJECTION
) -> Prepared | dict:
    """Read one file and compute its probe radiances, or its error record.

    Runs in the reader processes: only the (P, 3) targets travel back, never the pixels. The
    file is streamed a block of rows at a time into its cell moments, so memory stays bounded
    whatever its size (``io.BLOCK_PIXELS``). ``projection``: its layout, as for
    ``io.open_panorama``.
    """
    sketch = None
    try:
        with open_panorama(path, projection) as reader:
            if reader.projection == "latlong":
                moments = MomentAccumulator(reader.height, reader.width)
                sketch = PanoramaSketch(reader.height, reader.width)
            else:
                moments = LayoutMomentAccumulator(reader.height, reader.width, reader.projection)
            for block in reader.blocks():
                moments.add(block.planes, block.row, block.col)
                if sketch is not None:
                    sketch.add(block.planes, block.row, block.col)
                del block  # not alive while the next one is read: one block in memory
    except LightfitError as error:
        return error_record(path, str(error))
    except MemoryError:
        return error_record(path, f"{path}: not enough memory to read this panorama")
    targets, dense = moments.probe_radiance(_probe_normals(probe_faces), _dense_normals())
    return Prepared(
        path, reader.width, reader.height, targets, dense, reader.warnings, reader.projection,
        _sketch_luminance(sketch),
    )  # fmt: skip


def _sketch_luminance(sketch: PanoramaSketch | None) -> np.ndarray | None:
    """``Prepared.sketch`` from a panorama's sketch (None: none)."""
    return None if sketch is None else luminance(sketch.image()).numpy()


def _sketch_of(panorama: Panorama) -> PanoramaSketch | None:
    if panorama.projection != "latlong":
        return None
    height, width, _ = panorama.pixels.shape
    sketch = PanoramaSketch(height, width)
    sketch.add(panorama.pixels.permute(2, 0, 1).numpy(), 0)
    return sketch


def reader_for(options: FitOptions) -> Callable[[Any, int], Prepared | dict]:
    """What a reader does with a file of ``options``: :func:`prepare` it (its projection), or
    in residual mode split it and make its record (``residual.prepare_residual``, which takes
    a ``residual.ResidualJob``)."""
    if options.residual is None:
        return partial(prepare, projection=options.projection)
    auto = options.n_lights == AUTO_LIGHTS
    return partial(
        prepare_residual, projection=options.projection, ka=options.ka,
        max_sources=(options.max_lights or DEFAULT_MAX_LIGHTS) if auto else options.n_lights,
        lights_requested=None if auto else options.n_lights,
    )  # fmt: skip


def fit_panoramas(
    panoramas: Sequence[Panorama], options: FitOptions, normals: torch.Tensor | None = None
) -> list[dict]:
    """Fit a batch of read panoramas; one record each, in order.

    Args:
        panoramas: panoramas as returned by ``io.read_panorama`` (any sizes and layouts:
            each its own ``projection``).
        options: what to fit.
        normals: (P, 3) probe normals; default ``probe_normals(options.probe_faces)``.
    """
    normals = probe_normals(options.probe_faces) if normals is None else normals
    prepared = [
        Prepared(
            p.path,
            p.pixels.shape[1],
            p.pixels.shape[0],
            probe_radiance(p.pixels[None], normals, projection=p.projection)[0],
            probe_radiance(p.pixels[None], _dense_normals(), projection=p.projection)[0],
            p.warnings,
            p.projection,
            _sketch_luminance(_sketch_of(p)),
        )  # fmt: skip
        for p in panoramas
    ]
    return fit_prepared(prepared, options, normals)


def fit_prepared(
    prepared: Sequence[Prepared], options: FitOptions, normals: torch.Tensor | None = None
) -> list[dict]:
    """Fit a batch of prepared panoramas together; one record each, in order."""
    if not prepared:
        return []
    normals = probe_normals(options.probe_faces) if normals is None else normals
    targets = torch.stack([p.targets for p in prepared])
    dense_targets = torch.stack([p.dense_targets for p in prepared])
    auto = options.n_lights == AUTO_LIGHTS
    if auto:
        counted = fit_light_count(
            targets, normals, dense_targets, options.max_error,
            options.max_lights or DEFAULT_MAX_LIGHTS, options.ka, backend=options.solver,
        )  # fmt: skip
        # Per panorama: ambient, directions, radiance, rel_rmse, rel_rmse_dense, iterations,
        # converged, and the fields of the light count.
        results = [
            (c.ambient, c.directions, c.radiance, c.rel_rmse, c.rel_rmse_dense, c.iterations,
             c.converged, c.fields())
            for c in counted
        ]  # fmt: skip
    else:
        fit = fit_lights(
            targets, normals, options.n_lights, options.ka, backend=options.solver,
            dense_targets=dense_targets,
        )  # fmt: skip
        dense = dense_rel_rmse(dense_targets, fit.ambient, fit.directions, fit.radiance, options.ka)
        results = [
            (fit.ambient[i], fit.directions[i], fit.radiance[i], float(fit.rel_rmse[i]),
             float(dense[i]), int(fit.iterations[i]), bool(fit.converged[i]), None)
            for i in range(len(prepared))
        ]  # fmt: skip
        # Every panorama's at once: the same N lights each.
        left = _left_by(dense_targets, fit.directions, fit.radiance)
    return [
        fit_record(
            p.path, p.width, p.height, options.ka, ambient, directions, radiance, rel_rmse,
            rel_rmse_dense, iterations, converged, _warnings(p), p.projection, light_count,
            sizes=_sizes(p, directions),
            ambient_sh=_left_by(p.dense_targets, directions, radiance) if auto else left[i],
        )  # fmt: skip
        for i, (p, (ambient, directions, radiance, rel_rmse, rel_rmse_dense, iterations,
                    converged, light_count)) in enumerate(zip(prepared, results, strict=True))
    ]  # fmt: skip


def _sizes(prepared: Prepared, directions: torch.Tensor) -> list[dict[str, Any]] | None:
    """Each fitted light's size (``split.sketch_sizes``, on the panorama's sketch), as record
    fields; None for a layout without a sketch."""
    if prepared.sketch is None:
        return None
    return [
        {"angle_deg": size.angle_deg, "solid_angle_sr": size.solid_angle_sr}
        for size in sketch_sizes(directions, torch.from_numpy(prepared.sketch))
    ]


def _left_by(dense_targets: torch.Tensor, directions: torch.Tensor, radiance: torch.Tensor):
    """(..., 9, 3) ``ambient_sh`` of the paper's mode: the SH of what the fitted lights leave of
    the true IBL, on the dense normals (the lights unchanged); dense_targets (..., D, 3),
    directions and radiance (..., N, 3)."""
    normals = _dense_normals().double()
    lights = shade(
        normals, normals.new_zeros(directions.shape[:-2] + (3,)), directions.detach().double(),
        radiance.detach().double().clamp_min(0.0), 0.0,
    )  # fmt: skip
    return ambient_sh(dense_targets.double() - lights)  # the dense normals in float64


def _warnings(prepared: Prepared) -> list[str]:
    """A panorama's notes from reading it, and :data:`BLACK_PANORAMA` where it holds no light
    (its probe radiances all zero, after negative pixels were clamped)."""
    dark = not (bool(prepared.targets.gt(0).any()) or bool(prepared.dense_targets.gt(0).any()))
    return [*prepared.warnings, BLACK_PANORAMA] if dark else list(prepared.warnings)


_FIT_FAULTS = (LightfitError, RuntimeError, MemoryError)  # what a fit may raise on bad input


def fit_or_explain(
    prepared: Sequence[Prepared],
    options: FitOptions,
    normals: torch.Tensor,
    any_fault: bool = False,
) -> list[dict]:
    """Fit a batch; should it fail, fit one by one so only the culprit gets an error record.

    With ``any_fault`` (the Ray engine: on a cluster nothing may cost a batch its records) an
    exception of any other kind is split the same way, and the culprit's record names it.
    """
    try:
        return fit_prepared(prepared, options, normals)
    except Exception as error:
        expected = isinstance(error, _FIT_FAULTS)
        if not (expected or any_fault):
            raise
        if len(prepared) > 1:
            return [
                record for p in prepared
                for record in fit_or_explain([p], options, normals, any_fault)
            ]  # fmt: skip
        path = prepared[0].path
        reason = "" if expected else f" ({type(error).__name__}: {error})"
        return [error_record(path, f"{path}: the fit failed on this panorama{reason}")]


_OWNER_POLL_SECONDS = 0.5  # how often a reader checks that its owner still runs


def _start_reader(owner: int) -> None:
    # Ctrl-C is the owner's to handle (it shuts the pool down): a reader that raised
    # KeyboardInterrupt would print a traceback and break the pool. The forkserver already
    # passes SIGINT on ignored (``_reader_pool``); this covers one started elsewhere.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    # One thread per reader process: the processes already fill the cores.
    torch.set_num_threads(1)
    threading.Thread(target=_exit_without, args=(owner,), daemon=True).start()


def _exit_without(owner: int) -> None:
    """End this reader once the process that owns the pool is gone (killed, say).

    A reader blocks on the pool's queue, whose pipe it holds both ends of, so it would wait
    for work forever; and the forkserver that made it waits for every reader to close its
    copy of the alive pipe. Polling the owner lets both end within a second or so of it.
    """
    while True:
        time.sleep(_OWNER_POLL_SECONDS)
        try:
            os.kill(owner, 0)
        except ProcessLookupError:
            os._exit(1)
        except PermissionError:
            pass  # it exists, under another user: not ours, but not gone either


def _reader_pool(workers: int) -> ProcessPoolExecutor:
    context = multiprocessing.get_context("forkserver")
    context.set_forkserver_preload(["lightfit_torch.batch.pipeline"])
    # The forkserver imports torch for seconds, then forks every reader: started while SIGINT
    # is ignored, it and they ignore it from the first instruction, so that a Ctrl-C is this
    # process's alone to handle (a disposition survives exec; a mask does not, and a handler
    # becomes the default). A Ctrl-C in the millisecond the start takes is lost.
    main = threading.current_thread() is threading.main_thread()
    if main and signal.getsignal(signal.SIGINT) is not None:  # None: set outside Python
        handler = signal.signal(signal.SIGINT, signal.SIG_IGN)
        try:
            multiprocessing.forkserver.ensure_running()
        finally:
            signal.signal(signal.SIGINT, handler)
    return ProcessPoolExecutor(
        workers, mp_context=context, initializer=_start_reader, initargs=(os.getpid(),)
    )


class Group(list):
    """A group of :func:`prepared_groups` (a list of its results), with ``busy_readers``: the
    reader processes still at work on later files when it was handed over (0: none, all idle
    or reading in this process), what the fit may leave them of the cores."""

    def __init__(self, items: Iterable[Prepared | dict] = (), busy_readers: int = 0) -> None:
        super().__init__(items)
        self.busy_readers = busy_readers


# How long a group read by reader processes waits for more files (at most ``batch_size``): a
# fit of one or two panoramas costs twice the CPU per file of one of sixteen (the search's
# per-call work), CPU the readers then lack. At 80 files a second a quarter second gathers 20.
GATHER_SECONDS = 0.25


def prepared_groups(
    paths: Sequence[Any],
    probe_faces: int,
    workers: int,
    window: int,
    batch_size: int,
    work: Callable[[Any, int], Prepared | dict] = prepare,
) -> Iterator[list[Prepared | dict]]:
    """:func:`prepare` every path, on ``workers`` processes, in input order, in groups to fit.

    ``paths`` are what ``work`` takes for a file: its path, or (residual mode) a
    ``residual.ResidualJob``, whose ``str`` is its path.

    A group is the next file as soon as it is read, with the files after it that are read by
    then or within :data:`GATHER_SECONDS` of it (at most ``batch_size``): files are fitted
    as they come, together where reading outpaces fitting, and where fitting is the faster
    in groups large enough that the fit's CPU per file is near its least. Read in this
    process (one worker, or fewer than two files per worker), a group is read for as long as
    the caller took over the last one (its fit), so that fitting one file at a time never
    costs more than the reading.

    At most ``window`` files are in flight, so memory stays bounded whatever the number of
    files. A reader process that dies (a decoder crash on a hostile file) breaks the pool: the
    files then in flight are prepared again one by one, each in a process of its own, so only
    the culprit gets an error record, and a new pool takes the rest.

    Yields:
        one :class:`Group` after another: lists of consecutive results (``Prepared``, or an
        error record), one per path, each with how many readers were still busy when it was
        handed over.
    """
    if workers <= 1 or len(paths) < 2 * workers:
        queue, held = deque(paths), 0.0
        while queue:
            started, group = time.perf_counter(), [work(queue.popleft(), probe_faces)]
            while queue and len(group) < batch_size and time.perf_counter() - started < held:
                group.append(work(queue.popleft(), probe_faces))
            handed = time.perf_counter()
            yield Group(group)
            held = time.perf_counter() - handed
        return
    queue = deque(paths)
    while queue:
        pending: deque[tuple[str, Future]] = deque()
        group: list[Prepared | dict] = []
        pool = _reader_pool(workers)
        try:
            _submit(pool, queue, pending, window, work, probe_faces)
            started = 0.0
            while pending:
                group.append(_from_portable(pending[0][1].result()))
                pending.popleft()
                _submit(pool, queue, pending, window, work, probe_faces)
                started = started or time.perf_counter()  # when the group's first file came
                if len(group) < batch_size and pending:
                    left = GATHER_SECONDS - (time.perf_counter() - started)
                    if pending[0][1].done() or (left > 0 and wait([pending[0][1]], left).done):
                        continue
                busy = min(workers, sum(not future.done() for _, future in pending))
                yield Group(group, busy)
                group, started = [], 0.0
        except BrokenProcessPool:
            pass  # what is still pending was in flight when the pool broke
        except BaseException:  # interrupted, or closed early: nothing more is wanted
            _stop_readers(pool)
            raise
        finally:
            pool.shutdown(cancel_futures=True)
        if group:
            yield Group(group)
        for path, _ in pending:
            yield Group([_isolated(path, probe_faces, work)])


def _submit(
    pool: ProcessPoolExecutor,
    queue: deque[str],
    pending: deque[tuple[str, Future]],
    window: int,
    work: Callable[[str, int], Prepared | dict],
    probe_faces: int,
) -> None:
    """Move paths from ``queue`` to ``pending`` (with their futures) until ``window`` are.

    Not to be cut by a Ctrl-C: a submission holds the pool's lock (which shutting the pool
    down then waits for forever), and the first ones start the readers.
    """
    with interrupt_after():
        while queue and len(pending) < window:
            # A pool already broken refuses the submission: the path stays queued.
            future = pool.submit(_portable, work, queue[0], probe_faces)
            pending.append((queue.popleft(), future))


def prepared_in_order(
    paths: Sequence[str],
    probe_faces: int,
    workers: int,
    window: int,
    work: Callable[[str, int], Prepared | dict] = prepare,
) -> Iterator[Prepared | dict]:
    """:func:`prepare` every path, on ``workers`` processes, yielding each in input order as
    it is read (:func:`prepared_groups` one at a time)."""
    for group in prepared_groups(paths, probe_faces, workers, window, 1, work):
        yield from group


def _portable(work: Callable, path: str, probe_faces: int) -> Prepared | dict:
    """``work`` in a reader, its targets sent back as a plain array.

    A torch tensor crosses processes through shared memory, a segment and a passed file
    descriptor per tensor: for (P, 3) floats that costs more than the array itself.
    """
    result = work(path, probe_faces)
    if isinstance(result, Prepared):
        return dataclasses.replace(
            result, targets=result.targets.numpy(), dense_targets=result.dense_targets.numpy()
        )
    return result


def _from_portable(result: Prepared | dict) -> Prepared | dict:
    if isinstance(result, Prepared):
        return dataclasses.replace(
            result,
            targets=torch.from_numpy(result.targets),
            dense_targets=torch.from_numpy(result.dense_targets),
        )
    return result


def _isolated(path: str, probe_faces: int, work: Callable) -> Prepared | dict:
    """Prepare one file in a process of its own: a crash there costs only this file."""
    pool = _reader_pool(1)
    try:
        with interrupt_after():  # the submission starts the reader
            future = pool.submit(_portable, work, path, probe_faces)
        return _from_portable(future.result())
    except BrokenProcessPool:
        return error_record(str(path), f"{path}: the reader process died on this file")
    except BaseException:
        _stop_readers(pool)
        raise
    finally:
        pool.shutdown(cancel_futures=True)


def _stop_readers(pool: ProcessPoolExecutor) -> None:
    """End the readers of a pool whose results are no longer wanted, mid-file: shutting it
    down would wait for every file being read (seconds each: a Ctrl-C must end the run now).

    A reader ended while it sends a result leaves half a message in the result pipe, and
    the pool's manager thread then waits in ``recv`` for the rest forever (and so does the
    shutdown, and the interpreter's exit, which join it). This process holds the pipe's last
    other write end: closed, once the readers are gone, it makes that wait end in EOF (a
    broken pool) instead.

    ``ProcessPoolExecutor`` has no public way to this before Python 3.14
    (``terminate_workers``), hence its ``_processes`` and ``_result_queue``.
    """
    processes = list(pool._processes.values())
    for process in processes:
        process.terminate()
    for process in processes:
        process.join()
    pool._result_queue._writer.close()


def unfinished(
    entries: Sequence[tuple[str, str | None]], done: Iterable[str]
) -> list[tuple[str, str | None]]:
    """The entries of :func:`find_work` whose file is not in ``done``: paths in any spelling,
    compared as the files they name (``records.file_identity``: absolute, links resolved)."""
    finished = {file_identity(path) for path in done}
    return [entry for entry in entries if file_identity(entry[0]) not in finished]


def find_work(paths: Sequence[str], skip: Iterable[str] = ()) -> list[tuple[str, str | None]]:
    """The files a run will fit, in input order: ``io.find_panoramas`` less the files in
    ``skip`` (however their paths are spelled, see :func:`unfinished`).

    Returns:
        ``(path, None)`` for a file to fit, ``(path, message)`` for a path that gets an error
        record (missing, or a directory without panoramas).
    """
    return unfinished(find_panoramas(paths), skip)


@contextlib.contextmanager
def _threads(count: int) -> Iterator[None]:
    """torch's threads set to ``count`` meanwhile (then as they were).

    The fit of a group takes the cores its readers leave (``Group.busy_readers``): with every
    core reading, a fit on several threads only spins in its parallel regions while the
    readers hold the cores (on 2 cores and 2 readers, the fitting process's CPU time per file
    tripled), and with the readers idle (the fit is what they wait for) it takes them all.
    """
    before = torch.get_num_threads()
    if count == before:
        yield
        return
    torch.set_num_threads(count)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def fit_files(paths: Sequence[str], options: FitOptions) -> Iterator[dict]:
    """Records for every panorama found under ``paths``, in input order.

    Args:
        paths: files and directories (searched recursively for .exr and .hdr).
        options: what to fit.

    Yields:
        one record per file found (see ``records``); an error record for a file that cannot
        be read, a missing path or a directory without panoramas.
    """
    return fit_entries(find_work(paths), options)


def fit_entries(
    entries: Sequence[tuple[str, str | None]],
    options: FitOptions,
    earlier: Iterable[dict] = (),
) -> Iterator[dict]:
    """Records for the entries of :func:`find_work`, one each, in their order.

    Each is yielded as soon as it is fitted (files are fitted in the groups of
    :func:`prepared_groups`, at most ``options.batch_size`` together), with the file it is
    of and what was asked (``records.identified``). In residual mode every residual is named
    first (``residual.ResidualNames``; ``earlier``: the records of an earlier run of the same
    output, whose residuals may be replaced by their panoramas' new ones).
    """
    normals = probe_normals(options.probe_faces)
    readers = options.readers or os.cpu_count() or 1
    asked = options.asked
    readable: Sequence[Any] = [path for path, message in entries if message is None]
    if options.residual is not None:
        writable_folder(options.residual)  # created, and checked before any file is read
        readable = ResidualNames(options.residual, earlier, readable).jobs(readable)
    # due[k]: the error records of the paths before the k-th readable file (and after the last).
    due: list[list[dict]] = [[]]
    for path, message in entries:
        if message is None:
            due.append([])
        else:
            due[-1].append(error_record(path, message))
    groups = prepared_groups(
        readable, options.probe_faces, readers, window=max(4 * readers, options.batch_size),
        batch_size=options.batch_size, work=reader_for(options),
    )  # fmt: skip
    cores = torch.get_num_threads()
    try:
        yield from (identified(record, asked) for record in due[0])
        done = 0
        for group in groups:
            with _threads(max(1, cores - group.busy_readers)):
                fitted = iter(
                    fit_or_explain([i for i in group if isinstance(i, Prepared)], options, normals)
                )
            for item in group:
                done += 1
                yield identified(next(fitted) if isinstance(item, Prepared) else item, asked)
                yield from (identified(record, asked) for record in due[done])
    finally:
        groups.close()  # an interrupted run shuts its readers down now, not when collected
