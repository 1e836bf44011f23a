"""``lightfit fit`` end to end: the record contract, bad input, exit statuses."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from synthetic import SAMPLE_FILES

from lightfit_torch import native
from lightfit_torch.cli import main
from lightfit_torch.frames import direction_to_uv
from lightfit_torch.io import write_exr, write_hdr
from lightfit_torch.records import luminance

RECORD_FIELDS = {
    "file", "path", "width", "height", "projection", "lights_requested", "ka", "ambient",
    "lights", "rel_rmse", "rel_rmse_dense", "iterations", "converged", "ambient_sh", "options",
}  # fmt: skip
LIGHT_FIELDS = {
    "direction",
    "uv",
    "azimuth_deg",
    "elevation_deg",
    "rgb",
    "angle_deg",
    "solid_angle_sr",
}


def run_fit(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "lightfit_torch", "fit", *args],
        capture_output=True, text=True, cwd=cwd, timeout=300,
    )  # fmt: skip


def records_of(stdout: str) -> list[dict]:
    return [json.loads(line) for line in stdout.splitlines()]


def test_fits_the_bundled_samples_with_the_record_contract(tmp_path: Path) -> None:
    files = [str(p) for p in SAMPLE_FILES[:3]]
    out = tmp_path / "lights.jsonl"
    result = run_fit(*files, "--lights", "3", "--ka", "1.0", "--out", str(out))
    assert result.returncode == 0, result.stderr
    assert "3 fitted, 0 failed" in result.stderr
    records = records_of(out.read_text())
    assert [r["file"] for r in records] == files
    for record in records:
        assert set(record) - {"warnings"} == RECORD_FIELDS
        assert record["path"] == os.path.realpath(record["file"])
        assert record["options"] == {
            "lights": 3, "ka": 1.0, "probe_faces": 1280, "projection": "auto",
            "residual": False,
        }  # fmt: skip
        assert (record["width"], record["height"], record["lights_requested"]) == (1024, 512, 3)
        assert record["projection"] == "latlong"
        assert len(record["lights"]) == 3 and min(record["ambient"]) >= 0
        assert 0 < record["rel_rmse"] < 0.2 and record["iterations"] > 0
        # A different figure from the error on the fitted points, and close to it at N = 3.
        dense, fitted = record["rel_rmse_dense"], record["rel_rmse"]
        assert dense != fitted and fitted / 1.5 < dense < 1.5 * fitted
        lum = [float(luminance(torch.tensor(light["rgb"]))) for light in record["lights"]]
        assert lum == sorted(lum, reverse=True)
        for light in record["lights"]:
            assert set(light) == LIGHT_FIELDS and min(light["rgb"]) >= 0
            d = torch.tensor(light["direction"], dtype=torch.float64)
            assert math.isclose(float(d.norm()), 1.0, rel_tol=1e-6)
            torch.testing.assert_close(
                direction_to_uv(d), torch.tensor(light["uv"], dtype=torch.float64)
            )
            assert math.isclose(
                math.sin(math.radians(light["elevation_deg"])), float(d[1]), abs_tol=1e-6
            )
            assert math.isclose(
                math.degrees(math.atan2(d[0], -d[2])), light["azimuth_deg"], abs_tol=1e-6
            )


def test_uv_places_a_light_on_the_image_as_stored(tmp_path: Path) -> None:
    """A bright disc at pixel (x, y) of the file is reported at uv = (x / W, y / H)."""
    height, width = 64, 128
    image = np.full((height, width, 3), 0.1, np.float32)
    x, y = 90, 20  # pixel column and row of the disc's centre pixel
    image[y - 1 : y + 2, x - 1 : x + 2] = 500.0
    write_exr(tmp_path / "disc.exr", image)
    write_hdr(tmp_path / "disc_bottom_up.hdr", image, orientation="+Y +X")
    result = run_fit(str(tmp_path), "--lights", "1")
    assert result.returncode == 0, result.stderr
    for record in records_of(result.stdout):
        u, v = record["lights"][0]["uv"]
        assert (
            abs(u - (x + 0.5) / width) < 1.5 / width and abs(v - (y + 0.5) / height) < 1.5 / height
        )


def test_uniform_panorama_gives_ambient_and_no_lights(tmp_path: Path) -> None:
    write_exr(tmp_path / "grey.exr", np.full((32, 64, 3), 0.75, np.float32))
    result = run_fit(str(tmp_path / "grey.exr"), "--lights", "2")
    record = records_of(result.stdout)[0]
    assert all(abs(a - 0.75) < 0.01 for a in record["ambient"])
    assert all(max(light["rgb"]) < 0.01 for light in record["lights"])


def test_bad_files_get_one_line_errors_and_the_batch_goes_on(tmp_path: Path) -> None:
    good = tmp_path / "good.exr"
    write_exr(good, np.random.default_rng(0).uniform(0, 2, (16, 32, 3)).astype(np.float32))
    (tmp_path / "empty.exr").write_bytes(b"")
    (tmp_path / "random.hdr").write_bytes(np.random.default_rng(1).bytes(5000))
    truncated = tmp_path / "truncated.exr"
    truncated.write_bytes(good.read_bytes()[: len(good.read_bytes()) // 2])
    write_hdr(tmp_path / "full.hdr", np.ones((16, 32, 3), np.float32))
    (tmp_path / "truncated.hdr").write_bytes((tmp_path / "full.hdr").read_bytes()[:-200])
    write_exr(tmp_path / "square.exr", np.ones((16, 16, 3), np.float32))
    nan_image = np.ones((16, 32, 3), np.float32)
    nan_image[0, :3] = np.nan
    nan_image[1, 0, 0] = np.inf
    write_exr(tmp_path / "nan.exr", nan_image)
    negative = np.ones((16, 32, 3), np.float32)
    negative[2, :5, 1] = -1.0
    write_exr(tmp_path / "negative.exr", negative)
    black = tmp_path / "black.exr"
    write_exr(black, np.zeros((16, 32, 3), np.float32))
    (tmp_path / "nothing").mkdir()
    (tmp_path / "full.hdr").unlink()

    inputs = [str(tmp_path / name) for name in (
        "missing.exr", "empty.exr", "good.exr", "random.hdr", "truncated.exr", "truncated.hdr",
        "square.exr", "nan.exr", "negative.exr", "black.exr", "nothing",
    )]  # fmt: skip
    result = run_fit(*inputs, "--lights", "2")
    assert result.returncode == 1
    assert "Traceback" not in result.stderr
    records = records_of(result.stdout)
    assert [r["file"] for r in records] == inputs
    by_name = {Path(r["file"]).name: r for r in records}
    expectations = {
        "missing.exr": "no such file",
        "empty.exr": "empty",
        "random.hdr": "",
        "truncated.exr": "truncated",
        "truncated.hdr": "truncated",
        "square.exr": "--projection angular or --projection mirrorball",
        "nan.exr": "3 NaN",
        "nothing": "no .exr or .hdr",
    }
    for name, reason in expectations.items():
        error = by_name[name]["error"]
        assert "\n" not in error and by_name[name]["file"] in error and reason in error, (
            name,
            error,
        )
    assert "1 infinite" in by_name["nan.exr"]["error"]
    for name in ("good.exr", "negative.exr", "black.exr"):
        assert "error" not in by_name[name], by_name[name]
    assert any("negative" in w for w in by_name["negative.exr"]["warnings"])
    black_record = by_name["black.exr"]
    assert black_record["ambient"] == [0.0, 0.0, 0.0] and black_record["rel_rmse"] == 0.0
    # The zero lights are the exact fit of nothing: converged, and the warning says so.
    assert (
        black_record["warnings"] == ["the panorama is black (every pixel is zero): no light to fit"]
        and black_record["converged"]
    )
    assert "warnings" not in by_name["good.exr"]
    assert all(light["rgb"] == [0.0, 0.0, 0.0] for light in black_record["lights"])

    def reject(constant: str) -> None:
        raise AssertionError(f"output holds {constant}")

    for line in result.stdout.splitlines():
        json.loads(line, parse_constant=reject)
    assert "2 fitted" not in result.stderr and "3 fitted, 8 failed" in result.stderr


@pytest.mark.parametrize(
    "args", [["--lights", "0"], ["--lights", "x"], ["--ka", "-1"], ["--probe-faces", "100"], []]
)
def test_bad_arguments_exit_2_without_traceback(args: list[str], tmp_path: Path) -> None:
    paths = [str(SAMPLE_FILES[0])] if args else []
    result = run_fit(*paths, *args)
    assert result.returncode == 2
    assert "Traceback" not in result.stderr and result.stderr.strip()


def test_says_when_it_builds_the_compiled_solver(tmp_path: Path) -> None:
    if not native.available():
        pytest.skip("no C compiler here")
    # -O0: the message and the cache are under test, not the tuned build (a minute here).
    env = dict(os.environ, LIGHTFIT_CACHE=str(tmp_path / "cache"), LIGHTFIT_NATIVE_CFLAGS="-O0")
    command = [sys.executable, "-m", "lightfit_torch", "fit", str(SAMPLE_FILES[0]),
               "--lights", "2", "--out", str(tmp_path / "a.jsonl")]  # fmt: skip
    first = subprocess.run(command, capture_output=True, text=True, env=env, timeout=300)
    assert first.returncode == 0, first.stderr
    assert "building the compiled solver (once per machine)" in first.stderr
    assert len(list((tmp_path / "cache").glob("projected-*.so"))) == 1
    again = subprocess.run(
        [*command, "--force"], capture_output=True, text=True, env=env, timeout=300
    )
    assert again.returncode == 0 and "building" not in again.stderr
    assert "1 fitted, 0 failed" in again.stderr


def test_without_a_compiler_it_says_so_once_and_fits_with_torch(tmp_path: Path) -> None:
    env = dict(os.environ, LIGHTFIT_CACHE=str(tmp_path / "cache"), CC=str(tmp_path / "no-cc"))
    command = [sys.executable, "-m", "lightfit_torch", "fit", str(SAMPLE_FILES[0]),
               str(SAMPLE_FILES[1]), "--lights", "2", "--readers", "1",
               "--out", str(tmp_path / "a.jsonl")]  # fmt: skip
    done = subprocess.run(command, capture_output=True, text=True, env=env, timeout=300)
    assert done.returncode == 0, done.stderr
    lines = [line for line in done.stderr.splitlines() if "compiled solver unavailable" in line]
    assert len(lines) == 1 and "fitting with the torch backend" in lines[0], done.stderr
    assert "Traceback" not in done.stderr and "RuntimeWarning" not in done.stderr
    assert len((tmp_path / "a.jsonl").read_text().splitlines()) == 2
    strict = subprocess.run(
        [*command[:-2], "--solver", "native", "--out", str(tmp_path / "b.jsonl")],
        capture_output=True, text=True, env=env, timeout=300,
    )  # fmt: skip
    assert strict.returncode == 1 and "--solver native: the compiled solver is unavailable" in (
        strict.stderr
    )
    assert "Traceback" not in strict.stderr


def test_layouts_that_do_not_fit_the_shape_get_one_line_errors(tmp_path: Path, capsys) -> None:
    """Under auto a square or an unknown shape; a cross not of whole faces; a layout the shape
    contradicts: each file an error naming it, exit 1, the others fitted."""
    shapes = {
        "latlong.exr": (16, 32), "square.exr": (16, 16), "odd.exr": (16, 40),
        "cross.exr": (32, 24), "bad_cross.exr": (33, 24),
    }  # fmt: skip
    for name, (h, w) in shapes.items():
        write_exr(tmp_path / name, np.ones((h, w, 3), np.float32))
    files = [str(tmp_path / name) for name in shapes]
    expected = {
        "auto": {"square.exr": "--projection angular or --projection mirrorball",
                 "odd.exr": "not a shape that tells its projection",
                 "bad_cross.exr": "not a shape that tells its projection"},
        "cross-vertical": {"latlong.exr": "3 x 4 square faces", "square.exr": "3 x 4 square faces",
                           "odd.exr": "3 x 4 square faces", "bad_cross.exr": "3 x 4 square faces"},
    }  # fmt: skip
    for projection, errors in expected.items():
        out = tmp_path / f"{projection}.jsonl"
        argv = ["fit", *files, "--lights", "1", "--readers", "1", "--projection", projection]
        assert main([*argv, "--out", str(out)]) == 1
        assert "Traceback" not in capsys.readouterr().err
        by_name = {Path(r["file"]).name: r for r in records_of(out.read_text())}
        assert list(by_name) == list(shapes)
        for name, record in by_name.items():
            if name in errors:
                error = record["error"]
                assert record["file"] in error and errors[name] in error, error
                assert "\n" not in error
            else:
                assert "error" not in record
                layout = "latlong" if name == "latlong.exr" else "cross-vertical"
                assert record["projection"] == layout


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--lights", "auto"], "--lights auto needs --max-error"),
        (["--lights", "auto", "--max-error", "0"], "--max-error must be in (0, 1)"),
        (["--lights", "auto", "--max-error", "1.5"], "--max-error must be in (0, 1)"),
        (["--lights", "auto", "--max-error", "0.1", "--max-lights", "0"], "--max-lights must"),
        (["--lights", "auto", "--max-error", "0.1", "--max-lights", "33"], "--max-lights must"),
        (["--lights", "4", "--max-error", "0.1"], "go with --lights auto"),
        (["--max-lights", "8"], "go with --lights auto"),
        (["--lights", "33"], "--lights must be a whole number from 1 to 32 or auto"),
    ],
)
def test_bad_light_counts_are_one_line_usage_errors(args: list[str], message: str, capsys) -> None:
    assert main(["fit", str(SAMPLE_FILES[0]), *args]) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1 and "Traceback" not in err


def test_lights_auto_writes_the_count_and_its_curve(tmp_path: Path, capsys) -> None:
    """A uniform panorama needs no light; a bright spot on it one; each record carries the
    curve it was chosen by, ending at its own dense error."""
    uniform = np.full((64, 128, 3), 0.5, np.float32)
    spot = uniform.copy()
    spot[20:23, 40:43] = 400.0
    write_exr(tmp_path / "uniform.exr", uniform)
    write_exr(tmp_path / "spot.exr", spot)
    out = tmp_path / "auto.jsonl"
    argv = ["fit", str(tmp_path), "--lights", "auto", "--max-error", "0.01", "--readers", "1"]
    assert main([*argv, "--out", str(out)]) == 0, capsys.readouterr().err
    by_name = {Path(r["file"]).name: r for r in records_of(out.read_text())}
    for name, n_lights in (("uniform.exr", 0), ("spot.exr", 1)):
        record = by_name[name]
        assert set(record) == RECORD_FIELDS | {"max_error", "met", "error_by_lights"}
        assert record["options"] == {
            "lights": "auto", "max_error": 0.01, "max_lights": 16, "ka": 1.0,
            "probe_faces": 1280, "projection": "auto", "residual": False,
        }  # fmt: skip
        assert len(record["lights"]) == record["lights_requested"] == n_lights
        assert record["met"] and record["max_error"] == 0.01
        assert len(record["error_by_lights"]) == n_lights + 1
        assert record["error_by_lights"][-1] == record["rel_rmse_dense"] <= 0.01


def test_an_ambient_only_record_is_fitted_and_not_exported(tmp_path: Path, capsys) -> None:
    """--lights auto may choose no light: the engines' formats hold lights, so that record is
    written to --out, left out of --export with a note, and the run goes on."""
    write_exr(tmp_path / "uniform.exr", np.full((32, 64, 3), 0.5, np.float32))
    spot = np.full((32, 64, 3), 0.5, np.float32)
    spot[10:12, 20:22] = 2000.0
    write_exr(tmp_path / "spot.exr", spot)
    out, glb = tmp_path / "auto.jsonl", tmp_path / "glb"
    files = [str(tmp_path / "uniform.exr"), str(tmp_path / "spot.exr")]
    argv = ["fit", *files, "--lights", "auto", "--max-error", "0.01", "--readers", "1",
            "--export", "glb", "--export-dir", str(glb)]  # fmt: skip
    assert main([*argv, "--out", str(out)]) == 0
    err = capsys.readouterr().err
    assert "not exported" in err and "holds no lights" in err and "2 fitted" in err
    assert [len(r["lights"]) for r in records_of(out.read_text())] == [0, 1]
    assert [p.name for p in glb.iterdir()] == ["spot.glb"]
