"""USD (``.usda`` text): UsdLux distant lights, the lighting dome and the panorama's dome.

Convention:
    ``upAxis = "Y"``, metres, lightfit's frame. Each ``DistantLight`` shines along its local
    -Z, turned onto ``-direction`` by ``quatf xformOp:orient``, which the text format writes
    (w, x, y, z); ``inputs:angle`` is the source's angular diameter (the record's
    ``angle_deg`` where the source is compact: ``ExportLight.lamp_angle_deg``);
    ``inputs:normalize = 1`` makes ``inputs:intensity`` (pi * max(rgb) * k)
    the illuminance of a surface facing the light whatever the angle, and ``inputs:color``
    is rgb / max(rgb).

    The light beside the distant lights, one dome of it:

    - residual mode: ``/World/Environment``, a DomeLight of the residual (``latlong``,
      intensity k), diffuse and specular: lights + its IBL are the panorama's light;
    - the paper's mode: ``/World/Ambient``, a DomeLight of uniform radiance ka * ambient * k
      (colour and intensity split as a light's), diffuse only (no SH: UsdLux has none).

    The panorama is ``/World/Background``, a DomeLight at intensity k with ``inputs:diffuse
    = 0`` and ``inputs:specular = 0``: UsdLux's multipliers of a light's diffuse and
    specular response, so it adds no light under any renderer and nothing is counted twice;
    it is there for camera rays. UsdLux has no camera-only dome, nor a way to hide a dome
    from the camera: the lighting dome carries ``bool visibleInPrimaryRay = 0``, the
    attribute of NVIDIA Omniverse RTX (and ovrtx) that hides a light from camera rays and
    keeps its lighting, so such a renderer shows the panorama alone behind the scene. A
    renderer that ignores the attribute and draws every dome shows the background as
    panorama + residual (Ambient: + the ambient), the lighting unchanged. Blender's USD
    import (4.5) reads the stage otherwise: a Sun of 4 x ``inputs:intensity`` and twice
    ``inputs:angle`` per DistantLight, the first dome as its World for every ray and the
    other dropped (measured in ``tests/test_engine_residual.py``). Each dome's
    ``latlong`` image is turned 180 degrees about +Y (the OpenEXR latlong centre faces +Z,
    ours -Z). Written as text here (no dependency on usd-core); the tests read it back with
    ``pxr``.
"""

from __future__ import annotations

import json
import math

from lightfit_torch.engines.conventions import (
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
    lighting = "residual environment" if scene.residual_mode else "ambient"
    doc = (
        f"lightfit export: {lighting} + directional lights fitted to {scene.panorama}. "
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
            f"        float inputs:angle = {_number(light.lamp_angle_deg)}",
            f"        color3f inputs:color = {_triple(color)}",
            f"        float inputs:intensity = {_number(intensity)}",
            "        bool inputs:normalize = 1",
            f"        quatf xformOp:orient = {_triple(travel_quaternion(light.direction))}",
            '        uniform token[] xformOpOrder = ["xformOp:orient"]',
            "    }",
        ]
    if scene.residual_mode:
        lines += [
            '    def DomeLight "Environment"',
            "    {",
            f"        float inputs:intensity = {_number(k)}",
            *_latlong(scene.residual_ref or ""),
            "        bool visibleInPrimaryRay = 0",
            "    }",
        ]
    else:
        ambient_color, ambient_intensity = split_color(scene.ambient, scene.ka * k)
        lines += [
            '    def DomeLight "Ambient"',
            "    {",
            f"        color3f inputs:color = {_triple(ambient_color)}",
            f"        float inputs:intensity = {_number(ambient_intensity)}",
            "        float inputs:specular = 0",
            "        bool visibleInPrimaryRay = 0",
            "    }",
        ]
    lines += [
        '    def DomeLight "Background"',
        "    {",
        "        float inputs:diffuse = 0",
        "        float inputs:specular = 0",
        f"        float inputs:intensity = {_number(k)}",
        *_latlong(scene.panorama_ref),
        "    }",
        "}",
        "",
    ]
    return "\n".join(lines)


def _latlong(ref: str) -> list[str]:
    """A dome's latlong image ``ref`` and the turn that lines it up with our frame."""
    return [
        f"        asset inputs:texture:file = {_asset(ref)}",
        '        token inputs:texture:format = "latlong"',
        f"        float xformOp:rotateY = {_number(USD_DOME_ROTATE_Y_DEG)}",
        '        uniform token[] xformOpOrder = ["xformOp:rotateY"]',
    ]


def usda_bytes(scene: ExportScene) -> bytes:
    """The .usda file as UTF-8 bytes."""
    return usda_text(scene).encode("utf-8")
