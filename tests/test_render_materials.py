"""The preview's two modes and three materials, rendering for real (EGL).

Residual mode: the matte objects' SH term in GLSL against its CPU evaluation, records read
with their residual; the materials' reflections (the residual, or the ambient alone in the
paper's mode) and the lights' highlights sized by their angle.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image
from synthetic import disc_panorama
from test_render import lights_from_angles, random_lights

from lightfit_torch.cli import main
from lightfit_torch.frames import azimuth_elevation_to_direction, sh_basis
from lightfit_torch.io import write_exr
from lightfit_torch.records import LightSet
from lightfit_torch.render import (
    MATERIALS,
    SUN_ANGLE_DEG,
    Camera,
    PreviewScene,
    SceneLighting,
    Sphere,
    Stage,
    create_headless_context,
    lighting_from_record,
    probe_image_normals,
    render_probe,
)
from lightfit_torch.render.display import matte_radiance
from lightfit_torch.render.scene import floor_shadow_fractions, prefilter_environment
from lightfit_torch.split import residual_lights

# The parity bound of render-probe (tests/test_render.py): float32 rounding in practice.
PROBE_REL_TOL = 1e-3
# Half floats (the environment textures) hold 11 significant bits.
HALF_RTOL = 2.0**-10


@pytest.fixture(scope="module")
def ctx():
    context = create_headless_context()
    yield context
    context.release()


def random_sh(seed: int) -> torch.Tensor:
    """(9, 3) coefficients of a positive shading: a constant well above the other bands."""
    generator = torch.Generator().manual_seed(seed)
    coefficients = 0.1 * torch.randn(9, 3, generator=generator)
    coefficients[0] = 1.0 + torch.rand(3, generator=generator)
    return coefficients


@pytest.mark.parametrize(("n_lights", "seed"), [(0, 1), (3, 2), (8, 3)])
def test_probe_with_ambient_sh_matches_the_cpu_sh(ctx, n_lights: int, seed: int) -> None:
    """Residual mode's matte shading in GLSL (lights + sum_i c_i Y_i(n)) is frames.sh_basis
    at the probe's normals, to float precision."""
    lights = random_lights(n_lights, seed=seed, ka=1.0)
    coefficients = random_sh(seed)
    image = render_probe(ctx, lights, 64, ambient_sh=coefficients)
    normals, inside = probe_image_normals(64)
    expected = matte_radiance(normals[inside], lights, coefficients)
    direct = sh_basis(normals[inside]) @ coefficients
    if n_lights == 0:
        torch.testing.assert_close(expected, direct)
    got = image[inside][:, :3]
    assert float(((got - expected).abs() / expected.abs()).max()) <= PROBE_REL_TOL


def test_residual_floor_shadows_take_the_sh_term_for_the_ambient() -> None:
    lights = lights_from_angles([0.0, 0.0, 0.0], [(0.0, 90.0)], [[1.0, 1.0, 1.0]], ka=1.0)
    coefficients = torch.zeros(9, 3)
    coefficients[0] = 0.5 / 0.282095  # the floor gets 0.5 besides the light ...
    coefficients[1] = 0.5 / 0.488603  # ... and 0.5 more from above (Y1 = 0.488603 y)
    fraction = floor_shadow_fractions(lights, coefficients)
    torch.testing.assert_close(fraction, torch.full((1, 3), 0.5))


