"""GLSL 3.30 sources of the renderer, as string constants.

``SHADE`` is the shading equation of :func:`lightfit_torch.model.shade` written again in GLSL,
line by line with the same constants (k_d = 1, white albedo, ambient scaled by ka); the parity
test (``tests/test_render.py``) renders it through :mod:`.probe` and compares it with the torch
function. ``DIRECTION_TO_UV`` mirrors :func:`lightfit_torch.frames.direction_to_uv` and
``DISPLAY`` :func:`lightfit_torch.render.display.to_display`. The rest is plumbing: a
full-screen triangle, a pinhole camera, a cube around it, projected shadows.

Sources are completed by :func:`program_source`, which fixes the number of lights at compile
time: llvmpipe runs an unrolled loop several times faster than one bounded by a uniform.
"""

from __future__ import annotations

__all__ = [
    "BACKGROUND_FRAGMENT",
    "BACKGROUND_VERTEX",
    "CUBE_FACE_FRAGMENT",
    "CUBE_FACE_VERTEX",
    "FULLSCREEN_VERTEX",
    "OBJECT_FRAGMENT",
    "OBJECT_VERTEX",
    "PROBE_FRAGMENT",
    "SHADOW_FRAGMENT",
    "SHADOW_SCALE",
    "SHADOW_VERTEX",
    "program_source",
]


# The shadow target is this many times smaller than the view on each side: the overlays,
# whose cost is their fragments (long shadows of many lights overlap), cost a quarter, and
# the umbra's edges step by two pixels. It is RGBA8: llvmpipe's fast path, ratios to 1/255.
SHADOW_SCALE = 2


def program_source(source: str, n_lights: int = 0, *flags: str) -> str:
    """``source`` as GLSL 3.30 with ``N_LIGHTS`` defined (light uniform arrays hold
    ``LIGHT_SLOTS`` = max(N, 1) entries: GLSL has no empty arrays) and each of ``flags``
    (``"SPECULAR"``, ``"SHADOWS"``) defined."""
    defines = [
        f"#define N_LIGHTS {n_lights}",
        f"#define LIGHT_SLOTS {max(n_lights, 1)}",
        f"#define SHADOW_SCALE {SHADOW_SCALE}",
    ]
    defines += [f"#define {flag}" for flag in flags]
    return "\n".join(["#version 330", *defines, source])


FULLSCREEN_VERTEX = """
// One triangle covering the viewport, from gl_VertexID alone (no vertex buffer).
void main() {
    vec2 corner = vec2((gl_VertexID << 1) & 2, gl_VertexID & 2);
    gl_Position = vec4(corner * 2.0 - 1.0, 0.0, 1.0);
}
"""

# Mirrors lightfit_torch.model.shade:  M = ka * A + sum_k S_k * max(0, n . d_k).
SHADE = """
uniform float ka;
uniform vec3 ambient;
uniform vec3 light_directions[LIGHT_SLOTS];
uniform vec3 light_radiance[LIGHT_SLOTS];

vec3 shade(vec3 normal) {
    vec3 radiance = ka * ambient;
    for (int k = 0; k < N_LIGHTS; ++k) {
        radiance += max(dot(normal, light_directions[k]), 0.0) * light_radiance[k];
    }
    return radiance;
}
"""

# The display transform of lightfit_torch.render.display.to_display: the shaders multiply by
# the exposure 2^EV, the target clamps and sRGB-encodes (an SRGB8_ALPHA8 attachment with
# GL_FRAMEBUFFER_SRGB on: llvmpipe encodes there far faster than a pow per pixel). Linear
# renders use exposure_scale = 1 and a float target.
DISPLAY = """
uniform float exposure_scale;

vec4 to_display(vec3 radiance) {
    return vec4(radiance * exposure_scale, 1.0);
}
"""

# Mirrors lightfit_torch.frames.direction_to_uv.
DIRECTION_TO_UV = """
const float PI = 3.14159265358979;

vec2 direction_to_uv(vec3 direction) {
    vec3 d = normalize(direction);
    float phi = atan(d.x, -d.z);
    float theta = acos(clamp(d.y, -1.0, 1.0));
    return vec2(fract(phi / (2.0 * PI) + 0.5), theta / PI);
}
"""

# Once per scene: one face of the cube the background is drawn on, resampled from the
# equirectangular panorama (bilinear, wrapping round in azimuth). The face's quad fills the
# target; its corners carry their directions, interpolated across the (planar) face.
CUBE_FACE_VERTEX = """
in vec3 in_direction;
in vec2 in_texcoord;
out vec3 direction;

void main() {
    direction = in_direction;
    gl_Position = vec4(2.0 * in_texcoord - 1.0, 0.0, 1.0);
}
"""

CUBE_FACE_FRAGMENT = (
    """
uniform sampler2D equirect;
in vec3 direction;
out vec4 color;
"""
    + DIRECTION_TO_UV
    + """
void main() {
    color = vec4(texture(equirect, direction_to_uv(direction)).rgb, 1.0);
}
"""
)

# The real scene, unlit, on the inside of that cube around the camera, at the far plane:
# texture coordinates on a planar face are exact under perspective, so a pixel costs one
# nearest lookup (the faces hold about a texel per pixel) and no trigonometry.
BACKGROUND_VERTEX = """
uniform mat4 view_projection;
in vec3 in_direction;
in vec2 in_texcoord;
out vec2 texcoord;

void main() {
    texcoord = in_texcoord;
    gl_Position = (view_projection * vec4(in_direction, 0.0)).xyww;
}
"""

