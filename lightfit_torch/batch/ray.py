"""The pipeline of ``pipeline.fit_entries`` on Ray Data, for a cluster (``--engine ray``).

The flow is the local engine's, spread over a Ray cluster::

    paths --from_items--> blocks of one batch each
          --map_batches--> fitting actors: pipeline.prepare() each file (its (P, 3) probe
                           radiances), then the batch fitted together
          --> one record per file, as a JSON string, streamed back to the driver

Reading runs in the fitting actors rather than in read tasks of its own: actors that hold
every CPU of the cluster would leave such tasks unscheduled forever, and reading and fitting
are both CPU-bound, so an actor that alternates between them keeps its CPU as busy.

Records come back in the order their batches finish, not in input order. The records
themselves are the local engine's: the same functions make them, and a panorama's fit does not
depend on the batch it is fitted in.

A file that cannot be read or fitted gets its error record and the batch goes on (on a cluster
an unexpected exception too: it is named in the record, not raised). An actor
that dies (a decoder crashing on a hostile file) loses its batch: those files are fitted again
one to a batch, so only the culprit ends with an error record.

Ray is an optional dependency (``pip install 'lightfit-torch[ray]'``), imported only when
this engine runs.
"""

from __future__ import annotations

import json
import logging
import math
import os
import re
import sys
import threading
import warnings
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from lightfit_torch import native
from lightfit_torch.batch.pipeline import FitOptions, Prepared, fit_or_explain, prepare, reader_for
from lightfit_torch.errors import LightfitError, UsageError
from lightfit_torch.frames import probe_normals
from lightfit_torch.records import dumps, error_record, identified

__all__ = ["RayCluster", "connect", "fit_entries_on_ray"]

# A line of Ray's C++ logger ("[2026-01-02 03:04:05,678 E 123 456] core_worker.cc:2478: ..."),
# which echoes errors to the console of the process it runs in (here the driver's) besides
# its log file in the Ray session, where they stay.
_RAY_LOG_HEAD = rb"\[\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d{3} [DIWEF] \d+ \d+\] "
_RAY_LOG_LINE = re.compile(_RAY_LOG_HEAD + rb"[^\n]*\n")
# A "[" this close to the end of what has arrived may still open such a head: held back.
_RAY_LOG_HEAD_BYTES = 48

# Retries of a one-file batch whose actor died (a lost node, say) before the file gets an
# error record. Ray Data's default is to retry forever, which a file that kills its reader
# would never end.
_WORKER_RETRIES = 1


def _import_ray() -> Any:
    try:
        import ray
        import ray.data
    except ImportError:
        raise UsageError("--engine ray needs Ray: pip install 'lightfit-torch[ray]'") from None
    return ray


def _read(path: str, probe_faces: int, work: Callable[[str, int], Prepared | dict]) -> Any:
    """``work`` (``pipeline.prepare``) on one file; any exception becomes its error record."""
    try:
        return work(path, probe_faces)
    except Exception as error:  # one file's surprise must not cost its batch their records
        return error_record(path, f"{path}: cannot be read ({type(error).__name__}: {error})")


