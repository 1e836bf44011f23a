"""The dense error: even normals, exact against targets the model made, and the probe's truth."""

import math

import torch

from lightfit_torch.dense import DENSE_POINTS, dense_normals, dense_rel_rmse
from lightfit_torch.ibl import probe_radiance
from lightfit_torch.model import shade


def test_the_dense_normals_are_even_unit_vectors():
    normals = dense_normals(torch.float64)
    assert normals.shape == (DENSE_POINTS, 3) == (2562, 3)
    torch.testing.assert_close(normals.norm(dim=1), torch.ones(DENSE_POINTS, dtype=torch.float64))
    # Even: the mean is the origin and the nearest-neighbour spacing varies by less than 2x.
    assert normals.mean(dim=0).abs().max() < 1e-12
    gaps = torch.cdist(normals, normals).fill_diagonal_(math.inf).min(dim=1).values
    assert gaps.max() < 1.3 * gaps.min()


def test_lights_scored_on_their_own_shading_have_no_error_and_others_have_the_exact_one():
    normals = dense_normals(torch.float64)
    ambient = torch.tensor([[0.2, 0.3, 0.4]], dtype=torch.float64)
    directions = torch.nn.functional.normalize(torch.tensor([[[1.0, 2.0, -0.5]]]).double(), dim=-1)
    radiance = torch.tensor([[[3.0, 2.0, 1.0]]], dtype=torch.float64)
    truth = shade(normals, ambient, directions, radiance)
    assert dense_rel_rmse(truth, ambient, directions, radiance).item() == 0.0
    # Ambient only against that truth: ||sum S max(0, n.d)|| / ||truth||, computed directly.
    lobe = shade(normals, torch.zeros_like(ambient), directions, radiance)
    expected = (lobe.square().sum() / truth.square().sum()).sqrt()
    none = torch.zeros(1, 0, 3, dtype=torch.float64)
    got = dense_rel_rmse(truth, ambient, none, none)
    torch.testing.assert_close(got, expected.reshape(1))


def test_a_uniform_panorama_is_its_ambient_on_the_dense_normals():
    panorama = torch.full((1, 64, 128, 3), 2.0)
    truth = probe_radiance(panorama, dense_normals())
    none = torch.zeros(1, 0, 3)
    error = dense_rel_rmse(truth, torch.full((1, 3), 2.0), none, none)
    # The probe step's accuracy on a 64 x 128 grid (its hemisphere integration), in float32.
    assert error.item() < 2e-4
