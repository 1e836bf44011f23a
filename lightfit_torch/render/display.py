"""The display transform shared by every picture the renderer makes: exposure, clamp, sRGB.

``display = srgb(clamp(linear * 2**EV, 0, 1))``, the same in torch (this module) and in GLSL
(``shaders.DISPLAY``), so PNGs composed on the CPU match the ones rendered on the GPU.
"""

from __future__ import annotations

import math

import torch

from lightfit_torch.frames import equirect_row_solid_angles, fibonacci_sphere, sh_basis
from lightfit_torch.model import shade
from lightfit_torch.records import LightSet, luminance

__all__ = [
    "EXPOSURE_KEY",
    "auto_exposure",
    "default_exposure",
    "matte_radiance",
    "srgb_encode",
    "to_display",
]

# Auto exposure maps the log-average luminance of the scene to this display value (the
# photographic "middle grey" of Reinhard et al. 2002).
EXPOSURE_KEY = 0.18
# Normals on which the white objects' brightest point is looked for (about 4 degrees apart).
_EXPOSURE_NORMALS = 2048


def srgb_encode(linear: torch.Tensor) -> torch.Tensor:
    """sRGB encoding of linear values, clamped to [0, 1] first; same shape out."""
    c = linear.clamp(0.0, 1.0)
    return torch.where(c < 0.0031308, 12.92 * c, 1.055 * c.pow(1.0 / 2.4) - 0.055)


def to_display(linear: torch.Tensor, exposure_ev: float) -> torch.Tensor:
    """(..., C) linear radiance -> (..., C) uint8 display values, after exposure ``2**EV``."""
    encoded = srgb_encode(linear.float() * 2.0**exposure_ev)
    return (encoded * 255.0 + 0.5).to(torch.uint8)


def auto_exposure(panorama: torch.Tensor) -> float:
    """Exposure (EV) mapping the panorama's log-average luminance to ``EXPOSURE_KEY``.

    The average is over the sphere: each row is weighted by its pixels' solid angle, so the
    stretched poles of the equirectangular image count no more than they subtend.

    Args:
        panorama: (H, W, 3) linear radiance, equirectangular.
    """
    h, w, _ = panorama.shape
    weights = equirect_row_solid_angles(h, w).view(h, 1).expand(h, w)
    log_lum = torch.log(luminance(panorama.double()).clamp_min(1e-6))
    log_average = float((weights * log_lum).sum() / weights.sum())
    return math.log2(EXPOSURE_KEY) - log_average / math.log(2.0)


def matte_radiance(
    normals: torch.Tensor, lights: LightSet, ambient_sh: torch.Tensor | None = None
) -> torch.Tensor:
    """The white matte objects' radiance: ``model.shade`` (the paper's mode), or in residual
    mode (``ambient_sh`` (9, 3) given) the lights' Lambert terms plus ``sum_i c_i Y_i(n)``
    (``frames.sh_basis``), as the GLSL ``shade`` with ``AMBIENT_SH`` computes it.

    Args:
        normals: (P, 3) unit normals, world frame. Returns: (P, 3) RGB radiance.
    """
    if ambient_sh is None:
        return shade(normals, lights.ambient, lights.directions, lights.radiance, lights.ka)
    lit = shade(normals, torch.zeros(3), lights.directions.float(), lights.radiance.float(), 0.0)
    return lit + sh_basis(normals.float()) @ ambient_sh.float()


def default_exposure(
    panorama: torch.Tensor | None, lights: LightSet, ambient_sh: torch.Tensor | None = None
) -> float:
    """The preview's automatic exposure (EV): :func:`auto_exposure` of the panorama, lowered
    where needed so that the white objects' brightest point (the largest luminance of
    :func:`matte_radiance` over all normals) stays at or below display white.

    Args:
        panorama: (H, W, 3) linear radiance, equirectangular; None where it is not at hand
            (render-probe of a record whose panorama is missing): the brightest point is then
            put at display white (0 EV for lights that light nothing).
        lights: the lights shading the objects.
        ambient_sh: residual mode's SH coefficients (9, 3), see :func:`matte_radiance`.
    """
    normals = fibonacci_sphere(_EXPOSURE_NORMALS)
    brightest = float(luminance(matte_radiance(normals, lights, ambient_sh)).max())
    if panorama is None:
        return -math.log2(brightest) if brightest > 0 else 0.0
    scene_ev = auto_exposure(panorama)
    return min(scene_ev, -math.log2(brightest)) if brightest > 0 else scene_ev
