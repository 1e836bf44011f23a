import math
import re

import pytest
import torch
from synthetic import (
    SAMPLE_FILES,
    STORED_LAYOUTS,
    disc_panorama,
    latlong_of,
    ramamoorthi_hanrahan_irradiance,
    reproject,
    sh_panorama,
    two_lamp_scene,
)

from lightfit_torch import ibl, native
from lightfit_torch.dense import dense_normals
from lightfit_torch.frames import fibonacci_sphere, probe_normals, uv_to_direction
from lightfit_torch.ibl import (
    DEFAULT_CELLS,
    MomentAccumulator,
    direction_moments,
    probe_radiance,
    probe_radiance_exact,
    probe_radiance_from_moments,
)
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


def _hdr_panorama(shape: tuple[int, int], seed: int = 1) -> torch.Tensor:
    """(1, H, W, 3) radiance over five decades."""
    g = torch.Generator().manual_seed(seed)
    return 10.0 ** (5.0 * torch.rand(1, *shape, 3, generator=g) - 2.0)


def _assert_same_moments(got: torch.Tensor, expected: torch.Tensor) -> None:
    """Equal to float rounding: the sums are only grouped differently."""
    scale = float(expected.abs().max())
    torch.testing.assert_close(got, expected, rtol=2e-6, atol=2e-6 * scale)


@pytest.mark.parametrize(
    ("shape", "cells"),
    [((256, 512), DEFAULT_CELLS), ((50, 100), DEFAULT_CELLS), ((48, 96), (20, 30))],
    ids=["cells-divide", "cells-are-pixels", "cells-do-not-divide"],
)
@pytest.mark.parametrize("block_rows", [1, 32, 37, 10_000])
def test_moments_of_row_blocks_equal_the_whole_image(shape, cells, block_rows) -> None:
    pano = _hdr_panorama(shape)
    accumulator = MomentAccumulator(*shape, cells)
    planes = pano[0].permute(2, 0, 1)
    for top in range(0, shape[0], block_rows):
        accumulator.add(planes[:, top : top + block_rows].numpy(), top)
    _assert_same_moments(accumulator.moments()[None], direction_moments(pano, cells))


@pytest.mark.parametrize("cells", [DEFAULT_CELLS, (20, 30)])
def test_moments_of_column_blocks_in_any_order_equal_the_whole_image(cells) -> None:
    pano = _hdr_panorama((48, 96), seed=2)
    accumulator = MomentAccumulator(48, 96, cells)
    planes = pano[0].permute(2, 0, 1).contiguous()
    for left in reversed(range(0, 96, 13)):
        accumulator.add(planes[:, :, left : left + 13], 0, left)
    _assert_same_moments(accumulator.moments()[None], direction_moments(pano, cells))


def test_moments_of_a_batch_and_in_float64() -> None:
    panos = torch.cat([_hdr_panorama((32, 64), seed) for seed in range(3)]).double()
    batched = direction_moments(panos)
    assert batched.dtype == torch.float64 and batched.shape == (3, 32 * 64, 3, 3)
    for i in range(3):
        torch.testing.assert_close(batched[i], direction_moments(panos[i : i + 1])[0])


def test_moments_are_flux_weighted_directions() -> None:
    """One lit pixel: its cell's moment is L omega l, every other cell's is zero."""
    pano = torch.zeros(1, 64, 128, 3)
    pano[0, 20, 77] = torch.tensor([1.0, 2.0, 3.0])
    moments = direction_moments(pano, (16, 32))[0]  # cells of 4 x 4 pixels
    omega = float(ibl.equirect_row_solid_angles(64, 128)[20])
    direction = uv_to_direction(torch.tensor([(77.5) / 128, 20.5 / 64], dtype=torch.float64))
    cell = (20 // 4) * 32 + 77 // 4
    expected = torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64)[:, None] * omega * direction
    torch.testing.assert_close(moments[cell].double(), expected, rtol=1e-6, atol=0)
    assert torch.nonzero(moments.abs().sum(dim=(1, 2))).flatten().tolist() == [cell]


