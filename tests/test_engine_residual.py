"""Engine scenes that render the panorama's true light: residual-mode records (the lights of
the compact sources beside the residual environment, the panorama shown to the camera) and the
paper's mode's SH ambient, in every format, read back by each format's own client (the
glTF-Validator and three.js in node, pxr, bpy), and rendered: a white sphere in three.js
(headless Chromium, WebGL) and in Cycles (bpy) against the exact IBL of the original panorama
at the same normals (``ibl.probe_radiance``)."""

from __future__ import annotations

import json
import math
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
import torch
from chromium import CHROMIUM, run_page
from synthetic import SAMPLES, ramamoorthi_hanrahan_irradiance, sh_panorama
from test_engines import JS, NODE, ROOT, bpy_python, sample_record

from lightfit_torch.cli import main
from lightfit_torch.dense import ambient_sh, dense_normals
from lightfit_torch.engines import conventions, export_records, threejs
from lightfit_torch.engines.blender import blender_data
from lightfit_torch.engines.scene import scene_from_record
from lightfit_torch.engines.spheres import (
    clear_of_sources,
    footprint_normals,
    latlong_radiance,
    mirror_directions,
)
from lightfit_torch.frames import direction_to_uv, equirect_directions, luminance, sh_basis
from lightfit_torch.ibl import probe_radiance
from lightfit_torch.io import read_panorama, write_exr
from lightfit_torch.records import read_records
from lightfit_torch.render import probe_image_normals
from lightfit_torch.split import MAX_SOURCE_DEG, residual_lights

FORMATS = ("gltf", "glb", "usd", "threejs", "blender")
SUN_ANGLE = conventions.SUN_ANGLE_DEG
# The bars for the white sphere against the exact IBL of the panorama (relative RMS):
# three.js in residual mode; the paper's mode adds this to the record's rel_rmse_dense;
# Cycles in residual mode (Monte Carlo noise included).
THREE_RESIDUAL_RMS = 0.05
THREE_PAPER_MARGIN = 0.03
CYCLES_RESIDUAL_RMS = 0.03
# A whole shadow takes the light's rgb d_y from a white floor; three's MeshStandardMaterial
# gives (1 - F), F >= 0.04, of its diffuse to a rough specular lobe (measured: 0.97).
SHADOW_DEPTH_TOL = 0.06
# Cycles in the paper's mode (the World's SH ambient): the record's dense error plus this.
CYCLES_PAPER_MARGIN = 0.03
# Cycles' mirror sphere in residual mode against the residual's radiance in the reflected
# directions (relative RMS over a patch away from the sources: the bar).
CYCLES_MIRROR_RMS = 0.05
# The mirror's patch: reflected directions at least this far outside every source's disc
# (the suns' discs and their reflections kept out), and pixels within this fraction of the
# radius (where a pixel's reflected directions span a few degrees).
MIRROR_CLEARANCE_DEG = 10.0
MIRROR_PATCH_RADIUS = 0.7
# The shared script that renders a sphere in Cycles under an exported scene.
CYCLES_SPHERE = ROOT / "export" / "cycles_sphere.py"
# Sphere pixels compared: those within this fraction of the radius (the silhouette's
# anti-aliasing and the tessellation's edge left out).
CORE_RADIUS = 0.9


def residual_record(panorama: Path, folder: Path, max_sources: int | None = 8) -> dict:
    """A residual-mode record of ``panorama`` in the schema of ``lightfit fit --residual``,
    made with the library (``split.residual_lights``); its residual EXR is written into
    ``folder`` as ``<stem>.residual.exr``."""
    pixels = read_panorama(panorama).pixels
    split = residual_lights(pixels, max_sources)
    residual = folder / f"{panorama.stem}.residual.exr"
    write_exr(residual, split.split.residual.float().numpy())
    lights = []
    for source in split.split.sources:
        light = {
            "direction": source.direction.tolist(),
            "rgb": source.rgb.tolist(),
            "angle_deg": source.angle_deg,
            "solid_angle_sr": source.solid_angle_sr,
        }
        if source.clipped:
            light["clipped"] = True
        lights.append(light)
    height, width, _ = pixels.shape
    return {
        "file": str(panorama), "width": width, "height": height, "projection": "latlong",
        "lights_requested": len(lights), "ka": 1.0, "ambient": split.ambient.tolist(),
        "ambient_sh": split.ambient_sh.tolist(), "lights": lights,
        "rel_rmse": split.rel_rmse_dense, "rel_rmse_dense": split.rel_rmse_dense,
        "iterations": 0, "converged": True,
        "environment": {"residual": str(residual), "light_share": split.light_share},
        "options": {"residual": True},
    }  # fmt: skip


def paper_record(panorama: Path, folder: Path, lights: int = 4) -> dict:
    """``lightfit fit``'s record of ``panorama`` in the paper's mode (with its ``ambient_sh``)."""
    out = folder / f"{panorama.stem}.paper.jsonl"
    command = ["fit", str(panorama), "--lights", str(lights), "--readers", "1", "--out", str(out)]
    assert main(command) == 0
    (record,) = read_records(out)
    assert "environment" not in record and len(record["ambient_sh"]) == 9
    return record


