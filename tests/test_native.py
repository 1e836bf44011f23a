"""The compiled solver (lightfit_torch/native) against its reference, the torch solver."""

from __future__ import annotations

import os
import subprocess
import sys
import warnings

import pytest
import torch

from lightfit_torch import native
from lightfit_torch.fit import (
    _firsts_torch,
    _greedy_native,
    _greedy_torch,
    _ka_tensor,
    _lobe_tables,
    fit_lights,
    screening_points,
)
from lightfit_torch.frames import luminance, probe_normals
from lightfit_torch.model import shade
from lightfit_torch.projected import Problems, evaluate, rotate, run, start

NORMALS = probe_normals(320, dtype=torch.float64)
pytestmark = pytest.mark.skipif(not native.available(), reason="no C compiler here")


def _targets(batch: int, n_lights: int, seed: int, noise: float = 0.05) -> torch.Tensor:
    """Probe targets of random ambient + lights, perturbed so that no fit is exact."""
    g = torch.Generator().manual_seed(seed)
    directions = torch.nn.functional.normalize(
        torch.randn(batch, n_lights, 3, generator=g, dtype=torch.float64), dim=-1
    )
    radiance = 0.2 + 2.0 * torch.rand(batch, n_lights, 3, generator=g, dtype=torch.float64)
    ambient = 0.5 * torch.rand(batch, 3, generator=g, dtype=torch.float64)
    clean = shade(NORMALS, ambient, directions, radiance)
    return clean * (1 + noise * torch.randn(clean.shape, generator=g, dtype=torch.float64))


