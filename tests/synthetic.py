"""Synthetic panoramas with known answers, and the paths of the bundled samples."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch

from lightfit_torch.batch.pipeline import FitOptions, fit_files
from lightfit_torch.frames import equirect_directions, equirect_row_solid_angles, sh_basis
from lightfit_torch.io import write_exr
from lightfit_torch.records import dumps

ROOT = Path(__file__).resolve().parent.parent
SAMPLES = ROOT / "examples" / "hdri"
SAMPLE_FILES = sorted(SAMPLES.glob("*.exr"))

# One table of tolerances per dtype (see STYLE.md).
TOLERANCES = {
    torch.float32: {"atol": 1e-5, "rtol": 1e-4},
    torch.float64: {"atol": 1e-12, "rtol": 1e-10},
}


def disc_panorama(
    height: int,
    centres: torch.Tensor,
    radius_deg: float,
    disc_radiance: torch.Tensor,
    background: torch.Tensor,
    supersample: int = 4,
) -> tuple[torch.Tensor, torch.Tensor]:
    """A panorama of small bright discs on a constant background, anti-aliased.

    Args:
        height: H (W = 2H).
        centres: (K, 3) unit directions of the disc centres.
        radius_deg: angular radius of every disc.
        disc_radiance: (K, 3) RGB radiance of each disc; background: (3,).

    Returns:
        pixels (H, 2H, 3) float32 and the true solid angle (K,) each disc covers on the grid.
    """
    width = 2 * height
    s = supersample
    fine = equirect_directions(height * s, width * s, dtype=torch.float64)  # (Hs, Ws, 3)
    cos_radius = math.cos(math.radians(radius_deg))
    pixels = background.double().expand(height, width, 3).clone()
    omega = equirect_row_solid_angles(height * s, width * s).view(-1, 1)
    solid_angles = []
    for centre, radiance in zip(centres.double(), disc_radiance.double(), strict=True):
        inside = ((fine @ centre) >= cos_radius).double()
        coverage = inside.view(height, s, width, s).mean(dim=(1, 3))
        pixels += coverage.unsqueeze(-1) * (radiance - background.double())
        solid_angles.append(float((inside * omega).sum()))
    return pixels.float(), torch.tensor(solid_angles, dtype=torch.float64)


def ramamoorthi_hanrahan_irradiance(
    coefficients: torch.Tensor, normals: torch.Tensor
) -> torch.Tensor:
    """Irradiance E(n) of eq. 13 of Ramamoorthi & Hanrahan (2001).

    Args:
        coefficients: (9, 3) SH coefficients L_lm per channel, in the order of ``sh_basis``.
        normals: (P, 3) unit normals.

    Returns:
        (P, 3) irradiance.
    """
    c1, c2, c3, c4, c5 = 0.429043, 0.511664, 0.743125, 0.886227, 0.247708
    L00, L1m1, L10, L11, L2m2, L2m1, L20, L21, L22 = coefficients.unbind(0)
    x, y, z = (t.unsqueeze(-1) for t in normals.unbind(-1))
    return (
        c1 * L22 * (x * x - y * y) + c3 * L20 * z * z + c4 * L00 - c5 * L20
        + 2 * c1 * (L2m2 * x * y + L21 * x * z + L2m1 * y * z)
        + 2 * c2 * (L11 * x + L1m1 * y + L10 * z)
    )  # fmt: skip


def sh_panorama(height: int, coefficients: torch.Tensor) -> torch.Tensor:
    """(H, 2H, 3) panorama whose radiance is sum_lm L_lm Y_lm, coefficients (9, 3)."""
    directions = equirect_directions(height, 2 * height, dtype=torch.float64)
    return (sh_basis(directions) @ coefficients.double()).float()


def spread_directions(
    count: int, min_separation_deg: float, generator: torch.Generator
) -> torch.Tensor:
    """``count`` random unit vectors at least ``min_separation_deg`` apart (rejection sampling)."""
    chosen: list[torch.Tensor] = []
    limit = math.cos(math.radians(min_separation_deg))
    while len(chosen) < count:
        candidate = torch.randn(3, generator=generator, dtype=torch.float64)
        candidate /= candidate.norm()
        if all(float(candidate @ c) < limit for c in chosen):
            chosen.append(candidate)
    return torch.stack(chosen)


def two_lamp_scene(directions: torch.Tensor) -> torch.Tensor:
    """A smooth test scene: a sky brighter upwards and two coloured lamps about 6 degrees wide.

    Args:
        directions: (..., 3) unit directions, world frame.

    Returns:
        (..., 3) float64 radiance.
    """
    d = directions.double()
    lamps = d.new_tensor([[0.55, 0.55, -0.63], [-0.75, 0.35, 0.56]])
    lamps = lamps / lamps.norm(dim=-1, keepdim=True)
    colours = d.new_tensor([[30.0, 24.0, 16.0], [6.0, 9.0, 14.0]])
    sky = 0.2 + 0.3 * d[..., 1:2].clamp_min(0.0) * d.new_tensor([0.6, 0.8, 1.0])
    glow = torch.exp(((d @ lamps.T) - 1.0) / 0.01)  # (..., 2)
    return sky + glow @ colours


def latlong_of(scene, height: int, supersample: int = 4) -> torch.Tensor:
    """(H, 2H, 3) float32 panorama of ``scene`` (directions -> radiance), each pixel the mean
    of supersample^2 samples weighted by their solid angles."""
    s = supersample
    fine = equirect_directions(height * s, 2 * height * s, dtype=torch.float64)
    omega = equirect_row_solid_angles(height * s, 2 * height * s).view(-1, 1, 1)
    weighted = (scene(fine) * omega).view(height, s, 2 * height, s, 3).sum(dim=(1, 3))
    return (weighted / omega.view(height, s).sum(1).view(-1, 1, 1)).float()


def reproject(
    panorama: torch.Tensor, projection: str, height: int, width: int, supersample: int = 4
) -> torch.Tensor:
    """A latlong panorama resampled into another layout of ``projections``.

    Each pixel is the mean of supersample^2 samples spread evenly over it, of those that fall
    inside the layout (on the disc, on a face), each read from the panorama by bilinear
    interpolation (wrapping round in azimuth); pixels with none are 0.

    Args:
        panorama: (H', 2H', 3) linear radiance, equirectangular.
        projection: the layout to make; height, width: its size in pixels.

    Returns:
        (height, width, 3) float32.
    """
    from lightfit_torch.frames import direction_to_uv
    from lightfit_torch.io.layouts import image_uv_to_direction

    s = supersample
    v = (torch.arange(height * s, dtype=torch.float64) + 0.5) / (height * s)
    u = (torch.arange(width * s, dtype=torch.float64) + 0.5) / (width * s)
    uv = torch.stack(torch.meshgrid(u, v, indexing="xy"), dim=-1)
    directions, valid = image_uv_to_direction(projection, uv)
    source = direction_to_uv(directions)
    h, w, _ = panorama.shape
    padded = torch.cat((panorama[:, -1:], panorama, panorama[:, :1]), dim=1)  # wrap in azimuth
    grid = torch.stack(
        ((source[..., 0] * w + 1.0) / (w + 2) * 2.0 - 1.0, source[..., 1] * 2.0 - 1.0), dim=-1
    )
    samples = torch.nn.functional.grid_sample(
        padded.double().permute(2, 0, 1)[None], grid[None], mode="bilinear",
        padding_mode="border", align_corners=False,
    )[0].permute(1, 2, 0)  # fmt: skip
    samples = samples * valid[..., None]
    total = samples.view(height, s, width, s, 3).sum(dim=(1, 3))
    count = valid.double().view(height, s, width, s).sum(dim=(1, 3))
    return (total / count.clamp_min(1.0)[..., None]).float()


# The stored layouts of the layout tests, at about a 64 x 128 latlong's resolution: discs of
# 128 pixels, cube faces of 32.
STORED_LAYOUTS = {
    "angular": (128, 128),
    "mirrorball": (128, 128),
    "mirrorball-photo": (128, 128),
    "cross-vertical": (128, 96),
    "cross-horizontal": (96, 128),
    "strip": (32, 192),
}


def write_auto_records(folder: Path) -> Path:
    """``lightfit fit --lights auto --max-error 0.01`` records of two small panoramas written
    into ``folder``: ``uniform.exr`` (the ambient alone, N = 0) and ``spot.exr`` (one bright
    spot on it, N = 1). Returns the JSON-lines file, ``folder / "auto.jsonl"``."""
    uniform = np.full((32, 64, 3), 0.5, np.float32)
    spot = uniform.copy()
    spot[10:12, 20:22] = 2000.0
    paths = [folder / "uniform.exr", folder / "spot.exr"]
    for path, pixels in zip(paths, (uniform, spot), strict=True):
        write_exr(path, pixels)
    options = FitOptions(n_lights="auto", max_error=0.01, readers=1)
    records = list(fit_files([str(p) for p in paths], options))
    assert [len(r["lights"]) for r in records] == [0, 1], records
    out = folder / "auto.jsonl"
    out.write_text("".join(dumps(r) + "\n" for r in records))
    return out
