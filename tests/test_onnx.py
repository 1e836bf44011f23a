"""ONNX export: refine.onnx and shading.onnx against torch in onnxruntime, and the commands
and probe.onnx and fit.onnx (lightfit_torch.onnx.probe, .fit) against the package."""

from __future__ import annotations

import json
import shutil
import subprocess
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import onnx
import pytest
import torch

from lightfit_torch.cli import main
from lightfit_torch.dense import DENSE_POINTS, dense_normals, dense_rel_rmse
from lightfit_torch.errors import LightfitError
from lightfit_torch.fit import RefineResult, fit_lights
from lightfit_torch.frames import probe_normals
from lightfit_torch.ibl import probe_radiance
from lightfit_torch.io import load_panorama
from lightfit_torch.model import shade
from lightfit_torch.onnx import common, polish
from lightfit_torch.onnx import estimator as onnx_estimator
from lightfit_torch.onnx import fit as onnx_fit
from lightfit_torch.onnx import probe as onnx_probe
from lightfit_torch.onnx.check import check_models
from lightfit_torch.onnx.common import (
    FIT_FILE,
    PROBE_FILE,
    PROBE_POINTS,
    REFINE_FILE,
    SHADING_FILE,
    TOLERANCES,
    parity_problems,
)
from lightfit_torch.onnx.estimator import stages
from lightfit_torch.onnx.polish import (
    convergence_check,
    load_refine_model,
    refine_parity,
    run_refine,
)
from lightfit_torch.onnx.shading import load_shading_model, shading_parity
from lightfit_torch.solver.search import search_effort

# A small refine.onnx keeps the export (the slow part) near ten seconds; the default N = 4 is
# the same graph with wider blocks.
LIGHTS = 2
ITERATIONS = 20
THREADS = 2
BRANCH_CUT_OPS = {"Atan", "Acos", "Asin", "Atan2"}


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    folder = tmp_path_factory.mktemp("models")
    args = ["export-onnx", "--out", str(folder), "--lights", str(LIGHTS), "--quality-rotations"]
    assert main(args + ["1", "--iterations", str(ITERATIONS)]) == 0
    return folder


@pytest.fixture(scope="module")
def refine_model(models):
    return load_refine_model(models / REFINE_FILE, threads=THREADS)


def test_export_writes_both_models_with_their_descriptions(models) -> None:
    for name, inputs, outputs in (
        (SHADING_FILE, ["normals", "ambient", "directions", "radiance", "ka"], ["probe_radiance"]),
        (
            REFINE_FILE,
            ["targets", "normals", "ambient", "directions", "radiance", "ka"],
            ["fitted_ambient", "fitted_directions", "fitted_radiance", "rel_rmse"],
        ),
    ):
        model = onnx.load(str(models / name))
        description = json.loads((models / name).with_suffix(".json").read_text())
        embedded = {entry.key: entry.value for entry in model.metadata_props}
        assert json.loads(embedded["lightfit"]) == description
        assert [spec["name"] for spec in description["inputs"]] == inputs
        assert [spec["name"] for spec in description["outputs"]] == outputs
        assert [value.name for value in model.graph.input] == inputs
        assert [value.name for value in model.graph.output] == outputs
        assert model.opset_import[0].version == description["opset"] == 17
        assert "+Y up" in description["frame"] and "radiance" in description["units"]
        ops = {node.op_type for node in model.graph.node}
        assert not ops & BRANCH_CUT_OPS, f"{name} holds angle functions {ops & BRANCH_CUT_OPS}"

    shading = json.loads((models / "shading.json").read_text())
    assert shading["inputs"][2]["shape"] == ["B", "N", 3]
    refine = json.loads((models / "refine.json").read_text())
    assert (refine["lights"], refine["iterations"], refine["unknowns"]) == (LIGHTS, ITERATIONS, 13)
    assert refine["inputs"][0]["shape"] == ["B", "P", 3]
    assert refine["inputs"][3]["shape"] == ["B", LIGHTS, 3]
    assert refine["precision"] == "float64"


def test_shading_onnx_matches_shade_on_the_whole_grid(models) -> None:
    report = shading_parity(load_shading_model(models / SHADING_FILE, threads=THREADS))
    assert report["cases"] == 27
    assert report["max_rel_error"] <= TOLERANCES["shading_rel"], report
    assert report["passed"]


