"""render-probe: the white probe sphere under fitted lights, rendered by the GLSL ``shade``.

The parity hook between the torch model and the renderer: the same normals through
:func:`lightfit_torch.model.shade` and through this render agree to float precision
(``tests/test_render.py``).

Convention:
    Orthographic view of the unit sphere from a camera on the +Z axis of the world frame
    (``frames``) looking towards -Z, +Y up on screen. Pixel (x, y) of an S x S image (x
    rightwards, y downwards from the top-left corner) has ``sx = 2 (x + 0.5) / S - 1`` and
    ``sy = 1 - 2 (y + 0.5) / S`` and shows the normal ``(sx, sy, sqrt(1 - sx^2 - sy^2))``
    where ``sx^2 + sy^2 < 1``; outside that disc the pixel is 0 with alpha 0.
"""

from __future__ import annotations

import moderngl
import torch

from lightfit_torch.errors import LightfitError
from lightfit_torch.records import LightSet
from lightfit_torch.render import shaders
from lightfit_torch.render.gl import check_light_count, read_pixels, set_light_uniforms, set_uniform

__all__ = ["MAX_PROBE_SIZE", "probe_image_normals", "render_probe"]

# Larger probe images only cost memory; 8192 is within every GL's texture limit.
MAX_PROBE_SIZE = 8192


def probe_image_normals(size: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The normals shown by the pixels of an S x S probe image (see the module convention).

    Returns:
        normals (S, S, 3) float32, world frame (zero outside the disc), and inside (S, S) bool.
    """
    centres = (torch.arange(size, dtype=torch.float32) + 0.5) * (2.0 / size)
    sy, sx = torch.meshgrid(1.0 - centres, centres - 1.0, indexing="ij")
    r2 = sx * sx + sy * sy
    inside = r2 < 1.0
    sz = torch.sqrt((1.0 - r2).clamp_min(0.0))
    normals = torch.stack((sx, sy, sz), dim=-1) * inside.unsqueeze(-1)
    return normals, inside


def render_probe(
    ctx: moderngl.Context, lights: LightSet, size: int, ambient_sh: torch.Tensor | None = None
) -> torch.Tensor:
    """The probe under ``lights``, shaded per pixel by the GLSL mirror of ``model.shade``.

    Args:
        ctx: an OpenGL >= 3.3 context.
        lights: ambient + N lights, world frame.
        size: S, the image's width and height in pixels.
        ambient_sh: (9, 3) residual mode's SH coefficients (``lighting.SceneLighting``): the
            ambient term is then ``sum_i c_i Y_i(n)`` instead of ``ka A``, as the preview's
            matte objects are shaded in that mode.

    Returns:
        (S, S, 4) float32: linear RGB radiance and alpha (1 on the disc, 0 outside), top row
        first.
    """
    if not 1 <= size <= MAX_PROBE_SIZE:
        raise LightfitError(f"expected a probe size from 1 to {MAX_PROBE_SIZE} pixels, got {size}")
    n_lights = check_light_count(lights)
    flags = () if ambient_sh is None else ("AMBIENT_SH",)
    program = ctx.program(
        vertex_shader=shaders.program_source(shaders.FULLSCREEN_VERTEX, n_lights, *flags),
        fragment_shader=shaders.program_source(shaders.PROBE_FRAGMENT, n_lights, *flags),
    )
    vertex_array = ctx.vertex_array(program, [])
    color = ctx.texture((size, size), 4, dtype="f4")
    framebuffer = ctx.framebuffer(color_attachments=[color])
    try:
        set_light_uniforms(program, lights)
        if ambient_sh is not None:
            set_uniform(program, "ambient_sh", ambient_sh.detach().cpu().float().numpy())
        set_uniform(program, "size", float(size))
        framebuffer.use()
        ctx.enable_only(moderngl.NOTHING)
        vertex_array.render(moderngl.TRIANGLES, vertices=3)
        return torch.from_numpy(read_pixels(framebuffer, 4, "f4"))
    finally:
        for resource in (framebuffer, color, vertex_array, program):
            resource.release()
