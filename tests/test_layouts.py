import math

import pytest
import torch

from lightfit_torch.io import layouts as projections

SHAPES = {
    "latlong": (32, 64),
    "angular": (48, 48),
    "mirrorball": (48, 48),
    "mirrorball-photo": (48, 48),
    "cross-vertical": (64, 48),
    "cross-horizontal": (48, 64),
    "strip": (16, 96),
}


# Odd sizes put a pixel centre on a disc's centre and axes, and cut the rim otherwise.
ODD_SHAPES = {**SHAPES, "angular": (37, 37), "mirrorball": (37, 37), "mirrorball-photo": (5, 5)}


@pytest.mark.parametrize("projection", projections.PROJECTIONS)
@pytest.mark.parametrize("shapes", [SHAPES, ODD_SHAPES])
def test_solid_angles_sum_to_the_sphere(projection: str, shapes: dict) -> None:
    h, w = shapes[projection]
    directions, omega = projections.pixel_geometry(projection, h, w)
    assert directions.shape == (h, w, 3) and omega.shape == (h, w)
    assert float(omega.min()) >= 0.0
    assert abs(float(omega.sum()) / (4 * math.pi) - 1.0) < 1e-12
    torch.testing.assert_close(directions.norm(dim=-1), torch.ones(h, w, dtype=torch.float64))


