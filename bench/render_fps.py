"""Frames per second of the preview scene: 1280 x 720, 8 lights, projected shadows, headless.

The scene of ``lightfit preview`` on a bundled panorama, with 8 lights spread round the sky
above the horizon (so that every one casts shadows, the most the shadow pass ever draws) and
the real-time path of ``lightfit view`` (an sRGB target, no multisampling). The camera turns a
little every frame, so nothing can be reused from one frame to the next. After a warm-up,
``--rounds`` runs of ``--frames`` frames are timed, each ended by ``ctx.finish()``; no pixels
are read back. ``fps`` is the best round (the least disturbed by other work on the machine,
as ``timeit`` reports), ``fps_median`` the median round.

    python bench/render_fps.py [--size 1280x720] [--lights 8] [--frames 200] [--rounds 5]

Prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import time
from pathlib import Path

import torch

from lightfit_torch.cli.render import parse_size
from lightfit_torch.frames import azimuth_elevation_to_direction
from lightfit_torch.io import load_panorama
from lightfit_torch.records import LightSet
from lightfit_torch.render.context import create_headless_context, renderer_name
from lightfit_torch.render.scene import Camera, PreviewScene, srgb_target

PANORAMA = Path(__file__).resolve().parent.parent / "examples" / "hdri" / "courtyard.exr"
WARM_UP_FRAMES = 20
# How far the camera swings (degrees of yaw) while timed, keeping the objects in view.
SWING_DEG = 8.0


def spread_lights(n_lights: int) -> LightSet:
    """n lights at azimuths spread round the sky and elevations from 20 to 70 degrees."""
    k = torch.arange(n_lights, dtype=torch.float64)
    azimuth = torch.deg2rad(k * (360.0 / max(n_lights, 1)) - 150.0)
    elevation = torch.deg2rad(20.0 + 50.0 * k / max(n_lights - 1, 1))
    directions = azimuth_elevation_to_direction(torch.stack((azimuth, elevation), dim=-1))
    radiance = torch.linspace(1.0, 0.2, n_lights).unsqueeze(-1) * torch.tensor([1.0, 0.95, 0.9])
    return LightSet(torch.tensor([0.2, 0.2, 0.22]), directions.float(), radiance.float(), 1.0)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", default="1280x720")
    parser.add_argument("--lights", type=int, default=8)
    parser.add_argument("--frames", type=int, default=200, help="frames per timed round")
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--no-shadows", action="store_true")
    args = parser.parse_args()
    width, height = parse_size(args.size)

    ctx = create_headless_context()
    scene = PreviewScene(ctx, load_panorama(PANORAMA), spread_lights(args.lights))
    target = srgb_target(ctx, width, height)
    shadows = not args.no_shadows
    frame = 0

    def render_frames(count: int) -> None:
        nonlocal frame
        for _ in range(count):
            camera = Camera(yaw_deg=SWING_DEG * math.sin(frame * 0.05))
            scene.render(target, camera, exposure_ev=-1.0, shadows=shadows)
            frame += 1
        ctx.finish()

    render_frames(WARM_UP_FRAMES)
    rates = []
    for _ in range(args.rounds):
        start = time.perf_counter()
        render_frames(args.frames)
        rates.append(args.frames / (time.perf_counter() - start))
    result = {
        "fps": round(max(rates), 1),
        "fps_median": round(statistics.median(rates), 1),
        "frame_ms": round(1000.0 / max(rates), 2),
        "width": width,
        "height": height,
        "lights": args.lights,
        "shadows": shadows,
        "frames_per_round": args.frames,
        "rounds": args.rounds,
        "renderer": renderer_name(ctx),
        "gl_version": ctx.info.get("GL_VERSION"),
        "cpu_count": os.cpu_count(),
        "panorama": PANORAMA.name,
    }
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
