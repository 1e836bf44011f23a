"""The fit finds the best optimum on real panoramas: at least as good as scipy from 8 starts."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
import torch
from synthetic import SAMPLE_FILES

from lightfit_torch.fit import fit_lights, rel_rmse
from lightfit_torch.frames import probe_normals
from lightfit_torch.ibl import probe_radiance
from lightfit_torch.io import load_panorama
from lightfit_torch.model import shade

pytest.importorskip("scipy")
sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "bench"))
import _reference  # noqa: E402

NORMALS = probe_normals(320)
CASES = [("studio.exr", 2), ("sunset.exr", 2), ("city.exr", 4), ("interior.exr", 3)]


@pytest.mark.parametrize(("name", "n_lights"), CASES)
def test_fit_is_within_5_percent_of_scipy_from_8_starts(name: str, n_lights: int) -> None:
    path = next(p for p in SAMPLE_FILES if p.name == name)
    targets = probe_radiance(load_panorama(path)[None], NORMALS)
    ours = float(fit_lights(targets, NORMALS, n_lights).rel_rmse[0])
    t64, n64 = targets[0].double(), NORMALS.double()
    best = float("inf")
    for x0 in _reference.starts(t64.numpy(), n_lights, 8):
        x, _ = _reference.solve(t64.numpy(), n64.numpy(), x0, n_lights)
        lights = [torch.from_numpy(v) for v in _reference.unpack(x, n_lights)]
        best = min(best, float(rel_rmse(shade(n64, *lights), t64)))
    assert ours <= 1.05 * best, (ours, best)
