"""What the renderer lights with: a record's lights, their sizes, and its environment.

A record of ``lightfit fit`` (``records``) is in one of two modes, and the renderer draws each
as the engines do:

- **paper's mode** (no ``environment``): ambient + N lights stand for all of the panorama's
  light. Matte objects are shaded by ``model.shade`` (its GLSL mirror); glossy and metal ones
  reflect a uniform environment of radiance ``ka A`` (the ambient is all the record knows
  beyond the lights).
- **residual mode** (``"environment": {"residual": PATH, ...}``): the lights are only the
  compact sources taken out of the panorama, the residual image holds the rest of its light.
  Matte objects are shaded by the lights plus the record's ``ambient_sh`` (the residual's
  shading of the white probe, already cosine-convolved: ``sum_i c_i Y_i(n)``, ``frames``);
  glossy and metal ones reflect the residual, prefiltered by their roughness.

Each light has an angular diameter (``angle_deg``) that sizes its penumbrae and highlights;
a record without one (older records, lights of ``--lights`` fitted on the spot) gets
:data:`SUN_ANGLE_DEG`, a light the size of the sun.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any

import torch

from lightfit_torch.errors import LightfitError
from lightfit_torch.io import read_panorama
from lightfit_torch.io.layouts import to_latlong
from lightfit_torch.records import (
    LightSet,
    ambient_sh_of,
    finite_number,
    light_set_from_record,
    residual_of,
)

__all__ = [
    "SUN_ANGLE_DEG",
    "SceneLighting",
    "lighting_from_record",
    "read_residual",
    "residual_path",
]

# The angular diameter of a light whose record gives none: the sun's (a point-like source).
SUN_ANGLE_DEG = 0.53
# The sizes a light may have: below a thousandth of a degree a penumbra is a mathematical
# line; a source wider than a hemisphere is no directional light.
MIN_ANGLE_DEG, MAX_ANGLE_DEG = 1e-3, 180.0


@dataclass(frozen=True)
class SceneLighting:
    """A record's lights as the renderer takes them.

    Attributes:
        lights: ambient + N directional lights, world frame (``frames``).
        angles_deg: (N,) float32 angular diameter of the source each light stands for.
        ambient_sh: (9, 3) float32 SH coefficients of the shaded probe radiance of everything
            but the lights (residual mode), or None: the paper's mode, ``ka A`` stands for it.
        residual: (H, 2H, 3) float32 latlong residual environment (residual mode), or None.
    """

    lights: LightSet
    angles_deg: torch.Tensor
    ambient_sh: torch.Tensor | None = None
    residual: torch.Tensor | None = None

    @classmethod
    def of_lights(cls, lights: LightSet, angles_deg: torch.Tensor | None = None) -> SceneLighting:
        """The paper's mode: ``lights`` alone, each ``angles_deg`` across (default the sun's)."""
        n_lights = lights.directions.shape[0]
        if angles_deg is None:
            angles_deg = torch.full((n_lights,), SUN_ANGLE_DEG)
        return cls(lights, _checked_angles(angles_deg, n_lights))

    @property
    def residual_mode(self) -> bool:
        return self.residual is not None


def _checked_angles(angles_deg: torch.Tensor, n_lights: int) -> torch.Tensor:
    angles = torch.as_tensor(angles_deg, dtype=torch.float32).reshape(-1)
    if angles.shape[0] != n_lights:
        raise LightfitError(f"expected {n_lights} light sizes, got {angles.shape[0]}")
    if not bool(((angles >= MIN_ANGLE_DEG) & (angles <= MAX_ANGLE_DEG)).all()):
        raise LightfitError(
            f"expected light sizes from {MIN_ANGLE_DEG:g} to {MAX_ANGLE_DEG:g} degrees, "
            f"got {[round(float(a), 4) for a in angles]}"
        )
    return angles


def _angles_of(record: dict, where: str) -> torch.Tensor:
    angles = []
    for k, light in enumerate(record["lights"]):
        angle = light.get("angle_deg", SUN_ANGLE_DEG)
        if not finite_number(angle) or not MIN_ANGLE_DEG <= angle <= MAX_ANGLE_DEG:
            raise LightfitError(
                f"{where}: light {k} 'angle_deg' must be a number of degrees from "
                f"{MIN_ANGLE_DEG:g} to {MAX_ANGLE_DEG:g}"
            )
        angles.append(float(angle))
    return torch.tensor(angles, dtype=torch.float32)


def _ambient_sh_of(record: dict, where: str) -> torch.Tensor:
    rows = ambient_sh_of(record, where)
    if rows is None:
        raise LightfitError(f"{where}: residual mode needs 'ambient_sh', 9 rows of 3 numbers")
    return torch.tensor(rows, dtype=torch.float32)


def residual_path(record: dict, where: str, records_path: str | None) -> str:
    """The file of a residual-mode record's residual: as written when absolute, else taken
    from the records file's folder, else from the current directory (the rule of the record's
    ``file``).

    Raises:
        LightfitError: the record names no residual, or no such file is found.
    """
    path = residual_of(record, where)
    if path is None:
        raise LightfitError(f"{where}: 'environment' needs 'residual', the residual's path")
    if os.path.isabs(path):
        return path
    candidates = [path]
    if records_path is not None:
        candidates.insert(0, os.path.join(os.path.dirname(os.path.abspath(records_path)), path))
    for candidate in candidates:
        if os.path.isfile(candidate):
            return candidate
    raise LightfitError(f"{where}: residual {path}: no such file")


def read_residual(path: str, projection: str = "auto") -> torch.Tensor:
    """The residual image of a record, resampled to latlong: (H, 2H, 3) float32."""
    panorama = read_panorama(path, projection)
    return to_latlong(panorama.pixels, panorama.projection)


def lighting_from_record(
    record: Any, where: str = "record", records_path: str | None = None
) -> SceneLighting:
    """Check a record (``records.light_set_from_record``, then the fields of sizes and
    residual mode) and return what the renderer lights with; a residual-mode record's
    residual image is read (its path resolved as :func:`_residual_path` says).

    Raises:
        LightfitError: a missing or malformed field, or an unreadable residual: one line.
    """
    lights = light_set_from_record(record, where)
    angles = _angles_of(record, where)
    if "environment" not in record:
        return SceneLighting(lights, angles)
    ambient_sh = _ambient_sh_of(record, where)
    path = residual_path(record, where, records_path)
    projection = record.get("projection", "auto")
    residual = read_residual(path, projection if isinstance(projection, str) else "auto")
    return SceneLighting(lights, angles, ambient_sh, residual)
