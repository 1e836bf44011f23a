"""Starts for the fit, from the targets alone (METHOD.md, section 5).

The problem has local minima (several windows, several softboxes). Starts come from the
targets themselves by a greedy matching pursuit over a dictionary of clamped-cosine lobes
(642 candidate directions): start s takes the s-th strongest lobe (at least 25 degrees from
the lobes of earlier starts) as its first light and adds the others greedily; more starts
scatter their directions at random (seeded, the same for every panorama, so that a
panorama's fit does not depend on its batch). The first lobes and the greedy steps run in the
compiled kernel where the fit uses it (``native.first_lobes``, ``native.greedy_lobes``: the
same choices, tested), else in torch on the targets' device.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import torch

from lightfit_torch import native
from lightfit_torch.errors import LightfitError
from lightfit_torch.frames import icosphere, luminance
from lightfit_torch.model import shade
from lightfit_torch.solver.linalg import ridge_least_squares

__all__ = [
    "LobeTables", "grown_start", "initial_lights", "lobe_tables", "residual_direction",
    "screening_points", "start_directions",
]  # fmt: skip

# Lobes of the start dictionary: vertices of a 3-times subdivided icosahedron (~8 degrees apart).
START_DICTIONARY_SUBDIVISIONS = 3
START_SEPARATION_COS = 0.906  # cos(25 degrees)
# Every light of an explicit start gets at least this share of the mean target radiance
# (divided by N): a light at zero radiance has no direction gradient in the full problem.
ALIVE_FRACTION = 2.0


def ka_tensor(ka: float | torch.Tensor, like: torch.Tensor) -> torch.Tensor:
    """ka as a (1,) tensor of ``like``'s dtype and device, checked."""
    ka = torch.as_tensor(ka, dtype=like.dtype, device=like.device).reshape(-1)
    if ka.numel() != 1 or not torch.isfinite(ka).all() or (ka < 0).any():
        raise LightfitError(f"expected ka to be one finite number >= 0, got {ka.tolist()}")
    return ka


