"""compare: one PNG sheet showing fits of a panorama with several light counts.

One row per fit, like the paper's figures 2, 3, 5 and 6: the panorama with the fitted lights
marked at their ``uv`` (numbered brightest first, ring size growing with luminance; an image in
another layout of ``projections`` is shown as stored, the lights marked where they appear in
it), the true IBL probe (:func:`lightfit_torch.ibl.probe_radiance`), the fitted probe
(rendered by the GLSL ``shade``, :func:`.probe.render_probe`) and a map of the error with its
colour scale and the fit's ``rel_rmse``. Both probes of every row share one exposure, so
they compare by eye.

The error map shows ``||M_i - L_i|| / sqrt(mean_i ||L_i||^2)`` per pixel (M fitted, L true,
RGB norms, mean over the disc), so its RMS over the disc is the relative RMS error of the
fit on the visible half of the probe. Each row has its own colour scale (a round number above
the row's 99.5th percentile), so a good fit's error pattern shows as well as a poor one's.

A row of a residual-mode record (issue 24) adds, beside the panorama, its residual as stored
at the panorama's exposure, with the removed sources (the pixels where the residual differs
from the panorama) outlined; its fitted probe is the lights plus the record's SH term (what
the preview's matte objects show in that mode).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import kornia
import moderngl
import torch
from PIL import Image, ImageDraw, ImageFont

from lightfit_torch.errors import LightfitError
from lightfit_torch.ibl import moment_accumulator
from lightfit_torch.io.layouts import direction_to_image_uv, to_latlong
from lightfit_torch.records import LightSet, luminance
from lightfit_torch.render.display import auto_exposure, to_display
from lightfit_torch.render.probe import probe_image_normals, render_probe

__all__ = [
    "ErrorCurve",
    "SheetRow",
    "compare_sheet",
    "error_curve_panel",
    "sheet_size",
    "true_probe_image",
]

# Layout, in pixels at the default probe size (everything scales with it).
GAP = 10
MARGIN = 16
COLOR_BAR_WIDTH = 14
BACKGROUND = (28, 28, 30)
TEXT = (232, 232, 232)
DIM_TEXT = (150, 150, 155)
# The brightest probe radiance of the sheet maps to this display value (linear, before sRGB).
PROBE_WHITE = 0.85
ERROR_COLORMAP = "viridis"
# The error curve's plot: its panel is this many probe sides wide, and its colours.
PLOT_WIDTH = 1.5
PLOT_BACKGROUND = (40, 40, 44)
GRID = (70, 70, 76)
CURVE = (110, 175, 255)
MAX_ERROR_LINE = (235, 90, 80)
CHOSEN = (255, 220, 60)
# Radius of the ring round the chosen N, and the length of the plot's dashes, in pixels.
CHOSEN_RING = 7
PLOT_DASH = 5
# The plot's y axis spans at least this many decades, and at most this many below max_error.
PLOT_MIN_DECADES = 1.0
PLOT_DECADES_BELOW_TARGET = 3.0
# The outline of the sources a residual lost, on its panel.
SOURCE_OUTLINE = (80, 230, 255)
# Normals sent to probe_radiance at once: keeps its (cells x 3 x P) intermediate near 200 MB.
_NORMALS_PER_CHUNK = 2048


@dataclass(frozen=True)
class ErrorCurve:
    """How ``--lights auto`` chose N: the fields ``error_by_lights`` and ``max_error`` of
    its record (``count.CountedLights``).

    Attributes:
        error_by_lights: dense relative error of N = 0, 1, ..., the chosen N (the last).
        max_error: the dense relative error to meet.
    """

    error_by_lights: Sequence[float]
    max_error: float

    @property
    def chosen(self) -> int:
        """The chosen N: the last tried."""
        return len(self.error_by_lights) - 1

    @property
    def met(self) -> bool:
        return self.error_by_lights[-1] <= self.max_error


@dataclass(frozen=True)
class SheetRow:
    """One fit shown on the sheet: its lights, the ``rel_rmse`` its record reports and,
    for a fit of ``--lights auto``, the curve its N was chosen by. A residual-mode record adds
    its ``residual`` (the image as stored, the panorama's layout and size) and ``ambient_sh``
    (9, 3): the fitted probe is then the lights plus that SH term, and the residual is shown
    beside the panorama with the sources it lost outlined."""

    lights: LightSet
    rel_rmse: float
    curve: ErrorCurve | None = None
    residual: torch.Tensor | None = None
    ambient_sh: torch.Tensor | None = None


def true_probe_image(
    panorama: torch.Tensor, size: int, projection: str = "latlong"
) -> tuple[torch.Tensor, torch.Tensor]:
    """The true IBL radiance of the probe image (see :mod:`.probe` for the view).

    Args:
        panorama: (H, W, 3) linear radiance, equirectangular or in the layout ``projection``.

    Returns:
        radiance (S, S, 3) float32 (0 outside the disc) and inside (S, S) bool.
    """
    normals, inside = probe_image_normals(size)
    disc = normals[inside]
    moments = moment_accumulator(*panorama.shape[:2], projection)
    moments.add(panorama.permute(2, 0, 1), row=0)
    radiance = torch.cat(
        [
            moments.probe_radiance(disc[start : start + _NORMALS_PER_CHUNK])
            for start in range(0, len(disc), _NORMALS_PER_CHUNK)
        ]
    )
    image = torch.zeros(size, size, 3)
    image[inside] = radiance
    return image, inside


def _font(size: int) -> ImageFont.ImageFont:
    return ImageFont.load_default(size=size)


def _panel_placement(shape: Sequence[int], width: int) -> tuple[int, int, int, int]:
    """Where an image of ``shape`` (H, W, ...) goes in a width x width / 2 panel: its shown
    width and height, and the left and top of it."""
    height = width // 2
    image_h, image_w = shape[0], shape[1]
    scale = min(width / image_w, height / image_h)
    shown_w, shown_h = max(1, round(image_w * scale)), max(1, round(image_h * scale))
    return shown_w, shown_h, (width - shown_w) // 2, (height - shown_h) // 2


def _shrunk(image: torch.Tensor, shown_w: int, shown_h: int) -> torch.Tensor:
    """(H, W, C) -> (shown_h, shown_w, C): area means down, bilinear up."""
    mode = "area" if shown_w <= image.shape[1] else "bilinear"
    small = torch.nn.functional.interpolate(
        image.permute(2, 0, 1)[None].float(), size=(shown_h, shown_w), mode=mode
    )
    return small[0].permute(1, 2, 0)


def _image_panel(image: torch.Tensor, width: int, exposure: float) -> Image.Image:
    """The image as stored, fitted into a width x width / 2 RGBA panel at ``exposure``."""
    shown_w, shown_h, left, top = _panel_placement(image.shape, width)
    shown = Image.fromarray(to_display(_shrunk(image, shown_w, shown_h), exposure).numpy())
    panel = Image.new("RGBA", (width, width // 2), (*BACKGROUND, 255))
    panel.paste(shown, (left, top))
    return panel


def _residual_panel(
    panorama: torch.Tensor, residual: torch.Tensor, width: int, projection: str = "latlong"
) -> Image.Image:
    """The residual as stored, at the panorama's exposure, with the sources it lost (the
    pixels where it differs from the panorama) outlined."""
    if residual.shape != panorama.shape:
        raise LightfitError(
            f"expected a residual of the panorama's shape {tuple(panorama.shape)}, "
            f"got {tuple(residual.shape)}"
        )
    exposure = auto_exposure(to_latlong(panorama, projection))
    panel = _image_panel(residual, width, exposure)
    shown_w, shown_h, left, top = _panel_placement(residual.shape, width)
    taken = (residual != panorama).any(-1, keepdim=True)
    # Any source pixel makes its shown pixel a source's; the outline is the ring around them.
    mask = _shrunk(taken.float(), shown_w, shown_h)[..., 0] > 0
    grown = torch.nn.functional.max_pool2d(mask[None, None].float(), 5, stride=1, padding=2)[0, 0]
    ring = (grown > 0) & ~mask
    overlay = torch.zeros(width // 2, width, 4, dtype=torch.uint8)
    overlay[top : top + shown_h, left : left + shown_w][ring] = torch.tensor(
        (*SOURCE_OUTLINE, 255), dtype=torch.uint8
    )
    return Image.alpha_composite(panel, Image.fromarray(overlay.numpy(), "RGBA")).convert("RGB")


def _panorama_panel(
    panorama: torch.Tensor, lights: LightSet, width: int, projection: str = "latlong"
) -> Image.Image:
    """The image as stored, fitted into a width x width / 2 panel and exposed by the
    panorama's log-average, with the lights marked at their uv in it."""
    height = width // 2
    shown_w, shown_h, left, top = _panel_placement(panorama.shape, width)
    panel = _image_panel(panorama, width, auto_exposure(to_latlong(panorama, projection)))
    overlay = Image.new("RGBA", panel.size, (0, 0, 0, 0))
    draw = ImageDraw.Draw(overlay)
    uv = direction_to_image_uv(projection, lights.directions.double())
    strength = luminance(lights.radiance.double())
    brightest = float(strength.max()) if len(strength) else 1.0
    font = _font(max(10, width // 40))
    smallest, largest = width / 110.0, width / 28.0
    # Draw the faintest first so the brightest lights' rings stay on top.
    for k in reversed(range(len(uv))):
        x, y = left + float(uv[k, 0]) * shown_w, top + float(uv[k, 1]) * shown_h
        share = math.sqrt(max(float(strength[k]), 0.0) / brightest) if brightest > 0 else 0.0
        radius = smallest + (largest - smallest) * share
        box = (x - radius, y - radius, x + radius, y + radius)
        draw.ellipse(box, outline=(0, 0, 0, 200), width=max(2, int(radius / 3)) + 2)
        draw.ellipse(box, outline=(255, 220, 60, 255), width=max(2, int(radius / 3)))
        label = str(k + 1)
        # Up and to the right of the ring, or to the left where that would leave the panel.
        label_x = x + radius + 2
        if label_x + font.getlength(label) + 2 > width:
            label_x = x - radius - 2 - font.getlength(label)
        label_y = min(max(y - radius - 2, 0), height - font.size)
        draw.text(
            (label_x, label_y), label, font=font, fill=(255, 255, 255, 255),
            stroke_width=2, stroke_fill=(0, 0, 0, 255),
        )  # fmt: skip
    return Image.alpha_composite(panel, overlay).convert("RGB")


def _probe_panel(radiance: torch.Tensor, inside: torch.Tensor, exposure_ev: float) -> Image.Image:
    pixels = to_display(radiance, exposure_ev)
    pixels[~inside] = torch.tensor(BACKGROUND, dtype=torch.uint8)
    return Image.fromarray(pixels.numpy())


def _error_colors(values: torch.Tensor) -> torch.Tensor:
    """(...,) values in [0, 1] -> (..., 3) uint8 colours of the error colour map."""
    colormap = kornia.color.ColorMap(base=ERROR_COLORMAP, num_colors=256)
    flat = (values.clamp(0.0, 1.0) * 255.0).reshape(1, 1, -1)
    rgb = kornia.color.apply_colormap(flat, colormap)[0]  # (3, 1, n) in [0, 1]
    return (rgb.reshape(3, -1).T.reshape(*values.shape, 3) * 255.0 + 0.5).to(torch.uint8)


def _nice_ceiling(value: float) -> float:
    """The smallest of 1, 2, 2.5, 5 times a power of ten that is >= value."""
    if value <= 0:
        return 0.01
    power = 10.0 ** math.floor(math.log10(value))
    return next(
        step * power for step in (1.0, 2.0, 2.5, 5.0, 10.0) if step * power >= value * 0.999
    )


def _error_panel(error: torch.Tensor, inside: torch.Tensor, scale: float) -> Image.Image:
    pixels = _error_colors(error / scale)
    pixels[~inside] = torch.tensor(BACKGROUND, dtype=torch.uint8)
    return Image.fromarray(pixels.numpy())


def _color_bar_width(font: ImageFont.ImageFont) -> int:
    # Room for the longest label _nice_ceiling can give, so the layout never depends on it.
    return COLOR_BAR_WIDTH + int(font.getlength("0.0125%")) + 6


def _color_bar(height: int, scale: float, font: ImageFont.ImageFont) -> Image.Image:
    ramp = torch.linspace(1.0, 0.0, height).unsqueeze(1).expand(height, COLOR_BAR_WIDTH)
    bar = Image.fromarray(_error_colors(ramp).numpy())
    labels = [f"{100 * scale * f:.3g}%" for f in (1.0, 0.5, 0.0)]
    image = Image.new("RGB", (_color_bar_width(font), height), BACKGROUND)
    image.paste(bar, (0, 0))
    draw = ImageDraw.Draw(image)
    ascent = font.getbbox("0")[3]
    for fraction, label in zip((0.0, 0.5, 1.0), labels, strict=True):
        y = min(max(fraction * (height - 1), 0), height - 1)
        draw.line((COLOR_BAR_WIDTH - 4, y, COLOR_BAR_WIDTH, y), fill=TEXT)
        draw.text(
            (COLOR_BAR_WIDTH + 4, min(max(y - ascent / 2, 0), height - ascent)),
            label,
            fill=TEXT,
            font=font,
        )
    return image


def _percent(value: float) -> str:
    return f"{100 * value:.3g}%"


class _CurveAxes:
    """Where :func:`error_curve_panel` puts N (x) and the error (y, log10) in its panel, in
    PIL's pixel coordinates (pixel (i, j) centred on (i, j); drawn rounded).

    The y axis spans the curve and ``max_error`` with some room, at least PLOT_MIN_DECADES
    decades; errors more than PLOT_DECADES_BELOW_TARGET decades under ``max_error`` (a
    uniform panorama's ambient fits it to rounding) sit on the lowest row. The points stay
    ``CHOSEN_RING`` pixels inside the frame, so the chosen one's ring does too.
    """

    def __init__(
        self, curve: ErrorCurve, width: int, height: int, font: ImageFont.ImageFont
    ) -> None:
        self.floor = curve.max_error * 10.0**-PLOT_DECADES_BELOW_TARGET
        values = [max(float(e), self.floor) for e in curve.error_by_lights] + [curve.max_error]
        low, high = math.log10(min(values)) - 0.05, math.log10(max(values)) + 0.05
        if high - low < PLOT_MIN_DECADES:
            middle = (high + low) / 2
            low, high = middle - PLOT_MIN_DECADES / 2, middle + PLOT_MIN_DECADES / 2
        self.low, self.high = low, high
        self.y_ticks = self._y_ticks()
        self.last = max(curve.chosen, 1)
        self.text_height = font.getbbox("0%")[3]
        label_width = max(font.getlength(_percent(t)) for t in self.y_ticks)
        self.left, self.right = int(label_width) + 8, width - 6
        self.top, self.bottom = self.text_height // 2 + 2, height - 2 * self.text_height - 10
        room = self.right - self.left - 2 * CHOSEN_RING
        step = next(
            (s for s in (1, 2, 5, 10) if (self.last // s + 1) * (font.getlength("00") + 6) <= room),
            20,
        )  # fmt: skip
        # Every step-th N, and the chosen one in place of any too near it for both labels.
        spaced = [n for n in range(0, self.last + 1, step) if abs(n - curve.chosen) * 2 >= step]
        self.x_ticks = sorted({*spaced, curve.chosen})

    def _y_ticks(self) -> list[float]:
        """Decades inside the axis, with 2 and 5 times them where fewer than two fit."""
        first, last = math.ceil(self.low), math.floor(self.high)
        ticks = [10.0**k for k in range(first, last + 1)]
        if len(ticks) < 2:
            ticks = [
                m * 10.0**k for k in range(first - 1, last + 1) for m in (1.0, 2.0, 5.0)
                if self.low <= math.log10(m * 10.0**k) <= self.high
            ]  # fmt: skip
        return ticks

    def x(self, n_lights: float) -> float:
        """Panel column of N lights (pixels from the left edge)."""
        inner = self.right - self.left - 2 * CHOSEN_RING
        return self.left + CHOSEN_RING + inner * n_lights / self.last

    def y(self, error: float) -> float:
        """Panel row of a relative error (pixels from the top edge; log scale)."""
        share = (math.log10(max(error, self.floor)) - self.low) / (self.high - self.low)
        return self.bottom - CHOSEN_RING - (self.bottom - self.top - 2 * CHOSEN_RING) * share


def error_curve_panel(
    curve: ErrorCurve, width: int, height: int, font: ImageFont.ImageFont
) -> Image.Image:
    """A plot of the dense relative error against N, as ``--lights auto`` tried them.

    The error on a log axis (percent), N on a linear one; a dashed line at ``max_error``
    (labelled "not met" where ``max_lights`` came first); the curve's points joined; the
    chosen N (the last) ringed, with a dashed line down to its tick, whose label is in the
    ring's colour. Positions follow :class:`_CurveAxes`.

    Returns:
        a width x height RGB image.
    """
    axes = _CurveAxes(curve, width, height, font)
    panel = Image.new("RGB", (width, height), PLOT_BACKGROUND)
    draw = ImageDraw.Draw(panel)
    text_height = axes.text_height
    for tick in axes.y_ticks:
        y = round(axes.y(tick))
        draw.line((axes.left, y, axes.right, y), fill=GRID)
        label = _percent(tick)
        left = axes.left - 4 - font.getlength(label)
        draw.text((left, y - text_height / 2), label, fill=TEXT, font=font)
    for n in axes.x_ticks:
        x = round(axes.x(n))
        color = CHOSEN if n == curve.chosen else TEXT
        draw.line((x, axes.bottom, x, axes.bottom + 3), fill=color)
        label = str(n)
        draw.text((x - font.getlength(label) / 2, axes.bottom + 4), label, fill=color, font=font)
    title = "number of lights N"
    left = (axes.left + axes.right - font.getlength(title)) / 2
    draw.text((left, height - text_height - 4), title, fill=DIM_TEXT, font=font)
    draw.rectangle((axes.left, axes.top, axes.right, axes.bottom), outline=DIM_TEXT)

    points = [
        (round(axes.x(n)), round(axes.y(float(e)))) for n, e in enumerate(curve.error_by_lights)
    ]
    chosen_x, chosen_y = points[-1]
    _dashed(draw, (chosen_x, chosen_y + CHOSEN_RING), axes.bottom, CHOSEN, False)
    if len(points) > 1:
        draw.line(points, fill=CURVE, width=2)
    # Over the curve's segments (they show between the dashes), under its points.
    target = round(axes.y(curve.max_error))
    _dashed(draw, (axes.left + 1, target), axes.right - 1, MAX_ERROR_LINE, True)
    label = f"max_error {_percent(curve.max_error)}" + ("" if curve.met else ", not met")
    # Above the line at the left, where the curve is still high; below it near the top.
    label_y = target - text_height - 4
    if label_y < axes.top + 2:
        label_y = target + 3
    draw.text((axes.left + 4, label_y), label, fill=MAX_ERROR_LINE, font=font)
    for x, y in points:
        draw.ellipse((x - 3, y - 3, x + 3, y + 3), fill=CURVE)
    box = (
        chosen_x - CHOSEN_RING, chosen_y - CHOSEN_RING,
        chosen_x + CHOSEN_RING, chosen_y + CHOSEN_RING,
    )  # fmt: skip
    draw.ellipse(box, outline=CHOSEN, width=2)
    return panel


def _dashed(
    draw: ImageDraw.ImageDraw, start: tuple[int, int], end: int, color: tuple, across: bool
) -> None:
    """A dashed line from ``start`` to column ``end`` (``across``) or down to row ``end``."""
    x, y = start
    first = x if across else y
    for position in range(first, end + 1, 2 * PLOT_DASH):
        stop = min(position + PLOT_DASH - 1, end)
        draw.line((position, y, stop, y) if across else (x, position, x, stop), fill=color)


class _Layout:
    """Where everything goes on a sheet of ``n_rows`` rows of probe images S x S."""

    def __init__(
        self,
        probe_size: int,
        n_rows: int,
        titled: bool,
        curves: bool = False,
        residual: bool = False,
    ) -> None:
        s = probe_size
        self.font = _font(max(11, s // 16))
        self.small_font = _font(max(10, s // 20))
        self.line = self.font.getbbox("Ag")[3] + 6
        label_width = int(self.font.getlength("N = 10")) + GAP
        columns = [2 * s, s, s, s + GAP // 2 + _color_bar_width(self.small_font)]
        # Named columns; a residual's panel goes after the panorama's.
        self.names = ["panorama", "true", "fitted", "error"]
        if residual:
            columns.insert(1, 2 * s)
            self.names.insert(1, "residual")
        if curves:
            self.names.append("plot")
        if curves:
            self.plot_width = round(PLOT_WIDTH * s)
            columns.append(self.plot_width)
        self.x_columns = [
            MARGIN + label_width + sum(columns[:i]) + GAP * i for i in range(len(columns))
        ]
        self.x = dict(zip(self.names, self.x_columns, strict=True))
        self.top = MARGIN + (self.line if titled else 0) + self.line
        width = MARGIN * 2 + label_width + sum(columns) + GAP * (len(columns) - 1)
        height = self.top + n_rows * s + max(n_rows - 1, 0) * GAP + MARGIN + self.line
        self.size = (width, height)


def compare_sheet(
    ctx: moderngl.Context,
    panorama: torch.Tensor,
    rows: Sequence[SheetRow],
    probe_size: int = 256,
    title: str = "",
    projection: str = "latlong",
) -> Image.Image:
    """Compose the comparison sheet (see the module): one row per fit, in the given order.

    Args:
        ctx: an OpenGL >= 3.3 context (the fitted probes are rendered with it).
        panorama: (H, W, 3) linear radiance, world frame of ``frames``; equirectangular or
            in the layout ``projection`` (``projections.PROJECTIONS``), shown as stored.
        rows: the fits to show; those with a ``curve`` get its plot in a last column.
        probe_size: side of the probe images in pixels; the panorama panel is twice as wide.
        title: a line written above the columns (e.g. the file name).

    Returns:
        The sheet, an RGB image.

    Raises:
        LightfitError: a row's curve does not end at the row's number of lights.
    """
    curves = any(row.curve is not None for row in rows)
    for row in rows:
        if row.curve is not None and row.curve.chosen != row.lights.directions.shape[0]:
            raise LightfitError(
                f"expected an error curve ending at the row's {row.lights.directions.shape[0]} "
                f"lights, got one of N = 0 to {row.curve.chosen}"
            )
    true_probe, inside = true_probe_image(panorama, probe_size, projection)
    disc_luminance = luminance(true_probe[inside])
    exposure_ev = math.log2(PROBE_WHITE / max(float(disc_luminance.max()), 1e-12))
    rms_true = float(true_probe[inside].square().sum(-1).mean().sqrt())
    fitted = [render_probe(ctx, row.lights, probe_size, row.ambient_sh)[..., :3] for row in rows]
    errors = [(probe - true_probe).norm(dim=-1) / max(rms_true, 1e-12) for probe in fitted]
    scales = [_nice_ceiling(float(torch.quantile(e[inside], 0.995))) for e in errors]

    residual = any(row.residual is not None for row in rows)
    layout = _Layout(probe_size, len(rows), bool(title), curves, residual)
    s, font, line = probe_size, layout.font, layout.line
    sheet = Image.new("RGB", layout.size, BACKGROUND)
    draw = ImageDraw.Draw(sheet)
    if title:
        draw.text((MARGIN, MARGIN), title, fill=TEXT, font=font)
    x, top = layout.x, layout.top
    headings = {
        "panorama": "panorama and fitted lights",
        "residual": "residual, sources outlined",
        "true": "true IBL probe",
        "fitted": "fitted probe",
        "error": "error |M - L| / rms L",
        "plot": "dense error by N",
    }
    for name in layout.names:
        draw.text((x[name], top - line), headings[name], fill=TEXT, font=font)

    true_panel = _probe_panel(true_probe, inside, exposure_ev)
    for r, (row, probe, error, scale) in enumerate(zip(rows, fitted, errors, scales, strict=True)):
        y = top + r * (s + GAP)
        n_lights = row.lights.directions.shape[0]
        draw.text((MARGIN, y + s // 2 - line // 2), f"N = {n_lights}", fill=TEXT, font=font)
        panel = _panorama_panel(panorama, row.lights, 2 * s, projection)
        sheet.paste(panel, (x["panorama"], y))
        if row.residual is not None:
            sheet.paste(_residual_panel(panorama, row.residual, 2 * s, projection),
                        (x["residual"], y))  # fmt: skip
        sheet.paste(true_panel, (x["true"], y))
        sheet.paste(_probe_panel(probe, inside, exposure_ev), (x["fitted"], y))
        sheet.paste(_error_panel(error, inside, scale), (x["error"], y))
        sheet.paste(_color_bar(s, scale, layout.small_font), (x["error"] + s + GAP // 2, y))
        draw.text(
            (x["error"], y), f"rel_rmse {100 * row.rel_rmse:.2f}%", fill=TEXT, font=font,
            stroke_width=3, stroke_fill=BACKGROUND,
        )  # fmt: skip
        if row.curve is not None:
            plot = error_curve_panel(row.curve, layout.plot_width, s, layout.small_font)
            sheet.paste(plot, (x["plot"], y))
    footer = (
        "probes: white Lambertian sphere seen from +Z, +Y up, "
        f"exposure {exposure_ev:+.2f} EV for both; lights numbered brightest first"
    )
    if residual:
        footer += "; fitted probe: the lights + the residual's SH shading"
    draw.text(
        (MARGIN, layout.size[1] - MARGIN - line + 6), footer, fill=DIM_TEXT, font=layout.small_font
    )
    return sheet


def sheet_size(
    n_rows: int,
    probe_size: int = 256,
    titled: bool = True,
    curves: bool = False,
    residual: bool = False,
) -> tuple[int, int]:
    """(width, height) in pixels of the sheet :func:`compare_sheet` composes (``curves``:
    some row carries an :class:`ErrorCurve`; ``residual``: some row a residual)."""
    return _Layout(probe_size, n_rows, titled, curves, residual).size
