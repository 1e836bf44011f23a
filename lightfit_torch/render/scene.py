"""The real-time preview of step 3: virtual objects lit by the fitted lights inside the real scene.

One :class:`PreviewScene` serves ``lightfit preview`` (headless, to a PNG), ``lightfit view``
(a window) and ``bench/render_fps.py``. The camera only turns about the panorama's centre,
so what does not depend on where it looks is computed once per scene (the lights and the
objects are fixed for a scene), and a frame is two passes.

Once per scene:

- the panorama resampled into a cube map (through the GLSL mirror of
  :func:`frames.direction_to_uv`);
- soft shadows (on the first frame that shows them): for every light above the horizon and
  every object, one quad on the floor covering the object's shadow and penumbra along that
  light, drawn seen from above onto a floor texture (:func:`floor_shadow_region`); its
  fragments compute, analytically, the fraction of the light's disc (its ``angle_deg``) the
  object hides from that floor point (``shaders.SHADOW_FRAGMENT``). The penumbra so has its
  true width: none at contact, 2 L tan(a/2) at distance L from the occluder, a sun's shadow
  crisp and a softbox's soft. The floor's radiance there is baked with its shadows: the
  panorama's times ``1 - sum_k blocked_k fraction_k`` per channel, with ``fraction_k`` light
  k's share of the floor's radiance (:func:`floor_shadow_fractions`, from
  :func:`lightfit_torch.model.shade` at the floor normal): in the umbra of a set of lights,
  the paper's ratio ``(ka A + unblocked lights) / (ka A + all lights)``;
- for glossy and metal objects, a cube map of what their mirror lobe gathers round each
  reflected direction: the environment (the residual, or in the paper's mode the uniform
  ``ka A``) prefiltered by the lobe (:func:`prefilter_environment`), and each light's
  highlight sized by its angle;
- the objects' drawing order, back to front as the camera sees them (:func:`back_to_front`).

Each frame:

1. background: one full-screen triangle, each pixel the cube map's radiance in its view ray's
   direction; the floor's shadows are in that cube map (baked from the floor's texture, once
   per scene) where the view's pixels are about as large as its texels
   (:data:`FLOOR_CUBE_MIN_PIXEL`: the default view), else drawn over it from the floor's
   texture, the floor's rectangle under the shadows;
2. objects, over the background, in that order without depth test (with one where no order
   exists), in one of :data:`MATERIALS`: ``matte``, the GLSL mirror of ``shade`` at their
   vertices (in residual mode the lights plus the record's ``ambient_sh``, see
   :mod:`.lighting`); ``glossy`` and ``metal`` add, per pixel, the reflection cube map's
   radiance in the mirror direction, weighted by Schlick's Fresnel.

Both passes multiply by the exposure 2**EV and, into an 8-bit target (:func:`srgb_target`),
clamp and sRGB-encode; a float target keeps linear radiance (for tests). Edges of the objects
are smoothed by multisampling (``samples``); the shadows' by their analytic penumbra, widened
by half a texel of the floor texture.

Convention:
    The camera sits at the centre of the panorama (the origin of the world frame of
    :mod:`lightfit_torch.frames`, +Y up) and can only turn. ``yaw_deg`` is the azimuth it
    looks at (0: the panorama's centre column, -Z; positive towards +X, i.e. rightwards on
    the panorama), ``pitch_deg`` the elevation (positive up), ``fov_deg`` the vertical field
    of view. The floor is the plane y = ``Stage.floor_height`` below the camera.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from graphlib import CycleError, TopologicalSorter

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
    "back_to_front",
    "default_stage",
    "floor_shadow_fractions",
    "floor_shadow_region",
    "prefilter_environment",
    "resolve",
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
GL_TEXTURE_CUBE_MAP_SEAMLESS = 0x884F
# The floor's shadows are baked once per scene on a texture whose longer side has this many
# texels, over the rectangle the shadows cover, cut to a square of this side (world units)
# round the objects (a 0.5-unit box's shadow reaches that far for a light 4 degrees up).
SHADOW_TEXELS = 2048
MAX_SHADOW_REGION = 16.0
# The background shows the floor's shadows from a cube map baked with them (one lookup a
# pixel over the whole view) where the view's pixel, at the view's centre, is at least this
# fraction of the cube's texel at a face's centre (the default view's is 0.66: 2 tan(25 deg) /
# 720 against 2 / 1024), and draws the floor under them from the floor's texture over the
# cube's panorama in finer views, where the cube's texels would show.
FLOOR_CUBE_MIN_PIXEL = 0.5
# Multisampling of the previews (edges of the objects): the PNGs, view and the benchmark.
PREVIEW_SAMPLES = 4
# Side of the background cube's faces: about one texel per pixel of a 50-degree view at 720p,
# so nearest lookups look like bilinear ones (which cost llvmpipe twice as much).
CUBE_FACE_SIZE = 1024
# Side of the faces of the cube map glossy and metal objects reflect: about 0.7 degrees a
# texel, a fraction of the narrowest lobe (s = 0.05 rad, about 3 degrees).
REFLECTION_FACE_SIZE = 128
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
    stage: Stage,
    sphere_subdivisions: int = SPHERE_SUBDIVISIONS,
    order: Sequence[int] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Triangles of the stage's objects, counter-clockwise seen from outside, object after
    object: the spheres then the boxes, or in ``order`` (their indices in that numbering,
    e.g. :func:`back_to_front`).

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
    for index in order if order is not None else range(len(parts)):
        part_vertices, part_faces = parts[index]
        vertices.append(part_vertices)
        faces.append(part_faces + offset)
        offset += len(part_vertices)
    return np.concatenate(vertices).astype(np.float32), np.concatenate(faces).astype(np.uint32)


def _box_footprint(box: Box) -> tuple[np.ndarray, np.ndarray]:
    """The box's corners on the floor (4, 2) (x, z) and its two horizontal axes (2, 2)."""
    turn = math.radians(box.yaw_deg)
    axes = np.array([[math.cos(turn), -math.sin(turn)], [math.sin(turn), math.cos(turn)]])
    half = np.array([box.size[0], box.size[2]]) / 2.0
    signs = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], dtype=np.float64)
    return np.array(box.base) + (signs * half) @ axes, axes


