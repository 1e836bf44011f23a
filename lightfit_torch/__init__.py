"""lightfit: ambient + N directional lights fitted to HDR panoramas (Madsen et al. 2003).

The flow, one module per stage: ``io`` (files -> pixels) -> ``ibl`` (pixels -> probe
radiances) -> ``fit`` (probe radiances -> lights, with the model of ``model``) -> ``records``.
Conventions (frame, pixel coordinates, units) live in ``frames``; the layouts light probes
are stored in (angular map, mirror ball, cube crosses and strip) in ``projections``.
"""

from lightfit_torch.errors import LightfitError, UsageError
from lightfit_torch.fit import LightFit, fit_lights, refine_lights
from lightfit_torch.frames import (
    direction_to_uv,
    equirect_directions,
    probe_normals,
    uv_to_direction,
)
from lightfit_torch.ibl import probe_radiance, probe_radiance_exact
from lightfit_torch.io import Panorama, load_panorama, read_panorama
from lightfit_torch.model import shade
from lightfit_torch.projections import PROJECTIONS, direction_to_image_uv, pixel_geometry

__all__ = [
    "LightFit",
    "LightfitError",
    "PROJECTIONS",
    "Panorama",
    "UsageError",
    "direction_to_image_uv",
    "direction_to_uv",
    "equirect_directions",
    "fit_lights",
    "load_panorama",
    "pixel_geometry",
    "probe_normals",
    "probe_radiance",
    "probe_radiance_exact",
    "read_panorama",
    "refine_lights",
    "shade",
    "uv_to_direction",
]
__version__ = "0.1.0"