def _write(records: list[dict], path: Path) -> Path:
    path.write_text("".join(json.dumps(r) + "\n" for r in records))
    return path


def _cli(*args: str) -> tuple[int, str]:
    from contextlib import redirect_stderr, redirect_stdout
    from io import StringIO

    out, err = StringIO(), StringIO()
    with redirect_stdout(out), redirect_stderr(err):
        code = main(list(args))
    return code, err.getvalue()


def _node_report(paths: list[Path]) -> dict:
    if NODE is None:
        pytest.skip("node is not installed (the glTF-Validator and three.js run in node)")
    result = subprocess.run(
        [NODE, str(JS / "check_exports.mjs"), *map(str, paths)],
        capture_output=True, text=True, timeout=120, cwd=JS,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    return json.loads(result.stdout)


@pytest.fixture(scope="module")
def residual_scenes(tmp_path_factory) -> dict:
    """studio.exr (four broad lamps) as a residual-mode record, exported in every format."""
    root = tmp_path_factory.mktemp("residual")
    (root / "panoramas").mkdir()
    panorama = root / "panoramas" / "studio.exr"
    shutil.copy(SAMPLES / "studio.exr", panorama)
    record = residual_record(panorama, root / "panoramas")
    lines = _write([record], root / "lights.jsonl")
    files = {}
    for fmt in FORMATS:
        result = export_records(lines, fmt, root / "scenes" / fmt)
        assert result.without_lights == [] and result.skipped == []
        (files[fmt],) = result.written
    return {"root": root, "record": record, "files": files}


def test_radiance_sh_undoes_the_cosine_lobe_of_the_shading_sh():
    """Known answer: a panorama of radiance sum L_i Y_i shades the probe (the exact probe
    step) by coefficients c whose ``radiance_sh`` is L; and three's LightProbe formula
    (Ramamoorthi and Hanrahan's irradiance, its constants) of those L, over pi, is the
    shading sum c_i Y_i again."""
    generator = torch.Generator().manual_seed(3)
    radiance = torch.rand(9, 3, generator=generator, dtype=torch.float64) - 0.5
    radiance[0] = 2.0  # positive everywhere: a panorama
    pixels = sh_panorama(128, radiance)
    normals = dense_normals(torch.float64)
    shading = ambient_sh(probe_radiance(pixels[None], normals.float())[0].double(), normals)
    converted = torch.tensor(conventions.radiance_sh(shading.tolist()), dtype=torch.float64)
    # The probe step's accuracy on this panorama (tests/test_ibl.py's bound, 2e-3 relative).
    torch.testing.assert_close(converted, radiance, atol=2e-3 * float(radiance.abs().max()), rtol=0)
    three = ramamoorthi_hanrahan_irradiance(converted, normals) / math.pi
    torch.testing.assert_close(three, sh_basis(normals) @ shading, atol=2e-5, rtol=0)


def test_residual_gltf_holds_sizes_the_residual_and_the_sh_in_extras(residual_scenes):
    record, files = residual_scenes["record"], residual_scenes["files"]
    report = _node_report([files["gltf"], files["glb"]])
    for fmt in ("gltf", "glb"):
        read = report[str(files[fmt])]
        assert (read["errors"], read["warnings"]) == (0, 0), read["messages"]
        assert len(read["lights"]) == len(record["lights"]) > 0
    document = json.loads(files["gltf"].read_text())
    definitions = document["extensions"]["KHR_lights_punctual"]["lights"]
    for light, definition in zip(record["lights"], definitions, strict=True):
        assert definition["extras"]["angle_deg"] == light["angle_deg"]
        assert definition["extras"]["solid_angle_sr"] == light["solid_angle_sr"]
    metadata = document["scenes"][0]["extras"]["lightfit"]
    assert metadata["mode"] == "residual"
    resolved = (files["gltf"].parent / metadata["residual_ref"]).resolve()
    assert resolved == Path(record["environment"]["residual"]).resolve()
    assert metadata["ambient_sh"] == record["ambient_sh"]
    assert (files["gltf"].parent / metadata["panorama_ref"]).resolve() == Path(
        record["file"]
    ).resolve()


def test_residual_usd_lights_with_the_residual_dome_and_shows_the_panorama(residual_scenes):
    """pxr: distant lights of the sources' angles, the residual as the dome that lights
    (hidden from camera rays by Omniverse's visibleInPrimaryRay), the panorama as a dome of no
    diffuse and no specular light (camera rays only); UsdValidation finds no error."""
    from pxr import Usd, UsdLux, UsdValidation

    record, path = residual_scenes["record"], residual_scenes["files"]["usd"]
    stage = Usd.Stage.Open(str(path))
    registry = UsdValidation.ValidationRegistry()
    errors = UsdValidation.ValidationContext(registry.GetOrLoadAllValidators()).Validate(stage)
    serious = [e for e in errors if e.GetType() == UsdValidation.ValidationErrorType.Error]
    assert serious == [], [e.GetMessage() for e in serious]
    distant = [UsdLux.DistantLight(p) for p in stage.Traverse() if p.IsA(UsdLux.DistantLight)]
    domes = {p.GetName(): UsdLux.DomeLight(p) for p in stage.Traverse() if p.IsA(UsdLux.DomeLight)}
    assert sorted(domes) == ["Background", "Environment"]
    assert len(distant) == len(record["lights"])
    for light, read in zip(record["lights"], distant, strict=True):
        assert math.isclose(read.GetAngleAttr().Get(), light["angle_deg"], rel_tol=1e-6)
    environment, background = domes["Environment"], domes["Background"]
    file = environment.GetTextureFileAttr().Get().resolvedPath
    assert Path(file) == Path(record["environment"]["residual"]).resolve()
    assert (environment.GetDiffuseAttr().Get(), environment.GetSpecularAttr().Get()) == (1, 1)
    assert environment.GetPrim().GetAttribute("visibleInPrimaryRay").Get() is False
    assert Path(background.GetTextureFileAttr().Get().resolvedPath) == Path(record["file"])
    assert (background.GetDiffuseAttr().Get(), background.GetSpecularAttr().Get()) == (0, 0)
    for dome in domes.values():
        assert dome.GetTextureFormatAttr().Get() == "latlong"
        assert dome.GetPrim().GetAttribute("xformOp:rotateY").Get() == 180.0


def test_residual_threejs_casts_framed_shadows_and_names_both_images(residual_scenes):
    """ObjectLoader (node): no ambient light beside the residual; every DirectionalLight
    casts shadows from an orthographic camera that holds the ball of SHADOW_RADIUS about
    the origin; the light's size in its userData; background = the panorama, environment =
    the residual, as paths relative to the file."""
    record, path = residual_scenes["record"], residual_scenes["files"]["threejs"]
    scene = _node_report([path])[str(path)]
    assert "failure" not in scene, scene
    types = [light["type"] for light in scene["lights"]]
    assert types == ["DirectionalLight"] * len(record["lights"])
    radius = threejs.SHADOW_RADIUS
    for light, read in zip(record["lights"], scene["lights"], strict=True):
        assert read["castShadow"] is True
        shadow = read["shadow"]
        assert shadow["type"] == "OrthographicCamera"
        assert (shadow["left"], shadow["right"]) == (-radius, radius)
        assert (shadow["bottom"], shadow["top"]) == (-radius, radius)
        assert math.isclose(read["distance"], threejs.DISTANCE, rel_tol=1e-12)
        assert (shadow["near"], shadow["far"]) == (
            threejs.DISTANCE - radius,
            threejs.DISTANCE + radius,
        )
        assert read["userData"]["angle_deg"] == light["angle_deg"]
    lightfit = scene["userData"]["lightfit"]
    assert lightfit["mode"] == "residual"
    here = path.parent
    assert (here / lightfit["background"]["ref"]).resolve() == Path(record["file"]).resolve()
    residual = Path(record["environment"]["residual"]).resolve()
    assert (here / lightfit["environment"]["ref"]).resolve() == residual
    assert scene["environmentIntensity"] == scene["backgroundIntensity"] == 1.0


def test_residual_blender_suns_take_the_sources_angles_and_the_world_the_residual(
    residual_scenes,
):
    record, path = residual_scenes["record"], residual_scenes["files"]["blender"]
    scene = scene_from_record(record, "record", "relative", path.parent)
    data = blender_data(scene)
    assert [sun["angle_deg"] for sun in data["suns"]] == [
        light["angle_deg"] for light in record["lights"]
    ]
    residual = Path(record["environment"]["residual"]).resolve()
    assert (path.parent / data["residual_ref"]).resolve() == residual
    compile(path.read_bytes(), str(path), "exec")


def test_a_residual_record_of_no_light_is_an_environment_only_scene(tmp_path):
    """An overcast sky (a smooth panorama: no compact source) has no light in residual mode;
    it exports in every format as the residual alone, the glTF still valid."""
    coefficients = torch.zeros(9, 3, dtype=torch.float64)
    coefficients[0], coefficients[1] = 1.5, 0.4  # brighter overhead, no source
    panorama = tmp_path / "overcast.exr"
    write_exr(panorama, sh_panorama(64, coefficients).numpy())
    record = residual_record(panorama, tmp_path)
    assert record["lights"] == []
    lines = _write([record], tmp_path / "lights.jsonl")
    written = {}
    for fmt in FORMATS:
        code, err = _cli("export", str(lines), "--format", fmt, "--out", str(tmp_path / fmt))
        assert code == 0 and err == "", err
        (written[fmt],) = (tmp_path / fmt).iterdir()
    report = _node_report([written["gltf"], written["glb"], written["threejs"]])
    for fmt in ("gltf", "glb"):
        read = report[str(written[fmt])]
        assert (read["errors"], read["warnings"], read["lights"]) == (0, 0, []), read
    three = report[str(written["threejs"])]
    assert three["lights"] == [] and three["userData"]["lightfit"]["environment"]["ref"]
    from pxr import Usd, UsdLux

    stage = Usd.Stage.Open(str(written["usd"]))
    kinds = sorted(p.GetName() for p in stage.Traverse() if p.HasAPI(UsdLux.LightAPI))
    assert kinds == ["Background", "Environment"]


def test_paper_mode_three_gets_a_light_probe_of_the_sh_and_no_environment(tmp_path):
    """The paper's mode: a LightProbe whose coefficients are radiance_sh(ambient_sh) at
    intensity k, no environment (the panorama is background only); ``--ambient constant``
    and a record without ambient_sh keep the AmbientLight; USD keeps its uniform ambient dome
    and the panorama's dome adds no light."""
    record = sample_record(str(tmp_path / "p.exr"))
    record["ambient_sh"] = [[0.1 * (i + 1), 0.05 * i, 0.02] for i in range(9)]
    bare = sample_record(str(tmp_path / "q.exr"))
    lines = _write([record, bare], tmp_path / "lights.jsonl")
    paths = export_records(lines, "threejs", tmp_path / "sh").written
    paths += export_records(lines, "threejs", tmp_path / "constant", ambient="constant").written
    report = _node_report(paths)
    expected = np.asarray(conventions.radiance_sh(record["ambient_sh"])).reshape(-1)
    kinds = []
    for path in paths:
        scene = report[str(path)]
        assert scene["userData"]["lightfit"]["environment"] is None
        (ambient,) = [light for light in scene["lights"] if light["type"] != "DirectionalLight"]
        kinds.append(ambient["type"])
        if ambient["type"] == "LightProbe":
            np.testing.assert_allclose(ambient["sh"], expected, rtol=1e-12)
            assert ambient["intensity"] == 1.0
    assert kinds == ["LightProbe", "AmbientLight", "AmbientLight", "AmbientLight"]
    from pxr import Usd, UsdLux

    (usd,) = export_records(_write([record], tmp_path / "one.jsonl"), "usd", tmp_path).written
    stage = Usd.Stage.Open(str(usd))
    domes = {p.GetName(): UsdLux.DomeLight(p) for p in stage.Traverse() if p.IsA(UsdLux.DomeLight)}
    assert sorted(domes) == ["Ambient", "Background"]
    background = domes["Background"]
    assert (background.GetDiffuseAttr().Get(), background.GetSpecularAttr().Get()) == (0, 0)


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda r: r["lights"][0].update(angle_deg=-1.0), "angle_deg"),
        (lambda r: r["lights"][0].update(solid_angle_sr="big"), "solid_angle_sr"),
        (lambda r: r["lights"][0].update(clipped="yes"), "clipped"),
        (lambda r: r.update(ambient_sh=[[0.0, 0.0, 0.0]] * 8), "ambient_sh"),
        (lambda r: r.update(environment={"light_share": 0.5}), "environment.residual"),
        (lambda r: r.pop("environment"), "environment.residual"),
        (lambda r: r.update(environment="x.exr"), "environment"),
    ],
)
def test_bad_residual_fields_give_one_line_and_write_nothing(change, message, tmp_path):
    record = {
        "file": "p.exr", "ka": 1.0, "ambient": [0.1, 0.1, 0.1],
        "lights": [{"direction": [0.0, 1.0, 0.0], "rgb": [1.0, 1.0, 1.0], "angle_deg": 2.0}],
        "environment": {"residual": "r.exr"}, "options": {"residual": True},
    }  # fmt: skip
    change(record)
    lines = _write([record], tmp_path / "lights.jsonl")
    code, err = _cli("export", str(lines), "--format", "usd", "--out", str(tmp_path / "out"))
    assert code == 1 and len(err.strip().splitlines()) == 1 and message in err, err
    assert "Traceback" not in err
    assert not (tmp_path / "out").exists() or list((tmp_path / "out").iterdir()) == []


