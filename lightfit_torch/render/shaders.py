"""GLSL 3.30 sources of the renderer, as string constants.

``SHADE`` is the shading equation of :func:`lightfit_torch.model.shade` written again in GLSL,
line by line with the same constants (k_d = 1, white albedo, ambient scaled by ka); with
``AMBIENT_SH`` defined (residual mode) the ambient term is instead the record's ``ambient_sh``
evaluated with the basis of :func:`lightfit_torch.frames.sh_basis`. The parity tests
(``tests/test_render.py``) render both through :mod:`.probe` and compare them with torch.
``DIRECTION_TO_UV`` mirrors :func:`lightfit_torch.frames.direction_to_uv` and ``DISPLAY``
:func:`lightfit_torch.render.display.to_display`. The rest is the preview's passes: a
full-screen triangle, the cube maps baked once per scene, the background, soft shadows, the
objects' materials.

Sources are completed by :func:`program_source`, which fixes the number of lights at compile
time: llvmpipe runs an unrolled loop several times faster than one bounded by a uniform.
"""

from __future__ import annotations

__all__ = [
    "BACKGROUND_FRAGMENT",
    "BACKGROUND_VERTEX",
    "BARE_FRAGMENT",
    "CUBE_FACE_FRAGMENT",
    "CUBE_FACE_VERTEX",
    "FLOOR_CUBE_FRAGMENT",
    "FLOOR_FRAGMENT",
    "FLOOR_VERTEX",
    "FULLSCREEN_VERTEX",
    "OBJECT_FRAGMENT",
    "OBJECT_VERTEX",
    "PROBE_FRAGMENT",
    "REFLECTION_FRAGMENT",
    "SHADOW_CHANNELS",
    "SHADOW_FRAGMENT",
    "SHADOW_VERTEX",
    "floor_shadow_fragment",
    "program_source",
]

# Occlusion channels of one occlusion target (RGBA8): light slot k is channel k % 4 of target
# k // 4.
SHADOW_CHANNELS = 4


def program_source(source: str, n_lights: int = 0, *flags: str) -> str:
    """``source`` as GLSL 3.30 with ``N_LIGHTS`` defined (light uniform arrays hold
    ``LIGHT_SLOTS`` = max(N, 1) entries: GLSL has no empty arrays) and each of ``flags``
    (``"AMBIENT_SH"``, ``"GLOSSY"``, ``"METAL"``, ``"BOX"``, ``"ENCODE_SRGB"``) defined."""
    defines = [f"#define N_LIGHTS {n_lights}", f"#define LIGHT_SLOTS {max(n_lights, 1)}"]
    defines += [f"#define {flag}" for flag in flags]
    return "\n".join(["#version 330", *defines, source])


FULLSCREEN_VERTEX = """
// One triangle covering the viewport, from gl_VertexID alone (no vertex buffer).
void main() {
    vec2 corner = vec2((gl_VertexID << 1) & 2, gl_VertexID & 2);
    gl_Position = vec4(corner * 2.0 - 1.0, 0.0, 1.0);
}
"""

# frames.sh_basis, the 9 real functions up to l = 2 in the world frame's (x, y, z), applied to
# coefficients (9 rows of RGB): sum_i c_i Y_i(n).
SH_RADIANCE = """
uniform vec3 ambient_sh[9];

vec3 sh_radiance(vec3 n) {
    return 0.282095 * ambient_sh[0]
        + 0.488603 * (n.y * ambient_sh[1] + n.z * ambient_sh[2] + n.x * ambient_sh[3])
        + 1.092548 * (n.x * n.y * ambient_sh[4] + n.y * n.z * ambient_sh[5])
        + 0.315392 * (3.0 * n.z * n.z - 1.0) * ambient_sh[6]
        + 1.092548 * n.x * n.z * ambient_sh[7]
        + 0.546274 * (n.x * n.x - n.y * n.y) * ambient_sh[8];
}
"""