# With SHADOWS defined, the radiance is multiplied by the shadow ratio the overlays left at
# this pixel of the shadow target (SHADOW_SCALE times smaller; 1 off the shadows, which only
# fall on the floor): (ka A + unblocked lights) / (ka A + all lights) at the floor normal.
# The view must start at the target's origin (the scene renders to its own targets).
BACKGROUND_FRAGMENT = (
    """
uniform sampler2D panorama;  // the face being drawn
uniform sampler2D shadow_ratio;
in vec2 texcoord;
"""
    + DISPLAY
    + """
out vec4 color;

void main() {
    vec3 radiance = texture(panorama, texcoord).rgb;
#ifdef SHADOWS
    radiance *= texelFetch(shadow_ratio, ivec2(gl_FragCoord.xy) / SHADOW_SCALE, 0).rgb;
#endif
    color = to_display(radiance);
}
"""
)

# White Lambertian objects under ambient + N lights: ``shade`` at each vertex, interpolated
# across the triangles (Gouraud, as the OpenGL lights of the paper did; per pixel it costs
# llvmpipe four times as much on the spheres' small triangles, for no visible difference at
# 1280 faces a sphere). With SPECULAR defined, a Blinn-Phong highlight of strength
# `specular` towards each light is added per pixel; the camera is at the origin.
OBJECT_VERTEX = (
    SHADE
    + """
uniform mat4 view_projection;
in vec3 in_position;
in vec3 in_normal;
out vec3 diffuse;
out vec3 world_position;
out vec3 world_normal;

void main() {
    diffuse = shade(in_normal);
    world_position = in_position;
    world_normal = in_normal;
    gl_Position = view_projection * vec4(in_position, 1.0);
}
"""
)

OBJECT_FRAGMENT = (
    """
uniform float specular;
uniform vec3 light_directions[LIGHT_SLOTS];
uniform vec3 light_radiance[LIGHT_SLOTS];
const float SHININESS = 40.0;
"""
    + DISPLAY
    + """
in vec3 diffuse;
in vec3 world_position;
in vec3 world_normal;
out vec4 color;

vec3 highlight(vec3 normal, vec3 towards_eye) {
    vec3 radiance = vec3(0.0);
    for (int k = 0; k < N_LIGHTS; ++k) {
        vec3 d = light_directions[k];
        vec3 halfway = (d + towards_eye) / max(length(d + towards_eye), 1e-6);
        float lit = step(0.0, dot(normal, d));
        radiance += lit * pow(max(dot(normal, halfway), 0.0), SHININESS) * light_radiance[k];
    }
    return specular * radiance;
}

void main() {
    vec3 radiance = diffuse;
#ifdef SPECULAR
    radiance += highlight(normalize(world_normal), normalize(-world_position));
#endif
    color = to_display(radiance);
}
"""
)

# The shadow overlays, drawn into the shadow target cleared to white, with blending dst - src
# (REVERSE_SUBTRACT): instance k projects the objects onto the floor plane y = floor_height
# along light k and takes floor_fraction[k] (light k's share of the floor's radiance) away
# where they land, leaving at every pixel 1 - the shares of the lights blocked there, that is
# (ka A + unblocked lights) / (ka A + all lights). Each light draws at its own depth,
# decreasing with k, with depth test LESS: the first fragment of light k at a pixel passes and
# the next ones of the same light fail, so every blocking light counts once, however many
# triangles or objects of its shadow overlap there. Lights at or below the horizon light no
# floor and cast nothing (their triangles are culled).
SHADOW_VERTEX = """
uniform mat4 view_projection;
uniform float floor_height;
uniform vec3 light_directions[LIGHT_SLOTS];
uniform vec3 floor_fraction[LIGHT_SLOTS];
in vec3 in_position;
flat out vec3 fraction;
flat out float light_depth;

const float MIN_SHADOW_SINE = 1e-4;

void main() {
    vec3 d = light_directions[gl_InstanceID];
    fraction = floor_fraction[gl_InstanceID];
    light_depth = 1.0 - float(gl_InstanceID + 1) / float(N_LIGHTS + 1);
    if (d.y < MIN_SHADOW_SINE) {
        gl_Position = vec4(2.0, 2.0, 2.0, 1.0);
        return;
    }
    vec3 on_floor = in_position - d * ((in_position.y - floor_height) / d.y);
    gl_Position = view_projection * vec4(on_floor, 1.0);
}
"""

SHADOW_FRAGMENT = """
flat in vec3 fraction;
flat in float light_depth;
out vec4 blocked;

void main() {
    blocked = vec4(fraction, 0.0);
    gl_FragDepth = light_depth;
}
"""

# The probe of render-probe: orthographic, camera on +Z looking towards -Z, +Y up; pixel (x, y)
# of an S x S image shows the normal (sx, sy, sqrt(1 - sx^2 - sy^2)). GL rows count upwards,
# so with row = S - 1 - y: sy = 2 (row + 0.5) / S - 1 = 1 - 2 (y + 0.5) / S.
PROBE_FRAGMENT = (
    """
uniform float size;
"""
    + SHADE
    + """
out vec4 color;

void main() {
    vec2 s = 2.0 * gl_FragCoord.xy / size - 1.0;
    float r2 = dot(s, s);
    if (r2 >= 1.0) {
        color = vec4(0.0);
        return;
    }
    color = vec4(shade(vec3(s, sqrt(1.0 - r2))), 1.0);
}
"""
)
