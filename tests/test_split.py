"""The split of a panorama into compact sources and a residual environment (``split``), and the
spherical-harmonic ambient (``dense.ambient_sh``): known answers on synthetic panoramas, and the
lights + IBL(residual) sum on the bundled samples."""

from __future__ import annotations

import math
from pathlib import Path

import pytest
import torch
from synthetic import sh_panorama

from lightfit_torch.dense import ambient_sh, dense_normals
from lightfit_torch.frames import (
    azimuth_elevation_to_direction,
    equirect_directions,
    equirect_row_solid_angles,
    luminance,
    sh_basis,
)
from lightfit_torch.ibl import probe_radiance
from lightfit_torch.io import load_panorama
from lightfit_torch.model import shade
from lightfit_torch.split import light_sizes, residual_lights, split_panorama

SAMPLES = sorted((Path(__file__).parents[1] / "examples" / "hdri").glob("*.exr"))
HEIGHT = 256
SUPERSAMPLE = 4
# A smooth sky (l <= 2), brighter above, under every disc.
SKY = torch.zeros(9, 3, dtype=torch.float64)
SKY[0] = torch.tensor([1.0, 1.1, 1.3]) / 0.282095 * 0.4
SKY[1] = torch.tensor([0.3, 0.3, 0.4])


def _sky(directions: torch.Tensor) -> torch.Tensor:
    return sh_basis(directions) @ SKY


def _separated(count: int, min_deg: float, generator: torch.Generator) -> torch.Tensor:
    """(count, 3) directions between -60 and 60 degrees of elevation, pairwise apart."""
    chosen: list[torch.Tensor] = []
    while len(chosen) < count:
        az_el = torch.tensor([360.0, 120.0]) * torch.rand(2, generator=generator)
        az_el -= torch.tensor([180.0, 60.0])
        direction = azimuth_elevation_to_direction(torch.deg2rad(az_el.double()))
        if all(math.degrees(math.acos(float(direction @ c))) > min_deg for c in chosen):
            chosen.append(direction)
    return torch.stack(chosen)


def _discs_on_sky(centres: torch.Tensor, radius_deg: float, radiance: torch.Tensor):
    """The panorama (H, 2H, 3) of discs of ``radiance`` (K, 3) on the sky, anti-aliased, and
    each disc's light over the sky, sum of dL cos(angle) omega / pi over its area (K, 3)."""
    s, width = SUPERSAMPLE, 2 * HEIGHT
    fine = equirect_directions(HEIGHT * s, width * s, dtype=torch.float64)
    omega = equirect_row_solid_angles(HEIGHT * s, width * s).view(-1, 1, 1)
    value = _sky(fine)
    lights = []
    cos_radius = math.cos(math.radians(radius_deg))
    for centre, rgb in zip(centres, radiance.double(), strict=True):
        cosine = fine @ centre
        inside = (cosine >= cos_radius).unsqueeze(-1)
        lights.append(((rgb - value) * cosine.unsqueeze(-1) * omega * inside).sum((0, 1)))
        value = torch.where(inside, rgb, value)
    pixels = value.view(HEIGHT, s, width, s, 3).mean(dim=(1, 3))
    return pixels.float(), torch.stack(lights) / math.pi


@pytest.mark.parametrize(
    ("count", "radius_deg"), [(1, 0.5), (2, 2.0), (3, 5.0), (4, 1.0), (6, 3.0), (2, 10.0)]
)
def test_discs_on_a_smooth_sky_come_out_as_one_light_each(count: int, radius_deg: float):
    generator = torch.Generator().manual_seed(count * 100 + int(radius_deg * 10))
    centres = _separated(count, 4 * radius_deg + 15, generator)
    radiance = 40 + 60 * torch.rand(count, 3, generator=generator)
    pixels, want = _discs_on_sky(centres, radius_deg, radiance)
    split = split_panorama(pixels)
    assert len(split.sources) == count
    pixel_deg = 180.0 / HEIGHT
    for source in split.sources:
        nearest = int(torch.argmax(centres @ source.direction))
        error_deg = math.degrees(math.acos(min(1.0, float(centres[nearest] @ source.direction))))
        assert error_deg < 0.5
        assert abs(source.angle_deg - 2 * radius_deg) <= 0.1 * 2 * radius_deg + pixel_deg
        assert torch.allclose(source.rgb, want[nearest], rtol=0.02)
        assert not source.clipped


