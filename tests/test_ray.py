"""``lightfit fit --engine ray``: the records of the local engine, on a local Ray of two CPUs."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import crashing_reader
import numpy as np
import pytest
import torch
from synthetic import SAMPLE_FILES

from lightfit_torch.batch.pipeline import FitOptions, find_work
from lightfit_torch.batch.ray import _threads_per_actor, fit_entries_on_ray
from lightfit_torch.cli import main
from lightfit_torch.io import write_exr


@pytest.fixture(scope="module")
def ray_address() -> Iterator[str]:
    """A local Ray of two CPUs for the module; its address."""
    ray = pytest.importorskip("ray")
    from ray import cloudpickle

    cloudpickle.register_pickle_by_value(crashing_reader)  # the workers cannot import tests/
    context = ray.init(
        num_cpus=2, include_dashboard=False, log_to_driver=False, logging_level="WARNING"
    )
    yield context.address_info["address"]
    ray.shutdown()


def _library(folder: Path, samples: list[Path]) -> list[Path]:
    folder.mkdir(exist_ok=True)
    for sample in samples:
        shutil.copy(sample, folder / sample.name)
    (folder / "broken.exr").write_bytes(b"not an exr")
    return sorted(folder.iterdir())


def _records(path: Path) -> dict[str, dict]:
    records = [json.loads(line) for line in path.read_text().splitlines()]
    names = [record["file"] for record in records]
    assert len(names) == len(set(names)), "a file has two records"
    return {record["file"]: record for record in records}


def _same_record(a: dict, b: dict) -> None:
    assert set(a) == set(b)
    if "error" in a:
        assert a == b
        return
    for field in ("width", "height", "lights_requested", "ka"):
        assert a[field] == b[field]
    np.testing.assert_allclose(a["ambient"], b["ambient"], rtol=1e-4, atol=1e-7)
    for light_a, light_b in zip(a["lights"], b["lights"], strict=True):
        np.testing.assert_allclose(light_a["rgb"], light_b["rgb"], rtol=1e-4, atol=1e-7)
        np.testing.assert_allclose(light_a["direction"], light_b["direction"], atol=1e-4)
    np.testing.assert_allclose(a["rel_rmse"], b["rel_rmse"], rtol=1e-3)
    np.testing.assert_allclose(a["rel_rmse_dense"], b["rel_rmse_dense"], rtol=1e-3)


def test_ray_and_local_engines_give_the_same_records(
    ray_address: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    folder = tmp_path / "library"
    _library(folder, SAMPLE_FILES[:4])
    inputs = [str(folder), str(tmp_path / "missing.exr")]
    local, on_ray = tmp_path / "local.jsonl", tmp_path / "ray.jsonl"
    common = ["--lights", "2", "--batch-size", "3", "--no-progress"]
    # One torch thread, as in each of the two actors: another thread count moves the lights of
    # a flat minimum by a few 1e-4 (float32 sums in another order), whatever the engine.
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        assert main(["fit", *inputs, *common, "--readers", "1", "--out", str(local)]) == 1
    finally:
        torch.set_num_threads(threads)
    capsys.readouterr()
    assert main(["fit", *inputs, *common, "--engine", "ray", "--out", str(on_ray)]) == 1
    stderr = capsys.readouterr().err
    assert "4 fitted, 2 failed" in stderr and "Traceback" not in stderr

    expected, got = _records(local), _records(on_ray)
    assert set(got) == set(expected) and len(got) == 6
    for name in (str(folder / "broken.exr"), str(tmp_path / "missing.exr")):
        assert "error" in got[name]
    for name, record in expected.items():
        _same_record(got[name], record)


def test_resume_on_ray_fits_only_the_files_without_a_record(
    ray_address: str, tmp_path: Path
) -> None:
    folder = tmp_path / "library"
    _library(folder, SAMPLE_FILES[:2])
    out = tmp_path / "lights.jsonl"
    common = ["fit", str(folder), "--lights", "2", "--engine", "ray", "--out", str(out)]
    assert main(common) == 1  # broken.exr
    before = out.read_text().splitlines()
    assert len(before) == 3

    for sample in SAMPLE_FILES[2:4]:
        shutil.copy(sample, folder / sample.name)
    write_exr(folder / "broken.exr", np.ones((16, 32, 3), np.float32))  # readable now
    # A process of its own, joining the running Ray by its address as on a cluster.
    command = [sys.executable, "-m", "lightfit_torch", *common, "--ray-address", ray_address]
    result = subprocess.run(
        [*command, "--resume", "--retry-errors"], capture_output=True, text=True, timeout=300
    )
    assert result.returncode == 0, result.stderr
    assert "3 fitted, 0 failed, 2 already done" in result.stderr
    after = out.read_text().splitlines()
    fitted_before = [line for line in before if '"error"' not in line]
    assert after[:2] == fitted_before  # the records kept are untouched, the others appended
    records = _records(out)
    assert len(records) == 5 and not any("error" in record for record in records.values())


def test_a_worker_that_dies_costs_only_its_file(ray_address: str, tmp_path: Path) -> None:
    names = ["a.exr", "b.exr", "c_hostile.exr", "d.exr", "e.exr"]
    rng = np.random.default_rng(0)
    for name in names:
        write_exr(tmp_path / name, rng.uniform(0.1, 1.0, (16, 32, 3)).astype(np.float32))
    entries = find_work([str(tmp_path)])
    options = FitOptions(n_lights=1, probe_faces=80)
    records = list(fit_entries_on_ray(entries, options, work=crashing_reader.prepare_or_die))
    by_name = {Path(record["file"]).name: record for record in records}
    assert len(records) == len(names) and set(by_name) == set(names)
    assert "died" in by_name["c_hostile.exr"]["error"]
    assert [name for name in names if "error" in by_name[name]] == ["c_hostile.exr"], by_name


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--workers", "2"], "--engine ray"),
        (["--ray-address", "auto"], "--engine ray"),
        (["--engine", "ray", "--workers", "0"], "--workers must be >= 1"),
        (["--engine", "ray", "--readers", "2"], "--readers"),
    ],
)
def test_engine_options_that_do_not_fit_together_exit_2(
    args: list[str], message: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["fit", str(tmp_path), "--out", str(tmp_path / "out.jsonl"), *args]) == 2
    stderr = capsys.readouterr().err
    assert message in stderr and len(stderr.strip().splitlines()) == 1
    assert not (tmp_path / "out.jsonl").exists()


def test_without_ray_the_engine_says_how_to_install_it(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray now fails as if not installed
    assert main(["fit", str(tmp_path), "--engine", "ray"]) == 2
    stderr = capsys.readouterr().err
    assert "pip install 'lightfit-torch[ray]'" in stderr and len(stderr.strip().splitlines()) == 1


def test_actors_share_the_cpus_of_each_node() -> None:
    assert _threads_per_actor([2], 2) == 1
    assert _threads_per_actor([16], 4) == 4
    assert _threads_per_actor([8, 8], 2) == 8
    assert _threads_per_actor([8, 8], 3) == 4  # 5 CPUs each would fit only one per node
    assert _threads_per_actor([8, 4], 12) == 1


def test_a_worker_without_the_compiled_solver_says_so(monkeypatch) -> None:
    from lightfit_torch import native
    from lightfit_torch.batch import ray as ray_engine
    from lightfit_torch.batch.pipeline import prepare

    monkeypatch.setattr(native, "available", lambda: False)
    monkeypatch.setattr(native, "unavailable_reason", lambda: "no C compiler ('cc' not found)")
    fitter = ray_engine._Fitter(FitOptions(n_lights=1), torch.get_num_threads(), prepare)
    out = fitter({"path": np.array([str(SAMPLE_FILES[0])], dtype=object)})
    assert json.loads(out["record"][0])["lights"]
    assert out["notice"][0] == (
        "compiled solver unavailable on a Ray worker (no C compiler ('cc' not found)); "
        "it fits with the torch backend"
    )


def test_ray_prints_no_log_line_on_the_console(ray_address: str, tmp_path: Path, capfd) -> None:
    """Ray's C++ logger echoes an error-level line (``core_worker.cc ... max_restarts``) to the
    driver's standard error as the fitting actors start: lightfit's own lines alone remain."""
    write_exr(tmp_path / "tiny.exr", np.full((16, 32, 3), 0.5, np.float32))
    argv = ["fit", str(tmp_path / "tiny.exr"), "--lights", "1", "--probe-faces", "80"]
    capfd.readouterr()
    assert main([*argv, "--engine", "ray", "--no-progress", "--out", str(tmp_path / "o")]) == 0
    err = capfd.readouterr().err
    ray_line = re.compile(r"^\[\d{4}-\d\d-\d\d [\d:,]+ [DIWEF] \d+ \d+\]", re.MULTILINE)
    assert ray_line.search(err) is None, err
    assert [line.split(":")[0] for line in err.strip().splitlines()] == ["lightfit fit"], err
