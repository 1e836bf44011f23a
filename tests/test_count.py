"""The fewest lights that meet a dense error target (``count``): known answers."""

from __future__ import annotations

import math

import pytest
import torch
from synthetic import disc_panorama, sh_panorama, spread_directions

from lightfit_torch.count import ambient_only, fit_light_count
from lightfit_torch.dense import dense_normals, dense_rel_rmse
from lightfit_torch.errors import LightfitError
from lightfit_torch.frames import probe_normals
from lightfit_torch.ibl import probe_radiance, probe_radiance_exact

NORMALS = probe_normals(320)
DISC_COUNTS = (1, 2, 3, 4, 5, 6)
BACKGROUND = torch.tensor([0.20, 0.25, 0.30])


def _discs(n_discs: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """A panorama of small discs; their centres (K, 3) and the lights they stand for (K, 3)."""
    g = torch.Generator().manual_seed(200 + n_discs)
    centres = spread_directions(n_discs, 40.0, g).float()
    disc_radiance = 200.0 + 400.0 * torch.rand(n_discs, 3, generator=g)
    pixels, omega = disc_panorama(128, centres, 2.0, disc_radiance, BACKGROUND)
    return pixels, centres, disc_radiance.double() * omega.unsqueeze(-1) / math.pi


def _targets(pixels: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    return probe_radiance(pixels, NORMALS), probe_radiance(pixels, dense_normals())


def test_discs_give_one_light_each_and_a_uniform_panorama_none() -> None:
    cases = [_discs(k) for k in DISC_COUNTS]
    uniform = torch.full((128, 256, 3), 0.7)
    pixels = torch.stack([pixels for pixels, _, _ in cases] + [uniform])
    targets, dense = _targets(pixels)
    counted = fit_light_count(targets, NORMALS, dense, max_error=0.01)
    for (_, centres, lights), got in zip(cases, counted, strict=False):
        n_discs = centres.shape[0]
        assert got.n_lights == n_discs and got.met, got.error_by_lights
        assert len(got.error_by_lights) == n_discs + 1
        assert min(got.error_by_lights[:-1]) > 0.01 >= got.error_by_lights[-1]
        for k in range(n_discs):
            cosines = got.directions.double() @ centres[k].double()
            match = int(cosines.argmax())
            assert math.degrees(math.acos(min(1.0, float(cosines[match])))) < 1.0
            error = (got.radiance[match].double() - lights[k]).abs() / lights[k]
            assert float(error.max()) < 0.03, (n_discs, k, error)
    none = counted[-1]
    assert none.n_lights == 0 and none.met and none.iterations == 0
    assert len(none.error_by_lights) == 1 and none.error_by_lights[0] < 1e-3
    torch.testing.assert_close(none.ambient, torch.full((3,), 0.7), rtol=1e-3, atol=0.0)


def test_a_band_limited_panorama_stops_where_the_error_is_met() -> None:
    """Smooth light: the curve falls, the count stops at its first point at or below the target,
    and the error it reports is the chosen lights' against the pixel-level IBL."""
    g = torch.Generator().manual_seed(7)
    coefficients = 0.3 * torch.randn(9, 3, generator=g)
    coefficients[0] = 2.0
    pixels = sh_panorama(64, coefficients).clamp_min(0.0)[None]
    targets, dense = _targets(pixels)
    max_error = 0.02
    (got,) = fit_light_count(targets, NORMALS, dense, max_error=max_error, max_lights=8)
    curve = got.error_by_lights
    assert got.met and 1 <= got.n_lights == len(curve) - 1
    assert all(e > max_error for e in curve[:-1]) and curve[-1] <= max_error
    assert all(b <= a * 1.01 for a, b in zip(curve, curve[1:], strict=False))
    truth = probe_radiance_exact(pixels.double(), dense_normals(torch.float64))
    exact = dense_rel_rmse(
        truth, got.ambient[None].double(), got.directions[None].double(),
        got.radiance[None].double(),
    )  # fmt: skip
    assert float(exact) == pytest.approx(got.rel_rmse_dense, rel=0.01)


def test_a_target_out_of_reach_gives_max_lights_and_not_met() -> None:
    pixels, _, _ = _discs(3)
    targets, dense = _targets(pixels[None])
    (got,) = fit_light_count(targets, NORMALS, dense, max_error=0.01, max_lights=2)
    assert got.n_lights == 2 and not got.met and len(got.error_by_lights) == 3
    assert got.rel_rmse_dense == got.error_by_lights[-1] > 0.01
    assert got.fields() == {"max_error": 0.01, "met": False, "error_by_lights": got.error_by_lights}


def test_the_ambient_alone_is_the_least_squares_one() -> None:
    targets = torch.rand(3, 320, 3, generator=torch.Generator().manual_seed(1))
    torch.testing.assert_close(ambient_only(targets, 2.0), targets.mean(dim=1) / 2.0)
    assert float(ambient_only(targets, 0.0).abs().max()) == 0.0


@pytest.mark.parametrize(
    ("max_error", "max_lights", "message"),
    [(0.0, 4, "max_error in"), (1.0, 4, "max_error in"), (0.1, 0, "max_lights from 1 to 32"),
     (0.1, 33, "max_lights from 1 to 32")],
)  # fmt: skip
def test_bad_targets_are_refused(max_error: float, max_lights: int, message: str) -> None:
    targets = torch.ones(1, 320, 3)
    dense = torch.ones(1, dense_normals().shape[0], 3)
    with pytest.raises(LightfitError, match=message):
        fit_light_count(targets, NORMALS, dense, max_error, max_lights)
