"""``lightfit view``: the preview scene in a window, in real time, with the same renderer.

The window comes from glfw (the optional ``view`` extra: ``pip install glfw``), asked for an
OpenGL 3.3 core context; moderngl then drives that context and :class:`.scene.PreviewScene`
renders each frame into a multisampled sRGB offscreen target (the samples of ``preview``'s
PNGs), resolved and copied to the window as it is.

Controls: drag with the left mouse button to look around, scroll to zoom, ``+``/``-`` or
up/down to change the exposure by 1/4 EV, ``S`` to toggle the shadows, ``R`` to reset the
view, ``Esc`` or ``Q`` to quit.
"""

from __future__ import annotations

import os
import time
from dataclasses import replace

import moderngl
import torch

from lightfit_torch.errors import LightfitError
from lightfit_torch.records import LightSet
from lightfit_torch.render.context import MIN_GL_VERSION, check_gl_version
from lightfit_torch.render.lighting import SceneLighting
from lightfit_torch.render.scene import (
    PREVIEW_SAMPLES,
    Camera,
    PreviewScene,
    default_stage,
    resolve,
    srgb_target,
)

__all__ = ["check_display", "run_viewer"]

DEGREES_PER_PIXEL = 0.2
EXPOSURE_STEP = 0.25
ZOOM_STEP = 0.9
FOV_RANGE = (10.0, 150.0)


def check_display() -> None:
    """Raise a one-line LightfitError when there is no display to open a window on."""
    if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        raise LightfitError(
            "no display to open a window on (neither DISPLAY nor WAYLAND_DISPLAY is set); "
            "use `lightfit preview` to render to a PNG instead"
        )


def _glfw():
    try:
        import glfw
    except ImportError:
        raise LightfitError(
            "`lightfit view` needs glfw: pip install glfw (or lightfit-torch[view])"
        ) from None
    return glfw


