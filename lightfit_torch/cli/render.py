"""``lightfit preview | compare | render-probe | view``: step 3, the lights put to use.

Parsing and printing only: the pictures come from :mod:`lightfit_torch.render`, the lights
from ``lightfit fit`` records (``--from``) or from
:func:`lightfit_torch.batch.pipeline.fit_panoramas` run on the spot (``--lights``).
"""

from __future__ import annotations

import argparse
import os
import re
from pathlib import Path

from lightfit_torch.batch.pipeline import AUTO_LIGHTS, FitOptions, fit_panoramas
from lightfit_torch.cli.options import (
    add_command,
    add_light_count_arguments,
    add_projection_argument,
)
from lightfit_torch.errors import LightfitError
from lightfit_torch.io import Panorama, read_panorama, write_exr
from lightfit_torch.io.layouts import to_latlong
from lightfit_torch.records import LightSet, light_set_from_record, read_records
from lightfit_torch.render.scene import Camera

# The largest image or window side accepted, within every OpenGL's texture limit.
MAX_SIDE = 8192
# Probe panels of the compare sheet: below 128 pixels its headings no longer fit.
MIN_PROBE_SIZE, MAX_PROBE_SIZE = 128, 1024


def register(subparsers: argparse._SubParsersAction) -> None:
    preview = add_command(
        subparsers, "preview",
        description="Render white spheres and a box standing on the floor of the panorama, "
        "shaded by ambient + N directional lights and casting one projected shadow per light, "
        "over the panorama seen through a perspective camera, to a PNG (headless, OpenGL).",
    )
    _add_lights_arguments(preview)
    preview.add_argument("--out", required=True, help="PNG file to write")
    preview.add_argument("--size", default="1280x720", help="image size WxH (default 1280x720)")
    _add_view_arguments(preview)
    preview.set_defaults(run=run_preview)

    compare = add_command(
        subparsers, "compare",
        description="Fit the panorama with each light count and write one PNG: per count, the "
        "panorama with the lights marked, the true IBL probe, the fitted probe (same exposure) "
        "and the error map with its scale and rel_rmse. With --lights auto --max-error E, the "
        "fit of the fewest lights whose dense error is at most E (as `lightfit fit --lights "
        "auto` chooses them), with a plot of the dense error against N beside the probes.",
    )
    compare.add_argument("panorama", help="HDR panorama (.exr, .hdr)")
    compare.add_argument(
        "--lights", default="1,2,4,8", metavar="N,N,...|auto",
        help="light counts (default 1,2,4,8), or auto: the fewest lights whose dense error "
        "(rel_rmse_dense) is at most --max-error, and its error curve",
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
        subparsers, "render-probe",
        description="Render the white Lambertian probe under the lights of a `lightfit fit` "
        "record with the renderer's GLSL shader, into a float framebuffer, and write linear "
        "radiance and alpha to an EXR: orthographic, camera on +Z looking towards -Z, +Y up.",
    )
    probe.add_argument("records", help="JSON-lines file written by `lightfit fit`")
    probe.add_argument(
        "--index", type=int, default=0, metavar="I", help="record to use, from 0 (default 0)"
    )
    probe.add_argument(
        "--size", type=int, default=256, metavar="S", help="image S x S pixels (default 256)"
    )
    probe.add_argument("--out", required=True, help="EXR file to write (channels R, G, B, A)")
    probe.set_defaults(run=run_render_probe)

    view = add_command(
        subparsers, "view",
        description="Open a window showing the preview scene in real time: drag with the mouse "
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
        "--specular",
        type=float,
        default=0.0,
        metavar="S",
        help="strength of a specular highlight on the objects (default 0)",
    )
    parser.add_argument(
        "--no-shadows", action="store_true", help="do not draw the projected shadows"
    )


