"""A reader that dies like a decoder crashing on a hostile file (for tests/test_pipeline.py)."""

import os

from lightfit_torch.batch.pipeline import prepare


def prepare_or_die(path: str, probe_faces: int):
    if "hostile" in os.path.basename(path):
        os._exit(70)  # no exception, no cleanup: the process is simply gone
    return prepare(path, probe_faces)
