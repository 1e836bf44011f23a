"""OpenGL contexts for the renderer: headless through EGL, with one-line errors when that fails.

Every renderer in this package takes a ``moderngl.Context``; this module makes the headless one
(Mesa llvmpipe on a machine without a GPU, the GPU's own EGL driver elsewhere). The interactive
viewer makes its own, current in its window, and passes it in the same way.
"""

from __future__ import annotations

import moderngl

from lightfit_torch.errors import LightfitError

__all__ = ["MIN_GL_VERSION", "check_gl_version", "create_headless_context", "renderer_name"]

# The shaders are GLSL 3.30 core: OpenGL 3.3 is the least the renderer can run on.
MIN_GL_VERSION = 330

_EGL_HELP = (
    "install Mesa's EGL and OpenGL drivers (Debian/Ubuntu: apt-get install libegl1 "
    "libegl-mesa0 libgl1-mesa-dri) or your GPU vendor's EGL driver"
)


def create_headless_context() -> moderngl.Context:
    """A standalone OpenGL >= 3.3 core context without a window, through EGL.

    Raises:
        LightfitError: EGL is missing or offers no OpenGL 3.3 context; the message names what is
            missing and which packages provide it.
    """
    try:
        ctx = moderngl.create_standalone_context(backend="egl", require=MIN_GL_VERSION)
    except Exception as error:  # glcontext raises bare Exception for every EGL failure
        reason = " ".join(str(error).split()) or type(error).__name__
        raise LightfitError(
            f"cannot create a headless OpenGL {_version_text(MIN_GL_VERSION)} context through "
            f"EGL ({reason}); {_EGL_HELP}"
        ) from None
    check_gl_version(ctx)
    return ctx


def check_gl_version(ctx: moderngl.Context) -> None:
    """Raise a one-line LightfitError (and release ``ctx``) unless it offers OpenGL >= 3.3."""
    if ctx.version_code < MIN_GL_VERSION:
        found = f"{_version_text(ctx.version_code)} ({renderer_name(ctx)})"
        ctx.release()
        raise LightfitError(
            f"the renderer needs OpenGL {_version_text(MIN_GL_VERSION)}, the driver offers "
            f"only {found}; {_EGL_HELP}"
        )


def renderer_name(ctx: moderngl.Context) -> str:
    """The renderer OpenGL reports, e.g. ``"llvmpipe (LLVM 15.0.6, 256 bits)"``."""
    return str(ctx.info.get("GL_RENDERER", "unknown renderer"))


def _version_text(code: int) -> str:
    return f"{code // 100}.{code % 100 // 10}"
