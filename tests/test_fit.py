import math

import pytest
import torch
from synthetic import SAMPLE_FILES, disc_panorama, spread_directions

from lightfit_torch import native
from lightfit_torch.dense import dense_normals, dense_rel_rmse
from lightfit_torch.errors import LightfitError
from lightfit_torch.fit import fit_lights, refine_lights
from lightfit_torch.frames import probe_normals
from lightfit_torch.ibl import probe_radiance
from lightfit_torch.io import load_panorama
from lightfit_torch.limits import FITTING_FACES
from lightfit_torch.model import shade
from lightfit_torch.solver import search
from lightfit_torch.solver.full import normal_equations
from lightfit_torch.solver.linalg import cholesky_solve
from lightfit_torch.solver.search import GROW_AFTER, search_effort
from lightfit_torch.solver.varpro import rotate as _rotate

NORMALS = probe_normals(320)

# Both backends where the kernel builds; the torch backend alone where it does not.
BACKENDS = [
    "torch",
    pytest.param(
        "native",
        marks=pytest.mark.skipif(
            not native.available(), reason=f"no compiled kernel: {native.unavailable_reason()}"
        ),
    ),
]


def _random_lights(batch: int, n_lights: int, seed: int, dtype=torch.float32):
    g = torch.Generator().manual_seed(seed)
    directions = torch.nn.functional.normalize(
        torch.randn(batch, n_lights, 3, generator=g, dtype=dtype), dim=-1
    )
    radiance = 0.2 + 2.0 * torch.rand(batch, n_lights, 3, generator=g, dtype=dtype)
    ambient = 0.5 * torch.rand(batch, 3, generator=g, dtype=dtype)
    return ambient, directions, radiance


