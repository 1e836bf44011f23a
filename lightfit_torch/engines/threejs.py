"""three.js: an Object3D JSON scene for ``THREE.ObjectLoader`` (r155+ physical light units).

Convention:
    three.js's frame is lightfit's (+Y up, right-handed). A ``DirectionalLight`` shines from
    its position towards its target (the origin), so its position is ``DISTANCE *
    direction``. three's Lambertian BRDF is albedo / pi and a directional light's
    irradiance is ``color * intensity``, so ``color * intensity = pi * rgb * k``: intensity
    pi * max(rgb) * k, colour rgb / max(rgb). Every light casts shadows, its orthographic
    shadow camera framed on the ball of radius ``SHADOW_RADIUS`` about the origin (the light
    sits ``DISTANCE`` away, so near = DISTANCE - R, far = DISTANCE + R); three's shadows are
    of a point-sized source: the source's size is in ``userData.angle_deg``.

    What lights the scene beside the lights (README, "Lights into engines"):

    - residual mode: ``scene.environment`` = the residual (its PMREM gives the diffuse and
      the glossy light of everything but the sources), no ambient light beside it;
    - the paper's mode: no environment (the lights and the ambient stand for all of the
      panorama's light); a ``LightProbe`` of the record's ``ambient_sh`` turned into
      radiance coefficients (``conventions.radiance_sh``: band l divided by A_l / pi; three's
      basis, order and frame are lightfit's), at intensity k; or, with ``ambient =
      "constant"`` or a record without ``ambient_sh``, an ``AmbientLight`` of irradiance
      ``color * intensity = pi * ka * ambient * k``.

    ``scene.background`` is the panorama in both modes. ObjectLoader JSON cannot hold an
    OpenEXR texture, so the two images are named in ``userData.lightfit.background`` and
    ``userData.lightfit.environment`` (paths relative to this file) and
    ``export/js/lightfit_scene.js`` (``loadLightfitScene``) loads them with three's EXR/HDR
    loader (``EquirectangularReflectionMapping``, linear) and sets them; three's equirect
    mapping puts the image centre at +X (ours at -Z), so ``environmentRotation`` and
    ``backgroundRotation`` turn the images +90 degrees about +Y (checked by a WebGL render);
    ``environmentIntensity`` / ``backgroundIntensity`` are k.

    Colours: ``ObjectLoader`` reads a colour from a hex number (8 bits per channel, about
    0.5 % off) or a CSS string, which three decodes as sRGB into its linear working space.
    The colours are written as ``rgb(r%, g%, b%)`` of the sRGB encoding of the linear
    colour, to 15 decimals, so the loaded linear colour is the fitted one to about 1e-12
    (with ``ColorManagement.enabled``, three's default); ``userData.linearColor`` holds the
    same colour as linear floats.
"""

from __future__ import annotations

import json
import math
import uuid

from lightfit_torch.engines.conventions import (
    THREE_ENVIRONMENT_ROTATION,
    radiance_sh,
    split_color,
)
from lightfit_torch.engines.scene import ExportScene
from lightfit_torch.limits import EXPORT_AMBIENTS

__all__ = [
    "AMBIENTS",
    "DISTANCE",
    "SHADOW_MAP_SIZE",
    "SHADOW_RADIUS",
    "srgb_percent",
    "threejs_bytes",
    "threejs_document",
]

# Distance of each light from the origin, in scene units: only its direction matters for
# shading; its shadow camera sits there.
DISTANCE = 10.0
# Radius (scene units) of the ball about the origin every shadow camera covers, and the
# shadow map's size (texels a side).
SHADOW_RADIUS = 5.0
SHADOW_MAP_SIZE = 2048
OBJECT_FORMAT_VERSION = 4.6
# The paper's mode's ambient: a LightProbe of ambient_sh, or the constant AmbientLight.
AMBIENTS = EXPORT_AMBIENTS


def srgb_percent(linear: tuple[float, float, float]) -> str:
    """A CSS ``rgb(r%, g%, b%)`` whose sRGB decoding is the given linear colour (0..1)."""

    def encode(c: float) -> float:
        c = min(max(c, 0.0), 1.0)
        return 12.92 * c if c <= 0.0031308 else 1.055 * c ** (1.0 / 2.4) - 0.055

    return "rgb(" + ",".join(f"{100.0 * encode(c):.15f}%" for c in linear) + ")"


def _uuid(scene: ExportScene, what: str) -> str:
    return str(uuid.uuid5(uuid.NAMESPACE_URL, f"lightfit:{scene.panorama}:{what}")).upper()


def _translation(position) -> list[float]:
    x, y, z = position
    return [1.0, 0, 0, 0, 0, 1.0, 0, 0, 0, 0, 1.0, 0, float(x), float(y), float(z), 1.0]


