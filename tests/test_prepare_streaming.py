"""``pipeline.prepare`` streams a file block by block: same targets, bounded memory."""

from __future__ import annotations

import tracemalloc
from pathlib import Path

import numpy as np
import OpenEXR
import pytest
import torch

from lightfit_torch import io as lio
from lightfit_torch.batch import pipeline
from lightfit_torch.frames import probe_normals
from lightfit_torch.ibl import MomentAccumulator, probe_radiance
from lightfit_torch.io import hdr, read

H, W = 256, 512


def _panorama(h: int, w: int, seed: int = 0) -> np.ndarray:
    """(h, w, 3) float32: a smooth sky, a bright sun, noise over four decades."""
    rng = np.random.default_rng(seed)
    v, u = np.meshgrid((np.arange(h) + 0.5) / h, (np.arange(w) + 0.5) / w, indexing="ij")
    sky = np.stack((1 + 0.5 * np.sin(2 * np.pi * u), 2 + np.cos(np.pi * v), 0.5 + u * v), -1)
    image = sky * 10.0 ** rng.uniform(-2, 2, size=(h, w, 1))
    image[h // 5 : h // 5 + 3, w // 3 : w // 3 + 4] = 5e4
    return image.astype(np.float32)


def _write(path: Path, kind: str, image: np.ndarray) -> None:
    if kind == "tiled":
        tiles = OpenEXR.TileDescription()
        tiles.xSize, tiles.ySize, tiles.mode = 64, 16, OpenEXR.ONE_LEVEL
        header = {"compression": OpenEXR.PIZ_COMPRESSION, "type": OpenEXR.tiledimage}
        planes = {c: np.ascontiguousarray(image[:, :, i]) for i, c in enumerate("RGB")}
        OpenEXR.File({**header, "tiles": tiles}, planes).write(str(path))
    elif kind.startswith("exr"):
        compression, precision = kind.split("_")[1:]
        lio.write_exr(path, image, half=precision == "half", compression=compression)
    else:
        orientation = {"hdr_rle": "-Y +X", "hdr_flat": "+Y +X", "hdr_columns": "+X -Y"}[kind]
        lio.write_hdr(path, image, rle=kind != "hdr_flat", orientation=orientation)


class _Recording(MomentAccumulator):
    """A MomentAccumulator that notes the (rows, columns) of every block it is given."""

    shapes: list[tuple[int, int]] = []

    def add(self, planes, row, col=0):
        _Recording.shapes.append(tuple(planes.shape[-2:]))
        super().add(planes, row, col)


@pytest.fixture
def recording(monkeypatch):
    _Recording.shapes = []
    monkeypatch.setattr(pipeline, "MomentAccumulator", _Recording)
    return _Recording.shapes


KINDS = ["exr_zip_half", "exr_piz_half", "exr_none_float", "tiled", "hdr_rle", "hdr_flat"]


@pytest.mark.parametrize("kind", [*KINDS, "hdr_columns"])
@pytest.mark.parametrize("block_rows", [32, 37])
def test_streamed_targets_equal_the_whole_image(
    tmp_path: Path, monkeypatch, recording, kind: str, block_rows: int
) -> None:
    path = tmp_path / f"pano.{'hdr' if kind.startswith('hdr') else 'exr'}"
    _write(path, kind, _panorama(H, W))
    monkeypatch.setattr(read, "BLOCK_PIXELS", W * block_rows)
    prepared = pipeline.prepare(str(path), 80)
    assert isinstance(prepared, pipeline.Prepared), prepared
    whole = probe_radiance(lio.load_panorama(path)[None], probe_normals(80))[0]
    torch.testing.assert_close(prepared.targets, whole, rtol=2e-6, atol=0)
    assert len(recording) > 1 and max(r * c for r, c in recording) <= W * 32 * 2


@pytest.mark.parametrize("kind", ["exr_zip_half", "hdr_rle", "hdr_flat"])
def test_a_large_panorama_is_never_held_whole(tmp_path: Path, monkeypatch, kind: str) -> None:
    """Memory follows the block and read sizes, not the image: far below its 25 MB."""
    h, w = 1024, 2048
    path = tmp_path / f"large.{'hdr' if kind.startswith('hdr') else 'exr'}"
    _write(path, kind, _panorama(h, w, seed=1))
    monkeypatch.setattr(read, "BLOCK_PIXELS", w * 16)
    monkeypatch.setattr(hdr, "_READ_BYTES", 1 << 18)
    monkeypatch.setattr(hdr, "_RLE_EXPAND_SAMPLES", 1 << 16)
    pipeline.prepare(str(path), 20)  # probe operator and imports ready: only pixels count
    tracemalloc.start()
    try:
        prepared = pipeline.prepare(str(path), 20)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert isinstance(prepared, pipeline.Prepared), prepared
    whole_image = h * w * 3 * 4
    assert peak < whole_image / 4, f"peak {peak / 2**20:.1f} MiB"
