"""The end-to-end picture of the Blender export: a white sphere in Cycles against lightfit's probe.

python export/blender_picture.py [PANORAMA] [--out export/blender_picture.png] [--samples 64]

Fits PANORAMA (default: the bundled examples/hdri/sunset.exr) with 4 lights, exports the
record as a Blender script, runs it in Blender's Python module (``$LIGHTFIT_BPY_PYTHON`` or
the ``make setup-blender`` venv) and renders a white Lambertian sphere (Diffuse BSDF,
albedo 1) with Cycles through an orthographic camera on +Z looking towards -Z, framed as
``lightfit render-probe`` frames the probe. Left: the probe under the record (the preview
renderer's GLSL), middle: Cycles (the panorama behind it), right: their difference times 10
on the sphere. Prints the relative RMS difference on the sphere (Monte Carlo noise included).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import OpenEXR
import torch
from PIL import Image, ImageDraw

from lightfit_torch.cli import main
from lightfit_torch.records import light_set_from_record, read_records
from lightfit_torch.render import (
    create_headless_context,
    probe_image_normals,
    render_probe,
    to_display,
)

ROOT = Path(__file__).resolve().parent.parent
SIZE = 256

# Run by Blender's Python: argv = script, output EXR, size, samples.
_RENDER = """
import runpy, sys
import bpy
script, out, size, samples = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
bpy.ops.wm.read_factory_settings(use_empty=True)
runpy.run_path(script)["build"]()
scene = bpy.context.scene
bpy.ops.mesh.primitive_uv_sphere_add(segments=256, ring_count=128, radius=1.0)
sphere = bpy.context.active_object
bpy.ops.object.shade_smooth()
material = bpy.data.materials.new("white")
material.use_nodes = True
nodes = material.node_tree.nodes
nodes.clear()
diffuse = nodes.new("ShaderNodeBsdfDiffuse")
diffuse.inputs["Color"].default_value = (1, 1, 1, 1)
output = nodes.new("ShaderNodeOutputMaterial")
material.node_tree.links.new(diffuse.outputs["BSDF"], output.inputs["Surface"])
sphere.data.materials.append(material)
camera = bpy.data.objects.new("camera", bpy.data.cameras.new("camera"))
camera.data.type = "ORTHO"
camera.data.ortho_scale = 2.0
camera.location = (0.0, -10.0, 0.0)   # lightfit's +Z
camera.rotation_euler = (1.5707963267948966, 0.0, 0.0)  # looking along Blender +Y (our -Z)
scene.collection.objects.link(camera)
scene.camera = camera
scene.render.engine = "CYCLES"
scene.cycles.samples = samples
scene.cycles.use_denoising = False
scene.render.resolution_x = scene.render.resolution_y = size
scene.render.image_settings.file_format = "OPEN_EXR"
scene.render.filepath = out
bpy.ops.render.render(write_still=True)
"""


def _bpy_python() -> str:
    if os.environ.get("LIGHTFIT_BPY_PYTHON"):
        return os.environ["LIGHTFIT_BPY_PYTHON"]
    venv = ROOT / ".venv-blender" / "bin" / "python"
    if venv.exists():
        return str(venv)
    sys.exit("no Python with bpy: run `make setup-blender` or set LIGHTFIT_BPY_PYTHON")


def _read_rgb(path: Path) -> torch.Tensor:
    with OpenEXR.File(str(path)) as exr:
        channels = exr.channels()
        if "RGBA" in channels:
            pixels = channels["RGBA"].pixels[..., :3]
        else:
            pixels = np.stack([channels[c].pixels for c in "RGB"], axis=-1)
    return torch.from_numpy(np.ascontiguousarray(pixels, dtype=np.float32))


def main_picture() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("panorama", nargs="?", default=str(ROOT / "examples/hdri/sunset.exr"))
    parser.add_argument("--out", default=str(ROOT / "export" / "blender_picture.png"))
    parser.add_argument("--samples", type=int, default=64)
    args = parser.parse_args()
    python = _bpy_python()
    with tempfile.TemporaryDirectory() as folder:
        records = Path(folder) / "lights.jsonl"
        fit = ["fit", args.panorama, "--lights", "4", "--out", str(records), "--readers", "1"]
        if main(fit):
            return 1
        record = read_records(records)[0]
        if main(["export", str(records), "--format", "blender", "--out", folder]):
            return 1
        script = next(Path(folder).glob("*.py"))
        render = Path(folder) / "render.py"
        render.write_text(_RENDER)
        out = Path(folder) / "cycles.exr"
        command = [python, str(render), str(script), str(out), str(SIZE), str(args.samples)]
        subprocess.run(command, check=True, capture_output=True)
        cycles = _read_rgb(out)
    ctx = create_headless_context()
    try:
        ours = render_probe(ctx, light_set_from_record(record), SIZE)[..., :3]
    finally:
        ctx.release()
    normals, inside = probe_image_normals(SIZE)
    core = inside & (normals[..., 2] > 0.2)  # away from the silhouette's anti-aliasing
    difference = (ours - cycles).abs() * inside.unsqueeze(-1)
    rms = float((ours - cycles)[core].square().mean().sqrt() / ours[core].square().mean().sqrt())
    exposure = -torch.log2(ours.max()).item()
    panels = [ours, cycles, difference * 10.0]
    labels = ["lightfit record (GLSL)", "Blender script (Cycles)", "|difference| x 10"]
    sheet = Image.new("RGB", (3 * SIZE, SIZE + 20), "black")
    draw = ImageDraw.Draw(sheet)
    for k, (panel, label) in enumerate(zip(panels, labels, strict=True)):
        sheet.paste(Image.fromarray(to_display(panel, exposure).numpy()), (k * SIZE, 20))
        draw.text((k * SIZE + 6, 4), label, fill="white")
    sheet.save(args.out)
    report = {"out": args.out, "samples": args.samples, "rel_rms_on_sphere": rms}
    print(json.dumps(report))
    return 0


if __name__ == "__main__":
    sys.exit(main_picture())
