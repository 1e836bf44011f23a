import math
import os
import signal
import time
from functools import partial
from pathlib import Path

import numpy as np
import pytest
import torch
from crashing_reader import prepare_briskly, prepare_or_die, prepare_slowly
from processes import descendants, running
from synthetic import STORED_LAYOUTS, latlong_of, reproject, two_lamp_scene

from lightfit_torch.batch import pipeline
from lightfit_torch.batch.pipeline import (
    FitOptions,
    Prepared,
    fit_or_explain,
    prepare,
    prepared_in_order,
)
from lightfit_torch.dense import DENSE_POINTS, dense_normals, dense_rel_rmse
from lightfit_torch.frames import probe_normals
from lightfit_torch.ibl import probe_radiance_exact
from lightfit_torch.io import Panorama, write_exr
from lightfit_torch.io.layouts import direction_to_image_uv


def _files(folder: Path, names: list[str]) -> list[str]:
    rng = np.random.default_rng(0)
    paths = []
    for name in names:
        paths.append(str(folder / name))
        write_exr(paths[-1], rng.uniform(0.1, 1.0, (16, 32, 3)).astype(np.float32))
    return paths


def test_reader_processes_keep_input_order_and_match_in_process(tmp_path: Path) -> None:
    paths = _files(tmp_path, [f"p{i}.exr" for i in range(9)])
    got = list(prepared_in_order(paths, 80, workers=2, window=3))
    assert [p.path for p in got] == paths
    for item, path in zip(got, paths, strict=True):
        alone = prepare(path, 80)
        torch.testing.assert_close(item.targets, alone.targets)
        torch.testing.assert_close(item.dense_targets, alone.dense_targets)
        assert item.dense_targets.shape == (DENSE_POINTS, 3)
        assert item.targets.shape == (80, 3) and (item.width, item.height) == (32, 16)


def test_a_reader_that_dies_costs_only_its_file(tmp_path: Path) -> None:
    names = ["a.exr", "b.exr", "c_hostile.exr", "d.exr", "e.exr", "f.exr", "g.exr"]
    paths = _files(tmp_path, names)
    got = list(prepared_in_order(paths, 20, workers=2, window=4, work=prepare_or_die))
    assert [item.path if isinstance(item, Prepared) else item["file"] for item in got] == paths
    hostile = got[2]
    assert isinstance(hostile, dict) and "died" in hostile["error"] and paths[2] in hostile["error"]
    assert all(isinstance(item, Prepared) for i, item in enumerate(got) if i != 2)


def test_a_pool_that_breaks_between_reads_loses_no_file(tmp_path: Path) -> None:
    """The reader dies while the consumer holds the first result: the next submission meets a
    broken pool, and its file must still be read (it was once dropped)."""
    paths = _files(tmp_path, ["a.exr", "b_hostile.exr", "c.exr", "d.exr", "e.exr"])
    reads = prepared_in_order(paths, 20, workers=2, window=2, work=prepare_or_die)
    got = [next(reads)]
    time.sleep(2.0)  # long enough for the pool to notice its dead reader
    got += list(reads)
    assert [item.path if isinstance(item, Prepared) else item["file"] for item in got] == paths
    assert isinstance(got[1], dict) and "died" in got[1]["error"]
    assert all(isinstance(item, Prepared) for i, item in enumerate(got) if i != 1)


def test_the_fit_takes_the_cores_its_readers_leave(tmp_path: Path, monkeypatch) -> None:
    """While every reader is still at work the fit runs on one thread (more would only spin
    while the readers hold the cores); once the readers wait for the fit, on all of them; and
    torch's thread count is as it was after the run."""
    paths = _files(tmp_path, [f"p{i}.exr" for i in range(8)])
    seen: list[int] = []
    real = pipeline.fit_or_explain

    def counted(prepared, options, normals, pause=0.0):
        seen.append(torch.get_num_threads())
        time.sleep(pause)
        return real(prepared, options, normals)

    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        options = FitOptions(n_lights=1, probe_faces=80, readers=2, batch_size=64)
        monkeypatch.setattr(pipeline, "fit_or_explain", counted)
        monkeypatch.setattr(pipeline, "reader_for", lambda options: prepare_slowly)
        assert len(list(pipeline.fit_files(paths, options))) == len(paths)
        assert seen[0] == 1 and torch.get_num_threads() == 2  # both readers were reading
        # Fast readers, a slow fit: after the first group the readers have the window read.
        seen.clear()
        monkeypatch.setattr(pipeline, "fit_or_explain", partial(counted, pause=1.0))
        monkeypatch.setattr(pipeline, "reader_for", lambda options: prepare)
        assert len(list(pipeline.fit_files(paths, options))) == len(paths)
        assert seen[-1] == 2 and torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)


