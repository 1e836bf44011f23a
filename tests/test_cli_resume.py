"""Runs that survive faults: SIGKILL at any moment, then --resume, equals an uninterrupted run."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from lightfit_torch.io import write_exr
from lightfit_torch.records import resume_output


def _library(folder: Path, count: int) -> list[Path]:
    rng = np.random.default_rng(0)
    files = []
    for i in range(count):
        image = rng.uniform(0.05, 0.3, (32, 64, 3)).astype(np.float32)
        y, x = rng.integers(4, 28), rng.integers(0, 62)
        image[y : y + 2, x : x + 2] = rng.uniform(50, 200)
        files.append(folder / f"pano_{i:03d}.exr")
        write_exr(files[-1], image)
    (folder / "broken.exr").write_bytes(b"not an exr")
    return files


def _command(folder: Path, out: Path, *extra: str) -> list[str]:
    return [sys.executable, "-m", "lightfit_torch", "fit", str(folder), "--lights", "2",
            "--batch-size", "2", "--out", str(out), *extra]  # fmt: skip


def _records(path: Path) -> dict[str, dict]:
    lines = path.read_text().splitlines()
    records = [json.loads(line) for line in lines]
    names = [r["file"] for r in records]
    assert len(names) == len(set(names)), "a file has two records"
    return {r["file"]: r for r in records}


def _same_lights(a: dict, b: dict) -> None:
    assert ("error" in a) == ("error" in b)
    if "error" in a:
        return
    np.testing.assert_allclose(a["ambient"], b["ambient"], rtol=1e-4, atol=1e-6)
    for la, lb in zip(a["lights"], b["lights"], strict=True):
        np.testing.assert_allclose(la["rgb"], lb["rgb"], rtol=1e-4, atol=1e-6)
        np.testing.assert_allclose(la["direction"], lb["direction"], atol=1e-5)


def _children(pid: int) -> list[int]:
    """Every process descended from ``pid`` (Linux /proc)."""
    parents: dict[int, int] = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            parents[int(entry.name)] = int(fields[1])
    found, frontier = [], [pid]
    while frontier:
        parent = frontier.pop()
        for child, its_parent in parents.items():
            if its_parent == parent:
                found.append(child)
                frontier.append(child)
    return found


def _running(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


@pytest.fixture(scope="module")
def library(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, dict]]:
    """A library large enough that the run cannot finish between a poll and the kill.

    The fit of a 64 x 32 file costs far less than its reading, so a small library finishes
    within one poll of the output: 300 files take over a second here.
    """
    folder = tmp_path_factory.mktemp("resume") / "library"
    folder.mkdir()
    files = _library(folder, 300)
    reference = folder.parent / "reference.jsonl"
    subprocess.run(_command(folder, reference), capture_output=True, timeout=300)
    expected = _records(reference)
    assert len(expected) == len(files) + 1
    return folder, expected


@pytest.mark.parametrize("kill_after_records", [1, 5, 100])
def test_sigkill_then_resume_gives_one_record_per_file(
    tmp_path: Path, library: tuple[Path, dict[str, dict]], kill_after_records: int
) -> None:
    folder, expected = library
    out = tmp_path / "lights.jsonl"
    process = subprocess.Popen(
        _command(folder, out), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
    )
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and process.poll() is None:
        if out.exists() and out.read_bytes().count(b"\n") >= kill_after_records:
            break
        time.sleep(0.01)
    readers = _children(process.pid)
    os.kill(process.pid, signal.SIGKILL)
    process.wait()
    # Its reader processes (and their forkserver) do not outlive it.
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and any(_running(pid) for pid in readers):
        time.sleep(0.1)
    assert not [pid for pid in readers if _running(pid)], "reader processes outlived the run"
    with out.open("ab") as stream:  # as if killed in the middle of writing a record
        stream.write(b'{"file": "torn')
    before = out.read_bytes().count(b"\n")
    assert before < len(expected), "the run finished before it could be killed"

    result = subprocess.run(
        _command(folder, out, "--resume"), capture_output=True, text=True, timeout=300
    )
    # broken.exr sorts first: its error record was written before the kill, so this run fails
    # nothing and exits 0.
    assert result.returncode == 0, result.stderr
    assert "already done" in result.stderr
    got = _records(out)
    assert set(got) == set(expected)
    for name, record in expected.items():
        _same_lights(got[name], record)


def test_retry_errors_fits_error_records_again(tmp_path: Path) -> None:
    folder = tmp_path / "library"
    folder.mkdir()
    _library(folder, 2)
    out = tmp_path / "lights.jsonl"
    subprocess.run(_command(folder, out), capture_output=True, timeout=300)
    write_exr(folder / "broken.exr", np.ones((16, 32, 3), np.float32))  # now readable
    assert len(resume_output(out)) == 3  # the error record counts as done without retrying
    result = subprocess.run(
        _command(folder, out, "--resume", "--retry-errors"),
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert result.returncode == 0, result.stderr
    records = _records(out)
    assert len(records) == 3 and not any("error" in r for r in records.values())


def test_resume_needs_an_output_file(tmp_path: Path) -> None:
    result = subprocess.run(
        [sys.executable, "-m", "lightfit_torch", "fit", str(tmp_path), "--resume"],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert result.returncode == 2 and "--out" in result.stderr and "Traceback" not in result.stderr
