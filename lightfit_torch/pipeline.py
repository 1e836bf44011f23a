"""From panorama files to records: reading, probe radiances, batched fitting, in input order.

The whole flow of the package in one place, used by the ``lightfit fit`` command, the
benchmarks and any Python user::

    for record in fit_files(["studio.exr", "library/"], FitOptions(n_lights=4)):
        print(records.dumps(record))

A file that cannot be read or fitted yields an error record in its place; the run goes on.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import torch

from lightfit_torch.errors import LightfitError, UsageError
from lightfit_torch.fit import fit_lights
from lightfit_torch.frames import probe_normals
from lightfit_torch.ibl import probe_radiance
from lightfit_torch.io import Panorama, find_panoramas, read_panorama
from lightfit_torch.records import error_record, fit_record

__all__ = ["FitOptions", "find_work", "fit_entries", "fit_files", "fit_panoramas"]


@dataclass(frozen=True)
class FitOptions:
    """What to fit and how.

    Attributes:
        n_lights: N directional lights per panorama (>= 1).
        ka: ambient coefficient of the renderer that will use the lights (>= 0).
        probe_faces: faces of the probe icosphere (20 * 4**k; the paper's 320).
        batch_size: panoramas fitted together in one batch.
        readers: threads reading files ahead of the fit (default: the CPU count).
    """

    n_lights: int = 4
    ka: float = 1.0
    probe_faces: int = 320
    batch_size: int = 64
    readers: int | None = None

    def __post_init__(self) -> None:
        if (
            isinstance(self.n_lights, bool)
            or not isinstance(self.n_lights, int)
            or self.n_lights < 1
        ):
            raise UsageError(f"--lights must be a whole number >= 1, got {self.n_lights}")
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


def _read(path: str) -> Panorama | dict:
    try:
        return read_panorama(path)
    except LightfitError as error:
        return error_record(path, str(error))
    except MemoryError:
        return error_record(path, f"{path}: not enough memory to read this panorama")


def fit_panoramas(
    panoramas: Sequence[Panorama], options: FitOptions, normals: torch.Tensor | None = None
) -> list[dict]:
    """Fit a batch of read panoramas; one record each, in order.

    Args:
        panoramas: panoramas as returned by ``io.read_panorama`` (any sizes).
        options: what to fit.
        normals: (P, 3) probe normals; default ``probe_normals(options.probe_faces)``.
    """
    if not panoramas:
        return []
    normals = probe_normals(options.probe_faces) if normals is None else normals
    targets = torch.cat([probe_radiance(p.pixels[None], normals) for p in panoramas])
    fit = fit_lights(targets, normals, options.n_lights, options.ka)
    out = []
    for i, panorama in enumerate(panoramas):
        height, width = panorama.pixels.shape[:2]
        out.append(
            fit_record(
                panorama.path,
                width,
                height,
                options.ka,
                fit.ambient[i],
                fit.directions[i],
                fit.radiance[i],
                float(fit.rel_rmse[i]),
                int(fit.iterations[i]),
                bool(fit.converged[i]),
                panorama.warnings,
            )  # fmt: skip
        )
    return out


def _fit_or_explain(
    panoramas: Sequence[Panorama], options: FitOptions, normals: torch.Tensor
) -> list[dict]:
    """Fit a batch; should it fail, fit one by one so only the culprit gets an error record."""
    try:
        return fit_panoramas(panoramas, options, normals)
    except (LightfitError, RuntimeError, MemoryError):
        if len(panoramas) == 1:
            path = panoramas[0].path
            return [error_record(path, f"{path}: the fit failed on this panorama")]
        return [record for p in panoramas for record in _fit_or_explain([p], options, normals)]


def _in_order_reads(paths: Iterable[str], readers: int, window: int) -> Iterator[Panorama | dict]:
    """Read files on a thread pool, at most ``window`` ahead, yielding in input order."""
    pending = []
    with ThreadPoolExecutor(max_workers=readers) as pool:
        for path in paths:
            pending.append(pool.submit(_read, path))
            if len(pending) >= window:
                yield pending.pop(0).result()
        for future in pending:
            yield future.result()


def find_work(paths: Sequence[str], skip: Iterable[str] = ()) -> list[tuple[str, str | None]]:
    """The files a run will fit, in input order: ``io.find_panoramas`` less those in ``skip``.

    Returns:
        ``(path, None)`` for a file to fit, ``(path, message)`` for a path that gets an error
        record (missing, or a directory without panoramas).
    """
    done = set(skip)
    return [entry for entry in find_panoramas(paths) if entry[0] not in done]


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


def fit_entries(entries: Sequence[tuple[str, str | None]], options: FitOptions) -> Iterator[dict]:
    """Records for the entries of :func:`find_work`, one each, in their order."""
    normals = probe_normals(options.probe_faces)
    readers = options.readers or os.cpu_count() or 1
    errors = {path: message for path, message in entries if message is not None}
    readable = [path for path, message in entries if message is None]
    reads = _in_order_reads(readable, readers, window=max(2 * readers, options.batch_size))

    batch: list[tuple[int, Panorama]] = []
    slots: list[dict | None] = []

    def flush() -> Iterator[dict]:
        fitted = _fit_or_explain([p for _, p in batch], options, normals)
        for (slot, _), record in zip(batch, fitted, strict=True):
            slots[slot] = record
        batch.clear()
        yield from (record for record in slots if record is not None)
        slots.clear()

    for path, message in entries:
        if message is not None:
            slots.append(error_record(path, errors[path]))
            if not batch:
                yield from flush()
            continue
        item = next(reads)
        if isinstance(item, dict):
            slots.append(item)
            if not batch:
                yield from flush()
            continue
        slots.append(None)
        batch.append((len(slots) - 1, item))
        if len(batch) >= options.batch_size:
            yield from flush()
    if slots:
        yield from flush()
