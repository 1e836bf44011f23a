"""Start-up time of the command line: ``lightfit --help`` and ``lightfit fit --help``.

Each is run as a new process (the ``lightfit`` script beside this interpreter, as a user
runs it; ``python -m lightfit_torch`` where there is none) ``--repeats`` times, after one
untimed run that warms the file cache; the figure is the median wall time in milliseconds. A second
process per command reports whether the help imported torch (it must not: the command
modules import it inside their ``run`` functions, ``tests/test_layout.py`` checks it).

    python bench/cli_startup.py [--repeats 5]

Prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

COMMANDS = {"help": ["--help"], "fit_help": ["fit", "--help"]}
SCRIPT = Path(sys.executable).with_name("lightfit")
LIGHTFIT = [str(SCRIPT)] if SCRIPT.is_file() else [sys.executable, "-m", "lightfit_torch"]
# Runs the CLI's main in-process and says whether torch was loaded by the time it exited.
_TORCH_PROBE = (
    "import sys\n"
    "from lightfit_torch.cli import main\n"
    "try:\n"
    "    main({argv!r})\n"
    "except SystemExit:\n"
    "    pass\n"
    "print('torch' in sys.modules)\n"
)


def wall_ms(argv: list[str]) -> float:
    """Wall milliseconds of one ``lightfit ARGV`` process, start to exit."""
    start = time.perf_counter()
    subprocess.run(
        [*LIGHTFIT, *argv],
        cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, check=True,
    )  # fmt: skip
    return (time.perf_counter() - start) * 1e3


def imports_torch(argv: list[str]) -> bool:
    """Whether running ``lightfit ARGV`` loads torch (in a fresh interpreter)."""
    done = subprocess.run(
        [sys.executable, "-c", _TORCH_PROBE.format(argv=argv)],
        cwd=ROOT, capture_output=True, text=True, check=True,
    )  # fmt: skip
    return done.stdout.strip().splitlines()[-1] == "True"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5, help="timed runs per command")
    args = parser.parse_args()
    report: dict[str, object] = {"command": LIGHTFIT, "repeats": args.repeats}
    for name, argv in COMMANDS.items():
        wall_ms(argv)  # warm-up: the file cache, the bytecode
        times = [wall_ms(argv) for _ in range(args.repeats)]
        report[name] = {
            "argv": ["lightfit", *argv],
            "median_ms": round(statistics.median(times), 1),
            "min_ms": round(min(times), 1),
            "imports_torch": imports_torch(argv),
        }
    print(json.dumps(report, indent=2))


if __name__ == "__main__":
    main()
