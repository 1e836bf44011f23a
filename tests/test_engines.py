"""``lightfit export``: every format read back by its own client (glTF-Validator and three.js
in node, pxr, bpy where installed), lights in every octant and on every axis."""

from __future__ import annotations

import importlib.util
import json
import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from chromium import run_page
from synthetic import write_auto_records

from lightfit_torch.cli import main
from lightfit_torch.engines import Exporter, conventions, export_records
from lightfit_torch.engines.gltf import light_set_from_gltf
from lightfit_torch.errors import LightfitError
from lightfit_torch.frames import uv_to_direction
from lightfit_torch.io import write_exr
from lightfit_torch.records import light_set_from_record

ROOT = Path(__file__).resolve().parent.parent
JS = ROOT / "export" / "js"
NODE = shutil.which("node")
FORMATS = ("gltf", "glb", "usd", "threejs", "blender")
# The bounds on a round trip.
ANGLE_TOL_DEG = 0.01
INTENSITY_RTOL = 1e-5


def _unit(v) -> list[float]:
    n = math.sqrt(sum(c * c for c in v))
    return [c / n for c in v]


# Every octant, every axis (straight up and down: singular for a look-at with +Y up; -Z:
# singular for the turn of -Z onto the travel), and a hair away from -Z.
DIRECTIONS = (
    [_unit((sx, sy, sz)) for sx in (1, -1) for sy in (1, -1) for sz in (1, -1)]
    + [[1.0, 0, 0], [-1.0, 0, 0], [0, 1.0, 0], [0, -1.0, 0], [0, 0, 1.0], [0, 0, -1.0]]
    + [_unit((1e-7, -2e-7, -1.0))]
)


def sample_record(file: str, ka: float = 1.0) -> dict:
    lights = []
    for k, direction in enumerate(DIRECTIONS):
        rgb = [0.5 + 0.37 * k, 0.2 + 0.11 * (k % 5), 0.05 * (k % 3)]
        lights.append({"direction": direction, "rgb": rgb})
    lights.append({"direction": [0.0, 0.0, -1.0], "rgb": [0.0, 0.0, 0.0]})  # a black light
    return {
        "file": file, "width": 16, "height": 8, "lights_requested": len(lights), "ka": ka,
        "ambient": [0.03, 0.05, 0.08], "lights": lights,
        "rel_rmse": 0.01, "iterations": 5, "converged": True,
    }  # fmt: skip


def _angle_deg(a, b) -> float:
    a, b = np.asarray(_unit(a)), np.asarray(_unit(b))
    return math.degrees(math.atan2(np.linalg.norm(np.cross(a, b)), float(a @ b)))


def _check_light(direction, rgb, read_direction, color, intensity, scale) -> None:
    """One light read back: direction within 0.01 deg, colour * intensity = scale * rgb."""
    assert _angle_deg(direction, read_direction) < ANGLE_TOL_DEG, (direction, read_direction)
    peak = max(rgb)
    assert math.isclose(intensity, scale * peak, rel_tol=INTENSITY_RTOL, abs_tol=1e-12)
    if peak > 0:
        np.testing.assert_allclose(np.asarray(color) * peak, rgb, rtol=0, atol=1e-6 * peak)


@pytest.fixture(scope="module")
def exported(tmp_path_factory) -> dict:
    """Records of two panoramas with the same stem and an error record, in every format."""
    root = tmp_path_factory.mktemp("export")
    panorama = np.zeros((8, 16, 3), np.float32) + 0.25
    (root / "a").mkdir()
    (root / "b").mkdir()
    write_exr(root / "a" / "studio.exr", panorama)
    write_exr(root / "b" / "studio.exr", panorama)
    records = [
        sample_record(str(root / "a" / "studio.exr")),
        sample_record(str(root / "b" / "studio.exr")),
    ]
    records.append({"file": str(root / "c.exr"), "error": "cannot read"})
    lines = root / "lights.jsonl"
    lines.write_text("".join(json.dumps(r) + "\n" for r in records))
    files = {}
    for fmt in FORMATS:
        result = export_records(lines, fmt, root / fmt)
        assert len(result.written) == 2 and len(result.skipped) == 1
        files[fmt] = result.written
    photometric = export_records(lines, "usd", root / "photometric", units="photometric")
    return {"root": root, "records": records, "files": files, "photometric": photometric}


