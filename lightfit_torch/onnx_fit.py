"""probe.onnx and fit.onnx: panorama pixels to lights in ONNX Runtime, and their checks.

- ``probe.onnx``: :class:`lightfit_torch.onnx_probe.ProbeAndDense` (the probe step of
  ``ibl.probe_radiance``), pixels (1, H, W, 3) -> probe radiances (1, P, 3) and the dense
  targets (1, D, 3) at ``dense.dense_normals()``, H and W dynamic multiples of the 64 x 128
  cells.
- ``fit.onnx``: :class:`lightfit_torch.onnx_estimator.Estimator` (lightfit's starts, screening
  and refinement at fixed budgets from ``search.search_effort``, the refined starts judged by
  their dense error as ``search._judged``), probe radiances (B, P, 3) and dense targets
  (B, D, 3) -> ambient, directions, radiance, rel_rmse; each stage's driver steps are one ONNX
  Loop (``onnx_estimator.looped``).

Checks (``lightfit check-onnx``): :func:`probe_parity` against ``ibl.probe_radiance``,
:func:`estimator_parity` against the torch backend's search in float64 problem by problem, and
:func:`estimator_quality`, the dense error (``dense``) against ``lightfit fit``'s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, NamedTuple

import numpy as np
import torch

from lightfit_torch.dense import DENSE_POINTS, dense_normals, dense_rel_rmse
from lightfit_torch.errors import LightfitError
from lightfit_torch.fit import FITTING_FACES, LightFit, fit_lights
from lightfit_torch.frames import luminance, probe_normals
from lightfit_torch.model import shade
from lightfit_torch.onnx_estimator import Estimator, scattered_directions
from lightfit_torch.onnx_probe import CELLS, ProbeAndDense, accepts
from lightfit_torch.search import Effort

if TYPE_CHECKING:
    import onnxruntime

__all__ = [
    "EstimatorModel",
    "Lights",
    "Probe",
    "describe_estimator",
    "describe_probe",
    "estimator_parity",
    "estimator_quality",
    "export_estimator",
    "export_probe",
    "load_estimator",
    "load_probe",
    "probe_parity",
    "record_quality",
    "reference_search",
    "run_estimator",
    "run_probe",
    "sorted_lights",
]

# The probe the models take: that of `lightfit fit` (fit.FITTING_FACES).
PROBE_POINTS = FITTING_FACES
# probe.onnx against ibl.probe_radiance: elementwise relative difference.
PROBE_REL = 1e-5
# fit.onnx against the torch backend (float64), lights in luminance order: radiances relative
# to max(|value|, 1 % of the problem's largest), directions in degrees, rel_rmse absolute.
PARITY = {"radiance_rel": 1e-4, "direction_deg": 0.01, "rel_rmse_abs": 1e-6}
# A problem outside them has met a rounding-level flip of a decision (an accepted step, the
# order of two starts) and ended in another minimum: its dense error, which the judge chooses
# by, may be at most this far above torch's.
PARITY_DENSE_EXCESS = 1e-4
# The dense normals of probe.onnx's second output and of fit.onnx's judge.
_DENSE_NORMALS = "lightfit_torch.dense.dense_normals()"
# The quality bar: fit.onnx's dense error at most 2 % above lightfit fit's on 95 % of pairs.
QUALITY_RATIO = 1.02
QUALITY_FRACTION = 0.95


def _shapes(n_lights: int | str) -> dict[str, list]:
    from lightfit_torch.onnx_export import _spec

    return {
        "probe_in": [_spec("pixels", (1, "H", "W", 3), "linear RGB radiance, equirectangular")],
        "probe_out": [
            _spec("probe_radiance", (1, PROBE_POINTS, 3), "true probe radiance at the normals"),
            _spec(
                "dense_radiance",
                (1, DENSE_POINTS, 3),
                "true probe radiance at the dense normals (fit.onnx's judge)",
            ),
        ],
        "fit_in": [
            _spec("probe_radiance", ("B", PROBE_POINTS, 3), "probe radiances (probe.onnx)"),
            _spec(
                "dense_radiance",
                ("B", DENSE_POINTS, 3),
                "true probe radiances at the dense normals (probe.onnx), for the judge",
            ),
        ],
        "fit_out": [
            _spec("ambient", ("B", 3), "ambient RGB radiance, >= 0"),
            _spec("directions", ("B", n_lights, 3), "unit vectors towards the lights"),
            _spec("radiance", ("B", n_lights, 3), "RGB radiance of each light, >= 0, unsorted"),
            _spec("rel_rmse", ("B",), "||model - targets|| / ||targets|| on the probe points"),
        ],
    }


def _common(kind: str, model: str, opset: int) -> dict[str, Any]:
    from lightfit_torch.onnx_export import _FRAME, _UNITS, FORMAT_VERSION, _versions

    return {
        "format": "lightfit-onnx",
        "format_version": FORMAT_VERSION,
        "model": model,
        "kind": kind,
        "opset": int(opset),
        "exported_with": _versions(),
        "frame": _FRAME,
        "units": _UNITS,
    }


def describe_probe(opset: int) -> dict[str, Any]:
    """The JSON description of probe.onnx."""
    from lightfit_torch.onnx_export import PROBE_FILE

    shapes = _shapes("N")
    rows, cols = CELLS
    return dict(
        _common("probe", PROBE_FILE, opset),
        equation=(
            "probe_radiance[p] = sum over cells of max(0, dot(normals[p], m_cell)) / pi, cells "
            "wholly lit by normals[p] summed before the product (METHOD.md, eqs. 1-3, 3a, 3b); "
            "dense_radiance the same at dense_normals[p]"
        ),
        method=(
            f"lightfit_torch.ibl.probe_radiance with its {rows} x {cols} cells: flux-weighted "
            "direction moments per cell in float64, lit cells as runs of prefix sums, crossed "
            "cells clamped one by one; one step over the normals and the dense normals, split"
        ),
        accepts=(
            f"H a multiple of {rows} and W a multiple of {cols} (e.g. 1024 x 512, 2048 x 1024), "
            "any such size; other sizes give a wrong answer or an error"
        ),
        normals=f"lightfit_torch.frames.probe_normals({PROBE_POINTS})",
        dense_normals=_DENSE_NORMALS,
        inputs=shapes["probe_in"],
        outputs=shapes["probe_out"],
        dynamic_axes={"H": "panorama rows", "W": "panorama columns"},
    )


def describe_estimator(opset: int, estimator: Estimator) -> dict[str, Any]:
    """The JSON description of fit.onnx: what it computes, its budgets."""
    from lightfit_torch.onnx_export import FIT_FILE

    shapes = _shapes(estimator.n_lights)
    return dict(
        _common("fit", FIT_FILE, opset),
        equation=(
            "minimise 0.5 sum_p,c (ka ambient_c + sum_k radiance_kc max(0, n_p . d_k) - "
            "L_pc)^2 over ambient, radiance >= 0 and unit d_k (METHOD.md, eqs. 4-9, 12)"
        ),
        method=(
            "lightfit's search for the default model, as the torch backend runs it in float64 "
            "(lightfit_torch.search): greedy matching-pursuit and scattered starts, screening "
            "on an even subset of the probe points, refinement of the best on all of them by "
            "variable-projection Levenberg-Marquardt, the refined start with the lowest dense "
            "error kept (judge); each stage runs the fixed number of driver steps below (a "
            "start that has converged or used its iterations stays put), as one ONNX Loop"
        ),
        judge=(
            "of each panorama's refined starts (the last stage's), the one whose lights (their "
            "radiances the optimum on the probe points) minimise sum_p,c (shade(dense_normals"
            "[p]) - dense_radiance[p, c])^2, in float64, wins, as lightfit fit chooses with "
            "its panoramas' dense targets (lightfit_torch.search._judged): a start that fits "
            "the probe points a little better can shade worse between them"
        ),
        lights=estimator.n_lights,
        ka=estimator.ka,
        precision="float64",
        normals=f"lightfit_torch.frames.probe_normals({PROBE_POINTS})",
        dense_normals=_DENSE_NORMALS,
        inputs=shapes["fit_in"],
        outputs=shapes["fit_out"],
        dynamic_axes={"B": "panoramas"},
        **estimator.describe(),
    )


def export_probe(path: str | Path, opset: int) -> Path:
    """Export the probe step to ONNX (``probe.onnx`` and its JSON), checked against the traced
    module on an example (``probe_parity`` checks it against ``ibl.probe_radiance``)."""
    from lightfit_torch.onnx_export import _export

    module = ProbeAndDense(probe_normals(PROBE_POINTS), dense_normals()).eval()
    generator = torch.Generator().manual_seed(0)
    rows, cols = CELLS
    example = torch.rand(1, 2 * rows, 2 * cols, 3, generator=generator)
    path = _export(module, (example,), Path(path), describe_probe(opset))
    got = run_probe(load_probe(path), example[0])
    with torch.no_grad():
        want = [radiance[0].numpy() for radiance in module(example)]
    worst = max(_relative(g, w) for g, w in zip(got, want, strict=True))
    _refuse_unless(path, worst <= PROBE_REL, "the probe step")
    return path


def export_estimator(
    path: str | Path, n_lights: int, ka: float, opset: int, effort: Effort | None = None
) -> Path:
    """Export the estimator to ONNX (``fit.onnx`` and its JSON), checked on an example.

    Args:
        effort: the search effort (default ``search.search_effort(n_lights)``, read now).
    """
    from lightfit_torch.onnx_estimator import looped
    from lightfit_torch.onnx_export import _export, _random_light_sets

    estimator = Estimator(probe_normals(PROBE_POINTS), n_lights, ka, effort).eval()
    generator = torch.Generator().manual_seed(0)
    lights = _random_light_sets(2, n_lights, generator)
    example = shade(probe_normals(PROBE_POINTS), *lights, ka)
    dense = shade(dense_normals(), *lights, ka)
    module = looped(estimator, example, dense)
    path = _export(module, (example, dense), Path(path), describe_estimator(opset, estimator))
    got = run_estimator(load_estimator(path), example, dense)
    with torch.no_grad():
        want = [x.numpy() for x in estimator(example, dense)]
    agree = np.abs(got.rel_rmse - want[3]).max() <= PARITY["rel_rmse_abs"]
    _refuse_unless(path, bool(agree), "the estimator")
    return path


def _refuse_unless(path: Path, agree: bool, what: str) -> None:
    if not agree:
        path.unlink()
        path.with_suffix(".json").unlink()
        raise LightfitError(
            f"{path}: the exported {what} disagrees with torch on its example; no model written"
        )


def _relative(got: np.ndarray, want: np.ndarray) -> float:
    """Largest elementwise |got - want| / |want| (inf where either is not finite)."""
    got, want = got.astype(np.float64), want.astype(np.float64)
    if got.shape != want.shape or not np.isfinite(got).all():
        return math.inf
    scale = np.maximum(np.abs(want), np.finfo(np.float32).tiny)
    return float((np.abs(got - want) / scale).max())


def _description(path: Path, kind: str) -> dict[str, Any]:
    from lightfit_torch.onnx_export import _check_values, _load_checked_model

    model, description = _load_checked_model(path)
    if description.get("kind") != kind:
        raise LightfitError(f"{path}: not a lightfit {kind} model (its metadata says otherwise)")
    shapes = _shapes(description.get("lights", "N"))
    prefix = "probe" if kind == "probe" else "fit"
    _check_values(path, "input", model.graph.input, shapes[f"{prefix}_in"])
    _check_values(path, "output", model.graph.output, shapes[f"{prefix}_out"])
    return description


def load_probe(path: str | Path, threads: int | None = None) -> onnxruntime.InferenceSession:
    """An onnxruntime session of a probe.onnx, its inputs, outputs and metadata checked."""
    from lightfit_torch.onnx_export import _session

    path = Path(path)
    _description(path, "probe")
    return _session(path, threads)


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
    """An onnxruntime session of a fit.onnx, its inputs, outputs and metadata checked."""
    from lightfit_torch.onnx_export import _session

    path = Path(path)
    description = _description(path, "fit")
    return EstimatorModel(_session(path, threads, spinning), description, path)


class Probe(NamedTuple):
    """probe.onnx's outputs for one panorama, float32: probe_radiance (P, 3) at the probe
    normals, dense_radiance (D, 3) at ``dense.dense_normals()``."""

    probe_radiance: np.ndarray
    dense_radiance: np.ndarray


def run_probe(session: onnxruntime.InferenceSession, pixels) -> Probe:
    """Run a probe.onnx on one panorama's pixels (H, W, 3): its :class:`Probe`.

    Raises:
        LightfitError: a size the probe step does not take.
    """
    pixels = np.ascontiguousarray(np.asarray(pixels, dtype=np.float32))
    if pixels.ndim != 3 or pixels.shape[-1] != 3 or not accepts(*pixels.shape[:2]):
        raise LightfitError(
            f"probe.onnx takes (H, W, 3) pixels with H a multiple of {CELLS[0]} and W of "
            f"{CELLS[1]}, got {pixels.shape}"
        )
    outputs = session.run(list(Probe._fields), {"pixels": pixels[None]})
    return Probe(*(output[0] for output in outputs))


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
        name: np.ascontiguousarray(
            x.detach().cpu().numpy() if isinstance(x, torch.Tensor) else x, dtype=np.float32
        )
        for name, x in (("probe_radiance", targets), ("dense_radiance", dense_targets))
    }
    return Lights(*model.session.run(list(Lights._fields), feeds))


def sorted_lights(directions, radiance) -> tuple[np.ndarray, np.ndarray]:
    """Lights (B, N, 3) in order of decreasing luminance (as the records list them)."""
    directions, radiance = (np.asarray(x, dtype=np.float64) for x in (directions, radiance))
    order = np.argsort(-luminance(torch.from_numpy(radiance)).numpy(), axis=-1, kind="stable")
    take = order[..., None].repeat(3, axis=-1)
    return np.take_along_axis(directions, take, 1), np.take_along_axis(radiance, take, 1)


def _angle_deg(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), (a * b).sum(-1)))


def probe_parity(session: onnxruntime.InferenceSession, panoramas: list[Path]) -> dict[str, Any]:
    """probe.onnx against ``ibl.probe_radiance`` on each panorama (those of whole cells), at
    the probe normals and at the dense normals."""
    from lightfit_torch.ibl import probe_radiance
    from lightfit_torch.io import load_panorama

    normals = {"probe_radiance": probe_normals(PROBE_POINTS), "dense_radiance": dense_normals()}
    worst, checked, skipped = dict.fromkeys(normals, 0.0), 0, []
    for path in panoramas:
        pixels = load_panorama(path)
        if not accepts(*pixels.shape[:2]):
            skipped.append(path.name)
            continue
        got = run_probe(session, pixels)._asdict()
        for name, at in normals.items():
            want = probe_radiance(pixels[None], at)[0].numpy()
            worst[name] = max(worst[name], _relative(got[name], want))
        checked += 1
    return {
        "panoramas": checked,
        "skipped_sizes": skipped,
        "max_rel_diff": worst["probe_radiance"],
        "max_rel_diff_dense": worst["dense_radiance"],
        "tolerance": PROBE_REL,
        "passed": checked > 0 and max(worst.values()) <= PROBE_REL,
    }


def reference_search(
    targets: torch.Tensor,
    dense_targets: torch.Tensor,
    n_lights: int,
    ka: float,
    effort: Effort,
    faces: int = PROBE_POINTS,
) -> LightFit:
    """What fit.onnx computes: the torch backend's search in float64 with this effort, from
    its own greedy starts and the scattered starts of ``lightfit fit``, on the probe of
    ``faces`` faces (that of the exported model; the targets (B, P, 3) are given there),
    judged by the dense targets (B, D, 3) at ``dense.dense_normals()``."""
    from lightfit_torch.starts import ka_tensor, screening_points, start_directions

    targets = torch.as_tensor(targets).double()
    dense_targets = torch.as_tensor(dense_targets).double()
    normals = probe_normals(faces, dtype=torch.float64)
    subset = screening_points(normals, effort.screen_points)
    greedy = start_directions(
        targets[:, subset], normals[subset], n_lights, ka_tensor(ka, targets), effort.n_starts
    )
    scattered = scattered_directions(effort.n_random, n_lights).double()
    starts = torch.cat((greedy, scattered.expand(len(targets), -1, -1, -1)), dim=1)
    return fit_lights(
        targets, normals, n_lights, ka, backend="torch", effort=effort, starts=starts,
        dense_targets=dense_targets,
    )  # fmt: skip


def estimator_parity(
    model: EstimatorModel, targets: torch.Tensor, dense_targets: torch.Tensor
) -> dict[str, Any]:
    """fit.onnx against :func:`reference_search`, problem by problem, lights sorted, on probe
    radiances (B, P, 3) and their dense targets (B, D, 3).

    Passed when every problem is within :data:`PARITY` or ends with a dense error at most
    :data:`PARITY_DENSE_EXCESS` above torch's (another minimum as good to the judge)."""
    count = int(targets.shape[0])
    if not count:
        return {"problems": 0, "passed": True}
    ka = float(model.description["ka"])
    got = run_estimator(model, targets, dense_targets)
    want = reference_search(targets, dense_targets, model.n_lights, ka, model.effort)
    got_d, got_r = sorted_lights(got.directions, got.radiance)
    want_d, want_r = sorted_lights(want.directions.numpy(), want.radiance.numpy())
    values_got = np.concatenate((got.ambient, got_r.reshape(count, -1)), axis=1)
    values_want = np.concatenate((want.ambient.numpy(), want_r.reshape(count, -1)), axis=1)
    floor = 1e-2 * np.abs(values_want).max(axis=1, keepdims=True)
    scale = np.maximum(np.maximum(np.abs(values_want), floor), np.finfo(np.float64).tiny)
    radiance_rel = np.nan_to_num(np.abs(values_got - values_want) / scale, nan=np.inf).max(1)
    direction_deg = np.nan_to_num(_angle_deg(got_d, want_d), nan=np.inf).max(axis=1)
    rel_rmse_abs = np.nan_to_num(np.abs(got.rel_rmse - want.rel_rmse.numpy()), nan=np.inf)
    within = (
        (radiance_rel <= PARITY["radiance_rel"])
        & (direction_deg <= PARITY["direction_deg"])
        & (rel_rmse_abs <= PARITY["rel_rmse_abs"])
    )
    excess = np.nan_to_num(
        _dense_error(dense_targets, got, ka) - _dense_error(dense_targets, want, ka), nan=np.inf
    )
    others = excess[~within]
    return {
        "problems": count,
        "within_tolerance": int(within.sum()),
        "fraction_within_tolerance": float(within.mean()),
        "max_radiance_rel_diff": float(radiance_rel.max()),
        "max_direction_diff_deg": float(direction_deg.max()),
        "max_rel_rmse_abs_diff": float(rel_rmse_abs.max()),
        "max_dense_excess_out_of_tolerance": float(others.max()) if others.size else None,
        "tolerances": dict(PARITY, dense_excess_out_of_tolerance=PARITY_DENSE_EXCESS),
        "passed": bool((others <= PARITY_DENSE_EXCESS).all()),
    }


