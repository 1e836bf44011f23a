"""What every export holds: one record's lights, ambient, environment and panorama, checked once.

The writers (``gltf``, ``usd``, ``threejs``, ``blender``) turn an :class:`ExportScene` into
file contents; they do no checking of their own.

Two kinds of record (README, "Lights into engines"):

- the paper's mode (no ``environment``): ambient + lights stand for all of the panorama's
  light; ``ambient_sh``, where the record has it, is the same non-light part as 9 spherical
  harmonics of the probe's shading;
- residual mode (``environment.residual`` names an OpenEXR file): the lights stand only for
  the compact sources taken out of the panorama and the residual image holds the rest, so
  lights + IBL(residual) = IBL(panorama). Such a record may hold no light at all (an
  overcast sky): it is still a scene, lit by its residual alone.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from lightfit_torch.engines.conventions import SUN_ANGLE_DEG, UNIT_FACTORS
from lightfit_torch.errors import LightfitError, UsageError
from lightfit_torch.records import (
    ambient_sh_of,
    finite_number,
    light_set_from_record,
    residual_of,
)
from lightfit_torch.split import MAX_SOURCE_DEG

__all__ = ["ExportLight", "ExportScene", "NoLightsError", "scene_from_record"]

Vector = tuple[float, float, float]


class NoLightsError(LightfitError):
    """A record of the paper's mode with no light: the ambient alone (``--lights auto``
    chooses N = 0 for a uniform panorama), or an all-black panorama's (ambient and every
    light zero). Such an engine file would hold nothing the panorama does not, so it is left
    out, with a note. A residual-mode record is never one: its residual lights it."""


@dataclass(frozen=True)
class ExportLight:
    """One directional light of a record.

    Attributes:
        direction: (3,) unit vector towards the light, lightfit's frame (+Y up).
        rgb: (3,) linear radiance a white surface facing the light receives (irradiance / pi).
        angle_deg: angular diameter of the source the light stands for, degrees (the
            record's ``angle_deg``; records without one get the sun's, 0.53).
        solid_angle_sr: that source's solid angle, steradians (None where the record has
            none).
        clipped: the source's pixels were saturated: ``rgb`` is a lower bound.
    """

    direction: Vector
    rgb: Vector
    angle_deg: float = SUN_ANGLE_DEG
    solid_angle_sr: float | None = None
    clipped: bool = False

    @property
    def lamp_angle_deg(self) -> float:
        """The angular diameter a sized lamp (USD's ``inputs:angle``, Blender's Sun
        ``angle``) is given: ``angle_deg`` where the source is compact, at most
        ``split.MAX_SOURCE_DEG`` (a disc that small shades like the fitted directional light
        up to O(r^2) near its terminator), else the sun's 0.53 degrees. A light of the
        paper's mode that stands for a broad part of the panorama (``angle_deg`` up to 180)
        was fitted as a direction: a lamp of that size would shade otherwise (Cycles, city's
        lights of 75 to 93 degrees: 8.7 % from the true IBL against 4.1 % at 0.53)."""
        return self.angle_deg if self.angle_deg <= MAX_SOURCE_DEG else SUN_ANGLE_DEG


@dataclass(frozen=True)
class ExportScene:
    """Lights, ambient and environment of one panorama, in lightfit's frame and units.

    Attributes:
        name: the panorama's file stem, for naming objects in the file.
        panorama: the record's ``file``, as the fit found it.
        panorama_ref: that file relative to the folder the export goes to (POSIX slashes),
            for the formats that point at the panorama.
        ambient: (3,) ambient RGB radiance; a white surface receives ``ka * ambient``. In
            residual mode the residual's constant part, for targets without IBL.
        ka: the ambient coefficient of the fit.
        lights: the lights, brightest first (none possible in residual mode).
        units: ``relative`` or ``photometric``; ``unit_factor`` is its k.
        record: the record itself, carried into the file's metadata.
        ambient_sh: (9,) rows of (3,) RGB: coefficients c_i of ``frames.sh_basis`` with
            which the white probe's shading is lights + sum_i c_i Y_i(n), lightfit's frame;
            None where the record has none.
        residual: the record's ``environment.residual`` as written (None: the paper's mode).
        residual_ref: that file relative to the export's folder, like ``panorama_ref``.
        light_share: the record's ``environment.light_share`` (the lights' share of the
            diffuse light), None where absent.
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
    ambient_sh: tuple[Vector, ...] | None = None
    residual: str | None = None
    residual_ref: str | None = None
    light_share: float | None = None

    @property
    def residual_mode(self) -> bool:
        """Whether the lights stand beside a residual environment (else the paper's mode)."""
        return self.residual is not None


