"""The renderer against the torch model and the frame conventions, rendering for real (EGL)."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import OpenEXR
import pytest
import torch
from PIL import Image
from synthetic import SAMPLE_FILES, SAMPLES, STORED_LAYOUTS, disc_panorama, write_auto_records

from lightfit_torch.batch.pipeline import FitOptions, fit_panoramas
from lightfit_torch.cli import main
from lightfit_torch.frames import azimuth_elevation_to_direction, direction_to_uv
from lightfit_torch.io import read_panorama
from lightfit_torch.io.layouts import (
    direction_to_image_uv,
    image_uv_to_direction,
    pixel_geometry,
    to_latlong,
)
from lightfit_torch.model import shade
from lightfit_torch.records import LightSet, fit_record, light_set_from_record, read_records
from lightfit_torch.render import (
    Box,
    Camera,
    PreviewScene,
    Sphere,
    Stage,
    create_headless_context,
    probe_image_normals,
    render_probe,
)
from lightfit_torch.render.scene import back_to_front, stage_mesh
from lightfit_torch.render.sheet import (
    CHOSEN,
    CHOSEN_RING,
    CURVE,
    MAX_ERROR_LINE,
    PLOT_BACKGROUND,
    ErrorCurve,
    _CurveAxes,
    _Layout,
    _panorama_panel,
    error_curve_panel,
    sheet_size,
)

# The parity bound of the issue: GLSL shade vs torch shade over the probe disc.
PROBE_REL_TOL = 1e-3
# Shadow ratios are baked through RGBA8 targets: each blocked light's share is rounded to 1/255
# (the floor's radiance with them is kept in half floats, a part in 2000).
SHADOW_RATIO_ATOL = 2 * 0.5 / 255 + 1e-4
FLOOR = -1.0


@pytest.fixture(scope="module")
def ctx():
    context = create_headless_context()
    yield context
    context.release()


def lights_from_angles(ambient, angles_deg, radiance, ka=1.0) -> LightSet:
    """Lights at (azimuth, elevation) in degrees, with (N, 3) RGB radiance."""
    az_el = torch.deg2rad(torch.tensor(angles_deg, dtype=torch.float64).reshape(-1, 2))
    return LightSet(
        torch.tensor(ambient, dtype=torch.float32),
        azimuth_elevation_to_direction(az_el).float(),
        torch.tensor(radiance, dtype=torch.float32).reshape(-1, 3),
        ka,
    )


def random_lights(n_lights: int, seed: int, ka: float) -> LightSet:
    generator = torch.Generator().manual_seed(seed)
    directions = torch.randn(n_lights, 3, generator=generator)
    directions = directions / directions.norm(dim=-1, keepdim=True)
    radiance = torch.rand(n_lights, 3, generator=generator) * 2.0
    ambient = 0.05 + 0.5 * torch.rand(3, generator=generator)
    return LightSet(ambient, directions, radiance, ka)


def record_file(path: Path, lights: LightSet, file: str = "scene.exr") -> Path:
    record = fit_record(
        file,
        64,
        32,
        lights.ka,
        lights.ambient,
        lights.directions,
        lights.radiance,
        0.01,
        0.02,
        5,
        True,
    )
    path.write_text(json.dumps(record) + "\n")
    return path


@pytest.mark.parametrize(("n_lights", "ka", "size"), [(1, 1.0, 64), (4, 0.5, 97), (10, 1.0, 128)])
def test_render_probe_matches_shade(ctx, n_lights: int, ka: float, size: int) -> None:
    lights = random_lights(n_lights, seed=n_lights, ka=ka)
    image = render_probe(ctx, lights, size)
    normals, inside = probe_image_normals(size)
    expected = shade(normals[inside], lights.ambient, lights.directions, lights.radiance, ka)
    got = image[inside][:, :3]
    assert float(((got - expected).abs() / expected.abs()).max()) <= PROBE_REL_TOL
    assert torch.all(image[inside][:, 3] == 1.0)
    assert torch.all(image[~inside] == 0.0)


def test_probe_normals_follow_the_documented_pixel_mapping() -> None:
    size = 8
    normals, inside = probe_image_normals(size)
    x, y = 6, 1
    sx, sy = 2 * (x + 0.5) / size - 1, 1 - 2 * (y + 0.5) / size
    expected = torch.tensor([sx, sy, math.sqrt(1 - sx * sx - sy * sy)])
    torch.testing.assert_close(normals[y, x], expected)
    assert not inside[0, 0] and inside[size // 2, size // 2]


def test_render_probe_cli_writes_linear_rgba_exr(ctx, tmp_path: Path) -> None:
    lights = random_lights(3, seed=7, ka=1.0)
    records = record_file(tmp_path / "lights.jsonl", lights)
    out = tmp_path / "probe.exr"
    assert main(["render-probe", str(records), "--size", "48", "--out", str(out)]) == 0
    with OpenEXR.File(str(out)) as exr:
        pixels = np.asarray(exr.channels()["RGBA"].pixels)
    recorded = light_set_from_record(read_records(records)[0])
    np.testing.assert_array_equal(pixels, render_probe(ctx, recorded, 48).numpy())


def project(
    camera: Camera, direction: torch.Tensor, width: int, height: int
) -> tuple[float, float]:
    """Continuous image coordinates (x rightwards, y downwards, pixel centres at +0.5) of a
    direction seen by the pinhole camera."""
    forward, right, up = camera.ray_axes(width / height)
    d = direction.double() / float(direction.double() @ forward)
    x_ndc, y_ndc = float(d @ right) / float(right @ right), float(d @ up) / float(up @ up)
    return (x_ndc + 1) * width / 2, (1 - y_ndc) * height / 2


@pytest.mark.parametrize(
    ("yaw", "pitch", "fov", "markers"),
    [
        (0.0, 20.0, 50.0, [(0.0, 20.0), (-25.0, 35.0), (30.0, 5.0), (10.0, 38.0)]),
        (135.0, 30.0, 60.0, [(135.0, 30.0), (110.0, 45.0), (165.0, 15.0)]),
        (-100.0, 10.0, 40.0, [(-100.0, 10.0), (-120.0, 20.0), (-85.0, 0.0)]),
    ],
)
def test_background_puts_panorama_pixels_where_the_camera_looks(
    ctx, yaw, pitch, fov, markers
) -> None:
    """Small discs placed with the frames convention land where the pinhole camera projects
    their directions: the GLSL mapping agrees with frames.direction_to_uv both ways round."""
    centres = azimuth_elevation_to_direction(
        torch.deg2rad(torch.tensor(markers, dtype=torch.float64))
    )
    radiance = torch.ones(len(markers), 3)
    panorama, _ = disc_panorama(512, centres, 1.0, radiance, torch.zeros(3))
    # No light and no ambient: the objects are black and cast nothing; they stay below the view.
    dark = LightSet(torch.zeros(3), torch.zeros(0, 3), torch.zeros(0, 3), 1.0)
    scene = PreviewScene(ctx, panorama, dark)
    width, height = 480, 320
    camera = Camera(yaw, pitch, fov)
    image = scene.render_radiance(width, height, camera, shadows=False).sum(-1)
    scene.release()
    ys, xs = torch.meshgrid(torch.arange(height) + 0.5, torch.arange(width) + 0.5, indexing="ij")
    for centre in centres:
        x, y = project(camera, centre, width, height)
        window = ((xs - x).abs() < 25) & ((ys - y).abs() < 25)
        weights = image * window
        assert float(weights.sum()) > 0, (
            f"marker at {direction_to_uv(centre)} not found near ({x}, {y})"
        )
        found = (
            float((weights * xs).sum() / weights.sum()),
            float((weights * ys).sum() / weights.sum()),
        )
        assert math.dist(found, (x, y)) < 1.0, (found, (x, y))


def floor_points(camera: Camera, width: int, height: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Where each pixel's view ray meets the floor, and whether it does."""
    forward, right, up = camera.ray_axes(width / height)
    ys, xs = torch.meshgrid(torch.arange(height) + 0.5, torch.arange(width) + 0.5, indexing="ij")
    x_ndc = (2 * xs / width - 1).double().unsqueeze(-1)
    y_ndc = (1 - 2 * ys / height).double().unsqueeze(-1)
    rays = forward + x_ndc * right + y_ndc * up
    distance = FLOOR / rays[..., 1]
    return rays * distance.unsqueeze(-1), rays[..., 1] < 0


