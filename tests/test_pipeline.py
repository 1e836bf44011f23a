from pathlib import Path

import numpy as np
import torch
from crashing_reader import prepare_or_die

from lightfit_torch.io import write_exr
from lightfit_torch.pipeline import Prepared, prepare, prepared_in_order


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
        torch.testing.assert_close(item.targets, prepare(path, 80).targets)
        assert item.targets.shape == (80, 3) and (item.width, item.height) == (32, 16)


def test_a_reader_that_dies_costs_only_its_file(tmp_path: Path) -> None:
    names = ["a.exr", "b.exr", "c_hostile.exr", "d.exr", "e.exr", "f.exr", "g.exr"]
    paths = _files(tmp_path, names)
    got = list(prepared_in_order(paths, 20, workers=2, window=4, work=prepare_or_die))
    assert [item.path if isinstance(item, Prepared) else item["file"] for item in got] == paths
    hostile = got[2]
    assert isinstance(hostile, dict) and "died" in hostile["error"] and paths[2] in hostile["error"]
    assert all(isinstance(item, Prepared) for i, item in enumerate(got) if i != 2)
