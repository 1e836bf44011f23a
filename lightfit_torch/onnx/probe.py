r"""The probe step (METHOD.md, section 3) as a traceable module: what ``probe.onnx`` computes.

:func:`lightfit_torch.ibl.probe_radiance` with its default 64 x 128 cells, written with
dense operators only, for panoramas whose rows and columns divide into whole cells
(H a multiple of 64, W a multiple of 128): then every cell is a plain block of H / 64 x W / 128
pixels, its extent does not depend on H or W, and the terminator split of the probe normals
(``ibl.terminator_split``) is one constant table for every such size, so H and W stay
dynamic in the graph.

1. Cell moments (eq. 3a), in float64: each pixel row weighted by
   :math:`\omega_i \sin\theta_i` and :math:`\omega_i \cos\theta_i` (the row's exact solid
   angle and centre, computed in the graph from H and W), summed over the cell's rows; then
   each column by :math:`\sin\phi_j`, 1 and :math:`-\cos\phi_j`, summed over the cell's columns.
2. Wholly lit cells (eq. 3b): for each normal, its runs of lit cells in row-major order, summed
   as differences of float64 prefix sums of the moments (the runs padded to one length with
   empty runs).
3. Crossed cells: each normal's crossed cells gathered (padded with an all-zero cell), dotted
   with the normal and clamped at zero. The total is divided by :math:`\pi`.

This is the reference's algorithm term for term; it differs only in rounding (the order of
the float64 sums; the reference also uses the antipode identity of ``ibl``).

probe.onnx is :class:`ProbeAndDense` traced: pixels (1, H, W, 3) -> probe radiances (1, P, 3)
and the dense targets (1, D, 3) at ``dense.dense_normals()``, H and W dynamic multiples of the
64 x 128 cells. :func:`probe_parity` checks it against ``ibl.probe_radiance``.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np
import torch

from lightfit_torch.dense import DENSE_POINTS, dense_normals
from lightfit_torch.errors import LightfitError
from lightfit_torch.frames import probe_normals
from lightfit_torch.ibl import DEFAULT_CELLS, probe_radiance, terminator_split
from lightfit_torch.io import load_panorama
from lightfit_torch.onnx.common import (
    DENSE_NORMALS,
    PROBE_FILE,
    PROBE_POINTS,
    check_io,
    export_model,
    header,
    load_checked_model,
    open_session,
    refuse_model,
    relative_diff,
    spec,
)

if TYPE_CHECKING:
    import onnxruntime

__all__ = [
    "CELLS",
    "PROBE_REL",
    "Probe",
    "ProbeAndDense",
    "ProbeStep",
    "accepts",
    "describe_probe",
    "export_probe",
    "load_probe",
    "probe_parity",
    "run_probe",
]

CELLS = DEFAULT_CELLS
# probe.onnx against ibl.probe_radiance: elementwise relative difference.
PROBE_REL = 1e-5


def accepts(height: int, width: int) -> bool:
    """Whether the probe step takes a height x width panorama (whole cells, at least one each)."""
    rows, cols = CELLS
    return height >= rows and width >= cols and height % rows == 0 and width % cols == 0


def _padded(groups: list[torch.Tensor], fill: int) -> torch.Tensor:
    """Per-normal index lists (P lists of int64) padded with ``fill`` to one length, (P, K)."""
    length = max(1, max(len(group) for group in groups))
    out = torch.full((len(groups), length), fill, dtype=torch.int64)
    for row, group in enumerate(groups):
        out[row, : len(group)] = group
    return out


class ProbeStep(torch.nn.Module):
    """Panorama pixels (1, H, W, 3) float32 -> probe radiances (1, P, 3) float32 at ``normals``.

    Args:
        normals: (P, 3) unit probe normals, world frame (``frames.probe_normals``).
    """

    def __init__(self, normals: torch.Tensor) -> None:
        super().__init__()
        rows, cols = CELLS
        # Any size of whole cells has the same cell extents: build the split at the grid's own.
        lit, crossed = terminator_split(rows, cols, CELLS, normals)
        n_cells = rows * cols
        padding = torch.zeros(lit.shape[0], 1, dtype=torch.int8)
        edges = torch.diff(torch.cat((padding, lit.to(torch.int8), padding), dim=1), dim=1)
        # Run starts and ends (prefix indices) per normal; padding runs start and end at 0.
        self.register_buffer("run_starts", _padded([torch.nonzero(e > 0)[:, 0] for e in edges], 0))
        self.register_buffer("run_ends", _padded([torch.nonzero(e < 0)[:, 0] for e in edges], 0))
        # Crossed cells per normal; padding points at an extra cell of zero moment.
        self.register_buffer(
            "crossed_cells", _padded([torch.nonzero(c)[:, 0] for c in crossed], n_cells)
        )
        self.register_buffer("normals", normals.double())

    def forward(self, pixels: torch.Tensor) -> torch.Tensor:
        rows, cols = CELLS
        plane = pixels[0].double()  # (H, W, 3)
        # H and W as float64 scalars of the graph (the sizes stay dynamic).
        row_index = torch.cumsum(torch.ones_like(plane[:, 0, 0]), dim=0) - 1.0  # (H,)
        col_index = torch.cumsum(torch.ones_like(plane[0, :, 0]), dim=0) - 1.0  # (W,)
        height, width = row_index[-1:] + 1.0, col_index[-1:] + 1.0
        # Exact solid angle of each row (frames.equirect_row_solid_angles) and its centre.
        omega = (2.0 * math.pi / width) * (
            torch.cos(math.pi * row_index / height)
            - torch.cos(math.pi * (row_index + 1.0) / height)
        )
        theta = math.pi * (row_index + 0.5) / height
        phi = 2.0 * math.pi * ((col_index + 0.5) / width - 0.5)
        row_weights = torch.stack((omega * torch.sin(theta), omega * torch.cos(theta)))  # (2, H)
        # Rows of each cell row summed with both weights: (rows, 2, W, 3).
        blocks = plane.reshape(rows, -1, plane.shape[1], 3)
        reduced = torch.einsum("srk,rkwc->rswc", row_weights.reshape(2, rows, -1), blocks)
        # Columns of each cell summed with sin(phi), 1 and -cos(phi): (rows, cols, 3c, 3xyz).
        col_weights = torch.stack((torch.sin(phi), -torch.cos(phi))).reshape(2, cols, -1)
        sines = reduced[:, 0].reshape(rows, cols, -1, 3)  # (rows, cols, k, 3c)
        cosines = reduced[:, 1].reshape(rows, cols, -1, 3)
        x = torch.einsum("rcjh,cj->rch", sines, col_weights[0])
        z = torch.einsum("rcjh,cj->rch", sines, col_weights[1])
        y = cosines.sum(dim=2)
        moments = torch.stack((x, y, z), dim=-1).reshape(rows * cols, 3, 3)  # (C, 3c, 3xyz)

        normals = self.normals  # (P, 3)
        prefix = torch.cat((torch.zeros_like(moments[:1]), torch.cumsum(moments, dim=0)), dim=0)
        lit_sums = (prefix[self.run_ends] - prefix[self.run_starts]).sum(dim=1)  # (P, 3c, 3xyz)
        lit = (lit_sums * normals.unsqueeze(1)).sum(dim=-1)  # (P, 3c)
        padded = torch.cat((moments, torch.zeros_like(moments[:1])), dim=0)
        crossed = (padded[self.crossed_cells] * normals[:, None, None, :]).sum(dim=-1)
        radiance = lit + torch.relu(crossed).sum(dim=1)
        return (radiance / math.pi).to(torch.float32).unsqueeze(0)


class ProbeAndDense(torch.nn.Module):
    """What probe.onnx computes: pixels (1, H, W, 3) float32 -> the probe radiances (1, P, 3)
    at ``normals`` and the dense targets (1, D, 3) at ``dense_normals``, float32.

    One :class:`ProbeStep` over both sets of normals, its output split: each normal's radiance
    is the same sum whichever other normals share the step (their padding adds exact zeros).

    Args:
        normals: (P, 3) unit probe normals (``frames.probe_normals``).
        dense_normals: (D, 3) unit normals of the dense targets (``dense.dense_normals()``).
    """

    def __init__(self, normals: torch.Tensor, dense_normals: torch.Tensor) -> None:
        super().__init__()
        self.points = int(normals.shape[0])
        self.step = ProbeStep(torch.cat((normals, dense_normals.to(normals.dtype))))

    def forward(self, pixels: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        radiance = self.step(pixels)
        return radiance[:, : self.points], radiance[:, self.points :]


# ---------------------------------------------------------------------------------------------
# probe.onnx


def _probe_io() -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    inputs = [spec("pixels", (1, "H", "W", 3), "linear RGB radiance, equirectangular")]
    outputs = [
        spec("probe_radiance", (1, PROBE_POINTS, 3), "true probe radiance at the normals"),
        spec(
            "dense_radiance",
            (1, DENSE_POINTS, 3),
            "true probe radiance at the dense normals (fit.onnx's judge)",
        ),
    ]
    return inputs, outputs


def describe_probe(opset: int) -> dict[str, Any]:
    """The JSON description of probe.onnx."""
    inputs, outputs = _probe_io()
    rows, cols = CELLS
    return dict(
        header("probe", PROBE_FILE, opset),
        equation=(
            "probe_radiance[p] = sum over cells of max(0, dot(normals[p], m_cell)) / pi, cells "
            "wholly lit by normals[p] summed before the product (METHOD.md, eqs. 1-3, 3a, 3b); "
            "dense_radiance the same at dense_normals[p]"
        ),
        method=(
            f"lightfit_torch.ibl.probe_radiance with its {rows} x {cols} cells: flux-weighted "
            "direction moments per cell in float64, lit cells as runs of prefix sums, crossed "
            "cells clamped one by one; one step over the normals and the dense normals, split"
        ),
        accepts=(
            f"H a multiple of {rows} and W a multiple of {cols} (e.g. 1024 x 512, 2048 x 1024), "
            "any such size; other sizes give a wrong answer or an error"
        ),
        normals=f"lightfit_torch.frames.probe_normals({PROBE_POINTS})",
        dense_normals=DENSE_NORMALS,
        inputs=inputs,
        outputs=outputs,
        dynamic_axes={"H": "panorama rows", "W": "panorama columns"},
    )


def export_probe(path: str | Path, opset: int) -> Path:
    """Export the probe step to ONNX (``probe.onnx`` and its JSON), checked against the traced
    module on an example (:func:`probe_parity` checks it against ``ibl.probe_radiance``).

    Raises:
        LightfitError: the exported model disagrees with the module (then no file is left).
    """
    module = ProbeAndDense(probe_normals(PROBE_POINTS), dense_normals()).eval()
    generator = torch.Generator().manual_seed(0)
    rows, cols = CELLS
    example = torch.rand(1, 2 * rows, 2 * cols, 3, generator=generator)
    path = export_model(module, (example,), Path(path), describe_probe(opset))
    got = run_probe(load_probe(path), example[0])
    with torch.no_grad():
        want = [radiance[0].numpy() for radiance in module(example)]
    worst = max(relative_diff(g, w) for g, w in zip(got, want, strict=True))
    refuse_model(path, worst <= PROBE_REL, "the probe step")
    return path


def load_probe(path: str | Path, threads: int | None = None) -> onnxruntime.InferenceSession:
    """An onnxruntime session of a probe.onnx, its inputs, outputs and metadata checked.

    Raises:
        LightfitError: missing file, not ONNX, not a lightfit probe model, wrong inputs or
            outputs.
    """
    path = Path(path)
    model, description = load_checked_model(path, "probe")
    expected_in, expected_out = _probe_io()
    check_io(path, model, expected_in, expected_out)
    return open_session(path, threads)


class Probe(NamedTuple):
    """probe.onnx's outputs for one panorama, float32: probe_radiance (P, 3) at the probe
    normals, dense_radiance (D, 3) at ``dense.dense_normals()``."""

    probe_radiance: np.ndarray
    dense_radiance: np.ndarray


def run_probe(session: onnxruntime.InferenceSession, pixels) -> Probe:
    """Run a probe.onnx on one panorama's pixels (H, W, 3): its :class:`Probe`.

    Raises:
        LightfitError: a size the probe step does not take.
    """
    pixels = np.ascontiguousarray(np.asarray(pixels, dtype=np.float32))
    if pixels.ndim != 3 or pixels.shape[-1] != 3 or not accepts(*pixels.shape[:2]):
        raise LightfitError(
            f"probe.onnx takes (H, W, 3) pixels with H a multiple of {CELLS[0]} and W of "
            f"{CELLS[1]}, got {pixels.shape}"
        )
    outputs = session.run(list(Probe._fields), {"pixels": pixels[None]})
    return Probe(*(output[0] for output in outputs))


def probe_parity(session: onnxruntime.InferenceSession, panoramas: list[Path]) -> dict[str, Any]:
    """probe.onnx against ``ibl.probe_radiance`` on each panorama (those of whole cells), at
    the probe normals and at the dense normals.

    Returns:
        ``panoramas`` checked, ``skipped_sizes``, the largest relative differences at both
        sets of normals, the tolerance and ``passed``.
    """
    normals = {"probe_radiance": probe_normals(PROBE_POINTS), "dense_radiance": dense_normals()}
    worst, checked, skipped = dict.fromkeys(normals, 0.0), 0, []
    for path in panoramas:
        pixels = load_panorama(path)
        if not accepts(*pixels.shape[:2]):
            skipped.append(path.name)
            continue
        got = run_probe(session, pixels)._asdict()
        for name, at in normals.items():
            want = probe_radiance(pixels[None], at)[0].numpy()
            worst[name] = max(worst[name], relative_diff(got[name], want))
        checked += 1
    return {
        "panoramas": checked,
        "skipped_sizes": skipped,
        "max_rel_diff": worst["probe_radiance"],
        "max_rel_diff_dense": worst["dense_radiance"],
        "tolerance": PROBE_REL,
        "passed": checked > 0 and max(worst.values()) <= PROBE_REL,
    }