def sphere_blocks(points: torch.Tensor, sphere: Sphere, direction: torch.Tensor) -> torch.Tensor:
    """Distance, in sphere radii, from the ray point -> light to the sphere's centre (< 1:
    blocked), or inf where the sphere is behind the point."""
    to_centre = torch.tensor(sphere.centre, dtype=torch.float64) - points
    along = to_centre @ direction.double()
    distance = (to_centre - along.unsqueeze(-1) * direction.double()).norm(dim=-1) / sphere.radius
    return torch.where(along > 0, distance, torch.full_like(distance, math.inf))


def erode(masks: torch.Tensor, pixels: int = 3) -> torch.Tensor:
    """(K, H, W) masks shrunk by ``pixels`` on every side."""
    outside = (~masks).float().unsqueeze(1)
    grown = torch.nn.functional.max_pool2d(outside, 2 * pixels + 1, stride=1, padding=pixels)
    return grown.squeeze(1) == 0


def test_shadow_ratios_follow_shade_at_the_floor_normal(ctx) -> None:
    """A dominant light casts a dark shadow, a weak one a faint shadow, and a point blocked
    from both loses both: (ka A + unblocked lights) / (ka A + all lights), not a product."""
    sphere = Sphere((0.0, FLOOR + 0.5, -3.0), 0.5)
    stage = Stage(FLOOR, (sphere,))
    lights = lights_from_angles(
        [0.3, 0.3, 0.3], [(0.0, 45.0), (35.0, 50.0)], [[4.0, 3.6, 3.0], [0.3, 0.3, 0.3]], ka=1.0
    )
    background = torch.tensor([0.5, 0.375, 0.25])  # exact in half floats
    panorama = background.expand(64, 128, 3).contiguous()
    scene = PreviewScene(ctx, panorama, lights, stage)
    camera = Camera(0.0, -40.0, 50.0)
    width, height = 480, 360
    lit = scene.render_radiance(width, height, camera, shadows=False)
    shadowed = scene.render_radiance(width, height, camera, shadows=True)
    scene.release()

    points, on_floor = floor_points(camera, width, height)
    clear = on_floor & (lit - background).abs().amax(-1).lt(1e-6)  # floor not hidden by the sphere
    distances = torch.stack([sphere_blocks(points, sphere, d) for d in lights.directions])
    # Away from the outline of each umbra: the casters are polygons within 1.5% of the sphere,
    # and the floor's shadow texture, read bilinearly, moves its edges by a pixel or two.
    blocked, unblocked = erode(distances < 1.0), erode(distances >= 1.0)
    certain = clear & (blocked | unblocked).all(0)

    normal = torch.tensor([[0.0, 1.0, 0.0]])
    total = shade(normal, lights.ambient, lights.directions, lights.radiance, lights.ka)[0]
    ratios = {}
    for mask in ((False, False), (True, False), (False, True), (True, True)):
        region = certain & (blocked[0] == mask[0]) & (blocked[1] == mask[1])
        assert int(region.sum()) > 50, f"too few pixels blocked from lights {mask}"
        keep = torch.tensor([not m for m in mask])
        expected = (
            shade(
                normal, lights.ambient, lights.directions[keep], lights.radiance[keep], lights.ka
            )[0]
            / total
        )
        got = shadowed[region] / background
        torch.testing.assert_close(got, expected.expand_as(got), atol=SHADOW_RATIO_ATOL, rtol=0)
        ratios[mask] = expected
    assert float(ratios[(True, False)].max()) < 0.25  # the dominant light: a dark shadow
    assert float(ratios[(False, True)].min()) > 0.9  # the weak light: a faint one
    product = ratios[(True, False)] * ratios[(False, True)]
    assert float((product - ratios[(True, True)]).abs().min()) > 10 * SHADOW_RATIO_ATOL


