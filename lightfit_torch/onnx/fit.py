"""fit.onnx: probe radiances to lights in ONNX Runtime, by lightfit's own search, and its checks.

fit.onnx is :class:`lightfit_torch.onnx.estimator.Estimator` (lightfit's starts, screening
and refinement at fixed budgets from ``search.search_effort``, the refined starts judged by
their dense error as ``search._judged``) traced: probe radiances (B, P, 3) and dense targets
(B, D, 3) -> ambient, directions, radiance, rel_rmse; each stage's driver steps are one ONNX
Loop (``estimator.looped``).

Checks (``lightfit check-onnx``): :func:`estimator_parity` against the torch backend's search
in float64 problem by problem (:func:`parity_verdict` says why each problem passes), and
:func:`estimator_quality`, the dense error (``dense``) against ``lightfit fit``'s.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np
import torch

from lightfit_torch.dense import DENSE_POINTS, dense_normals, dense_rel_rmse
from lightfit_torch.fit import LightFit, fit_lights
from lightfit_torch.frames import luminance, probe_normals
from lightfit_torch.ibl import probe_radiance
from lightfit_torch.io import load_panorama
from lightfit_torch.model import shade
from lightfit_torch.onnx.common import (
    DENSE_NORMALS,
    FIT_FILE,
    PROBE_POINTS,
    angle_deg,
    as_float32,
    check_io,
    export_model,
    header,
    load_checked_model,
    open_session,
    random_light_sets,
    random_rotations,
    refuse_model,
    save_described,
    spec,
)
from lightfit_torch.onnx.estimator import Estimator, looped, scattered_directions
from lightfit_torch.solver.search import Effort, narrowings
from lightfit_torch.solver.starts import ka_tensor, screening_points, start_directions

if TYPE_CHECKING:
    import onnxruntime

__all__ = [
    "PARITY",
    "QUALITY_FRACTION",
    "QUALITY_RATIO",
    "EstimatorModel",
    "Lights",
    "ParityVerdict",
    "describe_estimator",
    "estimator_parity",
    "estimator_quality",
    "export_estimator",
    "lights_diff",
    "load_estimator",
    "parity_verdict",
    "record_quality",
    "reference_search",
    "reference_starts",
    "run_estimator",
    "sorted_lights",
]

# fit.onnx against the torch backend (float64), lights in luminance order: radiances relative
# to max(|value|, 1 % of the problem's largest), directions in degrees (weighted, see
# lights_diff), rel_rmse absolute. A problem outside them must be explained (parity_verdict).
PARITY = {"radiance_rel": 1e-4, "direction_deg": 0.01, "rel_rmse_abs": 1e-6}
# The floor of a radiance's scale, as a fraction of the problem's largest value.
PARITY_FLOOR = 1e-2
# The quality bar: fit.onnx's dense error at most 2 % above lightfit fit's on 95 % of pairs.
QUALITY_RATIO = 1.02
QUALITY_FRACTION = 0.95
_FLOAT32_EPS = float(np.finfo(np.float32).eps)


def _fit_io(n_lights: int | str) -> tuple[list[dict[str, Any]], list[dict[str, Any]]]:
    inputs = [
        spec("probe_radiance", ("B", PROBE_POINTS, 3), "probe radiances (probe.onnx)"),
        spec(
            "dense_radiance",
            ("B", DENSE_POINTS, 3),
            "true probe radiances at the dense normals (probe.onnx), for the judge",
        ),
    ]
    outputs = [
        spec("ambient", ("B", 3), "ambient RGB radiance, >= 0"),
        spec("directions", ("B", n_lights, 3), "unit vectors towards the lights"),
        spec("radiance", ("B", n_lights, 3), "RGB radiance of each light, >= 0, unsorted"),
        spec("rel_rmse", ("B",), "||model - targets|| / ||targets|| on the probe points"),
    ]
    return inputs, outputs


def describe_estimator(opset: int, estimator: Estimator) -> dict[str, Any]:
    """The JSON description of fit.onnx: what it computes, its budgets."""
    inputs, outputs = _fit_io(estimator.n_lights)
    return dict(
        header("fit", FIT_FILE, opset),
        equation=(
            "minimise 0.5 sum_p,c (ka ambient_c + sum_k radiance_kc max(0, n_p . d_k) - "
            "L_pc)^2 over ambient, radiance >= 0 and unit d_k (METHOD.md, eqs. 4-9, 12)"
        ),
        method=(
            "lightfit's search for the default model, as the torch backend runs it in float64 "
            "(lightfit_torch.solver.search): greedy matching-pursuit and scattered starts, "
            "screening on an even subset of the probe points, refinement of the best on all of "
            "them by variable-projection Levenberg-Marquardt, the refined start with the lowest "
            "dense error kept (judge); each stage runs the fixed number of driver steps below (a "
            "start that has converged or used its iterations stays put), as one ONNX Loop"
        ),
        judge=(
            "of each panorama's refined starts (the last stage's), the one whose lights (their "
            "radiances the optimum on the probe points) minimise sum_p,c (shade(dense_normals"
            "[p]) - dense_radiance[p, c])^2, in float64, wins, as lightfit fit chooses with "
            "its panoramas' dense targets (lightfit_torch.solver.search._judged): a start that "
            "fits the probe points a little better can shade worse between them"
        ),
        lights=estimator.n_lights,
        ka=estimator.ka,
        precision="float64",
        normals=f"lightfit_torch.frames.probe_normals({PROBE_POINTS})",
        dense_normals=DENSE_NORMALS,
        inputs=inputs,
        outputs=outputs,
        dynamic_axes={"B": "panoramas"},
        **estimator.describe(),
    )


def export_estimator(
    path: str | Path, n_lights: int, ka: float, opset: int, effort: Effort | None = None
) -> Path:
    """Export the estimator to ONNX (``fit.onnx`` and its JSON), checked on an example.

    Args:
        effort: the search effort (default ``search.search_effort(n_lights)``, read now).

    Raises:
        LightfitError: the exported model disagrees with the module (then no file is left).
    """
    estimator = Estimator(probe_normals(PROBE_POINTS), n_lights, ka, effort).eval()
    generator = torch.Generator().manual_seed(0)
    lights = random_light_sets(2, n_lights, generator)
    example = shade(probe_normals(PROBE_POINTS), *lights, ka)
    dense = shade(dense_normals(), *lights, ka)
    module = looped(estimator, example, dense)
    path = export_model(module, (example, dense), Path(path), describe_estimator(opset, estimator))
    got = run_estimator(load_estimator(path), example, dense)
    with torch.no_grad():
        want = [x.numpy() for x in estimator(example, dense)]
    agree = np.abs(got.rel_rmse - want[3]).max() <= PARITY["rel_rmse_abs"]
    refuse_model(path, bool(agree), "the estimator")
    return path


@dataclass(frozen=True)
class EstimatorModel:
    """An onnxruntime session of a fit.onnx and its description."""

    session: onnxruntime.InferenceSession
    description: dict[str, Any]
    path: Path

    @property
    def n_lights(self) -> int:
        return int(self.description["lights"])

    @property
    def effort(self) -> Effort:
        return Effort(**self.description["effort"])


def load_estimator(
    path: str | Path, threads: int | None = None, spinning: bool = False
) -> EstimatorModel:
    """An onnxruntime session of a fit.onnx, its inputs, outputs and metadata checked.

    Args:
        threads, spinning: as ``common.open_session``.

    Raises:
        LightfitError: missing file, not ONNX, not a lightfit fit model, wrong inputs or
            outputs.
    """
    path = Path(path)
    model, description = load_checked_model(path, "fit")
    expected_in, expected_out = _fit_io(description.get("lights", "N"))
    check_io(path, model, expected_in, expected_out)
    return EstimatorModel(open_session(path, threads, spinning), description, path)


class Lights(NamedTuple):
    """fit.onnx's outputs, float32: ambient (B, 3), directions (B, N, 3), radiance (B, N, 3),
    rel_rmse (B,)."""

    ambient: np.ndarray
    directions: np.ndarray
    radiance: np.ndarray
    rel_rmse: np.ndarray


def run_estimator(model: EstimatorModel, targets, dense_targets) -> Lights:
    """Run a fit.onnx on probe radiances (B, P, 3) and dense targets (B, D, 3) (the true probe
    radiances at ``dense.dense_normals()``, e.g. probe.onnx's ``dense_radiance``)."""
    feeds = {
        name: as_float32(x)
        for name, x in (("probe_radiance", targets), ("dense_radiance", dense_targets))
    }
    return Lights(*model.session.run(list(Lights._fields), feeds))


def sorted_lights(directions, radiance) -> tuple[np.ndarray, np.ndarray]:
    """Lights (B, N, 3) in order of decreasing luminance (as the records list them), float64."""
    directions, radiance = (np.asarray(x, dtype=np.float64) for x in (directions, radiance))
    order = np.argsort(-luminance(torch.from_numpy(radiance)).numpy(), axis=-1, kind="stable")
    take = order[..., None].repeat(3, axis=-1)
    return np.take_along_axis(directions, take, 1), np.take_along_axis(radiance, take, 1)


# ---------------------------------------------------------------------------------------------
# Parity with the torch backend


def reference_starts(
    targets: torch.Tensor, n_lights: int, ka: float, effort: Effort, faces: int = PROBE_POINTS
) -> torch.Tensor:
    """The starts of ``lightfit fit`` that fit.onnx searches from: the greedy starts of
    ``starts.start_directions`` on the screening points and the scattered ones, (B, S, N, 3)
    float64 unit directions, for targets (B, P, 3) at ``frames.probe_normals(faces)``."""
    targets = torch.as_tensor(targets).double()
    normals = probe_normals(faces, dtype=torch.float64)
    subset = screening_points(normals, effort.screen_points)
    greedy = start_directions(
        targets[:, subset], normals[subset], n_lights, ka_tensor(ka, targets), effort.n_starts
    )
    scattered = scattered_directions(effort.n_random, n_lights).double()
    return torch.cat((greedy, scattered.expand(len(targets), -1, -1, -1)), dim=1)


def reference_search(
    targets: torch.Tensor,
    dense_targets: torch.Tensor,
    n_lights: int,
    ka: float,
    effort: Effort,
    faces: int = PROBE_POINTS,
) -> LightFit:
    """What fit.onnx computes: the torch backend's search in float64 with this effort, from
    :func:`reference_starts`, on the probe of ``faces`` faces (that of the exported model; the
    targets (B, P, 3) are given there), judged by the dense targets (B, D, 3) at
    ``dense.dense_normals()``."""
    targets = torch.as_tensor(targets).double()
    return fit_lights(
        targets, probe_normals(faces, dtype=torch.float64), n_lights, ka, backend="torch",
        effort=effort, starts=reference_starts(targets, n_lights, ka, effort, faces),
        dense_targets=torch.as_tensor(dense_targets).double(),
    )  # fmt: skip


def _arrays(lights: Lights | LightFit) -> tuple[np.ndarray, ...]:
    return tuple(
        np.asarray(torch.as_tensor(x).double())
        for x in (lights.ambient, lights.directions, lights.radiance, lights.rel_rmse)
    )


def lights_diff(
    got: Lights | LightFit, want: Lights | LightFit
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-problem differences of two answers to B problems, lights in luminance order.

    Returns:
        (B,) each, float64, inf where either is not finite: the largest radiance difference
        (ambient included) relative to max(|want's value|, :data:`PARITY_FLOOR` of want's
        largest); the largest direction difference in degrees, that of a light whose radiance
        r is below the floor scaled by r / floor (turning a light by an angle t changes no
        probe radiance by more than r t, so a light held to t at the floor's scale is held to
        t r / floor below it; the direction of a light of no radiance is arbitrary); the
        rel_rmse difference.
    """
    got_a, got_d, got_r, got_e = _arrays(got)
    want_a, want_d, want_r, want_e = _arrays(want)
    count = got_a.shape[0]
    got_d, got_r = sorted_lights(got_d, got_r)
    want_d, want_r = sorted_lights(want_d, want_r)
    values_got = np.concatenate((got_a, got_r.reshape(count, -1)), axis=1)
    values_want = np.concatenate((want_a, want_r.reshape(count, -1)), axis=1)
    floor = PARITY_FLOOR * np.abs(values_want).max(axis=1, keepdims=True)
    scale = np.maximum(np.maximum(np.abs(values_want), floor), np.finfo(np.float64).tiny)
    radiance_rel = np.nan_to_num(np.abs(values_got - values_want) / scale, nan=np.inf).max(1)
    strength = np.maximum(np.abs(got_r).max(-1), np.abs(want_r).max(-1))  # (B, N)
    weight = np.minimum(1.0, strength / np.maximum(floor, np.finfo(np.float64).tiny))
    direction_deg = np.nan_to_num(angle_deg(got_d, want_d) * weight, nan=np.inf).max(axis=1)
    rel_rmse_abs = np.nan_to_num(np.abs(got_e - want_e), nan=np.inf)
    return radiance_rel, direction_deg, rel_rmse_abs


def _within(diff: tuple[np.ndarray, np.ndarray, np.ndarray]) -> np.ndarray:
    radiance_rel, direction_deg, rel_rmse_abs = diff
    return (
        (radiance_rel <= PARITY["radiance_rel"])
        & (direction_deg <= PARITY["direction_deg"])
        & (rel_rmse_abs <= PARITY["rel_rmse_abs"])
    )


def _dense_error(dense_targets, lights: Lights | LightFit, ka: float) -> np.ndarray:
    """(B,) ``dense.dense_rel_rmse`` of lights (fit.onnx's or a fit's) on dense targets."""
    ambient, directions, radiance = (
        torch.as_tensor(x).double() for x in (lights.ambient, lights.directions, lights.radiance)
    )
    truth = torch.as_tensor(dense_targets).double()
    return dense_rel_rmse(truth, ambient, directions, radiance, ka).numpy()


def _each_start(
    targets: torch.Tensor, n_lights: int, ka: float, effort: Effort, faces: int
) -> LightFit:
    """Each of :func:`reference_starts` searched alone in torch float64, through the stages
    it goes through in the search (screening, narrowing, refinement): (B S) answers,
    panorama-major, those the search gives where that start wins."""
    starts = reference_starts(targets, n_lights, ka, effort, faces)
    count = starts.shape[1]
    alone = starts.reshape(-1, 1, n_lights, 3)
    # A narrowing stage only runs with more survivors than it keeps: the start twice for one
    # such stage, four times for two (each keeps half).
    kept = [stage.name for stage in narrowings(effort) if stage.points and stage.keep]
    if kept:
        copies = 2 ** len(kept)
        halves = {f"{name}_keep": copies >> (k + 1) for k, name in enumerate(kept)}
        alone, effort = alone.repeat(1, copies, 1, 1), replace(effort, keep=copies, **halves)
    return fit_lights(
        torch.as_tensor(targets).double().repeat_interleave(count, dim=0),
        probe_normals(faces, dtype=torch.float64), n_lights, ka, backend="torch",
        effort=effort, starts=alone,
    )  # fmt: skip


def _refined(
    lights: Lights,
    targets: torch.Tensor,
    n_lights: int,
    ka: float,
    effort: Effort,
    faces: int,
    iterations: int | None = None,
) -> LightFit:
    """The torch float64 driver from ``lights``' directions as the only start, on every probe
    point, for ``iterations`` steps (None: the search's budget; 0: the optimal ambient and
    radiances at those directions, as the variable-projection problem defines them)."""
    budget = effort.max_iterations if iterations is None else iterations
    return fit_lights(
        torch.as_tensor(targets).double(), probe_normals(faces, dtype=torch.float64), n_lights,
        ka, backend="torch",
        effort=replace(
            effort, prune_after=0, pre_narrow_points=0, narrow_points=0, max_iterations=budget
        ),
        starts=torch.as_tensor(lights.directions).double().unsqueeze(1),
    )  # fmt: skip


def _take(lights: Lights | LightFit, index) -> Lights:
    return Lights(*(x[index] for x in _arrays(lights)))


class ParityVerdict(NamedTuple):
    """Why each of B problems passes fit.onnx's parity, or that it does not (all (B,)).

    Attributes:
        radiance_rel, direction_deg, rel_rmse_abs: :func:`lights_diff` of fit.onnx's answer
            against the reference's.
        within: all three within :data:`PARITY`.
        own_start: outside them, and fit.onnx's answer is within them of the torch answer of
            one of the problem's starts searched alone.
        minimum: outside them, not ``own_start``, and a minimum no worse than the bound.
        dense_onnx, dense_reference: dense rel_rmse of the two answers.
        dense_bound: for the problems outside, the dense error a minimum must not exceed
            (NaN for the others).
        passed: within, own_start or minimum.
    """

    radiance_rel: np.ndarray
    direction_deg: np.ndarray
    rel_rmse_abs: np.ndarray
    within: np.ndarray
    own_start: np.ndarray
    minimum: np.ndarray
    dense_onnx: np.ndarray
    dense_reference: np.ndarray
    dense_bound: np.ndarray
    passed: np.ndarray


def parity_verdict(
    got: Lights,
    want: LightFit,
    targets: torch.Tensor,
    dense_targets: torch.Tensor,
    n_lights: int,
    ka: float,
    effort: Effort,
    faces: int = PROBE_POINTS,
) -> ParityVerdict:
    """Judge fit.onnx's answers ``got`` against the reference's ``want``
    (:func:`reference_search`) on probe radiances (B, P, 3) at ``probe_normals(faces)`` and
    their dense targets (B, D, 3).

    Both run the same algorithm in float64 in a different order of operations, so they agree
    to rounding until a decision between near-equal alternatives flips: the order of two
    starts at a pruning, which starts survive, an accepted step. Most problems see no flip
    and agree within the tight :data:`PARITY` tolerances. A problem that saw one must still
    have a right answer, and a wrong model (a wrong sign, a missing term) gives none of these:

    1. ``own_start``: the answer is, within :data:`PARITY`, what the torch backend gives for
       one of the problem's starts searched alone through the same stages (``_each_start``:
       the answer the search returns where that start wins). fit.onnx then followed that
       start step for step as torch does and only the choice of the start differs; that
       choice is what the quality bar (:func:`estimator_quality`) judges over all pairs.
    2. ``minimum``: the answer is a minimum of the same problem as torch float64 defines it
       and the judge would not prefer the reference's. Its ambient and radiances are, within
       :data:`PARITY`, the optimal ones at its directions (torch's variable projection, no
       step); the torch float64 driver, from its directions alone with the search's
       iteration budget (``_refined``), lowers its rel_rmse by no more than the
       ``rel_rmse_abs`` to which :data:`PARITY` compares it (a position would not do: along
       a flat valley the driver's stopping rule, a gain below 1e-6 of the cost, leaves
       points further apart than :data:`PARITY` allows), or ends within :data:`PARITY` of
       the reference's answer (the same minimum, where fit.onnx stopped a step short of
       it); and its dense error is
       at most the larger of the reference's and of the second best of the starts' own
       answers (a single flip that loses the best start leaves at worst that), plus (N + 1)
       float32 epsilons: fit.onnx's outputs are float32, and rounding its ambient and its N
       lights moves each term of the shading by at most one epsilon of it, so the dense
       error by at most (N + 1) epsilons of the targets' norm.

    No allowance here was measured on a CPU: every bound is the reference's own answer, its
    own starts' answers, or float32 rounding. The starts and refinements run only for the
    problems outside the tight tolerances.
    """
    diff = lights_diff(got, want)
    within = _within(diff)
    count = within.shape[0]
    dense_onnx = _dense_error(dense_targets, got, ka)
    dense_reference = _dense_error(dense_targets, want, ka)
    own_start = np.zeros(count, dtype=bool)
    minimum = np.zeros(count, dtype=bool)
    bound = np.full(count, np.nan)
    outside = np.nonzero(~within)[0]
    if outside.size:
        targets = torch.as_tensor(targets).double()[outside]
        dense = torch.as_tensor(dense_targets).double()[outside]
        mine = _take(got, outside)
        starts = _each_start(targets, n_lights, ka, effort, faces)
        count_starts = starts.ambient.shape[0] // outside.size
        same = _within(lights_diff(_take(mine, np.repeat(np.arange(outside.size), count_starts)),
                                   starts)).reshape(outside.size, count_starts)  # fmt: skip
        own_start[outside] = same.any(axis=1)
        starts_dense = _dense_error(dense.repeat_interleave(count_starts, dim=0), starts, ka)
        ranked = np.sort(starts_dense.reshape(outside.size, count_starts), axis=1)
        second = ranked[:, min(1, count_starts - 1)]
        bound[outside] = np.maximum(dense_reference[outside], second) + (
            (n_lights + 1) * _FLOAT32_EPS
        )
        projected = _refined(mine, targets, n_lights, ka, effort, faces, iterations=0)
        consistent = _within(lights_diff(mine, projected))
        refined = _refined(mine, targets, n_lights, ka, effort, faces)
        gain = (projected.rel_rmse - refined.rel_rmse).numpy()
        stationary = np.nan_to_num(gain, nan=np.inf) <= PARITY["rel_rmse_abs"]
        reaches = _within(lights_diff(refined, _take(want, outside)))
        no_worse = dense_onnx[outside] <= bound[outside]
        minimum[outside] = ~own_start[outside] & consistent & (stationary | reaches) & no_worse
    return ParityVerdict(
        *diff, within, own_start, minimum, dense_onnx, dense_reference, bound,
        within | own_start | minimum,
    )  # fmt: skip


def estimator_parity(
    model: EstimatorModel, targets: torch.Tensor, dense_targets: torch.Tensor
) -> dict[str, Any]:
    """fit.onnx against :func:`reference_search`, problem by problem, on probe radiances
    (B, P, 3) and their dense targets (B, D, 3).

    Passed when every problem passes :func:`parity_verdict` (within :data:`PARITY`, or the
    torch answer of one of its own starts, or a minimum no worse than the reference's).
    """
    count = int(targets.shape[0])
    if not count:
        return {"problems": 0, "passed": True}
    ka = float(model.description["ka"])
    got = run_estimator(model, targets, dense_targets)
    want = reference_search(targets, dense_targets, model.n_lights, ka, model.effort)
    verdict = parity_verdict(got, want, targets, dense_targets, model.n_lights, ka, model.effort)
    outside = ~verdict.within
    excess = (verdict.dense_onnx - verdict.dense_reference)[outside]
    return {
        "problems": count,
        "within_tolerance": int(verdict.within.sum()),
        "fraction_within_tolerance": float(verdict.within.mean()),
        "max_radiance_rel_diff": float(verdict.radiance_rel.max()),
        "max_direction_diff_deg": float(verdict.direction_deg.max()),
        "max_rel_rmse_abs_diff": float(verdict.rel_rmse_abs.max()),
        "out_of_tolerance": {
            "problems": int(outside.sum()),
            "answer_of_an_own_start": int(verdict.own_start.sum()),
            "minimum_no_worse": int(verdict.minimum.sum()),
            "unexplained": int((~verdict.passed).sum()),
            "max_dense_excess": float(np.nan_to_num(excess, nan=np.inf).max())
            if excess.size
            else None,
        },
        "tolerances": dict(PARITY, radiance_floor=PARITY_FLOOR),
        "passed": bool(verdict.passed.all()),
    }


def record_quality(path: str | Path, panoramas: list[Path], rotations: int) -> dict[str, Any]:
    """Measure a fit.onnx's quality bar (:func:`estimator_quality` on ``panoramas`` under
    ``rotations`` rotations) and write it in its description as ``measured_quality``, in its
    metadata and in the JSON beside it. Returns the description."""
    import onnx

    path = Path(path)
    model = load_estimator(path)
    quality = estimator_quality(model, panoramas, rotations)
    quality["measured_by"] = (
        f"lightfit export-onnx --quality-rotations {rotations}: "
        f"lightfit_torch.onnx.fit.estimator_quality on {', '.join(p.name for p in panoramas)}"
    )
    description = dict(model.description, measured_quality=quality)
    save_described(onnx.load(str(path)), path, description)
    return description


def estimator_quality(
    model: EstimatorModel, panoramas: list[Path], rotations: int, seed: int = 0
) -> dict[str, Any]:
    """The quality bar: fit.onnx's dense error against ``lightfit fit``'s (``fit_lights`` with
    its defaults and the dense targets, as the CLI calls it) on each panorama under
    ``rotations`` rotations (the first the identity).

    Both fits see the same targets, the probe radiances of the turned view, and judge their
    refined starts by the same dense targets of the turned view; both are scored by
    ``dense.dense_rel_rmse`` against the same true IBL at the panorama's dense normals.

    Returns:
        ``pairs``, ``within`` (pairs whose ratio is at most :data:`QUALITY_RATIO`), the
        fraction, the worst and median ratio, ``passed`` (fraction >= :data:`QUALITY_FRACTION`).
    """
    normals, dense = probe_normals(PROBE_POINTS), dense_normals()
    turns = random_rotations(rotations, torch.Generator().manual_seed(seed)).float()
    pixels = torch.stack([load_panorama(path) for path in panoramas])
    # A view turned by R sees at normal n what the panorama gives at R n: its targets are the
    # probe radiances at R n, and lights fitted to them, turned back by R, are scored on the
    # panorama's own dense truth (computed once; the same even normals for both fits).
    truth = probe_radiance(pixels, dense).repeat(rotations, 1, 1)
    targets = torch.cat([probe_radiance(pixels, normals @ turn.T) for turn in turns])
    view_dense = torch.cat([probe_radiance(pixels, dense @ turn.T) for turn in turns])
    back = turns.repeat_interleave(len(panoramas), dim=0)  # (pairs, 3, 3), rotation-major
    ka = float(model.description["ka"])
    cli = fit_lights(targets, normals, model.n_lights, ka, dense_targets=view_dense)
    onnx = run_estimator(model, targets, view_dense)
    cli_dense = dense_rel_rmse(
        truth, cli.ambient, cli.directions @ back.transpose(-1, -2), cli.radiance, ka
    )
    onnx_directions = torch.from_numpy(onnx.directions) @ back.transpose(-1, -2)
    onnx_dense = dense_rel_rmse(
        truth, torch.from_numpy(onnx.ambient), onnx_directions, torch.from_numpy(onnx.radiance),
        ka,
    )  # fmt: skip
    ratio = (onnx_dense / cli_dense.clamp_min(1e-12)).numpy()
    within = ratio <= QUALITY_RATIO
    return {
        "panoramas": len(panoramas),
        "rotations": rotations,
        "pairs": int(ratio.size),
        "within": int(within.sum()),
        "fraction_within": float(within.mean()),
        "better_by_more_than_the_margin": int((ratio < 1.0 / QUALITY_RATIO).sum()),
        "worst_ratio": float(ratio.max()),
        "median_ratio": float(np.median(ratio)),
        "median_dense_rel_rmse_onnx": float(onnx_dense.median()),
        "median_dense_rel_rmse_lightfit_fit": float(cli_dense.median()),
        "bar": f"dense error <= {QUALITY_RATIO} x lightfit fit's on >= {QUALITY_FRACTION} of pairs",
        "passed": bool(within.mean() >= QUALITY_FRACTION),
    }
