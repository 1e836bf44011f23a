"""Resident memory of a whole process tree, sampled from /proc (Linux) while it runs.

``getrusage(RUSAGE_CHILDREN).ru_maxrss`` is the peak of the single largest descendant, not of
the tree: with reader processes the tree's memory is their sum. This samples every process
of the tree (the command, its reader pool, the pool's forkserver) and keeps

- the peak of the summed RSS: an upper bound, since pages shared between processes (the
  forkserver's imports, inherited copy-on-write) count once per process;
- the peak of the summed PSS (shared pages split between their sharers): the tree's memory;
- each process's own peak RSS, and their sum (a bound of the peak that sampling cannot miss).
"""

from __future__ import annotations

import subprocess
import threading
import time
from pathlib import Path

__all__ = ["TreeMemory", "run_measured"]


def _children(pid: int) -> list[int]:
    found = []
    for task in Path(f"/proc/{pid}/task").glob("*"):
        try:
            found += [int(child) for child in (task / "children").read_text().split()]
        except OSError:
            pass
    return found


def _tree(pid: int) -> list[int]:
    pids, queue = [], [pid]
    while queue:
        current = queue.pop()
        pids.append(current)
        queue += _children(current)
    return pids


def _rss_pss_kib(pid: int) -> tuple[int, int] | None:
    try:
        text = Path(f"/proc/{pid}/smaps_rollup").read_text()
    except OSError:
        return None
    fields = {}
    for line in text.splitlines()[1:]:
        name, _, value = line.partition(":")
        fields[name] = int(value.split()[0]) if value.split() else 0
    return fields.get("Rss", 0), fields.get("Pss", 0)


class TreeMemory:
    """Sample the process tree rooted at ``pid`` every ``interval`` seconds until stopped."""

    def __init__(self, pid: int, interval: float = 0.05) -> None:
        self.pid, self.interval = pid, interval
        self.peak_rss_sum_kib = self.peak_pss_sum_kib = 0
        self.peak_processes = 0
        self.process_peak_kib: dict[int, int] = {}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def __enter__(self) -> TreeMemory:
        self._thread.start()
        return self

    def __exit__(self, *exc_info: object) -> None:
        self._stop.set()
        self._thread.join()

    def _run(self) -> None:
        while not self._stop.is_set():
            rss_sum = pss_sum = processes = 0
            for pid in _tree(self.pid):
                sample = _rss_pss_kib(pid)
                if sample is None:
                    continue
                rss, pss = sample
                rss_sum, pss_sum, processes = rss_sum + rss, pss_sum + pss, processes + 1
                self.process_peak_kib[pid] = max(self.process_peak_kib.get(pid, 0), rss)
            self.peak_rss_sum_kib = max(self.peak_rss_sum_kib, rss_sum)
            self.peak_pss_sum_kib = max(self.peak_pss_sum_kib, pss_sum)
            self.peak_processes = max(self.peak_processes, processes)
            time.sleep(self.interval)

    def report(self) -> dict[str, float]:
        """Peaks in MiB."""
        peaks = sorted(self.process_peak_kib.values(), reverse=True)
        return {
            "tree_peak_pss_sum_mib": self.peak_pss_sum_kib / 1024,
            "tree_peak_rss_sum_mib": self.peak_rss_sum_kib / 1024,
            "sum_of_process_peak_rss_mib": sum(peaks) / 1024,
            "largest_process_peak_rss_mib": (peaks[0] if peaks else 0) / 1024,
            "processes_at_once": self.peak_processes,
            "sampling_interval_s": self.interval,
        }


def run_timed(command: list[str]) -> float:
    """Wall seconds of ``command`` run to completion (it must succeed), with nothing sampled
    meanwhile: :func:`run_measured`'s sampling reads every process's page tables 20 times a
    second, work that competes with the command for the cores (a quarter of one core beside
    a 2-core ``lightfit fit``, whose runs took a fifth longer)."""
    start = time.perf_counter()
    done = subprocess.run(command, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    seconds = time.perf_counter() - start
    if done.returncode != 0:
        raise RuntimeError(f"{command} failed ({done.returncode}): {done.stderr.decode()[-2000:]}")
    return seconds


def run_measured(command: list[str], interval: float = 0.05) -> tuple[float, dict, str]:
    """Run ``command`` to completion (it must succeed).

    Returns:
        wall seconds, the peaks of its process tree (:meth:`TreeMemory.report`), its stdout.
    """
    start = time.perf_counter()
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    with TreeMemory(process.pid, interval) as memory:
        stdout, stderr = process.communicate()
    seconds = time.perf_counter() - start
    if process.returncode != 0:
        raise RuntimeError(f"{command} failed ({process.returncode}): {stderr.decode()[-2000:]}")
    return seconds, memory.report(), stdout.decode()
