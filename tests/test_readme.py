"""The README's examples run as written, from a copy of the repository after ``make demo``.

Which lines: the README's example lines (indented code lines starting ``lightfit ``) that
name the bundled samples (``examples/hdri/``) or what ``make demo`` writes
(``out/lights.jsonl``), as the README's first lines promise; the others show the form for a
user's own files (``studio.exr hall.hdr hdri-library/``, a Ray cluster's ``/mnt/shared``).
``lightfit view`` opens a window and is left out. Each runs with ``.venv/bin`` first on the
PATH (what ``. .venv/bin/activate`` does), in a temporary copy of ``examples/`` where the
demo's own command (read from the Makefile) has written ``out/lights.jsonl``; they are made
cheaper where :data:`CHEAPER` says (fewer lights, smaller images: options the example sets,
and compare's probe panels), nothing else is changed.
"""

from __future__ import annotations

import os
import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
README = ROOT / "README.md"
BIN = Path(sys.executable).parent
# The files `make demo` leaves for the examples to use.
DEMO_FILES = ("examples/hdri", "out/lights.jsonl")
# Commands an example line may run here (view needs a display).
NOT_RUN = ("view",)
# Cheaper settings of the options an example sets: (command, option as written, instead).
CHEAPER = (
    ("preview", "--lights 4", "--lights 1"),
    ("compare", "--lights 1,2,4,8", "--lights 1,2"),
    ("compare", "--max-error 0.02", "--max-error 0.02 --max-lights 1"),
    ("compare", "--out", "--probe-size 128 --out"),
    ("render-probe", "--size 256", "--size 64"),
)
TIMEOUT_S = 300


def example_lines(text: str) -> list[str]:
    """The example lines of the README that are meant to run (see the module), comments cut."""
    lines = []
    for line in text.splitlines():
        if not line.startswith("    lightfit "):
            continue
        command = line.split("  #")[0].strip()
        words = shlex.split(command)
        if words[1] in NOT_RUN or not any(f in command for f in DEMO_FILES):
            continue
        lines.append(command)
    return lines


def cheaper(command: str) -> str:
    name = shlex.split(command)[1]
    for target, written, instead in CHEAPER:
        if name == target:
            command = command.replace(written, instead)
    return command


def demo_command() -> list[str]:
    """The command of ``make demo``, from the Makefile, with its ``$(BIN)``."""
    makefile = (ROOT / "Makefile").read_text()
    (line,) = re.findall(r"^\t\$\(BIN\)/lightfit fit .*$", makefile, re.MULTILINE)
    return shlex.split(line.strip().replace("$(BIN)/", f"{BIN}/"))


def run(argv: list[str], cwd: Path) -> subprocess.CompletedProcess[str]:
    env = dict(os.environ, PATH=f"{BIN}{os.pathsep}{os.environ.get('PATH', '')}")
    env.pop("VIRTUAL_ENV", None)
    return subprocess.run(
        argv, cwd=cwd, env=env, capture_output=True, text=True, timeout=TIMEOUT_S
    )


@pytest.fixture(scope="module")
def after_demo(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A copy of the repository's examples where ``make demo`` has run."""
    root = tmp_path_factory.mktemp("repository")
    shutil.copytree(ROOT / "examples", root / "examples")
    (root / "out").mkdir()
    done = run(demo_command(), root)
    assert done.returncode == 0, done.stderr
    return root


def test_the_rule_selects_the_examples_and_every_sample_they_name_exists() -> None:
    text = README.read_text(encoding="utf-8")
    lines = example_lines(text)
    commands = {shlex.split(line)[1] for line in lines}
    assert {"fit", "preview", "compare", "render-probe", "export"} <= commands, lines
    for name in set(re.findall(r"examples/hdri/[\w.-]+\.(?:exr|hdr)", text)):
        assert (ROOT / name).is_file(), f"the README names {name}, which is not there"
    assert "`.venv/bin`" in text.split("## Use")[0] and ". .venv/bin/activate" in text


@pytest.mark.parametrize("command", example_lines(README.read_text(encoding="utf-8")))
def test_the_example_runs_as_written(after_demo: Path, command: str) -> None:
    argv = shlex.split(cheaper(command))
    done = run(argv, after_demo)
    assert done.returncode == 0, f"{command}\n{done.stderr}"
    assert "Traceback" not in done.stderr
    for option in ("--out", "--export-dir"):
        if option in argv:
            written = after_demo / argv[argv.index(option) + 1]
            assert written.is_file() or any(written.iterdir()), f"{command}: no {written}"