@pytest.mark.parametrize("n_lights", [1, 3, 6])
@pytest.mark.parametrize("ka", [1.0, 0.4])
def test_structured_normal_equations_match_jacfwd(n_lights: int, ka: float) -> None:
    normals = probe_normals(80, dtype=torch.float64)
    ambient, directions, radiance = _random_lights(3, n_lights, seed=n_lights, dtype=torch.float64)
    targets = torch.rand(3, 80, 3, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    hessian, gradient, cost = normal_equations(targets, normals, ambient, directions, radiance, ka)
    n_lin = 3 * (1 + n_lights)
    for b in range(3):

        def residual(theta: torch.Tensor, b: int = b) -> torch.Tensor:
            linear = theta[:n_lin].reshape(3, 1 + n_lights).T
            moved = _rotate(directions[b : b + 1], theta[n_lin:].reshape(1, 2, n_lights))[0]
            return (shade(normals, linear[0], moved, linear[1:], ka) - targets[b]).reshape(-1)

        start = torch.cat((torch.cat((ambient[b : b + 1], radiance[b])).T.reshape(-1),
                           torch.zeros(2 * n_lights, dtype=torch.float64)))  # fmt: skip
        jacobian = torch.func.jacfwd(residual)(start)
        r = residual(start)
        torch.testing.assert_close(hessian[b], jacobian.T @ jacobian, rtol=1e-10, atol=1e-10)
        torch.testing.assert_close(gradient[b], jacobian.T @ r, rtol=1e-10, atol=1e-10)
        torch.testing.assert_close(cost[b], 0.5 * r @ r)


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("n_lights", [1, 2, 4])
def test_exact_model_targets_are_recovered(n_lights: int, backend: str) -> None:
    ambient, directions, radiance = _random_lights(32, n_lights, seed=10 + n_lights)
    targets = shade(NORMALS, ambient, directions, radiance)
    fit = fit_lights(targets, NORMALS, n_lights, backend=backend)
    assert fit.backend == backend
    assert fit.ambient.shape == (32, 3) and fit.directions.shape == (32, n_lights, 3)
    assert fit.radiance.shape == (32, n_lights, 3) and fit.rel_rmse.shape == (32,)
    assert fit.iterations.shape == (32,) and fit.converged.dtype == torch.bool
    assert float(fit.rel_rmse.median()) < 1e-4
    assert float((fit.rel_rmse < 1e-3).float().mean()) >= 0.9
    torch.testing.assert_close(fit.directions.norm(dim=-1), torch.ones(32, n_lights))
    assert (fit.radiance >= 0).all() and (fit.ambient >= 0).all()


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("n_discs", [1, 2, 3, 4])
def test_small_bright_discs_are_found(n_discs: int, backend: str) -> None:
    g = torch.Generator().manual_seed(100 + n_discs)
    centres = spread_directions(n_discs, 40.0, g).float()
    disc_radiance = 200.0 + 400.0 * torch.rand(n_discs, 3, generator=g)
    background = torch.tensor([0.20, 0.25, 0.30])
    pano, omega = disc_panorama(256, centres, 2.0, disc_radiance, background)
    targets = probe_radiance(pano[None], NORMALS)
    fit = fit_lights(targets, NORMALS, n_discs, backend=backend)
    irradiance = disc_radiance.double() * omega.unsqueeze(-1) / math.pi
    for k in range(n_discs):
        cosines = fit.directions[0].double() @ centres[k].double()
        match = int(cosines.argmax())
        assert math.degrees(math.acos(min(1.0, float(cosines[match])))) < 1.0
        error = (fit.radiance[0, match].double() - irradiance[k]).abs() / irradiance[k]
        assert float(error.max()) < 0.03, (k, error)
    assert float(((fit.ambient[0] - background).abs() / background).max()) < 0.05


@pytest.mark.parametrize("backend", BACKENDS)
def test_uniform_environment_is_all_ambient(backend: str) -> None:
    targets = torch.full((2, 320, 3), 0.7)
    fit = fit_lights(targets, NORMALS, 3, backend=backend)
    torch.testing.assert_close(fit.ambient, torch.full((2, 3), 0.7), rtol=1e-3, atol=1e-4)
    assert float(fit.radiance.max()) < 1e-3


@pytest.mark.parametrize("backend", BACKENDS)
def test_black_panorama_fits_to_zero_without_nan(backend: str) -> None:
    fit = fit_lights(torch.zeros(2, 320, 3), NORMALS, 4, backend=backend)
    for value in (fit.ambient, fit.radiance, fit.rel_rmse):
        assert torch.isfinite(value).all() and float(value.abs().max()) == 0.0
    assert torch.isfinite(fit.directions).all() and fit.converged.all()


@pytest.mark.parametrize("backend", BACKENDS)
def test_ka_zero_fits_lights_only_and_ka_scales_the_ambient(backend: str) -> None:
    ambient, directions, radiance = _random_lights(8, 2, seed=5)
    for ka in (0.5, 2.0):
        targets = shade(NORMALS, ambient, directions, radiance, ka)
        fit = fit_lights(targets, NORMALS, 2, ka, backend=backend)
        assert float(fit.rel_rmse.median()) < 1e-4
        torch.testing.assert_close(fit.ambient * ka, ambient * ka, rtol=1e-2, atol=1e-3)
    targets = shade(NORMALS, ambient, directions, radiance, 1.0)
    fit = fit_lights(targets, NORMALS, 2, ka=0.0, backend=backend)
    assert float(fit.ambient.abs().max()) == 0.0
    assert (fit.rel_rmse > 0).all()  # the lights must carry the ambient now, imperfectly
    assert float(fit.radiance.sum()) > float(radiance.sum())


def test_batch_results_do_not_depend_on_the_company() -> None:
    ambient, directions, radiance = _random_lights(6, 3, seed=7)
    targets = shade(NORMALS, ambient, directions, radiance) * (
        1 + 0.05 * torch.randn(6, 320, 3, generator=torch.Generator().manual_seed(0))
    )
    together = fit_lights(targets, NORMALS, 3)
    alone = fit_lights(targets[2:3], NORMALS, 3)
    torch.testing.assert_close(together.rel_rmse[2:3], alone.rel_rmse, rtol=1e-4, atol=1e-6)


@pytest.mark.parametrize("backend", BACKENDS)
def test_float64_works(backend: str) -> None:
    ambient, directions, radiance = _random_lights(4, 2, seed=8, dtype=torch.float64)
    targets = shade(NORMALS.double(), ambient, directions, radiance)
    fit = fit_lights(targets, NORMALS.double(), 2, backend=backend)
    assert fit.ambient.dtype == torch.float64 and float(fit.rel_rmse.max()) < 1e-6


def test_refine_lights_from_a_near_start_converges() -> None:
    ambient, directions, radiance = _random_lights(16, 3, seed=9)
    targets = shade(NORMALS, ambient, directions, radiance)
    tilted = torch.nn.functional.normalize(
        directions + 0.1 * torch.randn(16, 3, 3, generator=torch.Generator().manual_seed(2)), dim=-1
    )
    result = refine_lights(
        targets, NORMALS, ambient * 0 + 0.5, tilted, radiance * 0 + 0.5, 1.0, iterations=30
    )
    assert float(result.rel_rmse.median()) < 1e-3


def test_cholesky_solve_flags_failures_with_nan() -> None:
    spd = torch.eye(3).expand(2, 3, 3).clone()
    spd[1] = -spd[1]
    x = cholesky_solve(spd, torch.ones(2, 3))
    torch.testing.assert_close(x[0], torch.ones(3))
    assert torch.isnan(x[1]).all()


@pytest.mark.parametrize(
    ("targets", "normals", "n_lights", "ka", "message"),
    [
        (torch.zeros(2, 320, 4), NORMALS, 2, 1.0, r"targets of shape \(B, P, 3\)"),
        (torch.zeros(2, 320, 3), NORMALS[:10], 2, 1.0, r"normals of shape \(320, 3\)"),
        (torch.zeros(2, 320, 3), NORMALS, 0, 1.0, "n_lights from 1 to 32"),
        (torch.zeros(2, 320, 3), NORMALS, 33, 1.0, "n_lights from 1 to 32"),
        (torch.zeros(2, 320, 3), NORMALS, 2, -1.0, "ka"),
        (torch.full((2, 320, 3), float("nan")), NORMALS, 2, 1.0, "NaN"),
        (torch.zeros(2, 320, 3, dtype=torch.int32), NORMALS, 2, 1.0, "floating-point"),
    ],
)
def test_bad_arguments_raise_clear_errors(targets, normals, n_lights, ka, message) -> None:
    with pytest.raises(LightfitError, match=message):
        fit_lights(targets, normals, n_lights, ka)


def test_unknown_backend_and_effort_fields_are_refused() -> None:
    with pytest.raises(LightfitError, match="unknown backend"):
        fit_lights(torch.zeros(1, 320, 3), NORMALS, 2, backend="fortran")
    with pytest.raises(LightfitError, match="keeep"):
        fit_lights(torch.zeros(1, 320, 3), NORMALS, 2, keeep=3)


def test_the_error_never_rises_with_one_light_more() -> None:
    """On the samples whose error curves were the least regular, N = 1 to 11 on the product's
    probe (``FITTING_FACES``), with the dense targets as the pipeline passes them: the dense
    error at N + 1 is never more than 1 % above that at N (the fits of up to 8 lights are
    searches of their own); beyond 8 lights, grown from N - 1, neither the dense error nor the
    error on the fitted points rises at all (the studio's dense error rose 5 % from 10 to 11
    lights before the dense check)."""
    names = ("studio.exr", "city.exr", "night.exr")
    pixels = torch.stack([load_panorama(p) for p in SAMPLE_FILES if p.name in names])
    normals = probe_normals(FITTING_FACES)
    targets, dense = probe_radiance(pixels, normals), probe_radiance(pixels, dense_normals())
    fitted, curve = [], []
    for n_lights in range(1, 12):
        fit = fit_lights(targets, normals, n_lights, dense_targets=dense)
        fitted.append(fit.rel_rmse)
        curve.append(dense_rel_rmse(dense, fit.ambient, fit.directions, fit.radiance))
    for n_lights, (fewer, more) in enumerate(zip(curve, curve[1:], strict=False), start=1):
        assert bool((more <= 1.01 * fewer).all()), (n_lights, fewer, more)
        if n_lights >= GROW_AFTER:
            assert bool((more <= fewer).all()), (n_lights, fewer, more)
            assert bool((fitted[n_lights] <= fitted[n_lights - 1]).all()), n_lights


def test_with_dense_targets_the_refined_start_that_shades_them_best_wins() -> None:
    """Given true IBL at dense normals, the search returns the refined start whose lights
    shade them best, not the one that fits the probe points best: with judge targets made
    from the worse of two minima, that minimum wins."""
    pixels = load_panorama(next(p for p in SAMPLE_FILES if p.name == "courtyard.exr"))
    targets = probe_radiance(pixels[None], NORMALS)
    generator = torch.Generator().manual_seed(2)
    starts = torch.randn(1, 6, 3, 3, generator=generator)
    starts = starts / starts.norm(dim=-1, keepdim=True)
    alone = [fit_lights(targets, NORMALS, 3, starts=starts[:, s : s + 1]) for s in range(6)]
    errors = torch.cat([fit.rel_rmse for fit in alone])
    best, worst = int(errors.argmin()), int(errors.argmax())
    assert float(errors[worst]) > 1.01 * float(errors[best])  # two distinct minima
    # Every start refined on every point (no screening, no narrowing).
    plain = fit_lights(
        targets, NORMALS, 3, starts=starts, keep=0, pre_narrow_points=0, narrow_points=0
    )  # fmt: skip
    assert torch.allclose(plain.directions, alone[best].directions, atol=1e-5)
    dense = dense_normals()
    loser = alone[worst]
    judge = shade(dense, loser.ambient, loser.directions, loser.radiance)
    judged = fit_lights(
        targets, NORMALS, 3, starts=starts, dense_targets=judge, keep=0, pre_narrow_points=0,
        narrow_points=0,
    )  # fmt: skip
    assert torch.allclose(judged.directions, loser.directions, atol=1e-5)
    assert float(judged.rel_rmse[0]) == pytest.approx(float(errors[worst]), rel=1e-5)


def test_five_to_eight_lights_narrow_the_refined_starts_twice(monkeypatch) -> None:
    """N = 5-8 (``search_effort``): 56 starts screened on 120 points (the best 32 after 7 of
    the 10 iterations), the best 16 refined on 240 points until 20 iterations, the best 8 of
    those on 480 until 40, and the best 3 of those by their cost there go on to all 1280."""
    effort = search_effort(5)
    calls = []

    def recorded(backend, normals, targets, which, directions, *rest):
        solved = run_lm(backend, normals, targets, which, directions, *rest)
        calls.append((normals.shape[0], which.shape[0], rest[-3], directions, solved))
        return solved

    run_lm = search.run_lm
    monkeypatch.setattr(search, "run_lm", recorded)
    normals = probe_normals(FITTING_FACES)
    pixels = [load_panorama(p) for p in SAMPLE_FILES if p.name in ("city.exr", "studio.exr")]
    targets = probe_radiance(torch.stack(pixels), normals)
    fit = fit_lights(targets, normals, 5, native_block=2)  # one block: the calls in order
    starts = effort.n_starts + effort.n_random
    assert [call[:3] for call in calls] == [
        (effort.screen_points, 2 * starts, 7),
        (effort.screen_points, 2 * 32, effort.prune_after),
        (240, 2 * 16, 20),
        (480, 2 * 8, 40),
        (1280, 2 * 3, effort.max_iterations),
    ]
    # Each stage goes on with the lowest costs of the one before, panorama by panorama.
    for (_, _, _, _, before), (_, count, _, after, _) in zip(calls[:-1], calls[1:], strict=True):
        alive, kept = before.cost.shape[0] // 2, count // 2
        order = before.cost.view(2, alive).argsort(dim=1)
        best = order[:, :kept] + alive * torch.arange(2)[:, None]
        assert torch.equal(after, before.directions[best.reshape(-1)].to(after.dtype))
    # The lowest cost on all the points wins (no judge given).
    final = calls[-1]
    winner = final[4].cost.view(2, 3).argmin(dim=1) + 3 * torch.arange(2)
    assert torch.allclose(fit.directions, final[4].directions[winner].float(), atol=1e-6)


@pytest.mark.parametrize("judged", [False, True])
def test_a_failed_refined_start_never_wins(monkeypatch, judged) -> None:
    """A refined start whose linear solve broke down (NaN cost and linear part) loses to any
    finite one, by cost and by the dense judge alike: argmin alone would pick the NaN."""
    normals = probe_normals(320)
    pixels = torch.stack([load_panorama(SAMPLE_FILES[0]), load_panorama(SAMPLE_FILES[1])])
    targets = probe_radiance(pixels, normals)
    dense = probe_radiance(pixels, dense_normals()) if judged else None
    real_run_lm = search.run_lm

    def failing_first(backend, stage_normals, *args, **kwargs):
        solved = real_run_lm(backend, stage_normals, *args, **kwargs)
        if stage_normals.shape[0] != normals.shape[0]:
            return solved  # a screening or narrowing stage
        alive = solved.cost.shape[0] // targets.shape[0]
        broken = torch.arange(solved.cost.shape[0]) % alive == 0  # each panorama's first
        return solved._replace(
            cost=torch.where(broken, torch.nan, solved.cost),
            linear=torch.where(broken.view(-1, 1, 1), torch.nan, solved.linear),
        )

    monkeypatch.setattr(search, "run_lm", failing_first)
    fit = fit_lights(targets, normals, 4, dense_targets=dense, backend="torch")
    assert bool(fit.rel_rmse.isfinite().all()), fit.rel_rmse
    assert bool(fit.radiance.isfinite().all()) and bool(fit.ambient.isfinite().all())
