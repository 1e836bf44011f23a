"""Readers for tests/test_pipeline.py, importable by the reader processes: one that dies like a
decoder crashing on a hostile file, one that takes its time."""

import os
import time

from lightfit_torch.batch.pipeline import prepare


def prepare_or_die(path: str, probe_faces: int):
    if "hostile" in os.path.basename(path):
        os._exit(70)  # no exception, no cleanup: the process is simply gone
    return prepare(path, probe_faces)


def prepare_slowly(path: str, probe_faces: int):
    time.sleep(0.4)  # a large file: the readers are still at work when a fit begins
    return prepare(path, probe_faces)


def prepare_briskly(path: str, probe_faces: int):
    time.sleep(0.05)  # a file a twentieth of a second: one reader's rate of 1K files
    return prepare(path, probe_faces)
