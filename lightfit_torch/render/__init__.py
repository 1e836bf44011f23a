"""Step 3 of METHOD.md: real-time rendering with the fitted lights (moderngl, OpenGL 3.3).

``scene``: the preview (lit white objects and projected shadows inside the panorama), used by
``lightfit preview``, ``lightfit view`` and ``bench/render_fps.py``; ``probe``: the probe
sphere rendered by the GLSL ``shade`` (the parity hook with ``model.shade``); ``sheet``: the
comparison sheet of ``lightfit compare``; ``context``: headless EGL contexts; ``shaders``: the
GLSL sources; ``display``: exposure and the sRGB display transform; ``window``: ``view``;
``lighting``: a record's lights, their sizes and its residual environment, as rendered.
"""

from lightfit_torch.render.context import create_headless_context, renderer_name
from lightfit_torch.render.display import auto_exposure, default_exposure, to_display
from lightfit_torch.render.lighting import SUN_ANGLE_DEG, SceneLighting, lighting_from_record
from lightfit_torch.render.probe import probe_image_normals, render_probe
from lightfit_torch.render.scene import (
    MATERIALS,
    Box,
    Camera,
    Material,
    PreviewScene,
    Sphere,
    Stage,
    default_stage,
    floor_shadow_fractions,
)
from lightfit_torch.render.sheet import ErrorCurve, SheetRow, compare_sheet
from lightfit_torch.render.window import check_display, run_viewer

__all__ = [
    "MATERIALS",
    "SUN_ANGLE_DEG",
    "Box",
    "Camera",
    "ErrorCurve",
    "Material",
    "PreviewScene",
    "SceneLighting",
    "SheetRow",
    "Sphere",
    "Stage",
    "auto_exposure",
    "check_display",
    "compare_sheet",
    "create_headless_context",
    "default_exposure",
    "default_stage",
    "floor_shadow_fractions",
    "lighting_from_record",
    "probe_image_normals",
    "render_probe",
    "renderer_name",
    "run_viewer",
    "to_display",
]