def test_probe_radiance_from_streamed_moments_equals_the_whole_image() -> None:
    pano = _hdr_panorama((256, 512), seed=4)
    accumulator = MomentAccumulator(256, 512)
    planes = pano[0].permute(2, 0, 1)
    for top in range(0, 256, 37):
        accumulator.add(planes[:, top : top + 37], top)
    normals = probe_normals(320)
    streamed = probe_radiance_from_moments(accumulator.moments()[None], 256, 512, normals)
    torch.testing.assert_close(streamed, probe_radiance(pano, normals), rtol=1e-6, atol=0)


def test_probe_radiance_from_moments_checks_shapes() -> None:
    moments = direction_moments(_hdr_panorama((32, 64)))
    with pytest.raises(ValueError, match=r"expected moments of shape \(B, 8192, 3, 3\)"):
        probe_radiance_from_moments(moments, 64, 128, probe_normals(20))
    with pytest.raises(ValueError, match=r"expected normals of shape \(P, 3\)"):
        probe_radiance_from_moments(moments, 32, 64, torch.ones(20, 4))


def test_terminator_split_matches_sampling_every_cell() -> None:
    """Lit: all 5 x 5 samples of the cell face the normal; crossed: some do, some do not."""
    h, w, grid = 24, 48, (8, 16)
    g = torch.Generator().manual_seed(5)
    normals = torch.nn.functional.normalize(torch.randn(40, 3, generator=g), dim=-1)
    lit, crossed = ibl.terminator_split(h, w, grid, normals)
    edges = torch.linspace(0.0, 1.0, 5, dtype=torch.float64)
    v = (torch.arange(grid[0], dtype=torch.float64)[:, None] + edges) / grid[0]  # (rows, 5)
    u = (torch.arange(grid[1], dtype=torch.float64)[:, None] + edges) / grid[1]  # (cols, 5)
    uv = torch.stack(torch.broadcast_tensors(u[None, :, None, :], v[:, None, :, None]), dim=-1)
    samples = uv_to_direction(uv).reshape(grid[0] * grid[1], 25, 3)
    dots = torch.einsum("pk,csk->pcs", normals.double(), samples)
    assert torch.equal(lit, (dots > 0).all(-1))
    assert torch.equal(crossed, ~lit & (dots > 0).any(-1))


@pytest.mark.skipif(not native.available(), reason="the compiled library is unavailable")
@pytest.mark.parametrize(
    ("shape", "cells", "normals"),
    [
        ((512, 1024), DEFAULT_CELLS, probe_normals(1280)),
        ((512, 1024), DEFAULT_CELLS, dense_normals()),
        ((37, 70), DEFAULT_CELLS, fibonacci_sphere(101)),  # grid clipped to the image, odd
        (
            (24, 48),
            (8, 16),
            fibonacci_sphere(40)[torch.randperm(40, generator=torch.Generator().manual_seed(5))],
        ),
    ],
    ids=["1280", "dense", "odd", "coarse"],
)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_the_compiled_probe_step_equals_the_torch_operator(shape, cells, normals, dtype) -> None:
    """Problem by problem, on real moments and on signed random ones (cells of every sign on
    both sides of every terminator), to the rounding of the moments' dtype: the torch
    operator's crossed products are in that dtype, the compiled ones in float64, so they
    differ by at most a few hundred roundings of the flux they sum."""
    h, w = shape
    grid = ibl._grid_shape(h, w, cells)
    pano = _hdr_panorama((h, w), seed=3).to(dtype)
    g = torch.Generator().manual_seed(11)
    moments = torch.cat((
        direction_moments(pano, cells),
        torch.randn(2, grid[0] * grid[1], 3, 3, generator=g, dtype=torch.float64).to(dtype),
    ))  # fmt: skip
    operator = ibl._probe_operator(h, w, grid, normals.to(dtype), dtype, torch.device("cpu"))
    compiled, reference = operator.native_product(moments), operator.torch_product(moments)
    assert compiled.dtype == reference.dtype == torch.float64
    flux = moments.double().abs().sum(dim=(1, 3)) / math.pi  # (B, 3c): bounds every |term|
    bound = 256 * torch.finfo(dtype).eps * flux[:, None, :]
    assert bool(((compiled - reference).abs() <= bound).all())
    assert compiled.abs().max() > 1e-3 * flux.max()  # not trivially zero


