"""The end-to-end picture of the glTF export: a white sphere lit from the record and from the file.

python export/gltf_picture.py [PANORAMA] [--out export/gltf_picture.png]

Fits PANORAMA (default: the bundled examples/hdri/sunset.exr) with 4 lights, exports the
record to glTF, reads the lights back from the .gltf, and renders the probe sphere with the
preview renderer's GLSL shader under each: left the record, middle the glTF, right their
difference times 1000. Prints the largest difference relative to the brightest pixel.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import torch
from PIL import Image, ImageDraw

from lightfit_torch.cli import main
from lightfit_torch.engines.gltf import light_set_from_gltf
from lightfit_torch.records import light_set_from_record, read_records
from lightfit_torch.render import create_headless_context, render_probe, to_display

ROOT = Path(__file__).resolve().parent.parent
SIZE = 256


def main_picture() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("panorama", nargs="?", default=str(ROOT / "examples/hdri/sunset.exr"))
    parser.add_argument("--out", default=str(ROOT / "export" / "gltf_picture.png"))
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as folder:
        records = Path(folder) / "lights.jsonl"
        code = main(
            ["fit", args.panorama, "--lights", "4", "--out", str(records), "--readers", "1"]
        )
        if code:
            return code
        record = read_records(records)[0]
        exported = Path(folder) / "gltf"
        code = main(["export", str(records), "--format", "gltf", "--out", str(exported)])
        if code:
            return code
        gltf = next(exported.glob("*.gltf"))
        from_file = light_set_from_gltf(gltf.read_bytes())
    ctx = create_headless_context()
    try:
        ours = render_probe(ctx, light_set_from_record(record), SIZE)
        theirs = render_probe(ctx, from_file, SIZE)
    finally:
        ctx.release()
    peak = float(ours[..., :3].max())
    difference = (ours[..., :3] - theirs[..., :3]).abs()
    exposure = -torch.log2(torch.tensor(peak)).item()
    panels = [ours[..., :3], theirs[..., :3], difference * 1000.0]
    labels = ["lightfit record", "exported glTF", "|difference| x 1000"]
    sheet = Image.new("RGB", (3 * SIZE, SIZE + 20), "black")
    draw = ImageDraw.Draw(sheet)
    for k, (panel, label) in enumerate(zip(panels, labels, strict=True)):
        pixels = to_display(panel, exposure)
        sheet.paste(Image.fromarray(pixels.numpy()), (k * SIZE, 20))
        draw.text((k * SIZE + 6, 4), label, fill="white")
    sheet.save(args.out)
    relative = float(difference.max()) / peak
    print(json.dumps({"out": args.out, "panorama": args.panorama, "max_rel_difference": relative}))
    return 0


if __name__ == "__main__":
    sys.exit(main_picture())
