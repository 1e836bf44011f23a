"""``lightfit preview | compare | render-probe | view``: step 3, the lights put to use.

Parsing and printing only: the pictures come from :mod:`lightfit_torch.render`, the lights
from ``lightfit fit`` records (``--from``) or from
:func:`lightfit_torch.batch.pipeline.fit_panoramas` run on the spot (``--lights``).

Every option is checked before any work (reading, fitting, rendering): a bad value is a
:class:`~lightfit_torch.errors.UsageError` (exit 2), as is a ``--from`` file that holds no
record of the panorama. A record is matched to the panorama by the file it names, resolved
(its ``path``, or its ``file`` from the records file's folder or the current directory),
never by base name alone; the closing line names the record used, by file and line.
"""

from __future__ import annotations

import argparse
import math
import os
import re
from pathlib import Path
from typing import Any

from lightfit_torch.batch.pipeline import AUTO_LIGHTS, FitOptions, fit_panoramas
from lightfit_torch.cli.options import (
    add_command,
    add_light_count_arguments,
    add_projection_argument,
)
from lightfit_torch.errors import LightfitError, UsageError
from lightfit_torch.io import Panorama, read_panorama, writable_folder, write_exr
from lightfit_torch.io.layouts import to_latlong
from lightfit_torch.records import LightSet, light_set_from_record, read_records
from lightfit_torch.render.lighting import SceneLighting, lighting_from_record, residual_path
from lightfit_torch.render.probe import MAX_PROBE_SIZE as MAX_PROBE_IMAGE
from lightfit_torch.render.scene import MATERIALS, Camera

# The largest image or window side accepted, within every OpenGL's texture limit.
MAX_SIDE = 8192
# Probe panels of the compare sheet: below 128 pixels its headings no longer fit.
MIN_PROBE_SIZE, MAX_PROBE_SIZE = 128, 1024
# What render-probe writes, by the suffix of --out.
PROBE_FORMATS = (".png", ".exr")
# Records of other panoramas named in the message of a --from that holds none of this one.
_NAMED_RECORDS = 3


def register(subparsers: argparse._SubParsersAction) -> None:
    preview = add_command(
        subparsers,
        "preview",
        description="Render white spheres and a box standing on the floor of the panorama, "
        "shaded by ambient + N directional lights (or a residual-mode record's lights and "
        "environment), each light casting a soft shadow as wide as its source, over the "
        "panorama seen through a perspective camera, to a PNG (headless, OpenGL).",
    )
    _add_lights_arguments(preview)
    preview.add_argument("--out", required=True, help="PNG file to write")
    preview.add_argument("--size", default="1280x720", help="image size WxH (default 1280x720)")
    _add_view_arguments(preview)
    preview.set_defaults(run=run_preview)

    compare = add_command(
        subparsers,
        "compare",
        description="Fit the panorama with each light count and write one PNG: per count, the "
        "panorama with the lights marked, the true IBL probe, the fitted probe (same exposure) "
        "and the error map with its scale and rel_rmse. With --lights auto --max-error E, the "
        "fit of the fewest lights whose dense error is at most E (as `lightfit fit --lights "
        "auto` chooses them), with a plot of the dense error against N beside the probes.",
    )
    compare.add_argument("panorama", help="HDR panorama (.exr, .hdr)")
    counts = compare.add_mutually_exclusive_group()
    counts.add_argument(
        "--lights", metavar="N,N,...|auto",
        help="light counts (default 1,2,4,8), or auto: the fewest lights whose dense error "
        "(rel_rmse_dense) is at most --max-error, and its error curve",
    )  # fmt: skip
    counts.add_argument(
        "--from", dest="records", metavar="FILE",
        help="one row: the lights of this panorama's record in a `lightfit fit` file (with "
        "its error curve, for a record of --lights auto)",
    )  # fmt: skip
    compare.add_argument(
        "--index", type=int, metavar="I",
        help="record of --from to use, from 0 (default: this panorama's record)",
    )  # fmt: skip
    add_light_count_arguments(compare)
    compare.add_argument("--ka", type=float, default=1.0, help="ambient coefficient (default 1.0)")
    add_projection_argument(compare)
    compare.add_argument("--out", required=True, help="PNG file to write")
    compare.add_argument(
        "--probe-size", type=int, default=256, metavar="S", help="probe images S x S (default 256)"
    )
    compare.set_defaults(run=run_compare)

    probe = add_command(
        subparsers,
        "render-probe",
        description="Render the white Lambertian probe under the lights of a `lightfit fit` "
        "record with the renderer's GLSL shader, into a float framebuffer: orthographic, "
        "camera on +Z looking towards -Z, +Y up. An .exr --out holds linear radiance and "
        "alpha; a .png one the display encoding (sRGB after the exposure preview would use).",
    )
    probe.add_argument("records", help="JSON-lines file written by `lightfit fit`")
    chosen = probe.add_mutually_exclusive_group()
    chosen.add_argument("--index", type=int, metavar="I", help="record to use, from 0 (default 0)")
    chosen.add_argument(
        "--panorama", metavar="FILE", help="use the record of this panorama (instead of --index)"
    )
    probe.add_argument(
        "--size", type=int, default=256, metavar="S", help="image S x S pixels (default 256)"
    )
    probe.add_argument(
        "--out", required=True,
        help="file to write: .exr (linear R, G, B, A) or .png (sRGB with alpha)",
    )  # fmt: skip
    probe.add_argument(
        "--exposure", type=float, metavar="EV",
        help="for a .png: display = sRGB(radiance * 2^EV) (default: preview's, from the "
        "record's panorama where it is found, else the probe's brightest point at white)",
    )  # fmt: skip
    probe.set_defaults(run=run_render_probe)

    view = add_command(
        subparsers,
        "view",
        description="Open a window showing the preview scene in real time (the scene of "
        "`lightfit preview`, 4x multisampled): drag with the mouse "
        "to look around, scroll to zoom, +/- (or up/down) to change exposure, S to toggle "
        "shadows, R to reset the view, Esc or Q to quit. Needs a display and glfw.",
    )
    _add_lights_arguments(view)
    view.add_argument("--size", default="1280x720", help="window size WxH (default 1280x720)")
    _add_view_arguments(view)
    view.set_defaults(run=run_view)


