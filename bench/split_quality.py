"""The split into sources and a residual environment (``lightfit_torch.split``), measured.

    python bench/split_quality.py [PATH ...] [--rotations K --seed S] [--lights 4]

PATHs default to examples/hdri. For every panorama, and for K random rotations of each (the
panorama resampled, views no rule was tuned on), prints as one JSON object:

- residual mode: the sources found, their share of the diffuse light, the dense error of
  lights + IBL(residual) against the true IBL (the lights computed from the removed pixels,
  as the split makes them, and fitted by the batched solver to the IBL of what was removed,
  the other way), and of lights + the residual's ``ambient_sh``;
- the paper's mode at ``--lights`` N: the dense error of the fitted ambient + lights, and of
  the lights + the ``ambient_sh`` of what they leave;
- seconds per split (one thread), against the probe step of the same file.

All errors are ``||prediction - truth|| / ||truth||`` on ``dense.dense_normals()``, the truth
the probe step's IBL of the panorama as read (the view resampled, for rotations).
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _targets import random_rotations  # noqa: E402

from lightfit_torch.dense import ambient_sh, dense_normals  # noqa: E402
from lightfit_torch.fit import fit_lights  # noqa: E402
from lightfit_torch.frames import (  # noqa: E402
    direction_to_uv,
    equirect_directions,
    luminance,
    probe_normals,
    sh_basis,
)
from lightfit_torch.ibl import probe_radiance  # noqa: E402
from lightfit_torch.io import load_panorama  # noqa: E402
from lightfit_torch.limits import FITTING_FACES  # noqa: E402
from lightfit_torch.model import shade  # noqa: E402
from lightfit_torch.split import split_panorama  # noqa: E402

SAMPLES = Path(__file__).resolve().parents[1] / "examples" / "hdri"


def rotated(pixels: torch.Tensor, rotation: torch.Tensor) -> torch.Tensor:
    """The panorama turned by ``rotation`` (3, 3): the new view at d shows the old at R^T d,
    read by bilinear interpolation (wrapping round in azimuth)."""
    height, width, _ = pixels.shape
    directions = equirect_directions(height, width, dtype=torch.float64) @ rotation
    uv = direction_to_uv(directions)
    padded = torch.cat((pixels[:, -1:], pixels, pixels[:, :1]), dim=1).double()
    grid = torch.stack(
        ((uv[..., 0] * width + 1.0) / (width + 2) * 2.0 - 1.0, uv[..., 1] * 2.0 - 1.0), dim=-1
    )
    out = torch.nn.functional.grid_sample(
        padded.permute(2, 0, 1)[None], grid[None], mode="bilinear", padding_mode="border",
        align_corners=False,
    )  # fmt: skip
    return out[0].permute(1, 2, 0).float()


def _relative(prediction: torch.Tensor, truth: torch.Tensor) -> float:
    return float((prediction - truth).norm() / truth.norm())


def measure(pixels: torch.Tensor, n_lights: int) -> dict:
    normals = dense_normals(torch.float64)
    truth = probe_radiance(pixels[None], normals)[0].double()
    start = time.perf_counter()
    split = split_panorama(pixels)
    seconds = time.perf_counter() - start
    start = time.perf_counter()
    probe_radiance(pixels[None], probe_normals(FITTING_FACES))
    probe_seconds = time.perf_counter() - start
    residual = probe_radiance(split.residual[None], normals)[0].double()
    if split.sources:
        directions = torch.stack([s.direction for s in split.sources])
        rgb = torch.stack([s.rgb for s in split.sources])
    else:
        directions = rgb = torch.zeros(0, 3, dtype=torch.float64)
    zero = torch.zeros(3, dtype=torch.float64)
    lights = shade(normals, zero, directions, rgb, 0.0)
    basis = sh_basis(normals)

    targets = probe_radiance(pixels[None], probe_normals(FITTING_FACES))
    # The other way to the lights: the batched solver fitted (ambient off) to the IBL of what
    # the split removed, as many lights as sources; the split computes them from the pixels.
    fitted_dense = None
    if split.sources:
        removed = targets - probe_radiance(split.residual[None], probe_normals(FITTING_FACES))
        refit = fit_lights(
            removed, probe_normals(FITTING_FACES), len(split.sources), ka=0.0,
            dense_targets=(truth - residual)[None].float(),
        )  # fmt: skip
        refit_lights = shade(
            normals, zero, refit.directions[0].double(), refit.radiance[0].double(), 0.0
        )
        fitted_dense = _relative(refit_lights + residual, truth)
    fit = fit_lights(targets, probe_normals(FITTING_FACES), n_lights, dense_targets=truth[None])
    paper_lights = shade(normals, zero, fit.directions[0].double(), fit.radiance[0].double(), 0.0)
    paper = paper_lights + fit.ambient[0].double()
    paper_sh = paper_lights + basis @ ambient_sh(truth - paper_lights, normals)
    return {
        "sources": len(split.sources),
        "angles_deg": [round(s.angle_deg, 2) for s in split.sources],
        "clipped": sum(s.clipped for s in split.sources),
        "light_share": float(luminance(lights).sum() / luminance(truth).sum()),
        "residual_dense": _relative(lights + residual, truth),
        "residual_fitted_dense": fitted_dense,
        "residual_sh_dense": _relative(lights + basis @ ambient_sh(residual, normals), truth),
        "paper_dense": _relative(paper, truth),
        "paper_sh_dense": _relative(paper_sh, truth),
        "split_seconds": seconds,
        "probe_seconds": probe_seconds,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("paths", nargs="*", type=Path)
    parser.add_argument("--rotations", type=int, default=0)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--lights", type=int, default=4)
    args = parser.parse_args()
    torch.set_num_threads(1)
    files = args.paths or sorted(SAMPLES.glob("*.exr"))
    rotations = random_rotations(args.rotations, torch.Generator().manual_seed(args.seed))
    rows = []
    for path in files:
        pixels = load_panorama(path)
        rows.append({"file": path.name, "rotation": None, **measure(pixels, args.lights)})
        for index, rotation in enumerate(rotations):
            view = rotated(pixels, rotation)
            rows.append({"file": path.name, "rotation": index, **measure(view, args.lights)})

    def worst(key: str) -> float:
        return max(row[key] for row in rows)

    summary = {
        "views": len(rows),
        "worst_residual_dense": worst("residual_dense"),
        "worst_residual_fitted_dense": max(
            (r["residual_fitted_dense"] for r in rows if r["residual_fitted_dense"] is not None),
            default=None,
        ),
        "views_computed_at_least_as_good": sum(
            r["residual_fitted_dense"] is None or r["residual_dense"] <= r["residual_fitted_dense"]
            for r in rows
        ),
        "worst_residual_sh_dense": worst("residual_sh_dense"),
        "worst_paper_sh_dense": worst("paper_sh_dense"),
        "views_residual_within_0.5%": sum(r["residual_dense"] <= 0.005 for r in rows),
        "views_residual_sh_within_3%": sum(r["residual_sh_dense"] <= 0.03 for r in rows),
        "views_paper_sh_within_3%": sum(r["paper_sh_dense"] <= 0.03 for r in rows),
        "median_split_seconds": statistics.median(r["split_seconds"] for r in rows),
        "median_probe_seconds": statistics.median(r["probe_seconds"] for r in rows),
    }
    print(json.dumps({"lights": args.lights, "summary": summary, "views": rows}, indent=1))


if __name__ == "__main__":
    main()
