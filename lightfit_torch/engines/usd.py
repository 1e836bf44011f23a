"""USD (``.usda`` text): UsdLux distant lights, an ambient dome and the panorama as a dome.

Convention:
    ``upAxis = "Y"``, metres, lightfit's frame. Each ``DistantLight`` shines along its local
    -Z, turned onto ``-direction`` by ``quatf xformOp:orient``, which the text format writes
    (w, x, y, z); ``inputs:normalize = 1`` makes ``inputs:intensity`` (pi * max(rgb) * k)
    the illuminance of a surface facing the light whatever ``inputs:angle`` is, and
    ``inputs:color`` is rgb / max(rgb). ``/World/Ambient`` is a DomeLight of uniform
    radiance ka * ambient * k (colour and intensity split the same way; diffuse only);
    ``/World/Environment`` is a DomeLight with the panorama as its ``latlong`` texture at
    intensity k, turned 180 degrees about +Y (the OpenEXR latlong centre faces +Z, ours -Z)
    and with ``inputs:diffuse = 0``: it shows the panorama and its reflections while the
    distant lights and the ambient stand for its diffuse light. Written as text here (no
    dependency on usd-core); the tests read it back with ``pxr``.
"""

from __future__ import annotations

import json
import math

from lightfit_torch.engines.conventions import (
    SUN_ANGLE_DEG,
    USD_DOME_ROTATE_Y_DEG,
    split_color,
    travel_quaternion,
)
from lightfit_torch.engines.scene import ExportScene

__all__ = ["usda_bytes", "usda_text"]


def _string(text: str) -> str:
    """A USD string literal (UTF-8; JSON's escapes of quotes and backslashes are USD's)."""
    return json.dumps(text, ensure_ascii=False)


def _asset(path: str) -> str:
    """A USD asset path literal; @@@ quoting where the path holds an @."""
    if "@@@" in path or any(ord(c) < 32 for c in path):
        return "@@"  # no safe way to write it: an empty asset path
    return f"@@@{path}@@@" if "@" in path else f"@{path}@"


def _number(value: float) -> str:
    return repr(float(value))


def _triple(values) -> str:
    return "(" + ", ".join(_number(v) for v in values) + ")"


def usda_text(scene: ExportScene) -> str:
    """The .usda layer of a scene (see the module's convention)."""
    k = scene.unit_factor
    doc = (
        f"lightfit export: ambient + directional lights fitted to {scene.panorama}. "
        "Frame: +Y up, metres; distant lights shine along local -Z. "
        f"Units: {scene.units} (k = {k:g}); intensity = pi * max(rgb) * k is the "
        "illuminance of a surface facing the light."
    )
    lines = [
        "#usda 1.0",
        "(",
        f"    defaultPrim = {_string('World')}",
        f"    doc = {_string(doc)}",
        "    metersPerUnit = 1",
        '    upAxis = "Y"',
        "    customLayerData = {",
        f"        string lightfit_record = {_string(json.dumps(scene.record, allow_nan=False))}",
        f"        string lightfit_units = {_string(scene.units)}",
        "    }",
        ")",
        "",
        'def Xform "World"',
        "{",
    ]
    for index, light in enumerate(scene.lights):
        color, intensity = split_color(light.rgb, math.pi * k)
        lines += [
            f'    def DistantLight "Light_{index}"',
            "    {",
            f"        float inputs:angle = {_number(SUN_ANGLE_DEG)}",
            f"        color3f inputs:color = {_triple(color)}",
            f"        float inputs:intensity = {_number(intensity)}",
            "        bool inputs:normalize = 1",
            f"        quatf xformOp:orient = {_triple(travel_quaternion(light.direction))}",
            '        uniform token[] xformOpOrder = ["xformOp:orient"]',
            "    }",
        ]
    ambient_color, ambient_intensity = split_color(scene.ambient, scene.ka * k)
    lines += [
        '    def DomeLight "Ambient"',
        "    {",
        f"        color3f inputs:color = {_triple(ambient_color)}",
        f"        float inputs:intensity = {_number(ambient_intensity)}",
        "        float inputs:specular = 0",
        "    }",
        '    def DomeLight "Environment"',
        "    {",
        "        float inputs:diffuse = 0",
        f"        float inputs:intensity = {_number(k)}",
        f"        asset inputs:texture:file = {_asset(scene.panorama_ref)}",
        '        token inputs:texture:format = "latlong"',
        f"        float xformOp:rotateY = {_number(USD_DOME_ROTATE_Y_DEG)}",
        '        uniform token[] xformOpOrder = ["xformOp:rotateY"]',
        "    }",
        "}",
        "",
    ]
    return "\n".join(lines)


def usda_bytes(scene: ExportScene) -> bytes:
    """The .usda file as UTF-8 bytes."""
    return usda_text(scene).encode("utf-8")
