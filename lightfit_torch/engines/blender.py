"""Blender: a Python script that builds Sun lamps and a World from one record.

Convention:
    Blender is Z-up; lightfit's vectors enter it turned +90 degrees about +X,
    (x, y, z) -> (x, -z, y). A Sun lamp shines along its local -Z, turned onto the travel
    direction by its quaternion (w, x, y, z); its strength is irradiance in W/m^2,
    pi * max(rgb) * k, its colour rgb / max(rgb), its ``angle`` the angular diameter of the
    source it stands for (the record's ``angle_deg`` where the source is compact,
    ``ExportLight.lamp_angle_deg``; else, and for records without one, the sun's 0.53
    degrees), which softens its shadows as the source's. The World shows the panorama
    to camera rays (an Environment Texture behind a Mapping node turned -90 degrees about
    +Z: Blender's equirect centre faces +X, ours there +Y) at strength k, and gives every
    other ray (a Light Path "Is Camera Ray" mix), so diffuse, glossy and reflection rays
    alike, the residual environment (residual mode: the same mapping, strength k; suns +
    residual = the panorama's light) or, in the paper's mode (the suns and the ambient stand
    for all of its light, as in the fit), the radiance SH of the record's ``ambient_sh``
    (``conventions.radiance_sh``; sum_i L_i Y_i of the ray's direction taken back into
    lightfit's frame, Math nodes, strength k: it shades a white Lambertian surface by
    sum_i c_i Y_i(n), as fitted) or, with ``ambient = "constant"`` or a record without
    ``ambient_sh``, the uniform ambient ka * ambient * k.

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
    radiance_sh,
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


def _path(ref):
    # Beside this script when run as a file; else (Blender's text editor) the current folder.
    file = globals().get("__file__")
    here = os.path.dirname(os.path.abspath(file)) if file else os.getcwd()
    return os.path.normpath(os.path.join(here, ref))


def _environment(nodes, links, mapping, ref, strength):
    # An equirect image behind the Mapping node, as a Background of the given strength.
    texture = nodes.new("ShaderNodeTexEnvironment")
    texture.projection = "EQUIRECTANGULAR"
    try:
        texture.image = bpy.data.images.load(_path(ref), check_existing=True)
    except RuntimeError as error:
        print(f"lightfit: {{ref}} not loaded ({{error}}); the World shows black there")
    background = nodes.new("ShaderNodeBackground")
    background.inputs["Strength"].default_value = strength
    links.new(mapping.outputs["Vector"], texture.inputs["Vector"])
    links.new(texture.outputs["Color"], background.inputs["Color"])
    return background


def _math(nodes, links, operation, a, b=0.0):
    # A scalar Math node of inputs a and b (a number or an output socket); its output.
    node = nodes.new("ShaderNodeMath")
    node.operation = operation
    for socket, value in zip(node.inputs, (a, b)):
        if isinstance(value, float):
            socket.default_value = value
        else:
            links.new(value, socket)
    return node.outputs["Value"]


def _sh_background(nodes, links, coordinates, rows):
    # A Background of radiance sum_i L_i Y_i(d), d the ray's direction in lightfit's frame:
    # lightfit's (x, y, z) is Blender's (x, -z, y), so ours is (x_b, z_b, -y_b).
    axes = nodes.new("ShaderNodeSeparateXYZ")
    links.new(coordinates.outputs["Generated"], axes.inputs["Vector"])
    x, y = axes.outputs["X"], axes.outputs["Z"]
    z = _math(nodes, links, "MULTIPLY", axes.outputs["Y"], -1.0)

    def product(a, b, c):
        return _math(nodes, links, "MULTIPLY", _math(nodes, links, "MULTIPLY", a, b), c)
    basis = [
        0.282095,
        _math(nodes, links, "MULTIPLY", y, 0.488603),
        _math(nodes, links, "MULTIPLY", z, 0.488603),
        _math(nodes, links, "MULTIPLY", x, 0.488603),
        product(x, y, 1.092548),
        product(y, z, 1.092548),
        _math(nodes, links, "ADD", product(z, z, 3.0 * 0.315392), -0.315392),
        product(x, z, 1.092548),
        _math(
            nodes, links, "MULTIPLY",
            _math(nodes, links, "SUBTRACT", product(x, x, 1.0), product(y, y, 1.0)), 0.546274,
        ),
    ]
    total = None
    for value, row in zip(basis, rows):
        term = nodes.new("ShaderNodeVectorMath")
        term.operation = "SCALE"
        term.inputs[0].default_value = row
        if isinstance(value, float):
            term.inputs["Scale"].default_value = value
        else:
            links.new(value, term.inputs["Scale"])
        if total is None:
            total = term.outputs["Vector"]
            continue
        add = nodes.new("ShaderNodeVectorMath")
        add.operation = "ADD"
        links.new(total, add.inputs[0])
        links.new(term.outputs["Vector"], add.inputs[1])
        total = add.outputs["Vector"]
    background = nodes.new("ShaderNodeBackground")
    links.new(total, background.inputs["Color"])
    return background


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
    links.new(coordinates.outputs["Generated"], mapping.inputs["Vector"])
    panorama = _environment(
        nodes, links, mapping, DATA["panorama_ref"], DATA["panorama_strength"]
    )
    if DATA["residual_ref"] is not None:
        lighting = _environment(
            nodes, links, mapping, DATA["residual_ref"], DATA["residual_strength"]
        )
    elif DATA["ambient_radiance_sh"] is not None:
        lighting = _sh_background(nodes, links, coordinates, DATA["ambient_radiance_sh"])
        lighting.inputs["Strength"].default_value = DATA["ambient_sh_strength"]
    else:
        lighting = nodes.new("ShaderNodeBackground")
        lighting.inputs["Color"].default_value = [*DATA["ambient_color"], 1.0]
        lighting.inputs["Strength"].default_value = DATA["ambient_strength"]
    light_path = nodes.new("ShaderNodeLightPath")
    mix = nodes.new("ShaderNodeMixShader")
    output = nodes.new("ShaderNodeOutputWorld")
    links.new(light_path.outputs["Is Camera Ray"], mix.inputs["Fac"])
    links.new(lighting.outputs["Background"], mix.inputs[1])
    links.new(panorama.outputs["Background"], mix.inputs[2])
    links.new(mix.outputs["Shader"], output.inputs["Surface"])
    scene.world = world
    return suns


if __name__ == "__main__":
    build()
'''


def blender_data(scene: ExportScene, ambient: str = "sh") -> dict:
    """What the script builds, in Blender's frame and units (see the module's convention).

    Args:
        scene: the checked record.
        ambient: the paper's mode's World for non-camera rays: ``sh`` (the radiance SH of
            the record's ``ambient_sh``, where it has one) or ``constant`` (the uniform
            ambient); unused in residual mode.
    """
    k = scene.unit_factor
    suns = []
    for index, light in enumerate(scene.lights):
        color, strength = split_color(light.rgb, math.pi * k)
        suns.append(
            {
                "name": f"{scene.name}_sun_{index}",
                "strength": strength,
                "color": list(color),
                "angle_deg": light.lamp_angle_deg,
                "source_angle_deg": light.angle_deg,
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
        "residual": scene.residual,
        "residual_ref": scene.residual_ref,
        "residual_strength": k,
        "ambient_radiance_sh": None
        if scene.ambient_sh is None or ambient != "sh"
        else [list(row) for row in radiance_sh(scene.ambient_sh)],
        "ambient_sh_strength": k,
        "mapping_deg": list(BLENDER_MAPPING_ROTATION_DEG),
        "record": json.dumps(scene.record, allow_nan=False),
    }


def blender_script(scene: ExportScene, ambient: str = "sh") -> str:
    """The Blender Python script of a scene (``ambient``: see :func:`blender_data`)."""
    units_note = "W/m^2" if scene.units == "relative" else "W/m^2 times 683 (photometric)"
    data = json.dumps(blender_data(scene, ambient), allow_nan=False)
    # The docstring names the panorama in plain characters only: a quote could end it.
    shown = re.sub(r"[^A-Za-z0-9._/ -]", "_", scene.panorama)
    return _SCRIPT.format(panorama=shown, units_note=units_note, data=data)


def blender_script_bytes(scene: ExportScene, ambient: str = "sh") -> bytes:
    """The script as UTF-8 bytes (``ambient``: see :func:`blender_data`)."""
    return blender_script(scene, ambient).encode("utf-8")