def test_cli_refers_to_the_residual_from_the_scene_file_and_refuses_a_bad_ambient(tmp_path):
    record = {
        "file": str(tmp_path / "in" / "p.exr"), "ka": 1.0, "ambient": [0.1, 0.1, 0.1],
        "lights": [], "environment": {"residual": str(tmp_path / "in" / "p.residual.exr")},
    }  # fmt: skip
    lines = _write([record], tmp_path / "lights.jsonl")
    out = tmp_path / "deep" / "er"
    code, err = _cli("export", str(lines), "--format", "gltf", "--out", str(out))
    assert code == 0 and err == ""
    metadata = json.loads((out / "p.gltf").read_text())["scenes"][0]["extras"]["lightfit"]
    assert metadata["residual_ref"] == "../../in/p.residual.exr"
    assert metadata["panorama_ref"] == "../../in/p.exr"
    code, err = _cli("export", str(lines), "--format", "threejs", "--out", str(out), "--ambient",
                     "hemisphere")  # fmt: skip
    assert code == 2 and len(err.strip().splitlines()) == 1 and "hemisphere" in err, err


def test_the_cli_s_ambient_choices_are_the_engines():
    from lightfit_torch.engines import AMBIENTS
    from lightfit_torch.limits import EXPORT_AMBIENTS

    assert AMBIENTS == EXPORT_AMBIENTS