# Mirrors lightfit_torch.model.shade:  M = ka * A + sum_k S_k * max(0, n . d_k); in residual
# mode (AMBIENT_SH) the ambient term is sum_i c_i Y_i(n) of the record's ambient_sh.
SHADE = (
    """
uniform float ka;
uniform vec3 ambient;
uniform vec3 light_directions[LIGHT_SLOTS];
uniform vec3 light_radiance[LIGHT_SLOTS];
"""
    + SH_RADIANCE
    + """
vec3 shade(vec3 normal) {
#ifdef AMBIENT_SH
    vec3 radiance = sh_radiance(normal);
#else
    vec3 radiance = ka * ambient;
#endif
    for (int k = 0; k < N_LIGHTS; ++k) {
        radiance += max(dot(normal, light_directions[k]), 0.0) * light_radiance[k];
    }
    return radiance;
}
"""
)

# The display transform of lightfit_torch.render.display.to_display: the shaders multiply by
# the exposure 2^EV and, with ENCODE_SRGB defined (display targets), clamp and sRGB-encode
# once per pixel; the SRGB8_ALPHA8 target stores the encoded values as they are
# (GL_FRAMEBUFFER_SRGB off while drawing) and decodes them for the linear resolve. On llvmpipe
# that is about three times cheaper than GL's own encoding, which runs once per sample of a
# multisampled target. Linear renders use exposure_scale = 1 and a float target.
DISPLAY = """
uniform float exposure_scale;

vec4 to_display(vec3 radiance) {
    vec3 c = radiance * exposure_scale;
#ifdef ENCODE_SRGB
    c = clamp(c, 0.0, 1.0);
    c = mix(12.92 * c, 1.055 * pow(c, vec3(1.0 / 2.4)) - 0.055, step(0.0031308, c));
#endif
    return vec4(c, 1.0);
}
"""


def _displayed(declarations: str, radiance: str) -> str:
    """A fragment shader that shows one lookup: ``radiance``, a GLSL vec3 expression of what
    ``declarations`` declare, through the display transform."""
    return declarations + DISPLAY + f"""
out vec4 color;

void main() {{
    color = to_display({radiance});
}}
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

# Once per scene: one face of the cube map the background looks up, resampled from the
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

# The real scene, unlit, one full-screen triangle: each pixel looks the panorama up in its
# view ray's direction, one nearest lookup in a cube map of about a texel per pixel, no
# trigonometry. The ray through normalised device coordinates (x, y) is forward + x right +
# y up (scene.Camera.ray_axes), linear on the screen, so interpolated without perspective it is
# exact (a cube map needs no unit vector). Where the view's pixels are at least about as large
# as the cube's texels that cube map holds the floor's shadows too (FLOOR_CUBE_FRAGMENT's
# bake); elsewhere FLOOR_VERTEX and FLOOR_FRAGMENT draw the floor's rectangle under the
# shadows over it from the floor's radiance baked in floor coordinates
# (floor_shadow_fragment): one bilinear lookup at the point's (x, z).
BACKGROUND_VERTEX = """
uniform vec3 ray_forward;
uniform vec3 ray_right;
uniform vec3 ray_up;
noperspective out vec3 direction;

void main() {
    vec2 corner = vec2((gl_VertexID << 1) & 2, gl_VertexID & 2) * 2.0 - 1.0;
    direction = ray_forward + corner.x * ray_right + corner.y * ray_up;
    gl_Position = vec4(corner, 0.0, 1.0);
}
"""

BACKGROUND_FRAGMENT = _displayed(
    """
uniform samplerCube panorama;
noperspective in vec3 direction;
""",
    "texture(panorama, direction).rgb",
)

FLOOR_VERTEX = """
uniform mat4 view_projection;
uniform vec4 floor_map;     // floor (x, z) -> texture (u, v): u = x floor_map.x + floor_map.z
in vec3 in_position;
out vec2 floor_uv;

void main() {
    floor_uv = in_position.xz * floor_map.xy + floor_map.zw;
    gl_Position = view_projection * vec4(in_position, 1.0);
}
"""

FLOOR_FRAGMENT = _displayed(
    """