def test_fit_onnx_matches_torch_on_real_and_synthetic_targets(refine_model) -> None:
    normals = probe_normals(320)
    panoramas = common.bundled_panoramas()
    problems = parity_problems(normals, LIGHTS, panoramas, rotations=2, synthetic=32)
    assert problems["real"].shape == (16, 320, 3)
    for kind, ka in (("real", 1.0), ("synthetic", common.SYNTHETIC_KA)):
        report = refine_parity(refine_model, problems[kind], normals, ka)
        assert report["fraction_within_tolerance"] >= TOLERANCES["fit_fraction"], report
        assert report["passed"], report
        # The fits are real fits, not a start passed through.
        assert report["median_rel_rmse"] < 0.2


@pytest.mark.parametrize(("batch", "points", "ka"), [(1, 80, 1.0), (5, 1280, 0.0), (3, 20, 0.3)])
def test_fit_onnx_serves_any_batch_and_probe_size(refine_model, batch, points, ka) -> None:
    normals = probe_normals(points)
    generator = torch.Generator().manual_seed(points)
    lights = common.random_light_sets(batch, LIGHTS + 1, generator)
    targets = shade(normals, *lights, ka)
    report = refine_parity(refine_model, targets, normals, ka)
    assert report["problems"] == batch and report["passed"], report


def test_fit_onnx_converges_from_within_10_degrees(refine_model) -> None:
    report = convergence_check(refine_model, probe_normals(320), problems=24)
    assert report["max_rel_rmse"] <= TOLERANCES["converged_rel_rmse"], report


def test_fit_onnx_keeps_radiances_non_negative_and_directions_unit(refine_model) -> None:
    normals = probe_normals(320)
    generator = torch.Generator().manual_seed(5)
    targets = shade(normals, *common.random_light_sets(8, 5, generator))
    start = polish.start_lights(targets, normals, LIGHTS)
    ambient, directions, radiance, rel_rmse = run_refine(
        refine_model, targets, normals, *start, 1.0
    )
    assert (ambient >= 0).all() and (radiance >= 0).all()
    np.testing.assert_allclose(np.linalg.norm(directions, axis=-1), 1.0, atol=1e-6)
    assert rel_rmse.shape == (8,) and np.isfinite(rel_rmse).all()


def test_check_onnx_prints_a_passing_json_report(models, capsys) -> None:
    args = ["check-onnx", str(models), "--rotations", "1", "--synthetic", "16"]
    status = main(args + ["--threads", str(THREADS)])
    report = json.loads(capsys.readouterr().out)
    assert status == 0 and report["passed"], report
    assert report["versions"]["onnxruntime"] and report["versions"]["torch"] == torch.__version__
    assert report["execution_provider"] == "CPUExecutionProvider"
    assert report["refine"]["real"]["problems"] == 8
    # probe.onnx and fit.onnx: parity with the package, and the quality bar on 8 pairs.
    assert report["probe"]["panoramas"] == 8 and report["probe"]["passed"]
    assert report["fit"]["parity"]["problems"] == 8 + 16 and report["fit"]["parity"]["passed"]
    quality = report["fit"]["quality"]
    assert quality["pairs"] == 8 and quality["fraction_within"] >= 0.95, quality
    assert report["fit_model"]["effort"] == asdict(search_effort(LIGHTS))
    assert report["refine_model"] == {
        "lights": LIGHTS,
        "iterations": ITERATIONS,
        "precision": "float64",
        "probe_normals": PROBE_POINTS,
    }


def _bad_folder(tmp_path, models, shading: bytes | None, fit: bytes | None, estimator=None):
    folder = tmp_path / "bad"
    folder.mkdir()
    for name in (PROBE_FILE, FIT_FILE):
        (folder / name).write_bytes((models / name).read_bytes())
    if estimator is not None:
        (folder / FIT_FILE).write_bytes(estimator)
    for name, content in ((SHADING_FILE, shading), (REFINE_FILE, fit)):
        if content is not None:
            (folder / name).write_bytes(content)
    return folder