class _Fitter:
    """Fitting actor: a batch of paths in, their records out (column ``record``, JSON)."""

    def __init__(
        self, options: FitOptions, threads: int, work: Callable[[str, int], Prepared | dict]
    ) -> None:
        torch.set_num_threads(threads)  # this actor's own process, sized by the cluster
        self.options, self.work = options, work
        self.normals = probe_normals(options.probe_faces)
        # A worker without the compiled solver fits with the torch backend: said once, on the
        # command line (see ``fit_entries_on_ray``'s ``notify``).
        self.notice = ""
        if options.solver == "auto" and not native.available():
            self.notice = (
                f"compiled solver unavailable on a Ray worker ({native.unavailable_reason()}); "
                "it fits with the torch backend"
            )

    def __call__(self, batch: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        items = [_read(str(path), self.options.probe_faces, self.work) for path in batch["path"]]
        fitted = iter(
            fit_or_explain(
                [item for item in items if isinstance(item, Prepared)],
                self.options, self.normals, any_fault=True,
            )
        )  # fmt: skip
        records = [item if isinstance(item, dict) else next(fitted) for item in items]
        return {
            "record": np.array([dumps(record) for record in records], dtype=object),
            "notice": np.array([self.notice] * len(records), dtype=object),
        }


def _forward_without_ray_lines(source: int, target: int) -> None:
    """Copy what is written to ``source`` (a pipe) to ``target`` as it comes, less the lines
    of Ray's C++ logger; a start of line that may become one is held until it is decided."""
    head = re.compile(_RAY_LOG_HEAD)
    pending = b""
    while chunk := os.read(source, 1 << 16):
        pending = _RAY_LOG_LINE.sub(b"", pending + chunk)
        start = pending.rfind(b"[")
        tail = pending[start:]
        hold = (
            start >= 0
            and b"\n" not in tail
            and (len(tail) < _RAY_LOG_HEAD_BYTES or head.match(tail) is not None)
        )
        shown, pending = (pending[:start], tail) if hold else (pending, b"")
        if shown:
            os.write(target, shown)
    if pending:
        os.write(target, pending)
    os.close(source)


@contextmanager
def _without_ray_console_lines() -> Iterator[None]:
    """Standard error (the file descriptor, where Ray's C++ logger writes) without Ray's log
    lines while the block runs: lightfit's own messages and progress pass as they are written.
    Nothing is lost: Ray writes each line to its session's log files too."""
    sys.stderr.flush()
    saved = os.dup(2)
    source, sink = os.pipe()
    os.dup2(sink, 2)
    os.close(sink)
    forwarder = threading.Thread(
        target=_forward_without_ray_lines, args=(source, saved), daemon=True
    )
    forwarder.start()
    try:
        yield
    finally:
        sys.stderr.flush()
        os.dup2(saved, 2)  # closes the pipe's last writer: the forwarder drains it and stops
        forwarder.join(timeout=10)
        os.close(saved)


@contextmanager
def _quiet_ray_data(ray: Any) -> Iterator[None]:
    """Ray Data's settings for one run of this engine, restored afterwards.

    Blocks whose actor kept dying are dropped rather than failing the run (their files are
    retried one by one), and Ray prints nothing on the console: the CLI draws its own
    progress, Ray Data's log stays in the session's ``ray-data.log`` and the lines of Ray's
    C++ logger (an actor with restarts and arguments in the object store) in its
    ``python-core-driver-*.log``.
    """
    context = ray.data.DataContext.get_current()
    saved = context.max_errored_blocks, context.enable_progress_bars
    context.max_errored_blocks = -1
    context.enable_progress_bars = False
    consoles = [
        handler
        for handler in logging.getLogger("ray.data").handlers
        if isinstance(handler, logging.StreamHandler)
    ]
    levels = [handler.level for handler in consoles]
    for handler in consoles:
        handler.setLevel(logging.CRITICAL + 1)
    try:
        with warnings.catch_warnings(), _without_ray_console_lines():
            # Ray >= 2.51 warns about remote arguments; actor retries have no other way in.
            warnings.filterwarnings("ignore", message=".*ray_remote_args.*deprecated")
            yield
    finally:
        for handler, level in zip(consoles, levels, strict=True):
            handler.setLevel(level)
        context.max_errored_blocks, context.enable_progress_bars = saved


def _run(
    ray: Any,
    paths: Sequence[str],
    options: FitOptions,
    cluster: RayCluster,
    batch_size: int,
    retries: int,
    work: Callable[[str, int], Prepared | dict],
    notify: Callable[[str], None] | None = None,
) -> Iterator[dict]:
    """One Ray Data run over ``paths``: the records as the actors return them.

    A batch whose actor died ``retries + 1`` times is dropped: its files are simply missing
    from what this yields. With ``retries`` an actor holds one batch at a time, so that its
    death costs no batch queued behind the one it died on.
    """
    with _quiet_ray_data(ray):
        dataset = ray.data.from_items(
            [{"path": path} for path in paths],
            override_num_blocks=math.ceil(len(paths) / batch_size),
        ).map_batches(
            _Fitter,
            batch_size=batch_size,
            batch_format="numpy",
            fn_constructor_kwargs={"options": options, "threads": cluster.threads, "work": work},
            compute=ray.data.ActorPoolStrategy(
                size=min(cluster.workers, len(paths)),
                max_tasks_in_flight_per_actor=1 if retries else None,
            ),
            num_cpus=cluster.threads,
            max_task_retries=retries,
        )
        for row in dataset.iter_rows():
            if row["notice"] and notify is not None:
                notify(row["notice"])
            yield json.loads(row["record"])


def _threads_per_actor(node_cpus: Sequence[int], workers: int) -> int:
    """The most CPUs each of ``workers`` actors can hold with all of them placed on nodes."""
    for threads in range(max(node_cpus, default=1), 0, -1):
        if sum(cpus // threads for cpus in node_cpus) >= workers:
            return threads
    return 1


@dataclass(frozen=True)
class RayCluster:
    """A connected Ray cluster and how this engine uses it.

    Attributes:
        cpus: CPUs of the cluster when connected; workers: fitting actors;
        threads: CPUs (and torch threads) per actor, the cluster's CPUs shared out among the
        actors so that all of them fit on its nodes.
    """

    cpus: int
    workers: int
    threads: int


def connect(address: str | None = None, workers: int | None = None) -> RayCluster:
    """Join a Ray cluster and size the actor pool; call before writing anything.

    Args:
        address: the cluster, as ``ray.init(address=...)`` takes it (``"auto"``,
            ``"ray://head:10001"``); ``None`` joins the Ray this process already runs, or else
            starts a local one.
        workers: fitting actors (default: one per CPU of the cluster); fewer actors than
            CPUs give each actor more torch threads.

    Raises:
        UsageError: Ray is not installed, or ``workers`` is below 1 or above the cluster's CPUs.
        LightfitError: no Ray cluster answers at ``address``.
    """
    if workers is not None and workers < 1:
        raise UsageError(f"--workers must be >= 1, got {workers}")
    ray = _import_ray()
    if not ray.is_initialized():
        try:
            ray.init(address=address, log_to_driver=False, logging_level="WARNING")
        except (ConnectionError, RuntimeError, ValueError) as error:
            reason = (str(error).strip().splitlines() or [type(error).__name__])[0]
            raise LightfitError(f"--ray-address {address}: cannot join Ray ({reason})") from None
    node_cpus = [int(node["Resources"].get("CPU", 0)) for node in ray.nodes() if node.get("Alive")]
    cpus = sum(node_cpus)
    if workers is not None and workers > cpus:
        raise UsageError(
            f"--workers {workers}: the Ray cluster has {cpus} CPUs (each fitting actor needs one)"
        )
    workers = workers or max(1, cpus)
    return RayCluster(cpus, workers, _threads_per_actor(node_cpus, workers))


def fit_entries_on_ray(
    entries: Sequence[tuple[str, str | None]],
    options: FitOptions,
    cluster: RayCluster | None = None,
    work: Callable[[str, int], Prepared | dict] = prepare,
    notify: Callable[[str], None] | None = None,
) -> Iterator[dict]:
    """Records for the entries of ``pipeline.find_work``, fitted on a Ray cluster.

    Args:
        entries: ``(path, None)`` for a file to fit, ``(path, message)`` for an error record.
        options: what to fit (``options.readers`` is not used: the actors read).
        cluster: from :func:`connect` (default: ``connect()``, a local Ray or the one running).
        work: what reads a file (``pipeline.prepare``; tests substitute a crashing reader).
        notify: called with each notice of a worker (a fallback to the torch backend), as
            often as its records arrive; the caller says it once.

    Yields:
        one record per entry (see ``records``) in the order they are done: the error records
        of ``entries`` first, then the fitted files batch by batch; each with the file it is
        of and what was asked (``records.identified``), as locally.
    """
    cluster = cluster or connect()
    ray = _import_ray()
    asked = options.asked
    if work is prepare:
        work = reader_for(options)  # the files' projection
    for path, message in entries:
        if message is not None:
            yield identified(error_record(path, message), asked)
    paths = [path for path, message in entries if message is None]
    if not paths:
        return
    # Batches no larger than an even share, so that every actor has work.
    batch_size = max(1, min(options.batch_size, math.ceil(len(paths) / cluster.workers)))
    missing = set(paths)
    # No retries here: the batch of a dead actor is fitted again below, one file to a batch.
    for record in _run(ray, paths, options, cluster, batch_size, 0, work, notify):
        missing.discard(record["file"])
        yield identified(record, asked)
    lost = [path for path in paths if path in missing]
    if not lost:
        return
    # An actor died on one of these files: one file to a batch, so the next death is the
    # culprit's alone.
    for record in _run(ray, lost, options, cluster, 1, _WORKER_RETRIES, work, notify):
        missing.discard(record["file"])
        yield identified(record, asked)
    for path in lost:
        if path in missing:
            reason = "the Ray worker died or failed on this file (see the Ray session logs)"
            yield identified(error_record(path, f"{path}: {reason}"), asked)
