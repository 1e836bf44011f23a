"""Cycles' picture of a sphere under an exported scene; run by a Python with ``bpy``.

.venv-blender/bin/python export/cycles_sphere.py SCENE OUT.exr [--size 32] [--samples 2048]
    [--material white|mirror] [--bounces 1] [--sun-strength-scale 1] [--sun-angle-scale 1]

SCENE is either a script of ``lightfit export --format blender`` (its ``build()`` makes the
suns and the World) or a ``.usda`` of ``--format usd``, read by Blender's own importer
(``bpy.ops.wm.usd_import`` into a scene that has a World, so that the importer turns a dome
light into it). A sphere of radius 1 at the origin, seen through an orthographic camera of
half-width 1 on lightfit's +Z (Blender's -Y) looking along -Z: the pixel (i, j) from the top
left shows the sphere point (x, y, sqrt(1 - x^2 - y^2)), x = (j + 0.5) / size * 2 - 1 and
y = 1 - (i + 0.5) / size * 2, lightfit's frame. ``white``: a Diffuse BSDF of albedo 1
(radiance = irradiance / pi); ``mirror``: a Glossy BSDF of colour 1 and roughness 0 (the
radiance along the reflected ray). Linear output (Standard view transform), no denoising, no
adaptive sampling, a box pixel filter one pixel wide (each pixel is the mean over its own
square), 32-bit OpenEXR. Prints one line ``REPORT {json}``: every Sun lamp's strength,
colour and angle (radians), in the export's order (the number ending its
name), and the World's environment images with the strengths of their
Background shaders, as loaded. ``--sun-strength-scale`` and ``--sun-angle-scale`` multiply
every Sun's strength and angle after loading (to undo an importer's own convention; the
report gives them as loaded).
"""

import argparse
import json
import math
import re
import runpy
import sys

import bpy


def _arguments() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("scene")
    parser.add_argument("out")
    parser.add_argument("--size", type=int, default=32)
    parser.add_argument("--samples", type=int, default=2048)
    parser.add_argument("--material", choices=("white", "mirror"), default="white")
    parser.add_argument("--bounces", type=int, default=1)
    parser.add_argument("--sun-strength-scale", type=float, default=1.0)
    parser.add_argument("--sun-angle-scale", type=float, default=1.0)
    argv = sys.argv[sys.argv.index("--") + 1 :] if "--" in sys.argv else sys.argv[1:]
    return parser.parse_args(argv)


def _load(scene_path: str) -> None:
    bpy.ops.wm.read_factory_settings(use_empty=True)
    scene = bpy.context.scene
    if scene_path.endswith((".usd", ".usda", ".usdc", ".usdz")):
        scene.world = bpy.data.worlds.new("imported")
        bpy.ops.wm.usd_import(filepath=scene_path)
    else:
        runpy.run_path(scene_path)["build"](scene)


def _material(kind: str):
    material = bpy.data.materials.new(kind)
    material.use_nodes = True
    nodes = material.node_tree.nodes
    nodes.clear()
    if kind == "white":
        bsdf = nodes.new("ShaderNodeBsdfDiffuse")
    else:
        bsdf = nodes.new("ShaderNodeBsdfGlossy")
        bsdf.inputs["Roughness"].default_value = 0.0
    bsdf.inputs["Color"].default_value = (1, 1, 1, 1)
    output = nodes.new("ShaderNodeOutputMaterial")
    material.node_tree.links.new(bsdf.outputs["BSDF"], output.inputs["Surface"])
    return material


def _world_report(scene) -> list[dict]:
    if scene.world is None or not scene.world.use_nodes:
        return []
    nodes = scene.world.node_tree.nodes
    backgrounds = [n for n in nodes if n.type == "BACKGROUND"]
    report = []
    for node in nodes:
        if node.type == "TEX_ENVIRONMENT":
            feeds = [b for b in backgrounds if b.inputs["Color"].links
                     and b.inputs["Color"].links[0].from_node == node]  # fmt: skip
            report.append({
                "image": bpy.path.abspath(node.image.filepath) if node.image else None,
                "strength": feeds[0].inputs["Strength"].default_value if feeds else None,
            })  # fmt: skip
    return report


def main() -> None:
    args = _arguments()
    _load(args.scene)
    scene = bpy.context.scene
    suns = [o for o in scene.objects if o.type == "LIGHT" and o.data.type == "SUN"]
    suns.sort(key=lambda o: int(re.search(r"(\d+)$", o.name).group(1)))  # the export's order
    loaded = [{"name": o.name, "strength": o.data.energy, "color": list(o.data.color),
               "angle": o.data.angle} for o in suns]  # fmt: skip
    for sun in suns:
        sun.data.energy *= args.sun_strength_scale
        sun.data.angle *= args.sun_angle_scale
    bpy.ops.mesh.primitive_uv_sphere_add(segments=128, ring_count=64, radius=1.0)
    sphere = bpy.context.active_object
    bpy.ops.object.shade_smooth()
    sphere.data.materials.append(_material(args.material))
    camera = bpy.data.objects.new("camera", bpy.data.cameras.new("camera"))
    camera.data.type = "ORTHO"
    camera.data.ortho_scale = 2.0
    camera.location = (0.0, -10.0, 0.0)  # lightfit's +Z
    camera.rotation_euler = (math.pi / 2, 0.0, 0.0)  # looking along Blender's +Y, our -Z
    scene.collection.objects.link(camera)
    scene.camera = camera
    scene.render.engine = "CYCLES"
    scene.cycles.device = "CPU"
    scene.cycles.samples = args.samples
    scene.cycles.use_adaptive_sampling = False
    scene.cycles.use_denoising = False
    scene.cycles.max_bounces = args.bounces
    scene.cycles.pixel_filter_type = "BOX"
    scene.cycles.filter_width = 1.0
    scene.render.threads_mode = "FIXED"
    scene.render.threads = 2
    scene.view_settings.view_transform = "Standard"
    scene.render.resolution_x = scene.render.resolution_y = args.size
    scene.render.resolution_percentage = 100
    scene.render.image_settings.file_format = "OPEN_EXR"
    scene.render.image_settings.color_depth = "32"
    scene.render.filepath = args.out
    bpy.ops.render.render(write_still=True)
    report = {"suns": loaded, "world": _world_report(scene)}
    print("REPORT " + json.dumps(report))


main()