@pytest.mark.parametrize("kind", ["constant", "band-limited"])
def test_smooth_panoramas_have_no_source(kind: str) -> None:
    if kind == "constant":
        pixels = torch.full((HEIGHT, 2 * HEIGHT, 3), 1.5)
    else:
        coefficients = torch.zeros(9, 3)
        coefficients[0], coefficients[1], coefficients[4], coefficients[8] = 2.0, 1.5, 0.8, 0.6
        pixels = sh_panorama(HEIGHT, coefficients).clamp_min(0.0)
    split = split_panorama(pixels)
    assert split.sources == []
    assert torch.equal(split.residual, pixels)


def test_a_source_across_the_seam_and_one_at_the_pole_are_one_light_each() -> None:
    centres = torch.tensor([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0]], dtype=torch.float64)  # +Z: seam
    pixels, want = _discs_on_sky(centres, 4.0, torch.tensor([[80.0, 70, 60], [90, 90, 80]]))
    split = split_panorama(pixels)
    assert len(split.sources) == 2
    for source in split.sources:
        nearest = int(torch.argmax(centres @ source.direction))
        assert float(centres[nearest] @ source.direction) > math.cos(math.radians(0.5))
        assert torch.allclose(source.rgb, want[nearest], rtol=0.02)


def test_the_residual_never_adds_light_and_keeps_every_other_pixel() -> None:
    generator = torch.Generator().manual_seed(7)
    centres = _separated(3, 30, generator)
    pixels, _ = _discs_on_sky(centres, 3.0, torch.full((3, 3), 60.0))
    pixels = pixels.half()  # the input's type is kept
    split = split_panorama(pixels)
    assert split.residual.dtype == torch.float16
    outside = split.labels == 0
    assert torch.equal(split.residual[outside], pixels[outside])
    assert bool((luminance(split.residual.float()) <= luminance(pixels.float()) + 1e-6).all())
    assert int((split.labels > 0).sum()) > 0


def test_max_sources_keeps_the_strongest_and_leaves_the_rest_in_the_residual() -> None:
    centres = _separated(3, 40, torch.Generator().manual_seed(3))
    radiance = torch.tensor([[30.0] * 3, [90.0] * 3, [60.0] * 3])
    pixels, want = _discs_on_sky(centres, 3.0, radiance)
    split = split_panorama(pixels, max_sources=2)
    assert len(split.sources) == 2
    strongest = [int(torch.argmax(centres @ s.direction)) for s in split.sources]
    assert strongest == [1, 2]
    weakest = torch.where(
        (equirect_directions(HEIGHT, 2 * HEIGHT, dtype=torch.float64) @ centres[0]) > 0.9999
    )
    assert torch.equal(split.residual[weakest], pixels[weakest])


def test_a_saturated_white_plateau_is_clipped() -> None:
    pixels, _ = _discs_on_sky(torch.tensor([[0.0, 0.3, -0.954]]).double(), 4.0,
                              torch.tensor([[50.0, 50.0, 50.0]]))  # fmt: skip
    pixels = pixels.clamp_max(20.0)  # an LDR merge saturates the sun at one white value
    split = split_panorama(pixels)
    assert len(split.sources) == 1 and split.sources[0].clipped