@pytest.fixture(scope="module")
def node_report(exported) -> dict:
    if NODE is None:
        pytest.skip("node is not installed (the glTF-Validator and three.js run in node)")
    if not (JS / "node_modules" / "three").is_dir():
        pytest.fail(f"{JS}/node_modules is missing: run `make setup` (npm ci in export/js)")
    paths = [str(p) for fmt in ("gltf", "glb", "threejs") for p in exported["files"][fmt]]
    result = subprocess.run(
        [NODE, str(JS / "check_exports.mjs"), *paths],
        capture_output=True, text=True, timeout=120, cwd=JS,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    return json.loads(result.stdout)


def test_files_are_named_after_their_panorama_and_the_error_record_is_skipped(exported):
    names = {fmt: [p.name for p in paths] for fmt, paths in exported["files"].items()}
    assert names == {
        "gltf": ["studio.gltf", "studio-2.gltf"],
        "glb": ["studio.glb", "studio-2.glb"],
        "usd": ["studio.usda", "studio-2.usda"],
        "threejs": ["studio.json", "studio-2.json"],
        "blender": ["studio.py", "studio-2.py"],
    }
    leftovers = [p for p in exported["root"].rglob(".*") if p.is_file()]
    assert leftovers == []


def test_gltf_validator_reports_no_errors_and_no_warnings(exported, node_report):
    for fmt in ("gltf", "glb"):
        for path in exported["files"][fmt]:
            report = node_report[str(path)]
            assert "failure" not in report, report
            assert (report["errors"], report["warnings"]) == (0, 0), report["messages"]


def test_gltf_lights_read_back_by_three_gltfloader(exported, node_report):
    record = exported["records"][0]
    for fmt in ("gltf", "glb"):
        lights = node_report[str(exported["files"][fmt][0])]["lights"]
        assert len(lights) == len(record["lights"])
        for light, read in zip(record["lights"], lights, strict=True):
            assert read["type"] == "DirectionalLight"
            towards = [-c for c in read["travel"]]
            _check_light(
                light["direction"], light["rgb"], towards, read["color"], read["intensity"],
                math.pi,
            )  # fmt: skip


def test_gltf_lights_read_back_into_lightfit(exported):
    record = exported["records"][0]
    expected = light_set_from_record(record)
    for fmt in ("gltf", "glb"):
        read = light_set_from_gltf(exported["files"][fmt][0].read_bytes())
        torch.testing.assert_close(read.directions, expected.directions, atol=1e-6, rtol=0)
        torch.testing.assert_close(read.radiance, expected.radiance, atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(read.ambient, expected.ambient)
        assert read.ka == expected.ka


def test_threejs_scene_read_back_by_objectloader(exported, node_report):
    record = exported["records"][0]
    scene = node_report[str(exported["files"]["threejs"][0])]
    assert "failure" not in scene, scene
    assert scene["environmentRotation"] == list(conventions.THREE_ENVIRONMENT_ROTATION)
    assert scene["backgroundRotation"] == list(conventions.THREE_ENVIRONMENT_ROTATION)
    directional = [light for light in scene["lights"] if light["type"] == "DirectionalLight"]
    ambient = [light for light in scene["lights"] if light["type"] == "AmbientLight"]
    assert len(directional) == len(record["lights"]) and len(ambient) == 1
    for light, read in zip(record["lights"], directional, strict=True):
        towards = [-c for c in read["travel"]]
        _check_light(
            light["direction"], light["rgb"], towards, read["color"], read["intensity"], math.pi
        )
    ambient_rgb = [record["ka"] * c for c in record["ambient"]]
    irradiance = np.asarray(ambient[0]["color"]) * ambient[0]["intensity"]
    np.testing.assert_allclose(irradiance, math.pi * np.asarray(ambient_rgb), rtol=1e-6)


@pytest.mark.skipif(shutil.which("chromium") is None, reason="chromium is not installed")
def test_threejs_panorama_lines_up_in_a_webgl_render(exported, tmp_path):
    """three in headless Chromium: the background along v and the environment mirrored
    towards v both show the panorama's pixel of direction v (colour-coded directions)."""
    serve = tmp_path / "serve"
    serve.mkdir()
    (serve / "three").symlink_to(JS / "node_modules" / "three")
    shutil.copy(JS / "panorama_alignment.html", serve)
    shutil.copy(exported["files"]["threejs"][0], serve / "scene.json")
    report = run_page(serve, "panorama_alignment.html", budget_ms=20000, timeout=120)
    for probe, background, environment in zip(
        report["probes"], report["background"], report["environment"], strict=True
    ):
        assert _angle_deg(probe, background) < 3.0, (probe, background)  # 8-bit colours
        assert _angle_deg(probe, environment) < 3.0, (probe, environment)


def _usd_lights(path: Path) -> tuple:
    from pxr import Usd, UsdGeom, UsdLux

    stage = Usd.Stage.Open(str(path))
    distant, domes = [], {}
    for prim in stage.Traverse():
        transform = UsdGeom.Xformable(prim).ComputeLocalToWorldTransform(Usd.TimeCode.Default())
        if prim.IsA(UsdLux.DistantLight):
            light = UsdLux.DistantLight(prim)
            travel = transform.TransformDir((0.0, 0.0, -1.0))
            distant.append(
                {
                    "towards": [-c for c in travel],
                    "color": list(light.GetColorAttr().Get()),
                    "intensity": light.GetIntensityAttr().Get(),
                    "normalize": light.GetNormalizeAttr().Get(),
                    "angle": light.GetAngleAttr().Get(),
                }
            )
        elif prim.IsA(UsdLux.DomeLight):
            domes[prim.GetName()] = (UsdLux.DomeLight(prim), transform)
    return stage, distant, domes


def test_usd_validates_and_reads_back_with_pxr(exported):
    from pxr import UsdGeom, UsdValidation

    record = exported["records"][0]
    path = exported["files"]["usd"][0]
    stage, distant, domes = _usd_lights(path)
    registry = UsdValidation.ValidationRegistry()
    errors = UsdValidation.ValidationContext(registry.GetOrLoadAllValidators()).Validate(stage)
    serious = [e for e in errors if e.GetType() == UsdValidation.ValidationErrorType.Error]
    assert serious == [], [e.GetMessage() for e in serious]
    assert UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.y
    assert len(distant) == len(record["lights"])
    for light, read in zip(record["lights"], distant, strict=True):
        assert read["normalize"] and math.isclose(
            read["angle"], conventions.SUN_ANGLE_DEG, rel_tol=1e-6
        )
        _check_light(
            light["direction"], light["rgb"], read["towards"], read["color"], read["intensity"],
            math.pi,
        )  # fmt: skip
    ambient, _ = domes["Ambient"]
    irradiance = np.asarray(ambient.GetColorAttr().Get()) * ambient.GetIntensityAttr().Get()
    np.testing.assert_allclose(irradiance, np.asarray(record["ambient"]) * record["ka"], rtol=1e-6)


def test_usd_dome_turns_the_openexr_latlong_onto_our_frame(exported):
    """A pixel's direction by the OpenEXR latlong convention (USD's), turned by the dome's
    transform, is the direction lightfit's frame gives that pixel."""
    stage, _, domes = _usd_lights(exported["files"]["usd"][0])  # the prims live with stage
    dome, transform = domes["Background"]
    assert dome.GetTextureFormatAttr().Get() == "latlong"
    resolved = dome.GetTextureFileAttr().Get().resolvedPath
    assert Path(resolved) == Path(exported["records"][0]["file"])
    uv = torch.rand(64, 2, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    ours = uv_to_direction(uv)
    for (u, v), expected in zip(uv.tolist(), ours.tolist(), strict=True):
        # OpenEXR: u = 0 is longitude +pi, u = 1 is -pi; latitude +pi/2 at the top row;
        # longitude 0 towards +Z, +pi/2 towards +X.
        longitude, latitude = math.pi * (1.0 - 2.0 * u), math.pi * (0.5 - v)
        local = (
            math.cos(latitude) * math.sin(longitude),
            math.sin(latitude),
            math.cos(latitude) * math.cos(longitude),
        )
        assert _angle_deg(transform.TransformDir(local), expected) < 1e-4


def test_photometric_units_scale_by_683(exported):
    record = exported["records"][0]
    stage, distant, domes = _usd_lights(exported["photometric"].written[0])
    for light, read in zip(record["lights"], distant, strict=True):
        assert math.isclose(
            read["intensity"], 683.0 * math.pi * max(light["rgb"]), rel_tol=INTENSITY_RTOL
        )
    background, _ = domes["Background"]
    assert background.GetIntensityAttr().Get() == 683.0 and stage.GetPrimAtPath("/World")


def bpy_python() -> str | None:
    """A Python with bpy: $LIGHTFIT_BPY_PYTHON, the `make setup-blender` venv, or this one."""
    if os.environ.get("LIGHTFIT_BPY_PYTHON"):
        return os.environ["LIGHTFIT_BPY_PYTHON"]
    if (ROOT / ".venv-blender" / ".installed").is_file():
        return str(ROOT / ".venv-blender" / "bin" / "python")
    return sys.executable if importlib.util.find_spec("bpy") is not None else None


# Run in Blender: build the scene from the script, report the suns, and render (Cycles, one
# sample, 8 x 8 pixels, narrow lens) what a camera sees of the World along a few directions.
_BPY_PROBE = """
import json, math, runpy, sys
import bpy
from mathutils import Vector
bpy.ops.wm.read_factory_settings(use_empty=True)
suns = runpy.run_path(sys.argv[1])["build"]()
bpy.context.view_layer.update()
scene = bpy.context.scene
nodes = scene.world.node_tree.nodes
image = [n for n in nodes if n.type == "TEX_ENVIRONMENT"][0].image
report = {
    "suns": [{"travel": list(s.matrix_world.to_3x3() @ Vector((0, 0, -1))),
              "strength": s.data.energy, "color": list(s.data.color), "angle": s.data.angle}
             for s in suns],
    "image": image.filepath if image else None, "views": json.loads(sys.argv[2]), "seen": [],
}
scene.render.engine = "CYCLES"
scene.cycles.samples = 1
scene.render.resolution_x = scene.render.resolution_y = 8
scene.view_settings.view_transform = "Standard"
scene.render.image_settings.file_format = "OPEN_EXR"
scene.render.filepath = sys.argv[3]
camera = bpy.data.objects.new("camera", bpy.data.cameras.new("camera"))
camera.data.lens = 200
camera.rotation_mode = "QUATERNION"
scene.collection.objects.link(camera)
scene.camera = camera
for x, y, z in report["views"]:
    camera.rotation_quaternion = Vector((x, -z, y)).to_track_quat("-Z", "Z")
    bpy.ops.render.render(write_still=True)
    picture = bpy.data.images.load(sys.argv[3])
    pixels = list(picture.pixels[:])
    report["seen"].append([sum(pixels[c::4]) / (len(pixels) // 4) for c in range(3)])
    bpy.data.images.remove(picture)
print("REPORT " + json.dumps(report))
"""


def test_blender_script_builds_the_suns_and_aligns_the_world_in_bpy(exported, tmp_path):
    """The suns' directions and strengths as bpy sees them, and a Cycles render of the World
    (the panorama colour-codes lightfit's directions) looking along each view direction."""
    python = bpy_python()
    if python is None:
        pytest.skip("bpy is not installed: `make setup-blender` (a venv of its own, ~1 GB)")
    root = exported["root"]
    coded = uv_to_direction(
        torch.stack(torch.meshgrid(
            (torch.arange(64, dtype=torch.float64) + 0.5) / 64,
            (torch.arange(32, dtype=torch.float64) + 0.5) / 32, indexing="xy"), dim=-1)
    )  # fmt: skip
    (root / "coded").mkdir(exist_ok=True)
    write_exr(root / "coded" / "studio.exr", ((coded + 1) / 2).float().numpy())
    record = sample_record(str(root / "coded" / "studio.exr"))
    lines = tmp_path / "lights.jsonl"
    lines.write_text(json.dumps(record) + "\n")
    script = export_records(lines, "blender", tmp_path / "blender").written[0]
    probe = tmp_path / "probe.py"
    probe.write_text(_BPY_PROBE)
    views = [[1, 0, 0], [0, 0, -1], [-1, 0, 0], [0, 0, 1], [0.6, 0.64, -0.48]]
    result = subprocess.run(
        [python, str(probe), str(script), json.dumps(views), str(tmp_path / "render.exr")],
        capture_output=True, text=True, timeout=300,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr[-2000:]
    line = [t for t in result.stdout.splitlines() if t.startswith("REPORT ")][-1]
    report = json.loads(line[len("REPORT ") :])
    assert report["image"] and Path(report["image"]) == Path(record["file"])
    for light, sun in zip(record["lights"], report["suns"], strict=True):
        x, y, z = (-c for c in sun["travel"])
        towards = [x, z, -y]  # Blender's Z-up back to lightfit's Y-up
        assert math.isclose(sun["angle"], math.radians(conventions.SUN_ANGLE_DEG), rel_tol=1e-6)
        _check_light(
            light["direction"], light["rgb"], towards, sun["color"], sun["strength"], math.pi
        )
    for view, seen in zip(views, report["seen"], strict=True):
        shown = [2 * c - 1 for c in seen]  # the panorama's pixel colour names its direction
        assert _angle_deg(shown, view) < 3.0, (view, shown)


def test_travel_quaternion_turns_minus_z_onto_the_travel():
    for direction in DIRECTIONS:
        w, x, y, z = conventions.travel_quaternion(direction)
        assert math.isclose(w * w + x * x + y * y + z * z, 1.0, rel_tol=1e-12)
        travel = (-(2 * (x * z + w * y)), -(2 * (y * z - w * x)), -(1 - 2 * (x * x + y * y)))
        assert _angle_deg([-c for c in travel], direction) < 1e-9


def test_the_gltf_lights_render_the_record_s_picture(exported):
    """The preview renderer's probe under the glTF's lights is the probe under the record."""
    from lightfit_torch.render import create_headless_context, render_probe

    record = sample_record("x.exr")
    record["lights"] = record["lights"][:8]  # the renderer's light count
    from lightfit_torch.engines.gltf import gltf_bytes
    from lightfit_torch.engines.scene import scene_from_record

    data = gltf_bytes(scene_from_record(record, "record", "relative", exported["root"]))
    ctx = create_headless_context()
    try:
        ours = render_probe(ctx, light_set_from_record(record), 64)
        theirs = render_probe(ctx, light_set_from_gltf(data), 64)
    finally:
        ctx.release()
    scale = float(ours[..., :3].max())
    assert float((ours - theirs).abs().max()) < 1e-5 * scale


def _cli(*args: str) -> tuple[int, str]:
    from contextlib import redirect_stderr, redirect_stdout
    from io import StringIO

    out, err = StringIO(), StringIO()
    with redirect_stdout(out), redirect_stderr(err):
        code = main(list(args))
    return code, err.getvalue()


def test_cli_writes_the_index_and_notes_skipped_records(exported, tmp_path):
    lines = exported["root"] / "lights.jsonl"
    code, err = _cli("export", str(lines), "--format", "glb", "--out", str(tmp_path / "one"),
                     "--index", "1")  # fmt: skip
    assert code == 0 and err == ""
    assert [p.name for p in (tmp_path / "one").iterdir()] == ["studio.glb"]
    code, err = _cli("export", str(lines), "--format", "gltf", "--out", str(tmp_path / "all"))
    assert code == 1 and len(err.splitlines()) == 1 and "skipped" in err and "c.exr" in err


def test_records_of_lights_auto_export_and_one_of_no_light_is_left_out(tmp_path):
    """--lights auto may choose no light (a uniform panorama): that record is left out with
    a note, not a failure, and the others are written with the lights of their records."""
    lines = write_auto_records(tmp_path)
    code, err = _cli("export", str(lines), "--format", "gltf", "--out", str(tmp_path / "all"))
    assert code == 0 and len(err.splitlines()) == 1, err
    assert "not exported" in err and "record 0: holds no lights" in err
    assert [p.name for p in (tmp_path / "all").iterdir()] == ["spot.gltf"]
    record = json.loads(lines.read_text().splitlines()[1])
    recorded = light_set_from_record(record)
    read = light_set_from_gltf((tmp_path / "all" / "spot.gltf").read_bytes())
    assert read.directions.shape == recorded.directions.shape == (1, 3)
    direction = [float(x) for x in read.directions[0]]
    assert _angle_deg(direction, record["lights"][0]["direction"]) < ANGLE_TOL_DEG
    code, err = _cli("export", str(lines), "--format", "glb", "--out", str(tmp_path / "none"),
                     "--index", "0")  # fmt: skip
    assert code == 0 and "holds no lights" in err and list((tmp_path / "none").iterdir()) == []


@pytest.mark.parametrize("case", ["not-json", "no-lights", "out-is-a-file", "unknown-format"])
def test_bad_input_gives_one_line_and_writes_nothing(case, tmp_path):
    lines = tmp_path / "lights.jsonl"
    good = json.dumps(sample_record("p.exr"))
    bad = {
        "not-json": good + "\n{not json\n",
        "no-lights": good + "\n" + json.dumps({"file": "q.exr", "ambient": [0, 0, 0], "ka": 1}),
    }
    lines.write_text(bad.get(case, good) + "\n")
    out = tmp_path / "out"
    fmt = "gltf"
    if case == "out-is-a-file":
        out.write_text("")
    if case == "unknown-format":
        fmt = "fbx"
    code, err = _cli("export", str(lines), "--format", fmt, "--out", str(out))
    assert code in (1, 2) and len(err.strip().splitlines()) == 1, err
    assert "Traceback" not in err
    if case == "unknown-format":
        assert code == 2 and "fbx" in err
    assert not out.is_dir() or list(out.iterdir()) == []


def test_a_failed_write_leaves_nothing_behind(tmp_path, monkeypatch):
    exporter = Exporter("usd", tmp_path / "out")
    scene = exporter.scene(sample_record("p.exr"), "record")

    def refuse(source, target):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "replace", refuse)
    with pytest.raises(LightfitError, match="No space left"):
        exporter.write(scene)
    assert list((tmp_path / "out").iterdir()) == []


def test_fit_export_writes_a_file_per_fitted_panorama(tmp_path):
    panorama = np.zeros((32, 64, 3), np.float32) + 0.2
    panorama[4:8, 40:44] = 50.0  # a bright patch up and towards +X
    write_exr(tmp_path / "room.exr", panorama)
    out = tmp_path / "lights.jsonl"
    code, err = _cli(
        "fit", str(tmp_path / "room.exr"), str(tmp_path / "missing.exr"), "--lights", "2",
        "--readers", "1", "--out", str(out),
        "--export", "glb", "--export-dir", str(tmp_path / "glb"),
    )  # fmt: skip
    assert code == 1, err  # the missing file fails; the other is exported
    assert [p.name for p in (tmp_path / "glb").iterdir()] == ["room.glb"]
    record = json.loads(out.read_text().splitlines()[0])
    read = light_set_from_gltf((tmp_path / "glb" / "room.glb").read_bytes())
    expected = light_set_from_record(record)
    torch.testing.assert_close(read.directions, expected.directions, atol=1e-6, rtol=0)
    torch.testing.assert_close(read.radiance, expected.radiance, atol=1e-6, rtol=1e-5)


@pytest.mark.parametrize("extra", [["--export", "fbx", "--export-dir", "x"], ["--export", "glb"]])
def test_fit_export_refuses_bad_options_before_fitting(extra, tmp_path):
    code, err = _cli("fit", str(tmp_path / "none.exr"), *extra)
    assert code == 2 and len(err.strip().splitlines()) == 1, err


def test_a_hostile_panorama_name_stays_data(tmp_path):
    """Quotes, an @, a newline and non-ASCII in the record's file name break no format."""
    from pxr import Usd

    name = str(tmp_path / 'we"ird @ñame\'\'\'"""\n\\x.exr')
    lines = tmp_path / "lights.jsonl"
    lines.write_text(json.dumps(sample_record(name)) + "\n")
    for fmt in FORMATS:
        (path,) = export_records(lines, fmt, tmp_path / fmt).written
        data = path.read_bytes()
        if fmt == "usd":
            stage = Usd.Stage.Open(str(path))
            assert (
                json.loads(stage.GetRootLayer().customLayerData["lightfit_record"])["file"] == name
            )
        elif fmt == "blender":
            compile(data, str(path), "exec")  # parses: the name is inside a string literal
        elif fmt in ("gltf", "threejs"):
            json.loads(data)


def test_export_names_keep_every_script_s_letters_and_stay_distinct(tmp_path):
    """日本.exr and 中国.exr keep their names (they both became panorama*.gltf): distinct, and
    the names of the same stem numbered, as before."""
    files = ["日本.exr", "中国.exr", "sub/日本.hdr", "Ça va.exr", "naïve.exr"]
    lines = tmp_path / "lights.jsonl"
    lines.write_text("".join(json.dumps(sample_record(str(tmp_path / f))) + "\n" for f in files))
    written = export_records(lines, "gltf", tmp_path / "scene").written
    assert [p.name for p in written] == [
        "日本.gltf", "中国.gltf", "日本-2.gltf", "Ça_va.gltf", "naïve.gltf",
    ]  # fmt: skip
    assert sorted(p.name for p in (tmp_path / "scene").iterdir()) == sorted(p.name for p in written)


@pytest.mark.parametrize(
    ("stem", "expected"),
    [
        ("日本", "日本"),
        ("a/b\\c", "a_b_c"),  # no separator survives: the file stays in --out
        ("x\x00y\nz\x7f", "x_y_z"),  # nor a control character
        ("..hidden", "hidden"),  # nor a leading dot
        ("CON", "CON_"),  # names Windows keeps for devices
        ("nul.tar", "nul_.tar"),
        ("lpt1", "lpt1_"),
        ("console", "console"),
        ("e\u0301t\u00e9", "\u00e9t\u00e9"),  # NFC: one name for both spellings
        ("   ", "panorama"),
    ],
)
def test_export_stems_refuse_separators_controls_and_reserved_names(stem, expected):
    from lightfit_torch.engines import file_stem

    assert file_stem(stem) == expected
    assert len(file_stem("日" * 300).encode()) <= 200  # a file name has 255 bytes at most


def test_a_black_panorama_s_record_is_left_out_with_a_note(tmp_path):
    """Ambient and every light zero (an all-black panorama): nothing to export, a note, as for
    a record of no light; the other records are written."""
    black = sample_record(str(tmp_path / "black.exr"))
    black["ambient"] = [0.0, 0.0, 0.0]
    for light in black["lights"]:
        light["rgb"] = [0.0, 0.0, 0.0]
    lines = tmp_path / "lights.jsonl"
    lines.write_text(
        json.dumps(black) + "\n" + json.dumps(sample_record(str(tmp_path / "p.exr"))) + "\n"
    )
    code, err = _cli("export", str(lines), "--format", "glb", "--out", str(tmp_path / "out"))
    assert code == 0 and len(err.splitlines()) == 1, err
    assert "not exported" in err and "record 0" in err and "zero" in err
    assert [p.name for p in (tmp_path / "out").iterdir()] == ["p.glb"]
