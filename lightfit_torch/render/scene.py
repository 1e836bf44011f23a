"""The real-time preview of step 3: virtual objects lit by the fitted lights inside the real scene.

One :class:`PreviewScene` serves ``lightfit preview`` (headless, to a PNG), ``lightfit view``
(a window) and ``bench/render_fps.py``. A frame is three passes:

1. shadow overlays (skipped when off): the objects are projected onto the floor plane along
   each light above the horizon, one instance per light, into a shadow target cleared to
   white; each takes the light's share of the floor's radiance (:func:`floor_shadow_fractions`,
   from :func:`lightfit_torch.model.shade` at the floor normal) away from the pixels it covers,
   each light once per pixel (see ``shaders.SHADOW_VERTEX``). What is left is the ratio
   ``(ka A + unblocked lights) / (ka A + all lights)``, per channel: a point in the shadow of
   several lights loses all of them; a weak light casts a faint shadow and a dominant one a
   dark shadow.
2. background: the panorama, unlit, on the inside of a cube around the camera (its faces
   resampled once from the panorama through the GLSL mirror of :func:`frames.direction_to_uv`);
   where the view ray meets the floor its radiance is multiplied by that ratio.
3. objects: white Lambertian spheres and a box standing on the floor, shaded by the GLSL mirror
   of ``shade`` at their vertices (plus an optional per-pixel specular highlight), with depth
   test, over the background.

Passes 2 and 3 multiply by the exposure 2**EV; an sRGB target (:func:`srgb_target`) then clamps
and encodes for display, a float target keeps linear radiance (for tests).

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
from lightfit_torch.frames import azimuth_elevation_to_direction, icosphere
from lightfit_torch.model import shade
from lightfit_torch.records import LightSet
from lightfit_torch.render import shaders
from lightfit_torch.render.gl import check_light_count, read_pixels, set_light_uniforms, set_uniform

__all__ = [
    "Box",
    "Camera",
    "PreviewScene",
    "Sphere",
    "Stage",
    "default_stage",
    "floor_shadow_fractions",
    "srgb_target",
    "stage_mesh",
]

FLOOR_NORMAL = (0.0, 1.0, 0.0)
# Pitch is kept this far from straight up or down, where the camera's "right" is undefined.
MAX_PITCH_DEG = 89.5
NEAR_PLANE = 0.05
FAR_PLANE = 1000.0
# Icosphere subdivisions of the spheres: 1280 faces each for shading, smooth at preview
# sizes; 320 for casting shadows (their outline stays within about 1% of the true one), since
# llvmpipe's time goes into the triangles, once per light.
SPHERE_SUBDIVISIONS = 3
SHADOW_SPHERE_SUBDIVISIONS = 2
# GL enums moderngl does not name.
GL_FRAMEBUFFER_SRGB = 0x8DB9
GL_SRGB8_ALPHA8 = 0x8C43
# Multisampling of the PNG previews (edges of the objects).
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


def floor_shadow_fractions(lights: LightSet) -> torch.Tensor:
    """Each light's share of the floor's radiance, per channel, from :func:`model.shade`.

    A floor point blocked from the lights in a set K keeps
    ``1 - sum_{k in K} fraction_k = (ka A + sum_{k not in K} L_k) / (ka A + sum_k L_k)``
    of its radiance, with L_k the radiance light k alone gives the floor normal +Y: a dominant
    light takes most of the floor's light away (a dark shadow), a weak one little (a faint one).

    Returns:
        (N, 3) fractions in [0, 1]; 0 in a channel where the floor gets no light at all.
    """
    normal = torch.tensor([FLOOR_NORMAL], dtype=torch.float32)
    directions, radiance = lights.directions.float(), lights.radiance.float()
    total = shade(normal, lights.ambient.float(), directions, radiance, lights.ka)[0]
    per_light = shade(
        normal,
        torch.zeros_like(radiance),
        directions.unsqueeze(1),
        radiance.unsqueeze(1),
        lights.ka,
    )[:, 0]
    return torch.where(total > 0, per_light / total.clamp_min(1e-30), torch.zeros_like(per_light))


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
    """The preview renderer: projected shadows, lit objects and background (see the module).

    Args:
        ctx: an OpenGL >= 3.3 context (``context.create_headless_context`` or a window's).
        panorama: (H, W, 3) linear radiance, equirectangular, world frame of ``frames``.
        lights: the ambient + N lights that shade the objects and cast the shadows.
        stage: the virtual objects; ``default_stage()`` when omitted.
        specular: strength of a Blinn-Phong highlight added to the objects (0: Lambertian only).
    """

    def __init__(
        self,
        ctx: moderngl.Context,
        panorama: torch.Tensor,
        lights: LightSet,
        stage: Stage | None = None,
        specular: float = 0.0,
    ) -> None:
        if panorama.ndim != 3 or panorama.shape[-1] != 3:
            raise LightfitError(
                f"expected a panorama of shape (H, W, 3), got {tuple(panorama.shape)}"
            )
        self.ctx = ctx
        self.lights = lights
        self.stage = stage if stage is not None else default_stage()
        n_lights = check_light_count(lights)
        self._n_lights = n_lights
        self._casts_shadows = bool((lights.directions[:, 1] > 0).any())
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

        def mesh(
            prog: moderngl.Program,
            vertices: np.ndarray,
            faces: np.ndarray,
            layout: str,
            *names: str,
        ):
            buffers = keep(ctx.buffer(vertices.tobytes())), keep(ctx.buffer(faces.tobytes()))
            content = [(buffers[0], layout, *names)]
            # skip_errors: with no light at all, the compiler drops the unused normals.
            return keep(
                ctx.vertex_array(prog, content, buffers[1], index_element_size=4, skip_errors=True)
            )

        cube = _background_cube()
        self._faces = [keep(face) for face in self._resample_faces(panorama, cube)]
        # With and without the shadow lookup: llvmpipe would pay for it even when skipped.
        self._backgrounds = {}
        for with_shadows in (False, True):
            flags = ("SHADOWS",) if with_shadows else ()
            background = program(shaders.BACKGROUND_VERTEX, shaders.BACKGROUND_FRAGMENT, *flags)
            set_uniform(background, "panorama", 0)
            set_uniform(background, "shadow_ratio", 1)
            vao = mesh(background, *cube, "3f 2f", "in_direction", "in_texcoord")
            self._backgrounds[with_shadows] = (background, vao)

        highlight = ("SPECULAR",) if specular > 0 else ()
        self._objects = program(shaders.OBJECT_VERTEX, shaders.OBJECT_FRAGMENT, *highlight)
        set_light_uniforms(self._objects, lights)
        set_uniform(self._objects, "specular", float(specular))
        self._object_vao = mesh(
            self._objects, *stage_mesh(self.stage), "3f 3f", "in_position", "in_normal"
        )

        self._shadows = program(shaders.SHADOW_VERTEX, shaders.SHADOW_FRAGMENT)
        set_light_uniforms(self._shadows, lights)
        set_uniform(self._shadows, "floor_height", float(self.stage.floor_height))
        set_uniform(self._shadows, "floor_fraction", floor_shadow_fractions(lights).numpy())
        self._shadow_vao = mesh(
            self._shadows,
            *stage_mesh(self.stage, SHADOW_SPHERE_SUBDIVISIONS),
            "3f 12x",
            "in_position",
        )

        # Targets made on first use for each size: the overlays', render_image's and
        # render_radiance's.
        self._overlays: moderngl.Framebuffer | None = None
        self._offscreen: dict[tuple, tuple[moderngl.Framebuffer, moderngl.Framebuffer]] = {}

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
    ) -> None:
        """Draw one frame into ``framebuffer``'s viewport (from (0, 0); a depth buffer needed).

        The shaders write radiance * 2**``exposure_ev``: give an sRGB target
        (:func:`srgb_target`) for display, a float one for linear radiance.
        """
        ctx = self.ctx
        x0, y0, width, height = framebuffer.viewport
        if (x0, y0) != (0, 0):
            raise ValueError(f"expected a viewport starting at (0, 0), got {framebuffer.viewport}")
        view_projection = _mat4(camera.view_projection(width / height))
        exposure_scale = float(2.0**exposure_ev)
        draw_shadows = shadows and self._casts_shadows
        if draw_shadows:
            overlays = self._shadow_target(width, height)
            overlays.use()
            overlays.clear(1.0, 1.0, 1.0, 1.0, depth=1.0)
            ctx.enable_only(moderngl.BLEND | moderngl.DEPTH_TEST | moderngl.CULL_FACE)
            ctx.blend_equation = moderngl.FUNC_REVERSE_SUBTRACT
            ctx.blend_func = moderngl.ONE, moderngl.ONE
            ctx.depth_func = "<"
            set_uniform(self._shadows, "view_projection", view_projection)
            self._shadow_vao.render(instances=self._n_lights)
            ctx.blend_equation = moderngl.FUNC_ADD
            overlays.color_attachments[0].use(location=1)

        # The background first, without depth test (llvmpipe's fast path for an sRGB target),
        # then the objects over it with depth test: they cover a small part of the view.
        framebuffer.use()
        framebuffer.clear(depth=1.0)
        ctx.enable_direct(GL_FRAMEBUFFER_SRGB)
        ctx.enable_only(moderngl.NOTHING)
        background, background_vao = self._backgrounds[draw_shadows]
        set_uniform(background, "view_projection", view_projection)
        set_uniform(background, "exposure_scale", exposure_scale)
        for face, texture in enumerate(self._faces):
            texture.use(location=0)
            background_vao.render(vertices=6, first=6 * face)

        ctx.enable_only(moderngl.DEPTH_TEST | moderngl.CULL_FACE)
        ctx.depth_func = "<"
        set_uniform(self._objects, "view_projection", view_projection)
        set_uniform(self._objects, "exposure_scale", exposure_scale)
        self._object_vao.render()
        ctx.enable_only(moderngl.NOTHING)
        ctx.disable_direct(GL_FRAMEBUFFER_SRGB)

    def _shadow_target(self, width: int, height: int) -> moderngl.Framebuffer:
        """The overlays' target for a view of width x height, SHADOW_SCALE times smaller."""
        scale = shaders.SHADOW_SCALE
        size = (-(-width // scale), -(-height // scale))
        if self._overlays is None or self._overlays.size != size:
            _release_framebuffer(self._overlays)
            ratio = self.ctx.texture(size, 4)
            ratio.filter = (moderngl.NEAREST, moderngl.NEAREST)
            depth = self.ctx.depth_renderbuffer(size)
            self._overlays = self.ctx.framebuffer(color_attachments=[ratio], depth_attachment=depth)
        return self._overlays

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
            self.ctx.enable_direct(GL_FRAMEBUFFER_SRGB)  # average the samples in linear space
            self.ctx.copy_framebuffer(resolved, target)
            self.ctx.disable_direct(GL_FRAMEBUFFER_SRGB)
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
        _release_framebuffer(self._overlays)
        self._overlays = None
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