def test_files_read_while_a_group_waits_are_fitted_with_it(tmp_path: Path, monkeypatch) -> None:
    """Readers slower than the fit: a group waits up to GATHER_SECONDS after its first file
    for more, rather than fitting each file or two as it comes (24 files at 40 a second:
    two or three groups, where one per pair of files was the rule before)."""
    paths = _files(tmp_path, [f"p{i}.exr" for i in range(24)])
    sizes: list[int] = []
    monkeypatch.setattr(pipeline, "GATHER_SECONDS", 1.0)
    groups = pipeline.prepared_groups(paths, 80, 2, 64, 64, prepare_briskly)
    got = [item for group in groups if not sizes.append(len(group)) for item in group]
    assert [item.path for item in got] == paths
    assert len(sizes) <= 4, sizes
    assert all(isinstance(group, pipeline.Group) for group in pipeline.prepared_groups(
        paths[:4], 80, 2, 64, 2, prepare_briskly
    ))  # fmt: skip


def test_a_failing_fit_costs_only_its_culprit(monkeypatch) -> None:
    """The batch is split until the failing panorama is alone; an unexpected exception is
    raised locally, but on Ray (``any_fault``) it becomes the culprit's record, named."""
    normals = probe_normals(320)
    g = torch.Generator().manual_seed(0)
    targets = torch.rand(4, 320, 3, generator=g)
    dense = torch.rand(4, DENSE_POINTS, 3, generator=g)
    prepared = [Prepared(f"p{i}.exr", 64, 32, targets[i], dense[i], []) for i in range(4)]
    real = pipeline.fit_prepared

    def fit_or_fail(batch, options, normals):
        if any(p.path == "p2.exr" for p in batch):
            raise ValueError("hostile")
        return real(batch, options, normals)

    monkeypatch.setattr(pipeline, "fit_prepared", fit_or_fail)
    options = FitOptions(n_lights=2)
    with pytest.raises(ValueError):
        fit_or_explain(prepared, options, normals)
    records = fit_or_explain(prepared, options, normals, any_fault=True)
    assert [r["file"] for r in records] == ["p0.exr", "p1.exr", "p2.exr", "p3.exr"]
    assert records[2]["error"] == "p2.exr: the fit failed on this panorama (ValueError: hostile)"
    assert all("error" not in r for i, r in enumerate(records) if i != 2)


LAYOUT_SHAPES = {"latlong": (64, 128), **STORED_LAYOUTS}  # latlong too


def test_a_uniform_image_in_every_layout_fits_to_ambient_and_no_light() -> None:
    panoramas = []
    for projection, (h, w) in LAYOUT_SHAPES.items():
        pixels = torch.full((h, w, 3), 1.5)
        if projection not in ("latlong", "strip"):
            pixels[:3, :3] = 1e4  # outside the disc, an empty cell: no direction, ignored
        panoramas.append(Panorama(projection, pixels, projection=projection))
    records = pipeline.fit_panoramas(panoramas, FitOptions(n_lights=2))
    for record in records:
        assert record["projection"] == record["file"]
        # Up to the probe step's terminator cells (a few 1e-4, as for latlong).
        np.testing.assert_allclose(record["ambient"], 1.5, rtol=2e-3)
        assert max(max(light["rgb"]) for light in record["lights"]) < 3e-3


def test_a_reprojected_panorama_gives_the_same_lights() -> None:
    latlong = latlong_of(two_lamp_scene, 64)
    panoramas = [
        Panorama(projection, reproject(latlong, projection, h, w), projection=projection)
        for projection, (h, w) in LAYOUT_SHAPES.items()
        if projection != "latlong"
    ]
    records = pipeline.fit_panoramas(
        [Panorama("latlong", latlong), *panoramas], FitOptions(n_lights=2)
    )
    reference = records[0]
    for record in records[1:]:
        for light, expected in zip(record["lights"], reference["lights"], strict=True):
            cosine = float(np.dot(light["direction"], expected["direction"]))
            assert math.degrees(math.acos(min(cosine, 1.0))) < 0.5, record["file"]
            np.testing.assert_allclose(light["rgb"], expected["rgb"], rtol=0.02)
            uv = direction_to_image_uv(record["projection"], torch.tensor(light["direction"]))
            np.testing.assert_allclose(light["uv"], uv.numpy(), atol=1e-9)
        np.testing.assert_allclose(record["ambient"], reference["ambient"], rtol=0.02)


