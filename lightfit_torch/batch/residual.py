"""Residual mode of ``lightfit fit --residual DIR``: each panorama split into its compact
sources, as lights, and a residual environment written to ``DIR`` (``split`` says what a source
is and how the residual is made).

A run names every residual before it reads a file (:class:`ResidualNames`, the rule of the
engine exports: ``studio.exr`` becomes ``DIR/studio.exr``, the next panorama of that stem
``DIR/studio-2.exr``), so that names do not depend on which reader finishes first; a reader
process then reads the panorama whole, splits it, writes the residual (to a hidden temporary
name, renamed into place) and returns the finished record (:func:`prepare_residual`): the
pixels never leave the reader, and nothing is left to fit in the fitting process.
"""

from __future__ import annotations

import os
import secrets
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from lightfit_torch.engines import file_stem
from lightfit_torch.errors import LightfitError
from lightfit_torch.frames import probe_normals
from lightfit_torch.io import read_panorama, write_exr
from lightfit_torch.limits import AUTO_PROJECTION, FITTING_FACES
from lightfit_torch.records import BLACK_PANORAMA, error_record, file_identity, fit_record
from lightfit_torch.split import residual_lights

__all__ = [
    "CLIPPED_WARNING",
    "RESIDUAL_COMPRESSION",
    "ResidualJob",
    "ResidualNames",
    "prepare_residual",
]

# Lossless, and the fastest of the lossless codecs on these panoramas for half and float
# alike (1K: 50 ms against zip's 65 to 125 ms, for files 10 % smaller than zip's).
RESIDUAL_COMPRESSION = "piz"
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
    """Read one panorama whole, split it, write its residual: its record, or an error record.

    Runs in a reader process. The residual is written as OpenEXR in the input's pixel type
    (half stays half; float, and an RGBE input, as float), at the input's size, lossless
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
        panorama = read_panorama(path, projection)
    except LightfitError as error:
        return error_record(path, str(error))
    except MemoryError:
        return error_record(path, f"{path}: not enough memory to read this panorama")
    if panorama.projection != "latlong":
        return error_record(
            path, f"{path}: --residual splits latlong panoramas only, this one is "
            f"{panorama.projection}",
        )  # fmt: skip
    half = panorama.pixel_type == "half"
    pixels = panorama.pixels.half() if half else panorama.pixels  # exact: read from half
    height, width, _ = pixels.shape
    lights = residual_lights(pixels, max_sources, ka, probe_normals(probe_faces))
    try:
        _write_residual(job.residual, lights.split.residual, half)
    except LightfitError as error:
        return error_record(path, str(error))
    sources = lights.split.sources
    sizes = [
        {"angle_deg": s.angle_deg, "solid_angle_sr": s.solid_angle_sr}
        | ({"clipped": True} if s.clipped else {})
        for s in sources
    ]
    warnings = list(panorama.warnings)
    if not bool(panorama.pixels.gt(0).any()):
        warnings.append(BLACK_PANORAMA)
    warnings += [CLIPPED_WARNING.format(k + 1) for k, s in enumerate(sources) if s.clipped]
    return fit_record(
        path, width, height, ka, lights.ambient, lights.directions, lights.radiance,
        lights.rel_rmse, lights.rel_rmse_dense, 0, True, warnings, panorama.projection,
        sizes=sizes, ambient_sh=lights.ambient_sh,
        environment={"residual": job.residual, "light_share": lights.light_share},
        lights_requested=lights_requested if lights_requested is not None else len(sources),
    )  # fmt: skip


def _write_residual(target: str, pixels: torch.Tensor, half: bool) -> None:
    """Write the residual to a hidden temporary beside ``target``, then rename it there: a
    reader stopped mid-file leaves no half-written residual under the name."""
    path = Path(target)
    temporary = path.with_name(f".{path.name}.{os.getpid()}-{secrets.token_hex(4)}.tmp.exr")
    try:
        write_exr(temporary, pixels.float(), half=half, compression=RESIDUAL_COMPRESSION)
        os.replace(temporary, path)
    except OSError as error:
        raise LightfitError(f"{target}: cannot write the residual ({error.strerror})") from None
    finally:
        temporary.unlink(missing_ok=True)
