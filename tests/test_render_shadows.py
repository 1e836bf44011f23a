"""The preview's soft shadows against the geometry of a disc light, rendering for real (EGL).

A light of angular radius r (its record's ``angle_deg`` / 2) seen past an occluder's edge at
distance L along the light darkens the floor over a band 2 L tan r wide across the edge
(0 % to 100 % of the darkening); L = h / sin(e) for an edge at height h above the floor and a
light at elevation e, so measured on the floor across the light's azimuth the band is
2 h tan(r) times the projection's stretch 1 / sin(e). The lights come from synthetic
panoramas of one disc, 1 and 10 degrees in radius, through ``split.residual_lights`` (the
sizes a residual-mode record carries).
"""

from __future__ import annotations

import math

import pytest
import torch
from synthetic import disc_panorama
from test_render import floor_points

from lightfit_torch.frames import azimuth_elevation_to_direction
from lightfit_torch.model import shade
from lightfit_torch.records import LightSet
from lightfit_torch.render import (
    Box,
    Camera,
    PreviewScene,
    SceneLighting,
    Sphere,
    Stage,
    create_headless_context,
)
from lightfit_torch.split import residual_lights

FLOOR = -1.0
ELEVATION_DEG = 45.0
DISC_RADII_DEG = (1.0, 10.0)
# The bounds: the band's width within 20 % of the geometry's, at most 2 pixels at
# contact for the 1-degree disc, the umbra's darkness within 2 % of the paper's ratio.
WIDTH_RTOL = 0.20
CONTACT_PIXELS = 2
UMBRA_RTOL = 0.02
# The occlusion targets the shadows are baked through hold each light's blocked fraction in 8
# bits: "no darkening" and "all of it" are read to half a step.
STEP = 0.5 / 255


@pytest.fixture(scope="module")
def ctx():
    context = create_headless_context()
    yield context
    context.release()


@pytest.fixture(scope="module", params=DISC_RADII_DEG, ids=lambda r: f"disc{r:g}deg")
def disc_light(request) -> tuple[float, SceneLighting]:
    """A panorama of one bright disc at azimuth 0, elevation 45 degrees, as a record's light
    (its direction, rgb and angle_deg from the split) over the residual's constant ambient."""
    radius = request.param
    centre = azimuth_elevation_to_direction(
        torch.deg2rad(torch.tensor([[0.0, ELEVATION_DEG]], dtype=torch.float64))
    )
    radiance = torch.tensor([[2000.0, 1900.0, 1700.0]]) / radius**2
    pixels, _ = disc_panorama(512, centre, radius, radiance, torch.tensor([0.3, 0.3, 0.3]), 2)
    found = residual_lights(pixels, max_sources=1)
    (source,) = found.split.sources
    lights = LightSet(
        found.ambient.float(), source.direction[None].float(), source.rgb[None].float(), 1.0
    )
    return radius, SceneLighting.of_lights(lights, torch.tensor([source.angle_deg]))


def shadow_ratio(ctx, lighting: SceneLighting, stage: Stage, camera: Camera, size: int):
    """The floor's radiance with shadows over that without, and where each pixel looks."""
    panorama = torch.full((64, 128, 3), 0.5)
    scene = PreviewScene(ctx, panorama, lighting, stage)
    lit = scene.render_radiance(size, size, camera, shadows=False)
    shadowed = scene.render_radiance(size, size, camera, shadows=True)
    scene.release()
    points, on_floor = floor_points(camera, size, size)
    floor = on_floor & (lit - 0.5).abs().amax(-1).lt(1e-6)  # not hidden by an object
    return shadowed / lit, points, floor


def paper_ratio(lights: LightSet) -> torch.Tensor:
    """(ka A) / (ka A + L) at the floor normal: the umbra of the only light."""
    normal = torch.tensor([[0.0, 1.0, 0.0]])
    total = shade(normal, lights.ambient, lights.directions, lights.radiance, lights.ka)[0]
    return lights.ka * lights.ambient / total


def look_at(point: torch.Tensor, fov_deg: float) -> Camera:
    yaw = math.degrees(math.atan2(float(point[0]), -float(point[2])))
    pitch = math.degrees(math.atan2(float(point[1]), math.hypot(point[0], point[2])))
    return Camera(yaw, pitch, fov_deg)