@pytest.mark.parametrize("projection", ["angular", "mirrorball"])
def test_disc_solid_angles_match_a_fine_integration(projection: str) -> None:
    """Each pixel's solid angle against the Jacobian integrated on 200 x 200 sub-pixels."""
    size, fine = 12, 200
    _, omega = projections.pixel_geometry(projection, size, size)
    xs = (torch.arange(size * fine, dtype=torch.float64) + 0.5) / (size * fine) * 2.0 - 1.0
    x, y = torch.meshgrid(xs, -xs, indexing="xy")
    r = torch.hypot(x, y)
    if projection == "angular":  # d omega = pi sin(pi r) / r dA
        jacobian = math.pi * torch.sin(math.pi * r) / r
    else:  # the mirror ball is equal-area: d omega = 4 dA
        jacobian = torch.full_like(r, 4.0)
    jacobian = torch.where(r <= 1.0, jacobian, 0.0)
    expected = jacobian.view(size, fine, size, fine).mean(dim=(1, 3)) * (2.0 / size) ** 2
    # The sub-pixel sum resolves the rim to about a sub-pixel's share of a rim pixel.
    assert float((omega - expected).abs().max()) < 2e-3 * float(omega.max())
    inner = torch.hypot(
        *torch.meshgrid(xs[fine // 2 :: fine], xs[fine // 2 :: fine], indexing="xy")
    )
    far_from_rim = inner < 1.0 - 2.0 / size
    torch.testing.assert_close(omega[far_from_rim], expected[far_from_rim], rtol=1e-4, atol=0)


def test_cube_face_solid_angles_are_exact() -> None:
    """A 1-pixel face is a sixth of the sphere; 2 x 2 faces have four equal quarters."""
    _, omega = projections.pixel_geometry("strip", 1, 6)
    torch.testing.assert_close(omega, torch.full((1, 6), 4 * math.pi / 6, dtype=torch.float64))
    _, omega = projections.pixel_geometry("strip", 2, 12)
    torch.testing.assert_close(omega, torch.full((2, 12), 4 * math.pi / 24, dtype=torch.float64))


def test_blocks_of_rows_match_the_whole() -> None:
    for projection in projections.PROJECTIONS:
        h, w = SHAPES[projection]
        directions, omega = projections.pixel_geometry(projection, h, w)
        part_directions, part_omega = projections.pixel_geometry(projection, h, w, 5, 7)
        torch.testing.assert_close(part_directions, directions[5:12], rtol=0, atol=1e-15)
        torch.testing.assert_close(part_omega, omega[5:12], rtol=0, atol=1e-15)


@pytest.mark.parametrize("projection", ["angular", "mirrorball", "mirrorball-photo"])
def test_disc_centre_looks_forward_and_rim_back(projection: str) -> None:
    directions, omega = projections.pixel_geometry(projection, 33, 33)
    torch.testing.assert_close(
        directions[16, 16], torch.tensor([0.0, 0.0, -1.0], dtype=torch.float64)
    )
    uv = torch.tensor([[1.0, 0.5], [0.5, 0.0], [0.0, 0.5], [0.5, 1.0]], dtype=torch.float64)
    rim, valid = projections.image_uv_to_direction(projection, uv)
    assert bool(valid.all())
    torch.testing.assert_close(rim, torch.tensor([[0.0, 0.0, 1.0]] * 4, dtype=torch.float64))
    # Half way out from the centre: angular 90 degrees from forward; image right is +X
    # (mirrored in the raw photograph), image up is +Y.
    half = 0.5 if projection == "angular" else math.sqrt(0.5)
    uv = torch.tensor([[0.5 + half / 2, 0.5], [0.5, 0.5 - half / 2]], dtype=torch.float64)
    side, _ = projections.image_uv_to_direction(projection, uv)
    right = -1.0 if projection == "mirrorball-photo" else 1.0
    expected = torch.tensor([[right, 0.0, 0.0], [0.0, 1.0, 0.0]], dtype=torch.float64)
    torch.testing.assert_close(side, expected, rtol=0, atol=1e-12)
    corner, valid = projections.image_uv_to_direction(projection, torch.zeros(1, 2))
    assert not bool(valid.any())
    assert float(omega[0, 0]) == 0.0


@pytest.mark.parametrize(
    ("projection", "faces"),
    [
        ("cross-vertical", {(1, 0): "+Y", (0, 1): "-X", (1, 1): "-Z", (2, 1): "+X",
                            (1, 2): "-Y", (1, 3): "+Z"}),
        ("cross-horizontal", {(1, 0): "+Y", (0, 1): "-X", (1, 1): "-Z", (2, 1): "+X",
                              (3, 1): "+Z", (1, 2): "-Y"}),
        ("strip", {(0, 0): "+X", (1, 0): "-X", (2, 0): "+Y", (3, 0): "-Y", (4, 0): "-Z",
                   (5, 0): "+Z"}),
    ],
)  # fmt: skip
def test_every_cube_face_maps_to_its_axis(projection: str, faces: dict) -> None:
    axes = {"+X": (1, 0, 0), "-X": (-1, 0, 0), "+Y": (0, 1, 0), "-Y": (0, -1, 0),
            "+Z": (0, 0, 1), "-Z": (0, 0, -1)}  # fmt: skip
    size = 5  # odd: a pixel centre at each face's centre
    columns, rows = {"cross-vertical": (3, 4), "cross-horizontal": (4, 3), "strip": (6, 1)}[
        projection
    ]
    directions, omega = projections.pixel_geometry(projection, rows * size, columns * size)
    for row in range(rows):
        for column in range(columns):
            centre = directions[row * size + size // 2, column * size + size // 2]
            face_omega = omega[row * size : (row + 1) * size, column * size : (column + 1) * size]
            if (column, row) in faces:
                expected = torch.tensor(axes[faces[(column, row)]], dtype=torch.float64)
                torch.testing.assert_close(centre, expected)
                assert abs(float(face_omega.sum()) - 4 * math.pi / 6) < 1e-12
            else:
                assert float(face_omega.abs().max()) == 0.0


def test_cross_faces_join_up() -> None:
    """Neighbouring pixels across a face's seam in the cross look in nearly equal directions."""
    size = 32
    directions, _ = projections.pixel_geometry("cross-vertical", 4 * size, 3 * size)
    step = 2.5 * math.pi / 2 / size  # a little over a pixel's angle at the seam
    for (r0, c0), (r1, c1) in [
        ((size - 1, size + 5), (size, size + 5)),  # +Y above -Z
        ((2 * size - 1, size + 5), (2 * size, size + 5)),  # -Z above -Y
        ((3 * size - 1, size + 5), (3 * size, size + 5)),  # -Y above +Z
        ((size + 5, size - 1), (size + 5, size)),  # -X left of -Z
        ((size + 5, 2 * size - 1), (size + 5, 2 * size)),  # -Z left of +X
    ]:
        angle = torch.acos((directions[r0, c0] @ directions[r1, c1]).clamp(-1, 1))
        assert float(angle) < step


@pytest.mark.parametrize("projection", projections.PROJECTIONS)
def test_image_uv_round_trip(projection: str) -> None:
    h, w = SHAPES[projection]
    directions, omega = projections.pixel_geometry(projection, h, w)
    uv = projections.direction_to_image_uv(projection, directions[omega > 0])
    ys, xs = torch.nonzero(omega > 0, as_tuple=True)
    expected = torch.stack(((xs.double() + 0.5) / w, (ys.double() + 0.5) / h), dim=-1)
    inside = directions[omega > 0][:, 2] < 0.999  # the rim of a disc is a single direction
    torch.testing.assert_close(uv[inside], expected[inside], rtol=0, atol=1e-9)
    back, valid = projections.image_uv_to_direction(projection, expected)
    assert bool(valid[inside].all())  # (a rim pixel's centre may lie beyond the rim)
    torch.testing.assert_close(back[valid], directions[omega > 0][valid], rtol=0, atol=1e-9)


@pytest.mark.parametrize(
    ("shape", "expected"),
    [((64, 128), "latlong"), ((64, 48), "cross-vertical"), ((48, 64), "cross-horizontal"),
     ((16, 96), "strip")],
)  # fmt: skip
def test_auto_decides_by_unambiguous_shapes(shape: tuple[int, int], expected: str) -> None:
    assert projections.resolve_projection("auto", *shape) == expected


def test_bad_shapes_say_why() -> None:
    with pytest.raises(ValueError, match="--projection angular or --projection mirrorball"):
        projections.resolve_projection("auto", 64, 64)
    with pytest.raises(ValueError, match="not a shape"):
        projections.resolve_projection("auto", 64, 100)
    with pytest.raises(ValueError, match=r"3 x 4 square faces"):
        projections.resolve_projection("cross-vertical", 400, 301)
    with pytest.raises(ValueError, match="needs a square"):
        projections.resolve_projection("angular", 64, 128)
    with pytest.raises(ValueError, match="W = 2 H"):
        projections.resolve_projection("latlong", 64, 64)
    with pytest.raises(ValueError, match="unknown projection"):
        projections.resolve_projection("fisheye", 64, 64)
