"""No run of ``lightfit fit`` destroys what it did not make: inputs, earlier records, files that
are not its output; and an interrupt at any moment exits 130 in one line, every record written
whole and resumable."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from processes import descendants
from synthetic import SAMPLE_FILES

from lightfit_torch.cli import main
from lightfit_torch.io import write_exr

# A JPEG's first bytes (SOI, APP0 "JFIF"), then a line break and more bytes.
JPEG = b"\xff\xd8\xff\xe0\x00\x10JFIF\x00\x01\x01\x00\x00\x01\x00\x01\x00\x00\n" + bytes(range(256))


def _panoramas(folder: Path, count: int, height: int = 16) -> list[Path]:
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    files = []
    for i in range(count):
        image = rng.uniform(0.05, 0.3, (height, 2 * height, 3)).astype(np.float32)
        image[height // 4, i % (2 * height)] = 100.0
        files.append(folder / f"pano_{i:03d}.exr")
        write_exr(files[-1], image)
    return files


def _fit(capsys, *argv: str) -> tuple[int, str]:
    status = main(["fit", *argv, "--lights", "1", "--probe-faces", "320", "--readers", "1"])
    return status, capsys.readouterr().err


def _one_line_error(err: str, *words: str) -> None:
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("lightfit fit: error: "), err
    assert "Traceback" not in err and all(word in lines[0] for word in words), err


def _records(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()]


@pytest.fixture
def victim(tmp_path: Path) -> Path:
    """A user's panorama, the bundled studio."""
    path = tmp_path / "victim.exr"
    shutil.copyfile(SAMPLE_FILES[0], path)
    return path


def test_out_naming_the_input_is_refused_and_the_panorama_kept(victim: Path, capsys) -> None:
    before = victim.read_bytes()
    status, err = _fit(capsys, str(victim), "--out", str(victim))
    assert status == 2
    _one_line_error(err, str(victim), "is the input file")
    assert victim.read_bytes() == before


@pytest.mark.parametrize("spelling", ["link", "dotted", "hardlink"])
def test_out_naming_an_input_another_way_is_refused(
    victim: Path, tmp_path: Path, capsys, spelling: str
) -> None:
    before = victim.read_bytes()
    out = {
        "link": tmp_path / "lights.jsonl",
        "dotted": tmp_path / "sub" / ".." / "victim.exr",
        "hardlink": tmp_path / "also.jsonl",
    }[spelling]
    if spelling == "link":
        out.symlink_to(victim)
    elif spelling == "hardlink":
        os.link(victim, out)
    else:
        (tmp_path / "sub").mkdir()
    for args in ([str(victim)], [str(tmp_path)]):  # given by name, or found in its folder
        status, err = _fit(capsys, *args, "--out", str(out))
        assert status == 2
        _one_line_error(err, "is the input file")
        assert victim.read_bytes() == before


def test_an_existing_panorama_as_out_is_refused(victim: Path, tmp_path: Path, capsys) -> None:
    """``fit other.exr --out victim.exr``, and the shell glob ``fit --out pm/*.exr``."""
    before = victim.read_bytes()
    other = _panoramas(tmp_path / "other", 1)[0]
    status, err = _fit(capsys, str(other), "--out", str(victim))
    assert status == 2
    _one_line_error(err, str(victim), "is not a JSON-lines output of lightfit fit")
    pm = _panoramas(tmp_path / "pm", 3)
    kept = [path.read_bytes() for path in pm]
    status, err = _fit(capsys, "--out", *map(str, pm))
    assert status == 2
    _one_line_error(err, str(pm[0]))
    assert victim.read_bytes() == before and [path.read_bytes() for path in pm] == kept


@pytest.mark.parametrize("resume", [True, False])
def test_a_file_that_is_not_an_output_is_refused(tmp_path: Path, capsys, resume: bool) -> None:
    """A JPEG named notes.jsonl, and a record file with a line that does not parse."""
    files = _panoramas(tmp_path / "lib", 2)
    notes = tmp_path / "notes.jsonl"
    notes.write_bytes(JPEG)
    extra = ["--resume"] if resume else ["--force"]
    status, err = _fit(capsys, str(files[0]), "--out", str(notes), *extra)
    assert status == 2
    _one_line_error(err, str(notes), "line 1")
    assert notes.read_bytes() == JPEG
    out = tmp_path / "lights.jsonl"
    assert _fit(capsys, str(files[0]), "--out", str(out))[0] == 0
    edited = out.read_bytes() + b"my notes about these lights\n"
    out.write_bytes(edited)
    status, err = _fit(capsys, *map(str, files), "--out", str(out), *extra)
    assert status == 2
    _one_line_error(err, str(out), "line 2 is not JSON")
    assert out.read_bytes() == edited