def test_penumbra_width_follows_the_light_size_and_the_occluder_height(ctx, disc_light):
    """Across the side of a floating sphere's shadow (its outline there is at the centre's
    height h), the band from no darkening to all of it is 2 h tan(r) / sin(e) wide, and the
    umbra inside it is the paper's ratio."""
    radius_deg, lighting = disc_light
    d = lighting.lights.directions[0].double()
    height, sphere_radius = 0.6, 0.25
    centre = torch.tensor([0.0, FLOOR + height, -2.5], dtype=torch.float64)
    stage = Stage(FLOOR, (Sphere(tuple(centre.tolist()), sphere_radius),))
    across = torch.nn.functional.normalize(torch.stack((-d[2], d[0] * 0, d[0])), dim=0)
    along = torch.linalg.cross(across, torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64))
    edge = centre - d * (height / d[1]) + sphere_radius * across  # on the floor
    expected = 2.0 * height * math.tan(math.radians(radius_deg)) / float(d[1])
    # A view of about three band widths, the band some 80 pixels wide.
    size = 256
    distance = float(edge.norm())
    fov = math.degrees(2.0 * math.atan(3.2 * expected / (2.0 * distance)))
    ratio, points, floor = shadow_ratio(ctx, lighting, stage, look_at(edge, fov), size)

    offset = points - edge
    x, y = offset @ across, offset @ along
    band = floor & (y.abs() < 0.03 * expected) & (x.abs() < 1.5 * expected)
    assert int(band.sum()) > 100
    umbra = paper_ratio(lighting.lights).double()
    darkening = ((1.0 - ratio.double()) / (1.0 - umbra)).mean(-1)
    xs, dark = x[band], darkening[band]
    start = float(xs[dark >= 1.0 - STEP].max())  # the last point of all the darkening
    end = float(xs[dark > STEP].max())  # the last point of any
    width = end - start
    assert abs(width - expected) <= WIDTH_RTOL * expected, (width, expected)
    # The umbra: all the darkening, short of the shadow's other side.
    umbra_width = 2.0 * sphere_radius - expected
    inside = band & (x <= start) & (x > start - 0.5 * umbra_width)
    assert int(inside.sum()) > 20
    torch.testing.assert_close(
        ratio[inside].double(), umbra.expand(int(inside.sum()), 3), rtol=UMBRA_RTOL, atol=0
    )


def test_contact_shadow_of_a_small_light_is_crisp(ctx, disc_light):
    """Next to the foot of a box's vertical edge the occluder is at the floor: the band is a
    pixel or two wide (the anti-aliasing) for the 1-degree disc, whatever its own width further
    out; it widens with the distance from the foot for both."""
    radius_deg, lighting = disc_light
    d = lighting.lights.directions[0].double()
    half = 0.2
    # Turned by 45 degrees, the box's corner at +x is a vertical edge casting the shadow's side.
    base = (0.0, -2.5)
    stage = Stage(FLOOR, (), (Box(base, (2 * half, 0.6, 2 * half), yaw_deg=45.0),))
    corner = torch.tensor([base[0] + half * math.sqrt(2.0), FLOOR, base[1]], dtype=torch.float64)
    width, height = 640, 360
    camera = look_at(corner, 15.0)  # floor pixels of about 2 mm
    panorama = torch.full((64, 128, 3), 0.5)
    scene = PreviewScene(ctx, panorama, lighting, stage)
    lit = scene.render_radiance(width, height, camera, shadows=False)
    shadowed = scene.render_radiance(width, height, camera, shadows=True)
    scene.release()
    forward, right, up = camera.ray_axes(width / height)
    ys, xs = torch.meshgrid(torch.arange(height) + 0.5, torch.arange(width) + 0.5, indexing="ij")
    rays = forward + (2 * xs / width - 1).double()[..., None] * right
    rays = rays + (1 - 2 * ys / height).double()[..., None] * up
    points = rays * (FLOOR / rays[..., 1])[..., None]
    floor = (rays[..., 1] < 0) & (lit - 0.5).abs().amax(-1).lt(1e-6)
    umbra = paper_ratio(lighting.lights).double()
    darkening = ((1.0 - (shadowed / lit).double()) / (1.0 - umbra)).mean(-1)
    partial = floor & (darkening > STEP) & (darkening < 1.0 - STEP)
    # The shadow's side runs from the foot towards the camera (+z): rows at a distance s
    # from the foot, each crossing the side once.
    widths = {}
    near = (points[..., 0] - corner[0]).abs() < 0.1
    for s in (0.02, 0.3):
        z = corner[2] + s * float(-d[2]) / math.hypot(float(d[0]), float(d[2]))
        # The image row whose floor there is nearest to the side at distance s.
        row = int(((points[..., 2] - z).abs() + 1e9 * ~(near & floor)).amin(-1).argmin())
        crossing = darkening[row][near[row] & floor[row]]
        assert int((crossing >= 1.0 - STEP).sum()) >= 3 and int((crossing <= STEP).sum()) >= 3
        widths[s] = int((partial[row] & near[row]).sum())
    if radius_deg <= 1.0:
        assert widths[0.02] <= CONTACT_PIXELS, widths
    assert widths[0.3] > widths[0.02], widths