def parse_size(text: str, option: str = "--size") -> tuple[int, int]:
    """'1280x720' -> (1280, 720); a LightfitError naming the option otherwise."""
    match = re.fullmatch(r"\s*(\d+)\s*[xX×]\s*(\d+)\s*", text)
    if not match:
        raise LightfitError(f"{option}: expected WxH such as 1280x720, got {text!r}")
    width, height = int(match.group(1)), int(match.group(2))
    if not (1 <= width <= MAX_SIDE and 1 <= height <= MAX_SIDE):
        raise LightfitError(
            f"{option}: width and height must be from 1 to {MAX_SIDE}, got {text!r}"
        )
    return width, height


def parse_light_counts(text: str) -> list[int]:
    """'1,2,4,8' -> [1, 2, 4, 8]; a LightfitError otherwise."""
    try:
        counts = [int(part) for part in text.split(",")]
    except ValueError:
        raise LightfitError(
            f"--lights: expected light counts such as 1,2,4,8, or {AUTO_LIGHTS}, got {text!r}"
        ) from None
    if not counts or min(counts) < 1:
        raise LightfitError(f"--lights: light counts must be whole numbers >= 1, got {text!r}")
    return counts


def _compare_options(args: argparse.Namespace) -> list[FitOptions]:
    """One fit per row of the sheet: that of ``--lights auto``, or one per light count;
    ``FitOptions`` checks them as for ``lightfit fit`` (``--max-error`` goes with auto)."""
    bounds = {"ka": args.ka, "max_error": args.max_error, "max_lights": args.max_lights}
    if args.lights.strip() == AUTO_LIGHTS:
        return [FitOptions(n_lights=AUTO_LIGHTS, **bounds)]
    return [FitOptions(n_lights=n, **bounds) for n in parse_light_counts(args.lights)]


def _check_camera(args: argparse.Namespace) -> None:
    if not 0.0 < args.fov < 180.0:
        raise LightfitError(f"--fov: expected degrees between 0 and 180, got {args.fov:g}")
    if not -90.0 <= args.pitch <= 90.0:
        raise LightfitError(f"--pitch: expected degrees from -90 to 90, got {args.pitch:g}")
    if args.specular < 0:
        raise LightfitError(f"--specular: expected a number >= 0, got {args.specular:g}")


def _fitted(panorama: Panorama, options: FitOptions) -> tuple[LightSet, dict]:
    record = fit_panoramas([panorama], options)[0]
    if "error" in record:
        raise LightfitError(record["error"])
    return light_set_from_record(record, panorama.path), record


def _recorded(path: str, index: int | None, panorama_path: str | None = None) -> LightSet:
    """The lights of record ``index`` of ``path``; with no index, the only record or the
    record of ``panorama_path``."""
    records = read_records(path)
    if index is None:
        if len(records) == 1:
            index = 0
        else:
            matches = [i for i, r in enumerate(records) if _same_file(r, panorama_path)]
            if not matches:
                raise LightfitError(
                    f"{path}: holds {len(records)} records and none for {panorama_path}; "
                    "choose one with --index"
                )
            index = matches[0]
    if not 0 <= index < len(records):
        raise LightfitError(f"--index {index}: {path} holds {len(records)} record(s), from 0")
    return light_set_from_record(records[index], f"{path} record {index}")


def _same_file(record: object, panorama_path: str) -> bool:
    if not isinstance(record, dict) or not isinstance(record.get("file"), str):
        return False
    try:
        return os.path.samefile(record["file"], panorama_path)
    except OSError:
        return os.path.basename(record["file"]) == os.path.basename(panorama_path)


def _lights(args: argparse.Namespace, panorama: Panorama) -> tuple[LightSet, str]:
    """The lights asked for, and how to describe them in the closing line."""
    if args.records is not None:
        return _recorded(args.records, args.index, panorama.path), f"lights of {args.records}"
    if args.index is not None:
        raise LightfitError("--index goes with --from")
    n_lights = 4 if args.lights is None else args.lights
    lights, record = _fitted(panorama, FitOptions(n_lights=n_lights, ka=args.ka))
    return lights, f"{len(record['lights'])} fitted lights, rel_rmse {record['rel_rmse']:.4f}"