@pytest.mark.parametrize("path", SAMPLES, ids=[p.stem for p in SAMPLES])
def test_lights_and_the_residual_add_up_to_the_samples_light(path: Path) -> None:
    pixels = load_panorama(path)
    split = split_panorama(pixels)
    normals = dense_normals(torch.float64)
    truth = probe_radiance(pixels[None], normals)[0].double()
    residual = probe_radiance(split.residual[None], normals)[0].double()
    directions = torch.stack([s.direction for s in split.sources]) if split.sources else (
        torch.zeros(0, 3, dtype=torch.float64))  # fmt: skip
    rgb = torch.stack([s.rgb for s in split.sources]) if split.sources else directions
    lights = shade(normals, torch.zeros(3, dtype=torch.float64), directions, rgb, 0.0)
    assert float((lights + residual - truth).norm() / truth.norm()) < 0.005
    with_sh = lights + sh_basis(normals) @ ambient_sh(residual, normals)
    # The issue asks 3 %: courtyard gives 3.15 %, as does the least-squares best of any 9
    # coefficients beside these lights (the residual holds light beyond l = 2).
    assert float((with_sh - truth).norm() / truth.norm()) < 0.035


def test_ambient_sh_recovers_band_limited_radiance() -> None:
    normals = dense_normals(torch.float64)
    coefficients = torch.randn(4, 9, 3, generator=torch.Generator().manual_seed(0)).double()
    radiance = sh_basis(normals) @ coefficients
    assert torch.allclose(ambient_sh(radiance, normals), coefficients, atol=1e-12)


def test_a_fitted_light_takes_the_size_of_the_source_it_points_at() -> None:
    centres = _separated(2, 60, torch.Generator().manual_seed(11))
    pixels, _ = _discs_on_sky(centres, 6.0, torch.tensor([[80.0] * 3, [50.0] * 3]))
    split = split_panorama(pixels)
    tilted = centres[0] + 0.01 * torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64)
    sizes = light_sizes(pixels, torch.stack((tilted / tilted.norm(), centres[1])), split)
    assert [size.source for size in sizes] == [0, 1]
    assert [size.angle_deg for size in sizes] == [s.angle_deg for s in split.sources]


def test_a_light_that_points_at_no_source_is_as_wide_as_the_light_it_stands_for() -> None:
    pixels = torch.full((HEIGHT, 2 * HEIGHT, 3), 1.0)
    (size,) = light_sizes(pixels, torch.tensor([[0.0, 1.0, 0.0]]))
    # A uniform hemisphere, weighted by the cosine: E[a^2] = int a^2 cos a sin a / int cos a sin a.
    angle = torch.linspace(0, math.pi / 2, 200001, dtype=torch.float64)
    weight = torch.cos(angle) * torch.sin(angle)
    mean_square = torch.trapezoid(angle.square() * weight, angle) / torch.trapezoid(weight, angle)
    assert size.source is None
    assert size.angle_deg == pytest.approx(math.degrees(2 * math.sqrt(2 * mean_square)), rel=1e-3)


def test_residual_lights_scores_the_sum_and_keeps_the_strongest() -> None:
    centres = _separated(3, 40, torch.Generator().manual_seed(5))
    pixels, want = _discs_on_sky(centres, 3.0, torch.tensor([[30.0] * 3, [90.0] * 3, [60.0] * 3]))
    both = residual_lights(pixels, max_sources=2)
    assert both.directions.shape == (2, 3)
    assert torch.allclose(both.radiance, want[[1, 2]], rtol=0.02)
    assert both.rel_rmse_dense < 0.005
    normals = dense_normals(torch.float64)
    truth = probe_radiance(pixels[None], normals)[0].double()
    lights = shade(normals, torch.zeros(3, dtype=torch.float64), both.directions, both.radiance, 0)
    assert both.light_share == pytest.approx(
        float(luminance(lights).sum() / luminance(truth).sum()),
        rel=1e-6,  # float32 probe sums
    )
    residual = probe_radiance(both.split.residual[None], normals)[0].double()
    assert torch.allclose(both.ambient, residual.mean(dim=0), rtol=1e-3)  # even normals
    nothing = residual_lights(torch.full((HEIGHT, 2 * HEIGHT, 3), 0.5))
    assert nothing.directions.shape == (0, 3) and nothing.light_share == 0.0