@pytest.mark.parametrize(
    ("case", "expected"),
    [
        ("missing folder", "no such folder"),
        ("not onnx", "shading.onnx: not an ONNX model"),
        ("empty file", "shading.onnx: not an ONNX model"),
        ("missing fit", "refine.onnx: no such file"),
        ("shading as fit", "refine.onnx: expected inputs (targets, normals, ambient"),
        ("fit as shading", "shading.onnx: expected inputs (normals, ambient, directions"),
        ("probe as estimator", "fit.onnx: not a lightfit fit model"),
        ("refine as estimator", "fit.onnx: not a lightfit fit model"),
    ],
)
def test_check_onnx_on_bad_input_says_one_line(tmp_path, models, capsys, case, expected) -> None:
    shading = (models / SHADING_FILE).read_bytes()
    fit = (models / REFINE_FILE).read_bytes()
    folder = {
        "missing folder": lambda: tmp_path / "nowhere",
        "not onnx": lambda: _bad_folder(tmp_path, models, b"this is not a model\n", fit),
        "empty file": lambda: _bad_folder(tmp_path, models, b"", fit),
        "missing fit": lambda: _bad_folder(tmp_path, models, shading, None),
        "shading as fit": lambda: _bad_folder(tmp_path, models, shading, shading),
        "probe as estimator": lambda: _bad_folder(
            tmp_path, models, shading, fit, (models / PROBE_FILE).read_bytes()
        ),
        "refine as estimator": lambda: _bad_folder(tmp_path, models, shading, fit, fit),
        "fit as shading": lambda: _bad_folder(tmp_path, models, fit, fit),
    }[case]()
    assert main(["check-onnx", str(folder)]) == 1
    captured = capsys.readouterr()
    assert captured.out == ""
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and expected in lines[0], captured.err
    assert "Traceback" not in captured.err


def test_a_model_with_a_wrong_input_shape_is_refused(tmp_path, models) -> None:
    model = onnx.load(str(models / SHADING_FILE))
    model.graph.input[0].type.tensor_type.shape.dim[1].dim_value = 4
    onnx.save(model, str(tmp_path / SHADING_FILE))
    with pytest.raises(LightfitError, match=r"normals of shape \(P, 3\), got \(P, 4\)"):
        load_shading_model(tmp_path / SHADING_FILE)


def test_check_models_refuses_a_folder_without_panoramas(tmp_path, models) -> None:
    with pytest.raises(LightfitError, match="not a folder of .exr or .hdr"):
        check_models(models, panoramas=tmp_path)


@pytest.mark.parametrize(
    "args",
    [
        ["--lights", "0"],
        ["--lights", "11"],
        ["--iterations", "0"],
        ["--opset", "9"],
        ["--quality-rotations", "-1"],
    ],
)
def test_export_onnx_refuses_bad_options(capsys, args) -> None:
    with pytest.raises(SystemExit) as exit_info:
        main(["export-onnx", "--out", "unused", *args])
    assert exit_info.value.code == 2
    assert "expected" in capsys.readouterr().err


def test_export_refuses_a_fitter_that_does_not_trace(tmp_path, monkeypatch) -> None:
    def mistraced(targets, normals, ambient, directions, radiance, ka, iterations, solve=None):
        residual = shade(normals, ambient, directions, radiance, ka) - targets
        residual.view(-1).mul_(0.0)  # torch sees a perfect fit; the tracer loses the write
        rel_rmse = (
            residual.square().sum(dim=(-1, -2)).sqrt() / targets.square().sum(dim=(-1, -2)).sqrt()
        )
        return RefineResult(ambient, directions, radiance, rel_rmse)

    monkeypatch.setattr(polish, "refine_lights", mistraced)
    with pytest.raises(LightfitError, match="disagrees with torch"):
        polish.export_refine(tmp_path / REFINE_FILE, n_lights=1, iterations=1)
    assert not list(tmp_path.iterdir())


# probe.onnx and fit.onnx (lightfit_torch.onnx.probe, .estimator and .fit)


def _samples():
    return common.panorama_files(common.bundled_panoramas())


@pytest.fixture(scope="module")
def estimator(models):
    return onnx_fit.load_estimator(models / FIT_FILE, threads=THREADS)