def _camera_sees_first(stage: Stage, a: int, b: int) -> bool | None:
    """Whether object ``a`` can hide object ``b`` (and not the other way round) from the
    camera at the origin: the camera is on a's side of a plane between them. None where no
    such plane is found (the objects touch, or the camera is inside one)."""
    n_spheres = len(stage.spheres)

    def sphere(i):
        return np.array(stage.spheres[i].centre), stage.spheres[i].radius

    if a < n_spheres and b < n_spheres:
        (ca, ra), (cb, rb) = sphere(a), sphere(b)
        power_a, power_b = ca @ ca - ra**2, cb @ cb - rb**2
        if np.linalg.norm(ca - cb) <= ra + rb or min(power_a, power_b) <= 0:
            return None
        # The radical plane (equal powers) separates disjoint spheres; the origin is on the
        # side of the one of lesser power.
        return bool(power_a < power_b)
    if a >= n_spheres and b >= n_spheres:
        # Boxes standing on the floor overlap in height: apart, their footprints are, along
        # one of their sides' normals.
        (corners_a, axes_a), (corners_b, axes_b) = (
            _box_footprint(stage.boxes[i - n_spheres]) for i in (a, b)
        )
        for axis in np.concatenate((axes_a, axes_b)):
            low_a, high_a = (corners_a @ axis).min(), (corners_a @ axis).max()
            low_b, high_b = (corners_b @ axis).min(), (corners_b @ axis).max()
            if high_a < low_b:  # the camera (at 0 along the axis) before the plane between
                return bool(0.0 < (high_a + low_b) / 2.0)
            if high_b < low_a:
                return bool(0.0 > (high_b + low_a) / 2.0)
        return None
    flipped = a >= n_spheres
    centre, radius = sphere(b if flipped else a)
    box = stage.boxes[(a if flipped else b) - n_spheres]
    corners = _box_corners(box, stage.floor_height)
    middle = corners.mean(axis=0)
    turn = math.radians(box.yaw_deg)
    axes = np.array(
        [
            [math.cos(turn), 0.0, -math.sin(turn)],
            [0.0, 1.0, 0.0],
            [math.sin(turn), 0.0, math.cos(turn)],
        ]
    )  # rows: the box's axes in the world frame
    half = np.array(box.size) / 2.0
    # The box's point nearest the sphere's centre; the plane through it across the line to
    # the centre separates them (the box is convex).
    nearest = middle + np.clip(axes @ (centre - middle), -half, half) @ axes
    gap = centre - nearest
    distance = float(np.linalg.norm(gap))
    if distance <= radius:
        return None
    side = float(gap @ -nearest)  # > 0: the camera on the sphere's side
    if side == 0.0:
        return True
    return bool((side > 0) != flipped)