def _add_lights_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("panorama", help="HDR panorama (.exr, .hdr)")
    source = parser.add_mutually_exclusive_group()
    source.add_argument(
        "--lights", type=int, metavar="N", help="fit N lights on the spot (default 4)"
    )
    source.add_argument(
        "--from", dest="records", metavar="FILE", help="use the lights of a `lightfit fit` record"
    )
    parser.add_argument(
        "--index", type=int, metavar="I",
        help="record of --from to use, from 0 (default: this panorama's record, or the only one)",
    )  # fmt: skip
    parser.add_argument(
        "--ka", type=float, default=1.0, help="ambient coefficient for --lights (default 1.0)"
    )
    add_projection_argument(parser)


def _add_view_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--yaw",
        type=float,
        default=Camera.yaw_deg,
        metavar="DEG",
        help="azimuth looked at, 0 = panorama centre, + = right (default %(default)g)",
    )
    parser.add_argument(
        "--pitch",
        type=float,
        default=Camera.pitch_deg,
        metavar="DEG",
        help="elevation looked at, + = up (default %(default)g)",
    )
    parser.add_argument(
        "--fov",
        type=float,
        default=Camera.fov_deg,
        metavar="DEG",
        help="vertical field of view (default %(default)g)",
    )
    parser.add_argument(
        "--exposure",
        type=float,
        metavar="EV",
        help="display = sRGB(radiance * 2^EV) (default: automatic)",
    )
    parser.add_argument(
        "--material",
        metavar="|".join(MATERIALS),
        help="the objects' material: matte (white, Lambertian: the paper's model), glossy "
        "(white with a mirror coat) or metal; glossy and metal reflect the residual of a "
        "residual-mode record, else the ambient (default matte)",
    )
    # Before --material: --specular S > 0 asked for a highlight, now the glossy material.
    parser.add_argument("--specular", type=float, default=0.0, help=argparse.SUPPRESS)
    parser.add_argument(
        "--no-shadows", action="store_true", help="do not draw the projected shadows"
    )


