"""Residual mode of ``lightfit fit --residual DIR``: each panorama split into its compact
sources, as lights, and a residual environment written to ``DIR`` (``split`` says what a source
is and how the residual is made).

A run names every residual before it reads a file (:class:`ResidualNames`, the rule of the
engine exports: ``studio.exr`` becomes ``DIR/studio.exr``, the next panorama of that stem
``DIR/studio-2.exr``), so that names do not depend on which reader finishes first; a reader
process then splits the panorama (read whole, or streamed if large), writes the residual a
block of rows at a time (to a hidden temporary name, renamed into place) and returns the
finished record (:func:`prepare_residual`): the pixels never leave the reader, and nothing is
left to fit in the fitting process.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from lightfit_torch.engines import file_stem
from lightfit_torch.errors import LightfitError
from lightfit_torch.frames import probe_normals
from lightfit_torch.io import ExrRows, open_panorama, temporary_beside
from lightfit_torch.limits import AUTO_PROJECTION, FITTING_FACES
from lightfit_torch.records import BLACK_PANORAMA, error_record, file_identity, fit_record
from lightfit_torch.split import Strips, memory_strips, residual_strips

__all__ = [
    "CLIPPED_WARNING",
    "RESIDUAL_COMPRESSION",
    "ResidualJob",
    "ResidualNames",
    "WHOLE_PIXELS",
    "prepare_residual",
]

# Lossless, and the fastest of the lossless codecs on these panoramas for half and float
# alike (1K: 50 ms against zip's 65 to 125 ms, for files 10 % smaller than zip's).
RESIDUAL_COMPRESSION = "piz"
# The largest panorama read whole (8 Mi pixels, 4096 x 2048: about 100 MB as float32); a
# larger one is streamed in four passes.
WHOLE_PIXELS = 4096 * 2048
# The note on a record with a clipped light ({} is the light's number, from 1).
CLIPPED_WARNING = (
    "light {} stands for a clipped source (a plateau of saturated pixels): its radiance is a "
    "lower bound"
)


@dataclass(frozen=True)
class ResidualJob:
    """One panorama of a residual-mode run: its path and where its residual goes."""

    path: str
    residual: str

    def __str__(self) -> str:
        return self.path


class ResidualNames:
    """Names the residuals of a run in ``folder``, one per panorama, each distinct.

    ``STEM.exr`` after the panorama's stem (``engines.file_stem``), ``STEM-2.exr`` and so on
    for a name already given in this run (compared case-insensitively) or already in the
    folder: a file there is never replaced, unless an earlier record of the same panorama
    names it as its residual (``made``: this tool wrote it, for this panorama), and never
    when it is a panorama of the run (``inputs``), however its path is spelled.

    Args:
        folder: the residuals' folder (``--residual DIR``).
        made: the records of an earlier run of the same output (``--resume``, ``--force``).
        inputs: the panoramas of the run.
    """

    def __init__(
        self,
        folder: str | os.PathLike[str],
        made: Iterable[dict[str, Any]] = (),
        inputs: Iterable[str] = (),
    ) -> None:
        self.folder = Path(folder)
        self._taken: set[str] = set()
        self._inputs = {file_identity(path) for path in inputs}
        self._made: dict[str, str] = {}  # the residual's file -> the panorama it is of
        for record in made:
            residual = (record.get("environment") or {}).get("residual")
            if isinstance(residual, str) and isinstance(record.get("path"), str):
                self._made[file_identity(residual)] = record["path"]

    def name(self, path: str) -> str:
        """Where the residual of panorama ``path`` goes (as a path to write, ``DIR/NAME``)."""
        base, number = file_stem(Path(path).stem), 1
        identity = file_identity(path)
        while True:
            name = f"{base}.exr" if number == 1 else f"{base}-{number}.exr"
            target = self.folder / name
            made = self._made.get(file_identity(target)) == identity
            free = (not os.path.lexists(target) or made) and file_identity(
                target
            ) not in self._inputs
            if name.casefold() not in self._taken and free:
                self._taken.add(name.casefold())
                return str(target)
            number += 1

    def jobs(self, paths: Sequence[str]) -> list[ResidualJob]:
        """A :class:`ResidualJob` for every path, named in order."""
        return [ResidualJob(path, self.name(path)) for path in paths]


def prepare_residual(
    job: ResidualJob,
    probe_faces: int = FITTING_FACES,
    projection: str = AUTO_PROJECTION,
    ka: float = 1.0,
    max_sources: int | None = None,
    lights_requested: int | None = None,
) -> dict[str, Any]:
    """Split one panorama, write its residual: its record, or an error record.

    Runs in a reader process. A panorama of up to :data:`WHOLE_PIXELS` pixels is read once,
    whole; a larger one is streamed a block of rows at a time, four times (``split``'s three
    passes and the residual's), so memory stays bounded whatever its size. The residual is
    written as OpenEXR a block of rows at a time, in the input's pixel type (half stays half;
    float, and an RGBE input, as float), at the input's size, lossless
    (:data:`RESIDUAL_COMPRESSION`). Only latlong panoramas are split.

    Args:
        job: the panorama and its residual's path.
        probe_faces: the probe ``rel_rmse`` is measured on.
        projection: the file's layout, as for ``io.open_panorama``.
        ka: the ambient coefficient the record's ``ambient`` is for.
        max_sources: ``--lights N``: at most N sources; None (``auto``): all that qualify.
        lights_requested: the record's ``lights_requested`` (N, or None: the lights found).
    """
    path = job.path
    try:
        with open_panorama(path, projection) as reader:
            layout, pixel_type = reader.projection, reader.pixel_type
            height, width, warnings = reader.height, reader.width, reader.warnings
            if layout != "latlong":
                return error_record(
                    path, f"{path}: --residual splits latlong panoramas only, this one is {layout}"
                )
            half = pixel_type == "half"
            dtype = torch.float16 if half else torch.float32
            whole = height * width <= WHOLE_PIXELS
            if whole:  # read now, from the file already open
                pixels = reader.read().pixels.to(dtype)  # exact: a half file's values are halves
        strips = memory_strips(pixels) if whole else _file_strips(path, layout, dtype, warnings)
        temporary = temporary_beside(job.residual)
        try:
            with ExrRows(temporary, width, height, half, RESIDUAL_COMPRESSION) as out:
                lights = residual_strips(
                    strips, height, width, dtype, max_sources, ka, probe_normals(probe_faces),
                    sink=lambda row, rows: out.write(rows),
                )  # fmt: skip
            os.replace(temporary, job.residual)
        except OSError as error:
            raise LightfitError(
                f"{job.residual}: cannot write the residual ({error.strerror})"
            ) from None
        finally:
            temporary.unlink(missing_ok=True)
    except LightfitError as error:
        return error_record(path, str(error))
    except MemoryError:
        return error_record(path, f"{path}: not enough memory to read this panorama")
    sources = lights.split.sources
    sizes = [
        {"angle_deg": s.angle_deg, "solid_angle_sr": s.solid_angle_sr}
        | ({"clipped": True} if s.clipped else {})
        for s in sources
    ]
    warnings = list(warnings)
    if not sources and float(lights.ambient.sum()) == 0.0 and lights.rel_rmse_dense == 0.0:
        warnings.append(BLACK_PANORAMA)
    warnings += [CLIPPED_WARNING.format(k + 1) for k, s in enumerate(sources) if s.clipped]
    return fit_record(
        path, width, height, ka, lights.ambient, lights.directions, lights.radiance,
        lights.rel_rmse, lights.rel_rmse_dense, 0, True, warnings, layout,
        sizes=sizes, ambient_sh=lights.ambient_sh,
        environment={"residual": job.residual, "light_share": lights.light_share},
        lights_requested=lights_requested if lights_requested is not None else len(sources),
    )  # fmt: skip


def _file_strips(path: str, projection: str, dtype: torch.dtype, warnings: list[str]) -> Strips:
    """:data:`split.Strips` that read the file anew for every pass, its blocks of whole rows
    as (n, W, 3) ``dtype`` (a file stored by columns is read whole instead: it has no rows to
    stream). The first pass's notes (clamped pixels) go to ``warnings``."""
    passes = 0

    def strips() -> Iterator[tuple[int, torch.Tensor]]:
        nonlocal passes
        passes += 1
        with open_panorama(path, projection) as reader:
            for block in reader.blocks():
                if block.col != 0 or block.planes.shape[2] != reader.width:
                    raise LightfitError(
                        f"{path}: stored by columns, too large to split whole "
                        f"({reader.width} x {reader.height})"
                    )
                yield block.row, torch.from_numpy(block.planes).permute(1, 2, 0).to(dtype)
            if passes == 1:
                warnings[:] = reader.warnings

    return strips