def _output(path: str) -> Path:
    """``--out`` with its folder made, or a one-line LightfitError."""
    out = Path(path)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise LightfitError(f"--out {out}: cannot write ({error.strerror or error})") from None
    return out


def _save_png(image, path: str) -> None:
    out = _output(path)
    try:
        image.save(out)
    except ValueError:
        raise LightfitError(f"--out {out}: unknown image format (use a .png name)") from None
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
    ctx = create_headless_context()
    panorama = read_panorama(args.panorama, args.projection)
    lights, described = _lights(args, panorama)
    background = to_latlong(panorama.pixels, panorama.projection)
    exposure = default_exposure(background, lights) if args.exposure is None else args.exposure
    scene = PreviewScene(ctx, background, lights, default_stage(args.yaw), args.specular)
    camera = Camera(args.yaw, args.pitch, args.fov)
    pixels = scene.render_image(width, height, camera, exposure, shadows=not args.no_shadows)
    _save_png(Image.fromarray(pixels), args.out)
    size = f"{width}x{height}"
    print(f"lightfit preview: wrote {args.out} ({size}, {described}, exposure {exposure:+.2f} EV)")
    return 0


def run_compare(args: argparse.Namespace) -> int:
    from lightfit_torch.render import ErrorCurve, SheetRow, compare_sheet, create_headless_context

    fits = _compare_options(args)
    if not MIN_PROBE_SIZE <= args.probe_size <= MAX_PROBE_SIZE:
        limits = f"{MIN_PROBE_SIZE} to {MAX_PROBE_SIZE}"
        raise LightfitError(f"--probe-size: expected {limits} pixels, got {args.probe_size}")
    ctx = create_headless_context()
    panorama = read_panorama(args.panorama, args.projection)
    rows, records = [], []
    for options in fits:
        lights, record = _fitted(panorama, options)
        curve = None
        if options.n_lights == AUTO_LIGHTS:
            curve = ErrorCurve(record["error_by_lights"], record["max_error"])
        rows.append(SheetRow(lights, record["rel_rmse"], curve))
        records.append(record)
    title = f"{panorama.path}   ka = {args.ka:g}"
    if panorama.projection != "latlong":
        title += f"   {panorama.projection}"
    auto = fits[0].n_lights == AUTO_LIGHTS
    if auto:
        title += f"   --lights auto, max_error = {args.max_error:g}"
        if args.max_lights is not None:
            title += f", max_lights = {args.max_lights}"
    sheet = compare_sheet(
        ctx, panorama.pixels, rows, args.probe_size, title=title, projection=panorama.projection
    )
    _save_png(sheet, args.out)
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


def run_render_probe(args: argparse.Namespace) -> int:
    from lightfit_torch.render import create_headless_context, render_probe

    lights = _recorded(args.records, args.index)
    ctx = create_headless_context()
    image = render_probe(ctx, lights, args.size)
    write_exr(_output(args.out), image.numpy(), channels="RGBA")
    print(f"lightfit render-probe: wrote {args.out} ({args.size}x{args.size}, linear RGBA)")
    return 0


def run_view(args: argparse.Namespace) -> int:
    from lightfit_torch.render import check_display, default_exposure, run_viewer

    width, height = parse_size(args.size)
    _check_camera(args)
    check_display()
    panorama = read_panorama(args.panorama, args.projection)
    lights, _ = _lights(args, panorama)
    background = to_latlong(panorama.pixels, panorama.projection)
    exposure = default_exposure(background, lights) if args.exposure is None else args.exposure
    run_viewer(
        background, lights, (width, height), Camera(args.yaw, args.pitch, args.fov),
        exposure, args.specular, shadows=not args.no_shadows,
    )  # fmt: skip
    return 0