def parse_size(text: str, option: str = "--size") -> tuple[int, int]:
    """'1280x720' -> (1280, 720); a UsageError naming the option otherwise."""
    match = re.fullmatch(r"\s*(\d+)\s*[xX×]\s*(\d+)\s*", text)
    if not match:
        raise UsageError(f"{option}: expected WxH such as 1280x720, got {text!r}")
    width, height = int(match.group(1)), int(match.group(2))
    if not (1 <= width <= MAX_SIDE and 1 <= height <= MAX_SIDE):
        raise UsageError(f"{option}: width and height must be from 1 to {MAX_SIDE}, got {text!r}")
    return width, height


def parse_light_counts(text: str) -> list[int]:
    """'1,2,4,8' -> [1, 2, 4, 8]; a UsageError otherwise (the range is ``FitOptions``')."""
    try:
        return [int(part) for part in text.split(",")]
    except ValueError:
        raise UsageError(
            f"--lights: expected light counts such as 1,2,4,8, or {AUTO_LIGHTS}, got {text!r}"
        ) from None


def _compare_options(args: argparse.Namespace) -> list[FitOptions]:
    """One fit per row of the sheet: that of ``--lights auto``, or one per light count;
    ``FitOptions`` checks them as for ``lightfit fit`` (``--max-error`` goes with auto)."""
    bounds = {
        "ka": args.ka, "max_error": args.max_error, "max_lights": args.max_lights,
        "projection": args.projection,
    }  # fmt: skip
    lights = "1,2,4,8" if args.lights is None else args.lights
    if lights.strip() == AUTO_LIGHTS:
        return [FitOptions(n_lights=AUTO_LIGHTS, **bounds)]
    return [FitOptions(n_lights=n, **bounds) for n in parse_light_counts(lights)]


def _check_camera(args: argparse.Namespace) -> None:
    if not 0.0 < args.fov < 180.0:
        raise UsageError(f"--fov: expected degrees between 0 and 180, got {args.fov:g}")
    if not -90.0 <= args.pitch <= 90.0:
        raise UsageError(f"--pitch: expected degrees from -90 to 90, got {args.pitch:g}")
    if not math.isfinite(args.yaw):
        raise UsageError(f"--yaw: expected a finite number of degrees, got {args.yaw:g}")
    if not args.specular >= 0 or not math.isfinite(args.specular):
        raise UsageError(f"--specular: expected a finite number >= 0, got {args.specular:g}")
    if args.material is None:
        args.material = "glossy" if args.specular > 0 else "matte"
    if args.material not in MATERIALS:
        raise UsageError(
            f"--material: expected one of {', '.join(MATERIALS)}, got {args.material!r}"
        )
    _check_exposure(args.exposure)


def _check_exposure(exposure: float | None) -> None:
    if exposure is not None and not math.isfinite(exposure):
        raise UsageError(f"--exposure: expected a finite number of EV, got {exposure:g}")


def _check_lights_source(args: argparse.Namespace) -> FitOptions | None:
    """The fit of ``--lights`` (None with ``--from``), checked before any work."""
    if args.records is not None:
        return None
    if args.index is not None:
        raise UsageError("--index goes with --from")
    n_lights = 4 if args.lights is None else args.lights
    return FitOptions(n_lights=n_lights, ka=args.ka, projection=args.projection)


def _numbered_records(path: str) -> list[tuple[int, Any]]:
    """The records of ``path`` (``records.read_records``) with the line each is on, from 1."""
    records = read_records(path)
    with open(path, encoding="utf-8") as stream:
        text = stream.read()
    lines = [number for number, line in enumerate(text.splitlines(), 1) if line.strip()]
    return list(zip(lines, records, strict=True))


def _record_panoramas(record: Any, records_path: str) -> list[str]:
    """Where the panorama of ``record`` may be: its ``path`` (the resolved path the fit
    recorded) where that file exists, else its ``file`` as given when absolute, or taken
    from the records file's folder and from the current directory."""
    if not isinstance(record, dict):
        return []
    recorded = record.get("path")
    if isinstance(recorded, str) and os.path.exists(recorded):
        return [recorded]
    file = record.get("file")
    if not isinstance(file, str) or not file:
        return []
    if os.path.isabs(file):
        return [file]
    folder = os.path.dirname(os.path.abspath(records_path))
    return [os.path.join(folder, file), os.path.abspath(file)]


def _is_record_of(record: Any, records_path: str, panorama_path: str) -> bool:
    for candidate in _record_panoramas(record, records_path):
        try:
            if os.path.samefile(candidate, panorama_path):
                return True
        except OSError:
            continue
    return False