def initial_lights(
    targets: torch.Tensor,
    normals: torch.Tensor,
    n_lights: int,
    ka: float | torch.Tensor = 1.0,
    n_starts: int = 8,
    n_random: int = 0,
    seed: int = 0,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Starts for the fit, from the targets alone, by greedy matching pursuit.

    The dictionary holds clamped-cosine lobes ``max(0, n . c_q)`` about 642 candidate
    directions. Start s puts its first light on the s-th strongest lobe (each at least 25
    degrees from those of earlier starts); each further light goes on the lobe that best
    explains what the ambient and earlier lights leave unexplained (luminance, after a
    non-negative least-squares refit of all of them). Radiances then come from a
    per-channel least-squares fit, clipped at zero.

    Args:
        targets: (B, P, 3) probe radiances; normals: (P, 3).
        n_lights: N; n_starts: S starts per panorama.

    Returns:
        ambient (B, S, 3), directions (B, S, N, 3), radiance (B, S, N, 3).
    """
    ka = ka_tensor(ka, targets)
    directions = start_directions(targets, normals, n_lights, ka, n_starts, n_random, seed)
    batch, n_points, _ = targets.shape
    n_starts = directions.shape[1]
    directions = directions.reshape(batch * n_starts, n_lights, 3)
    rgb = targets.repeat_interleave(n_starts, dim=0)
    cos = torch.relu(normals @ directions.transpose(-1, -2))  # (B*S, P, N)
    with_ambient = bool(ka.item() > 0)
    ones = ka * torch.ones_like(rgb[..., :1])
    design = torch.cat((ones, cos), dim=-1) if with_ambient else cos
    coeff = ridge_least_squares(design, rgb)
    if with_ambient:
        ambient, radiance = coeff[:, 0], coeff[:, 1:]
    else:
        ambient, radiance = torch.zeros_like(coeff[:, 0]), coeff
    # A light at zero radiance has no direction gradient and would never move: every light
    # starts with a fair share of the mean target radiance (as the paper's start of 0.5 does).
    floor = (ALIVE_FRACTION / n_lights) * rgb.mean(dim=1, keepdim=True)  # (B*S, 1, 3)
    radiance = torch.maximum(radiance, floor)
    return (
        ambient.reshape(batch, n_starts, 3),
        directions.reshape(batch, n_starts, n_lights, 3),
        radiance.reshape(batch, n_starts, n_lights, 3),
    )


class LobeTables(NamedTuple):
    """The start dictionary on a set of normals (see :func:`lobe_tables`)."""

    candidates: torch.Tensor  # (Q, 3) unit directions
    basis: torch.Tensor  # (P, Q) lobes, centred (with an ambient) and normalised: the scores
    lobes: torch.Tensor  # (P, Q) max(0, n . c_q)
    lobe_scores: torch.Tensor  # (Q, Q) score of every lobe against the basis
    ambient_scores: torch.Tensor  # (Q,) score of the ambient column
    lobe_gram: torch.Tensor  # (Q, Q) lobes^T lobes
    lobe_sums: torch.Tensor  # (Q,)
    near: torch.Tensor  # (Q, Q) bool, within the start separation of each other
    native: tuple[torch.Tensor, ...]  # float64 lobe_gram, lobe_sums; float32 the two scores


def _cached(cache: dict, key: tuple, build: Callable[[], object]):
    """``cache[key]``, built on first use; the oldest of more than 16 entries is dropped."""
    if key not in cache:
        if len(cache) >= 16:
            cache.pop(next(iter(cache)))
        cache[key] = build()
    return cache[key]


def _by_value(normals: torch.Tensor, *rest) -> tuple:
    """A cache key for a set of normals by their values (blocks slice fresh tensors)."""
    return (normals.cpu().numpy().tobytes(), normals.dtype, normals.device, *rest)


_LOBES: dict[tuple, LobeTables] = {}


def lobe_tables(normals: torch.Tensor, ka: torch.Tensor) -> LobeTables:
    """The start dictionary on these normals (cached by their values)."""

    def build() -> LobeTables:
        candidates, _ = icosphere(START_DICTIONARY_SUBDIVISIONS, dtype=normals.dtype)
        candidates = candidates.to(normals.device)
        lobes = torch.relu(normals @ candidates.T)  # (P, Q)
        basis = lobes - lobes.mean(dim=0, keepdim=True) if ka.item() > 0 else lobes
        basis = basis / basis.norm(dim=0).clamp_min(1e-12)
        lobe_scores, ambient_scores = lobes.T @ basis, ka * basis.sum(dim=0)
        lobe_gram, lobe_sums = lobes.T @ lobes, lobes.sum(dim=0)
        return LobeTables(
            candidates, basis, lobes, lobe_scores, ambient_scores, lobe_gram, lobe_sums,
            (candidates @ candidates.T) > START_SEPARATION_COS,
            (lobe_gram.double(), lobe_sums.double(), lobe_scores.float(), ambient_scores.float()),
        )  # fmt: skip

    return _cached(_LOBES, _by_value(normals, float(ka.item())), build)


def start_directions(
    targets: torch.Tensor,
    normals: torch.Tensor,
    n_lights: int,
    ka: torch.Tensor,
    n_starts: int,
    n_random: int = 0,
    seed: int = 0,
    compiled: bool = False,
) -> torch.Tensor:
    """The start directions of :func:`initial_lights` alone, (B, S + n_random, N, 3).

    ``compiled``: the first lobes and greedy steps by the compiled kernel (CPU targets only).

    The score of lobe q against what a least-squares fit leaves unexplained is linear in the
    residual, so it is the score against the targets less the fitted coefficients times the
    scores of the fitted columns themselves (a Q x Q table of the dictionary): each greedy
    step costs one pass over the candidates, not a product with the P targets.
    """
    dtype, device = targets.dtype, targets.device
    batch, n_points, _ = targets.shape
    tables = lobe_tables(normals, ka)
    candidates, basis, near = tables.candidates, tables.basis, tables.near
    lum = luminance(targets).unsqueeze(-1)  # (B, P, 1)
    # The residual of the ambient alone is orthogonal to the centred basis: the first scores
    # are those of the targets.
    first_scores = lum[..., 0] @ basis  # (B, Q)

    if compiled:
        chosen = native.first_lobes(first_scores, near, n_starts)
    else:
        chosen = _first_lobes_torch(first_scores, near, n_starts)
    chosen = chosen.reshape(batch * n_starts, 1)
    if n_lights > 1:
        greedy = _greedy_lobes_native if compiled else _greedy_lobes_torch
        chosen = greedy(chosen, lum, first_scores, tables, n_lights, ka, n_starts)
    directions = candidates[chosen].reshape(batch, n_starts, n_lights, 3)
    if n_random:
        # The same scattered directions for every panorama: a panorama's fit does not depend
        # on the batch it is in.
        generator = torch.Generator().manual_seed(seed)
        scattered = torch.randn(
            1, n_random, n_lights, 3, generator=generator, dtype=dtype, device="cpu"
        )
        scattered = (scattered / scattered.norm(dim=-1, keepdim=True)).to(device)
        directions = torch.cat((directions, scattered.expand(batch, -1, -1, -1)), dim=1)
    return directions


def residual_direction(
    residual: torch.Tensor, normals: torch.Tensor, ka: torch.Tensor
) -> torch.Tensor:
    """Where one more light helps most: the lobe of the start dictionary that best explains
    the residual (the luminance a fit leaves unexplained), as a greedy step of
    :func:`start_directions` chooses it.

    Args:
        residual: (B, P, 3) targets less the fitted shading; normals: (P, 3); ka: (1,).

    Returns:
        (B, 3) unit directions, world frame.
    """
    tables = lobe_tables(normals, ka)
    scores = luminance(residual) @ tables.basis  # (B, Q)
    return tables.candidates[scores.argmax(dim=-1)]


def grown_start(
    targets: torch.Tensor,
    normals: torch.Tensor,
    ambient: torch.Tensor,
    directions: torch.Tensor,
    radiance: torch.Tensor,
    ka: torch.Tensor,
) -> torch.Tensor:
    """A start for N + 1 lights from a fit of N: its directions and one more where its
    residual is largest (:func:`residual_direction`).

    The start is never worse than the fit of N on these points: its radiances come from a
    non-negative least-squares solve in which the new light may be 0.

    Args:
        targets: (B, P, 3); normals: (P, 3); the fit of N: ambient (B, 3), directions
            (B, N, 3), radiance (B, N, 3); ka: (1,).

    Returns:
        (B, 1, N + 1, 3) start directions, as ``fit_lights``'s ``warm_starts``.
    """
    residual = targets - shade(normals, ambient, directions, radiance, ka)
    more = residual_direction(residual, normals, ka)
    return torch.cat((directions, more.unsqueeze(1)), dim=1).unsqueeze(1)


def _first_lobes_torch(
    first_scores: torch.Tensor, near: torch.Tensor, n_starts: int
) -> torch.Tensor:
    """First lobes of :func:`start_directions`, (B, n_starts): the best lobe, then the best
    not near one chosen before."""
    masked = first_scores.clone()
    firsts = []
    for _ in range(n_starts):
        best = masked.max(dim=-1).indices  # (B,)
        firsts.append(best)
        masked.masked_fill_(near[best], float("-inf"))
        # If everything is masked, the first candidate wins: starts then repeat, harmlessly.
    return torch.stack(firsts, dim=1)


def _greedy_lobes_torch(chosen, lum, first_scores, tables, n_lights, ka, n_starts) -> torch.Tensor:
    """Greedy steps of :func:`start_directions`, batched: (B*S, 1) first lobes -> (B*S, N)."""
    lobes, lobe_scores, ambient_scores = tables.lobes, tables.lobe_scores, tables.ambient_scores
    with_ambient = bool(ka.item() > 0)
    lum_rep = lum.repeat_interleave(n_starts, dim=0)  # (B*S, P, 1)
    base_scores = first_scores.repeat_interleave(n_starts, dim=0)  # (B*S, Q)
    ones = ka * torch.ones_like(lum_rep)
    for _ in range(1, n_lights):
        columns = lobes.T[chosen].transpose(-1, -2)  # (B*S, P, k)
        design = torch.cat((ones, columns), dim=-1) if with_ambient else columns
        coeff = ridge_least_squares(design, lum_rep)[..., 0]  # (B*S, [1 +] k)
        scores = base_scores
        if with_ambient:
            scores = scores - coeff[:, :1] * ambient_scores
            coeff = coeff[:, 1:]
        scores = scores - (coeff.unsqueeze(1) @ lobe_scores[chosen]).squeeze(1)
        scores.scatter_(1, chosen, float("-inf"))
        chosen = torch.cat((chosen, scores.max(dim=-1).indices.unsqueeze(1)), dim=1)
    return chosen


def _greedy_lobes_native(chosen, lum, first_scores, tables, n_lights, ka, n_starts) -> torch.Tensor:
    """:func:`_greedy_lobes_torch` by the compiled kernel, start by start."""
    lobes, tables64 = tables.lobes, tables.native
    batch, n_points, _ = lum.shape
    lights = torch.zeros(chosen.shape[0], n_lights, dtype=torch.int64)
    lights[:, :1] = chosen
    panorama = torch.arange(batch).repeat_interleave(n_starts)
    lights = native.greedy_lobes(
        lights, panorama, tables64, (lum[..., 0] @ lobes, lum[..., 0].sum(dim=-1), first_scores),
        float(ka.item()), bool(ka.item() > 0), n_points,
    )  # fmt: skip
    return lights


_SCREENING: dict[tuple, torch.Tensor] = {}


def screening_points(normals: torch.Tensor, count: int) -> torch.Tensor:
    """Indices of ``count`` of the normals spread evenly (farthest-point sampling from the first).

    Args:
        normals: (P, 3) unit normals.

    Returns:
        (min(count, P),) int64 indices.
    """
    count = min(count, normals.shape[0])
    # In float32 whatever the normals' dtype: the probe normals' symmetry makes many ties, which
    # each precision breaks its own way; float32 and float64 fits then screen the same points.
    return _cached(
        _SCREENING, _by_value(normals, count), lambda: _farthest_points(normals.float(), count)
    )


def _farthest_points(normals: torch.Tensor, count: int) -> torch.Tensor:
    chosen = [0]
    nearest = normals @ normals[0]  # cosine to the nearest chosen point
    for _ in range(count - 1):
        index = int(nearest.argmin())
        chosen.append(index)
        nearest = torch.maximum(nearest, normals @ normals[index])
    return torch.tensor(sorted(chosen), dtype=torch.int64, device=normals.device)