def _random_directions(count: int, n_lights: int, seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.nn.functional.normalize(
        torch.randn(count, n_lights, 3, generator=g, dtype=torch.float64), dim=-1
    )


@pytest.mark.parametrize(("n_lights", "ka"), [(1, 1.0), (3, 1.0), (4, 0.0), (8, 0.7)])
def test_evaluate_matches_the_torch_solver(n_lights: int, ka: float) -> None:
    targets = _targets(6, n_lights, seed=n_lights)
    # Random directions: none sits exactly on a probe normal's terminator, where the
    # gradient has a kink and the two may take different sides.
    directions = _random_directions(60, n_lights, seed=3)
    which = torch.arange(6).repeat_interleave(10)
    ka_t = torch.tensor([ka], dtype=torch.float64)
    fixed = torch.zeros(1 + n_lights, dtype=torch.bool)
    fixed[0] = ka == 0
    reference = evaluate(directions, Problems.of(targets, NORMALS, ka_t, 1e-6).select(which), fixed)
    ours = native.linearize(NORMALS, targets, which, directions, ka, ka == 0)
    # The linear part and the cost come from double-precision products; the products with the
    # tangent rows (gradient and Gauss-Newton matrix: steps, never decisions) from float ones.
    names = ("linear", "cost", "gradient", "hessian")
    for name, a, b, bound in zip(names, ours, reference, (1e-9, 1e-9, 5e-5, 5e-5), strict=True):
        scale = b.abs().reshape(60, -1).amax(dim=-1).clamp_min(1e-12)
        error = ((a - b).abs().reshape(60, -1).amax(dim=-1) / scale).max()
        assert error < bound, f"{name}: {error}"
    if ka == 0:
        assert (ours[0][:, 0] == 0).all()
    assert (ours[0] >= 0).all()


@pytest.mark.parametrize(("n_lights", "ka"), [(2, 1.0), (4, 1.0), (3, 0.0)])
def test_solve_matches_the_torch_solver(n_lights: int, ka: float) -> None:
    targets = _targets(16, n_lights, seed=20 + n_lights)
    which = torch.arange(16).repeat_interleave(4)
    directions = _random_directions(64, n_lights, seed=5)
    ka_t = torch.tensor([ka], dtype=torch.float64)
    fixed = torch.zeros(1 + n_lights, dtype=torch.bool)
    fixed[0] = ka == 0
    problems = Problems.of(targets, NORMALS, ka_t, 1e-6).select(which)
    reference = run(start(directions, problems, fixed), problems, fixed, 150, 1e-6)
    damping = torch.full((64,), 1e-3, dtype=torch.float64)
    iterations = torch.zeros(64, dtype=torch.int64)
    out = native.run_lm(
        NORMALS, targets, which, directions, damping, iterations, ka, ka == 0, 150, 1e-6
    )
    moved, linear, cost, _, done, converged = out
    # The same iterates up to rounding; the path may part only where a decision sits on its
    # threshold, so the final costs are compared, and nearly all of them agree closely.
    relative = (cost - reference.cost).abs() / reference.cost
    assert (relative < 1e-6).double().mean() >= 0.9
    assert (cost <= reference.cost * 1.01).all() or (relative < 0.05).double().mean() > 0.95
    assert converged.double().mean() >= 0.9 and reference.converged.double().mean() >= 0.9
    assert (done <= 150).all() and (done >= 1).all()
    # What comes back is consistent: unit directions, and the cost of its own lights.
    torch.testing.assert_close(moved.norm(dim=-1), torch.ones(64, n_lights, dtype=torch.float64))
    prediction = shade(NORMALS, linear[:, 0], moved, linear[:, 1:], ka)
    own = 0.5 * (prediction - targets[which]).square().sum(dim=(-1, -2))
    torch.testing.assert_close(cost, own, rtol=1e-9, atol=1e-12)


def test_solve_honours_the_iteration_budget_and_carries_the_state() -> None:
    targets = _targets(4, 3, seed=7)
    which = torch.arange(4)
    directions = _random_directions(4, 3, seed=8)
    damping = torch.full((4,), 1e-3, dtype=torch.float64)
    first = native.run_lm(
        NORMALS, targets, which, directions, damping, torch.zeros(4, dtype=torch.int64),
        1.0, False, 3, 1e-6,
    )  # fmt: skip
    assert (first[4] <= 3).all()
    # Going on from the state after 3 iterations, to 10 in all, is 10 iterations at once (for
    # the problems still moving after 3: the converged flag is not carried, so a converged
    # problem would take one more, confirming step).
    resumed = native.run_lm(
        NORMALS, targets, which, first[0], first[3], first[4], 1.0, False, 10, 1e-6
    )
    at_once = native.run_lm(
        NORMALS, targets, which, directions, damping, torch.zeros(4, dtype=torch.int64),
        1.0, False, 10, 1e-6,
    )  # fmt: skip
    moving = ~first[5]
    assert moving.sum() >= 2
    torch.testing.assert_close(resumed[2][moving], at_once[2][moving], rtol=1e-9, atol=0.0)
    assert torch.equal(resumed[4][moving], at_once[4][moving])
    # No iterations: the start evaluated, unmoved and unconverged.
    none = native.run_lm(
        NORMALS, targets, which, directions, damping, torch.zeros(4, dtype=torch.int64),
        1.0, False, 0, 1e-6,
    )  # fmt: skip
    torch.testing.assert_close(none[0], directions)
    assert not none[5].any()


def test_exact_and_empty_problems() -> None:
    true = _random_directions(1, 2, seed=1)
    radiance = torch.tensor([[[1.0, 2.0, 3.0], [2.0, 1.0, 0.5]]], dtype=torch.float64)
    clean = shade(NORMALS, torch.tensor([[0.1, 0.2, 0.3]], dtype=torch.float64), true, radiance)
    targets = torch.cat((torch.zeros(1, 320, 3, dtype=torch.float64), clean))
    near = rotate(true, torch.tensor([[[0.05, -0.04], [0.03, 0.05]]], dtype=torch.float64))
    out = native.run_lm(
        NORMALS, targets, torch.arange(2), torch.cat((true, near)),
        torch.full((2,), 1e-3, dtype=torch.float64), torch.zeros(2, dtype=torch.int64),
        1.0, False, 60, 1e-6,
    )  # fmt: skip
    moved, linear, cost, _, done, converged = out
    # Nothing to fit: cost 0 and converged at once, radiances 0.
    assert cost[0] == 0 and converged[0] and done[0] == 1 and (linear[0] == 0).all()
    # An exact fit is found and stops at the goal (cost below 1e-12 of the target's).
    assert converged[1] and cost[1] <= 0.5 * 1e-12 * clean.square().sum()
    assert (moved[1] * true[0]).sum(dim=-1).min() > 1 - 1e-8


def test_greedy_starts_match_the_torch_version() -> None:
    targets = _targets(64, 4, seed=11).float()
    normals = NORMALS.float()
    subset = screening_points(normals, 60)
    coarse, coarse_normals = targets[:, subset], normals[subset]
    for ka_value in (1.0, 0.0):
        ka = _ka_tensor(ka_value, coarse)
        tables = _lobe_tables(coarse_normals, ka)
        lum = luminance(coarse).unsqueeze(-1)
        first_scores = lum[..., 0] @ tables.basis
        n_lobes = tables.candidates.shape[0]
        firsts = torch.randint(0, n_lobes, (64 * 3, 1), generator=torch.Generator().manual_seed(2))
        a = _greedy_torch(firsts, lum, first_scores, tables, 4, ka, 3)
        b = _greedy_native(firsts, lum, first_scores, tables, 4, ka, 3)
        assert a.shape == b.shape == (64 * 3, 4)
        # Equal but where two lobes score within rounding of each other.
        assert (a == b).all(dim=1).double().mean() > 0.98


def test_first_lobes_match_the_torch_version() -> None:
    targets = _targets(64, 4, seed=12).float()
    normals = NORMALS.float()
    subset = screening_points(normals, 60)
    ka = _ka_tensor(1.0, targets)
    tables = _lobe_tables(normals[subset], ka)
    first_scores = luminance(targets[:, subset]) @ tables.basis  # (64, Q)
    for n_starts in (1, 8):
        a = _firsts_torch(first_scores, tables.near, n_starts)
        b = native.first_lobes(first_scores, tables.near, n_starts)
        assert b.shape == (64, n_starts) and torch.equal(a, b)
    # Ties go to the first lobe, and once everything is ruled out the first lobe wins.
    flat = torch.zeros(2, 5)
    everything = torch.ones(5, 5, dtype=torch.bool)
    assert native.first_lobes(flat, everything, 3).tolist() == [[0, 0, 0], [0, 0, 0]]
    assert _firsts_torch(flat, everything, 3).tolist() == [[0, 0, 0], [0, 0, 0]]


@pytest.mark.parametrize("n_lights", [2, 4])
def test_fit_lights_is_as_good_by_either_solver(monkeypatch, n_lights: int) -> None:
    targets = _targets(48, n_lights, seed=30 + n_lights).float()
    normals = NORMALS.float()
    ours = fit_lights(targets, normals, n_lights)
    monkeypatch.setitem(native._loaded, "library", None)
    reference = fit_lights(targets, normals, n_lights)
    assert ours.directions.dtype == reference.directions.dtype == torch.float32
    ratio = ours.rel_rmse.double() / reference.rel_rmse.double()
    assert ratio.median() <= 1.0 + 1e-3
    assert (ratio <= 1.05).double().mean() >= 0.95
    # Its reported error is that of its own lights.
    prediction = shade(normals, ours.ambient, ours.directions, ours.radiance)
    error = (prediction - targets).square().sum(dim=(-1, -2)).sqrt()
    torch.testing.assert_close(
        ours.rel_rmse, error / targets.square().sum(dim=(-1, -2)).sqrt(), rtol=1e-4, atol=1e-7
    )


def test_a_panorama_fits_the_same_alone_or_in_a_batch() -> None:
    targets = _targets(40, 3, seed=40).float()
    together = fit_lights(targets, NORMALS.float(), 3)
    alone = fit_lights(targets[17:18], NORMALS.float(), 3)
    assert torch.equal(together.directions[17], alone.directions[0])
    assert torch.equal(together.radiance[17], alone.radiance[0])


def test_without_a_compiler_the_torch_solver_takes_over(tmp_path) -> None:
    """A fresh process with no compiler and an empty cache: one warning, then a normal fit."""
    code = (
        "import warnings, torch\n"
        "warnings.simplefilter('always')\n"
        "from lightfit_torch import native\n"
        "from lightfit_torch.fit import fit_lights\n"
        "from lightfit_torch.frames import probe_normals\n"
        "with warnings.catch_warnings(record=True) as caught:\n"
        "    fit = fit_lights(torch.rand(3, 320, 3), probe_normals(320), 2)\n"
        "assert not native.available()\n"
        "assert len(caught) == 1, [str(w.message) for w in caught]\n"
        "print(caught[0].message)\n"
        "assert torch.isfinite(fit.rel_rmse).all()\n"
    )
    env = {"LIGHTFIT_CACHE": str(tmp_path / "cache"), "CC": "no-such-compiler", "PATH": ""}
    done = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0, done.stderr
    assert "compiled solver unavailable" in done.stdout and "no-such-compiler" in done.stdout
    assert not (tmp_path / "cache").exists() or not list((tmp_path / "cache").glob("*.so"))


def test_the_library_is_built_once_into_the_cache(tmp_path, monkeypatch) -> None:
    monkeypatch.setenv("LIGHTFIT_CACHE", str(tmp_path))
    monkeypatch.setattr(native, "_loaded", {})
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert native.available()
    built = list(tmp_path.glob("projected-*.so"))
    assert len(built) == 1 and not list(tmp_path.glob("*.so.*")) and not list(tmp_path.glob("tmp*"))
    stamp = built[0].stat().st_mtime_ns
    monkeypatch.setattr(native, "_loaded", {})
    assert native.available()
    assert built[0].stat().st_mtime_ns == stamp  # loaded, not rebuilt
    monkeypatch.setenv("LIGHTFIT_NATIVE", "0")
    monkeypatch.setattr(native, "_loaded", {})
    assert not native.available()


def test_an_unwritable_cache_falls_back_to_a_temporary_directory(tmp_path) -> None:
    blocked = tmp_path / "a-file"
    blocked.write_text("not a directory")
    code = (
        "import warnings\n"
        "warnings.simplefilter('error')\n"
        "from lightfit_torch import native\n"
        "assert native.available()\n"
    )
    env = dict(os.environ, XDG_CACHE_HOME=str(blocked / "cache"), TMPDIR=str(tmp_path / "tmp"))
    env.pop("LIGHTFIT_CACHE", None)
    (tmp_path / "tmp").mkdir()
    done = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300
    )
    assert done.returncode == 0, done.stderr
    assert len(list((tmp_path / "tmp").glob("lightfit-*/projected-*.so"))) == 1


def test_a_compiler_that_refuses_the_tuning_still_builds_it(tmp_path) -> None:
    """Some compilers reject -march=native: the build is retried without the tuning flags."""
    fake = tmp_path / "picky-cc"
    fake.write_text(
        "#!/bin/sh\n"
        'for a in "$@"; do\n'
        '  [ "$a" = "-march=native" ] && { echo "unsupported" >&2; exit 1; }\n'
        "done\n"
        'exec cc "$@"\n'
    )
    fake.chmod(0o755)
    code = (
        "import warnings\n"
        "warnings.simplefilter('error')\n"
        "import torch\n"
        "from lightfit_torch import native\n"
        "from lightfit_torch.fit import fit_lights\n"
        "from lightfit_torch.frames import probe_normals\n"
        "assert native.available()\n"
        "fit = fit_lights(torch.rand(4, 320, 3), probe_normals(320), 2)\n"
        "assert torch.isfinite(fit.rel_rmse).all()\n"
    )
    env = dict(os.environ, CC=str(fake), LIGHTFIT_CACHE=str(tmp_path / "cache"))
    done = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=300
    )
    assert done.returncode == 0, done.stderr
    assert len(list((tmp_path / "cache").glob("projected-*.so"))) == 1
