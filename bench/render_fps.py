"""Frames per second of the preview scene against a bare textured pass, headless, same GL.

The scene of ``lightfit preview`` on a bundled panorama at 1280 x 720 with 4x multisampling
(resolved every frame, as ``lightfit view`` does): 8 lights spread round the sky above the
horizon, every one casting a soft shadow (their sizes spread from a sun's 0.53 degrees to 15),
the objects in the ``glossy`` material reflecting a residual environment (the panorama
itself stands in for it: what the reflection shows costs the same). The **bare pass** is one
full-screen draw of the panorama as a texture (one bilinear lookup per pixel, the display
encoding as the scene's shaders write it) into a target of the same size and multisampling,
resolved the same way: the least a frame that shows the panorama can cost on this GL.

The camera turns a little every frame. The camera only turns, so what does not depend on where
it looks is made once per scene, when the scene (its lights and objects) is made, and reused
by every frame, as ``lightfit view`` does: the panorama's cube map, the floor's radiance with
the soft shadows (the analytic disc occlusion on a floor texture, at this view shown through a
copy of the background's cube map with it baked in), the glossy reflection's cube map (the
prefiltered environment and the lights' highlights) and the objects' back-to-front order.
They are made before the timing (``scene_setup_s``: the scene's construction and its first
frame); each timed frame draws the background and the objects.
After the warm-up, ``--rounds`` runs of ``--frames`` frames of each are timed, alternating,
each ended by ``ctx.finish()``; no pixels are read back. ``fps`` is the best round (the least
disturbed by other work on the machine, as ``timeit`` reports), ``fps_median`` the median;
``ratio`` is the scene's best over the bare pass's best. ``cpu_ratio`` is the same ratio of
the best rounds' process CPU time per frame (llvmpipe's threads included): on a machine shared
with other work, wall-clock rounds stretch with it, the CPU time a frame takes much less.

    python bench/render_fps.py [--size 1280x720] [--lights 8] [--frames 100] [--rounds 5]
                               [--material matte|glossy|metal] [--samples 4] [--no-shadows]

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

import moderngl
import numpy as np
import torch

from lightfit_torch.cli.render import parse_size
from lightfit_torch.frames import azimuth_elevation_to_direction
from lightfit_torch.io import load_panorama
from lightfit_torch.records import LightSet
from lightfit_torch.render import shaders
from lightfit_torch.render.context import create_headless_context, renderer_name
from lightfit_torch.render.gl import set_uniform
from lightfit_torch.render.lighting import SceneLighting
from lightfit_torch.render.scene import (
    HALF_MAX,
    MATERIALS,
    PREVIEW_SAMPLES,
    Camera,
    PreviewScene,
    srgb_target,
)
from lightfit_torch.render.scene import resolve as resolve_samples

PANORAMA = Path(__file__).resolve().parent.parent / "examples" / "hdri" / "courtyard.exr"
WARM_UP_FRAMES = 10
# How far the camera swings (degrees of yaw) while timed, keeping the objects in view.
SWING_DEG = 8.0
# The lights' angular diameters run from the sun's to a softbox's.
ANGLES_DEG = (0.53, 15.0)


def spread_lights(n_lights: int) -> LightSet:
    """n lights at azimuths spread round the sky and elevations from 20 to 70 degrees."""
    k = torch.arange(n_lights, dtype=torch.float64)
    azimuth = torch.deg2rad(k * (360.0 / max(n_lights, 1)) - 150.0)
    elevation = torch.deg2rad(20.0 + 50.0 * k / max(n_lights - 1, 1))
    directions = azimuth_elevation_to_direction(torch.stack((azimuth, elevation), dim=-1))
    radiance = torch.linspace(1.0, 0.2, n_lights).unsqueeze(-1) * torch.tensor([1.0, 0.95, 0.9])
    return LightSet(torch.tensor([0.2, 0.2, 0.22]), directions.float(), radiance.float(), 1.0)


def bench_lighting(panorama: torch.Tensor, n_lights: int) -> SceneLighting:
    """Residual mode: the spread lights, sized from the sun's to a softbox's, the panorama as
    the reflected environment, a constant SH term of the lights' ambient."""
    lights = spread_lights(n_lights)
    angles = torch.linspace(*ANGLES_DEG, n_lights) if n_lights > 1 else torch.tensor([0.53])
    ambient_sh = torch.zeros(9, 3)
    ambient_sh[0] = lights.ambient / 0.282095
    return SceneLighting(lights, angles[:n_lights], ambient_sh, panorama)


