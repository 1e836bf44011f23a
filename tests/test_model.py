import pytest
import torch

from lightfit_torch.errors import LightfitError
from lightfit_torch.fit import fit_lights
from lightfit_torch.frames import probe_normals
from lightfit_torch.model import DIRECTIONAL, LightModel, shade


def test_shade_matches_the_equation_term_by_term() -> None:
    g = torch.Generator().manual_seed(0)
    normals = torch.nn.functional.normalize(
        torch.randn(50, 3, generator=g, dtype=torch.float64), dim=-1
    )
    directions = torch.nn.functional.normalize(
        torch.randn(2, 3, 3, generator=g, dtype=torch.float64), dim=-1
    )
    radiance = torch.rand(2, 3, 3, generator=g, dtype=torch.float64)
    ambient = torch.rand(2, 3, generator=g, dtype=torch.float64)
    got = shade(normals, ambient, directions, radiance, ka=0.6)
    for b in range(2):
        for p in range(50):
            expected = 0.6 * ambient[b].clone()
            for k in range(3):
                expected += radiance[b, k] * max(0.0, float(normals[p] @ directions[b, k]))
            torch.testing.assert_close(got[b, p], expected)


@pytest.mark.parametrize("ka", [0.0, 1.0, 2.5])
def test_ambient_scales_with_ka_and_head_on_light_gives_its_radiance(ka: float) -> None:
    normals = torch.tensor([[0.0, 1.0, 0.0], [0.0, -1.0, 0.0]])
    out = shade(normals, torch.tensor([0.2, 0.3, 0.4]), torch.tensor([[0.0, 1.0, 0.0]]),
                torch.tensor([[1.0, 2.0, 3.0]]), ka)  # fmt: skip
    torch.testing.assert_close(
        out[0], ka * torch.tensor([0.2, 0.3, 0.4]) + torch.tensor([1.0, 2.0, 3.0])
    )
    torch.testing.assert_close(out[1], ka * torch.tensor([0.2, 0.3, 0.4]))


def test_shade_broadcasts_batch_dimensions_and_tensor_ka() -> None:
    normals = torch.nn.functional.normalize(torch.randn(20, 3), dim=-1)
    directions = torch.nn.functional.normalize(torch.randn(7, 4, 3), dim=-1)
    out = shade(normals, torch.rand(7, 3), directions, torch.rand(7, 4, 3), torch.tensor([1.0]))
    assert out.shape == (7, 20, 3)


def _cosine_power(normals: torch.Tensor, directions: torch.Tensor, shape: torch.Tensor):
    """A light model defined here only: lobes ``max(0, n . d) ** p`` with p = 1 + exp(q),
    q the model's one shape parameter per light (the solver has never heard of it)."""
    cosines = directions @ normals.T  # (..., N, P)
    lit = cosines > 0
    power = 1.0 + torch.exp(shape)  # (..., N, 1)
    # where, not relu: the derivative in p of 0 ** p would be 0 * log(0).
    return torch.where(lit, torch.where(lit, cosines, 1.0) ** power, 0.0)


COSINE_POWER = LightModel("cosine-power", _cosine_power, shape_size=1, shape_start=(0.0,))


def test_a_new_light_model_needs_its_lobe_function_only() -> None:
    generator = torch.Generator().manual_seed(3)
    normals = probe_normals(320, dtype=torch.float64)
    directions = torch.nn.functional.normalize(
        torch.tensor([[0.3, 0.9, -0.2], [-0.8, 0.1, 0.5]], dtype=torch.float64), dim=-1
    ).expand(4, 2, 3)
    shape = torch.log(torch.tensor([[[0.8], [2.5]]], dtype=torch.float64)).expand(4, 2, 1)
    radiance = 0.5 + torch.rand(4, 2, 3, generator=generator, dtype=torch.float64)
    ambient = 0.1 + 0.2 * torch.rand(4, 3, generator=generator, dtype=torch.float64)
    targets = COSINE_POWER.shade(normals, ambient, directions, radiance, shape)
    fit = fit_lights(targets, normals, 2, model=COSINE_POWER, backend="torch", keep=8)
    assert fit.backend == "torch" and fit.shape.shape == (4, 2, 1)
    assert float(fit.rel_rmse.max()) < 1e-6
    for b in range(4):
        match = (fit.directions[b] @ directions[b].T).argmax(dim=0)  # fitted light of each true
        torch.testing.assert_close(fit.directions[b, match], directions[b], atol=1e-5, rtol=0)
        torch.testing.assert_close(fit.shape[b, match], shape[b], atol=1e-4, rtol=0)
        torch.testing.assert_close(fit.radiance[b, match], radiance[b], rtol=1e-5, atol=0)
    with pytest.raises(LightfitError, match="default light model"):
        fit_lights(targets, normals, 2, model=COSINE_POWER, backend="native")


def test_the_default_model_is_shade() -> None:
    generator = torch.Generator().manual_seed(4)
    normals = probe_normals(80)
    directions = torch.nn.functional.normalize(torch.randn(3, 4, 3, generator=generator), dim=-1)
    radiance, ambient = torch.rand(3, 4, 3, generator=generator), torch.rand(3, 3)
    torch.testing.assert_close(
        DIRECTIONAL.shade(normals, ambient, directions, radiance, ka=0.7),
        shade(normals, ambient, directions, radiance, 0.7),
    )