def _chosen_record(
    path: str, index: int | None, panorama_path: str | None = None
) -> tuple[Any, str]:
    """Record ``index`` of ``path``, or with no index the record of ``panorama_path`` (the
    last fitted one where there are several; record 0 without a panorama); and how to name
    it: the records file, its line and the panorama it is of.

    Raises:
        UsageError: ``index`` out of range, or no record of ``panorama_path`` in ``path``.
    """
    numbered = _numbered_records(path)
    if index is not None:
        if not 0 <= index < len(numbered):
            raise UsageError(f"--index {index}: {path} holds records 0 to {len(numbered) - 1}")
    elif panorama_path is None:
        index = 0
    else:
        matches = [
            i
            for i, (_, record) in enumerate(numbered)
            if _is_record_of(record, path, panorama_path)
        ]
        if not matches:
            others = ", ".join(
                f"{_file_of(record)} (line {line})" for line, record in numbered[:_NAMED_RECORDS]
            )
            unnamed = len(numbered) - _NAMED_RECORDS
            more = f" and {unnamed} more" if unnamed > 0 else ""
            raise UsageError(
                f"--from {path}: holds no record of {panorama_path} (its records are of "
                f"{others}{more}; a record is matched by the file it names, resolved); fit "
                "the panorama, or choose a record with --index"
            )
        fitted = [i for i in matches if not _is_error(numbered[i][1])]
        index = (fitted or matches)[-1]
    line, record = numbered[index]
    return record, f"{path} line {line} (record {index}, of {_file_of(record)})"


def _file_of(record: Any) -> str:
    file = record.get("file") if isinstance(record, dict) else None
    return file if isinstance(file, str) else "no file named"


def _is_error(record: Any) -> bool:
    return not isinstance(record, dict) or "error" in record


def _recorded(
    path: str, index: int | None, panorama_path: str | None = None
) -> tuple[LightSet, Any, str]:
    """The lights of the record :func:`_chosen_record` picks, the record and its name."""
    record, where = _chosen_record(path, index, panorama_path)
    return light_set_from_record(record, where), record, where


def _fitted(panorama: Panorama, options: FitOptions) -> tuple[LightSet, dict]:
    record = fit_panoramas([panorama], options)[0]
    if "error" in record:
        raise LightfitError(record["error"])
    return light_set_from_record(record, panorama.path), record


def _lights(
    args: argparse.Namespace, panorama: Panorama, options: FitOptions | None
) -> tuple[SceneLighting, str]:
    """What the objects are lit with (``options``: the fit of ``--lights``, checked; else
    the record of ``--from``, in its mode, its residual read), and how to describe it in
    the closing line."""
    if options is None:
        record, where = _chosen_record(args.records, args.index, panorama.path)
        lighting = lighting_from_record(record, where, args.records)
        mode = ", residual mode" if lighting.residual_mode else ""
        return lighting, f"lights of {where}{mode}"
    record = fit_panoramas([panorama], options)[0]
    if "error" in record:
        raise LightfitError(record["error"])
    lighting = lighting_from_record(record, panorama.path)
    return lighting, f"{len(record['lights'])} fitted lights, rel_rmse {record['rel_rmse']:.4f}"


def _image_output(path: str) -> Path:
    """``--out`` of an image, checked before the work: a suffix PIL writes (UsageError) in a
    folder that can be written (made if missing; LightfitError)."""
    from PIL import Image

    out = Path(path)
    if Image.registered_extensions().get(out.suffix.lower()) not in Image.SAVE:
        raise UsageError(f"--out {out}: not an image name PIL can write (use a .png name)")
    writable_folder(out.parent)
    return out


def _save_image(image, out: Path) -> None:
    try:
        image.save(out)
    except OSError as error:
        raise LightfitError(f"--out {out}: cannot write ({error.strerror or error})") from None


