"""What every export holds: one record's ambient, lights and panorama, checked once.

The writers (``gltf``, ``usd``, ``threejs``, ``blender``) turn an :class:`ExportScene` into
file contents; they do no checking of their own.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from lightfit_torch.engines.conventions import UNIT_FACTORS
from lightfit_torch.errors import LightfitError, UsageError
from lightfit_torch.records import light_set_from_record

__all__ = ["ExportLight", "ExportScene", "NoLightsError", "scene_from_record"]

Vector = tuple[float, float, float]


class NoLightsError(LightfitError):
    """A record of no light: the ambient alone (``--lights auto`` chooses N = 0 for a uniform
    panorama), or an all-black panorama's (ambient and every light zero). An engine file is
    made of lights, so it is left out, with a note."""


@dataclass(frozen=True)
class ExportLight:
    """One directional light of a record.

    Attributes:
        direction: (3,) unit vector towards the light, lightfit's frame (+Y up).
        rgb: (3,) linear radiance a white surface facing the light receives (irradiance / pi).
    """

    direction: Vector
    rgb: Vector


@dataclass(frozen=True)
class ExportScene:
    """Ambient + N directional lights of one panorama, in lightfit's frame and units.

    Attributes:
        name: the panorama's file stem, for naming objects in the file.
        panorama: the record's ``file``, as the fit found it.
        panorama_ref: that file relative to the folder the export goes to (POSIX slashes),
            for the formats that point at the panorama.
        ambient: (3,) ambient RGB radiance; a white surface receives ``ka * ambient``.
        ka: the ambient coefficient of the fit.
        lights: the lights, brightest first.
        units: ``relative`` or ``photometric``; ``unit_factor`` is its k.
        record: the record itself, carried into the file's metadata.
    """

    name: str
    panorama: str
    panorama_ref: str
    ambient: Vector
    ka: float
    lights: tuple[ExportLight, ...]
    units: str
    unit_factor: float
    record: dict[str, Any]


def _vector(values: Any) -> Vector:
    x, y, z = (float(v) for v in values)
    return (x, y, z)


def scene_from_record(record: Any, where: str, units: str, out_dir: str | Path) -> ExportScene:
    """Check one fit record and gather what the exports need.

    Args:
        record: a parsed record of ``lightfit fit`` (not an error record).
        where: how to name the record in messages (``lights.jsonl:3``).
        units: ``relative`` or ``photometric``.
        out_dir: the folder the file is written to (``panorama_ref`` is relative to it; a
            relative ``file`` in the record is taken from the current directory).

    Raises:
        NoLightsError: a record of no light, or of lights and ambient all zero.
        LightfitError: a malformed record, in one line.
    """
    if units not in UNIT_FACTORS:
        raise UsageError(f"unknown --units {units!r} (expected {', '.join(UNIT_FACTORS)})")
    lights = light_set_from_record(record, where)
    if lights.directions.shape[0] == 0:
        raise NoLightsError(f"{where}: holds no lights")
    if not (lights.ambient.any() or lights.radiance.any()):
        raise NoLightsError(f"{where}: its ambient and every light are zero (a black panorama)")
    file = record.get("file")
    if not isinstance(file, str) or not file:
        raise LightfitError(f"{where}: expected 'file' to name the panorama")
    directions = [light["direction"] for light in record["lights"]]
    rgbs = [light["rgb"] for light in record["lights"]]
    exported = []
    for direction, rgb in zip(directions, rgbs, strict=True):
        d = _vector(direction)
        norm = math.sqrt(sum(c * c for c in d))
        exported.append(ExportLight(direction=_vector(c / norm for c in d), rgb=_vector(rgb)))
    panorama_ref = os.path.relpath(os.path.abspath(file), os.path.abspath(out_dir))
    return ExportScene(
        name=Path(file).stem or "panorama",
        panorama=file,
        panorama_ref=Path(panorama_ref).as_posix(),
        ambient=_vector(record["ambient"]),
        ka=float(record["ka"]),
        lights=tuple(exported),
        units=units,
        unit_factor=UNIT_FACTORS[units],
        record=record,
    )
