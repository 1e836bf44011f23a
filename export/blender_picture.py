"""The end-to-end picture of the Blender export: a white sphere in Cycles against lightfit's probe.

python export/blender_picture.py [PANORAMA] [--out export/blender_picture.png] [--samples 64]

Fits PANORAMA (default: the bundled examples/hdri/sunset.exr) with 4 lights, exports the
record as a Blender script, runs it in Blender's Python module (``$LIGHTFIT_BPY_PYTHON`` or
the ``make setup-blender`` venv) and renders a white Lambertian sphere (Diffuse BSDF,
albedo 1) with Cycles through an orthographic camera on +Z looking towards -Z, framed as
``lightfit render-probe`` frames the probe (``export/cycles_sphere.py``). The paper's mode;
``export/engines_pictures.py`` draws both modes for every target against the exact IBL.
Left: the probe under the record (the preview renderer's GLSL, its ambient the record's
``ambient_sh``, as the script's World gives it), middle: Cycles (the panorama behind it),
right: their difference times 10 on the sphere. Prints the relative RMS difference on the
sphere (Monte Carlo noise included).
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

# Renders a sphere in Cycles under an exported scene (the render tests' script too).
CYCLES_SPHERE = ROOT / "export" / "cycles_sphere.py"


def bpy_python() -> str:
    """A Python with bpy: ``$LIGHTFIT_BPY_PYTHON`` or the ``make setup-blender`` venv."""
    if os.environ.get("LIGHTFIT_BPY_PYTHON"):
        return os.environ["LIGHTFIT_BPY_PYTHON"]
    venv = ROOT / ".venv-blender" / "bin" / "python"
    if venv.exists():
        return str(venv)
    sys.exit("no Python with bpy: run `make setup-blender` or set LIGHTFIT_BPY_PYTHON")


def read_rgb(path: Path) -> torch.Tensor:
    """(H, W, 3) float32 linear RGB of an OpenEXR file, rows from the top."""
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
    python = bpy_python()
    with tempfile.TemporaryDirectory() as folder:
        records = Path(folder) / "lights.jsonl"
        fit = ["fit", args.panorama, "--lights", "4", "--out", str(records), "--readers", "1"]
        if main(fit):
            return 1
        record = read_records(records)[0]
        if main(["export", str(records), "--format", "blender", "--out", folder]):
            return 1
        script = next(Path(folder).glob("*.py"))
        out = Path(folder) / "cycles.exr"
        command = [python, str(CYCLES_SPHERE), str(script), str(out), "--size", str(SIZE),
                   "--samples", str(args.samples)]  # fmt: skip
        subprocess.run(command, check=True, capture_output=True)
        cycles = read_rgb(out)
    ctx = create_headless_context()
    try:
        # The script's World gives non-camera rays the SH of ambient_sh (its default ambient).
        sh = record.get("ambient_sh")
        sh = None if sh is None else torch.tensor(sh, dtype=torch.float32)
        ours = render_probe(ctx, light_set_from_record(record), SIZE, ambient_sh=sh)[..., :3]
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
