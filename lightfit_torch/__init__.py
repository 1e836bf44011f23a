"""lightfit: ambient + N directional lights fitted to HDR panoramas (Madsen et al. 2003).

The flow, one stage per module or subpackage (METHOD.md follows the same order):

- ``io``: files -> pixels (``io.read``, ``io.exr``, ``io.hdr``, ``io.write``; the layouts
  light probes are stored in, ``io.layouts``);
- ``ibl``: pixels -> probe radiances (step 1);
- ``fit``: probe radiances -> lights (step 2), with the model of ``model``, run by
  ``solver`` (the driver, the variable-projection problem, starts, search, backends) and,
  where compiled, ``native``; ``dense`` scores a fit between the probe points and ``count``
  chooses N from an error target;
- ``records``: lights -> JSON; ``batch``: files -> records, here or on a Ray cluster;
- outputs: ``engines`` (glTF, USD, three.js, Blender), ``onnx`` (the exported models),
  ``render`` (pictures, the preview), ``cli`` (the ``lightfit`` command).

Conventions (frame, pixel coordinates, units) live in ``frames``; the bounds and choices a
user gives (light counts, probe faces, layouts, formats) in ``limits``.

The names below are importable from ``lightfit_torch`` itself; each is loaded on first use,
so ``import lightfit_torch`` costs nothing until then.
"""

from __future__ import annotations

import importlib
from typing import Any

# name -> the module that defines it.
_EXPORTS = {
    "LightfitError": "errors",
    "UsageError": "errors",
    "LightFit": "fit",
    "fit_lights": "fit",
    "refine_lights": "fit",
    "fit_light_count": "count",
    "CountedLights": "count",
    "dense_normals": "dense",
    "dense_rel_rmse": "dense",
    "direction_to_uv": "frames",
    "equirect_directions": "frames",
    "probe_normals": "frames",
    "uv_to_direction": "frames",
    "probe_radiance": "ibl",
    "probe_radiance_exact": "ibl",
    "Panorama": "io",
    "load_panorama": "io",
    "read_panorama": "io",
    "shade": "model",
    "LightModel": "model",
    "PROJECTIONS": "limits",
    "MAX_LIGHTS": "limits",
    "direction_to_image_uv": "io.layouts",
    "pixel_geometry": "io.layouts",
    "FitOptions": "batch.pipeline",
    "fit_files": "batch.pipeline",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    if name == "__version__":
        return _version()
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{module}"), name)
    globals()[name] = value  # looked up once
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS) | {"__version__"})


def _version() -> str:
    """The installed distribution's version (``__version__``, looked up when asked for)."""
    from importlib import metadata

    try:
        return metadata.version("lightfit-torch")
    except metadata.PackageNotFoundError:  # a source tree that was never installed
        return "unknown (not installed)"