def test_the_refined_lights_measure_no_worse_and_stay_on_their_sources() -> None:
    centres = _separated(2, 60, torch.Generator().manual_seed(11))
    pixels, _ = _discs_on_sky(centres, 10.0, torch.tensor([[20.0] * 3, [12.0] * 3]))
    computed = residual_lights(pixels, refined=False)
    refined = residual_lights(pixels)
    assert len(computed.split.sources) == 2
    # Two 20-degree discs: the computed lights err at the discs' terminators, the refined less.
    assert refined.rel_rmse_dense < computed.rel_rmse_dense
    for direction, source in zip(refined.directions, refined.split.sources, strict=True):
        assert float(direction @ source.direction) >= math.cos(math.radians(source.angle_deg / 2))
    assert torch.equal(refined.split.residual, computed.split.residual)


def _touching_groups(mask: torch.Tensor) -> torch.Tensor:
    """Reference labels of the True pixels of an (H, W) mask, pixel by pixel (a flood fill
    with the split's rule: 8-neighbours, the side edges touching, a first or last row's
    pixel touching the same row's pixels half a turn round), numbered in order of their first
    pixel; -1 elsewhere."""
    height, width = mask.shape
    labels = torch.full((height, width), -1, dtype=torch.int64)
    count = 0
    for start in mask.reshape(-1).nonzero().squeeze(1).tolist():
        if labels.view(-1)[start] >= 0:
            continue
        stack = [divmod(start, width)]
        labels[stack[0]] = count
        while stack:
            y, x = stack.pop()
            for dy in (-1, 0, 1):
                for dx in (-1, 0, 1):
                    ny, nx = y + dy, x + dx
                    if ny < 0 or ny >= height:  # through the pole
                        ny, nx = y, nx + width // 2
                    nx %= width
                    if mask[ny, nx] and labels[ny, nx] < 0:
                        labels[ny, nx] = count
                        stack.append((ny, nx))
        count += 1
    return labels


