import math

import pytest
import torch
from synthetic import (
    SAMPLE_FILES,
    disc_panorama,
    ramamoorthi_hanrahan_irradiance,
    sh_panorama,
)

from lightfit_torch.frames import fibonacci_sphere, probe_normals
from lightfit_torch.ibl import probe_radiance, probe_radiance_exact
from lightfit_torch.io import load_panorama


def _rel(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a - b).norm() / b.norm())


@pytest.mark.parametrize(
    ("shape", "pixel_tolerance"), [((16, 32), 5e-3), ((64, 128), 5e-4), ((512, 1024), 1e-5)]
)
def test_uniform_panorama_gives_uniform_probe_radiance(shape, pixel_tolerance) -> None:
    """Exactly c up to the pixel sampling of the cosine, which vanishes as pixels shrink."""
    normals = probe_normals(320)
    pano = torch.full((1, *shape, 3), 2.5)
    assert (probe_radiance_exact(pano, normals) - 2.5).abs().max() / 2.5 < pixel_tolerance
    assert (probe_radiance(pano, normals) - 2.5).abs().max() / 2.5 < max(pixel_tolerance, 1e-3)


def test_band_limited_panorama_matches_ramamoorthi_hanrahan() -> None:
    g = torch.Generator().manual_seed(3)
    coefficients = 0.3 * torch.randn(9, 3, generator=g, dtype=torch.float64)
    coefficients[0] = 2.0  # keeps the radiance positive
    pano = sh_panorama(256, coefficients)
    assert pano.min() > 0
    normals = probe_normals(320, dtype=torch.float64)
    expected = ramamoorthi_hanrahan_irradiance(coefficients, normals) / math.pi
    for got in (probe_radiance(pano[None], normals.float())[0].double(),
                probe_radiance_exact(pano[None], normals.float())[0].double()):  # fmt: skip
        assert ((got - expected).abs() / expected.abs()).max() < 5e-3
        assert _rel(got, expected) < 2e-3


def test_small_disc_acts_as_a_directional_light() -> None:
    centre = torch.nn.functional.normalize(torch.tensor([[0.3, 0.5, -0.8]]), dim=-1)
    pano, omega = disc_panorama(
        256, centre, 2.0, torch.tensor([[400.0, 300.0, 200.0]]), torch.zeros(3)
    )
    normals = probe_normals(320)
    got = probe_radiance(pano[None], normals)[0]
    irradiance = torch.tensor([400.0, 300.0, 200.0]) * float(omega[0]) / math.pi
    expected = torch.relu(normals @ centre[0]).unsqueeze(-1) * irradiance
    assert _rel(got, expected) < 2e-3


@pytest.mark.parametrize("path", SAMPLE_FILES[:4], ids=lambda p: p.name)
def test_cell_integration_agrees_with_the_exact_pixel_sum(path) -> None:
    pano = load_panorama(path)[None]
    normals = fibonacci_sphere(500)
    exact = probe_radiance_exact(pano, normals)
    approx = probe_radiance(pano, normals)
    assert _rel(approx, exact) < 5e-3
    assert float((approx - exact).abs().max() / exact.abs().max()) < 5e-3


def test_batch_and_odd_sizes() -> None:
    g = torch.Generator().manual_seed(0)
    panos = torch.rand(3, 50, 100, 3, generator=g)
    normals = probe_normals(80)
    batched = probe_radiance(panos, normals)
    for i in range(3):
        torch.testing.assert_close(batched[i], probe_radiance(panos[i : i + 1], normals)[0])
    assert _rel(batched, probe_radiance_exact(panos, normals)) < 5e-3
