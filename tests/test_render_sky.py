"""The physical sky in the renderer: the background is the sky model's radiance, distant clouds and ground fade by
the haze's Beer-Lambert transmittance and in-scattering (against the sky model's own per-ray march), a low sun
reddens a cloud's sunlit side, the ground's texture and light are the sky model's, a conservative cloud in a
uniform sky takes the sky's radiance once the path tracer brings the sky back, the uniform model keeps the frames
of the renderer before the [sky] table byte for byte, and frames do not depend on the thread count."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from cumuliform.grid import GridSpec
from cumuliform.render import Camera, Ground, RenderSettings, Sky, Sun, render, sun_direction

GOLDEN = Path(__file__).parent / "data" / "uniform_sky_frames.npz"


def blob(shape=(20, 24, 28), peak=1e-3, radius=0.35):
    """A smooth round cloud filling the middle of the grid (q_c in kg/kg)."""
    nz, ny, nx = shape
    z, y, x = np.meshgrid(*(np.arange(n) + 0.5 for n in shape), indexing="ij")
    r = np.sqrt(((z / nz - 0.5) / radius) ** 2 + ((y / ny - 0.5) / radius) ** 2 + ((x / nx - 0.5) / radius) ** 2)
    return (peak * np.clip(1.0 - r**2, 0.0, None) ** 2).astype(np.float32)


def golden_cases() -> dict[str, tuple[tuple, dict]]:
    """The frames of ``GOLDEN`` (arguments of ``render``), in the API the renderer had before the [sky] table:
    the default shading (path-traced multiple scattering, anti-aliasing), the octaves without a ground, and the
    paper's shading."""
    d = blob()
    grid = GridSpec((-560.0, -480.0, 700.0), 40.0, d.shape)
    side = Camera.view(grid, "side", 48, 32, density=d)
    below = Camera.view(grid, "below", 32, 32, density=d)
    lights = (Sun(), Sky(), Ground())
    return {
        "path": ((d, grid, side, *lights), {}),
        "octaves_no_ground": ((d, grid, below, Sun(direction=(0.3, 0.2, 0.9)), Sky(), None),
                              {"settings": RenderSettings(ms_model="octaves")}),
        "paper": ((d, grid, side, *lights), {"shading": "paper"}),
    }


def test_the_uniform_model_keeps_the_frames_before_the_sky_table():
    """``GOLDEN`` holds ``golden_cases()`` (``np.savez_compressed`` of each case's ``render(*args, **kwargs)``) on
    this project's 2-core x86-64 machines: first rendered before the [sky] table (commit ddfe712), so that the
    uniform sky's code path kept its bytes through it; rendered again when the path tracer's estimator, the
    sun's transmittance and the anti-aliasing changed on purpose (docs/rendering.md section 4). Fastmath kernels
    may round differently on another CPU: the path tracer's frame, rendered again on an AMD EPYC machine, had
    0.15 % of its values one float32 unit in the last place off the file's. So a value may be off by a few units,
    where a real change moves many by far more (``ms_filter`` 1 % smaller: 42 % of the values over 8 units, up to
    90,000); to regenerate the file, save the loop's images instead of comparing them."""
    golden = np.load(GOLDEN)
    for name, (args, kwargs) in golden_cases().items():
        image = render(*args, **kwargs)
        assert image.shape == golden[name].shape and image.dtype == golden[name].dtype, name
        np.testing.assert_array_max_ulp(image, golden[name], maxulp=8)


def test_uniform_scene_lights_are_the_render_tables():
    from cumuliform.render.params import RenderParams
    from cumuliform.render.sky_params import SceneLights, SkyParams

    params = RenderParams(sun_elevation_deg=25.0, sun_strength=2.0, sky_strength=0.4)
    camera = Camera((0.0, -5000.0, 1000.0), (0.0, 0.0, 1000.0))
    sun, sky, ground = SceneLights(SkyParams(model="uniform"), params)(camera)
    old_sun, old_sky, old_ground = params.lights()
    assert isinstance(sky, Sky) and isinstance(ground, Ground) and ground.texture is None
    for new, old in ((sun.direction, old_sun.direction), (sun.irradiance, old_sun.irradiance),
                     (sky.radiance, old_sky.radiance), (ground.albedo, old_ground.albedo)):
        assert np.array_equal(new, old)


# --- the physical sky -------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def atmosphere():
    from cumuliform.render.sky import Atmosphere, SkySettings

    return Atmosphere(SkySettings())


