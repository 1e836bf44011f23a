"""The solver backends: who runs the driver's steps on a batch of problems.

- ``torch``: the definition. The driver (``driver.run``) on ``projection.Projected``, whose
  derivatives come from ``torch.func`` applied to the light model's own lobe function. Runs
  on the targets' device (CPU or CUDA) in the targets' dtype; it never copies them elsewhere
  and never changes process-wide settings (torch's thread count is the caller's).
- ``native``: the compiled C kernel (``native``), an accelerator of the same driver step for
  the default model (clamped-cosine lights) on the CPU, problem by problem in double
  precision (single for the products that only make the gradient and the Gauss-Newton
  matrix). ``tests/test_native.py`` checks it against the torch backend per problem.
- ``auto``: ``native`` for the default model on CPU targets where the kernel can be built and
  loaded, else ``torch``.

Both take the same problems and return the same :class:`Solved` fields.
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from lightfit_torch import native
from lightfit_torch.errors import LightfitError
from lightfit_torch.limits import BACKENDS
from lightfit_torch.model import DIRECTIONAL, LightModel
from lightfit_torch.solver import driver
from lightfit_torch.solver.varpro import Projected

__all__ = ["BACKENDS", "Solved", "choose", "run_lm"]



class Solved(NamedTuple):
    """Problems after :func:`run_lm` (leading dimension ``count``, panorama-major).

    directions (count, N, 3), shape (count, N, E), linear (count, 1 + N, 3) (ambient row,
    then radiances), cost (count,), damping (count,), iterations (count,) int64 and converged
    (count,) bool: on the targets' device, in the backend's dtype (float64 for ``native``).
    """

    directions: torch.Tensor
    shape: torch.Tensor
    linear: torch.Tensor
    cost: torch.Tensor
    damping: torch.Tensor
    iterations: torch.Tensor
    converged: torch.Tensor

    def select(self, index: torch.Tensor) -> Solved:
        return Solved(*(x[index] for x in self))


def choose(backend: str, targets: torch.Tensor, model: LightModel = DIRECTIONAL) -> str:
    """The backend that runs: ``auto`` resolved, an impossible request refused.

    Raises:
        LightfitError: an unknown name, or ``native`` for another model or for targets that
            are not on the CPU (the kernel would need a copy, which is never made silently).
    """
    if backend not in BACKENDS:
        raise LightfitError(f"unknown backend {backend!r} (expected one of {', '.join(BACKENDS)})")
    on_cpu = targets.device.type == "cpu"
    if backend == "native":
        if model is not DIRECTIONAL:
            raise LightfitError(
                f"the native backend runs the default light model only, not {model.name!r}"
            )
        if not on_cpu:
            raise LightfitError(
                f"the native backend runs on the CPU; the targets are on {targets.device} "
                "(use backend='torch', which runs there)"
            )
        if not native.available():
            raise LightfitError(f"the native backend is unavailable: {native.unavailable_reason()}")
        return "native"
    if backend == "auto" and model is DIRECTIONAL and on_cpu and native.available():
        return "native"
    return "torch"


def run_lm(
    backend: str,
    normals: torch.Tensor,
    targets: torch.Tensor,
    which: torch.Tensor,
    directions: torch.Tensor,
    shape: torch.Tensor,
    damping: torch.Tensor,
    iterations: torch.Tensor,
    ka: float,
    until: int,
    tolerance: float,
    model: LightModel = DIRECTIONAL,
) -> Solved:
    """The driver on ``count`` problems, each to convergence or ``until`` steps in all.

    Args:
        backend: ``torch`` or ``native`` (as :func:`choose` returns).
        normals: (P, 3) unit probe normals; targets: (T, P, 3) probe radiances.
        which: (count,) int64, the target row of each problem.
        directions: (count, N, 3) unit start directions; shape: (count, N, E) start shape
            parameters of the model.
        damping: (count,) start damping; iterations: (count,) steps already taken (they count
            towards ``until``).
        ka: ambient coefficient (0 holds the ambient at zero).
        tolerance: the stopping rule's (``driver``).

    Returns:
        :class:`Solved`, the linearization's optimal linear part at the final point included.
    """
    if backend == "native":
        out = native.run_lm(
            normals, targets, which, directions, damping, iterations, ka, ka == 0.0, until,
            tolerance, tuple(driver.LM),
        )  # fmt: skip
        directions_, linear, cost, damping_, iterations_, converged = out
        return Solved(directions_, shape.to(torch.float64), linear, cost, damping_, iterations_,
                      converged)  # fmt: skip
    dtype = targets.dtype
    problems = Projected.of(targets, normals, ka, tolerance, model).select(which)
    point = (directions.to(dtype), shape.to(dtype), None)
    state = driver.start(problems, point, damping.to(dtype), iterations.clone())
    state = driver.run(state, problems, until, tolerance)
    directions_, shape_, linear = state.point
    return Solved(
        directions_, shape_, linear, state.cost, state.damping, state.iterations, state.converged
    )