@pytest.mark.skipif(not native.available(), reason="the compiled library is unavailable")
@pytest.mark.parametrize(
    ("shape", "cells", "block"),
    [
        ((512, 1024), DEFAULT_CELLS, (37, 1024)),
        ((50, 100), DEFAULT_CELLS, (50, 13)),
        ((48, 96), (20, 30), (7, 50)),
    ],  # fmt: skip
    ids=["cells-divide", "cells-are-pixels", "cells-do-not-divide"],
)
def test_the_compiled_moments_equal_the_torch_products(monkeypatch, shape, cells, block) -> None:
    """Block by block, rows and columns not on cell boundaries, to float32 rounding."""
    planes = _hdr_panorama(shape, seed=6)[0].permute(2, 0, 1).contiguous()

    def moments() -> torch.Tensor:
        accumulator = MomentAccumulator(*shape, cells)
        for row in range(0, shape[0], block[0]):
            for col in range(0, shape[1], block[1]):
                tile = planes[:, row : row + block[0], col : col + block[1]]
                accumulator.add(tile.contiguous(), row, col)
        return accumulator.moments()

    compiled = moments()
    monkeypatch.setattr(native, "built", lambda: False)
    _assert_same_moments(compiled, moments())


def test_antipodes_are_mirrored_only_where_their_splits_mirror() -> None:
    """The icospheres' normals come in exact antipodal pairs; a pair whose terminator split is
    not mirrored (a sample exactly on the terminator) is summed on its own."""
    normals = probe_normals(1280).double()
    lit, crossed = ibl.terminator_split(512, 1024, DEFAULT_CELLS, normals)
    antipodes = ibl._antipodes(normals, lit, crossed)
    mirror = torch.nonzero(antipodes >= 0).view(-1)
    source = antipodes[mirror]
    assert len(mirror) > 0.45 * len(normals)
    assert torch.equal(normals[mirror], -normals[source])
    assert torch.equal(crossed[mirror], crossed[source])
    assert torch.equal(lit[mirror], ~(lit[source] | crossed[source]))
    assert bool((antipodes[source] == -1).all())