# ----- renders -----------------------------------------------------------------------------


def _exported(folder: Path, name: str, fmt: str, make_record) -> tuple[dict, Path, Path]:
    """The sample ``name`` copied into ``folder``, its record (``make_record``: residual or
    paper mode) exported as ``fmt`` into ``folder / fmt``: the record, the panorama's copy
    and the scene file."""
    folder.mkdir(parents=True, exist_ok=True)
    panorama = folder / f"{name}.exr"
    shutil.copy(SAMPLES / f"{name}.exr", panorama)
    record = make_record(panorama, folder)
    lines = _write([record], folder / "lights.jsonl")
    (scene,) = export_records(lines, fmt, folder / fmt).written
    return record, panorama, scene


def _chromium_render(serve: Path, scene_ref: str, size: int = 64) -> dict:
    """white_sphere.html run in headless Chromium (SwiftShader WebGL) on ``serve``."""
    return run_page(serve, f"white_sphere.html?scene={scene_ref}&size={size}")


def _sphere_error(report: dict, pixels: torch.Tensor) -> float:
    """Relative RMS of the rendered sphere against the exact IBL at the same normals."""
    size = report["size"]
    centres = (torch.arange(size, dtype=torch.float64) + 0.5) / size * 2 - 1
    y, x = torch.meshgrid(centres, centres, indexing="ij")  # rows from the bottom
    core = x * x + y * y < CORE_RADIUS**2
    depth = (1 - x * x - y * y).clamp_min(0).sqrt()
    normals, seen = [], []
    for view in report["views"]:
        right, up, back = (
            torch.tensor(view[k], dtype=torch.float64) for k in ("right", "up", "back")
        )
        normal = x[..., None] * right + y[..., None] * up + depth[..., None] * back
        rgba = torch.tensor(view["pixels"], dtype=torch.float64).view(size, size, 4)
        normals.append(normal[core])
        seen.append(rgba[..., :3][core])
    normals_all, seen_all = torch.cat(normals), torch.cat(seen)
    exact = probe_radiance(pixels[None].float(), normals_all.float())[0].double()
    return float((seen_all - exact).norm() / exact.norm())


