"""three.js: an Object3D JSON scene for ``THREE.ObjectLoader`` (r155+ physical light units).

Convention:
    three.js's frame is lightfit's (+Y up, right-handed). A ``DirectionalLight`` shines from
    its position towards its target (the origin), so its position is ``DISTANCE *
    direction``. three's Lambertian BRDF is albedo / pi and a directional light's
    irradiance is ``color * intensity``, so ``color * intensity = pi * rgb * k``: intensity
    pi * max(rgb) * k, colour rgb / max(rgb). The ``AmbientLight``'s irradiance is likewise
    ``color * intensity = pi * ka * ambient * k``.

    Colours: ``ObjectLoader`` reads a colour from a hex number (8 bits per channel, about
    0.5 % off) or a CSS string, which three decodes as sRGB into its linear working space.
    The colours are written as ``rgb(r%, g%, b%)`` of the sRGB encoding of the linear
    colour, to 15 decimals, so the loaded linear colour is the fitted one to about 1e-12
    (with ``ColorManagement.enabled``, three's default); ``userData.linearColor`` holds the
    same colour as linear floats.

    The panorama: three's equirect mapping puts the image centre at +X (ours at -Z), so
    ``environmentRotation`` and ``backgroundRotation`` turn the panorama +90 degrees about +Y
    (checked by a WebGL render); ``environmentIntensity`` / ``backgroundIntensity`` are k.
    The panorama file itself is named in ``userData.lightfit.panorama`` (load it with
    three's HDR/EXR loader, set ``texture.mapping = EquirectangularReflectionMapping`` and
    give it to ``scene.environment`` and ``scene.background``).
"""

from __future__ import annotations

import json
import math
import uuid

from lightfit_torch.engines.conventions import THREE_ENVIRONMENT_ROTATION, split_color
from lightfit_torch.engines.scene import ExportScene

__all__ = ["DISTANCE", "srgb_percent", "threejs_bytes", "threejs_document"]

# Distance of each light from the origin, in scene units: only its direction matters for
# shading; its shadow camera sits there.
DISTANCE = 10.0
OBJECT_FORMAT_VERSION = 4.6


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


def threejs_document(scene: ExportScene) -> dict:
    """The ObjectLoader JSON of a scene (see the module's convention)."""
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
                "userData": {
                    "linearColor": list(color),
                    "direction": list(light.direction),
                    "rgb": list(light.rgb),
                },
            }
        )
    ambient_color, ambient_intensity = split_color(scene.ambient, math.pi * scene.ka * k)
    children.append(
        {
            "uuid": _uuid(scene, "ambient"),
            "type": "AmbientLight",
            "name": f"{scene.name}_ambient",
            "layers": 1,
            "matrix": _translation((0.0, 0.0, 0.0)),
            "up": [0, 1, 0],
            "color": srgb_percent(ambient_color),
            "intensity": ambient_intensity,
            "userData": {"linearColor": list(ambient_color), "ambient": list(scene.ambient)},
        }
    )
    rotation = list(THREE_ENVIRONMENT_ROTATION)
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
                    "units": scene.units,
                    "unit_factor": k,
                    "lights": "color * intensity = pi * rgb * unit_factor (physical units)",
                    "panorama": scene.panorama,
                    "panorama_ref": scene.panorama_ref,
                    "ka": scene.ka,
                    "ambient": list(scene.ambient),
                    "record": scene.record,
                }
            },
        },
    }


def threejs_bytes(scene: ExportScene) -> bytes:
    """The three.js JSON file as UTF-8 bytes."""
    return (json.dumps(threejs_document(scene), indent=1, allow_nan=False) + "\n").encode()