class BarePass:
    """One full-screen draw of the panorama as a texture: ``shaders.BARE_FRAGMENT``."""

    def __init__(self, ctx: moderngl.Context, panorama: torch.Tensor) -> None:
        height, width, _ = panorama.shape
        pixels = panorama.float().clamp(0.0, HALF_MAX).numpy().astype(np.float16)
        self.texture = ctx.texture((width, height), 3, pixels.tobytes(), dtype="f2")
        self.texture.filter = (moderngl.LINEAR, moderngl.LINEAR)
        # The display transform as the scene's shaders write it for an 8-bit target.
        self.program = ctx.program(
            vertex_shader=shaders.program_source(shaders.FULLSCREEN_VERTEX),
            fragment_shader=shaders.program_source(shaders.BARE_FRAGMENT, 0, "ENCODE_SRGB"),
        )
        self.vertex_array = ctx.vertex_array(self.program, [])
        self.ctx = ctx

    def render(self, framebuffer: moderngl.Framebuffer, exposure_ev: float) -> None:
        framebuffer.use()
        self.ctx.enable_only(moderngl.NOTHING)
        set_uniform(self.program, "panorama", 0)
        set_uniform(self.program, "size", tuple(float(x) for x in framebuffer.size))
        set_uniform(self.program, "exposure_scale", float(2.0**exposure_ev))
        self.texture.use(location=0)
        self.vertex_array.render(moderngl.TRIANGLES, vertices=3)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size", default="1280x720")
    parser.add_argument("--lights", type=int, default=8)
    parser.add_argument("--frames", type=int, default=100, help="frames per timed round")
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--material", choices=tuple(MATERIALS), default="glossy")
    parser.add_argument("--samples", type=int, default=PREVIEW_SAMPLES)
    parser.add_argument("--no-shadows", action="store_true")
    args = parser.parse_args()
    width, height = parse_size(args.size)

    ctx = create_headless_context()
    panorama = load_panorama(PANORAMA)
    samples = min(args.samples, ctx.max_samples) if args.samples > 1 else 0
    target = srgb_target(ctx, width, height, samples)
    resolved = srgb_target(ctx, width, height) if samples else target
    shadows = not args.no_shadows
    # What is made once per scene: the scene's construction and its first frame.
    start = time.perf_counter()
    scene = PreviewScene(ctx, panorama, bench_lighting(panorama, args.lights), None, args.material)
    scene.render(target, Camera(), exposure_ev=-1.0, shadows=shadows)
    ctx.finish()
    setup_s = time.perf_counter() - start
    bare = BarePass(ctx, panorama)
    frame = 0

    def scene_frames(count: int) -> None:
        nonlocal frame
        for _ in range(count):
            camera = Camera(yaw_deg=SWING_DEG * math.sin(frame * 0.05))
            scene.render(target, camera, exposure_ev=-1.0, shadows=shadows)
            resolve()
            frame += 1
        ctx.finish()

    def bare_frames(count: int) -> None:
        for _ in range(count):
            bare.render(target, exposure_ev=-1.0)
            resolve()
        ctx.finish()

    def resolve() -> None:
        if resolved is not target:
            resolve_samples(ctx, resolved, target)

    def timed(render_frames) -> tuple[float, float]:
        """Frames per second, and process CPU seconds per frame."""
        start, cpu = time.perf_counter(), time.process_time()
        render_frames(args.frames)
        elapsed, cpu = time.perf_counter() - start, time.process_time() - cpu
        return args.frames / elapsed, cpu / args.frames

    scene_frames(WARM_UP_FRAMES)
    bare_frames(WARM_UP_FRAMES)
    scene_rates, bare_rates, scene_cpu, bare_cpu = [], [], [], []
    for _ in range(args.rounds):
        rate, cpu = timed(scene_frames)
        scene_rates.append(rate)
        scene_cpu.append(cpu)
        rate, cpu = timed(bare_frames)
        bare_rates.append(rate)
        bare_cpu.append(cpu)
    result = {
        "ratio": round(max(scene_rates) / max(bare_rates), 3),
        "cpu_ratio": round(min(bare_cpu) / min(scene_cpu), 3),
        "fps": round(max(scene_rates), 1),
        "fps_median": round(statistics.median(scene_rates), 1),
        "frame_ms": round(1000.0 / max(scene_rates), 2),
        "bare_fps": round(max(bare_rates), 1),
        "bare_fps_median": round(statistics.median(bare_rates), 1),
        "bare_frame_ms": round(1000.0 / max(bare_rates), 2),
        "frame_cpu_ms": round(1000.0 * min(scene_cpu), 2),
        "bare_frame_cpu_ms": round(1000.0 * min(bare_cpu), 2),
        "scene_setup_s": round(setup_s, 2),
        "width": width,
        "height": height,
        "samples": samples,
        "lights": args.lights,
        "light_angles_deg": list(ANGLES_DEG),
        "material": args.material,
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