@pytest.mark.parametrize("material", ["matte", "glossy"])
def test_objects_drawn_back_to_front_match_the_depth_test(ctx, material: str) -> None:
    """The objects laid out back to front (scene.back_to_front: the camera only turns, so one
    order serves every view) and drawn without depth test give the pixels of the depth test,
    in views where they hide one another; touching objects have no such order."""
    lights = lights_from_angles([0.2, 0.2, 0.2], [(20.0, 50.0)], [[1.0, 0.9, 0.8]])
    panorama = torch.full((32, 64, 3), 0.25)
    # A sphere before the box, another behind it, one beside: from the camera they overlap.
    stage = Stage(
        FLOOR,
        (Sphere((0.0, FLOOR + 0.2, -1.6), 0.2), Sphere((0.1, FLOOR + 0.3, -3.2), 0.3),
         Sphere((-0.45, FLOOR + 0.25, -2.3), 0.25)),
        (Box((0.05, -2.4), (0.4, 0.7, 0.4), yaw_deg=20.0),),
    )  # fmt: skip
    order = back_to_front(stage)
    assert order is not None and order.index(1) < order.index(3) < order.index(0), order
    ordered = PreviewScene(ctx, panorama, lights, stage, material)
    depth_tested = PreviewScene(ctx, panorama, lights, stage, material)
    depth_tested._draw_order = None
    depth_tested._object_mesh = depth_tested._buffers(*stage_mesh(stage))
    for camera in (Camera(0.0, -25.0, 40.0), Camera(8.0, -35.0, 25.0)):
        first = ordered.render_radiance(320, 200, camera, shadows=False)
        second = depth_tested.render_radiance(320, 200, camera, shadows=False)
        assert (first - 0.25).abs().amax(-1).gt(1e-3).float().mean() > 0.05
        torch.testing.assert_close(first, second, rtol=0, atol=0)
    ordered.release()
    depth_tested.release()
    touching = Stage(FLOOR, (Sphere((0.0, FLOOR + 0.2, -2.0), 0.2),
                             Sphere((0.4, FLOOR + 0.2, -2.0), 0.2)))  # fmt: skip
    assert back_to_front(touching) is None


