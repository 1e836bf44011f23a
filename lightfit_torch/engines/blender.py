"""Blender: a Python script that builds Sun lamps and a World from one record.

Convention:
    Blender is Z-up; lightfit's vectors enter it turned +90 degrees about +X,
    (x, y, z) -> (x, -z, y). A Sun lamp shines along its local -Z, turned onto the travel
    direction by its quaternion (w, x, y, z); its strength is irradiance in W/m^2,
    pi * max(rgb) * k, its colour rgb / max(rgb), its angle the sun's. The World shows the
    panorama to camera rays (an Environment Texture behind a Mapping node turned -90
    degrees about +Z: Blender's equirect centre faces +X, ours there +Y) at strength k,
    and gives every other ray the uniform ambient ka * ambient * k (a Light Path
    "Is Camera Ray" mix), so surfaces are lit by the suns and the ambient only, as in the
    fit, with the HDRI behind them.

    The data sits in the script as one JSON string literal, so no value of the record can
    become code. Run it with ``blender --python FILE`` or ``runpy.run_path`` in ``bpy``;
    ``build(bpy.context.scene)`` does the work and returns the lamp objects.
"""

from __future__ import annotations

import json
import math
import re

from lightfit_torch.engines.conventions import (
    BLENDER_MAPPING_ROTATION_DEG,
    SUN_ANGLE_DEG,
    split_color,
    to_blender_axes,
    travel_quaternion,
)
from lightfit_torch.engines.scene import ExportScene

__all__ = ["blender_data", "blender_script", "blender_script_bytes"]

_SCRIPT = '''"""Built by lightfit export: Sun lamps and a World fitted to {panorama}.

Run: blender --python THIS_FILE (or runpy.run_path in the bpy module). Blender frame, Z-up;
sun strengths in {units_note}. The data below is JSON; build() turns it into objects.
"""

import json
import math
import os

import bpy

DATA = json.loads({data!r})


def _panorama_path():
    # Beside this script when run as a file; else (Blender's text editor) the current folder.
    file = globals().get("__file__")
    here = os.path.dirname(os.path.abspath(file)) if file else os.getcwd()
    return os.path.normpath(os.path.join(here, DATA["panorama_ref"]))


def build(scene=None):
    scene = scene or bpy.context.scene
    suns = []
    for sun in DATA["suns"]:
        lamp = bpy.data.lights.new(sun["name"], type="SUN")
        lamp.energy = sun["strength"]
        lamp.color = sun["color"]
        lamp.angle = math.radians(sun["angle_deg"])
        obj = bpy.data.objects.new(sun["name"], lamp)
        obj.rotation_mode = "QUATERNION"
        obj.rotation_quaternion = sun["quaternion_wxyz"]
        scene.collection.objects.link(obj)
        suns.append(obj)
    world = bpy.data.worlds.new(DATA["name"])
    world.use_nodes = True
    world["lightfit_record"] = DATA["record"]
    nodes, links = world.node_tree.nodes, world.node_tree.links
    nodes.clear()
    coordinates = nodes.new("ShaderNodeTexCoord")
    mapping = nodes.new("ShaderNodeMapping")
    mapping.inputs["Rotation"].default_value = [math.radians(a) for a in DATA["mapping_deg"]]
    texture = nodes.new("ShaderNodeTexEnvironment")
    texture.projection = "EQUIRECTANGULAR"
    try:
        texture.image = bpy.data.images.load(_panorama_path(), check_existing=True)
    except RuntimeError as error:
        print(f"lightfit: panorama not loaded ({{error}}); the World shows black")
    panorama = nodes.new("ShaderNodeBackground")
    panorama.inputs["Strength"].default_value = DATA["panorama_strength"]
    ambient = nodes.new("ShaderNodeBackground")
    ambient.inputs["Color"].default_value = [*DATA["ambient_color"], 1.0]
    ambient.inputs["Strength"].default_value = DATA["ambient_strength"]
    light_path = nodes.new("ShaderNodeLightPath")
    mix = nodes.new("ShaderNodeMixShader")
    output = nodes.new("ShaderNodeOutputWorld")
    links.new(coordinates.outputs["Generated"], mapping.inputs["Vector"])
    links.new(mapping.outputs["Vector"], texture.inputs["Vector"])
    links.new(texture.outputs["Color"], panorama.inputs["Color"])
    links.new(light_path.outputs["Is Camera Ray"], mix.inputs["Fac"])
    links.new(ambient.outputs["Background"], mix.inputs[1])
    links.new(panorama.outputs["Background"], mix.inputs[2])
    links.new(mix.outputs["Shader"], output.inputs["Surface"])
    scene.world = world
    return suns


if __name__ == "__main__":
    build()
'''


def blender_data(scene: ExportScene) -> dict:
    """What the script builds, in Blender's frame and units (see the module's convention)."""
    k = scene.unit_factor
    suns = []
    for index, light in enumerate(scene.lights):
        color, strength = split_color(light.rgb, math.pi * k)
        suns.append(
            {
                "name": f"{scene.name}_sun_{index}",
                "strength": strength,
                "color": list(color),
                "angle_deg": SUN_ANGLE_DEG,
                "quaternion_wxyz": list(travel_quaternion(to_blender_axes(light.direction))),
                "direction_blender": list(to_blender_axes(light.direction)),
            }
        )
    ambient_color, ambient_strength = split_color(scene.ambient, scene.ka * k)
    return {
        "name": scene.name,
        "units": scene.units,
        "unit_factor": k,
        "suns": suns,
        "ambient_color": list(ambient_color),
        "ambient_strength": ambient_strength,
        "panorama": scene.panorama,
        "panorama_ref": scene.panorama_ref,
        "panorama_strength": k,
        "mapping_deg": list(BLENDER_MAPPING_ROTATION_DEG),
        "record": json.dumps(scene.record, allow_nan=False),
    }


def blender_script(scene: ExportScene) -> str:
    """The Blender Python script of a scene."""
    units_note = "W/m^2" if scene.units == "relative" else "W/m^2 times 683 (photometric)"
    data = json.dumps(blender_data(scene), allow_nan=False)
    # The docstring names the panorama in plain characters only: a quote could end it.
    shown = re.sub(r"[^A-Za-z0-9._/ -]", "_", scene.panorama)
    return _SCRIPT.format(panorama=shown, units_note=units_note, data=data)


def blender_script_bytes(scene: ExportScene) -> bytes:
    """The script as UTF-8 bytes."""
    return blender_script(scene).encode("utf-8")