def test_probe_and_fit_descriptions_say_what_the_models_compute(models) -> None:
    for name in (PROBE_FILE, FIT_FILE):
        model = onnx.load(str(models / name))
        description = json.loads((models / name).with_suffix(".json").read_text())
        embedded = {entry.key: entry.value for entry in model.metadata_props}
        assert json.loads(embedded["lightfit"]) == description
        assert [value.name for value in model.graph.input] == [
            spec["name"] for spec in description["inputs"]
        ]
        ops = {node.op_type for node in model.graph.node}
        assert not ops & BRANCH_CUT_OPS
    fit = json.loads((models / "fit.json").read_text())
    assert [spec["name"] for spec in fit["inputs"]] == ["probe_radiance", "dense_radiance"]
    assert fit["inputs"][1]["shape"] == ["B", DENSE_POINTS, 3] and "float64" in fit["judge"]
    # The quality bar, measured at export because it was asked for (8 samples x 1 rotation).
    quality = fit["measured_quality"]
    assert quality["pairs"] == 8 and quality["fraction_within"] >= 0.95, quality
    assert "--quality-rotations 1" in quality["measured_by"]
    estimator = onnx_estimator.Estimator(probe_normals(PROBE_POINTS), LIGHTS)
    assert "measured_quality" not in onnx_fit.describe_estimator(17, estimator)
    # The budgets are search_effort's, read at export, and each stage's steps are one Loop.
    assert fit["effort"] == asdict(search_effort(LIGHTS))
    plan = stages(search_effort(LIGHTS), fit["starts"]["greedy"] + fit["starts"]["scattered"])
    assert [stage["steps"] for stage in fit["stages"]] == [stage.steps for stage in plan]
    loops = [
        node for node in onnx.load(str(models / FIT_FILE)).graph.node if node.op_type == "Loop"
    ]
    assert len(loops) == len(plan)
    assert (fit["lights"], fit["ka"], fit["inputs"][0]["shape"]) == (
        LIGHTS,
        1.0,
        ["B", PROBE_POINTS, 3],
    )
    probe = json.loads((models / "probe.json").read_text())
    assert probe["inputs"][0]["shape"] == [1, "H", "W", 3] and "multiple of 64" in probe["accepts"]
    assert [spec["shape"] for spec in probe["outputs"]] == [
        [1, PROBE_POINTS, 3],
        [1, DENSE_POINTS, 3],
    ]
    assert [value.name for value in onnx.load(str(models / PROBE_FILE)).graph.output] == [
        "probe_radiance",
        "dense_radiance",
    ]


def test_probe_onnx_equals_probe_radiance_on_the_samples(models) -> None:
    session = onnx_probe.load_probe(models / PROBE_FILE, threads=THREADS)
    report = onnx_probe.probe_parity(session, _samples()[:3])
    assert report["panoramas"] == 3 and report["passed"], report
    assert max(report["max_rel_diff"], report["max_rel_diff_dense"]) <= 1e-5, report
    # Another size of whole cells, and one the cells do not divide.
    pixels = torch.rand(128, 384, 3, generator=torch.Generator().manual_seed(3))
    got = onnx_probe.run_probe(session, pixels)
    for radiance, normals in (
        (got.probe_radiance, probe_normals(PROBE_POINTS)),
        (got.dense_radiance, dense_normals()),
    ):
        want = probe_radiance(pixels[None], normals)[0].numpy()
        assert common.relative_diff(radiance, want) <= 1e-5
    with pytest.raises(LightfitError, match="multiple of 64"):
        onnx_probe.run_probe(session, torch.rand(100, 200, 3))


# N = 3's effort (its five narrowed on 320 points, here all of the paper's probe, the best two
# going on), and one narrowing on 160 of the 320 points first, the best two of each panorama
# then on all of them.
NARROWING = replace(search_effort(3), keep=4, narrow_points=160, narrow_until=12, narrow_keep=2)
# And narrowing twice, as N = 5-8 does: the four on 120 points until 8 iterations, the best
# three on 160 until 12, the best two on all of them.
TWICE = replace(NARROWING, pre_narrow_points=120, pre_narrow_until=8, pre_narrow_keep=3)