@pytest.mark.parametrize("seed", range(4))
def test_touching_groups_by_runs_and_by_pixels_match_a_flood_fill(seed: int) -> None:
    from lightfit_torch.split import _components, _run_components, _Runs, _runs_of

    generator = torch.Generator().manual_seed(seed)
    height, width = 12, 24
    mask = torch.rand(height, width, generator=generator) < 0.3
    mask[0, :3] = mask[0, width // 2 : width // 2 + 2] = True  # joined only through the pole
    mask[-1, 5] = mask[-1, 5 + width // 2 + 1] = True  # through the other pole, diagonally
    mask[5, 0] = mask[6, width - 1] = True  # joined only across the seam, diagonally
    pixel = mask.reshape(-1).nonzero().squeeze(1)
    expected = _touching_groups(mask).view(-1)[pixel]
    # The streamed split's: runs along the rows, each run's label to its pixels.
    runs = _Runs(*torch.from_numpy(_runs_of(mask.numpy())))
    by_runs = torch.repeat_interleave(_run_components(runs, height, width), runs.end - runs.start)
    assert torch.equal(by_runs, expected)
    # The sketch's, pixel by pixel.
    by_pixels = _components(pixel.numpy(), height, width)
    assert torch.equal(torch.from_numpy(by_pixels), expected)


def test_the_compiled_sketch_sums_are_the_pooled_ones(monkeypatch: pytest.MonkeyPatch) -> None:
    from lightfit_torch import native
    from lightfit_torch.split import PanoramaSketch

    if not native.available():
        pytest.skip(f"no compiled library: {native.unavailable_reason()}")
    generator = torch.Generator().manual_seed(3)
    height, width = 300, 600  # bins of 2 or 3 rows and columns: uneven
    planes = torch.rand(3, height, width, generator=generator).square().numpy()

    def sketch(compiled: bool) -> torch.Tensor:
        monkeypatch.setattr(native, "built", lambda: compiled)
        made = PanoramaSketch(height, width)
        for row in range(0, height, 70):  # blocks that cut bins
            made.add(planes[:, row : row + 70], row)
        return made.image()

    pooled, compiled = sketch(False), sketch(True)
    # float32 row sums of at most 3 rows, then float64: within a few float32 roundings.
    torch.testing.assert_close(compiled, pooled, rtol=4 * torch.finfo(torch.float32).eps, atol=0)
    with pytest.raises(ValueError):  # bins must ascend within the sketch
        native.box_sums(
            torch.zeros(3, 2, 2, dtype=torch.float64), torch.zeros(3, 2, 2),
            torch.tensor([1, 0], dtype=torch.int32), torch.tensor([0, 1], dtype=torch.int32),
        )  # fmt: skip


def test_the_compiled_sketch_sizes_are_the_numpy_ones() -> None:
    """``native.sketch_sizes`` (sizes.c) against the NumPy rule it stands in for, on the
    samples' sketches and on discs on a sky: lights at each sketch's brightest pixel (on its
    source, if it has one), at the discs and at random, so that both the sources and the
    spread of broad lights are compared."""
    from lightfit_torch import native
    from lightfit_torch.split import PanoramaSketch, sketch_sizes

    if not native.available():
        pytest.skip(f"no compiled library: {native.unavailable_reason()}")
    generator = torch.Generator().manual_seed(7)
    centres = _separated(4, 40, generator)
    discs, _ = _discs_on_sky(centres, 4.0, torch.tensor([[60.0] * 3, [90.0] * 3, [30.0] * 3,
                                                          [45.0] * 3]))  # fmt: skip
    panoramas = [load_panorama(path) for path in SAMPLES] + [discs.float()]
    with_source = without = 0
    for pixels in panoramas:
        height, width, _ = pixels.shape
        sketch = PanoramaSketch(height, width)
        sketch.add(pixels.permute(2, 0, 1).contiguous().numpy(), 0)
        lum = luminance(sketch.image())
        # Off the pixels' centres: two lights placed symmetrically on the grid would tie on
        # whole rows of pixels, each pixel's nearest light then a matter of rounding.
        brightest = equirect_directions(*lum.shape, dtype=torch.float64).view(-1, 3)[
            lum.reshape(-1).argmax()
        ] + 0.003 * torch.randn(3, generator=generator, dtype=torch.float64)
        scattered = torch.randn(5, 3, generator=generator, dtype=torch.float64)
        for directions in (brightest[None], scattered, torch.cat((brightest[None], centres))):
            directions = torch.nn.functional.normalize(directions, dim=1)
            compiled = sketch_sizes(directions, lum, compiled=True)
            reference = sketch_sizes(directions, lum, compiled=False)
            assert [s.source for s in compiled] == [s.source for s in reference]
            # Sums of up to H W = 32768 float64 terms in another order, and acos to an ulp.
            for got, want in zip(compiled, reference, strict=True):
                assert got.angle_deg == pytest.approx(want.angle_deg, rel=1e-10)
                assert got.solid_angle_sr == pytest.approx(want.solid_angle_sr, rel=1e-10)
                assert got.clipped == want.clipped
            with_source += sum(s.source is not None for s in reference)
            without += sum(s.source is None for s in reference)
    assert with_source >= 10 and without >= 10
    with pytest.raises(ValueError):  # a sketch of odd width
        native.sketch_sizes(
            torch.zeros(2, 3, dtype=torch.float64), torch.zeros(3, 6, dtype=torch.float64),
            torch.zeros(2, dtype=torch.float64), 0.0, torch.zeros(1, 3, dtype=torch.float64),
            (4.0, 2.0, 0.002, 0.4, 0.9, 0.95),
        )  # fmt: skip
