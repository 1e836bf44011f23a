"""Small moderngl helpers shared by the renderers: uniforms, light uniforms, pixel readback."""

from __future__ import annotations

import moderngl
import numpy as np

from lightfit_torch.errors import LightfitError
from lightfit_torch.limits import MAX_LIGHTS
from lightfit_torch.records import LightSet

__all__ = ["check_light_count", "read_pixels", "set_light_uniforms", "set_uniform"]


def set_uniform(program: moderngl.Program, name: str, value) -> None:
    """Set a uniform if the compiled program still has it (compilers drop unused ones).

    A numpy value is written as float32 bytes: an array of vectors, shape (K, C), is padded
    with zeros or cut to the length the program reports; a matrix is written as it is
    (column-major, see ``scene._mat4``).
    """
    member = program.get(name, None)
    if member is None:
        return
    if not isinstance(value, np.ndarray):
        member.value = value
    elif value.ndim == 2 and value.shape[1] == member.dimension:
        rows = np.zeros((member.array_length, value.shape[1]), dtype=np.float32)
        count = min(len(value), member.array_length)
        rows[:count] = value[:count]
        member.write(rows.tobytes())
    else:
        member.write(np.ascontiguousarray(value, dtype=np.float32).tobytes())


def check_light_count(lights: LightSet) -> int:
    """The number of lights, or a LightfitError when the renderer cannot take that many."""
    n_lights = int(lights.directions.shape[0])
    if n_lights > MAX_LIGHTS:
        raise LightfitError(f"the renderer takes at most {MAX_LIGHTS} lights, got {n_lights}")
    return n_lights


def set_light_uniforms(program: moderngl.Program, lights: LightSet) -> None:
    """Upload ambient, ka and the lights for the GLSL ``shade`` (``shaders.SHADE``)."""
    set_uniform(program, "light_directions", lights.directions.detach().cpu().float().numpy())
    set_uniform(program, "light_radiance", lights.radiance.detach().cpu().float().numpy())
    set_uniform(program, "ambient", tuple(float(x) for x in lights.ambient))
    set_uniform(program, "ka", float(lights.ka))


def read_pixels(framebuffer: moderngl.Framebuffer, components: int, dtype: str) -> np.ndarray:
    """(H, W, components) pixels of attachment 0, top row first (GL counts rows upwards)."""
    width, height = framebuffer.size
    data = framebuffer.read(components=components, dtype=dtype)
    pixels = np.frombuffer(data, dtype=np.float32 if dtype == "f4" else np.uint8)
    return pixels.reshape(height, width, components)[::-1].copy()