@pytest.fixture(scope="module")
def serve(tmp_path_factory) -> Path:
    if CHROMIUM is None:
        pytest.skip("chromium is not installed (apt-get install chromium): no WebGL render")
    if NODE is None or not (JS / "node_modules" / "three").is_dir():
        pytest.skip("three.js is not installed (make setup: npm ci in export/js)")
    root = tmp_path_factory.mktemp("serve")
    (root / "three").symlink_to(JS / "node_modules" / "three")
    for name in ("white_sphere.html", "lightfit_scene.js"):
        shutil.copy(JS / name, root / name)
    return root


@pytest.mark.parametrize("name", ["sunset", "studio"])
def test_threejs_white_sphere_in_residual_mode_is_the_panorama_s_ibl(serve, name):
    """three.js (lights + the residual's PMREM, MeshStandardMaterial roughness 1) within 5 %
    of the exact IBL of the original panorama; the background along each light shows the
    panorama's source, not the residual's hole; the lights' shadows fall on a floor."""
    record, panorama, scene = _exported(serve / name, name, "threejs", residual_record)
    report = _chromium_render(serve, scene.relative_to(serve).as_posix())
    error = _sphere_error(report, read_panorama(panorama).pixels)
    assert error < THREE_RESIDUAL_RMS, error
    residual = read_panorama(Path(record["environment"]["residual"])).pixels
    seen = [luminance(torch.tensor(b["rgb"])) for b in report["background"]]
    assert len(seen) == len(record["lights"]) > 0
    for light, brightness in zip(record["lights"], seen, strict=True):
        towards = torch.tensor([light["direction"]])
        assert float(brightness) > 2.0 * float(luminance(_pixel(residual, towards))), light
    _check_shadows(report, record)


def _check_shadows(report: dict, record: dict) -> None:
    """Every light at least 0.3 above the horizon leaves the sphere's whole shadow on the
    floor: its shadow camera is framed on the scene, and the light's own map is used."""
    high = [light for light in record["lights"] if light["direction"][1] >= 0.3]
    depths = _shadow_depths(report, record)
    assert len(depths) == len(high)
    for depth in depths:
        assert abs(depth - 1.0) < SHADOW_DEPTH_TOL, depths


def _shadow_depths(report: dict, record: dict) -> list[float]:
    """For each light the page shadowed (at least 0.3 above the horizon): how much of the
    light the floor loses in the sphere's shadow, over what the light gives it (rgb d_y: a
    white floor of normal +Y), as luminance: 1 where the shadow is whole."""
    by_direction = {tuple(light["direction"]): light for light in record["lights"]}
    depths = []
    for shadow in report["shadows"]:
        light = min(
            by_direction.values(),
            key=lambda entry: (
                -float(torch.tensor(entry["direction"]) @ torch.tensor(shadow["direction"]))
            ),
        )
        lost = luminance(torch.tensor(shadow["lit"]) - torch.tensor(shadow["shadowed"]))
        given = luminance(torch.tensor(light["rgb"])) * light["direction"][1]
        depths.append(float(lost / given))
    return depths