def run_preview(args: argparse.Namespace) -> int:
    from PIL import Image

    from lightfit_torch.render import (
        PreviewScene,
        create_headless_context,
        default_exposure,
        default_stage,
    )

    width, height = parse_size(args.size)
    _check_camera(args)
    options = _check_lights_source(args)
    out = _image_output(args.out)
    ctx = create_headless_context()
    panorama = read_panorama(args.panorama, args.projection)
    lighting, described = _lights(args, panorama, options)
    background = to_latlong(panorama.pixels, panorama.projection)
    exposure = args.exposure
    if exposure is None:
        exposure = default_exposure(background, lighting.lights, lighting.ambient_sh)
    scene = PreviewScene(ctx, background, lighting, default_stage(args.yaw), args.material)
    camera = Camera(args.yaw, args.pitch, args.fov)
    pixels = scene.render_image(width, height, camera, exposure, shadows=not args.no_shadows)
    _save_image(Image.fromarray(pixels), out)
    size = f"{width}x{height}"
    print(
        f"lightfit preview: wrote {args.out} ({size}, {args.material}, {described}, "
        f"exposure {exposure:+.2f} EV)"
    )
    return 0


def run_compare(args: argparse.Namespace) -> int:
    from lightfit_torch.render import SheetRow, compare_sheet, create_headless_context

    if args.records is None:
        if args.index is not None:
            raise UsageError("--index goes with --from")
        fits = _compare_options(args)
    elif args.max_error is not None or args.max_lights is not None:
        raise UsageError("--max-error and --max-lights go with --lights auto")
    if not MIN_PROBE_SIZE <= args.probe_size <= MAX_PROBE_SIZE:
        limits = f"{MIN_PROBE_SIZE} to {MAX_PROBE_SIZE}"
        raise UsageError(f"--probe-size: expected {limits} pixels, got {args.probe_size}")
    out = _image_output(args.out)
    ctx = create_headless_context()
    panorama = read_panorama(args.panorama, args.projection)
    if args.records is not None:
        return _compare_recorded(args, ctx, panorama, out)
    rows, records = [], []
    for options in fits:
        lights, record = _fitted(panorama, options)
        rows.append(SheetRow(lights, record["rel_rmse"], _error_curve(record)))
        records.append(record)
    title = _sheet_title(panorama, args.ka)
    auto = fits[0].n_lights == AUTO_LIGHTS
    if auto:
        title += f"   --lights auto, max_error = {args.max_error:g}"
        if args.max_lights is not None:
            title += f", max_lights = {args.max_lights}"
    sheet = compare_sheet(
        ctx, panorama.pixels, rows, args.probe_size, title=title, projection=panorama.projection
    )
    _save_image(sheet, out)
    size = f"{sheet.width}x{sheet.height}"
    if not auto:
        errors = ", ".join(f"N={len(r['lights'])}: {r['rel_rmse']:.4f}" for r in records)
        print(f"lightfit compare: wrote {args.out} ({size}; rel_rmse {errors})")
        return 0
    (record,) = records
    bound = "<=" if record["met"] else ">"
    print(
        f"lightfit compare: wrote {args.out} ({size}; auto: N={len(record['lights'])}, "
        f"rel_rmse {record['rel_rmse']:.4f}, rel_rmse_dense {record['rel_rmse_dense']:.4f} "
        f"{bound} max_error {record['max_error']:g}{'' if record['met'] else ', not met'})"
    )
    return 0


def _error_curve(record: dict) -> Any:
    """The error curve of a record of ``--lights auto`` (None for another record)."""
    from lightfit_torch.render import ErrorCurve

    if not isinstance(record.get("error_by_lights"), list) or "max_error" not in record:
        return None
    return ErrorCurve(record["error_by_lights"], record["max_error"])


def _sheet_title(panorama: Panorama, ka: float) -> str:
    title = f"{panorama.path}   ka = {ka:g}"
    if panorama.projection != "latlong":
        title += f"   {panorama.projection}"
    return title


def _compare_recorded(args: argparse.Namespace, ctx: Any, panorama: Panorama, out: Path) -> int:
    """``compare --from``: one row, the lights of the panorama's record; a residual-mode
    record's row shows its residual too (read in the panorama's layout)."""
    from lightfit_torch.render import SheetRow, compare_sheet

    record, where = _chosen_record(args.records, args.index, panorama.path)
    lighting = lighting_from_record(record, where, args.records)
    lights = lighting.lights
    rel_rmse = record.get("rel_rmse")
    if not isinstance(rel_rmse, (int, float)) or isinstance(rel_rmse, bool):
        raise LightfitError(f"{where}: missing field 'rel_rmse'")
    residual = None
    if lighting.residual_mode:
        residual = read_panorama(residual_path(record, where, args.records), panorama.projection)
        residual = residual.pixels
    row = SheetRow(lights, float(rel_rmse), _error_curve(record), residual, lighting.ambient_sh)
    title = _sheet_title(panorama, lights.ka) + f"   {os.path.basename(args.records)}"
    if residual is not None:
        title += "   residual mode"
    sheet = compare_sheet(
        ctx, panorama.pixels, [row], args.probe_size, title=title, projection=panorama.projection
    )
    _save_image(sheet, out)
    mode = ", residual mode" if residual is not None else ""
    print(
        f"lightfit compare: wrote {out} ({sheet.width}x{sheet.height}; lights of {where}{mode}, "
        f"N={lights.directions.shape[0]}, rel_rmse {float(rel_rmse):.4f})"
    )
    return 0