def test_the_dense_error_of_a_record_is_that_of_its_lights_against_the_exact_ibl(
    tmp_path: Path,
) -> None:
    """Read from a file (the streamed moments) or from pixels, the record's rel_rmse_dense is
    the dense error of its lights against the pixel-level IBL at the dense normals, up to the
    probe step's accuracy; and on the paper's probe of 320 points it is not the error on the
    fitted points (on the default 1280 the two agree to 1e-4 at one light)."""
    latlong = latlong_of(two_lamp_scene, 64)
    path = str(tmp_path / "lamps.exr")
    write_exr(path, latlong.numpy())
    options = FitOptions(n_lights=1, readers=1, probe_faces=320)
    (from_file,) = pipeline.fit_files([path], options)
    (from_pixels,) = pipeline.fit_panoramas([Panorama(path, latlong)], options)
    truth = probe_radiance_exact(latlong[None].double(), dense_normals(torch.float64))
    for record in (from_file, from_pixels):
        lights = (
            torch.tensor([record["ambient"]], dtype=torch.float64),
            torch.tensor([[light["direction"] for light in record["lights"]]], dtype=torch.float64),
            torch.tensor([[light["rgb"] for light in record["lights"]]], dtype=torch.float64),
        )
        exact = float(dense_rel_rmse(truth, *lights))
        assert record["rel_rmse_dense"] == pytest.approx(exact, rel=2e-3)
        assert record["rel_rmse_dense"] != pytest.approx(record["rel_rmse"], rel=1e-3)


def test_a_black_panorama_is_fitted_with_a_warning_that_says_so() -> None:
    """All zero, or all negative (clamped to zero): no light to fit, and the record says so."""
    black = Panorama("black.exr", torch.zeros(16, 32, 3))
    grey = Panorama("grey.exr", torch.full((16, 32, 3), 0.5))
    records = pipeline.fit_panoramas([black, grey], FitOptions(n_lights=1, probe_faces=320))
    assert records[0]["warnings"] == [
        "the panorama is black (every pixel is zero): no light to fit"
    ]
    assert records[0]["ambient"] == [0.0, 0.0, 0.0] and records[0]["converged"]
    assert "warnings" not in records[1]


def test_records_come_as_their_files_are_read_not_with_the_batch(
    tmp_path: Path, monkeypatch
) -> None:
    """Read in this process, the first record is yielded once the first file is read, though
    the batch could hold all eight."""
    paths = _files(tmp_path, [f"p{i}.exr" for i in range(8)])
    reads = []
    real = pipeline.prepare

    def counted(path, probe_faces, projection):
        reads.append(path)
        return real(path, probe_faces, projection)

    monkeypatch.setattr(pipeline, "prepare", counted)
    options = FitOptions(n_lights=1, probe_faces=320, readers=1, batch_size=64)
    records = pipeline.fit_files(paths, options)
    first = next(records)
    assert first["file"] == paths[0] and len(reads) < len(paths)
    assert [first["file"], *(r["file"] for r in records)] == paths


def test_records_say_which_file_and_what_was_asked(tmp_path: Path) -> None:
    """``path``: the file however it was typed; ``options``: what was asked."""
    (path,) = _files(tmp_path, ["a.exr"])
    spelled = str(tmp_path / "sub" / ".." / "a.exr")
    (tmp_path / "sub").mkdir()
    options = FitOptions(n_lights=2, probe_faces=320, readers=1, ka=0.5)
    record, missing = pipeline.fit_files([spelled, str(tmp_path / "missing.exr")], options)
    assert record["file"] == spelled and record["path"] == os.path.realpath(path)
    assert record["options"] == {
        "lights": 2, "ka": 0.5, "probe_faces": 320, "projection": "auto", "residual": False
    }
    assert missing["options"] == record["options"] and "error" in missing
    assert pipeline.find_work([spelled, path], skip=[path]) == []


def test_reader_processes_ignore_ctrl_c(tmp_path: Path) -> None:
    """A reader that took SIGINT would die with a traceback: Ctrl-C is its owner's alone."""
    paths = _files(tmp_path, [f"p{i}.exr" for i in range(4)])
    reads = prepared_in_order(paths, 20, workers=2, window=4)
    assert next(reads).path == paths[0]
    processes = descendants(os.getpid())  # the forkserver and the readers
    for pid in processes:
        os.kill(pid, signal.SIGINT)
    time.sleep(1.0)
    assert all(running(pid) for pid in processes)
    assert [item.path for item in reads] == paths[1:]