def _pixel(pixels: torch.Tensor, direction: torch.Tensor) -> torch.Tensor:
    """(3,) the panorama's pixel in ``direction`` (1, 3), lightfit's frame."""
    u, v = direction_to_uv(direction.double())[0].tolist()
    height, width, _ = pixels.shape
    return pixels[min(int(v * height), height - 1), min(int(u * width), width - 1)]


@pytest.mark.parametrize("name", ["city"])
def test_threejs_white_sphere_in_the_paper_mode_with_its_light_probe(serve, name):
    """The paper's mode: lights + the LightProbe of ambient_sh within the record's dense
    error + 3 % of the exact IBL (no environment)."""
    record, panorama, scene = _exported(serve / name, name, "threejs", paper_record)
    assert "LightProbe" in scene.read_text()
    report = _chromium_render(serve, scene.relative_to(serve).as_posix())
    error = _sphere_error(report, read_panorama(panorama).pixels)
    assert error < record["rel_rmse_dense"] + THREE_PAPER_MARGIN, (error, record["rel_rmse_dense"])


def test_the_sphere_checks_know_their_answers():
    """``engines.spheres``: each pixel's points average to the pixel's centre normal (the
    probe's), a mirror facing the camera returns its ray and one at 45 degrees turns it onto
    +X, the panorama lookup of a panorama coding its own directions returns the direction
    (across the seam too), and a source's disc plus the clearance is kept out."""
    size = 8
    points, inside = footprint_normals(size, 4)
    normals, on_disc = probe_image_normals(size)
    assert bool((inside <= on_disc).all()) and int(inside.sum()) > 0
    centres = points[inside].mean(dim=-2)[:, :2]
    torch.testing.assert_close(centres, normals[inside][:, :2].double(), atol=1e-6, rtol=0)
    torch.testing.assert_close(points[inside].norm(dim=-1), torch.ones(int(inside.sum()), 16,
                               dtype=torch.float64))  # fmt: skip
    half = math.sqrt(0.5)
    turned = mirror_directions(torch.tensor([[0.0, 0.0, 1.0], [half, 0.0, half]]))
    torch.testing.assert_close(turned, torch.tensor([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0]]))
    coded = equirect_directions(256, 512, torch.float64)
    ask = torch.nn.functional.normalize(torch.tensor(
        [[0.3, 0.5, -0.8], [-0.001, 0.2, 1.0], [0.0, -1.0, 0.05], [0.9, 0.1, 0.4]],
        dtype=torch.float64), dim=-1)  # fmt: skip
    looked = latlong_radiance(coded, ask)
    assert float((looked - ask).norm(dim=-1).max()) < 2 * math.pi / 256
    towards = torch.tensor([[0.0, 1.0, 0.0]], dtype=torch.float64)
    rays = torch.tensor([[[0.0, 1.0, 0.0]], [[0.0, math.cos(0.3), math.sin(0.3)]]],
                        dtype=torch.float64)  # fmt: skip
    clear = clear_of_sources(rays, towards, torch.tensor([20.0]), 5.0)
    assert clear.tolist() == [False, True]  # 0 and 17.2 degrees from a 10 + 5 degree ring