def _without(atmosphere, **changes):
    """The same atmosphere with other render switches (the tables do not depend on them)."""
    from cumuliform.render.sky import Atmosphere

    return Atmosphere(atmosphere.settings.__class__(**{**atmosphere.settings.as_dict(), **changes}))


EMPTY_GRID = GridSpec((0.0, 0.0, 1000.0), 50.0, (4, 4, 4))


def test_the_background_is_the_sky_models_radiance(atmosphere):
    camera = Camera((100.0, -3000.0, 300.0), (100.0, 0.0, 420.0), (0, 0, 1), 70.0, 64, 40)
    sun = Sun(direction=sun_direction(15.0, 160.0), colour=(1, 1, 1))  # behind the camera: the disk is not seen
    view = atmosphere.view(camera.position, sun.direction)
    empty = np.zeros(EMPTY_GRID.shape, np.float32)
    dirs = camera.ray_directions()
    image = render(empty, EMPTY_GRID, camera, sun, view, None, settings=RenderSettings(antialias=False))
    np.testing.assert_allclose(image, view.radiance(dirs), rtol=1e-5, atol=1e-7)
    # with a ground the rays above the horizon still see the sky
    with_ground = render(empty, EMPTY_GRID, camera, sun, view, Ground(), settings=RenderSettings(antialias=False))
    up = dirs[..., 2] > 0
    assert 0.2 < up.mean() < 0.9
    np.testing.assert_allclose(with_ground[up], image[up], rtol=1e-6)


def test_the_sun_disk_carries_the_suns_transmitted_irradiance(atmosphere):
    """Looking at the sun: the disk's radiance over its solid angle is the sun's irradiance at the camera."""
    sun = Sun(direction=sun_direction(20.0, 0.0), colour=(1, 1, 1))
    position = np.array([0.0, -500.0, 100.0])
    camera = Camera(position, position + 1000.0 * sun.direction, (0, 0, 1), 1.5, 96, 96)
    view = atmosphere.view(position, sun.direction)
    image = render(np.zeros(EMPTY_GRID.shape, np.float32), EMPTY_GRID, camera, sun, view, None)
    disk = image - view.radiance(camera.ray_directions(), sun_disk=False)
    tan_half = math.tan(math.radians(camera.fov_deg) / 2)
    pixel = (2 * tan_half / camera.height) ** 2  # solid angle of a pixel near the image centre
    flux = disk.reshape(-1, 3).sum(axis=0) * pixel
    np.testing.assert_allclose(flux, view.sun_irradiance(position), rtol=0.01)
    assert disk[48, 48].min() > 100.0 * image[0, 0].max()  # a disk, much brighter than the sky
    assert np.abs(disk[:8]).max() < 1e-3  # and nowhere else


def _box(front_m: float):
    """A dense box 200 m deep whose front face is ``front_m`` metres from a camera at (0, 0, 1500) looking along
    +y: the cloud's opacity-weighted depth is its face (a mean free path of 5 m)."""
    grid = GridSpec((-2000.0, front_m, 1000.0), 50.0, (20, 4, 80))
    return np.full(grid.shape, 2e-3, np.float32), grid


@pytest.mark.parametrize("front_m", [2_000.0, 20_000.0])
def test_a_distant_cloud_fades_by_the_hazes_beer_lambert_along_the_ray(atmosphere, front_m):
    """The pixel of an opaque cloud at distance d is T(d) L_cloud + L_in(d): T and L_in from the renderer (a
    cloud rendered with and without the haze, and a black one) equal the sky model's own march along each ray
    (``Atmosphere.rays``: Beer-Lambert of Rayleigh, Mie and ozone extinction, and the in-scattered light)."""
    d, grid = _box(front_m)
    camera = Camera((0.0, 0.0, 1500.0), (0.0, 1.0, 1500.0), (0, 0, 1), 2.0, 24, 16)
    sun = Sun(direction=sun_direction(30.0, 150.0), colour=(1, 1, 1))
    hazy = atmosphere.view(camera.position, sun.direction)
    clear = _without(atmosphere, aerial_perspective=False).view(camera.position, sun.direction)
    plain = RenderSettings(antialias=False, jitter=False)
    on = render(d, grid, camera, sun, hazy, None, settings=plain)
    off = render(d, grid, camera, sun, clear, None, settings=plain)
    black = render(d, grid, camera, sun, hazy, None, settings=plain.replace(albedo=0.0))
    dirs = camera.ray_directions()
    distance = front_m / dirs[..., 1]
    t_ref, l_ref = atmosphere.rays(np.broadcast_to(camera.position, dirs.shape), dirs, distance, sun.direction,
                                   steps=256)
    np.testing.assert_allclose(black, l_ref, rtol=0.03)  # the haze in front of a black cloud
    transmittance = (on - black) / off
    np.testing.assert_allclose(transmittance, t_ref, rtol=0.01, atol=2e-3)
    # farther is fainter: the 20 km cloud keeps less of its own light and shows more haze
    assert (t_ref < 1).all() and (transmittance.mean(axis=(0, 1)) < (0.75 if front_m > 10_000 else 0.99)).all()


