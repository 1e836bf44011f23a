"""Realistic probe targets for the throughput benchmarks: the bundled panoramas, rotated.

The probe radiance of a rotated environment is the probe radiance of the original at
rotated normals, so each target is ``probe_radiance`` of a sample panorama under a random
rotation and a random exposure (seeded: every run sees the same problems).
"""

from __future__ import annotations

from pathlib import Path

import torch

from lightfit_torch.dense import dense_normals
from lightfit_torch.frames import probe_normals
from lightfit_torch.ibl import probe_radiance
from lightfit_torch.io import find_panoramas, load_panorama

SAMPLES = Path(__file__).resolve().parent.parent / "examples" / "hdri"


def random_rotations(count: int, generator: torch.Generator) -> torch.Tensor:
    """(count, 3, 3) rotation matrices, uniform over SO(3) (QR of Gaussian matrices)."""
    q, r = torch.linalg.qr(torch.randn(count, 3, 3, generator=generator, dtype=torch.float64))
    q = q * torch.sign(torch.diagonal(r, dim1=-2, dim2=-1)).unsqueeze(-2)
    det = torch.linalg.det(q)
    return q * torch.where(det < 0, -1.0, 1.0).view(-1, 1, 1)


def rotated_targets(
    count: int, n_faces: int = 320, seed: int = 0
) -> tuple[torch.Tensor, torch.Tensor]:
    """``count`` probe targets (count, P, 3) and the probe normals (P, 3)."""
    targets, normals = _rotated(count, probe_normals(n_faces), seed)
    return targets, normals


def rotated_targets_with_dense(
    count: int, n_faces: int, seed: int = 0
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The targets of :func:`rotated_targets` (count, P, 3), their dense targets (count, D, 3)
    at ``dense.dense_normals()`` (the same views, what the judge sees) and the normals (P, 3)."""
    normals = probe_normals(n_faces)
    both, _ = _rotated(count, torch.cat((normals, dense_normals())), seed)
    return both[:, :n_faces], both[:, n_faces:], normals


def _rotated(count: int, normals: torch.Tensor, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    generator = torch.Generator().manual_seed(seed)
    files = [path for path, error in find_panoramas([str(SAMPLES)]) if error is None]
    panoramas = [load_panorama(path) for path in files]
    rotations = random_rotations(count, generator).float()
    exposure = torch.exp2(4.0 * torch.rand(count, generator=generator) - 2.0)
    targets = torch.empty(count, normals.shape[0], 3)
    for i in range(count):
        pixels = panoramas[i % len(panoramas)]
        targets[i] = probe_radiance(pixels[None], normals @ rotations[i])[0] * exposure[i]
    return targets, normals
