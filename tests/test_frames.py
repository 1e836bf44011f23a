import math

import pytest
import torch

from lightfit_torch import frames


def test_pixel_centres_map_to_their_uv() -> None:
    h, w = 8, 16
    uv = frames.direction_to_uv(frames.equirect_directions(h, w, dtype=torch.float64))
    expected_u = (torch.arange(w, dtype=torch.float64) + 0.5) / w
    expected_v = (torch.arange(h, dtype=torch.float64) + 0.5) / h
    torch.testing.assert_close(uv[..., 0], expected_u.expand(h, w))
    torch.testing.assert_close(uv[..., 1], expected_v.unsqueeze(1).expand(h, w))


@pytest.mark.parametrize(
    ("uv", "direction"),
    [
        ((0.5, 0.5), (0.0, 0.0, -1.0)),  # centre column looks at -Z
        ((0.75, 0.5), (1.0, 0.0, 0.0)),  # rightwards turns towards +X
        ((0.25, 0.5), (-1.0, 0.0, 0.0)),
        ((0.0, 0.5), (0.0, 0.0, 1.0)),  # the seam looks at +Z
        ((0.3, 0.0), (0.0, 1.0, 0.0)),  # top row is up
        ((0.3, 1.0), (0.0, -1.0, 0.0)),
    ],
)
def test_convention(uv: tuple[float, float], direction: tuple[float, float, float]) -> None:
    got = frames.uv_to_direction(torch.tensor(uv, dtype=torch.float64))
    torch.testing.assert_close(
        got, torch.tensor(direction, dtype=torch.float64), atol=1e-12, rtol=0
    )


def test_uv_round_trip_and_azimuth_elevation() -> None:
    d = torch.nn.functional.normalize(torch.randn(1000, 3, dtype=torch.float64), dim=-1)
    torch.testing.assert_close(frames.uv_to_direction(frames.direction_to_uv(d)), d)
    az_el = frames.direction_to_azimuth_elevation(d)
    torch.testing.assert_close(frames.azimuth_elevation_to_direction(az_el), d)
    assert az_el[:, 0].abs().max() <= math.pi and az_el[:, 1].abs().max() <= math.pi / 2
    # azimuth 0 at the centre column, +90 degrees at +X (u = 0.75)
    east = frames.direction_to_azimuth_elevation(torch.tensor([1.0, 0.0, 0.0]))
    torch.testing.assert_close(east, torch.tensor([math.pi / 2, 0.0]))


def test_solid_angles_sum_to_the_sphere() -> None:
    for h in (1, 7, 512):
        omega = frames.equirect_row_solid_angles(h, 2 * h)
        assert math.isclose(float(omega.sum()) * 2 * h, 4 * math.pi, rel_tol=1e-12)


@pytest.mark.parametrize("n_faces", [20, 80, 320, 1280])
def test_probe_normals_are_even_unit_face_centroids(n_faces: int) -> None:
    normals = frames.probe_normals(n_faces, dtype=torch.float64)
    assert normals.shape == (n_faces, 3)
    torch.testing.assert_close(normals.norm(dim=-1), torch.ones(n_faces, dtype=torch.float64))
    torch.testing.assert_close(
        normals.mean(dim=0), torch.zeros(3, dtype=torch.float64), atol=1e-12, rtol=0
    )
    vertices, faces = frames.icosphere(round(math.log(n_faces / 20, 4)))
    assert faces.shape == (n_faces, 3) and vertices.shape[0] == n_faces // 2 + 2


def test_probe_normals_rejects_other_counts() -> None:
    with pytest.raises(ValueError, match="20 \\* 4\\*\\*k"):
        frames.probe_normals(100)


def test_tangent_basis_is_orthonormal_everywhere() -> None:
    d = torch.cat(
        (torch.nn.functional.normalize(torch.randn(500, 3, dtype=torch.float64), dim=-1),
         torch.eye(3, dtype=torch.float64), -torch.eye(3, dtype=torch.float64))
    )  # fmt: skip
    t1, t2 = frames.tangent_basis(d)
    for a, b in ((t1, d), (t2, d), (t1, t2)):
        assert (a * b).sum(-1).abs().max() < 1e-12
    torch.testing.assert_close(torch.linalg.cross(t1, t2), d)


def test_fibonacci_sphere_is_even() -> None:
    points = frames.fibonacci_sphere(2000, dtype=torch.float64)
    torch.testing.assert_close(points.norm(dim=-1), torch.ones(2000, dtype=torch.float64))
    assert points.mean(dim=0).norm() < 1e-3