@pytest.mark.parametrize(
    "effort", [search_effort(3), NARROWING, TWICE], ids=["n3", "narrowing", "twice"]
)
def test_traced_estimator_is_the_torch_backends_search(effort) -> None:
    """The traceable estimator in torch against fit_lights (torch backend, float64, the starts
    of lightfit fit, judged by the dense targets), problem by problem, at N = 3 (scattered
    starts, five refined; fit.onnx's N = 2 is checked by check-onnx), with N = 3's effort and
    with a narrowing stage: the same starts and budgets give the same lights (on the paper's
    probe of 320 points, a quarter of the work of the exported one's)."""
    n_lights, normals, dense = 3, probe_normals(320), dense_normals()
    pixels = [load_panorama(path)[None] for path in _samples()[:4]]
    synthetic = parity_problems(normals, n_lights, None, synthetic=4, dense_normals=dense)
    targets = torch.cat([probe_radiance(p, normals) for p in pixels] + [synthetic["synthetic"]])
    dense_targets = torch.cat(
        [probe_radiance(p, dense) for p in pixels] + [synthetic["synthetic_dense"]]
    )
    estimator = onnx_estimator.Estimator(normals, n_lights, effort=effort)
    assert [stage.points for stage in estimator.plan][-3:] == (
        ["pre_narrow", "narrow", "all"] if effort.pre_narrow_points
        else ["screen", "narrow", "all"] if effort.narrow_points else ["screen", "screen", "all"]
    )  # fmt: skip
    with torch.no_grad():
        got = estimator(targets, dense_targets)
    want = onnx_fit.reference_search(targets, dense_targets, n_lights, 1.0, effort, faces=320)
    got_d, got_r = onnx_fit.sorted_lights(got[1], got[2])
    want_d, want_r = onnx_fit.sorted_lights(want.directions, want.radiance)
    scale = np.abs(want_r).max(axis=(1, 2), keepdims=True)
    same = (np.abs(got_r - want_r) <= 1e-5 * scale).all(axis=(1, 2))
    same &= (np.abs(got_d - want_d) <= 1e-5).all(axis=(1, 2))
    verdict = onnx_fit.parity_verdict(
        onnx_fit.Lights(*(x.numpy() for x in got)), want, targets, dense_targets, n_lights, 1.0,
        effort, faces=320,
    )  # fmt: skip
    assert verdict.passed.all(), verdict
    assert same.sum() >= 1


# fit.onnx's parity check: it passes the answers a right model gives where a rounding flip
# changed which start won, and fails the answers of wrong models.


def _flip_problems():
    """Four sample panoramas at the paper's 320 points (N = 2), the torch reference's answers,
    and for each problem the torch answer of the start that ends farthest from it (what
    fit.onnx gives where a rounding flip lets that start win)."""
    n_lights, normals, effort = LIGHTS, probe_normals(320), search_effort(LIGHTS)
    pixels = [load_panorama(path)[None] for path in _samples()[:4]]
    targets = torch.cat([probe_radiance(p, normals) for p in pixels])
    dense_targets = torch.cat([probe_radiance(p, dense_normals()) for p in pixels])
    want = onnx_fit.reference_search(targets, dense_targets, n_lights, 1.0, effort, faces=320)
    starts = onnx_fit.reference_starts(targets, n_lights, 1.0, effort, faces=320)
    count = starts.shape[1]
    alone = fit_lights(
        targets.double().repeat_interleave(count, dim=0), probe_normals(320, torch.float64),
        n_lights, 1.0,
        backend="torch", effort=effort, starts=starts.reshape(-1, 1, n_lights, 3),
    )  # fmt: skip
    repeated = onnx_fit.Lights(
        *(np.asarray(x).repeat(count, axis=0)
          for x in (want.ambient, want.directions, want.radiance, want.rel_rmse))
    )  # fmt: skip
    radiance_rel = onnx_fit.lights_diff(alone, repeated)[0].reshape(len(targets), count)
    pick = radiance_rel.argmax(axis=1) + count * np.arange(len(targets))
    flipped = onnx_fit.Lights(
        *(x[pick].float().numpy()
          for x in (alone.ambient, alone.directions, alone.radiance, alone.rel_rmse))
    )  # fmt: skip
    return targets, dense_targets, want, flipped, effort


def test_fit_parity_passes_the_answer_of_another_start_and_fails_a_missing_ambient() -> None:
    targets, dense_targets, want, flipped, effort = _flip_problems()
    verdict = onnx_fit.parity_verdict(
        flipped, want, targets, dense_targets, LIGHTS, 1.0, effort, faces=320
    )
    assert (~verdict.within).any(), verdict  # the flip really moved some answers
    assert verdict.passed.all() and verdict.own_start[~verdict.within].all(), verdict
    # The same answers without their ambient: no start's answer, and not a minimum.
    broken = flipped._replace(ambient=np.zeros_like(flipped.ambient))
    verdict = onnx_fit.parity_verdict(
        broken, want, targets, dense_targets, LIGHTS, 1.0, effort, faces=320
    )
    assert not verdict.passed.any(), verdict


def _without_ambient(self, stage, targets_t, goal, target_sums):
    """``Estimator._problem`` with the ambient term left out of the model (held at 0)."""
    normals = {"screen": self.coarse_normals, "narrow": self.narrow_normals}.get(
        stage.points, self.normals
    )
    return onnx_estimator.TracedProjected(normals, targets_t, 0.0, True, goal, target_sums)