def test_objects_are_shaded_and_glossy_and_metal_reflect(ctx) -> None:
    """Matte objects are shade() (at most ambient + the light); a glossy coat only adds its
    mirror lobe to the diffuse part's share, so it brightens the highlights; a metal has no
    diffuse part: darker overall, but with the light's highlight."""
    lights = lights_from_angles([0.1, 0.1, 0.1], [(0.0, 40.0)], [[1.0, 1.0, 1.0]])
    panorama = torch.full((32, 64, 3), 0.25)
    images = {}
    for material in ("matte", "glossy", "metal"):
        scene = PreviewScene(ctx, panorama, lights, material=material)
        images[material] = scene.render_radiance(320, 180, Camera(), shadows=False)
        scene.release()
    matte = images["matte"]
    objects = (matte - 0.25).abs().amax(-1) > 1e-3
    assert objects.float().mean() > 0.02
    assert float(matte[objects].max()) <= 1.1 + 1e-4  # ambient + one light of radiance 1
    for material in ("glossy", "metal"):
        assert float(images[material][objects].max()) > 3.0, material  # the light's highlight
    assert float(images["metal"][objects].median()) < float(matte[objects].median())


def test_preview_cli_writes_the_png(tmp_path: Path) -> None:
    lights = lights_from_angles(
        [0.2, 0.2, 0.2], [(10.0, 40.0), (-120.0, 25.0)], [[2.0, 1.8, 1.5], [0.3, 0.3, 0.4]]
    )
    records = record_file(tmp_path / "lights.jsonl", lights, file=str(SAMPLE_FILES[0]))
    with_shadows, without = tmp_path / "preview.png", tmp_path / "flat.png"
    common = [str(SAMPLE_FILES[0]), "--from", str(records), "--size", "200x120"]
    assert main(["preview", *common, "--out", str(with_shadows)]) == 0
    assert main(["preview", *common, "--no-shadows", "--out", str(without)]) == 0
    shadowed, flat = (
        np.asarray(Image.open(path).convert("RGB"), dtype=np.float64)
        for path in (with_shadows, without)
    )
    assert shadowed.shape == (120, 200, 3)
    assert shadowed.std() > 5
    darker = (flat - shadowed).sum(-1)
    assert (darker > 10).mean() > 0.01 and (darker < -3).mean() < 0.001  # shadows only darken


