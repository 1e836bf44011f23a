"""One exit rule for the whole command line, and the records ``--from`` chooses.

0 done, 1 a file that failed, 2 a bad argument or option value, 130 an interrupt; each failure
one line ``lightfit <command>: error: ...`` on standard error, never a traceback, and nothing
written. ``--from`` matches a record to the panorama by the file it names, resolved.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import OpenEXR
import pytest
import torch
from PIL import Image
from synthetic import SAMPLES

from lightfit_torch.cli import main
from lightfit_torch.io import read_panorama
from lightfit_torch.io.layouts import to_latlong
from lightfit_torch.records import dumps, fit_record, light_set_from_record
from lightfit_torch.render import (
    create_headless_context,
    default_exposure,
    render_probe,
    to_display,
)

CITY = SAMPLES / "city.exr"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
EXR_MAGIC = b"\x76\x2f\x31\x01"


def one_line_error(capsys: pytest.CaptureFixture[str], command: str) -> str:
    """The single line of standard error, checked to be ``lightfit <command>: error: ...``."""
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    assert lines[0].startswith(f"lightfit {command}: error: "), err
    return lines[0]


def write_record(out: Path, file: str, azimuth_x: float = 1.0, **extra) -> Path:
    """A JSON-lines file of one record of panorama ``file``: one light towards +X (or -X)."""
    record = fit_record(
        file, 1024, 512, 1.0, torch.tensor([0.2, 0.2, 0.2]),
        torch.tensor([[azimuth_x, 0.0, 0.0]]), torch.tensor([[1.0, 0.9, 0.8]]),
        0.05, 0.06, 5, True,
    )  # fmt: skip
    record.update(extra)
    out.write_text(dumps(record) + "\n")
    return out


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["preview", "{city}", "--size", "0x0", "--out", "{tmp}/a.png"], "--size"),
        (["preview", "{city}", "--size", "12x", "--out", "{tmp}/a.png"], "--size"),
        (["preview", "{city}", "--fov", "0", "--out", "{tmp}/a.png"], "--fov"),
        (["preview", "{city}", "--pitch", "91", "--out", "{tmp}/a.png"], "--pitch"),
        (["preview", "{city}", "--specular", "-1", "--out", "{tmp}/a.png"], "--specular"),
        (["preview", "{city}", "--lights", "0", "--out", "{tmp}/a.png"], "--lights"),
        (["preview", "{city}", "--lights", "99", "--out", "{tmp}/a.png"], "--lights"),
        (["preview", "{city}", "--index", "0", "--out", "{tmp}/a.png"], "--index goes with"),
        (["preview", "{city}", "--out", "{tmp}/a.unknown"], "--out"),
        (["view", "{city}", "--fov", "0"], "--fov"),
        (["view", "{city}", "--size", "0x0"], "--size"),
        (["compare", "{city}", "--lights", "0,2", "--out", "{tmp}/s.png"], "--lights"),
        (["compare", "{city}", "--lights", "1,x", "--out", "{tmp}/s.png"], "--lights"),
        (["compare", "{city}", "--lights", "99", "--out", "{tmp}/s.png"], "--lights"),
        (["compare", "{city}", "--probe-size", "10", "--out", "{tmp}/s.png"], "--probe-size"),
        (["render-probe", "{records}", "--size", "0", "--out", "{tmp}/p.exr"], "--size"),
        (["render-probe", "{records}", "--index", "5", "--out", "{tmp}/p.exr"], "--index 5"),
        (["render-probe", "{records}", "--out", "{tmp}/p.jpg"], "--out"),
        (["render-probe", "{records}", "--out", "{tmp}/p"], "--out"),
        (["export", "{records}", "--format", "fbx", "--out", "{tmp}/scene"], "fbx"),
        (["export", "{records}", "--format", "gltf", "--index", "3", "--out", "{tmp}/x"], "3"),
        (["export-onnx", "--ka", "-1", "--out", "{tmp}/models"], "--ka"),
    ],
)
def test_bad_option_values_exit_2_in_one_line_before_any_work(
    tmp_path: Path, capsys, argv: list[str], message: str
) -> None:
    records = write_record(tmp_path / "ok.jsonl", str(CITY))
    argv = [a.format(city=CITY, tmp=tmp_path, records=records) for a in argv]
    assert main(argv) == 2
    assert message in one_line_error(capsys, argv[0])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ok.jsonl"]  # nothing written


def test_argparse_errors_are_2_too(capsys) -> None:
    with pytest.raises(SystemExit) as exit_info:
        main(["export-onnx", "--lights", "0"])
    assert exit_info.value.code == 2


def test_an_os_error_that_reaches_main_is_one_line_naming_the_file(monkeypatch, capsys) -> None:
    import lightfit_torch.cli.export as export_command

    def refuse(args):
        raise PermissionError(13, "Permission denied", "/srv/scene/city.gltf")

    monkeypatch.setattr(export_command, "run", refuse)
    assert main(["export", "x.jsonl", "--format", "gltf", "--out", "scene"]) == 1
    line = one_line_error(capsys, "export")
    assert "/srv/scene/city.gltf" in line and "Permission denied" in line


def test_an_interrupt_exits_130(monkeypatch, capsys) -> None:
    import lightfit_torch.cli.export as export_command

    def interrupted(args):
        raise KeyboardInterrupt

    monkeypatch.setattr(export_command, "run", interrupted)
    assert main(["export", "x.jsonl", "--format", "gltf", "--out", "scene"]) == 130
    assert capsys.readouterr().err.strip() == "lightfit export: interrupted"


def test_export_onnx_into_an_unwritable_folder_says_so_before_the_work(
    tmp_path: Path, capsys, monkeypatch
) -> None:
    import lightfit_torch.onnx.check as check

    def no_work(*args, **kwargs):
        raise AssertionError("exported before checking --out")

    monkeypatch.setattr(check, "export_refine", no_work)
    (tmp_path / "a-file").write_text("")
    out = tmp_path / "a-file" / "models"  # under a file: no one can write there, root neither
    assert main(["export-onnx", "--out", str(out)]) == 1
    line = one_line_error(capsys, "export-onnx")
    assert str(out) in line and "cannot write" in line
    if os.geteuid() != 0:  # root writes into read-only folders
        locked = tmp_path / "locked"
        locked.mkdir(mode=0o555)
        assert main(["export-onnx", "--out", str(locked)]) == 1
        assert "Permission denied" in one_line_error(capsys, "export-onnx")
        assert list(locked.iterdir()) == []


def other_city(tmp_path: Path) -> Path:
    """Another panorama named city.exr, in another folder (the sunset sample)."""
    folder = tmp_path / "other"
    folder.mkdir()
    shutil.copy(SAMPLES / "sunset.exr", folder / "city.exr")
    return folder / "city.exr"


def test_from_refuses_the_record_of_another_panorama_of_the_same_name(
    tmp_path: Path, capsys, monkeypatch
) -> None:
    other = other_city(tmp_path)
    monkeypatch.chdir(tmp_path)
    records = write_record(tmp_path / "ok.jsonl", "other/city.exr")
    argv = ["preview", str(CITY), "--from", str(records), "--size", "32x16"]
    assert main([*argv, "--out", str(tmp_path / "a.png")]) == 2
    line = one_line_error(capsys, "preview")
    assert str(CITY) in line and "other/city.exr" in line and "--index" in line
    assert not (tmp_path / "a.png").exists()
    assert main(["compare", str(CITY), "--from", str(records), "--out", "s.png"]) == 2
    one_line_error(capsys, "compare")
    # The other city.exr is the record's: used, and named by file and line.
    assert main(["preview", str(other), "--from", str(records), "--size", "32x16",
                 "--out", "a.png"]) == 0  # fmt: skip
    out = capsys.readouterr().out
    assert f"{records} line 1" in out and "other/city.exr" in out


@pytest.mark.parametrize("where", ["path", "records-folder", "cwd"])
def test_from_resolves_the_record_s_file(tmp_path: Path, capsys, monkeypatch, where) -> None:
    """The record's ``path`` where it has one, else its ``file`` from the records file's
    folder or from the current directory; the panorama given by any name of the same file."""
    other = other_city(tmp_path)
    (tmp_path / "records").mkdir()
    records = tmp_path / "records" / "lights.jsonl"
    first = json.dumps({"file": "somewhere/else.exr", "error": "cannot read"})
    if where == "path":
        write_record(records, "city.exr", path=str(other.resolve()))
        monkeypatch.chdir(tmp_path / "records")
    elif where == "records-folder":
        write_record(records, "../other/city.exr")
        monkeypatch.chdir(tmp_path / "other")
    else:
        write_record(records, "other/city.exr")
        monkeypatch.chdir(tmp_path)
    records.write_text(first + "\n\n" + records.read_text())  # the record is on line 3
    argv = ["preview", os.path.relpath(other), "--from", str(records), "--size", "32x16"]
    assert main([*argv, "--out", str(tmp_path / "a.png")]) == 0, capsys.readouterr().err
    assert f"{records} line 3 (record 1" in capsys.readouterr().out
    assert main([*argv, "--index", "1", "--out", str(tmp_path / "b.png")]) == 0
    assert (tmp_path / "a.png").read_bytes() == (tmp_path / "b.png").read_bytes()


def test_from_takes_the_last_fitted_record_of_the_panorama(tmp_path: Path, capsys) -> None:
    records = tmp_path / "lights.jsonl"
    write_record(tmp_path / "a.jsonl", str(CITY), azimuth_x=1.0)
    write_record(tmp_path / "b.jsonl", str(CITY), azimuth_x=-1.0)
    error = json.dumps({"file": str(CITY), "error": "an older failure"})
    records.write_text(
        (tmp_path / "a.jsonl").read_text() + (tmp_path / "b.jsonl").read_text() + error + "\n"
    )
    argv = ["preview", str(CITY), "--from", str(records), "--size", "32x16"]
    assert main([*argv, "--out", str(tmp_path / "last.png")]) == 0
    assert "line 2 (record 1" in capsys.readouterr().out
    assert main([*argv, "--index", "1", "--out", str(tmp_path / "one.png")]) == 0
    assert (tmp_path / "last.png").read_bytes() == (tmp_path / "one.png").read_bytes()


@pytest.fixture(scope="module")
def ctx():
    context = create_headless_context()
    yield context
    context.release()


def test_render_probe_writes_png_or_exr_by_the_suffix(ctx, tmp_path: Path, capsys) -> None:
    records = write_record(tmp_path / "ok.jsonl", str(CITY))
    png, exr = tmp_path / "probe.png", tmp_path / "probe.exr"
    assert main(["render-probe", str(records), "--size", "48", "--out", str(exr)]) == 0
    assert main(["render-probe", str(records), "--size", "48", "--out", str(png)]) == 0
    out = capsys.readouterr().out
    assert f"{records} line 1" in out
    assert exr.read_bytes()[:4] == EXR_MAGIC and png.read_bytes()[:8] == PNG_MAGIC
    with OpenEXR.File(str(exr)) as file:
        linear = torch.from_numpy(np.asarray(file.channels()["RGBA"].pixels))
    # The PNG: the display encoding of the same render, at the exposure preview would use.
    lights = light_set_from_record(json.loads(records.read_text()))
    panorama = read_panorama(str(CITY))
    exposure = default_exposure(to_latlong(panorama.pixels, panorama.projection), lights)
    expected = to_display(render_probe(ctx, lights, 48)[..., :3], exposure).numpy()
    image = Image.open(png)
    assert image.mode == "RGBA" and image.size == (48, 48)
    pixels = np.asarray(image)
    inside = linear[..., 3].numpy() > 0.5
    assert np.abs(pixels[..., :3].astype(int) - expected.astype(int)).max() <= 1
    assert (pixels[..., 3][inside] == 255).all() and (pixels[..., 3][~inside] == 0).all()
    assert f"exposure {exposure:+.2f} EV" in out


def test_render_probe_png_of_a_record_whose_panorama_is_gone(ctx, tmp_path: Path, capsys) -> None:
    """The probe's brightest point at white, said in the closing line; --exposure sets it."""
    records = write_record(tmp_path / "ok.jsonl", str(tmp_path / "gone.exr"))
    argv = ["render-probe", str(records), "--size", "32"]
    assert main([*argv, "--out", str(tmp_path / "a.png")]) == 0
    assert "panorama not found" in capsys.readouterr().out
    assert np.asarray(Image.open(tmp_path / "a.png"))[..., :3].max() == 255
    assert main([*argv, "--exposure", "-8", "--out", str(tmp_path / "dark.png")]) == 0
    assert np.asarray(Image.open(tmp_path / "dark.png"))[..., :3].max() < 40


def test_render_probe_picks_the_record_of_a_panorama(ctx, tmp_path: Path, capsys) -> None:
    records = tmp_path / "lights.jsonl"
    write_record(tmp_path / "a.jsonl", str(SAMPLES / "studio.exr"))
    write_record(tmp_path / "b.jsonl", str(CITY))
    records.write_text((tmp_path / "a.jsonl").read_text() + (tmp_path / "b.jsonl").read_text())
    argv = ["render-probe", str(records), "--panorama", str(CITY), "--size", "32"]
    assert main([*argv, "--out", str(tmp_path / "p.exr")]) == 0
    assert "line 2 (record 1, of" in capsys.readouterr().out
    argv = ["render-probe", str(records), "--panorama", str(SAMPLES / "forest.exr")]
    assert main([*argv, "--out", str(tmp_path / "q.exr")]) == 2
    one_line_error(capsys, "render-probe")
