"""Backend choice, and the torch backend's promise: every tensor on the targets' device."""

from __future__ import annotations

import sys
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import pytest
import torch
from torch.overrides import TorchFunctionMode
from torch.utils._pytree import tree_flatten

import lightfit_torch
from lightfit_torch import native
from lightfit_torch.errors import LightfitError
from lightfit_torch.fit import fit_lights
from lightfit_torch.frames import probe_normals
from lightfit_torch.model import shade
from lightfit_torch.solver.backends import choose

NORMALS = probe_normals(320)


PACKAGE = str(Path(lightfit_torch.__file__).parent)
FACTORIES = {
    torch.arange, torch.empty, torch.eye, torch.full, torch.ones, torch.rand, torch.randn,
    torch.tensor, torch.zeros, torch.linspace, torch.as_tensor,
}  # fmt: skip
MOVES = {torch.Tensor.to, torch.Tensor.cpu, torch.Tensor.cuda}


class _DeviceAudit(TorchFunctionMode):
    """Every torch call made by the package's own code: a tensor made without naming its
    device, or moved to another device than its own, is written down."""

    def __init__(self) -> None:
        super().__init__()
        self.devices: set[str] = set()
        self.violations: list[str] = []

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        out = func(*args, **kwargs)
        caller = sys._getframe(1)
        if caller.f_code.co_filename.startswith(PACKAGE):
            where = f"{Path(caller.f_code.co_filename).name}:{caller.f_lineno}"
            if func in FACTORIES and "device" not in kwargs:
                self.violations.append(f"{where}: {func.__name__} without a device")
            if func in MOVES and isinstance(out, torch.Tensor) and out.device != args[0].device:
                self.violations.append(f"{where}: moved to {out.device}")
            for value in tree_flatten(out)[0]:
                if isinstance(value, torch.Tensor):
                    self.devices.add(str(value.device))
        return out


def _targets(batch: int, n_lights: int) -> torch.Tensor:
    generator = torch.Generator().manual_seed(11)
    directions = torch.nn.functional.normalize(
        torch.randn(batch, n_lights, 3, generator=generator), dim=-1
    )
    radiance = 0.3 + torch.rand(batch, n_lights, 3, generator=generator)
    return shade(NORMALS, torch.full((batch, 3), 0.2), directions, radiance)


# Both shapes of the search (screening then refinement at N = 2, every start refined at N = 5),
# with fewer starts and iterations than the defaults: the audit runs every torch call through
# Python, and the code paths, not the budgets, are what it checks.
@pytest.mark.parametrize(
    ("n_lights", "budget"),
    [(2, {"n_starts": 6, "keep": 2}), (5, {"n_random": 4, "max_iterations": 40})],
)
def test_the_torch_backend_keeps_every_tensor_on_the_targets_device(n_lights, budget) -> None:
    # On a CPU-only machine a misplaced tensor would still be on the CPU: the audit checks
    # instead that the package's code names the device of every tensor it makes and never
    # moves one to another device (the start dictionary is built before, once per process).
    targets = _targets(3, n_lights)
    fit_lights(targets, NORMALS, n_lights, backend="torch", **budget)
    with _DeviceAudit() as audit:
        fit = fit_lights(targets, NORMALS, n_lights, backend="torch", **budget)
    assert audit.violations == [] and audit.devices == {"cpu"}
    assert fit.backend == "torch" and fit.directions.device.type == "cpu"
    assert float(fit.rel_rmse.max()) < 1e-3


def test_the_torch_backend_leaves_the_thread_count_alone(monkeypatch) -> None:
    calls = []
    monkeypatch.setattr(torch, "set_num_threads", lambda n: calls.append(n))
    fit_lights(_targets(2, 2), NORMALS, 2, backend="torch")
    if native.available():
        fit_lights(_targets(2, 2), NORMALS, 2, backend="native")
    assert calls == []


def test_backend_choice() -> None:
    cpu = torch.zeros(1, 320, 3)
    elsewhere = torch.zeros(1, 320, 3, device="meta")
    assert choose("torch", cpu) == "torch" and choose("torch", elsewhere) == "torch"
    assert choose("auto", elsewhere) == "torch"  # the kernel is for CPU tensors only
    assert choose("auto", cpu) == ("native" if native.available() else "torch")
    with pytest.raises(LightfitError, match="runs on the CPU; the targets are on meta"):
        choose("native", elsewhere)
    with pytest.raises(LightfitError, match="unknown backend 'gpu'"):
        choose("gpu", cpu)


def test_torch_backend_fits_from_several_threads_at_once() -> None:
    # torch.func's forward-mode state is global to the process: the backend serialises it.
    targets = _targets(4, 2)
    alone = fit_lights(targets, NORMALS, 2, backend="torch")
    with ThreadPoolExecutor(3) as pool:
        fits = list(pool.map(lambda _: fit_lights(targets, NORMALS, 2, backend="torch"), range(3)))
    for fit in fits:
        torch.testing.assert_close(fit.rel_rmse, alone.rel_rmse, rtol=1e-5, atol=1e-7)
