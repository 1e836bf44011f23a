"""glTF 2.0 (``.gltf`` and ``.glb``): KHR_lights_punctual directional lights.

Convention:
    glTF's frame is lightfit's: right-handed, +Y up, so vectors carry over unchanged. A
    directional light shines along its node's local -Z; each node's ``rotation`` (x, y, z, w)
    turns -Z onto the travel direction, ``-direction``. ``color`` = rgb / max(rgb) (glTF
    allows 0..1) and ``intensity`` = pi * max(rgb) * k: lux (lm / m^2) with k = 683 lm/W for
    photometric units, the panorama's irradiance units for relative ones.

    ``KHR_lights_punctual`` holds neither a light's size nor an environment: each light's
    ``extras`` hold its ``angle_deg`` (the source's angular diameter), ``solid_angle_sr``
    and ``clipped``; ``scene.extras.lightfit`` holds the mode, the ambient, ka,
    ``ambient_sh`` (the record's shading SH, lightfit's basis and frame, which is glTF's),
    the panorama's path and, in residual mode, the residual's (relative to the file, as
    ``residual_ref``), and the record. A residual-mode record of no light has no light, no
    node and no extension (the schema wants at least one of each where present).
"""

from __future__ import annotations

import json
import math
import struct

import torch

from lightfit_torch.engines.conventions import split_color, travel_quaternion
from lightfit_torch.engines.scene import ExportScene
from lightfit_torch.records import LightSet

__all__ = ["gltf_document", "glb_bytes", "gltf_bytes", "light_set_from_gltf"]

EXTENSION = "KHR_lights_punctual"
GENERATOR = "lightfit export"


def gltf_document(scene: ExportScene) -> dict:
    """The glTF JSON document of a scene: one node and one directional light per light."""
    lights, nodes = [], []
    for k, light in enumerate(scene.lights):
        color, intensity = split_color(light.rgb, math.pi * scene.unit_factor)
        w, x, y, z = travel_quaternion(light.direction)
        name = f"{scene.name}_light_{k}"
        lights.append(
            {
                "name": name,
                "type": "directional",
                "color": list(color),
                "intensity": intensity,
                "extras": {
                    "angle_deg": light.angle_deg,
                    "solid_angle_sr": light.solid_angle_sr,
                    "clipped": light.clipped,
                },
            }
        )
        nodes.append(
            {
                "name": name,
                "rotation": [x, y, z, w],
                "extensions": {EXTENSION: {"light": k}},
                "extras": {"direction": list(light.direction), "rgb": list(light.rgb)},
            }
        )
    metadata = {
        "frame": "glTF's: +Y up; 'direction' points towards the light, nodes face -Z along "
        "the travel; the panorama's centre column looks towards -Z, u = 0.75 towards +X",
        "mode": "residual" if scene.residual_mode else "paper",
        "units": scene.units,
        "unit_factor": scene.unit_factor,
        "intensity": "pi * max(rgb) * unit_factor (illuminance of a surface facing the light)",
        "ambient": list(scene.ambient),
        "ka": scene.ka,
        "ambient_note": "a white surface receives ka * ambient * unit_factor from every "
        "side; in residual mode the residual's constant part, for engines without IBL",
        "ambient_sh": None if scene.ambient_sh is None else [list(r) for r in scene.ambient_sh],
        "ambient_sh_note": "shading of a white probe (irradiance / pi) = lights + sum_i "
        "ambient_sh[i] Y_i(n), Y_0..8 = 0.282095; 0.488603 (y, z, x); 1.092548 xy, "
        "1.092548 yz, 0.315392 (3z^2 - 1), 1.092548 xz, 0.546274 (x^2 - y^2)",
        "panorama": scene.panorama,
        "panorama_ref": scene.panorama_ref,
        "residual": scene.residual,
        "residual_ref": scene.residual_ref,
        "residual_note": "residual mode: lights + image-based lighting of the residual = "
        "the panorama's light; show the panorama to the camera",
        "light_share": scene.light_share,
        "record": scene.record,
    }
    document: dict = {"asset": {"version": "2.0", "generator": GENERATOR}}
    if lights:
        document["extensionsUsed"] = [EXTENSION]
        document["extensions"] = {EXTENSION: {"lights": lights}}
    document["scene"] = 0
    document["scenes"] = [{"name": scene.name, "extras": {"lightfit": metadata}}]
    if nodes:
        document["scenes"][0]["nodes"] = list(range(len(nodes)))
        document["nodes"] = nodes
    return document


def gltf_bytes(scene: ExportScene) -> bytes:
    """The ``.gltf`` file: the document as UTF-8 JSON."""
    return (json.dumps(gltf_document(scene), indent=2, allow_nan=False) + "\n").encode()


def glb_bytes(scene: ExportScene) -> bytes:
    """The ``.glb`` file: a 12-byte header and one JSON chunk padded with spaces to 4 bytes."""
    payload = json.dumps(gltf_document(scene), allow_nan=False, separators=(",", ":")).encode()
    payload += b" " * (-len(payload) % 4)
    chunk = struct.pack("<II", len(payload), 0x4E4F534A) + payload  # "JSON"
    return struct.pack("<III", 0x46546C67, 2, 12 + len(chunk)) + chunk  # "glTF", version 2


def _document_of(data: bytes) -> dict:
    if data[:4] == b"glTF":
        length, kind = struct.unpack_from("<II", data, 12)
        if kind != 0x4E4F534A:
            raise ValueError("the first GLB chunk is not JSON")
        return json.loads(data[20 : 20 + length])
    return json.loads(data)


def light_set_from_gltf(data: bytes) -> LightSet:
    """Read a glTF written by :func:`gltf_bytes` or :func:`glb_bytes` back into lightfit's lights.

    Directions come from the node rotations (-Z turned, then reversed), radiances from
    ``color * intensity / (pi k)``, the ambient and ka from the scene's extras.

    Returns:
        the lights in lightfit's frame and units (float32 tensors, see ``LightSet``).
    """
    document = _document_of(data)
    definitions = document.get("extensions", {}).get(EXTENSION, {}).get("lights", [])
    metadata = document["scenes"][document.get("scene", 0)]["extras"]["lightfit"]
    k = float(metadata["unit_factor"])
    directions, radiance = [], []
    for node in document.get("nodes", []):
        light = definitions[node["extensions"][EXTENSION]["light"]]
        x, y, z, w = node.get("rotation", [0.0, 0.0, 0.0, 1.0])
        # the rotated -Z: minus the third column of the quaternion's matrix
        travel = (
            -(2.0 * (x * z + w * y)),
            -(2.0 * (y * z - w * x)),
            -(1.0 - 2.0 * (x * x + y * y)),
        )
        directions.append([-c for c in travel])
        scale = float(light.get("intensity", 1.0)) / (math.pi * k)
        radiance.append([c * scale for c in light.get("color", [1.0, 1.0, 1.0])])
    return LightSet(
        ambient=torch.tensor(metadata["ambient"], dtype=torch.float32),
        directions=torch.tensor(directions, dtype=torch.float32).reshape(-1, 3),
        radiance=torch.tensor(radiance, dtype=torch.float32).reshape(-1, 3),
        ka=float(metadata["ka"]),
    )
