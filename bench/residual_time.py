"""What residual mode costs: ``lightfit fit DIR --lights 4 --residual D`` against
``lightfit fit DIR --lights 4``, writing included, and its peak memory.

    python bench/residual_time.py [--repeats 3] [--large 64]

Two timings, each the median of ``--repeats`` runs taken in turns (paper, residual, again):

- the bundled samples (examples/hdri, 8 files), the whole command as a user runs it, start-up
  included: the ratio residual / paper is the issue's bar (at most 1.3);
- ``--large`` copies of the samples, against the samples: the marginal seconds per file of each
  mode (start-up cancels out), so what the split and the residual's writing cost a file of a
  library, and the peak resident memory of the process tree.

Prints one JSON object.
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from _memory import run_measured  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
SAMPLES = sorted((ROOT / "examples" / "hdri").glob("*.exr"))


def _library(folder: Path, count: int) -> Path:
    folder.mkdir(parents=True)
    for i in range(count):
        shutil.copyfile(
            SAMPLES[i % len(SAMPLES)], folder / f"{i:05d}_{SAMPLES[i % len(SAMPLES)].name}"
        )
    return folder


def _run(folder: Path, work: Path, residual: bool) -> tuple[float, float]:
    out = work / "lights.jsonl"
    command = [sys.executable, "-m", "lightfit_torch", "fit", str(folder), "--lights", "4",
               "--out", str(out), "--force"]  # fmt: skip
    if residual:
        shutil.rmtree(work / "residual", ignore_errors=True)
        command += ["--residual", str(work / "residual")]
    seconds, memory, _ = run_measured(command)
    return seconds, memory["tree_peak_pss_sum_mib"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--large", type=int, default=64)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as temporary:
        work = Path(temporary)
        large = _library(work / "large", args.large)
        times: dict[tuple[str, bool], list[float]] = {}
        peaks: dict[bool, float] = {False: 0.0, True: 0.0}
        for _ in range(args.repeats):
            for name, folder in (("samples", ROOT / "examples" / "hdri"), ("large", large)):
                for residual in (False, True):
                    seconds, peak = _run(folder, work, residual)
                    times.setdefault((name, residual), []).append(seconds)
                    peaks[residual] = max(peaks[residual], peak)
        median = {key: statistics.median(value) for key, value in times.items()}
        extra = args.large - len(SAMPLES)

        def per_file(residual: bool) -> float:
            return (median[("large", residual)] - median[("samples", residual)]) / extra

        print(json.dumps({
            "repeats": args.repeats,
            "samples_seconds": {"paper": median[("samples", False)],
                                "residual": median[("samples", True)]},
            "samples_ratio": median[("samples", True)] / median[("samples", False)],
            "marginal_seconds_per_file": {"paper": per_file(False), "residual": per_file(True)},
            "marginal_ratio": per_file(True) / per_file(False),
            "peak_tree_pss_mib": {"paper": peaks[False], "residual": peaks[True]},
            "runs": {f"{name}{'_residual' if residual else ''}": value
                     for (name, residual), value in times.items()},
        }, indent=1))  # fmt: skip


if __name__ == "__main__":
    main()