def test_a_finished_run_is_not_emptied_by_running_it_again(tmp_path: Path, capsys) -> None:
    files = _panoramas(tmp_path / "lib", 3)
    out = tmp_path / "lights.jsonl"
    assert _fit(capsys, str(tmp_path / "lib"), "--out", str(out))[0] == 0
    before = out.read_bytes()
    status, err = _fit(capsys, str(tmp_path / "lib"), "--out", str(out))
    assert status == 2
    _one_line_error(err, str(out), "holds 3 records", "--resume", "--force")
    assert out.read_bytes() == before
    # --force replaces them, once the new ones are all there.
    status, err = _fit(capsys, str(files[0]), "--out", str(out), "--force")
    assert status == 0, err
    assert [Path(r["file"]).name for r in _records(out)] == ["pano_000.exr"]
    assert not (tmp_path / "lights.jsonl.partial").exists()


@pytest.mark.parametrize("resume", [True, False])
def test_an_empty_or_torn_out_is_taken_and_a_jpeg_is_not(
    tmp_path: Path, capsys, resume: bool
) -> None:
    """An empty file, or a last line cut short by a kill, is no reason to refuse."""
    files = _panoramas(tmp_path / "lib", 2)
    out = tmp_path / "lights.jsonl"
    extra = ["--resume"] if resume else []
    for content in (JPEG, b"", b'{"file": "/x/pano_000.exr", "wid'):
        out.write_bytes(content)
        status, err = _fit(capsys, *map(str, files), "--out", str(out), *extra)
        if content == JPEG:
            assert status == 2 and out.read_bytes() == JPEG
            continue
        assert status == 0, err
        assert [Path(r["file"]).name for r in _records(out)] == ["pano_000.exr", "pano_001.exr"]


def test_an_unwritable_out_is_one_line_exit_1(tmp_path: Path, capsys) -> None:
    """A folder that cannot be made, and a disk that is full when the records come."""
    files = _panoramas(tmp_path / "lib", 1)
    (tmp_path / "a_file").write_text("not a folder")
    for out in (str(tmp_path / "a_file" / "lights.jsonl"), "/dev/full"):
        status, err = _fit(capsys, str(files[0]), "--out", out)
        assert status == 1
        _one_line_error(err, out, "cannot write")


def test_export_dir_never_replaces_an_input(victim: Path, tmp_path: Path, capsys) -> None:
    """A panorama is told by its bytes, not its name: one named scene.glb in --export-dir."""
    exports = tmp_path / "exports"
    exports.mkdir()
    scene = exports / "scene.glb"
    shutil.copyfile(victim, scene)
    status, err = _fit(
        capsys, str(scene), "--export", "glb", "--export-dir", str(exports),
        "--out", str(tmp_path / "lights.jsonl"),
    )  # fmt: skip
    assert status == 2
    _one_line_error(err, "--export-dir", str(scene))
    assert scene.read_bytes() == victim.read_bytes()
    assert not (tmp_path / "lights.jsonl").exists()


def test_resume_knows_a_file_however_its_path_is_typed(tmp_path: Path, capsys) -> None:
    """``fit pm/``, then ``fit /abs/pm``, then ``fit .`` inside it: one record per file."""
    _panoramas(tmp_path / "pm", 3)
    out = tmp_path / "lights.jsonl"
    here = os.getcwd()
    try:
        os.chdir(tmp_path)
        assert _fit(capsys, "pm/", "--out", "lights.jsonl")[0] == 0
        before = out.read_bytes()
        status, err = _fit(capsys, str(tmp_path / "pm"), "--out", str(out), "--resume")
        assert status == 0 and "0 fitted, 0 failed, 3 already done" in err, err
        os.chdir(tmp_path / "pm")
        status, err = _fit(capsys, ".", "--out", "../lights.jsonl", "--resume")
        assert status == 0 and "0 fitted, 0 failed, 3 already done" in err, err
    finally:
        os.chdir(here)
    assert out.read_bytes() == before
    records = _records(out)
    assert [r["file"] for r in records] == [f"pm/pano_00{i}.exr" for i in range(3)]
    assert [r["path"] for r in records] == [
        os.path.realpath(tmp_path / f"pm/pano_00{i}.exr") for i in range(3)
    ]