uniform sampler2D floor_radiance;
in vec2 floor_uv;
""",
    "texture(floor_radiance, floor_uv).rgb",
)

# Once per scene (drawn with CUBE_FACE_VERTEX): one face of the background's cube map with the
# floor's shadows, for views whose pixels are about as large as its texels: in the directions
# that meet the floor's rectangle under the shadows, the floor's radiance baked there
# (bilinear at the point the direction meets the floor plane, floor_height down), elsewhere
# the panorama's cube map, texel for texel.
FLOOR_CUBE_FRAGMENT = """
uniform samplerCube panorama;
uniform sampler2D floor_radiance;
uniform vec4 floor_map;
uniform float floor_height;
in vec3 direction;
out vec4 color;

void main() {
    vec3 radiance = texture(panorama, direction).rgb;
    if (direction.y < 0.0) {
        vec2 uv = direction.xz * (floor_height / direction.y) * floor_map.xy + floor_map.zw;
        if (all(greaterThanEqual(uv, vec2(0.0))) && all(lessThanEqual(uv, vec2(1.0)))) {
            radiance = texture(floor_radiance, uv).rgb;
        }
    }
    color = vec4(radiance, 1.0);
}
"""


def floor_shadow_fragment(shadow_slots: int) -> str:
    """The fragment shader that bakes the floor's radiance with its shadows (none for
    ``shadow_slots`` 0) on each texel of the floor's shadow texture: the panorama's (the
    background's cube map, nearest, in the direction of the texel's floor point) times
    ``1 - sum_k occlusion_k floor_fraction_k`` per channel, the paper's ratio
    (ka A + unblocked lights) / (ka A + all lights) at the floor normal, each light blocked by
    the fraction of its disc the objects hide from that floor point (the occlusion targets,
    of the same texels, see ``SHADOW_FRAGMENT``). ``texel_to_floor`` maps the texel's centre
    to the floor's (x, z), ``floor_height`` is y."""
    targets = -(-shadow_slots // SHADOW_CHANNELS)
    lines = ["uniform samplerCube panorama;", "uniform vec4 texel_to_floor;"]
    lines += ["uniform float floor_height;"]
    lines += [f"uniform sampler2D occlusion{j};" for j in range(targets)]
    if shadow_slots:
        lines.append(f"uniform vec3 floor_fraction[{shadow_slots}];")
    lines += ["out vec4 color;", ""]
    lines += ["void main() {", "    ivec2 texel = ivec2(gl_FragCoord.xy);"]
    lines.append("    vec2 point = gl_FragCoord.xy * texel_to_floor.xy + texel_to_floor.zw;")
    lines.append("    vec3 kept = vec3(1.0);")
    for j in range(targets):
        lines.append(f"    vec4 blocked{j} = texelFetch(occlusion{j}, texel, 0);")
        for c in range(min(SHADOW_CHANNELS, shadow_slots - SHADOW_CHANNELS * j)):
            k = SHADOW_CHANNELS * j + c
            lines.append(f"    kept -= blocked{j}[{c}] * floor_fraction[{k}];")
    lines.append("    vec3 radiance = texture(panorama, vec3(point.x, floor_height, point.y)).rgb;")
    lines += ["    color = vec4(radiance * max(kept, vec3(0.0)), 1.0);", "}", ""]
    return "\n".join(lines)


# The bare pass bench/render_fps.py compares the preview with: the panorama as one texture,
# one full-screen draw, no lighting.
BARE_FRAGMENT = _displayed(
    """
uniform sampler2D panorama;
uniform vec2 size;
""",
    "texture(panorama, gl_FragCoord.xy / size).rgb",
)

# The objects. Their diffuse part is ``shade`` at each vertex, interpolated across the
# triangles (Gouraud, as the OpenGL lights of the paper were; per pixel it costs llvmpipe four
# times as much on the spheres' small triangles, for no visible difference at 1280 faces a
# sphere). GLOSSY (a white dielectric: Schlick's Fresnel from F0 = f0 weights a mirror lobe over
# the diffuse part, which keeps 1 - F) and METAL (the lobe alone) add, per pixel, what the
# mirror lobe gathers in the reflected direction: one bilinear lookup in a cube map baked once
# per scene by REFLECTION_FRAGMENT. The camera is at the origin. The mirror direction and the
# cosine of Fresnel's term are interpolated from the vertices (a cube map needs no unit
# vector; against the mirror of the interpolated normal they differ by the square of the
# vertices' spacing, some 0.1 degree at 1280 faces a sphere), Fresnel's power per pixel.
OBJECT_VERTEX = (
    SHADE
    + """
uniform mat4 view_projection;
in vec3 in_position;
in vec3 in_normal;
out vec3 diffuse;
out vec3 reflected;     // the view ray's mirror direction
out float facing;       // the cosine between the normal and the direction to the eye

void main() {
    diffuse = shade(in_normal);
    vec3 towards_eye = normalize(-in_position);
    reflected = reflect(-towards_eye, in_normal);
    facing = max(dot(in_normal, towards_eye), 0.0);
    gl_Position = view_projection * vec4(in_position, 1.0);
}
"""
)

OBJECT_FRAGMENT = (
    """
uniform samplerCube reflection;
uniform float f0;
"""
    + DISPLAY
    + """
in vec3 diffuse;
in vec3 reflected;
in float facing;
out vec4 color;

void main() {
    vec3 radiance = diffuse;
#if defined(GLOSSY) || defined(METAL)
    float grazing = 1.0 - facing;
    float grazing2 = grazing * grazing;
    float fresnel = f0 + (1.0 - f0) * grazing2 * grazing2 * grazing;
    vec3 mirrored = fresnel * texture(reflection, reflected).rgb;
#ifdef METAL
    radiance = mirrored;
#else
    radiance = (1.0 - fresnel) * diffuse + mirrored;
#endif
#endif
    color = to_display(radiance);
}
"""
)

# Once per scene, for glossy and metal objects: one face of the cube map of what a mirror lobe
# exp((cos t - 1) / s^2) (variance s^2, ``roughness`` = s in radians) gathers around each
# reflected direction (drawn with CUBE_FACE_VERTEX): the environment prefiltered by that lobe
# (``environment``, a latlong texture, see scene.prefilter_environment), plus each light's
# highlight: a light of angular radius r is a disc whose directions spread with variance
# r^2 / 4 per axis, so its highlight is the lobe of s_k^2 = s^2 + r^2 / 4, of weight pi rgb (the
# source's irradiance) over the lobe's solid angle 2 pi s_k^2.
REFLECTION_FRAGMENT = (
    """
uniform vec3 light_directions[LIGHT_SLOTS];
uniform vec3 light_radiance[LIGHT_SLOTS];
uniform float light_radius[LIGHT_SLOTS];
uniform sampler2D environment;
uniform float roughness;
"""
    + DIRECTION_TO_UV
    + """
in vec3 direction;
out vec4 color;

void main() {
    vec3 reflected = normalize(direction);
    vec3 radiance = texture(environment, direction_to_uv(reflected)).rgb;
    for (int k = 0; k < N_LIGHTS; ++k) {
        vec3 d = light_directions[k];
        float spread = roughness * roughness + 0.25 * light_radius[k] * light_radius[k];
        float lobe = exp((dot(reflected, d) - 1.0) / spread) / (2.0 * spread);
        radiance += lobe * light_radiance[k];
    }
    color = vec4(radiance, 1.0);
}
"""
)

# Soft shadows, analytically, baked once per scene onto the floor's texture (its texels are
# this pass's pixels; ``view_projection`` is the floor seen from above, scene._floor_projection):
# each (light, object) pair draws one quad on the floor plane
# covering the object's shadow and penumbra along that light, and its fragments compute the
# fraction of the light's disc (angular radius r) the object hides from that floor point:
# for a sphere the overlap of two discs on the sphere of directions (the light's and the
# sphere's, asin(R / distance) across); for a box the disc cut by the nearest edge of the box's
# outline seen from the point (the planes through the point and its silhouette edges). The
# penumbra so has its exact width, growing
# with the distance to the occluder (0 at contact, 2 L tan r at distance L, stretched on the
# plane by 1 / sin(elevation) along the light's azimuth). A texel's own footprint is added to
# the disc (as its radius half a texel), so a crisp shadow's edge is anti-aliased. The fraction
# goes to the light's channel of the occlusion targets, blended by MAX: where objects' shadows
# of one light overlap the darker counts, and each light counts once per texel.
SHADOW_VERTEX = """
uniform mat4 view_projection;
uniform float floor_height;
in vec2 in_corner;          // the quad's corner on the floor, (x, z)
in float in_slot;           // which casting light: its channel of the occlusion targets
in vec4 in_light;           // direction towards it, angular radius (radians)
#ifdef BOX
in vec3 in_box_centre;
in vec3 in_box_half;
in vec2 in_box_turn;        // cos, sin of the box's yaw
flat out vec3 box_centre;
flat out vec3 box_half;
flat out vec2 box_turn;
#else
in vec4 in_sphere;          // centre, radius
flat out vec4 sphere;
#endif
out vec3 floor_point;
flat out float slot;
flat out vec4 light;

void main() {
    floor_point = vec3(in_corner.x, floor_height, in_corner.y);
    slot = in_slot;
    light = in_light;
#ifdef BOX
    box_centre = in_box_centre;
    box_half = in_box_half;
    box_turn = in_box_turn;
#else
    sphere = in_sphere;
#endif
    gl_Position = view_projection * vec4(floor_point, 1.0);
}
"""

SHADOW_FRAGMENT = """
in vec3 floor_point;
flat in float slot;
flat in vec4 light;
#ifdef BOX
flat in vec3 box_centre;
flat in vec3 box_half;
flat in vec2 box_turn;
#else
flat in vec4 sphere;
#endif
out vec4 occlusion_out;
const float PI = 3.14159265358979;
// Beyond this ratio of the occluder's angular radius to the light's, a disc's edge is a
// straight line across the light (float32 loses the lens formula's small difference there).
const float STRAIGHT_EDGE = 20.0;

// The fraction of a disc of radius 1 on the inner side of a line at signed distance x from
// its centre (x > 0: the centre is covered). Most of a shadow quad is lit or in umbra: the
// trigonometry is left to the penumbra.
float behind_line(float x) {
    if (abs(x) >= 1.0) {
        return step(0.0, x);
    }
    return 1.0 - (acos(x) - x * sqrt(1.0 - x * x)) / PI;
}

// The fraction of a disc of radius rho covered by a disc of radius sigma, centres s apart.
float behind_disc(float rho, float sigma, float s) {
    if (s >= rho + sigma) {
        return 0.0;
    }
    if (s <= abs(sigma - rho)) {
        return sigma >= rho ? 1.0 : sigma * sigma / (rho * rho);
    }
    float r2 = rho * rho, q2 = sigma * sigma, s2 = s * s;
    float a = r2 * acos(clamp((s2 + r2 - q2) / (2.0 * s * rho), -1.0, 1.0));
    float b = q2 * acos(clamp((s2 + q2 - r2) / (2.0 * s * sigma), -1.0, 1.0));
    float lens = (-s + rho + sigma) * (s + rho - sigma) * (s - rho + sigma) * (s + rho + sigma);
    return clamp((a + b - 0.5 * sqrt(max(lens, 0.0))) / (PI * r2), 0.0, 1.0);
}

// The light's radius widened by half a texel: half of how much the signed angle ``inside``
// between the light's centre and the occluder's outline changes from one texel to the next
// (so a crisp edge is a ramp one texel wide across, in whichever direction it runs). Steps
// beyond MAX_PIXEL_ANGLE are the jump at the foot of a box (under it the angle is 90 degrees).
const float MAX_PIXEL_ANGLE = 0.5;

float blur_radius(float inside) {
    float pixel = 0.5 * min(length(vec2(dFdx(inside), dFdy(inside))), MAX_PIXEL_ANGLE);
    return sqrt(light.w * light.w + pixel * pixel);
}

#ifdef BOX
// The box's silhouette seen from the point: the edges between a face turned towards it and
// one turned away. The directions that meet the box are those on the inner side of the plane
// through the point and each silhouette edge; d's least angle to those planes, over the
// disc's radius, is where the disc stands across the outline.
float outline_angle(vec3 point, vec3 towards) {
    vec3 offset = point - box_centre;
    vec2 turn = vec2(box_turn.x, -box_turn.y);
    vec3 p = vec3(dot(offset.xz, turn), offset.y, dot(offset.xz, box_turn.yx));
    vec3 d = vec3(dot(towards.xz, turn), towards.y, dot(towards.xz, box_turn.yx));
    vec3 h = box_half;
    // 1 on the axes whose faces on the + (or -) side are turned towards the point; the floor
    // is never below the box.
    vec3 above = vec3(greaterThan(p, h));
    vec3 below = vec3(lessThan(p, -h)) * vec3(1.0, 0.0, 1.0);
    // The sine of d's signed angle to the outline (1: within the box); the penumbra is a few
    // degrees across, where a sine is its angle to a part in a thousand.
    float inside = 1.0;
    for (int axis = 0; axis < 3; ++axis) {
        // The edge runs along `along`, at the corner (su, sv) of the other two axes.
        vec3 along = vec3(equal(ivec3(axis), ivec3(0, 1, 2)));
        vec3 first = vec3(equal(ivec3((axis + 1) % 3), ivec3(0, 1, 2)));
        vec3 second = vec3(equal(ivec3((axis + 2) % 3), ivec3(0, 1, 2)));
        for (int corner = 0; corner < 4; ++corner) {
            float su = (corner & 1) == 0 ? -1.0 : 1.0;
            float sv = (corner & 2) == 0 ? -1.0 : 1.0;
            float facing_u = dot(su > 0.0 ? above : below, first);
            float facing_v = dot(sv > 0.0 ? above : below, second);
            if (facing_u == facing_v) {
                continue;
            }
            vec3 side = h * (su * first + sv * second);
            if (side.y < 0.0) {
                // An edge of the box's foot: its plane through a floor point is the floor,
                // which every light above the horizon is over (and, along the edge's own
                // line, rounding would tilt it anywhere).
                continue;
            }
            vec3 a = side - h * along;
            vec3 b = side + h * along;
            a -= p;
            b -= p;
            vec3 normal = cross(a, b);
            float size = length(normal);
            if (size < 1e-12) {
                continue;
            }
            normal *= sign(dot(normal, -p)) / size;  // the box's centre on the inner side
            inside = min(inside, dot(normal, d));
        }
    }
    return inside;
}

float occlusion(vec3 point, vec3 towards) {
    float inside = outline_angle(point, towards);
    return behind_line(inside / blur_radius(inside));
}
#else
float occlusion(vec3 p, vec3 d) {
    vec3 to_centre = sphere.xyz - p;
    float distance = length(to_centre);
    float sin_sigma = min(sphere.w / distance, 1.0);  // sigma: the sphere's angular radius
    float cos_sigma = sqrt(1.0 - sin_sigma * sin_sigma);
    float cos_apart = dot(to_centre, d) / distance;  // apart: from the light's centre
    float sin_apart = length(cross(to_centre, d)) / distance;
    // sin(sigma - apart): the signed angle from the light's centre to the sphere's outline.
    float inside = sin_sigma * cos_apart - cos_sigma * sin_apart;
    float rho = blur_radius(inside);
    if (sin_sigma > STRAIGHT_EDGE * rho || inside <= -rho) {
        return behind_line(inside / rho);  // the lit side, or an edge straight across
    }
    if (inside >= rho && sin_sigma >= rho) {
        return 1.0;  // the umbra of a sphere wider than the light
    }
    return behind_disc(rho, asin(sin_sigma), atan(sin_apart, cos_apart));
}
#endif

void main() {
    float blocked = occlusion(floor_point, light.xyz);
    int channel = int(slot + 0.5) % 4;
    occlusion_out = vec4(equal(ivec4(channel), ivec4(0, 1, 2, 3))) * blocked;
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