def _slopes_negated(original):
    def rows(self, directions, shape):
        """``TracedProjected.rows`` with the sign of the clamped cosine's slopes wrong."""
        rows = original(self, directions, shape)
        n_lights = directions.shape[1]
        return torch.cat((rows[:, :n_lights], -rows[:, n_lights:]), dim=1)

    return rows


@pytest.mark.parametrize("fault", ["missing ambient", "wrong slope sign"])
def test_fit_parity_fails_a_wrong_estimator(tmp_path, monkeypatch, fault) -> None:
    """A fit.onnx exported from a broken estimator (it traces and exports, and agrees with
    its own broken torch code) fails the parity check against the torch backend."""
    if fault == "missing ambient":
        monkeypatch.setattr(onnx_estimator.Estimator, "_problem", _without_ambient)
    else:
        original = onnx_estimator.TracedProjected.rows
        monkeypatch.setattr(onnx_estimator.TracedProjected, "rows", _slopes_negated(original))
    path = onnx_fit.export_estimator(tmp_path / FIT_FILE, LIGHTS, 1.0, 17)
    monkeypatch.undo()
    model = onnx_fit.load_estimator(path, threads=THREADS)
    problems = parity_problems(
        probe_normals(PROBE_POINTS), LIGHTS, common.bundled_panoramas(), rotations=1,
        synthetic=8, dense_normals=dense_normals(),
    )  # fmt: skip
    report = onnx_fit.estimator_parity(
        model,
        torch.cat((problems["real"], problems["synthetic"])),
        torch.cat((problems["real_dense"], problems["synthetic_dense"])),
    )
    assert not report["passed"], report
    assert report["out_of_tolerance"]["unexplained"] >= 4, report


NODE = shutil.which("node")
JS = Path(__file__).resolve().parents[1] / "export" / "js"


@pytest.mark.skipif(
    NODE is None or not (JS / "node_modules" / "onnxruntime-node").is_dir(),
    reason="node or onnxruntime-node missing (npm ci --prefix export/js, run by make setup)",
)
def test_javascript_client_gets_the_clis_lights_from_pixels(models, tmp_path) -> None:
    """export/js/lights_from_panorama.mjs runs probe.onnx and fit.onnx in onnxruntime-node on
    a sample's pixels and gets the record of `lightfit fit` (same starts, same budgets): its
    lights within 1e-4 relative, or a dense error within the quality bar of the record's."""
    sample = _samples()[0]
    pixels = load_panorama(sample)
    (tmp_path / "pixels.f32").write_bytes(pixels.numpy().astype("<f4").tobytes())
    height, width = pixels.shape[:2]
    result = subprocess.run(
        [NODE, str(JS / "lights_from_panorama.mjs"), str(models), str(tmp_path / "pixels.f32"),
         str(width), str(height)],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert result.returncode == 0, result.stderr
    js = json.loads(result.stdout)
    out = tmp_path / "record.jsonl"
    assert main(["fit", str(sample), "--lights", str(LIGHTS), "--out", str(out)]) == 0
    record = json.loads(out.read_text().splitlines()[0])

    def lights(entry):
        directions = np.array([light["direction"] for light in entry["lights"]])
        rgb = np.array([light["rgb"] for light in entry["lights"]])
        directions, rgb = onnx_fit.sorted_lights(directions[None], rgb[None])
        return np.array(entry["ambient"], dtype=np.float64), directions[0], rgb[0]

    (js_ambient, js_directions, js_rgb), (ambient, directions, rgb) = lights(js), lights(record)
    values_js, values = (
        np.concatenate((js_ambient, js_rgb.ravel())),
        np.concatenate((ambient, rgb.ravel())),
    )
    scale = np.maximum(np.abs(values), 1e-2 * np.abs(values).max())
    same = (np.abs(values_js - values) <= 1e-4 * scale).all() and (
        np.abs(js_directions - directions) <= 1e-4
    ).all()
    truth = probe_radiance(pixels[None], dense_normals())[0]
    dense = [
        float(dense_rel_rmse(truth, *(torch.from_numpy(x).float() for x in entry), 1.0))
        for entry in ((js_ambient, js_directions, js_rgb), (ambient, directions, rgb))
    ]
    assert same or dense[0] <= onnx_fit.QUALITY_RATIO * dense[1], (values_js, values, dense)