def test_a_low_sun_makes_the_sunlit_side_redder(atmosphere):
    d = blob()
    grid = GridSpec((-560.0, -480.0, 1500.0), 40.0, d.shape)
    camera = Camera.view(grid, "side", 48, 32, density=d)
    ratios = {}
    for elevation in (40.0, 4.0):
        sun = Sun(direction=sun_direction(elevation, 200.0), colour=(1, 1, 1))  # behind the camera, to its left
        image = render(d, grid, camera, sun, atmosphere.view(camera.position, sun.direction), None)
        empty = render(np.zeros_like(d), grid, camera, sun, atmosphere.view(camera.position, sun.direction), None)
        cloud = np.abs(image - empty).max(axis=-1) > 0.05 * image.max()
        lit = cloud & (image.sum(-1) >= np.percentile(image.sum(-1)[cloud], 75))
        ratios[elevation] = float(image[lit, 0].mean() / image[lit, 2].mean())
    assert ratios[40.0] < 1.2 and ratios[4.0] > 1.5 * ratios[40.0], ratios


def test_the_ground_is_lit_and_textured_as_the_sky_model_says(atmosphere):
    from cumuliform.render.sky import GroundTexture

    camera = Camera((3000.0, 2000.0, 600.0), (3000.0, 2100.0, 0.0), (0, 0, 1), 60.0, 40, 30)
    sun = Sun(direction=sun_direction(35.0, 120.0), colour=(1, 1, 1))
    view = _without(atmosphere, aerial_perspective=False).view(camera.position, sun.direction)
    texture = GroundTexture(scale=800.0, contrast=0.8)
    image = render(np.zeros(EMPTY_GRID.shape, np.float32), EMPTY_GRID, camera, sun, view, Ground(texture=texture),
                   settings=RenderSettings(antialias=False))
    dirs = camera.ray_directions()
    t = -camera.position[2] / dirs[..., 2]
    points = camera.position + t[..., None] * dirs
    expected = view.ground_radiance(points, texture.albedo_at(points[..., 0], points[..., 1]))
    np.testing.assert_allclose(image, expected, rtol=2e-3)
    assert image[..., 1].std() > 0.1 * image[..., 1].mean()  # the texture shows


def test_a_clouds_shadow_falls_on_the_physical_ground(atmosphere):
    d = blob((12, 24, 24), peak=2e-3, radius=0.45)
    grid = GridSpec((-480.0, -480.0, 1000.0), 40.0, d.shape)
    sun = Sun(direction=(0.0, 0.0, 1.0), colour=(1, 1, 1))
    camera = Camera((0.0, 0.0, 600.0), (0.0, 0.0, 0.0), (0, 1, 0), 120.0, 33, 33)
    view = atmosphere.view(camera.position, sun.direction)
    image = render(d, grid, camera, sun, view, Ground())
    empty = render(np.zeros_like(d), grid, camera, sun, view, Ground())
    assert (image[16, 16] < 0.6 * empty[16, 16]).all()  # straight below the cloud, in its shadow
    np.testing.assert_allclose(image[0, 0], empty[0, 0], rtol=0.05)  # far to the side, in the sun


def test_a_conservative_cloud_in_a_uniform_sky_takes_the_skys_radiance():
    """A cloud that absorbs nothing (albedo 1), lit only by a uniform sky of radiance L from every direction, is
    seen with radiance L: the sky's light scattered once (the march's ambient term) and the light the path tracer's
    paths bring back from the sky after two or more scatterings together make up the whole. Without the second
    part the cloud would be darker than its sky."""
    from cumuliform.render.sky import Atmosphere, SkySettings

    d = blob((24, 24, 24), peak=2e-3, radius=0.45)  # about 60 optical depths across
    grid = GridSpec((-480.0, -480.0, 1000.0), 40.0, d.shape)
    camera = Camera((0.0, -3000.0, 1480.0), (0.0, 0.0, 1480.0), (0, 0, 1), 25.0, 40, 40)
    sun = Sun(direction=(0.0, 0.0, 1.0), colour=(1, 1, 1), strength=1e-9)  # the path tracer runs; no sunlight
    view = Atmosphere(SkySettings(aerial_perspective=False, sun_disk=False)).view(camera.position, sun.direction)
    radiance = 0.2
    view.tables.skyview[:] = radiance  # a uniform sky: every direction's radiance, above and below
    view.tables.skylight[:] = radiance
    image = render(d, grid, camera, sun, view, None, settings=RenderSettings(albedo=1.0, ms_samples=256))
    core = image[14:26, 14:26].mean(axis=(0, 1))
    np.testing.assert_allclose(core, radiance, rtol=0.08)


