"""The bounds and choices a user gives lightfit, each stated once, with nothing heavy imported.

The command line parses its arguments against these before torch is loaded (``lightfit
--help`` and ``lightfit fit --help`` import no torch), and the modules that act on them import
them from here: ``fit`` and ``count`` (light counts, probe faces), ``solver.backends``,
``io.layouts`` (the layouts' names), ``batch.pipeline`` and ``engines`` (export formats).
"""

from __future__ import annotations

__all__ = [
    "AUTO_LIGHTS",
    "AUTO_PROJECTION",
    "BACKENDS",
    "DEFAULT_MAX_LIGHTS",
    "EXPORT_AMBIENTS",
    "EXPORT_FORMATS",
    "FITTING_FACES",
    "MAX_LIGHTS",
    "PROJECTIONS",
    "PROJECTION_CHOICES",
    "UNITS",
]

# The most lights a light set has, anywhere in the package: what a fit takes (``--lights``,
# ``--max-lights``), what a record may hold, what the compiled kernel is built for (passed to
# the compiler as LF_MAX_LIGHTS: the kernel keeps per-light scratch on the stack) and what the
# renderers take. fit.onnx and refine.onnx have a bound of their own, the size of the unrolled
# graph they are exported with (``onnx``): not this one.
MAX_LIGHTS = 32
# With ``--lights auto``, the most lights tried unless ``--max-lights`` says otherwise.
DEFAULT_MAX_LIGHTS = 16
# ``--lights auto`` (``FitOptions.n_lights``): the fewest lights that meet ``--max-error``.
AUTO_LIGHTS = "auto"

# The probe faces lightfit fits on: 1280 (the paper's 320, each face split in four), for
# every N; ``--probe-faces 320`` fits on the paper's probe. Measured against the best of 8
# scipy fits on 1280 points, both scored on 2562 even normals against the exact IBL (the 8
# samples and 16 rotated views, ``bench/fit_quality.py``): fitted on 320 points, lightfit was
# within 5 % on 50 % of the pairs at N = 8 (median ratio 1.043), its median 1.012 at N = 4,
# as the lights learn the gaps between the points; on 1280 points, 100 % at N = 8 (median
# 0.999) and medians of 1.000 at N = 1, 2 and 4. Beyond 8 lights (fits of N grown from
# N - 1), the dense error rose with N by up to 15 % on 320 points (a studio, N = 21) and fell
# at every N from 10 to 24 on 1280.
FITTING_FACES = 1280

# Who runs the fit's driver (``solver.backends``).
BACKENDS = ("auto", "torch", "native")

# The layouts an image may be stored in (``io.layouts`` states each), and ``auto``: decided by
# the image's shape where that is unambiguous.
AUTO_PROJECTION = "auto"
PROJECTIONS = (
    "latlong",
    "angular",
    "mirrorball",
    "mirrorball-photo",
    "cross-vertical",
    "cross-horizontal",
    "strip",
)
PROJECTION_CHOICES = (AUTO_PROJECTION, *PROJECTIONS)

# Engine formats (``lightfit export``, ``fit --export``) and the suffix of the file each
# writes; the writers are in ``engines``.
EXPORT_FORMATS = {
    "gltf": ".gltf",
    "glb": ".glb",
    "usd": ".usda",
    "threejs": ".json",
    "blender": ".py",
}
# ``lightfit export --ambient``: sh takes the record's ambient_sh where the target can (a
# three.js LightProbe, Blender's SH World), constant its constant ambient.
EXPORT_AMBIENTS = ("sh", "constant")
# ``--units``: relative keeps the panorama's units; photometric turns W into lm (x 683).
UNITS = ("relative", "photometric")