def cycles_sphere(
    python: str, scene: Path, folder: Path, size: int, samples: int, *options: str
) -> tuple[torch.Tensor, dict]:
    """``export/cycles_sphere.py`` (the pictures' script too) run on an exported scene (a
    Blender script or a .usda): the sphere's (size, size, 3) linear RGB, rows from the top,
    and the script's report (the suns and the World's images as loaded)."""
    import OpenEXR

    out = folder / f"cycles_{scene.stem}_{len(list(folder.glob('cycles_*.exr')))}.exr"
    command = [python, str(CYCLES_SPHERE), str(scene), str(out), "--size", str(size),
               "--samples", str(samples), *options]  # fmt: skip
    result = subprocess.run(command, capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr[-2000:]
    line = [t for t in result.stdout.splitlines() if t.startswith("REPORT ")][-1]
    with OpenEXR.File(str(out)) as exr:
        rendered = torch.as_tensor(exr.channels()["RGBA"].pixels[..., :3], dtype=torch.float64)
    return rendered, json.loads(line[len("REPORT ") :])


def cycles_sphere_error(
    python: str, scene: Path, panorama: Path, folder: Path, size: int = 32,
    samples: int = 2048, *options: str,
) -> tuple[float, dict]:  # fmt: skip
    """Cycles' white sphere under an exported scene against the exact IBL of ``panorama``
    (relative RMS on the sphere's core, Monte Carlo noise included)."""
    rendered, report = cycles_sphere(python, scene, folder, size, samples, *options)
    normals, inside = probe_image_normals(size)
    core = inside & (normals[..., :2].square().sum(-1) < CORE_RADIUS**2)
    exact = probe_radiance(read_panorama(panorama).pixels[None], normals[core])[0].double()
    return float((rendered[core] - exact).norm() / exact.norm()), report


def test_cycles_white_sphere_in_residual_mode_is_the_panorama_s_ibl(tmp_path):
    """Cycles (suns of the sources' angles + the residual World for every non-camera ray)
    within 3 % of the exact IBL of courtyard.exr (six broad sources, up to 20 degrees
    across), the noise of 2048 samples a pixel included (about 1.5 %: 3.2 % at 512)."""
    python = bpy_python()
    if python is None:
        pytest.skip("bpy is not installed: `make setup-blender` (a venv of its own, ~1 GB)")
    record, panorama, script = _courtyard_residual(tmp_path, "blender")
    error, report = cycles_sphere_error(python, script, panorama, tmp_path)
    assert error < CYCLES_RESIDUAL_RMS, error
    expected = [math.radians(light["angle_deg"]) for light in record["lights"]]
    np.testing.assert_allclose([sun["angle"] for sun in report["suns"]], expected, rtol=1e-6)


def _courtyard_residual(tmp_path: Path, fmt: str) -> tuple[dict, Path, Path]:
    """courtyard.exr (six broad sources) as a residual-mode record exported as ``fmt``."""
    return _exported(tmp_path, "courtyard", fmt, residual_record)


def test_cycles_mirror_sphere_in_residual_mode_shows_the_residual(tmp_path):
    """A mirror sphere (Glossy BSDF, roughness 0) under the exported script of courtyard.exr
    shows the residual, which the World gives every ray but the camera's: on the pixels whose
    reflected directions all lie at least 10 degrees outside every source's disc, within 5 %
    (relative RMS) of the residual's radiance averaged over each pixel's reflected
    directions (8 x 8 a pixel; Cycles' box filter averages the pixel's square), the noise of
    256 samples a pixel included (about 0.5 %: 3 % at 16); a flat colour (the patch's mean
    radiance) misses it by far more."""
    python = bpy_python()
    if python is None:
        pytest.skip("bpy is not installed: `make setup-blender` (a venv of its own, ~1 GB)")
    record, _, script = _courtyard_residual(tmp_path, "blender")
    size = 64
    rendered, _ = cycles_sphere(python, script, tmp_path, size, 256, "--material", "mirror")
    normals, inside = footprint_normals(size, 8)
    reflected = mirror_directions(normals)
    residual = read_panorama(Path(record["environment"]["residual"])).pixels
    expected = latlong_radiance(residual, reflected).mean(dim=-2)
    towards = torch.tensor([light["direction"] for light in record["lights"]], dtype=torch.float64)
    angles = torch.tensor([light["angle_deg"] for light in record["lights"]], dtype=torch.float64)
    clear = clear_of_sources(reflected, towards, angles, MIRROR_CLEARANCE_DEG)
    central = normals.mean(dim=-2)[..., :2].norm(dim=-1) < MIRROR_PATCH_RADIUS
    patch = inside & clear & central
    assert int(patch.sum()) > 0.25 * int(inside.sum()), int(patch.sum())
    seen, wanted = rendered[patch], expected[patch]
    error = float((seen - wanted).norm() / wanted.norm())
    flat = float((wanted.mean(dim=0) - wanted).norm() / wanted.norm())
    assert error < CYCLES_MIRROR_RMS < flat, (error, flat)


def test_blender_s_usd_import_of_a_residual_stage_and_what_it_loses(tmp_path):
    """Blender's USD importer (bpy 4.5, ``wm.usd_import`` into a scene with a World) on the
    residual-mode stage of courtyard.exr, rendered by Cycles: each DistantLight becomes a Sun
    of 4 x ``inputs:intensity`` (the importer's factor for distant lights) and twice
    ``inputs:angle``; the first dome, /World/Environment (the residual, at its intensity),
    becomes the World for every ray, camera rays included (``visibleInPrimaryRay`` is not
    read), and /World/Background (the panorama) is dropped. So the white sphere as imported
    is far from the exact IBL (the suns 4 x too bright), and the camera sees the residual;
    with the importer's two factors undone (Sun strengths / 4, angles / 2) it is within the
    Cycles bar (3 %), as the Blender script is: the stage's directions, colours and dome
    orientation survive the import. If the importer changes, this test says so, and the
    README's USD row is to be read again."""
    python = bpy_python()
    if python is None:
        pytest.skip("bpy is not installed: `make setup-blender` (a venv of its own, ~1 GB)")
    from pxr import Usd, UsdLux

    record, panorama, stage_path = _courtyard_residual(tmp_path, "usd")
    stage = Usd.Stage.Open(str(stage_path))
    distant = [UsdLux.DistantLight(p) for p in stage.Traverse() if p.IsA(UsdLux.DistantLight)]
    imported, report = cycles_sphere_error(python, stage_path, panorama, tmp_path)
    undo = ("--sun-strength-scale", "0.25", "--sun-angle-scale", "0.5")
    undone, _ = cycles_sphere_error(python, stage_path, panorama, tmp_path, 32, 2048, *undo)
    assert len(report["suns"]) == len(distant) == len(record["lights"])
    for light, sun in zip(distant, report["suns"], strict=True):
        assert math.isclose(sun["strength"], 4 * light.GetIntensityAttr().Get(), rel_tol=1e-6)
        assert math.isclose(sun["angle"], math.radians(2 * light.GetAngleAttr().Get()),
                            rel_tol=1e-6)  # fmt: skip
    residual = Path(record["environment"]["residual"]).resolve()
    assert [(Path(w["image"]).resolve(), w["strength"]) for w in report["world"]] == [
        (residual, 1.0)
    ]
    assert imported > 5 * CYCLES_RESIDUAL_RMS, imported
    assert undone < CYCLES_RESIDUAL_RMS, undone


def test_cycles_white_sphere_in_the_paper_mode_with_the_sh_world(tmp_path):
    """The paper's mode in Cycles: suns + the World's radiance SH of ambient_sh (Math nodes)
    within the record's dense error + 3 % of the exact IBL of city.exr; the fit's broad
    lights (75 to 93 degrees) stay point-like lamps (0.53 degrees)."""
    python = bpy_python()
    if python is None:
        pytest.skip("bpy is not installed: `make setup-blender` (a venv of its own, ~1 GB)")
    record, panorama, script = _exported(tmp_path, "city", "blender", paper_record)
    error, report = cycles_sphere_error(python, script, panorama, tmp_path)
    assert error < record["rel_rmse_dense"] + CYCLES_PAPER_MARGIN, (error, record)
    expected = [
        math.radians(light["angle_deg"] if light["angle_deg"] <= MAX_SOURCE_DEG else SUN_ANGLE)
        for light in record["lights"]
    ]
    np.testing.assert_allclose([sun["angle"] for sun in report["suns"]], expected, rtol=1e-6)


def test_a_broad_light_keeps_its_size_as_data_and_a_point_like_lamp(tmp_path):
    """A light of the paper's mode standing for a broad part of the panorama (80 degrees) is
    a lamp of the sun's size in USD and Blender (it was fitted as a direction), its
    ``angle_deg`` carried as data; a compact one (4 degrees) is a lamp of its size."""
    from pxr import Usd, UsdLux

    record = sample_record(str(tmp_path / "p.exr"))
    record["lights"] = record["lights"][:2]
    record["lights"][0]["angle_deg"], record["lights"][1]["angle_deg"] = 80.0, 4.0
    lines = _write([record], tmp_path / "lights.jsonl")
    (usd,) = export_records(lines, "usd", tmp_path / "usd").written
    stage = Usd.Stage.Open(str(usd))
    angles = [
        UsdLux.DistantLight(p).GetAngleAttr().Get()
        for p in stage.Traverse()
        if p.IsA(UsdLux.DistantLight)
    ]
    np.testing.assert_allclose(angles, [conventions.SUN_ANGLE_DEG, 4.0], rtol=1e-6)
    scene = scene_from_record(record, "record", "relative", tmp_path)
    suns = blender_data(scene)["suns"]
    assert [sun["angle_deg"] for sun in suns] == [conventions.SUN_ANGLE_DEG, 4.0]
    assert [sun["source_angle_deg"] for sun in suns] == [80.0, 4.0]
    (gltf,) = export_records(lines, "gltf", tmp_path / "gltf").written
    definitions = json.loads(gltf.read_text())["extensions"]["KHR_lights_punctual"]["lights"]
    assert [d["extras"]["angle_deg"] for d in definitions] == [80.0, 4.0]


def test_fit_residual_then_export_renders_the_panorama_s_ibl(serve, tmp_path):
    """End to end: ``lightfit fit --residual DIR``, ``lightfit export`` (the residual named
    relative to the scene file), three.js's white sphere within 5 % of the exact IBL of the
    panorama, the sun's shadow whole on the floor."""
    folder = serve / "fitted"
    folder.mkdir()
    panorama = folder / "city.exr"
    shutil.copy(SAMPLES / "city.exr", panorama)
    lines = folder / "lights.jsonl"
    code, err = _cli("fit", str(panorama), "--residual", str(folder / "residual"), "--readers",
                     "1", "--out", str(lines))  # fmt: skip
    assert code == 0, err
    record = read_records(lines)[0]
    assert Path(record["environment"]["residual"]).is_file()
    code, err = _cli("export", str(lines), "--format", "threejs", "--out", str(folder))
    assert code == 0, err
    lightfit = json.loads((folder / "city.json").read_text())["object"]["userData"]["lightfit"]
    assert lightfit["environment"]["ref"] == "residual/city.exr"
    report = _chromium_render(serve, "fitted/city.json")
    assert _sphere_error(report, read_panorama(panorama).pixels) < THREE_RESIDUAL_RMS
    assert report["shadows"], "city's sun is 48 degrees up: its shadow is measured"
    _check_shadows(report, record)
