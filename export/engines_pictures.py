"""Pictures of the engine exports: a white and a mirror sphere per target beside the exact IBL.

python export/engines_pictures.py [PANORAMA] [--out-dir docs] [--size 128] [--samples 512]
    [--mirror-samples 32] [--targets threejs,cycles,usd-blender]

Fits PANORAMA (default: the bundled examples/hdri/courtyard.exr) twice with ``lightfit fit``,
in the paper's mode (``--lights 4``: lights + ambient stand for all of its light) and in
residual mode (``--residual DIR``: the compact sources as lights + the residual environment),
exports both records (``lightfit export``) and renders, per target, a sphere of radius 1
through an orthographic camera on +Z (``engines.spheres``' picture convention):

- ``threejs``: the ``--format threejs`` scene in headless Chromium (``export/js/
  white_sphere.html``: MeshStandardMaterial roughness 1 metalness 0, or metalness 1
  roughness 0 for the mirror);
- ``cycles``: the ``--format blender`` script in Cycles (``export/cycles_sphere.py``: a
  Diffuse BSDF, or a Glossy BSDF of roughness 0 for the mirror);
- ``usd-blender``: the ``--format usd`` stage read by Blender's own USD importer and
  rendered by the same Cycles script, as imported (the importer's conventions included).

Each picture, ``OUT_DIR/engines_<target>.png``, holds two rows, the white sphere and the
mirror sphere, and three columns: the exact reference (white: ``ibl.probe_radiance`` of the
panorama at each pixel's normal; mirror: the panorama along each pixel's reflected
directions, 4 x 4 a pixel), the paper's mode and residual mode. Each panel of an engine is
labelled with its relative RMS against the reference on the sphere's core (0.9 of its
radius; the mirror's on the pixels of the core whose reflected directions all lie 10 degrees
outside every source's disc, the residual-mode record's sources: what the environment
shows, not the lamps); outside the sphere is black. Cycles' samples a pixel: ``--samples``
for the white sphere (its noise is in the error: about 3 % at 512), ``--mirror-samples``
for the mirror. One exposure for the whole picture (the white
reference's brightest pixel at 1). Prints a JSON report of every error. Needs Chromium and
three.js (``make setup``) for threejs and bpy (``make setup-blender`` or
``$LIGHTFIT_BPY_PYTHON``) for the other two.
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import torch
from blender_picture import bpy_python, read_rgb  # export/, beside this script
from PIL import Image, ImageDraw

from lightfit_torch.cli import main
from lightfit_torch.engines.spheres import (
    clear_of_sources,
    footprint_normals,
    latlong_radiance,
    mirror_directions,
)
from lightfit_torch.ibl import probe_radiance
from lightfit_torch.io import read_panorama
from lightfit_torch.records import read_records
from lightfit_torch.render import probe_image_normals, to_display

ROOT = Path(__file__).resolve().parent.parent
JS = ROOT / "export" / "js"
CYCLES_SPHERE = ROOT / "export" / "cycles_sphere.py"
TARGETS = ("threejs", "cycles", "usd-blender")
FORMATS = {"threejs": "threejs", "cycles": "blender", "usd-blender": "usd"}
TITLES = {
    "threejs": "three.js (headless Chromium, WebGL)",
    "cycles": "Blender script (Cycles)",
    "usd-blender": "USD via Blender 4.5's import (Cycles), as imported",
}
MATERIALS = ("white", "mirror")
MODES = ("paper", "residual")
CORE_RADIUS = 0.9
MIRROR_CLEARANCE_DEG = 10.0
LABEL = 16


def cycles_sphere(scene: Path, material: str, size: int, samples: int) -> torch.Tensor:
    """``export/cycles_sphere.py`` on an exported scene (a Blender script or a .usda)."""
    out = scene.with_name(f"{scene.stem}.{material}.exr")
    command = [bpy_python(), str(CYCLES_SPHERE), str(scene), str(out), "--size", str(size),
               "--samples", str(samples), "--material", material]  # fmt: skip
    subprocess.run(command, check=True, capture_output=True)
    return read_rgb(out).double()


def threejs_sphere(serve: Path, scene: Path, material: str, size: int) -> torch.Tensor:
    """white_sphere.html's front view (the camera on +Z) of a three.js scene under ``serve``,
    rows from the top."""
    sys.path.insert(0, str(ROOT / "tests"))
    from chromium import run_page  # the tests' headless Chromium runner

    page = f"white_sphere.html?scene={scene.relative_to(serve)}&size={size}&views=1"
    report = run_page(serve, f"{page}&material={material}")
    pixels = torch.tensor(report["views"][0]["pixels"], dtype=torch.float64)
    return pixels.view(size, size, 4)[..., :3].flip(0)


def references(
    panorama: torch.Tensor, size: int, sources: list[dict]
) -> tuple[dict[str, torch.Tensor], dict[str, torch.Tensor]]:
    """The exact white and mirror spheres (S, S, 3) of a panorama (H, W, 3), and the pixels
    (S, S) each is compared on: the core, and for the mirror the core clear of ``sources``
    (records' lights)."""
    normals, inside = probe_image_normals(size)
    core = inside & (normals[..., :2].square().sum(-1) < CORE_RADIUS**2)
    white = torch.zeros(size, size, 3, dtype=torch.float64)
    white[inside] = probe_radiance(panorama[None], normals[inside])[0].double()
    points, _ = footprint_normals(size, 4)
    reflected = mirror_directions(points)
    mirror = latlong_radiance(panorama, reflected).mean(dim=-2)
    towards = torch.tensor([light["direction"] for light in sources], dtype=torch.float64)
    angles = torch.tensor([light["angle_deg"] for light in sources], dtype=torch.float64)
    clear = clear_of_sources(reflected, towards.view(-1, 3), angles, MIRROR_CLEARANCE_DEG)
    exact = {"white": white, "mirror": mirror * inside.unsqueeze(-1)}
    return exact, {"white": core, "mirror": core & clear}


def fit_and_export(panorama: Path, folder: Path, targets: list[str]) -> tuple[dict, dict]:
    """Both modes' records of ``panorama`` ({mode: record}) exported for every target
    ({(target, mode): file})."""
    files, records = {}, {}
    for mode in MODES:
        lines = folder / f"{mode}.jsonl"
        fit = ["fit", str(panorama), "--out", str(lines), "--readers", "1"]
        fit += ["--lights", "4"] if mode == "paper" else ["--residual", str(folder / "residual")]
        if main(fit):
            sys.exit(f"lightfit fit failed on {panorama}")
        (records[mode],) = read_records(lines)
        for target in targets:
            out = folder / f"{target}-{mode}"
            if main(["export", str(lines), "--format", FORMATS[target], "--out", str(out)]):
                sys.exit(f"lightfit export --format {FORMATS[target]} failed")
            (files[target, mode],) = [p for p in out.iterdir() if p.is_file()]
    return records, files


def sheet(title: str, panels: list[list[tuple[str, torch.Tensor]]], exposure: float) -> Image:
    """Rows of labelled (S, S, 3) linear panels under a title line."""
    size = panels[0][0][1].shape[0]
    columns = len(panels[0])
    picture = Image.new("RGB", (columns * size, LABEL + len(panels) * (size + LABEL)), "black")
    draw = ImageDraw.Draw(picture)
    draw.text((6, 2), title, fill="white")
    for row, line in enumerate(panels):
        top = LABEL + row * (size + LABEL)
        for column, (label, panel) in enumerate(line):
            image = Image.fromarray(to_display(panel, exposure).numpy())
            picture.paste(image, (column * size, top + LABEL))
            draw.text((column * size + 4, top + 2), label, fill="white")
    return picture


def main_pictures() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("panorama", nargs="?", default=str(ROOT / "examples/hdri/courtyard.exr"))
    parser.add_argument("--out-dir", default=str(ROOT / "docs"))
    parser.add_argument("--size", type=int, default=128)
    parser.add_argument("--samples", type=int, default=512)
    parser.add_argument("--mirror-samples", type=int, default=32)
    parser.add_argument("--targets", default=",".join(TARGETS))
    args = parser.parse_args()
    targets = args.targets.split(",")
    unknown = sorted(set(targets) - set(TARGETS))
    if unknown:
        sys.exit(f"unknown targets {unknown}; choose from {', '.join(TARGETS)}")
    size = args.size
    _, inside = probe_image_normals(size)
    samples = {"white": args.samples, "mirror": args.mirror_samples}
    report = {"panorama": args.panorama, "size": size, "samples": samples, "errors": {}}
    with tempfile.TemporaryDirectory() as temporary:
        folder = Path(temporary)
        panorama = folder / Path(args.panorama).name
        shutil.copy(args.panorama, panorama)
        pixels = read_panorama(panorama).pixels.double()
        records, files = fit_and_export(panorama, folder, targets)
        exact, compared = references(pixels, size, records["residual"]["lights"])
        exposure = -math.log2(float(exact["white"].max()))
        if "threejs" in targets:
            (folder / "three").symlink_to(JS / "node_modules" / "three")
            for name in ("white_sphere.html", "lightfit_scene.js"):
                shutil.copy(JS / name, folder / name)
        for target in targets:
            rows, errors = [], {}
            for material in MATERIALS:
                row = [(f"{material}: exact IBL", exact[material])]
                where = compared[material]
                for mode in MODES:
                    scene = files[target, mode]
                    if target == "threejs":
                        seen = threejs_sphere(folder, scene, material, size)
                    else:
                        seen = cycles_sphere(scene, material, size, samples[material])
                    wanted = exact[material][where]
                    error = float((seen[where] - wanted).norm() / wanted.norm())
                    errors[f"{material} {mode}"] = round(error, 4)
                    label = f"{mode}: {100 * error:.1f} %"
                    row.append((label, seen * inside.unsqueeze(-1)))
                rows.append(row)
            Path(args.out_dir).mkdir(parents=True, exist_ok=True)
            out = Path(args.out_dir) / f"engines_{target.replace('-', '_')}.png"
            title = f"{TITLES[target]}, {Path(args.panorama).name}"
            sheet(title, rows, exposure).save(out)
            report["errors"][target] = errors
            print(json.dumps({"out": str(out), "errors": errors}), flush=True)
    print(json.dumps(report))
    return 0


if __name__ == "__main__":
    sys.exit(main_pictures())