def test_already_done_counts_the_files_skipped(tmp_path: Path, capsys) -> None:
    files = _panoramas(tmp_path / "lib", 3)
    out = tmp_path / "lights.jsonl"
    other = _panoramas(tmp_path / "other", 1)
    assert _fit(capsys, str(files[0]), str(other[0]), "--out", str(out))[0] == 0
    status, err = _fit(capsys, str(tmp_path / "lib"), "--out", str(out), "--resume")
    assert status == 0 and "2 fitted, 0 failed, 1 already done" in err, err


@pytest.mark.parametrize(
    ("first", "then", "named"),
    [
        (["--lights", "2"], ["--lights", "1"], "--lights 2"),
        (["--ka", "0.5"], ["--ka", "1.0"], "--ka 0.5"),
        (["--projection", "latlong"], [], "--projection latlong"),
        (["--lights", "auto", "--max-error", "0.2"], ["--lights", "1"], "--lights auto"),
        (["--lights", "auto", "--max-error", "0.2"], ["--lights", "auto", "--max-error", "0.1"],
         "--max-error 0.2"),
    ],
)  # fmt: skip
def test_resuming_with_other_options_is_refused(
    tmp_path: Path, capsys, first: list[str], then: list[str], named: str
) -> None:
    files = _panoramas(tmp_path / "lib", 2)
    out = tmp_path / "lights.jsonl"
    argv = ["fit", str(files[0]), "--probe-faces", "320", "--readers", "1", "--out", str(out)]
    assert main([*argv, "--lights", "1", *first]) == 0
    before = out.read_bytes()
    capsys.readouterr()
    status = main([*argv[:2], str(files[1]), *argv[2:], "--lights", "1", *then, "--resume"])
    assert status == 2
    _one_line_error(capsys.readouterr().err, str(out), named, "--force")
    assert out.read_bytes() == before


def test_records_of_older_versions_are_resumed_by_their_file(tmp_path: Path, capsys) -> None:
    files = _panoramas(tmp_path / "lib", 2)
    out = tmp_path / "lights.jsonl"
    assert _fit(capsys, str(files[0]), "--out", str(out))[0] == 0
    (old,) = _records(out)
    del old["path"], old["options"]
    old["file"] = os.path.relpath(files[0])  # as typed then, from here
    out.write_text(json.dumps(old) + "\n")
    status, err = _fit(capsys, str(tmp_path / "lib"), "--out", str(out), "--resume")
    assert status == 0 and "1 fitted, 0 failed, 1 already done" in err, err
    assert [Path(r["file"]).name for r in _records(out)] == ["pano_000.exr", "pano_001.exr"]


# The interrupted runs: a real process, signalled as a terminal's Ctrl-C signals it.


def _command(folder: Path, out: Path, *extra: str) -> list[str]:
    # Groups of at most 2, of fits of 4 lights on 1280 points (tens of milliseconds each): on an
    # idle machine the readers outrun the fit, and fits of 1 light on 320 points were done, all
    # 60 records written, before a signal sent at the first of them arrived.
    return [sys.executable, "-m", "lightfit_torch", "fit", str(folder), "--lights", "4",
            "--batch-size", "2", "--out", str(out), *extra]  # fmt: skip


def _lines(path: Path) -> int:
    return path.read_bytes().count(b"\n") if path.exists() else 0