def back_to_front(stage: Stage) -> list[int] | None:
    """An order of the stage's objects (the spheres then the boxes, by index) in which each
    is drawn after every object it can hide, seen from the camera at the origin, which only
    turns: drawn so (back faces culled: each object is convex), they need no depth buffer.
    None where objects touch or no such order exists (a cycle), for a depth test to settle.
    """
    n_objects = len(stage.spheres) + len(stage.boxes)
    behind: dict[int, set[int]] = {i: set() for i in range(n_objects)}
    for a in range(n_objects):
        for b in range(a + 1, n_objects):
            first = _camera_sees_first(stage, a, b)
            if first is None:
                return None
            front, back = (a, b) if first else (b, a)
            behind[front].add(back)
    try:
        return list(TopologicalSorter(behind).static_order())
    except CycleError:
        return None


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
    ``w(c) = exp((c - 1) / roughness^2)`` (the lobe of ``shaders.REFLECTION_FRAGMENT``), over the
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


# The faces of the cube map the background looks up, in OpenGL's order and orientation
# (+X, -X, +Y, -Y, +Z, -Z): the direction of face coordinates (s, t) in [-1, 1]^2, t along
# the texture's rows.
_CUBE_FACES = (
    lambda s, t: (1.0, -t, -s),
    lambda s, t: (-1.0, -t, s),
    lambda s, t: (s, 1.0, t),
    lambda s, t: (s, -1.0, -t),
    lambda s, t: (s, -t, 1.0),
    lambda s, t: (-s, -t, -1.0),
)


def _cube_face_quads() -> tuple[np.ndarray, np.ndarray]:
    """The cube map's faces as quads, face after face: vertices (24, 5) float32, a direction
    and the texture coordinates (s, t) in [0, 1] on its face; faces (12, 3) uint32."""
    vertices, faces = [], []
    for face in _CUBE_FACES:
        start = len(vertices)
        for s, t in ((-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0)):
            vertices.append((*face(s, t), (s + 1.0) / 2.0, (t + 1.0) / 2.0))
        faces += [(start, start + 1, start + 2), (start, start + 2, start + 3)]
    return np.array(vertices, dtype=np.float32), np.array(faces, dtype=np.uint32)


def floor_shadow_region(
    stage: Stage, quad_corners: np.ndarray
) -> tuple[tuple[float, float, float, float], tuple[int, int]]:
    """The floor's rectangle the shadows are baked on and the texture's size for it.

    The rectangle bounds the shadow quads' corners (``quad_corners`` (Q, 2) floor (x, z)),
    cut to a square of side :data:`MAX_SHADOW_REGION` round the objects (longer shadows, of
    lights a few degrees above the horizon, end there); its texels are square, the longer
    side :data:`SHADOW_TEXELS`.

    Returns:
        (x0, z0, x1, z1) world units, and the texture's (width, height) in texels.
    """
    centres = [s.centre[::2] for s in stage.spheres] + [b.base for b in stage.boxes]
    middle = np.mean(np.array(centres, dtype=np.float64), axis=0)
    low = np.maximum(quad_corners.min(axis=0), middle - MAX_SHADOW_REGION / 2.0)
    high = np.minimum(quad_corners.max(axis=0), middle + MAX_SHADOW_REGION / 2.0)
    texel = float((high - low).max()) / SHADOW_TEXELS
    size = np.maximum(np.ceil((high - low) / texel), 1).astype(int)
    high = low + size * texel
    return (float(low[0]), float(low[1]), float(high[0]), float(high[1])), (
        int(size[0]),
        int(size[1]),
    )


def _floor_projection(region: tuple[float, float, float, float]) -> np.ndarray:
    """(4, 4) float32 clip-from-world matrix, column-major as GLSL reads it, that maps the
    floor's rectangle ``region`` onto the whole target, seen from above (x to the right, z
    up the rows): what the shadow quads are drawn with to bake them."""
    x0, z0, x1, z1 = region
    matrix = np.zeros((4, 4))
    matrix[0, 0], matrix[0, 3] = 2.0 / (x1 - x0), -(x1 + x0) / (x1 - x0)
    matrix[1, 2], matrix[1, 3] = 2.0 / (z1 - z0), -(z1 + z0) / (z1 - z0)
    matrix[3, 3] = 1.0
    return matrix.T.astype(np.float32).copy()


def _mat4(matrix: torch.Tensor) -> np.ndarray:
    """Row-major torch matrix -> the column-major float32 layout GLSL reads."""
    return matrix.T.contiguous().numpy().astype(np.float32)


def _encodes(framebuffer: moderngl.Framebuffer) -> bool:
    """Whether the shaders sRGB-encode for this target: 8-bit colour (display values), not a
    float one (linear radiance)."""
    return framebuffer.color_attachments[0].dtype == "f1"