def _probe_output(path: str) -> Path:
    """render-probe's ``--out``: a .png or .exr name (UsageError) in a writable folder."""
    out = Path(path)
    if out.suffix.lower() not in PROBE_FORMATS:
        raise UsageError(
            f"--out {out}: expected a .png (display) or .exr (linear radiance) name, "
            f"got {out.suffix or 'no suffix'}"
        )
    writable_folder(out.parent)
    return out


def _probe_exposure(
    lights: LightSet, record: Any, records_path: str, projection: str
) -> tuple[float, str]:
    """Preview's automatic exposure for the record's lights and panorama, where the panorama
    is found; else the probe's brightest point at display white. And how it was chosen."""
    from lightfit_torch.render import default_exposure

    for candidate in _record_panoramas(record, records_path):
        if os.path.isfile(candidate):
            panorama = read_panorama(candidate, projection)
            background = to_latlong(panorama.pixels, panorama.projection)
            return default_exposure(background, lights), f"preview's, from {candidate}"
    return default_exposure(None, lights), "the brightest point at white: panorama not found"


def run_render_probe(args: argparse.Namespace) -> int:
    import torch

    from lightfit_torch.render import create_headless_context, render_probe, to_display

    if not 1 <= args.size <= MAX_PROBE_IMAGE:
        raise UsageError(f"--size: expected 1 to {MAX_PROBE_IMAGE} pixels, got {args.size}")
    _check_exposure(args.exposure)
    out = _probe_output(args.out)
    if args.panorama is not None and not os.path.exists(args.panorama):
        raise LightfitError(f"{args.panorama}: no such file or directory")
    lights, record, where = _recorded(args.records, args.index, args.panorama)
    ctx = create_headless_context()
    image = render_probe(ctx, lights, args.size)
    size = f"{args.size}x{args.size}"
    if out.suffix.lower() == ".exr":
        write_exr(out, image.numpy(), channels="RGBA")
        print(f"lightfit render-probe: wrote {out} ({size}, linear RGBA, lights of {where})")
        return 0
    from PIL import Image

    projection = record.get("projection", "auto") if isinstance(record, dict) else "auto"
    if args.exposure is not None:
        exposure, chosen = args.exposure, "given"
    else:
        exposure, chosen = _probe_exposure(lights, record, args.records, str(projection))
    alpha = (image[..., 3:].clamp(0.0, 1.0) * 255.0 + 0.5).to(torch.uint8)
    pixels = torch.cat([to_display(image[..., :3], exposure), alpha], dim=-1)
    _save_image(Image.fromarray(pixels.numpy(), mode="RGBA"), out)
    print(
        f"lightfit render-probe: wrote {out} ({size}, sRGB with alpha, exposure "
        f"{exposure:+.2f} EV ({chosen}), lights of {where})"
    )
    return 0


def run_view(args: argparse.Namespace) -> int:
    from lightfit_torch.render import check_display, default_exposure, run_viewer

    width, height = parse_size(args.size)
    _check_camera(args)
    options = _check_lights_source(args)
    check_display()
    panorama = read_panorama(args.panorama, args.projection)
    lighting, _ = _lights(args, panorama, options)
    background = to_latlong(panorama.pixels, panorama.projection)
    exposure = args.exposure
    if exposure is None:
        exposure = default_exposure(background, lighting.lights, lighting.ambient_sh)
    run_viewer(
        background, lighting, (width, height), Camera(args.yaw, args.pitch, args.fov),
        exposure, args.material, shadows=not args.no_shadows,
    )  # fmt: skip
    return 0