def test_physical_frames_do_not_depend_on_the_thread_count(atmosphere):
    from cumuliform.render.sky import GroundTexture

    d = blob()
    grid = GridSpec((-560.0, -480.0, 700.0), 40.0, d.shape)
    camera = Camera.view(grid, "side", 48, 32, density=d)
    sun = Sun(direction=sun_direction(8.0, 20.0), colour=(1, 1, 1))  # in front: the disk and the silver lining
    args = (d, grid, camera, sun, atmosphere.view(camera.position, sun.direction), Ground(texture=GroundTexture()))
    one = render(*args, settings=RenderSettings(threads=1))
    two = render(*args, settings=RenderSettings(threads=2))
    assert one.tobytes() == two.tobytes()
    assert np.isfinite(one).all() and (one >= 0).all()


# --- the same sky in Mitsuba -------------------------------------------------------------------------------------


def _mitsuba_variant() -> str:
    """Mitsuba's variant, as tests/test_render_mitsuba.py: a missing Mitsuba fails unless skipped knowingly."""
    import os

    if os.environ.get("CUMULIFORM_SKIP_MITSUBA") == "1":
        pytest.skip("CUMULIFORM_SKIP_MITSUBA=1")
    import mitsuba  # noqa: F401
    from cumuliform.render.mitsuba_reference import choose_variant

    return choose_variant()


def test_mitsuba_sees_the_same_sky_and_textured_ground(atmosphere):
    """The environment map Mitsuba gets is the sky model's radiance per direction (its background within 1 %),
    and its ground bitmap is the texture, placed and tiled as the builtin renderer does (sun only, so that the
    sky's light on the ground, which Mitsuba takes from the camera's sky, does not enter)."""
    from cumuliform.render.mitsuba_reference import render_mitsuba
    from cumuliform.render.sky import GroundTexture

    variant = _mitsuba_variant()
    empty = np.zeros(EMPTY_GRID.shape, np.float32)
    sun = Sun(direction=sun_direction(20.0, 200.0), colour=(1, 1, 1))
    camera = Camera((100.0, -3000.0, 300.0), (100.0, 0.0, 400.0), (0, 0, 1), 60.0, 48, 32)
    view = atmosphere.view(camera.position, sun.direction)
    ours = render(empty, EMPTY_GRID, camera, sun, view, None, settings=RenderSettings(antialias=False))
    theirs = render_mitsuba(empty, EMPTY_GRID, camera, sun, max_depth=2, spp=4, variant=variant, sky=view)
    np.testing.assert_allclose(theirs.mean(axis=(0, 1)), ours.mean(axis=(0, 1)), rtol=0.01)
    assert np.sqrt(np.mean((theirs - ours) ** 2)) < 0.02 * ours.mean()

    texture = GroundTexture(scale=3000.0, contrast=0.9, size=32)  # texels of 94 m, pixels of 29 m
    down = Camera((3000.0, 2000.0, 800.0), (3000.0, 2000.0, 0.0), (0, 1, 0), 60.0, 32, 32)
    ground = Ground(texture=texture)
    ours = render(empty, EMPTY_GRID, down, sun, Sky(strength=0.0), ground, settings=RenderSettings(antialias=False))
    theirs = render_mitsuba(empty, EMPTY_GRID, down, sun, max_depth=2, spp=16, variant=variant, ground=ground)
    np.testing.assert_allclose(theirs.mean(axis=(0, 1)), ours.mean(axis=(0, 1)), rtol=0.01)
    assert np.corrcoef(theirs[..., 1].ravel(), ours[..., 1].ravel())[0, 1] > 0.97  # the same pattern in place