def residual_record(folder: Path) -> tuple[Path, torch.Tensor]:
    """A residual-mode record of a panorama with one small sun and a bright upper half: its
    residual written beside the records file, named relatively (as `lightfit fit` writes)."""
    centre = azimuth_elevation_to_direction(
        torch.deg2rad(torch.tensor([[20.0, 50.0]], dtype=torch.float64))
    )
    pixels, _ = disc_panorama(128, centre, 2.0, torch.tensor([[300.0, 290.0, 260.0]]),
                              torch.tensor([0.2, 0.2, 0.2]))  # fmt: skip
    pixels[: pixels.shape[0] // 2] *= 4.0  # the sky: four times the ground
    found = residual_lights(pixels, max_sources=2)
    write_exr(folder / "scene.exr", pixels.numpy())
    (folder / "residual").mkdir()
    write_exr(folder / "residual" / "scene.exr", found.split.residual.numpy())
    lights = [
        {"direction": s.direction.tolist(), "rgb": s.rgb.tolist(), "angle_deg": s.angle_deg,
         "solid_angle_sr": s.solid_angle_sr}
        for s in found.split.sources
    ]  # fmt: skip
    record = {
        "file": "scene.exr", "width": 256, "height": 128, "projection": "latlong",
        "lights_requested": 2, "ka": 1.0, "ambient": found.ambient.tolist(), "lights": lights,
        "ambient_sh": found.ambient_sh.tolist(),
        "environment": {"residual": "residual/scene.exr", "light_share": found.light_share},
        "rel_rmse": found.rel_rmse_dense, "rel_rmse_dense": found.rel_rmse_dense,
        "iterations": 0, "converged": True,
    }  # fmt: skip
    path = folder / "lights.jsonl"
    path.write_text(json.dumps(record) + "\n")
    return path, found.split.residual


def test_residual_record_is_read_with_its_residual_and_sizes(tmp_path: Path, monkeypatch):
    records, residual = residual_record(tmp_path)
    monkeypatch.chdir("/")  # the residual is found from the records file's folder
    record = json.loads(records.read_text())
    lighting = lighting_from_record(record, "lights.jsonl line 1", str(records))
    assert lighting.residual_mode
    torch.testing.assert_close(lighting.residual, residual, rtol=HALF_RTOL, atol=0)
    torch.testing.assert_close(lighting.ambient_sh, torch.tensor(record["ambient_sh"]))
    assert lighting.angles_deg.tolist() == pytest.approx(
        [lt["angle_deg"] for lt in record["lights"]]
    )
    # The paper's mode: no environment, no sizes: every light the sun's size.
    for light in record["lights"]:
        del light["angle_deg"]
    del record["environment"]
    paper = lighting_from_record(record)
    assert not paper.residual_mode and paper.ambient_sh is None
    assert paper.angles_deg.tolist() == pytest.approx([SUN_ANGLE_DEG] * len(record["lights"]))


def test_preview_of_a_residual_record_in_each_material(tmp_path: Path, capsys) -> None:
    records, _ = residual_record(tmp_path)
    images = {}
    for material in MATERIALS:
        out = tmp_path / f"{material}.png"
        argv = ["preview", str(tmp_path / "scene.exr"), "--from", str(records)]
        assert main([*argv, "--material", material, "--size", "160x90", "--out", str(out)]) == 0
        assert "residual mode" in capsys.readouterr().out
        images[material] = np.asarray(Image.open(out), dtype=np.float64)
    assert images["matte"].shape == (90, 160, 3)
    assert np.abs(images["metal"] - images["matte"]).mean() > 1.0


def test_missing_residual_is_one_line(tmp_path: Path, capsys) -> None:
    records, _ = residual_record(tmp_path)
    (tmp_path / "residual" / "scene.exr").unlink()
    argv = ["preview", str(tmp_path / "scene.exr"), "--from", str(records)]
    assert main([*argv, "--out", str(tmp_path / "p.png")]) == 1
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "residual/scene.exr" in err


def sphere_stage() -> Stage:
    return Stage(-1.0, (Sphere((0.0, -0.6, -2.0), 0.4),))


def object_pixels(ctx, panorama, lighting, material) -> torch.Tensor:
    scene = PreviewScene(ctx, panorama, lighting, sphere_stage(), material)
    image = scene.render_radiance(200, 200, Camera(0.0, -12.0, 20.0), shadows=False)
    scene.release()
    return image


def test_paper_mode_reflects_the_ambient_only(ctx) -> None:
    """Without a residual a metal reflects the uniform ka A (no light here): between its
    Fresnel at normal incidence and all of it, however bright the panorama behind it."""
    lights = LightSet(torch.tensor([0.4, 0.3, 0.2]), torch.zeros(0, 3), torch.zeros(0, 3), 0.5)
    panorama = torch.full((32, 64, 3), 7.0)
    image = object_pixels(ctx, panorama, lights, "metal")
    sphere = (image - 7.0).abs().amax(-1) > 1e-3
    assert sphere.float().mean() > 0.1
    reflected = lights.ka * lights.ambient
    f0 = MATERIALS["metal"].f0
    got = image[sphere]
    assert bool((got >= f0 * reflected * (1 - HALF_RTOL) - 1e-6).all())
    assert bool((got <= reflected * (1 + HALF_RTOL) + 1e-6).all())


def test_metal_reflects_the_residual_prefiltered(ctx) -> None:
    """A residual bright above and dark below: the metal sphere's top reflects the bright
    half, its bottom the dark one; the prefilter keeps a uniform environment as it is."""
    residual = torch.full((64, 128, 3), 0.1)
    residual[:32] = 2.0
    flat = prefilter_environment(torch.full((64, 128, 3), 0.7), MATERIALS["metal"].roughness)
    torch.testing.assert_close(flat, torch.full_like(flat, 0.7))
    none = LightSet(torch.zeros(3), torch.zeros(0, 3), torch.zeros(0, 3), 1.0)
    lighting = SceneLighting(none, torch.zeros(0), torch.zeros(9, 3), residual)
    image = object_pixels(ctx, torch.zeros(64, 128, 3), lighting, "metal").mean(-1)
    rows = (image > 0).any(-1).nonzero()[:, 0]
    top, bottom = int(rows.min()), int(rows.max())
    upper = image[top + 5 : top + 15][image[top + 5 : top + 15] > 0].mean()
    lower = image[bottom - 15 : bottom - 5][image[bottom - 15 : bottom - 5] > 0].mean()
    assert float(upper) > 1.5 and float(lower) < 0.2


@pytest.mark.parametrize("material", ["glossy", "metal"])
def test_highlights_grow_with_the_light_size(ctx, material: str) -> None:
    """One light of the same rgb, a sun and a 20-degree source: the larger one's highlight is
    wider and dimmer (its lobe's spread s^2 + r^2 / 4), on the same dark environment."""
    lights = lights_from_angles([0.0, 0.0, 0.0], [(0.0, 10.0)], [[1.0, 1.0, 1.0]])
    panorama = torch.zeros(32, 64, 3)
    peaks, areas = [], []
    # What the diffuse part leaves (1 - F of it, F about f0 where the highlight is).
    diffuse_weight = 1.0 - MATERIALS[material].f0 if MATERIALS[material].diffuse else 0.0
    for angle in (SUN_ANGLE_DEG, 20.0):
        lighting = SceneLighting.of_lights(lights, torch.tensor([angle]))
        image = object_pixels(ctx, panorama, lighting, material).mean(-1)
        matte = object_pixels(ctx, panorama, lighting, "matte").mean(-1)
        specular = image - diffuse_weight * matte
        peaks.append(float(specular.max()))
        areas.append(int((specular > 0.5 * peaks[-1]).sum()))
    # The spread of the larger one's lobe is 2.2 (glossy) or 4 (metal) times the sun's.
    assert peaks[1] < peaks[0] and areas[1] > 1.5 * areas[0], (peaks, areas)
    roughness = MATERIALS[material].roughness
    # The peaks scale as 1 / (s^2 + r^2 / 4), Fresnel and the curvature aside.
    spreads = [roughness**2 + 0.25 * math.radians(a / 2) ** 2 for a in (SUN_ANGLE_DEG, 20.0)]
    assert peaks[0] / peaks[1] == pytest.approx(spreads[1] / spreads[0], rel=0.3)


def test_compare_shows_the_residual_with_its_sources_outlined(tmp_path: Path, capsys) -> None:
    """compare --from a residual-mode record: the residual's panel beside the panorama's,
    the outline round the removed sun where the panorama shows it, nowhere else."""
    from lightfit_torch.io.layouts import direction_to_image_uv
    from lightfit_torch.render.sheet import SOURCE_OUTLINE, _Layout, sheet_size

    records, residual = residual_record(tmp_path)
    out = tmp_path / "sheet.png"
    argv = ["compare", str(tmp_path / "scene.exr"), "--from", str(records), "--probe-size", "128"]
    assert main([*argv, "--out", str(out)]) == 0
    assert "residual mode" in capsys.readouterr().out
    sheet = np.asarray(Image.open(out))
    assert sheet.shape[1::-1] == sheet_size(1, 128, titled=True, residual=True)
    layout = _Layout(128, 1, titled=True, residual=True)
    left, top = layout.x["residual"], layout.top
    panel = sheet[top : top + 128, left : left + 256]
    ys, xs = (panel == np.array(SOURCE_OUTLINE)).all(-1).nonzero()
    assert len(xs) > 10
    record = json.loads(records.read_text())
    sun = torch.tensor(record["lights"][0]["direction"], dtype=torch.float64)
    u, v = (float(c) for c in direction_to_image_uv("latlong", sun))
    assert math.dist((xs.mean() + 0.5, ys.mean() + 0.5), (u * 256, v * 128)) < 3.0
    assert np.hypot(xs + 0.5 - u * 256, ys + 0.5 - v * 128).max() < 10.0


@pytest.mark.parametrize("command", ["preview", "view"])
def test_an_unknown_material_is_one_line_exit_2(tmp_path: Path, capsys, command: str) -> None:
    argv = [command, str(tmp_path / "missing.exr"), "--material", "shiny"]
    if command == "preview":
        argv += ["--out", str(tmp_path / "p.png")]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert len(err.strip().splitlines()) == 1 and "--material" in err and "metal" in err
    assert not list(tmp_path.iterdir())