def _dense_error(dense_targets, lights: Lights | LightFit, ka: float) -> np.ndarray:
    """(B,) ``dense.dense_rel_rmse`` of lights (fit.onnx's or a fit's) on dense targets."""
    ambient, directions, radiance = (
        torch.as_tensor(x).double() for x in (lights.ambient, lights.directions, lights.radiance)
    )
    truth = torch.as_tensor(dense_targets).double()
    return dense_rel_rmse(truth, ambient, directions, radiance, ka).numpy()


def record_quality(path: str | Path, panoramas: list[Path], rotations: int) -> dict[str, Any]:
    """Measure a fit.onnx's quality bar (:func:`estimator_quality` on ``panoramas`` under
    ``rotations`` rotations) and write it in its description as ``measured_quality``, in its
    metadata and in the JSON beside it. Returns the description."""
    import onnx

    from lightfit_torch.onnx_export import _describe

    path = Path(path)
    model = load_estimator(path)
    quality = estimator_quality(model, panoramas, rotations)
    quality["measured_by"] = (
        f"lightfit export-onnx --quality-rotations {rotations}: "
        f"lightfit_torch.onnx_fit.estimator_quality on {', '.join(p.name for p in panoramas)}"
    )
    description = dict(model.description, measured_quality=quality)
    _describe(onnx.load(str(path)), path, description)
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
    from lightfit_torch.ibl import probe_radiance
    from lightfit_torch.io import load_panorama
    from lightfit_torch.onnx_export import _random_rotations

    normals, dense = probe_normals(PROBE_POINTS), dense_normals()
    turns = _random_rotations(rotations, torch.Generator().manual_seed(seed)).float()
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
