"""How many lights: the fewest whose dense error meets a target (the paper's open problem).

Madsen et al. end on "automatically find the lowest number of sources which will result in
shading errors below some predetermined threshold". :func:`fit_light_count` does it against
the dense error (``dense``), the error a renderer sees: per panorama it fits N = 0 (the
ambient alone), 1, 2, ... lights and stops at the first N whose dense error is at most
``max_error``, or at ``max_lights`` (then ``met`` is false).

Successive N share work: the search at N + 1 tries, besides its usual starts, the lights of N
plus one more on the dictionary lobe that best explains what N leaves unexplained
(``starts.residual_direction``). That start is never worse on the fitted points than the fit
of N (its radiances come from a non-negative least-squares solve, the new one may be 0, and
the driver only accepts steps that lower the cost), so the fitted error falls with N. The
panoramas that have met the target leave the batch; the rest go on together.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import torch

from lightfit_torch.dense import dense_normals as default_dense_normals
from lightfit_torch.dense import dense_rel_rmse
from lightfit_torch.errors import LightfitError
from lightfit_torch.fit import LightFit, fit_lights, rel_rmse
from lightfit_torch.limits import DEFAULT_MAX_LIGHTS, MAX_LIGHTS
from lightfit_torch.model import shade
from lightfit_torch.solver.search import Effort, search_effort
from lightfit_torch.solver.starts import grown_start, ka_tensor

__all__ = [
    "CountedLights", "ambient_only", "count_effort", "fit_light_count",
]  # fmt: skip

# Beyond this many lights the warm start carries the search (``count_effort``).
GLOBAL_SEARCH_LIGHTS = 4


def count_effort(n_lights: int) -> Effort:
    """The search effort at N when the lights of N - 1 plus one are among the starts: the
    global search of ``search.search_effort`` up to GLOBAL_SEARCH_LIGHTS lights, and that of
    GLOBAL_SEARCH_LIGHTS beyond (16 starts, the best 5 refined, not 16 of 56).

    Measured with ``bench/auto_lights.py`` (64 rotated samples): at max_error 0.02 the same
    count as the full search for 61 of 64 panoramas in 0.6 of its time; at 0.005 (many need
    the 16 lights), 52 of 64 in 0.12 of its time, the others one light more or fewer.
    """
    return search_effort(min(n_lights, GLOBAL_SEARCH_LIGHTS))


@dataclass
class CountedLights:
    """The lights :func:`fit_light_count` chose for one panorama.

    Attributes:
        ambient: (3,) ambient RGB radiance; directions: (N, 3) unit vectors towards the
            lights, world frame; radiance: (N, 3) RGB radiance (N may be 0).
        rel_rmse: error on the fitted probe points; rel_rmse_dense: on the dense normals.
        iterations, converged: of the chosen fit (0 and true for the ambient alone).
        max_error: the target; met: whether rel_rmse_dense <= max_error.
        error_by_lights: the dense error of every N tried, from N = 0.
    """

    ambient: torch.Tensor
    directions: torch.Tensor
    radiance: torch.Tensor
    rel_rmse: float
    rel_rmse_dense: float
    iterations: int
    converged: bool
    max_error: float
    met: bool
    error_by_lights: list[float]

    @property
    def n_lights(self) -> int:
        return int(self.directions.shape[0])

    def fields(self) -> dict[str, Any]:
        """The record's fields of ``--lights auto`` (``records.fit_record``'s light_count)."""
        return {
            "max_error": self.max_error,
            "met": self.met,
            "error_by_lights": list(self.error_by_lights),
        }


def ambient_only(targets: torch.Tensor, ka: float | torch.Tensor = 1.0) -> torch.Tensor:
    """The least-squares fit of N = 0 lights: (B, P, 3) targets -> (B, 3) ambient (0 for
    ka = 0), the mean target over the probe points divided by ka."""
    ka = ka_tensor(ka, targets)
    if float(ka.item()) == 0.0:
        return torch.zeros_like(targets[:, 0])
    return (targets.mean(dim=1) / ka).clamp_min(0.0)


def fit_light_count(
    targets: torch.Tensor,
    normals: torch.Tensor,
    dense_targets: torch.Tensor,
    max_error: float,
    max_lights: int = DEFAULT_MAX_LIGHTS,
    ka: float | torch.Tensor = 1.0,
    *,
    backend: str = "auto",
    dense_normals: torch.Tensor | None = None,
    effort: Callable[[int], Effort] = count_effort,
) -> list[CountedLights]:
    """The fewest lights whose dense error is at most ``max_error``, per panorama.

    Args:
        targets: (B, P, 3) true probe radiances at ``normals`` (P, 3), as for ``fit_lights``.
        dense_targets: (B, D, 3) true probe radiances at ``dense_normals`` (D, 3), from the
            same moments (default normals: ``dense.dense_normals``).
        max_error: the dense relative error to meet, in (0, 1).
        max_lights: K, the most lights tried (1 to ``limits.MAX_LIGHTS``).
        ka, backend: as for ``fit_lights``.
        effort: the search effort of each N (default :func:`count_effort`).

    Returns:
        one :class:`CountedLights` per panorama, in order.

    Raises:
        LightfitError: an error target or light bound out of range, or bad shapes.
    """
    if not 0.0 < max_error < 1.0:
        raise LightfitError(f"expected max_error in (0, 1), got {max_error}")
    if (
        isinstance(max_lights, bool)
        or not isinstance(max_lights, int)
        or not (1 <= max_lights <= MAX_LIGHTS)
    ):
        raise LightfitError(f"expected max_lights from 1 to {MAX_LIGHTS}, got {max_lights}")
    if dense_normals is None:
        dense_normals = default_dense_normals(dense_targets.dtype).to(dense_targets.device)
    batch = targets.shape[0]
    if dense_targets.dim() != 3 or dense_targets.shape != (batch, dense_normals.shape[0], 3):
        raise LightfitError(
            f"expected dense_targets of shape ({batch}, {dense_normals.shape[0]}, 3), "
            f"got {tuple(dense_targets.shape)}"
        )
    ka_value = ka_tensor(ka, targets)
    normals = normals.to(targets.dtype)
    none = targets.new_zeros(batch, 0, 3)
    ambient = ambient_only(targets, ka_value)
    fit = LightFit(
        ambient, none, none, rel_rmse(shade(normals, ambient, none, none, ka_value), targets),
        torch.zeros(batch, dtype=torch.int64), torch.ones(batch, dtype=torch.bool),
    )  # fmt: skip
    dense = dense_rel_rmse(dense_targets, ambient, none, none, ka_value, dense_normals)
    curves: list[list[float]] = [[float(e)] for e in dense]
    chosen: list[CountedLights] = [None] * batch  # type: ignore[list-item]  # all set below
    active = torch.arange(batch)
    for n_lights in range(0, max_lights + 1):
        met = dense <= max_error
        for row, (index, done) in enumerate(zip(active.tolist(), met.tolist(), strict=True)):
            if done or n_lights == max_lights:
                chosen[index] = _counted(fit, row, float(dense[row]), max_error, curves[index])
        keep = ~met
        if n_lights == max_lights or not bool(keep.any()):
            break
        active, fit = active[keep], _rows(fit, keep)
        warm = None
        if n_lights >= 1:
            warm = grown_start(
                targets[active], normals, fit.ambient, fit.directions, fit.radiance, ka_value
            )
        fit = fit_lights(
            targets[active], normals, n_lights + 1, ka_value, backend=backend,
            effort=effort(n_lights + 1), warm_starts=warm, dense_targets=dense_targets[active],
            dense_normals=dense_normals,
        )  # fmt: skip
        dense = dense_rel_rmse(
            dense_targets[active], fit.ambient, fit.directions, fit.radiance, ka_value,
            dense_normals,
        )  # fmt: skip
        for index, error in zip(active.tolist(), dense.tolist(), strict=True):
            curves[index].append(float(error))
    return chosen  # every panorama met the target or reached max_lights


def _rows(fit: LightFit, keep: torch.Tensor) -> LightFit:
    return LightFit(
        fit.ambient[keep], fit.directions[keep], fit.radiance[keep], fit.rel_rmse[keep],
        fit.iterations[keep], fit.converged[keep], None, fit.backend,
    )  # fmt: skip


def _counted(
    fit: LightFit, row: int, dense: float, max_error: float, curve: list[float]
) -> CountedLights:
    return CountedLights(
        fit.ambient[row], fit.directions[row], fit.radiance[row], float(fit.rel_rmse[row]),
        dense, int(fit.iterations[row]), bool(fit.converged[row]), float(max_error),
        dense <= max_error, list(curve),
    )  # fmt: skip
