"""Units, light orientations and panorama rotations of every export target, derived once.

Convention:
    lightfit's frame (``lightfit_torch.frames``): right-handed, +Y up, the panorama's centre
    column (u = 0.5) looks towards -Z and u = 0.75 towards +X. A record's ``direction`` points
    from the surface **towards** the light; every engine here orients a directional light by
    the way its light **travels**, ``-direction``, along the light's local -Z axis (glTF,
    USD, Blender; three.js by position and target).

    Units: a light's ``rgb`` is the radiance it gives a white Lambertian surface facing it,
    i.e. its irradiance over pi. The engines state the irradiance (illuminance) on that
    surface, so ``intensity = pi * max(rgb) * k`` and ``color = rgb / max(rgb)`` (colours are
    0..1 in glTF and USD), with k = 1 for ``relative`` units (the panorama's own) and
    k = 683 lm/W for ``photometric`` ones (pixel values read as W / (sr m^2)). The panorama
    and the ambient are scaled by the same k, so the picture keeps its balance.

    Panorama rotations: each engine's equirectangular mapping puts the image centre
    elsewhere; the rotation below turns the engine's lookup so that a pixel lands where
    lightfit's frame puts it, the same frame the lights are written in:

    - USD (OpenEXR latlong): centre towards +Z, u = 0.25 towards +X; ours -Z and -X, so the
      dome is turned 180 degrees about +Y.
    - three.js (``equirectUv``): centre towards +X, u = 0.75 towards +Z. Its
      ``environmentRotation`` / ``backgroundRotation`` turn the panorama itself: +90 degrees
      about +Y carries the centre from +X to our -Z (and +Z to our +X). Settled by a WebGL
      render (``tests/test_engines.py``): -90 degrees, the reading of ``equirectUv`` as the
      turn of the lookup vector, showed the opposite side.
    - Blender: Z-up. Our frame enters Blender by +90 degrees about +X, (x, y, z) ->
      (x, -z, y) (the glTF importer's change of axes); its equirect centre faces +X and
      u = 0.75 faces -Y, ours (there) +Y and +X, so the Mapping node turns the lookup by
      -90 degrees about +Z.

    Ambient spherical harmonics: a record's ``ambient_sh`` holds the coefficients c_i of the
    white probe's **shading** (irradiance / pi) in the basis of ``frames.sh_basis`` (Y_0 ..
    Y_8: 1; y, z, x; xy, yz, 3z^2 - 1, xz, x^2 - y^2, with their constants). An environment of
    **radiance** sum_i L_i Y_i shades that probe by sum_i (A_l / pi) L_i Y_i (Ramamoorthi and
    Hanrahan: the clamped cosine's lobe factors A_0 = pi, A_1 = 2 pi / 3, A_2 = pi / 4), so
    the radiance coefficients are ``L_i = c_i / (A_l / pi)``: c_0, 3/2 c_1..3, 4 c_4..8
    (:func:`radiance_sh`). three.js's ``SphericalHarmonics3`` holds radiance coefficients in
    this very order, with these constants, in the same frame (+Y up, right-handed, no turn),
    and ``LightProbe`` convolves them at shading time (``shGetIrradianceAt``: 0.886227 =
    pi Y_0, 2 * 0.511664 = (2 pi / 3) 0.488603, ...), then its Lambertian BRDF divides by pi.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from lightfit_torch.limits import UNITS

__all__ = [
    "BLENDER_MAPPING_ROTATION_DEG",
    "SUN_ANGLE_DEG",
    "THREE_ENVIRONMENT_ROTATION",
    "LAMBERT_BAND_FACTORS",
    "SH_BAND",
    "UNIT_FACTORS",
    "USD_DOME_ROTATE_Y_DEG",
    "radiance_sh",
    "split_color",
    "to_blender_axes",
    "travel_quaternion",
    "unit_factor",
]

# k per --units (``limits.UNITS``): relative keeps the panorama's units; photometric turns W
# into lm.
UNIT_FACTORS = dict(zip(UNITS, (1.0, 683.0), strict=True))

# A fitted light has no size; written as the sun's angular diameter (degrees), which gives
# the sharp shadows of a small source.
SUN_ANGLE_DEG = 0.53

# USD's DomeLight xformOp:rotateY (degrees) that lines its latlong texture up with our frame.
USD_DOME_ROTATE_Y_DEG = 180.0

# three.js Scene.environmentRotation / backgroundRotation (Euler x, y, z in radians, order
# "XYZ"): the turn of the panorama that puts three's image centre (+X) at our -Z.
THREE_ENVIRONMENT_ROTATION = (0.0, math.pi / 2.0, 0.0, "XYZ")

# A_l / pi per band l = 0, 1, 2: the white Lambertian probe's shading of a radiance SH term.
LAMBERT_BAND_FACTORS = (1.0, 2.0 / 3.0, 1.0 / 4.0)
# The band l of each of the 9 coefficients of ``frames.sh_basis``.
SH_BAND = (0, 1, 1, 1, 2, 2, 2, 2, 2)

# Blender's Mapping node rotation (Euler XYZ, degrees) in front of the Environment Texture.
BLENDER_MAPPING_ROTATION_DEG = (0.0, 0.0, -90.0)

Vector = tuple[float, float, float]


def unit_factor(units: str) -> float:
    """k of the unit system: 1 for ``relative``, 683 lm/W for ``photometric``."""
    return UNIT_FACTORS[units]


def split_color(rgb: Sequence[float], scale: float) -> tuple[Vector, float]:
    """An RGB value as (colour with max channel 1, scale * max channel).

    Args:
        rgb: (3,) non-negative linear RGB.
        scale: the factor of the intensity (e.g. pi * k for a light's illuminance).

    Returns:
        colour (3,) in 0..1 and the intensity; a black value gives white at intensity 0.
    """
    peak = max(float(c) for c in rgb)
    if peak <= 0.0:
        return (1.0, 1.0, 1.0), 0.0
    r, g, b = (float(c) / peak for c in rgb)
    return (r, g, b), scale * peak


def travel_quaternion(direction: Sequence[float]) -> tuple[float, float, float, float]:
    """The unit quaternion that turns local -Z onto the light's travel, ``-direction``.

    The shortest arc from -Z to t = -direction: ``q ~ (1 + (-Z).t, (-Z) x t)``. Its one
    singular case, t = +Z (a light straight at -Z), is a half turn about +Y. ``1 - t_z`` is
    computed as ``(t_x^2 + t_y^2) / (1 + t_z)`` near that case so no precision is lost.

    Args:
        direction: (3,) unit vector towards the light, in the frame the engine uses.

    Returns:
        (w, x, y, z), unit length.
    """
    tx, ty, tz = (-float(c) for c in direction)
    norm = math.sqrt(tx * tx + ty * ty + tz * tz)
    tx, ty, tz = tx / norm, ty / norm, tz / norm
    sideways = tx * tx + ty * ty
    if tz > 0.0:
        if sideways == 0.0:
            return (0.0, 0.0, 1.0, 0.0)
        w = sideways / (1.0 + tz)
    else:
        w = 1.0 - tz
    # (-Z) x t = (t_y, -t_x, 0)
    length = math.sqrt(w * w + sideways)
    return (w / length, ty / length, -tx / length, 0.0)


def to_blender_axes(vector: Sequence[float]) -> Vector:
    """(3,) vector in lightfit's frame (+Y up) -> Blender's (+Z up): (x, y, z) -> (x, -z, y)."""
    x, y, z = (float(c) for c in vector)
    return (x, -z, y)


def radiance_sh(shading_sh: Sequence[Sequence[float]]) -> tuple[Vector, ...]:
    """The environment radiance SH whose shading of the white probe is ``shading_sh``.

    Args:
        shading_sh: (9, 3) a record's ``ambient_sh``: shading coefficients c_i (irradiance /
            pi), basis ``frames.sh_basis``, lightfit's frame.

    Returns:
        (9, 3) radiance coefficients L_i = c_i / (A_l / pi), same basis, order and frame:
        three.js's ``SphericalHarmonics3`` as is (see the module's convention).
    """
    rows = []
    for band, row in zip(SH_BAND, shading_sh, strict=True):
        r, g, b = (float(c) / LAMBERT_BAND_FACTORS[band] for c in row)
        rows.append((r, g, b))
    return tuple(rows)