@pytest.mark.parametrize(
    ("antipodes", "message"),
    [
        ([-1, 3, -1], "antipodes must be in [-1, 3)"),
        ([-1, 0, 1], "antipodes must name normals that are summed"),
        ([-1, -1, 1], "antipodes must name the exact negation"),
    ],
)
def test_a_probe_plan_refuses_bad_antipodes(antipodes, message) -> None:
    normals = torch.tensor([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    empty = torch.zeros(0, dtype=torch.int64)
    with pytest.raises(ValueError, match=re.escape(message)):
        native.probe_plan(
            1, normals, torch.zeros(3, dtype=torch.int64), empty, torch.zeros(2, dtype=torch.int64),
            empty, torch.tensor(antipodes),
        )  # fmt: skip


def test_the_probe_step_falls_back_to_torch_where_the_library_is_not_built(monkeypatch) -> None:
    pano = _hdr_panorama((32, 64), seed=4)
    normals = probe_normals(80)
    expected = probe_radiance(pano, normals)
    monkeypatch.setattr(native, "built", lambda: False)

    def refuse(*args: object) -> None:
        raise AssertionError("native.probe called although the library is not built")

    monkeypatch.setattr(native, "probe", refuse)
    torch.testing.assert_close(probe_radiance(pano, normals), expected, rtol=1e-6, atol=0)


def test_accumulator_checks_blocks() -> None:
    accumulator = MomentAccumulator(32, 64)
    with pytest.raises(ValueError, match="does not fit"):
        accumulator.add(torch.ones(3, 8, 64), row=30)
    with pytest.raises(ValueError, match=r"expected planes of shape \(\.\.\., 3, n, k\)"):
        accumulator.add(torch.ones(8, 64, 3), row=0)
    with pytest.raises(ValueError, match="no pixels"):
        accumulator.moments()


PROBE = probe_normals(320)  # one probe for these tests: its operator is built once


@pytest.mark.parametrize("projection", sorted(STORED_LAYOUTS))
def test_uniform_image_in_any_layout_gives_uniform_probe_radiance(projection: str) -> None:
    h, w = STORED_LAYOUTS[projection]
    image = torch.full((1, h, w, 3), 2.5)
    if projection != "strip":  # a corner of a disc, an empty cell of a cross: no direction
        image[:, :4, :4] = 1e6
    radiance = probe_radiance(image, PROBE, projection=projection)
    # Exact up to the cells the terminator crosses, as for latlong (measured 1e-4 to 3e-4).
    torch.testing.assert_close(radiance, torch.full_like(radiance, 2.5), rtol=1e-3, atol=0)


@pytest.mark.parametrize("projection", sorted(STORED_LAYOUTS))
def test_layouts_agree_with_their_exact_pixel_sum(projection: str) -> None:
    h, w = STORED_LAYOUTS[projection]
    generator = torch.Generator().manual_seed(3)
    image = torch.rand(1, h, w, 3, generator=generator)
    image[0, h // 3 : h // 3 + 3, w // 2 : w // 2 + 3] = 80.0  # a bright spot
    cells = probe_radiance(image, PROBE, projection=projection)
    exact = probe_radiance_exact(image, PROBE, projection=projection)
    assert float((cells - exact).norm() / exact.norm()) < 1e-3  # measured 1.4e-4 to 1.9e-4


@pytest.mark.parametrize("projection", ["angular", "cross-vertical"])
def test_layout_moments_of_blocks_equal_the_whole(projection: str) -> None:
    h, w = STORED_LAYOUTS[projection]
    image = torch.rand(h, w, 3, generator=torch.Generator().manual_seed(4))
    whole = ibl.moment_accumulator(h, w, projection)
    whole.add(image.permute(2, 0, 1), row=0)
    rows = ibl.moment_accumulator(h, w, projection)
    for row in range(0, h, 37):
        rows.add(image[row : row + 37].permute(2, 0, 1), row=row)
    columns = ibl.moment_accumulator(h, w, projection)
    for col in reversed(range(0, w, 50)):
        columns.add(image[:, col : col + 50].permute(2, 0, 1), row=0, col=col)
    torch.testing.assert_close(rows.moments(), whole.moments(), rtol=1e-6, atol=1e-9)
    torch.testing.assert_close(columns.moments(), whole.moments(), rtol=1e-6, atol=1e-9)
    torch.testing.assert_close(rows.probe_radiance(PROBE), whole.probe_radiance(PROBE))


@pytest.fixture(scope="module")
def scene_latlong() -> torch.Tensor:
    return latlong_of(two_lamp_scene, 64)


@pytest.mark.parametrize("projection", sorted(STORED_LAYOUTS))
def test_a_reprojected_panorama_gives_the_same_probe(projection: str, scene_latlong) -> None:
    expected = probe_radiance(scene_latlong[None], PROBE)
    image = reproject(scene_latlong, projection, *STORED_LAYOUTS[projection])
    radiance = probe_radiance(image[None], PROBE, projection=projection)
    relative = (radiance - expected).norm(dim=-1) / expected.norm(dim=-1)
    assert float(relative.max()) < 5e-3
