import pytest
import torch

from lightfit_torch.model import shade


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