def test_preview_and_render_probe_take_records_of_lights_auto(ctx, tmp_path: Path) -> None:
    """Records of --lights auto hold N lights each, 0 for a uniform panorama: render-probe
    draws each as shade() at the probe normals, preview finds each panorama's record."""
    lines = write_auto_records(tmp_path)
    for index, record in enumerate(read_records(lines)):
        probe = tmp_path / f"probe-{index}.exr"
        argv = ["render-probe", str(lines), "--index", str(index), "--size", "48"]
        assert main([*argv, "--out", str(probe)]) == 0
        with OpenEXR.File(str(probe)) as exr:
            image = torch.from_numpy(np.asarray(exr.channels()["RGBA"].pixels))
        lights = light_set_from_record(record)
        assert lights.directions.shape[0] == index  # uniform.exr: none; spot.exr: one
        normals, inside = probe_image_normals(48)
        expected = shade(
            normals[inside], lights.ambient, lights.directions, lights.radiance, lights.ka
        )
        got = image[inside][:, :3]
        assert float(((got - expected).abs() / expected.abs()).max()) <= PROBE_REL_TOL
        matched, chosen = tmp_path / f"preview-{index}.png", tmp_path / "preview-index.png"
        argv = ["preview", record["file"], "--from", str(lines), "--size", "96x64"]
        assert main([*argv, "--out", str(matched)]) == 0
        assert main([*argv, "--index", str(index), "--out", str(chosen)]) == 0
        pixels = np.asarray(Image.open(matched))
        assert pixels.shape == (64, 96, 3)
        np.testing.assert_array_equal(pixels, np.asarray(Image.open(chosen)))


def test_compare_sheet_shows_every_fit(ctx, tmp_path: Path) -> None:
    out = tmp_path / "sheet.png"
    argv = [
        "compare",
        str(SAMPLE_FILES[0]),
        "--lights",
        "1,3",
        "--probe-size",
        "128",
        "--out",
        str(out),
    ]
    assert main(argv) == 0
    sheet = Image.open(out)
    assert sheet.mode == "RGB" and sheet.size == sheet_size(2, 128, titled=True)
    # Per row: panorama (2 S wide), true probe, fitted probe, error map with its colour bar.
    width, height = sheet_size(1, 128, titled=False)
    assert width > 5 * 128 and height > 128
    assert sheet_size(3, 128, False)[1] - height == 2 * (sheet_size(2, 128, False)[1] - height)
    pixels = np.asarray(sheet)
    background = pixels[0, 0]
    assert (np.abs(pixels.astype(int) - background).sum(-1) > 30).mean() > 0.3  # mostly panels


def colored(pixels: np.ndarray, color: tuple[int, int, int]) -> np.ndarray:
    """(H, W) mask of the pixels of exactly ``color``."""
    return (pixels == np.array(color)).all(-1)


def assert_curve_drawn(plot: np.ndarray, axes: _CurveAxes, curve: ErrorCurve) -> None:
    """Every N's point where the axes put it, the chosen one (the last) ringed, and the
    max_error line at its row."""
    on_curve = colored(plot, CURVE)
    for n, error in enumerate(curve.error_by_lights):
        x, y = round(axes.x(n)), round(axes.y(error))
        assert on_curve[y - 1 : y + 2, x - 1 : x + 2].all(), f"no point at N = {n}"
    ys, xs = colored(plot, CHOSEN).nonzero()
    x, y = round(axes.x(curve.chosen)), round(axes.y(curve.error_by_lights[-1]))
    distance = np.hypot(xs - x, ys - y)
    ring = distance <= CHOSEN_RING + 1
    assert ring.sum() > 4 * CHOSEN_RING and distance[ring].min() >= CHOSEN_RING - 2
    assert abs(xs[ring].mean() - x) < 0.5 and abs(ys[ring].mean() - y) < 0.5
    # Elsewhere only the dashed line down to the chosen N's tick and its label, below it.
    assert np.abs(xs[~ring] - x).max() < 8 and (ys[~ring] > y).all()
    assert colored(plot, MAX_ERROR_LINE)[round(axes.y(curve.max_error))].mean() > 0.3