def run_viewer(
    panorama: torch.Tensor,
    lights: SceneLighting | LightSet,
    size: tuple[int, int],
    camera: Camera,
    exposure_ev: float,
    material: str = "matte",
    shadows: bool = True,
) -> None:
    """Open the window and run until it is closed.

    Args:
        panorama: (H, W, 3) linear radiance, equirectangular.
        lights: ambient + N lights shading the objects and casting the shadows (with their
            sizes and residual environment, ``lighting.SceneLighting``).
        material: the objects' material (``scene.MATERIALS``).
        size: (width, height) of the window in screen units.
        camera: the first view; the objects stand in front of its yaw.
        exposure_ev: the first exposure.

    Raises:
        LightfitError: no display, no glfw, or no window with OpenGL 3.3 could be opened.
    """
    check_display()
    glfw = _glfw()
    if not glfw.init():
        description = (glfw.get_error() or (None, b""))[1] or b"unknown reason"
        raise LightfitError(f"cannot open a window: {description.decode(errors='replace')}")
    try:
        glfw.window_hint(glfw.CONTEXT_VERSION_MAJOR, MIN_GL_VERSION // 100)
        glfw.window_hint(glfw.CONTEXT_VERSION_MINOR, MIN_GL_VERSION % 100 // 10)
        glfw.window_hint(glfw.OPENGL_PROFILE, glfw.OPENGL_CORE_PROFILE)
        glfw.window_hint(glfw.OPENGL_FORWARD_COMPAT, True)
        window = glfw.create_window(size[0], size[1], "lightfit view", None, None)
        if not window:
            description = (glfw.get_error() or (None, b""))[1] or b"unknown reason"
            raise LightfitError(
                f"cannot open a window with OpenGL 3.3: {description.decode(errors='replace')}"
            )
        glfw.make_context_current(window)
        glfw.swap_interval(0)
        ctx = moderngl.create_context(require=MIN_GL_VERSION)
        check_gl_version(ctx)
        scene = PreviewScene(ctx, panorama, lights, default_stage(camera.yaw_deg), material)
        _Viewer(glfw, window, ctx, scene, camera, exposure_ev, shadows).run()
    finally:
        glfw.terminate()


class _Viewer:
    """The event loop: input changes the camera, exposure and shadows; every frame renders."""

    def __init__(self, glfw, window, ctx, scene, camera, exposure_ev, shadows) -> None:
        self.glfw, self.window, self.ctx, self.scene = glfw, window, ctx, scene
        self.start = (camera, exposure_ev, shadows)
        self.camera, self.exposure_ev, self.shadows = self.start
        self.drag_from: tuple[float, float] | None = None
        self.target = self.resolved = None
        glfw.set_mouse_button_callback(window, self.on_mouse_button)
        glfw.set_cursor_pos_callback(window, self.on_cursor)
        glfw.set_scroll_callback(window, self.on_scroll)
        glfw.set_key_callback(window, self.on_key)

    def on_mouse_button(self, window, button, action, mods) -> None:
        if button == self.glfw.MOUSE_BUTTON_LEFT:
            self.drag_from = self.glfw.get_cursor_pos(window) if action == self.glfw.PRESS else None

    def on_cursor(self, window, x, y) -> None:
        if self.drag_from is None:
            return
        dx, dy = x - self.drag_from[0], y - self.drag_from[1]
        self.drag_from = (x, y)
        # Dragging moves the scene with the pointer, as when grabbing it.
        pitch = min(90.0, max(-90.0, self.camera.pitch_deg + dy * DEGREES_PER_PIXEL))
        self.camera = replace(
            self.camera, yaw_deg=self.camera.yaw_deg - dx * DEGREES_PER_PIXEL, pitch_deg=pitch
        )

    def on_scroll(self, window, dx, dy) -> None:
        fov = self.camera.fov_deg * ZOOM_STEP**dy
        self.camera = replace(self.camera, fov_deg=min(FOV_RANGE[1], max(FOV_RANGE[0], fov)))

    def on_key(self, window, key, scancode, action, mods) -> None:
        glfw = self.glfw
        if action not in (glfw.PRESS, glfw.REPEAT):
            return
        if key in (glfw.KEY_ESCAPE, glfw.KEY_Q):
            glfw.set_window_should_close(window, True)
        elif key in (glfw.KEY_EQUAL, glfw.KEY_KP_ADD, glfw.KEY_UP):
            self.exposure_ev += EXPOSURE_STEP
        elif key in (glfw.KEY_MINUS, glfw.KEY_KP_SUBTRACT, glfw.KEY_DOWN):
            self.exposure_ev -= EXPOSURE_STEP
        elif key == glfw.KEY_S:
            self.shadows = not self.shadows
        elif key == glfw.KEY_R:
            self.camera, self.exposure_ev, self.shadows = self.start

    def frame(self) -> None:
        width, height = self.glfw.get_framebuffer_size(self.window)
        if width == 0 or height == 0:  # minimised
            return
        if self.target is None or self.target.size != (width, height):
            samples = min(PREVIEW_SAMPLES, self.ctx.max_samples)
            self.target = srgb_target(self.ctx, width, height, samples)
            self.resolved = srgb_target(self.ctx, width, height)
        self.scene.render(self.target, self.camera, self.exposure_ev, self.shadows)
        # Average the samples in linear space, then copy the sRGB-encoded values as they are
        # (no conversion with GL_FRAMEBUFFER_SRGB off).
        resolve(self.ctx, self.resolved, self.target)
        self.ctx.copy_framebuffer(self.ctx.screen, self.resolved)

    def title(self, fps: float) -> str:
        shadows = "on" if self.shadows else "off"
        return (
            f"lightfit view  {fps:.0f} fps  exposure {self.exposure_ev:+.2f} EV  shadows {shadows}"
        )

    def run(self) -> None:
        glfw = self.glfw
        frames, since = 0, time.perf_counter()
        while not glfw.window_should_close(self.window):
            glfw.poll_events()
            self.frame()
            glfw.swap_buffers(self.window)
            frames += 1
            elapsed = time.perf_counter() - since
            if elapsed >= 0.5:
                glfw.set_window_title(self.window, self.title(frames / elapsed))
                frames, since = 0, time.perf_counter()