def _default_sigint() -> None:
    """In the child before exec: SIGINT back to its default, as at a terminal. A test suite run
    in the background of a shell without job control inherits SIGINT ignored (POSIX), and a
    process that starts with it ignored rightly never sees a Ctrl-C."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _interrupt(command: list[str], when) -> subprocess.CompletedProcess:
    """Run ``command`` in a session of its own, send its process group SIGINT once
    ``when(process)`` holds (as Ctrl-C does: the readers get it too); its result."""
    process = subprocess.Popen(
        command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
        start_new_session=True, preexec_fn=_default_sigint,
    )  # fmt: skip
    deadline = time.monotonic() + 120
    while not when(process) and process.poll() is None and time.monotonic() < deadline:
        time.sleep(0.005)
    os.killpg(process.pid, signal.SIGINT)
    try:
        _, err = process.communicate(timeout=60)
    except subprocess.TimeoutExpired:
        os.killpg(process.pid, signal.SIGKILL)
        raise
    return subprocess.CompletedProcess(command, process.returncode, "", err)


@pytest.fixture(scope="module")
def library(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """60 panoramas: reading them takes a second or more, so a signal lands mid-run."""
    folder = tmp_path_factory.mktemp("interrupts") / "library"
    _panoramas(folder, 60, height=64)
    return folder


def _readers_of(pid: int) -> bool:
    """Whether ``pid``'s forkserver has forked a reader yet (by then the start of the
    forkserver, the few milliseconds in which SIGINT is ignored, is over)."""
    for child in descendants(pid):
        try:
            if b"forkserver" in Path(f"/proc/{child}/cmdline").read_bytes():
                return bool(descendants(child))
        except OSError:
            continue
    return False


def test_an_interrupt_during_start_up_exits_130_in_one_line(tmp_path: Path, library: Path) -> None:
    """The imports, torch's among them, take a second or two: Ctrl-C at moments of them."""
    out = tmp_path / "lights.jsonl"
    for delay in (0.3, 0.7, 1.1, 1.4):
        due = time.monotonic() + delay
        result = _interrupt(_command(library, out), lambda process, due=due: time.monotonic() > due)
        assert result.returncode == 130, (delay, result.stderr)
        assert result.stderr.strip() == "lightfit fit: interrupted", (delay, result.stderr)
        assert _lines(out) == 0


# Readers: the forkserver, started, imports torch before it forks them. First record: the
# fitting, and the records reach the disk as they come, not with their batch's last file.
@pytest.mark.parametrize("moment", ["readers", "first record"])
def test_an_interrupt_at_any_moment_exits_130_in_one_line(
    tmp_path: Path, library: Path, moment: str
) -> None:
    out = tmp_path / "lights.jsonl"
    when = {
        "readers": lambda process: _readers_of(process.pid),
        "first record": lambda process: _lines(out) >= 1,
    }[moment]
    result = _interrupt(_command(library, out), when)
    assert result.returncode == 130, result.stderr
    assert result.stderr.strip() == "lightfit fit: interrupted"
    written = _records(out) if out.exists() else []  # each line whole: json.loads
    assert len(written) < 60, "the run ended before the interrupt"
    if moment == "first record":  # on disk as soon as fitted, not with the batch's last
        assert written
    resumed = subprocess.run(
        _command(library, out, "--resume"), capture_output=True, text=True, timeout=300
    )
    assert resumed.returncode == 0, resumed.stderr
    assert f"{len(written)} already done" in resumed.stderr
    names = [Path(r["file"]).name for r in _records(out)]
    assert sorted(names) == [f"pano_{i:03d}.exr" for i in range(60)]
    assert _records(out)[: len(written)] == written


def test_an_interrupted_force_run_keeps_the_old_records_and_resumes(
    tmp_path: Path, library: Path
) -> None:
    out = tmp_path / "lights.jsonl"
    old = json.dumps({"file": "earlier.exr", "error": "earlier.exr: an earlier run"}) + "\n"
    out.write_text(old)
    partial = tmp_path / "lights.jsonl.partial"
    result = _interrupt(_command(library, out, "--force"), lambda p: _lines(partial) >= 1)
    assert result.returncode == 130 and result.stderr.strip() == "lightfit fit: interrupted"
    assert out.read_text() == old  # untouched until the new records are all there
    done = len(_records(partial))
    resumed = subprocess.run(
        _command(library, out, "--resume"), capture_output=True, text=True, timeout=300
    )
    assert resumed.returncode == 0 and f"{done} already done" in resumed.stderr, resumed.stderr
    assert not partial.exists()
    assert len(_records(out)) == 60 and "earlier.exr" not in out.read_text()


def test_the_progress_bar_starts_at_once_and_advances_per_file(
    tmp_path: Path, library: Path
) -> None:
    out = tmp_path / "lights.jsonl"
    done = subprocess.run([*_command(library, out), "--progress"], capture_output=True, timeout=300)
    err = done.stderr.decode()  # as bytes: text mode would read each "\r" as a line break
    assert done.returncode == 0, err
    frames = [frame.replace("\x1b[K", "").strip() for frame in err.split("\r")]
    frames = [frame for frame in frames if frame.startswith("[")]
    assert frames[0].endswith("] starting") and frames[1].endswith("] 0/60 starting")
    counts = [int(frame.split("] ")[1].split("/")[0]) for frame in frames[1:]]
    assert counts == list(range(61)), counts
    # No rate from the first file alone: it would hold the whole start-up.
    assert "s left" not in frames[2]