@pytest.mark.parametrize(
    "errors",
    [
        [0.4, 0.3, 0.08, 0.016],  # met at N = 3
        [3e-9],  # a uniform panorama: met by the ambient alone, far under the target
        [0.6, 0.2, 0.1, 0.07, 0.05, 0.04, 0.035, 0.03, 0.027, 0.025, 0.024, 0.023, 0.022],
        [0.021, 0.0205],  # not met, both just above the line
    ],
)
def test_error_curve_panel_puts_each_n_where_its_axes_say(errors: list[float]) -> None:
    curve = ErrorCurve(errors, 0.02)
    layout = _Layout(128, 1, titled=True, curves=True)
    axes = _CurveAxes(curve, layout.plot_width, 128, layout.small_font)
    plot = np.asarray(error_curve_panel(curve, layout.plot_width, 128, layout.small_font))
    assert plot.shape == (128, layout.plot_width, 3)
    assert_curve_drawn(plot, axes, curve)
    ys = [axes.y(e) for e in [*errors, 0.02]]
    assert all(axes.top + CHOSEN_RING <= y <= axes.bottom - CHOSEN_RING for y in ys)
    assert len(axes.y_ticks) >= 2 and axes.x_ticks[-1] == max(curve.chosen, 1)
    assert curve.chosen in axes.x_ticks


def test_compare_auto_plots_the_curve_of_the_chosen_fit(ctx, tmp_path: Path, capsys) -> None:
    """The sheet of --lights auto shows the fit lightfit fit --lights auto would choose, one
    row, with that record's error curve plotted beside the probes."""
    panorama = SAMPLES / "studio.exr"
    out = tmp_path / "sheet.png"
    argv = ["compare", str(panorama), "--lights", "auto", "--max-error", "0.02"]
    assert main([*argv, "--probe-size", "128", "--out", str(out)]) == 0
    options = FitOptions(n_lights="auto", max_error=0.02)
    record = fit_panoramas([read_panorama(str(panorama), "auto")], options)[0]
    n_lights = len(record["lights"])
    assert record["met"] and n_lights >= 2  # the curve has a shape to check
    assert f"auto: N={n_lights}," in capsys.readouterr().out

    sheet = Image.open(out)
    layout = _Layout(128, 1, titled=True, curves=True)
    assert sheet.size == sheet_size(1, 128, titled=True, curves=True) == layout.size
    assert sheet.width == sheet_size(1, 128, titled=True)[0] + layout.plot_width + 10
    left, top = layout.x_columns[4], layout.top
    plot = np.asarray(sheet)[top : top + 128, left : left + layout.plot_width]
    assert colored(plot, PLOT_BACKGROUND).mean() > 0.5 and colored(plot, CURVE).sum() > 200
    curve = ErrorCurve(record["error_by_lights"], record["max_error"])
    assert curve.chosen == n_lights
    assert_curve_drawn(plot, _CurveAxes(curve, layout.plot_width, 128, layout.small_font), curve)


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--lights", "auto"], "--lights auto needs --max-error"),
        (["--lights", "auto", "--max-error", "0"], "--max-error must be in (0, 1)"),
        (["--lights", "auto", "--max-error", "1.5"], "--max-error must be in (0, 1)"),
        (["--lights", "auto", "--max-error", "0.1", "--max-lights", "0"], "--max-lights must"),
        (["--lights", "auto", "--max-error", "0.1", "--max-lights", "33"], "--max-lights must"),
        (["--lights", "1,2", "--max-error", "0.1"], "go with --lights auto"),
        (["--max-lights", "8"], "go with --lights auto"),
        (["--lights", "1,33"], "--lights must be a whole number from 1 to 32 or auto"),
        (["--lights", "auto", "--max-error", "0.1", "--ka", "-1"], "--ka must be"),
    ],
)
def test_compare_bad_light_counts_are_one_line_usage_errors(
    tmp_path: Path, capsys, args: list[str], message: str
) -> None:
    out = tmp_path / "sheet.png"
    assert main(["compare", str(SAMPLE_FILES[0]), *args, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert not out.exists()


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["preview", "{tmp}/missing.exr", "--out", "{tmp}/a.png"], "missing.exr"),
        (
            [
                "preview",
                "{pano}",
                "--from",
                "{tmp}/bad.jsonl",
                "--index",
                "0",
                "--out",
                "{tmp}/a.png",
            ],
            "missing field 'ambient'",
        ),
        (["render-probe", "{tmp}/bad.jsonl", "--out", "{tmp}/p.exr"], "missing field 'ambient'"),
        (["render-probe", "{tmp}/missing.jsonl", "--out", "{tmp}/p.exr"], "no such file"),
        (["compare", "{tmp}/not-a-panorama.exr", "--out", "{tmp}/s.png"], "not-a-panorama.exr"),
    ],
)
def test_bad_input_gives_one_line_and_exit_1(tmp_path: Path, capsys, argv, message) -> None:
    (tmp_path / "bad.jsonl").write_text(
        json.dumps({"file": "x.exr", "lights": [], "ka": 1.0}) + "\n"
    )
    (tmp_path / "not-a-panorama.exr").write_text("hello")
    argv = [a.format(pano=SAMPLE_FILES[0], tmp=tmp_path) for a in argv]
    assert main(argv) == 1
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and message in err and "Traceback" not in err