def _vector(values: Any) -> Vector:
    x, y, z = (float(v) for v in values)
    return (x, y, z)


def _relative_to(file: str, out_dir: str | Path) -> str:
    """``file`` (relative ones from the current directory) relative to ``out_dir``, POSIX."""
    return Path(os.path.relpath(os.path.abspath(file), os.path.abspath(out_dir))).as_posix()


def _light(light: dict[str, Any], index: int, where: str) -> ExportLight:
    """One record light with its optional size fields checked."""
    d = _vector(light["direction"])
    norm = math.sqrt(sum(c * c for c in d))
    angle = light.get("angle_deg", SUN_ANGLE_DEG)
    if not finite_number(angle) or not 0.0 < angle <= 360.0:
        raise LightfitError(f"{where}: expected light {index} 'angle_deg' in (0, 360] degrees")
    solid_angle = light.get("solid_angle_sr")
    if solid_angle is not None and (
        not finite_number(solid_angle) or not 0.0 <= solid_angle <= 4 * math.pi
    ):
        raise LightfitError(f"{where}: expected light {index} 'solid_angle_sr' in [0, 4 pi]")
    clipped = light.get("clipped", False)
    if not isinstance(clipped, bool):
        raise LightfitError(f"{where}: expected light {index} 'clipped' to be true or false")
    return ExportLight(
        direction=_vector(c / norm for c in d),
        rgb=_vector(light["rgb"]),
        angle_deg=float(angle),
        solid_angle_sr=None if solid_angle is None else float(solid_angle),
        clipped=clipped,
    )


def _ambient_sh(record: dict[str, Any], where: str) -> tuple[Vector, ...] | None:
    rows = ambient_sh_of(record, where)
    return None if rows is None else tuple(_vector(row) for row in rows)


def _environment(record: dict[str, Any], where: str) -> tuple[str | None, float | None]:
    """The residual's path and the lights' share, or (None, None) in the paper's mode."""
    residual = residual_of(record, where)
    options = record.get("options")
    if residual is None:
        if isinstance(options, dict) and options.get("residual") is True:
            raise LightfitError(f"{where}: a residual-mode record needs 'environment.residual'")
        return None, None
    share = record["environment"].get("light_share")
    if share is not None and not finite_number(share):
        raise LightfitError(f"{where}: expected 'environment.light_share' to be a number")
    return residual, None if share is None else float(share)


def scene_from_record(record: Any, where: str, units: str, out_dir: str | Path) -> ExportScene:
    """Check one fit record and gather what the exports need.

    Args:
        record: a parsed record of ``lightfit fit`` (not an error record), of either mode.
        where: how to name the record in messages (``lights.jsonl:3``).
        units: ``relative`` or ``photometric``.
        out_dir: the folder the file is written to (``panorama_ref`` and ``residual_ref``
            are relative to it; relative paths in the record are taken from the current
            directory).

    Raises:
        NoLightsError: a paper-mode record of no light, or of lights and ambient all zero.
        LightfitError: a malformed record, in one line.
    """
    if units not in UNIT_FACTORS:
        raise UsageError(f"unknown --units {units!r} (expected {', '.join(UNIT_FACTORS)})")
    lights = light_set_from_record(record, where)
    residual, light_share = _environment(record, where)
    if residual is None:
        if lights.directions.shape[0] == 0:
            raise NoLightsError(f"{where}: holds no lights")
        if not (lights.ambient.any() or lights.radiance.any()):
            raise NoLightsError(f"{where}: its ambient and every light are zero (a black panorama)")
    file = record.get("file")
    if not isinstance(file, str) or not file:
        raise LightfitError(f"{where}: expected 'file' to name the panorama")
    exported = tuple(_light(light, k, where) for k, light in enumerate(record["lights"]))
    return ExportScene(
        name=Path(file).stem or "panorama",
        panorama=file,
        panorama_ref=_relative_to(file, out_dir),
        ambient=_vector(record["ambient"]),
        ka=float(record["ka"]),
        lights=exported,
        units=units,
        unit_factor=UNIT_FACTORS[units],
        record=record,
        ambient_sh=_ambient_sh(record, where),
        residual=residual,
        residual_ref=None if residual is None else _relative_to(residual, out_dir),
        light_share=light_share,
    )
