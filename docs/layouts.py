"""Draw docs/layouts.png: every layout lightfit reads, with the world axes marked.

Each image shows the same scene, coloured by direction (red +X, green +Y, blue +Z, halved
and offset so that -Z is dark blue-grey) with lines of latitude and longitude every 30
degrees, as ``projections`` maps it; the six axes are marked where they appear.

    .venv/bin/python docs/layouts.py    # writes docs/layouts.png
"""

from __future__ import annotations

from pathlib import Path

import torch
from PIL import Image, ImageDraw, ImageFont

from lightfit_torch.frames import direction_to_azimuth_elevation
from lightfit_torch.io.layouts import direction_to_image_uv, image_uv_to_direction

LAYOUTS = {
    "latlong": (180, 360),
    "angular": (180, 180),
    "mirrorball": (180, 180),
    "cross-vertical": (240, 180),
    "cross-horizontal": (180, 240),
    "strip": (60, 360),
}
AXES = {"+X": (1, 0, 0), "-X": (-1, 0, 0), "+Y": (0, 1, 0), "-Y": (0, -1, 0),
        "+Z": (0, 0, 1), "-Z": (0, 0, -1)}  # fmt: skip
BACKGROUND = (28, 28, 30)


def picture(projection: str, height: int, width: int, supersample: int = 3) -> Image.Image:
    s = supersample
    v = (torch.arange(height * s, dtype=torch.float64) + 0.5) / (height * s)
    u = (torch.arange(width * s, dtype=torch.float64) + 0.5) / (width * s)
    directions, valid = image_uv_to_direction(
        projection, torch.stack(torch.meshgrid(u, v, indexing="xy"), dim=-1)
    )
    colour = 0.25 + 0.6 * (0.5 + 0.5 * directions)
    az_el = torch.rad2deg(direction_to_azimuth_elevation(directions))
    step = 30.0
    near_line = lambda a: ((a / step) - torch.round(a / step)).abs() < 0.02  # noqa: E731
    colour = torch.where((near_line(az_el[..., 0]) | near_line(az_el[..., 1]))[..., None],
                         colour * 0.55, colour)  # fmt: skip
    background = torch.tensor(BACKGROUND, dtype=torch.float64) / 255.0
    colour = torch.where(valid[..., None], colour, background)
    colour = colour.view(height, s, width, s, 3).mean(dim=(1, 3))
    image = Image.fromarray((colour * 255 + 0.5).clamp(0, 255).to(torch.uint8).numpy())
    draw = ImageDraw.Draw(image)
    font = ImageFont.load_default(size=13)
    for name, axis in AXES.items():
        uv = direction_to_image_uv(projection, torch.tensor(axis, dtype=torch.float64))
        if projection in ("angular", "mirrorball") and name == "+Z":
            name = "+Z (rim)"
        x, y = float(uv[0]) * width, float(uv[1]) * height
        if name == "+Z (rim)":  # the whole rim: marked in the corner beside it
            x, y = width, height
        x = min(max(x, 4 + font.getlength(name) / 2), width - 4 - font.getlength(name) / 2)
        y = min(max(y, 9), height - 9)
        draw.text((x, y), name, font=font, anchor="mm", fill=(255, 255, 255),
                  stroke_width=2, stroke_fill=(0, 0, 0))  # fmt: skip
    return image


def main() -> None:
    gap, label = 16, 22
    tiles = [(name, picture(name, *shape)) for name, shape in LAYOUTS.items()]
    rows = [tiles[0:1] + tiles[1:3], tiles[3:5] + tiles[5:6]]
    width = max(sum(t.width for _, t in row) + gap * (len(row) + 1) for row in rows)
    height = sum(max(t.height for _, t in row) + label + gap for row in rows) + gap
    sheet = Image.new("RGB", (width, height), BACKGROUND)
    draw = ImageDraw.Draw(sheet)
    font = ImageFont.load_default(size=15)
    y = gap
    for row in rows:
        x = gap
        for name, tile in row:
            draw.text((x, y), name, font=font, fill=(232, 232, 232))
            sheet.paste(tile, (x, y + label))
            x += tile.width + gap
        y += max(t.height for _, t in row) + label + gap
    out = Path(__file__).with_name("layouts.png")
    sheet.save(out)
    print(f"wrote {out} ({sheet.width}x{sheet.height})")


if __name__ == "__main__":
    main()