def test_view_without_a_display_says_so(monkeypatch, capsys) -> None:
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    assert main(["view", str(SAMPLE_FILES[0]), "--lights", "2"]) == 1
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "no display" in err


def test_missing_egl_is_one_clear_line(tmp_path: Path) -> None:
    records = record_file(tmp_path / "lights.jsonl", random_lights(2, seed=3, ka=1.0))
    env = dict(os.environ, GLCONTEXT_LINUX_LIBEGL=str(tmp_path / "no" / "libEGL.so.1"))
    argv = ["render-probe", str(records), "--out", str(tmp_path / "p.exr")]
    result = subprocess.run(
        [sys.executable, "-m", "lightfit_torch", *argv],
        capture_output=True, text=True, env=env, timeout=120,
    )  # fmt: skip
    assert result.returncode == 1
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "EGL" in lines[0] and "apt-get install" in lines[0], result.stderr


SPOTS = [(30.0, 40.0), (-120.0, -10.0), (100.0, 5.0)]  # (azimuth, elevation) in degrees


def spot_image(projection: str, h: int, w: int) -> tuple[torch.Tensor, torch.Tensor]:
    """An image of the layout, black but for 4-degree spots at SPOTS; and their directions."""
    centres = azimuth_elevation_to_direction(torch.deg2rad(torch.tensor(SPOTS)).double())
    directions, omega = pixel_geometry(projection, h, w)
    near = (directions @ centres.T).amax(-1) > math.cos(math.radians(4.0))
    return (near & (omega > 0)).float()[..., None].expand(h, w, 3).clone(), centres


@pytest.mark.parametrize("projection", sorted(STORED_LAYOUTS))
def test_compare_marks_lights_on_the_image_as_stored(projection: str) -> None:
    h, w = STORED_LAYOUTS[projection]
    image, centres = spot_image(projection, h, w)
    for centre in centres:  # one light at a time: its ring's centre is where its spot is
        lights = LightSet(torch.zeros(3), centre[None].float(), torch.ones(1, 3), 1.0)
        panel = np.asarray(_panorama_panel(image, lights, 256, projection)).astype(int)
        ring = (np.abs(panel - np.array([255, 220, 60])).sum(-1) < 40).nonzero()
        found = (ring[1].mean() + 0.5, ring[0].mean() + 0.5)
        scale = min(256 / w, 128 / h)
        left, top = (256 - round(w * scale)) // 2, (128 - round(h * scale)) // 2
        uv = direction_to_image_uv(projection, centre)
        expected = (left + float(uv[0]) * round(w * scale), top + float(uv[1]) * round(h * scale))
        assert math.dist(found, expected) < 1.5, (found, expected)
        # ... and the spot itself is there in the image.
        directions, _ = image_uv_to_direction(projection, uv[None])
        assert float(directions[0] @ centre) > 0.9999


@pytest.mark.parametrize("projection", sorted(STORED_LAYOUTS))
def test_preview_background_of_a_layout_puts_pixels_at_their_directions(projection) -> None:
    """to_latlong, which preview and view draw, shows each spot where latlong would."""
    image, centres = spot_image(projection, *STORED_LAYOUTS[projection])
    latlong = to_latlong(image, projection).sum(-1)
    h, w = latlong.shape
    ys, xs = torch.meshgrid(torch.arange(h) + 0.5, torch.arange(w) + 0.5, indexing="ij")
    for centre in centres:
        u, v = (float(c) for c in direction_to_uv(centre))
        window = ((xs / w - u).abs() < 0.05) & ((ys / h - v).abs() < 0.05)
        weights = latlong * window
        found = (
            float((weights * xs).sum() / weights.sum()),
            float((weights * ys).sum() / weights.sum()),
        )
        assert math.dist(found, (u * w, v * h)) < 1.5, (found, (u * w, v * h))