def test_a_cloud_under_the_physical_sky_matches_mitsuba():
    """A thick cloud lit by the sun through the atmosphere and by the whole sky (Mitsuba: the environment map and a
    directional sun of the atmosphere's colour; ours: the march plus the path tracer's escaped paths), no haze,
    volpath max_depth 256 without Russian roulette, 2 x 16 spp at 48 x 48 (about 35 s here). Measured at 2 x 32
    spp: mean radiance ratio 0.986 (sun 15 degrees) and 0.992 (40 degrees), noise-corrected error 7-8 %."""
    from cumuliform.render.mitsuba_reference import render_mitsuba
    from cumuliform.render.sky import Atmosphere, SkySettings
    from cumuliform.testing import ValidationScene, cloud_error

    variant = _mitsuba_variant()
    scene = ValidationScene(n=32, voxel_size=20.0)
    camera = scene.camera("side", 48, 48)
    sun = Sun(direction=sun_direction(15.0, 200.0), colour=(1, 1, 1))
    view = Atmosphere(SkySettings(aerial_perspective=False, sun_disk=False)).view(camera.position, sun.direction)
    halves = tuple(render_mitsuba(scene.density, scene.grid, camera, sun, RenderSettings(), max_depth=256, spp=16,
                                  seed=seed, variant=variant, sky=view) for seed in (1, 2))
    opacity = 1.0 - render(scene.density, scene.grid, camera, None, Sky(colour=(1, 1, 1), strength=1.0), None,
                           settings=RenderSettings(albedo=0.0, supersample=4, min_transmittance=0.0))[..., 0]
    image = render(scene.density, scene.grid, camera, sun, view, None)
    err = cloud_error(image, halves, opacity > 0.05)
    print(f"\nphysical sky, Mitsuba {variant} 2 x 16 spp: " + ", ".join(f"{k} {v:.3f}" for k, v in err.items()))
    assert abs(err["mean_ratio"] - 1.0) < 0.05
    assert err["corrected"] < 0.15


def test_a_view_for_another_sun_or_camera_is_refused_in_one_line(atmosphere):
    camera = Camera((0.0, -3000.0, 300.0), (0.0, 0.0, 300.0), (0, 0, 1), 40.0, 16, 16)
    sun = Sun(direction=sun_direction(30.0, 200.0))
    view = atmosphere.view(camera.position, sun.direction)
    empty = np.zeros(EMPTY_GRID.shape, np.float32)
    with pytest.raises(ValueError, match="must be the physical sky's"):
        render(empty, EMPTY_GRID, camera, Sun(direction=sun_direction(31.0, 200.0)), view, None)
    high = Camera((0.0, -3000.0, 900.0), (0.0, 0.0, 900.0), (0, 0, 1), 40.0, 16, 16)
    with pytest.raises(ValueError, match="built for a camera at"):
        render(empty, EMPTY_GRID, high, sun, view, None)
    with pytest.raises(ValueError, match="ground texture must be"):
        Ground(texture="grass.png")


def test_scene_lights_build_the_skys_tables_once_per_camera_altitude():
    from cumuliform.render.params import RenderParams
    from cumuliform.render.sky_params import SceneLights, SkyParams
    from cumuliform.render.sky import SkyView

    lights = SceneLights(SkyParams(), RenderParams(sun_elevation_deg=12.0))
    camera = Camera((0.0, -5000.0, 1000.0), (0.0, 0.0, 1000.0))
    sun, sky, ground = lights(camera)
    assert isinstance(sky, SkyView) and np.array_equal(sun.irradiance, np.full(3, math.pi))
    assert np.allclose(sky.sun_direction, sun.direction)
    nearby = Camera((800.0, -5000.0, 1005.0), (0.0, 0.0, 1000.0))
    assert lights(nearby)[1] is sky  # a level fly-by keeps the tables
    higher = Camera((0.0, -5000.0, 3000.0), (0.0, 0.0, 1000.0))
    assert lights(higher)[1] is not sky and np.allclose(lights(higher)[1].camera, higher.position)


def test_a_missing_or_unreadable_ground_picture_is_an_error_naming_the_file(tmp_path):
    from cumuliform.render.sky_params import SkyParams

    sky = SkyParams(ground_texture="image", ground_image="grass.png")
    with pytest.raises(FileNotFoundError) as missing:
        sky.ground(tmp_path)
    assert missing.value.filename == str(tmp_path / "grass.png") and "[sky] ground_image" in str(missing.value)
    (tmp_path / "grass.png").write_bytes(b"not a picture")
    with pytest.raises(OSError) as unreadable:
        sky.ground(tmp_path)
    assert unreadable.value.filename == str(tmp_path / "grass.png") and "readable" in unreadable.value.strerror
