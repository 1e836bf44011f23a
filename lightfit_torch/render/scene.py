"""The real-time preview of step 3: virtual objects lit by the fitted lights inside the real scene.

One :class:`PreviewScene` serves ``lightfit preview`` (headless, to a PNG), ``lightfit view``
(a window) and ``bench/render_fps.py``. A frame is three passes:

1. soft shadows (skipped when off): for every light above the horizon and every object, one
   quad on the floor covering the object's shadow and penumbra along that light; its
   fragments compute, analytically, the fraction of the light's disc (its ``angle_deg``) the
   object hides from that floor point (``shaders.SHADOW_VERTEX``), into the light's channel of
   the shadow targets. The penumbra so has its true width: none at contact, 2 L tan(a/2) at
   distance L from the occluder, a sun's shadow crisp and a softbox's soft.
2. background: the panorama, unlit, on the inside of a cube around the camera (its faces
   resampled once from the panorama through the GLSL mirror of :func:`frames.direction_to_uv`);
   the floor's radiance is multiplied by ``1 - sum_k blocked_k fraction_k`` per channel, with
   ``fraction_k`` light k's share of the floor's radiance (:func:`floor_shadow_fractions`, from
   :func:`lightfit_torch.model.shade` at the floor normal): in the umbra of a set of lights,
   the paper's ratio ``(ka A + unblocked lights) / (ka A + all lights)``.
3. objects, with depth test, over the background, in one of :data:`MATERIALS`: ``matte``, the
   GLSL mirror of ``shade`` at their vertices (in residual mode the lights plus the record's
   ``ambient_sh``, see :mod:`.lighting`); ``glossy`` and ``metal``, per pixel, a mirror lobe
   of the environment (the residual, or in the paper's mode the uniform ``ka A``) prefiltered
   by the lobe (:func:`prefilter_environment`), and each light's highlight sized by its angle.

Passes 2 and 3 multiply by the exposure 2**EV; an sRGB target (:func:`srgb_target`) then clamps
and encodes for display, a float target keeps linear radiance (for tests). Edges of the
objects are smoothed by multisampling (``samples``); the shadows' by their analytic
penumbra, widened by half a pixel's footprint.

Convention:
    The camera sits at the centre of the panorama (the origin of the world frame of
    :mod:`lightfit_torch.frames`, +Y up) and can only turn. ``yaw_deg`` is the azimuth it
    looks at (0: the panorama's centre column, -Z; positive towards +X, i.e. rightwards on
    the panorama), ``pitch_deg`` the elevation (positive up), ``fov_deg`` the vertical field
    of view. The floor is the plane y = ``Stage.floor_height`` below the camera.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import moderngl
import numpy as np
import torch

from lightfit_torch.errors import LightfitError
from lightfit_torch.frames import (
    azimuth_elevation_to_direction,
    equirect_directions,
    equirect_row_solid_angles,
    icosphere,
)
from lightfit_torch.model import shade
from lightfit_torch.records import LightSet
from lightfit_torch.render import shaders
from lightfit_torch.render.display import matte_radiance
from lightfit_torch.render.gl import check_light_count, read_pixels, set_light_uniforms, set_uniform
from lightfit_torch.render.lighting import SceneLighting

__all__ = [
    "MATERIALS",
    "Box",
    "Camera",
    "Material",
    "PreviewScene",
    "Sphere",
    "Stage",
    "default_stage",
    "floor_shadow_fractions",
    "prefilter_environment",
    "srgb_target",
    "stage_mesh",
]

FLOOR_NORMAL = (0.0, 1.0, 0.0)
# Pitch is kept this far from straight up or down, where the camera's "right" is undefined.
MAX_PITCH_DEG = 89.5
NEAR_PLANE = 0.05
FAR_PLANE = 1000.0
# Icosphere subdivisions of the spheres: 1280 faces each, smooth at preview sizes.
SPHERE_SUBDIVISIONS = 3
# Lights at or below this elevation's sine light no floor and cast no shadow.
MIN_SHADOW_SINE = 1e-2
# The shadow quads reach this far (world units) beyond the penumbra: a pixel's footprint on
# the floor near the objects, where the anti-aliasing widens the edge.
SHADOW_QUAD_MARGIN = 0.05
# Longest shadow quad drawn (world units): shadows of grazing lights end at the far plane.
MAX_SHADOW_LENGTH = 500.0
# The prefiltered environment of glossy and metal objects: a latlong texture of this height,
# filtered from the environment brought to the same size (area means), normals in chunks.
PREFILTER_HEIGHT = 64
_PREFILTER_CHUNK = 2048
# GL enums moderngl does not name.
GL_FRAMEBUFFER_SRGB = 0x8DB9
GL_SRGB8_ALPHA8 = 0x8C43
# The real-time frame (view, the benchmark) computes its shadows on targets this many times
# smaller than the view on each side, a quarter of the cost; the PNGs on the view's pixels.
REALTIME_SHADOW_SCALE = 2
# Multisampling of the previews (edges of the objects): the PNGs, view and the benchmark.
PREVIEW_SAMPLES = 4
# Side of the background cube's faces: about one texel per pixel of a 50-degree view at 720p,
# so nearest lookups look like bilinear ones (which cost llvmpipe twice as much).
CUBE_FACE_SIZE = 1024
# The largest finite half float: brighter pixels (suns) are clipped there on upload.
HALF_MAX = 65504.0


@dataclass(frozen=True)
class Camera:
    """A pinhole camera at the origin; see the module's convention for the angles (degrees)."""

    yaw_deg: float = 0.0
    pitch_deg: float = -30.0
    fov_deg: float = 50.0

    def basis(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(right, up, forward): (3,) float64 unit vectors of the camera in the world frame."""
        pitch = max(-MAX_PITCH_DEG, min(MAX_PITCH_DEG, self.pitch_deg))
        az_el = torch.tensor([math.radians(self.yaw_deg), math.radians(pitch)], dtype=torch.float64)
        forward = azimuth_elevation_to_direction(az_el)
        right = torch.linalg.cross(forward, torch.tensor(FLOOR_NORMAL, dtype=torch.float64))
        right = right / right.norm()
        return right, torch.linalg.cross(right, forward), forward

    def ray_axes(self, aspect: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(forward, right, up), right and up scaled so that the view ray through normalised
        device coordinates (x, y) in [-1, 1]^2 is ``forward + x right + y up`` (the pinhole
        model that :meth:`view_projection` puts in matrix form); aspect = width / height.
        """
        right, up, forward = self.basis()
        tan_y = math.tan(math.radians(self.fov_deg) / 2.0)
        return forward, right * (tan_y * aspect), up * tan_y

    def view_projection(self, aspect: float) -> torch.Tensor:
        """(4, 4) float64 OpenGL clip-from-world matrix (column vectors); aspect = W / H."""
        right, up, forward = self.basis()
        view = torch.eye(4, dtype=torch.float64)
        view[0, :3], view[1, :3], view[2, :3] = right, up, -forward
        f = 1.0 / math.tan(math.radians(self.fov_deg) / 2.0)
        near, far = NEAR_PLANE, FAR_PLANE
        projection = torch.zeros(4, 4, dtype=torch.float64)
        projection[0, 0] = f / aspect
        projection[1, 1] = f
        projection[2, 2] = (far + near) / (near - far)
        projection[2, 3] = 2.0 * far * near / (near - far)
        projection[3, 2] = -1.0
        return projection @ view


@dataclass(frozen=True)
class Sphere:
    """A sphere of ``radius`` around ``centre`` (world frame)."""

    centre: tuple[float, float, float]
    radius: float


@dataclass(frozen=True)
class Box:
    """A box standing on the floor: base centre (x, z), ``size`` (width, height, depth), turned
    by ``yaw_deg`` about +Y."""

    base: tuple[float, float]
    size: tuple[float, float, float]
    yaw_deg: float = 0.0


@dataclass(frozen=True)
class Stage:
    """The virtual objects and the floor plane y = ``floor_height`` they stand on."""

    floor_height: float
    spheres: tuple[Sphere, ...]
    boxes: tuple[Box, ...] = ()


def default_stage(azimuth_deg: float = 0.0, floor_height: float = -1.0) -> Stage:
    """A few white spheres and a box on the floor, 1.5 to 3 units in front of azimuth
    ``azimuth_deg``, the camera 1 unit above the floor: near enough to stand on the floor of
    a room, whose walls a panorama shows not far beyond."""
    # (right, forward) positions in front of the camera, then turned to the azimuth.
    turn = math.radians(azimuth_deg)

    def place(right: float, forward: float) -> tuple[float, float]:
        return (
            right * math.cos(turn) + forward * math.sin(turn),
            right * math.sin(turn) - forward * math.cos(turn),
        )

    def sphere(right: float, forward: float, radius: float) -> Sphere:
        x, z = place(right, forward)
        return Sphere((x, floor_height + radius, z), radius)

    spheres = (
        sphere(-0.45, 1.9, 0.28),
        sphere(0.05, 1.45, 0.15),
        sphere(0.85, 1.7, 0.2),
        sphere(-1.35, 2.5, 0.24),
    )
    box = Box(place(0.35, 2.2), (0.34, 0.5, 0.34), yaw_deg=azimuth_deg + 30.0)
    return Stage(floor_height, spheres, (box,))


def _box_mesh(box: Box, floor_height: float) -> tuple[np.ndarray, np.ndarray]:
    half = np.array(box.size, dtype=np.float64) / 2.0
    turn = math.radians(box.yaw_deg)
    # Columns: the box's own axes in the world frame (a turn about +Y).
    axes = np.array(
        [
            [math.cos(turn), 0.0, -math.sin(turn)],
            [0.0, 1.0, 0.0],
            [math.sin(turn), 0.0, math.cos(turn)],
        ]
    ).T
    centre = np.array([box.base[0], floor_height + half[1], box.base[1]])
    vertices, faces = [], []
    for axis in range(3):
        for sign in (-1.0, 1.0):
            normal = np.zeros(3)
            normal[axis] = sign
            u_axis, v_axis = (axis + 1) % 3, (axis + 2) % 3
            u, v = np.zeros(3), np.zeros(3)
            u[u_axis], v[v_axis] = half[u_axis], half[v_axis]
            face_centre = normal * half[axis]
            corners = [
                face_centre - u - v,
                face_centre + u - v,
                face_centre + u + v,
                face_centre - u + v,
            ]
            if sign < 0:  # keep the corners counter-clockwise seen from outside
                corners = corners[::-1]
            start = len(vertices)
            for corner in corners:
                vertices.append(np.concatenate((centre + axes @ corner, axes @ normal)))
            faces += [(start, start + 1, start + 2), (start, start + 2, start + 3)]
    return np.array(vertices), np.array(faces)


def stage_mesh(
    stage: Stage, sphere_subdivisions: int = SPHERE_SUBDIVISIONS
) -> tuple[np.ndarray, np.ndarray]:
    """Triangles of the stage's objects, counter-clockwise seen from outside.

    Returns:
        vertices (V, 6) float32: world position and unit normal; faces (T, 3) uint32 indices.
    """
    unit_vertices, unit_faces = icosphere(sphere_subdivisions, dtype=torch.float64)
    unit_vertices, unit_faces = unit_vertices.numpy(), unit_faces.numpy()
    parts = [
        (
            np.concatenate((np.array(s.centre) + s.radius * unit_vertices, unit_vertices), axis=1),
            unit_faces,
        )
        for s in stage.spheres
    ]
    parts += [_box_mesh(box, stage.floor_height) for box in stage.boxes]
    vertices, faces, offset = [], [], 0
    for part_vertices, part_faces in parts:
        vertices.append(part_vertices)
        faces.append(part_faces + offset)
        offset += len(part_vertices)
    return np.concatenate(vertices).astype(np.float32), np.concatenate(faces).astype(np.uint32)


@dataclass(frozen=True)
class Material:
    """How the objects reflect light (see the module): white and Lambertian under ``shade``
    (``lobe`` None), or a mirror lobe of ``roughness`` (its angular spread, radians) weighted
    by Schlick's Fresnel from ``f0``, over the diffuse part (``diffuse``) or alone (a metal)."""

    name: str
    roughness: float = 0.0
    f0: float = 0.0
    diffuse: bool = True

    @property
    def reflects(self) -> bool:
        return self.f0 > 0


# The objects' materials, by the name `--material` takes: a white plastic's 4 % reflection at
# normal incidence, and a bright metal's.
MATERIALS = {
    "matte": Material("matte"),
    "glossy": Material("glossy", roughness=0.08, f0=0.04, diffuse=True),
    "metal": Material("metal", roughness=0.05, f0=0.9, diffuse=False),
}


def prefilter_environment(environment: torch.Tensor, roughness: float) -> torch.Tensor:
    """The environment seen through a mirror lobe of angular spread ``roughness``.

    ``out(r) = sum_j L_j w(r . l_j) omega_j / sum_j w(r . l_j) omega_j`` with the lobe
    ``w(c) = exp((c - 1) / roughness^2)`` (the lobe of ``shaders.OBJECT_FRAGMENT``), over the
    environment brought to :data:`PREFILTER_HEIGHT` rows by area means (a sharper lobe than
    its pixels, about 3 degrees, shows them).

    Args:
        environment: (H, 2H, 3) linear radiance, latlong, world frame.
        roughness: the lobe's spread in radians (> 0).

    Returns:
        (PREFILTER_HEIGHT, 2 PREFILTER_HEIGHT, 3) float32 latlong.
    """
    height = PREFILTER_HEIGHT
    small = (
        torch.nn.functional.adaptive_avg_pool2d(
            environment.double().permute(2, 0, 1).unsqueeze(0), (height, 2 * height)
        )[0]
        .permute(1, 2, 0)
        .reshape(-1, 3)
    )
    directions = equirect_directions(height, 2 * height, dtype=torch.float64).reshape(-1, 3)
    omega = equirect_row_solid_angles(height, 2 * height).view(-1, 1).expand(height, 2 * height)
    omega = omega.reshape(-1, 1)
    weighted = torch.cat((small * omega, omega), dim=1)  # (P, 4): radiance, 1
    out = []
    for start in range(0, directions.shape[0], _PREFILTER_CHUNK):
        lobe = torch.exp((directions[start : start + _PREFILTER_CHUNK] @ directions.T - 1.0)
                         / roughness**2)  # fmt: skip
        sums = lobe @ weighted
        out.append(sums[:, :3] / sums[:, 3:].clamp_min(1e-300))
    return torch.cat(out).reshape(height, 2 * height, 3).float()


def _box_corners(box: Box, floor_height: float) -> np.ndarray:
    """(8, 3) corners of a box standing on the floor, world frame."""
    vertices, _ = _box_mesh(box, floor_height)
    return np.unique(np.round(vertices[:, :3], 12), axis=0)


def _floor_quad(points: np.ndarray, direction: np.ndarray, floor_height: float,
                radius: float) -> np.ndarray:  # fmt: skip
    """(6, 2) floor (x, z) corners of two triangles covering the shadow of ``points`` (the
    occluder's corners or bounding box, (P, 3)) along ``direction`` and its penumbra for a
    light of angular radius ``radius``: a rectangle along and across the light's azimuth."""
    heights = points[:, 1] - floor_height
    along = heights / direction[1]
    on_floor = (points - along[:, None] * direction)[:, [0, 2]]
    azimuth = direction[[0, 2]]
    norm = float(np.linalg.norm(azimuth))
    axis = azimuth / norm if norm > 1e-9 else np.array([1.0, 0.0])
    axes = np.stack((axis, np.array([-axis[1], axis[0]])))  # (2, 2): along, across
    # The farthest occluder point is L = max(along) from the floor; the penumbra's half-width
    # there is L tan r across the light, stretched by 1 / sin(elevation) along it.
    spread = float(along.max()) * math.tan(min(radius, 1.4))
    margins = np.minimum(
        np.array([spread / direction[1], spread]) + SHADOW_QUAD_MARGIN, MAX_SHADOW_LENGTH
    )
    coordinates = on_floor @ axes.T
    low, high = coordinates.min(axis=0) - margins, coordinates.max(axis=0) + margins
    corners = np.array([[low[0], low[1]], [high[0], low[1]], [high[0], high[1]],
                        [low[0], high[1]]]) @ axes  # fmt: skip
    return corners[[0, 1, 2, 0, 2, 3]]


def shadow_quads(
    stage: Stage, directions: np.ndarray, radii: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The soft shadow pass's geometry: per casting light (slot j = its rank among the lights
    above the horizon) and object, one quad on the floor with the attributes of
    ``shaders.SHADOW_VERTEX``.

    Args:
        directions: (N, 3) unit vectors towards the casting lights; radii: (N,) their angular
            radii (radians).

    Returns:
        sphere vertices (6 S N, 11) float32 (corner xz, slot, light direction and radius,
        sphere centre and radius) and box vertices (6 B N, 15) float32 (corner xz, slot, light,
        box centre, half sizes, cos and sin of its yaw).
    """
    spheres, boxes = [], []
    for slot, (direction, radius) in enumerate(zip(directions, radii, strict=True)):
        light = [slot, *direction, radius]
        # A sphere's shadow is the ellipse its outline across the light casts: the ends of
        # that circle's axes, across the light's azimuth and tilted along it, bound it.
        across = np.cross(direction, np.array(FLOOR_NORMAL))
        norm = float(np.linalg.norm(across))
        across = across / norm if norm > 1e-9 else np.array([1.0, 0.0, 0.0])
        outline_axes = np.stack((across, -across, np.cross(direction, across)))
        outline_axes = np.concatenate((outline_axes, -outline_axes[2:]))
        for sphere in stage.spheres:
            centre = np.array(sphere.centre)
            bounds = centre + sphere.radius * outline_axes
            for corner in _floor_quad(bounds, direction, stage.floor_height, radius):
                spheres.append([*corner, *light, *centre, sphere.radius])
        for box in stage.boxes:
            corners = _box_corners(box, stage.floor_height)
            turn = math.radians(box.yaw_deg)
            centre = [box.base[0], stage.floor_height + box.size[1] / 2.0, box.base[1]]
            half = [size / 2.0 for size in box.size]
            for corner in _floor_quad(corners, direction, stage.floor_height, radius):
                boxes.append([*corner, *light, *centre, *half, math.cos(turn), math.sin(turn)])
    return (
        np.array(spheres, dtype=np.float32).reshape(-1, 11),
        np.array(boxes, dtype=np.float32).reshape(-1, 15),
    )


def floor_shadow_fractions(
    lights: LightSet, ambient_sh: torch.Tensor | None = None
) -> torch.Tensor:
    """Each light's share of the floor's radiance, per channel, from :func:`model.shade`.

    A floor point blocked from the lights in a set K keeps
    ``1 - sum_{k in K} fraction_k = (ka A + sum_{k not in K} L_k) / (ka A + sum_k L_k)``
    of its radiance, with L_k the radiance light k alone gives the floor normal +Y: a dominant
    light takes most of the floor's light away (a dark shadow), a weak one little (a faint one).
    In residual mode (``ambient_sh`` (9, 3) given) ``ka A`` is the SH term at +Y
    (``display.matte_radiance``).

    Returns:
        (N, 3) fractions in [0, 1]; 0 in a channel where the floor gets no light at all.
    """
    normal = torch.tensor([FLOOR_NORMAL], dtype=torch.float32)
    directions, radiance = lights.directions.float(), lights.radiance.float()
    total = matte_radiance(normal, lights, ambient_sh)[0]
    per_light = shade(
        normal,
        torch.zeros_like(radiance),
        directions.unsqueeze(1),
        radiance.unsqueeze(1),
        lights.ka,
    )[:, 0]
    fractions = per_light / total.clamp_min(1e-30)
    return torch.where(total > 0, fractions.clamp(0.0, 1.0), torch.zeros_like(per_light))


# The faces of the cube around the camera that the background is drawn on: the direction of
# face coordinates (s, t) in [-1, 1]^2. Faces are resampled and drawn from this one table.
_CUBE_FACES = (
    lambda s, t: (1.0, t, -s),
    lambda s, t: (-1.0, t, s),
    lambda s, t: (s, 1.0, -t),
    lambda s, t: (s, -1.0, t),
    lambda s, t: (s, t, 1.0),
    lambda s, t: (-s, t, -1.0),
)


def _background_cube() -> tuple[np.ndarray, np.ndarray]:
    """The cube the background is drawn on, face after face: vertices (24, 5) float32, a
    direction and the texture coordinates (s, t) in [0, 1] on its face; faces (12, 3) uint32."""
    vertices, faces = [], []
    for face in _CUBE_FACES:
        start = len(vertices)
        for s, t in ((-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)):
            vertices.append((*face(s, t), (s + 1.0) / 2.0, (t + 1.0) / 2.0))
        faces += [(start, start + 1, start + 2), (start, start + 2, start + 3)]
    return np.array(vertices, dtype=np.float32), np.array(faces, dtype=np.uint32)


def _mat4(matrix: torch.Tensor) -> np.ndarray:
    """Row-major torch matrix -> the column-major float32 layout GLSL reads."""
    return matrix.T.contiguous().numpy().astype(np.float32)


class PreviewScene:
    """The preview renderer: soft shadows, lit objects and background (see the module).

    Args:
        ctx: an OpenGL >= 3.3 context (``context.create_headless_context`` or a window's).
        panorama: (H, W, 3) linear radiance, equirectangular, world frame of ``frames``.
        lights: the ambient + N lights that shade the objects and cast the shadows: a
            :class:`~.lighting.SceneLighting` (sizes, residual mode), or a bare ``LightSet``
            (the paper's mode, every light the sun's size).
        stage: the virtual objects; ``default_stage()`` when omitted.
        material: the objects' material, a name of :data:`MATERIALS` or a :class:`Material`.
    """

    def __init__(
        self,
        ctx: moderngl.Context,
        panorama: torch.Tensor,
        lights: SceneLighting | LightSet,
        stage: Stage | None = None,
        material: str | Material = "matte",
    ) -> None:
        if panorama.ndim != 3 or panorama.shape[-1] != 3:
            raise LightfitError(
                f"expected a panorama of shape (H, W, 3), got {tuple(panorama.shape)}"
            )
        if isinstance(material, str):
            if material not in MATERIALS:
                raise LightfitError(
                    f"expected a material among {', '.join(MATERIALS)}, got {material!r}"
                )
            material = MATERIALS[material]
        lighting = lights if isinstance(lights, SceneLighting) else SceneLighting.of_lights(lights)
        lights = lighting.lights
        self.ctx = ctx
        self.lighting = lighting
        self.lights = lights
        self.material = material
        self.stage = stage if stage is not None else default_stage()
        n_lights = check_light_count(lights)
        self._n_lights = n_lights
        radii = np.radians(lighting.angles_deg.double().numpy()) / 2.0
        directions = lights.directions.double().numpy()
        casting = (
            np.nonzero(directions[:, 1] > MIN_SHADOW_SINE)[0] if n_lights else np.zeros(0, int)
        )
        self._shadow_slots = len(casting)
        self._resources: list = []

        def keep(resource):
            self._resources.append(resource)
            return resource

        def program(vertex: str, fragment: str, *flags: str) -> moderngl.Program:
            return keep(
                ctx.program(
                    vertex_shader=shaders.program_source(vertex, n_lights, *flags),
                    fragment_shader=shaders.program_source(fragment, n_lights, *flags),
                )
            )

        def mesh(prog, vertices, faces, layout, *names):
            vbo = keep(ctx.buffer(vertices.tobytes()))
            ibo = keep(ctx.buffer(faces.tobytes())) if faces is not None else None
            # skip_errors: the compiler drops attributes a program does not use.
            return keep(
                ctx.vertex_array(
                    prog, [(vbo, layout, *names)], ibo, index_element_size=4, skip_errors=True
                )
            )

        cube = _background_cube()
        self._faces = [keep(face) for face in self._resample_faces(panorama, cube)]
        # Without and with the shadow lookups (llvmpipe would pay for them even when
        # skipped), for each scale of the shadow targets: made on first use.
        self._cube, self._casting = cube, casting
        self._program, self._mesh = program, mesh
        self._backgrounds: dict[int, tuple] = {}

        flags = ["AMBIENT_SH"] if lighting.ambient_sh is not None else []
        if material.reflects:
            flags.append("GLOSSY" if material.diffuse else "METAL")
        self._objects = program(shaders.OBJECT_VERTEX, shaders.OBJECT_FRAGMENT, *flags)
        set_light_uniforms(self._objects, lights)
        if lighting.ambient_sh is not None:
            set_uniform(self._objects, "ambient_sh", lighting.ambient_sh.float().numpy())
        set_uniform(self._objects, "light_radius", radii.astype(np.float32))
        set_uniform(self._objects, "roughness", float(material.roughness))
        set_uniform(self._objects, "f0", float(material.f0))
        set_uniform(self._objects, "environment", 0)
        self._environment = (
            keep(self._reflected_environment(material)) if material.reflects else None
        )
        self._object_vao = mesh(
            self._objects, *stage_mesh(self.stage), "3f 3f", "in_position", "in_normal"
        )

        # Per shadow target (four casting lights each), the draws of its lights' quads:
        # (program, vertex array, first vertex, vertex count).
        self._shadow_passes: list[list[tuple]] = []
        if self._shadow_slots:
            spheres, boxes = shadow_quads(self.stage, directions[casting], radii[casting])
            n_targets = -(-self._shadow_slots // shaders.SHADOW_CHANNELS)
            self._shadow_passes = [[] for _ in range(n_targets)]
            for vertices, flag, layout, names in (
                (spheres, (), "2f 1f 4f 4f", ("in_corner", "in_slot", "in_light", "in_sphere")),
                (
                    boxes,
                    ("BOX",),
                    "2f 1f 4f 3f 3f 2f",
                    ("in_corner", "in_slot", "in_light", "in_box_centre", "in_box_half",
                     "in_box_turn"),
                ),
            ):  # fmt: skip
                if len(vertices) == 0:
                    continue
                shadow = program(shaders.SHADOW_VERTEX, shaders.SHADOW_FRAGMENT, *flag)
                set_uniform(shadow, "floor_height", float(self.stage.floor_height))
                vao = mesh(shadow, np.ascontiguousarray(vertices), None, layout, *names)
                # The quads come light after light: each target's are one range.
                targets = vertices[:, 2].astype(int) // shaders.SHADOW_CHANNELS
                for j in range(n_targets):
                    (indices,) = np.nonzero(targets == j)
                    if len(indices):
                        first, count = int(indices[0]), len(indices)
                        self._shadow_passes[j].append((shadow, vao, first, count))

        # Targets made on first use for each size: the shadows', render_image's and
        # render_radiance's.
        self._shadow_targets: list[moderngl.Framebuffer] = []
        self._shadow_key: tuple | None = None
        self._offscreen: dict[tuple, tuple[moderngl.Framebuffer, moderngl.Framebuffer]] = {}

    def _background(self, shadow_scale: int) -> tuple:
        """The background's program and vertex array, reading shadow targets of that scale
        (0: no shadows)."""
        if shadow_scale not in self._backgrounds:
            slots = self._shadow_slots if shadow_scale else 0
            fragment = shaders.background_fragment(slots, max(shadow_scale, 1))
            background = self._program(shaders.BACKGROUND_VERTEX, fragment)
            set_uniform(background, "panorama", 0)
            for j in range(-(-slots // shaders.SHADOW_CHANNELS)):
                set_uniform(background, f"occlusion{j}", 1 + j)
            if slots:
                fractions = floor_shadow_fractions(self.lights, self.lighting.ambient_sh)
                set_uniform(background, "floor_fraction", fractions[self._casting].numpy())
            vao = self._mesh(background, *self._cube, "3f 2f", "in_direction", "in_texcoord")
            self._backgrounds[shadow_scale] = (background, vao)
        return self._backgrounds[shadow_scale]

    def _reflected_environment(self, material: Material) -> moderngl.Texture:
        """What glossy and metal objects reflect, prefiltered: the residual (residual mode) or
        the uniform ``ka A`` (the paper's mode, where the lights stand for the rest)."""
        residual = self.lighting.residual
        if residual is None:
            ambient = (self.lights.ka * self.lights.ambient).float().clamp(0.0, HALF_MAX)
            pixels = ambient.view(1, 1, 3).expand(1, 2, 3).contiguous()
        else:
            pixels = prefilter_environment(residual, material.roughness).clamp(0.0, HALF_MAX)
        height, width, _ = pixels.shape
        data = pixels.numpy().astype(np.float16).tobytes()
        texture = self.ctx.texture((width, height), 3, data, dtype="f2")
        texture.filter = (moderngl.LINEAR, moderngl.LINEAR)
        texture.repeat_x, texture.repeat_y = True, False
        return texture

    def _resample_faces(self, panorama: torch.Tensor, cube: tuple) -> list[moderngl.Texture]:
        """The panorama resampled into the cube's faces, on the GPU (see shaders.CUBE_FACE_*)."""
        ctx = self.ctx
        height, width, _ = panorama.shape
        pixels = panorama.detach().cpu().float().clamp(0.0, HALF_MAX).numpy().astype(np.float16)
        equirect = ctx.texture((width, height), 3, pixels.tobytes(), dtype="f2")
        equirect.filter = (moderngl.LINEAR, moderngl.LINEAR)
        equirect.repeat_x, equirect.repeat_y = True, False
        program = ctx.program(
            vertex_shader=shaders.program_source(shaders.CUBE_FACE_VERTEX),
            fragment_shader=shaders.program_source(shaders.CUBE_FACE_FRAGMENT),
        )
        vertices, faces = (ctx.buffer(array.tobytes()) for array in cube)
        quad = ctx.vertex_array(
            program,
            [(vertices, "3f 2f", "in_direction", "in_texcoord")],
            faces,
            index_element_size=4,
        )
        textures = []
        equirect.use(location=0)
        ctx.enable_only(moderngl.NOTHING)
        for face in range(len(_CUBE_FACES)):
            texture = ctx.texture((CUBE_FACE_SIZE, CUBE_FACE_SIZE), 4, dtype="f2")
            texture.filter = (moderngl.NEAREST, moderngl.NEAREST)
            texture.repeat_x = texture.repeat_y = False
            target = ctx.framebuffer(color_attachments=[texture])
            target.use()
            quad.render(vertices=6, first=6 * face)
            target.release()
            textures.append(texture)
        for resource in (quad, vertices, faces, program, equirect):
            resource.release()
        return textures

    def render(
        self,
        framebuffer: moderngl.Framebuffer,
        camera: Camera,
        exposure_ev: float = 0.0,
        shadows: bool = True,
        shadow_scale: int = REALTIME_SHADOW_SCALE,
    ) -> None:
        """Draw one frame into ``framebuffer``'s viewport (from (0, 0); a depth buffer needed;
        multisampled or not).

        The shaders write radiance * 2**``exposure_ev``: give an sRGB target
        (:func:`srgb_target`) for display, a float one for linear radiance. The shadows are
        computed on targets ``shadow_scale`` times smaller than the view on each side (1: one
        value a pixel, what the PNGs get; 2, the real-time default: a quarter of the cost,
        read back bilinearly, edges some 3 pixels wide instead of 1 or 2).
        """
        ctx = self.ctx
        x0, y0, width, height = framebuffer.viewport
        if (x0, y0) != (0, 0):
            raise ValueError(f"expected a viewport starting at (0, 0), got {framebuffer.viewport}")
        view_projection = _mat4(camera.view_projection(width / height))
        exposure_scale = float(2.0**exposure_ev)
        draw_shadows = shadows and bool(self._shadow_passes)
        if draw_shadows:
            targets = self._shadow_target(width, height, shadow_scale)
            ctx.enable_only(moderngl.BLEND)
            ctx.blend_equation = moderngl.MAX
            ctx.blend_func = moderngl.ONE, moderngl.ONE
            for j, (target, draws) in enumerate(zip(targets, self._shadow_passes, strict=True)):
                target.use()
                target.clear(0.0, 0.0, 0.0, 0.0)
                for shadow, vao, first, count in draws:
                    set_uniform(shadow, "view_projection", view_projection)
                    vao.render(moderngl.TRIANGLES, vertices=count, first=first)
                target.color_attachments[0].use(location=1 + j)
            ctx.blend_equation = moderngl.FUNC_ADD

        # The background first, without depth test (llvmpipe's fast path for an sRGB target),
        # then the objects over it with depth test: they cover a small part of the view.
        framebuffer.use()
        framebuffer.clear(depth=1.0)
        ctx.enable_direct(GL_FRAMEBUFFER_SRGB)
        ctx.enable_only(moderngl.NOTHING)
        background, background_vao = self._background(shadow_scale if draw_shadows else 0)
        set_uniform(background, "view_projection", view_projection)
        set_uniform(background, "exposure_scale", exposure_scale)
        if draw_shadows and shadow_scale != 1:
            texel = tuple(1.0 / (shadow_scale * side) for side in targets[0].size)
            set_uniform(background, "shadow_texel", texel)
        for face, texture in enumerate(self._faces):
            texture.use(location=0)
            background_vao.render(vertices=6, first=6 * face)

        ctx.enable_only(moderngl.DEPTH_TEST | moderngl.CULL_FACE)
        ctx.depth_func = "<"
        if self._environment is not None:
            self._environment.use(location=0)
        set_uniform(self._objects, "view_projection", view_projection)
        set_uniform(self._objects, "exposure_scale", exposure_scale)
        self._object_vao.render()
        ctx.enable_only(moderngl.NOTHING)
        ctx.disable_direct(GL_FRAMEBUFFER_SRGB)

    def _shadow_target(self, width: int, height: int, scale: int) -> list[moderngl.Framebuffer]:
        """The shadow targets for a view of width x height, ``scale`` times smaller on each
        side: one RGBA8 texture per four casting lights (the fraction of each light's disc
        hidden, to 1/255), no depth; bilinear when smaller than the view."""
        size = (-(-width // scale), -(-height // scale))
        key = (size, scale)
        if self._shadow_key != key:
            for target in self._shadow_targets:
                _release_framebuffer(target)
            self._shadow_targets = []
            filtering = moderngl.NEAREST if scale == 1 else moderngl.LINEAR
            for _ in self._shadow_passes:
                texture = self.ctx.texture(size, 4)
                texture.filter = (filtering, filtering)
                texture.repeat_x = texture.repeat_y = False
                self._shadow_targets.append(self.ctx.framebuffer(color_attachments=[texture]))
            self._shadow_key = key
        return self._shadow_targets

    def _target(self, width: int, height: int, linear: bool, samples: int) -> tuple:
        key = (width, height, linear, samples)
        if key not in self._offscreen:
            if linear:
                color = self.ctx.texture((width, height), 4, dtype="f4")
                depth = self.ctx.depth_renderbuffer((width, height))
                target = self.ctx.framebuffer(color_attachments=[color], depth_attachment=depth)
                self._offscreen[key] = (target, target)
            else:
                target = srgb_target(self.ctx, width, height, samples)
                resolved = srgb_target(self.ctx, width, height, 0) if samples > 1 else target
                self._offscreen[key] = (target, resolved)
        return self._offscreen[key]

    def render_image(
        self,
        width: int,
        height: int,
        camera: Camera,
        exposure_ev: float = 0.0,
        shadows: bool = True,
        samples: int = PREVIEW_SAMPLES,
        shadow_scale: int = 1,
    ) -> np.ndarray:
        """Render offscreen and read back: (height, width, 3) uint8 sRGB, top row first
        (shadows on the view's pixels unless ``shadow_scale`` says otherwise)."""
        samples = min(samples, self.ctx.max_samples) if samples > 1 else 0
        target, resolved = self._target(width, height, False, samples)
        self.render(target, camera, exposure_ev, shadows, shadow_scale)
        if resolved is not target:
            self.ctx.enable_direct(GL_FRAMEBUFFER_SRGB)  # average the samples in linear space
            self.ctx.copy_framebuffer(resolved, target)
            self.ctx.disable_direct(GL_FRAMEBUFFER_SRGB)
        return read_pixels(resolved, 4, "f1")[..., :3]

    def render_radiance(
        self, width: int, height: int, camera: Camera, shadows: bool = True,
        shadow_scale: int = 1,
    ) -> torch.Tensor:  # fmt: skip
        """Render linear radiance offscreen (no exposure, no display transform, no
        multisampling): (height, width, 3) float32, top row first."""
        target, _ = self._target(width, height, True, 0)
        self.render(target, camera, shadows=shadows, shadow_scale=shadow_scale)
        return torch.from_numpy(read_pixels(target, 4, "f4")[..., :3].copy())

    def release(self) -> None:
        """Free the GL objects this scene made (the context stays)."""
        for target, resolved in self._offscreen.values():
            _release_framebuffer(target)
            if resolved is not target:
                _release_framebuffer(resolved)
        self._offscreen.clear()
        for target in self._shadow_targets:
            _release_framebuffer(target)
        self._shadow_targets, self._shadow_key = [], None
        for resource in reversed(self._resources):
            resource.release()
        self._resources.clear()


def srgb_target(
    ctx: moderngl.Context, width: int, height: int, samples: int = 0
) -> moderngl.Framebuffer:
    """A framebuffer with an SRGB8_ALPHA8 colour texture and a depth buffer: what
    :meth:`PreviewScene.render` writes display values to (it turns sRGB encoding on)."""
    color = ctx.texture((width, height), 4, samples=samples, internal_format=GL_SRGB8_ALPHA8)
    depth = ctx.depth_renderbuffer((width, height), samples=samples)
    return ctx.framebuffer(color_attachments=[color], depth_attachment=depth)


def _release_framebuffer(framebuffer: moderngl.Framebuffer | None) -> None:
    if framebuffer is None:
        return
    for attachment in (*framebuffer.color_attachments, framebuffer.depth_attachment):
        if attachment is not None:
            attachment.release()
    framebuffer.release()