class PreviewScene:
    """The preview renderer: soft shadows, lit objects and background (see the module).

    Args:
        ctx: an OpenGL >= 3.3 context (``context.create_headless_context`` or a window's).
        panorama: (H, W, 3) linear radiance, equirectangular, world frame of ``frames``.
        lights: the ambient + N lights that shade the objects and cast the shadows: a
            :class:`~.lighting.SceneLighting` (sizes, residual mode), or a bare ``LightSet``
            (the paper's mode, every light the sun's size).
        stage: the virtual objects; ``default_stage()`` when omitted (its floor below the
            camera).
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
        stage = stage if stage is not None else default_stage()
        if not stage.floor_height < 0:
            raise LightfitError(
                f"expected the floor below the camera (floor_height < 0), got {stage.floor_height}"
            )
        lighting = lights if isinstance(lights, SceneLighting) else SceneLighting.of_lights(lights)
        lights = lighting.lights
        self.ctx = ctx
        self.lighting = lighting
        self.lights = lights
        self.material = material
        self.stage = stage
        n_lights = check_light_count(lights)
        self._n_lights = n_lights
        radii = np.radians(lighting.angles_deg.double().numpy()) / 2.0
        directions = lights.directions.double().numpy()
        casting = (
            np.nonzero(directions[:, 1] > MIN_SHADOW_SINE)[0] if n_lights else np.zeros(0, int)
        )
        self._shadow_slots = len(casting)
        self._casting = casting
        self._resources: list = []
        self._programs: dict[tuple, moderngl.Program] = {}
        self._vertex_arrays: dict[tuple, moderngl.VertexArray] = {}

        self._cube = self._keep(self._resample_cube(panorama))
        self._environment = self._keep(self._reflection(material)) if material.reflects else None
        # Laid out back to front where the objects allow it (the camera only turns, so one
        # order serves every frame): drawn so, without depth test; else with one.
        self._draw_order = back_to_front(self.stage)
        self._object_mesh = self._buffers(*stage_mesh(self.stage, order=self._draw_order))
        # The corners of boxes round the objects: what bounds them on the view.
        self._object_bounds = np.array(
            [np.array(s.centre) + s.radius * (2.0 * np.array(c) - 1.0)
             for s in stage.spheres for c in np.ndindex(2, 2, 2)]
            + [corner for box in stage.boxes for corner in _box_corners(box, stage.floor_height)]
        ).reshape(-1, 3)  # fmt: skip

        # The shadows' geometry; the floor they darken is baked on first use (_floor_texture).
        self._shadow_region = None
        self._shadow_draws: list[tuple] = []
        if self._shadow_slots:
            spheres, boxes = shadow_quads(self.stage, directions[casting], radii[casting])
            # (vertices, flags, layout, attribute names) of the spheres' and the boxes' quads.
            self._shadow_draws = [
                draw
                for draw in (
                    (spheres, (), "2f 1f 4f 4f", ("in_corner", "in_slot", "in_light", "in_sphere")),
                    (
                        boxes,
                        ("BOX",),
                        "2f 1f 4f 3f 3f 2f",
                        ("in_corner", "in_slot", "in_light", "in_box_centre", "in_box_half",
                         "in_box_turn"),
                    ),
                )
                if len(draw[0])
            ]  # fmt: skip
        if self._shadow_draws:
            corners = np.concatenate([draw[0][:, :2] for draw in self._shadow_draws])
            self._shadow_region, self._shadow_size = floor_shadow_region(self.stage, corners)
        self._floor_rectangle = None
        if self._shadow_region is not None:
            x0, z0, x1, z1 = self._shadow_region
            corners = [(x0, z0), (x1, z0), (x1, z1), (x0, z0), (x1, z1), (x0, z1)]
            rectangle = [(x, self.stage.floor_height, z) for x, z in corners]
            self._floor_rectangle = self._buffers(np.array(rectangle, dtype=np.float32))
        self._floor: dict[bool, moderngl.Texture] = {}
        self._floor_cube: dict[bool, moderngl.TextureCube] = {}
        self._offscreen: dict[tuple, tuple[moderngl.Framebuffer, moderngl.Framebuffer]] = {}

    def _keep(self, resource):
        self._resources.append(resource)
        return resource

    def _buffers(self, vertices: np.ndarray, faces: np.ndarray | None = None) -> tuple:
        vbo = self._keep(self.ctx.buffer(np.ascontiguousarray(vertices).tobytes()))
        ibo = self._keep(self.ctx.buffer(faces.tobytes())) if faces is not None else None
        return vbo, ibo

    def _program(self, vertex: str, fragment: str, *flags: str) -> moderngl.Program:
        """The program of these sources and flags, compiled on first use."""
        key = (vertex, fragment, flags)
        if key not in self._programs:
            n_lights = self._n_lights
            self._programs[key] = self._keep(
                self.ctx.program(
                    vertex_shader=shaders.program_source(vertex, n_lights, *flags),
                    fragment_shader=shaders.program_source(fragment, n_lights, *flags),
                )
            )
        return self._programs[key]

    def _vertex_array(self, program: moderngl.Program, buffers: tuple, layout: str,
                      *names: str) -> moderngl.VertexArray:  # fmt: skip
        key = (id(program), id(buffers[0]))
        if key not in self._vertex_arrays:
            vbo, ibo = buffers
            # skip_errors: the compiler drops attributes a program does not use.
            self._vertex_arrays[key] = self._keep(
                self.ctx.vertex_array(
                    program, [(vbo, layout, *names)], ibo, index_element_size=4, skip_errors=True
                )
            )
        return self._vertex_arrays[key]

    def _full_screen(self, program: moderngl.Program) -> moderngl.VertexArray:
        """``program``'s draw of one triangle from gl_VertexID alone (no vertex buffer)."""
        key = (id(program), None)
        if key not in self._vertex_arrays:
            self._vertex_arrays[key] = self._keep(self.ctx.vertex_array(program, []))
        return self._vertex_arrays[key]

    def _objects(self, encode: bool) -> tuple[moderngl.Program, moderngl.VertexArray]:
        """The objects' program (the material's, encoding for display or not) and mesh."""
        flags = ["AMBIENT_SH"] if self.lighting.ambient_sh is not None else []
        if self.material.reflects:
            flags.append("GLOSSY" if self.material.diffuse else "METAL")
        if encode:
            flags.append("ENCODE_SRGB")
        fresh = (shaders.OBJECT_VERTEX, shaders.OBJECT_FRAGMENT, tuple(flags)) not in self._programs
        program = self._program(shaders.OBJECT_VERTEX, shaders.OBJECT_FRAGMENT, *flags)
        vertex_array = self._vertex_array(
            program, self._object_mesh, "3f 3f", "in_position", "in_normal"
        )
        if not fresh:
            return program, vertex_array
        set_light_uniforms(program, self.lights)
        if self.lighting.ambient_sh is not None:
            set_uniform(program, "ambient_sh", self.lighting.ambient_sh.float().numpy())
        set_uniform(program, "f0", float(self.material.f0))
        set_uniform(program, "reflection", 0)
        return program, vertex_array

    def _floor_map(self) -> tuple[float, float, float, float]:
        """Floor (x, z) -> the floor texture's (u, v): u = x map[0] + map[2], v = z map[1] +
        map[3]."""
        x0, z0, x1, z1 = self._shadow_region
        return (1.0 / (x1 - x0), 1.0 / (z1 - z0), -x0 / (x1 - x0), -z0 / (z1 - z0))

    def _background_cube(self, shadows: bool) -> moderngl.TextureCube:
        """The panorama's cube map with the floor's radiance under the shadows (with them or
        without: both through the same resampling, so that shadows only darken) baked in, once
        each, on first use (``shaders.FLOOR_CUBE_FRAGMENT``); the panorama's own without a
        shadow region."""
        if self._shadow_region is None:
            return self._cube
        if shadows not in self._floor_cube:
            floor = self._floor_texture(shadows)
            program = self.ctx.program(
                vertex_shader=shaders.program_source(shaders.CUBE_FACE_VERTEX),
                fragment_shader=shaders.program_source(shaders.FLOOR_CUBE_FRAGMENT),
            )
            set_uniform(program, "panorama", 0)
            set_uniform(program, "floor_radiance", 1)
            set_uniform(program, "floor_map", self._floor_map())
            set_uniform(program, "floor_height", float(self.stage.floor_height))
            self._cube.use(location=0)
            floor.use(location=1)
            cube = self._render_cube(program, CUBE_FACE_SIZE, moderngl.NEAREST)
            program.release()
            self._floor_cube[shadows] = self._keep(cube)
        return self._floor_cube[shadows]

    def _floor_texture(self, shadows: bool) -> moderngl.Texture:
        """The floor's radiance on the texels of the shadow region (:func:`floor_shadow_region`),
        with its shadows or without (the same resampling of the panorama, so that shadows only
        darken), baked once each, on first use: the lights and the objects are the scene's,
        and the camera, which only turns, plays no part.

        The shadow quads are drawn seen from above onto the region, their fragments computing
        each light's blocked fraction (``shaders.SHADOW_FRAGMENT``) into its channel of RGBA8
        targets (four lights a target, blended by MAX: overlapping shadows of one light count
        the darker), then ``shaders.floor_shadow_fragment`` multiplies the panorama's radiance
        there by what the lights leave (:func:`floor_shadow_fractions`) into a half-float
        texture, read bilinearly."""
        if shadows in self._floor:
            return self._floor[shadows]
        ctx, size = self.ctx, self._shadow_size
        slots = self._shadow_slots if shadows else 0
        n_targets = -(-slots // shaders.SHADOW_CHANNELS)
        occlusion = [
            ctx.framebuffer(color_attachments=[ctx.texture(size, 4)]) for _ in range(n_targets)
        ]
        projection = _floor_projection(self._shadow_region)
        ctx.enable_only(moderngl.BLEND)
        ctx.blend_equation = moderngl.MAX
        ctx.blend_func = moderngl.ONE, moderngl.ONE
        for j, target in enumerate(occlusion):
            target.use()
            target.clear(0.0, 0.0, 0.0, 0.0)
            for vertices, flag, layout, names in self._shadow_draws:
                # The quads come light after light: this target's are one range.
                (indices,) = np.nonzero(vertices[:, 2].astype(int) // shaders.SHADOW_CHANNELS == j)
                if not len(indices):
                    continue
                program = self._program(shaders.SHADOW_VERTEX, shaders.SHADOW_FRAGMENT, *flag)
                set_uniform(program, "floor_height", float(self.stage.floor_height))
                set_uniform(program, "view_projection", projection)
                buffer = ctx.buffer(np.ascontiguousarray(vertices).tobytes())
                vertex_array = ctx.vertex_array(
                    program, [(buffer, layout, *names)], skip_errors=True
                )
                vertex_array.render(
                    moderngl.TRIANGLES, vertices=len(indices), first=int(indices[0])
                )
                vertex_array.release()
                buffer.release()
        ctx.blend_equation = moderngl.FUNC_ADD
        ctx.enable_only(moderngl.NOTHING)

        floor = self._keep(ctx.texture(size, 4, dtype="f2"))
        floor.filter = (moderngl.LINEAR, moderngl.LINEAR)
        floor.repeat_x = floor.repeat_y = False
        program = ctx.program(
            vertex_shader=shaders.program_source(shaders.FULLSCREEN_VERTEX),
            fragment_shader=shaders.program_source(shaders.floor_shadow_fragment(slots)),
        )
        fractions = floor_shadow_fractions(self.lights, self.lighting.ambient_sh)
        set_uniform(program, "floor_fraction", fractions[self._casting].numpy())
        x0, z0, x1, z1 = self._shadow_region
        texel = ((x1 - x0) / size[0], (z1 - z0) / size[1])
        set_uniform(program, "texel_to_floor", (*texel, x0, z0))
        set_uniform(program, "floor_height", float(self.stage.floor_height))
        set_uniform(program, "panorama", 0)
        self._cube.use(location=0)
        for j, target in enumerate(occlusion):
            set_uniform(program, f"occlusion{j}", 1 + j)
            target.color_attachments[0].use(location=1 + j)
        combine = ctx.framebuffer(color_attachments=[floor])
        combine.use()
        vertex_array = ctx.vertex_array(program, [])
        vertex_array.render(moderngl.TRIANGLES, vertices=3)
        for resource in (vertex_array, program, combine):
            resource.release()
        for target in occlusion:
            _release_framebuffer(target)
        self._floor[shadows] = floor
        return floor

    def _reflection(self, material: Material) -> moderngl.TextureCube:
        """What glossy and metal objects reflect, baked into a cube map of
        :data:`REFLECTION_FACE_SIZE` (``shaders.REFLECTION_FRAGMENT``, bilinear lookups): the
        environment prefiltered by the material's lobe, the residual (residual mode) or the
        uniform ``ka A`` (the paper's mode, where the lights stand for the rest), and the
        lights' highlights."""
        residual = self.lighting.residual
        if residual is None:
            ambient = (self.lights.ka * self.lights.ambient).float().clamp(0.0, HALF_MAX)
            pixels = ambient.view(1, 1, 3).expand(1, 2, 3).contiguous()
        else:
            pixels = prefilter_environment(residual, material.roughness).clamp(0.0, HALF_MAX)
        height, width, _ = pixels.shape
        data = pixels.numpy().astype(np.float16).tobytes()
        environment = self.ctx.texture((width, height), 3, data, dtype="f2")
        environment.filter = (moderngl.LINEAR, moderngl.LINEAR)
        environment.repeat_x, environment.repeat_y = True, False
        program = self.ctx.program(
            vertex_shader=shaders.program_source(shaders.CUBE_FACE_VERTEX, self._n_lights),
            fragment_shader=shaders.program_source(shaders.REFLECTION_FRAGMENT, self._n_lights),
        )
        set_light_uniforms(program, self.lights)
        radii = np.radians(self.lighting.angles_deg.double().numpy()) / 2.0
        set_uniform(program, "light_radius", radii.astype(np.float32))
        set_uniform(program, "roughness", float(material.roughness))
        set_uniform(program, "environment", 0)
        environment.use(location=0)
        cube = self._render_cube(program, REFLECTION_FACE_SIZE, moderngl.LINEAR)
        program.release()
        environment.release()
        return cube

    def _resample_cube(self, panorama: torch.Tensor) -> moderngl.TextureCube:
        """The panorama resampled into a cube map of :data:`CUBE_FACE_SIZE` (nearest
        lookups), on the GPU (``shaders.CUBE_FACE_FRAGMENT``)."""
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
        equirect.use(location=0)
        cube = self._render_cube(program, CUBE_FACE_SIZE, moderngl.NEAREST)
        program.release()
        equirect.release()
        return cube

    def _render_cube(self, program: moderngl.Program, side: int, filtering: int):
        """A half-float cube map of ``side`` texels a face, each face drawn by ``program``
        (vertex shader ``shaders.CUBE_FACE_VERTEX``, its textures bound) into a texture and
        copied into the cube map."""
        ctx = self.ctx
        vertices, faces = (ctx.buffer(array.tobytes()) for array in _cube_face_quads())
        quad = ctx.vertex_array(
            program,
            [(vertices, "3f 2f", "in_direction", "in_texcoord")],
            faces,
            index_element_size=4,
        )
        cube = ctx.texture_cube((side, side), 4, dtype="f2")
        cube.filter = (filtering, filtering)
        face_texture = ctx.texture((side, side), 4, dtype="f2")
        target = ctx.framebuffer(color_attachments=[face_texture])
        ctx.enable_only(moderngl.NOTHING)
        target.use()
        for face in range(len(_CUBE_FACES)):
            quad.render(vertices=6, first=6 * face)
            cube.write(face, face_texture.read())
        for resource in (target, face_texture, quad, vertices, faces):
            resource.release()
        return cube

    def render(
        self,
        framebuffer: moderngl.Framebuffer,
        camera: Camera,
        exposure_ev: float = 0.0,
        shadows: bool = True,
    ) -> None:
        """Draw one frame into ``framebuffer``'s viewport (from (0, 0); a depth buffer needed;
        multisampled or not).

        The shaders write radiance * 2**``exposure_ev``, sRGB-encoded for a target of 8-bit
        colour (display values: an sRGB one, :func:`srgb_target`, decodes them for a linear
        resolve) and linear for a float target. The floor under the shadows is drawn from its
        baked texture, with or without them (:meth:`_floor_texture`, made on the first frame
        of each and kept), or where the view's pixels are about as large as the background
        cube's texels (:data:`FLOOR_CUBE_MIN_PIXEL`, the default view) from that cube with
        the floor texture baked in (:meth:`_background_cube`).
        """
        ctx = self.ctx
        x0, y0, width, height = framebuffer.viewport
        if (x0, y0) != (0, 0):
            raise ValueError(f"expected a viewport starting at (0, 0), got {framebuffer.viewport}")
        clip_from_world = camera.view_projection(width / height)
        view_projection = _mat4(clip_from_world)
        exposure_scale = float(2.0**exposure_ev)
        encode = _encodes(framebuffer)
        # The floor's shadows from the background's cube map where its texels are about the
        # view's pixels, else drawn from the floor's texture over the panorama's cube map.
        pixel = 2.0 * math.tan(math.radians(camera.fov_deg) / 2.0) / height
        floor_in_cube = pixel >= FLOOR_CUBE_MIN_PIXEL * 2.0 / CUBE_FACE_SIZE
        draw_floor = self._shadow_region is not None and not floor_in_cube
        # (Made before the framebuffer is bound: the first frame bakes them.)
        cube = self._background_cube(shadows) if floor_in_cube else self._cube
        floor = self._floor_texture(shadows) if draw_floor else None

        # The background first, one full-screen triangle without depth test (llvmpipe's fast
        # path); then, in fine views, the floor under the shadows; then the objects over it,
        # back to front (or with depth test, the depth buffer cleared only where they can be).
        framebuffer.use()
        ctx.disable_direct(GL_FRAMEBUFFER_SRGB)
        ctx.enable_only(moderngl.NOTHING)
        cube.use(location=0)
        flags = ("ENCODE_SRGB",) if encode else ()
        program = self._program(shaders.BACKGROUND_VERTEX, shaders.BACKGROUND_FRAGMENT, *flags)
        forward, right, up = camera.ray_axes(width / height)
        for name, axis in (("ray_forward", forward), ("ray_right", right), ("ray_up", up)):
            set_uniform(program, name, tuple(float(x) for x in axis))
        set_uniform(program, "panorama", 0)
        set_uniform(program, "exposure_scale", exposure_scale)
        self._full_screen(program).render(moderngl.TRIANGLES, vertices=3)
        if draw_floor:
            program = self._program(shaders.FLOOR_VERTEX, shaders.FLOOR_FRAGMENT, *flags)
            set_uniform(program, "floor_radiance", 1)
            set_uniform(program, "floor_map", self._floor_map())
            set_uniform(program, "view_projection", view_projection)
            set_uniform(program, "exposure_scale", exposure_scale)
            floor.use(location=1)
            self._vertex_array(program, self._floor_rectangle, "3f", "in_position").render()

        extent = self._object_extent(clip_from_world, width, height)
        if extent is None:
            return
        if self._draw_order is not None:
            ctx.enable_only(moderngl.CULL_FACE)
        else:
            framebuffer.color_mask = (False, False, False, False)
            framebuffer.clear(depth=1.0, viewport=extent)
            framebuffer.color_mask = (True, True, True, True)
            framebuffer.use()  # moderngl applies the mask when the framebuffer is bound
            ctx.enable_only(moderngl.DEPTH_TEST | moderngl.CULL_FACE)
            ctx.depth_func = "<"
        if self._environment is not None:
            ctx.enable_direct(GL_TEXTURE_CUBE_MAP_SEAMLESS)  # bilinear across the faces' edges
            self._environment.use(location=0)
        program, objects = self._objects(encode)
        set_uniform(program, "view_projection", view_projection)
        set_uniform(program, "exposure_scale", exposure_scale)
        objects.render()
        ctx.enable_only(moderngl.NOTHING)
        ctx.disable_direct(GL_TEXTURE_CUBE_MAP_SEAMLESS)

    def _object_extent(self, clip_from_world: torch.Tensor, width: int,
                       height: int) -> tuple[int, int, int, int] | None:  # fmt: skip
        """The pixels (x, y, w, h) the objects can cover (the bounds of their boxes' corners
        on the view, a pixel wider), the whole view where some are behind the camera, None
        where none is in view."""
        if len(self._object_bounds) == 0:
            return None
        points = np.concatenate((self._object_bounds, np.ones((len(self._object_bounds), 1))), 1)
        clip = points @ clip_from_world.numpy().T
        if (clip[:, 3] <= NEAR_PLANE).any():
            return (0, 0, width, height)
        ndc = clip[:, :2] / clip[:, 3:]
        low = np.floor((ndc.min(axis=0) + 1.0) / 2.0 * (width, height)) - 1
        high = np.ceil((ndc.max(axis=0) + 1.0) / 2.0 * (width, height)) + 1
        low, high = np.maximum(low, 0), np.minimum(high, (width, height))
        if (high <= low).any():
            return None
        return (int(low[0]), int(low[1]), int(high[0] - low[0]), int(high[1] - low[1]))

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
    ) -> np.ndarray:
        """Render offscreen and read back: (height, width, 3) uint8 sRGB, top row first."""
        samples = min(samples, self.ctx.max_samples) if samples > 1 else 0
        target, resolved = self._target(width, height, False, samples)
        self.render(target, camera, exposure_ev, shadows)
        if resolved is not target:
            resolve(self.ctx, resolved, target)
        return read_pixels(resolved, 4, "f1")[..., :3]

    def render_radiance(
        self, width: int, height: int, camera: Camera, shadows: bool = True
    ) -> torch.Tensor:
        """Render linear radiance offscreen (no exposure, no display transform, no
        multisampling): (height, width, 3) float32, top row first."""
        target, _ = self._target(width, height, True, 0)
        self.render(target, camera, shadows=shadows)
        return torch.from_numpy(read_pixels(target, 4, "f4")[..., :3].copy())

    def release(self) -> None:
        """Free the GL objects this scene made (the context stays)."""
        for target, resolved in self._offscreen.values():
            _release_framebuffer(target)
            if resolved is not target:
                _release_framebuffer(resolved)
        self._offscreen.clear()
        for resource in reversed(self._resources):
            resource.release()
        self._resources.clear()
        self._programs.clear()
        self._vertex_arrays.clear()
        self._floor.clear()
        self._floor_cube.clear()


def resolve(ctx: moderngl.Context, resolved: moderngl.Framebuffer,
            multisampled: moderngl.Framebuffer) -> None:  # fmt: skip
    """Average a multisampled sRGB target's samples into ``resolved`` in linear space (GL
    decodes, averages and encodes again with GL_FRAMEBUFFER_SRGB on)."""
    ctx.enable_direct(GL_FRAMEBUFFER_SRGB)
    ctx.copy_framebuffer(resolved, multisampled)
    ctx.disable_direct(GL_FRAMEBUFFER_SRGB)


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