def _shadow(scene: ExportScene, index: int) -> dict:
    """The DirectionalLightShadow JSON: its camera framed on the ball of SHADOW_RADIUS."""
    texel = 2.0 * SHADOW_RADIUS / SHADOW_MAP_SIZE
    return {
        "bias": 0.0,
        "normalBias": 2.0 * texel,  # two texels along the normal: no acne on curved surfaces
        "mapSize": [SHADOW_MAP_SIZE, SHADOW_MAP_SIZE],
        "camera": {
            "uuid": _uuid(scene, f"light {index} shadow camera"),
            "type": "OrthographicCamera",
            "layers": 1,
            "left": -SHADOW_RADIUS,
            "right": SHADOW_RADIUS,
            "top": SHADOW_RADIUS,
            "bottom": -SHADOW_RADIUS,
            "near": DISTANCE - SHADOW_RADIUS,
            "far": DISTANCE + SHADOW_RADIUS,
            "zoom": 1,
        },
    }


def _ambient_light(scene: ExportScene, ambient: str) -> dict | None:
    """The paper's mode's LightProbe (or AmbientLight); None in residual mode."""
    if scene.residual_mode:
        return None
    common = {
        "layers": 1,
        "matrix": _translation((0.0, 0.0, 0.0)),
        "up": [0, 1, 0],
    }
    if ambient == "sh" and scene.ambient_sh is not None:
        coefficients = radiance_sh(scene.ambient_sh)
        return {
            "uuid": _uuid(scene, "ambient"),
            "type": "LightProbe",
            "name": f"{scene.name}_ambient",
            **common,
            "sh": [c for row in coefficients for c in row],
            "intensity": scene.unit_factor,
            "userData": {
                "ambient_sh": [list(row) for row in scene.ambient_sh],
                "sh": "radiance SH of three's basis: ambient_sh band l divided by A_l / pi "
                "(1, 2/3, 1/4); LightProbe convolves it back into the record's shading",
            },
        }
    color, intensity = split_color(scene.ambient, math.pi * scene.ka * scene.unit_factor)
    return {
        "uuid": _uuid(scene, "ambient"),
        "type": "AmbientLight",
        "name": f"{scene.name}_ambient",
        **common,
        "color": srgb_percent(color),
        "intensity": intensity,
        "userData": {"linearColor": list(color), "ambient": list(scene.ambient)},
    }


def threejs_document(scene: ExportScene, ambient: str = "sh") -> dict:
    """The ObjectLoader JSON of a scene (see the module's convention).

    Args:
        scene: the checked record.
        ambient: the paper's mode's ambient, ``sh`` (a LightProbe of ``ambient_sh`` where
            the record has it) or ``constant`` (an AmbientLight); unused in residual mode.
    """
    k = scene.unit_factor
    children = []
    for index, light in enumerate(scene.lights):
        color, intensity = split_color(light.rgb, math.pi * k)
        children.append(
            {
                "uuid": _uuid(scene, f"light {index}"),
                "type": "DirectionalLight",
                "name": f"{scene.name}_light_{index}",
                "layers": 1,
                "matrix": _translation(DISTANCE * c for c in light.direction),
                "up": [0, 1, 0],
                "color": srgb_percent(color),
                "intensity": intensity,
                "castShadow": True,
                "shadow": _shadow(scene, index),
                "userData": {
                    "linearColor": list(color),
                    "direction": list(light.direction),
                    "rgb": list(light.rgb),
                    "angle_deg": light.angle_deg,
                    "solid_angle_sr": light.solid_angle_sr,
                    "clipped": light.clipped,
                },
            }
        )
    ambient_light = _ambient_light(scene, ambient)
    if ambient_light is not None:
        children.append(ambient_light)
    rotation = list(THREE_ENVIRONMENT_ROTATION)
    background = {"file": scene.panorama, "ref": scene.panorama_ref}
    environment = (
        {"file": scene.residual, "ref": scene.residual_ref} if scene.residual_mode else None
    )
    return {
        "metadata": {
            "version": OBJECT_FORMAT_VERSION,
            "type": "Object",
            "generator": "lightfit export",
        },
        "object": {
            "uuid": _uuid(scene, "scene"),
            "type": "Scene",
            "name": scene.name,
            "layers": 1,
            "matrix": _translation((0.0, 0.0, 0.0)),
            "up": [0, 1, 0],
            "environmentRotation": rotation,
            "backgroundRotation": rotation,
            "environmentIntensity": k,
            "backgroundIntensity": k,
            "children": children,
            "userData": {
                "lightfit": {
                    "frame": "+Y up; lights shine from their position towards the origin; "
                    "the panorama's centre column looks towards -Z, u = 0.75 towards +X",
                    "mode": "residual" if scene.residual_mode else "paper",
                    "units": scene.units,
                    "unit_factor": k,
                    "lights": "color * intensity = pi * rgb * unit_factor (physical units)",
                    "background": background,
                    "environment": environment,
                    "panorama": scene.panorama,
                    "panorama_ref": scene.panorama_ref,
                    "ka": scene.ka,
                    "ambient": list(scene.ambient),
                    "ambient_sh": None
                    if scene.ambient_sh is None
                    else [list(row) for row in scene.ambient_sh],
                    "record": scene.record,
                }
            },
        },
    }


def threejs_bytes(scene: ExportScene, ambient: str = "sh") -> bytes:
    """The three.js JSON file as UTF-8 bytes (``ambient``: see :func:`threejs_document`)."""
    document = threejs_document(scene, ambient)
    return (json.dumps(document, indent=1, allow_nan=False) + "\n").encode()
