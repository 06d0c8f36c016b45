"""Property-based tests of scene files (Hypothesis): any bad value of any key gets that key's one-line error, and
generated valid scenes load and round-trip through the TOML writer."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from PIL import Image

from cumuliform.atmosphere import AtmosphereParams
from cumuliform.declare import Key, keys_of
from cumuliform.mapping import MappingParams
from cumuliform.primitive.params import PrimitiveParams
from cumuliform.render.camera import CameraParams
from cumuliform.render.params import RenderParams
from cumuliform.render.sky_params import SkyParams
from cumuliform.scene import MapSpec, PaperReference, Scene, SceneError, parse_scene, scene_to_toml
from cumuliform.scene._toml import toml_value
from cumuliform.scene.schema import table_classes
from cumuliform.validation import ParameterError
from cumuliform.wind import WindProfile

SETTINGS = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])

ALL_KEYS = [(table, k) for table, cls in table_classes().items() for k in keys_of(cls).values()]
TEXT = st.text(st.characters(blacklist_categories=("Cs",)), max_size=12)
INT64 = st.integers(-(2**63), 2**63 - 1)
FINITE = st.floats(allow_nan=False, allow_infinity=False)


# --- bad values --------------------------------------------------------------------------------------------------


def _out_of_range(k: Key) -> st.SearchStrategy:
    """Numbers just outside the key's range (either side it has)."""
    sides = []
    if k.item_kind == "int":
        if k.low is not None:
            sides.append(st.integers(-(2**63), int(k.low) - (0 if k.low_open else 1)))
        if k.high is not None:
            sides.append(st.integers(int(k.high) + (0 if k.high_open else 1), 2**63 - 1))
    elif k.item_kind == "float":
        if k.low is not None:
            sides.append(st.floats(max_value=k.low, exclude_max=not k.low_open, allow_nan=False,
                                   allow_infinity=False))
        if k.high is not None:
            sides.append(st.floats(min_value=k.high, exclude_min=not k.high_open, allow_nan=False,
                                   allow_infinity=False))
    return st.one_of(sides) if sides else st.nothing()


def _bad_values(k: Key) -> st.SearchStrategy:
    """TOML values that the key must refuse: the wrong type, out of range, not finite, a bad item."""
    kind = k.kind
    wrong_type = {
        "int": st.one_of(TEXT, st.booleans(), st.floats(allow_nan=False).filter(lambda x: not x.is_integer())),
        "float": st.one_of(TEXT, st.booleans(), st.just(math.nan), st.just(math.inf), st.just(-math.inf)),
        "str": st.one_of(INT64, st.booleans(), st.lists(INT64, max_size=2)),
        "bool": st.one_of(INT64, TEXT),
        "choice": st.one_of(INT64, TEXT.filter(lambda s: s not in k.choices)),
        "ints": st.one_of(TEXT, st.lists(TEXT, min_size=1, max_size=3)),
        "floats": st.one_of(TEXT, st.lists(TEXT, min_size=1, max_size=3)),
        "choices": st.one_of(INT64, st.lists(TEXT.filter(lambda s: s not in k.choices), min_size=1, max_size=3),
                             st.just([])),
        "pair": st.one_of(st.just("12by30"), st.lists(st.integers(8, 100), min_size=3, max_size=3), st.booleans()),
    }[kind]
    options = [wrong_type]
    if kind in ("int", "float"):
        options.append(_out_of_range(k))
    elif kind in ("ints", "floats"):
        options.append(_out_of_range(k).map(lambda bad: [bad]))
        if k.min_items:
            options.append(st.just([]))
    elif kind == "pair":
        options.append(_out_of_range(k).map(lambda bad: [bad, 64]))
    elif kind == "str" and k.nonempty:
        options.append(st.sampled_from(["", "  "]))
    return st.one_of(options)


@pytest.mark.parametrize("table, k", ALL_KEYS, ids=[f"{table}.{k.name}" for table, k in ALL_KEYS])
@settings(max_examples=12, deadline=None)
@given(data=st.data())
def test_a_bad_value_in_any_key_gets_that_keys_one_line_error(tmp_path_factory, table, k, data):
    value = data.draw(_bad_values(k), label="value")
    path = tmp_path_factory.getbasetemp() / "bad.toml"
    path.write_text(f"[{table}]\n{k.name} = {toml_value(value)}\n", encoding="utf-8")
    with pytest.raises(SceneError) as info:
        parse_scene(path.read_text(encoding="utf-8"), file=str(path), source=path)
    message = str(info.value)
    assert "\n" not in message
    assert message.startswith(f"{path}: [{table}] {k.name} ")
    assert (info.value.table, info.value.key) == (table, k.name)
    assert info.value.expected


# --- valid scenes --------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def picture(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("painted")
    pixels = (np.arange(12 * 20).reshape(12, 20) % 251).astype(np.uint8)
    Image.fromarray(pixels, mode="L").save(folder / "paint.png")
    return folder / "scene.toml"


def _unit(low: float = 0.0, high: float = 1.0) -> st.SearchStrategy[float]:
    return st.floats(low, high, allow_nan=False)


@st.composite
def cameras(draw) -> CameraParams:
    """Named views, fixed cameras and keyframed paths."""
    kind = draw(st.sampled_from(["named", "fixed", "path"]))
    fov = draw(st.one_of(st.none(), _unit(1, 150)))
    if kind == "named":
        return CameraParams(view=draw(st.sampled_from(["side", "above", "below", "ground"])), fov_deg=fov)
    point = st.tuples(_unit(-1e6, 1e6), _unit(-1e6, 1e6), _unit(0, 2e4))
    if kind == "fixed":
        position = draw(point)
        target = draw(point.filter(lambda t: max(abs(a - b) for a, b in zip(t, position)) > 1.0))
        return CameraParams(view="custom", fov_deg=fov, position_m=position, target_m=target)
    keys = draw(st.integers(1, 4))
    steps = sorted(draw(st.sets(st.integers(0, 5000), min_size=keys, max_size=keys)))
    positions = [draw(point) for _ in steps]
    targets = [draw(point.filter(lambda t, p=p: max(abs(a - b) for a, b in zip(t, p)) > 1.0)) for p in positions]
    fovs = tuple(draw(_unit(1, 150)) for _ in steps) if draw(st.booleans()) else ()
    return CameraParams(view="custom", key_steps=tuple(steps), key_positions_m=tuple(v for p in positions for v in p),
                        key_targets_m=tuple(v for t in targets for v in t), key_fovs_deg=fovs)


@st.composite
def skies(draw) -> SkyParams:
    """[sky] tables: either model, the haze as an optical depth, a turbidity or neither, every ground texture."""
    haze = draw(st.sampled_from(["default", "aod", "turbidity"]))
    texture = draw(st.sampled_from(["none", "noise", "image"]))
    return SkyParams(model=draw(st.sampled_from(["physical", "uniform"])),
                     aerosol_optical_depth=draw(_unit(0, 5)) if haze == "aod" else None,
                     turbidity=draw(_unit(1, 10)) if haze == "turbidity" else None,
                     ground_altitude_m=draw(_unit(-500, 10_000)),
                     ground_albedo=tuple(draw(_unit()) for _ in range(3)), ground_texture=texture,
                     ground_image="paint.png" if texture == "image" else None,
                     texture_scale_m=draw(_unit(1, 1e7)), texture_contrast=draw(_unit()),
                     sun_disk=draw(st.booleans()), aerial_perspective=draw(st.booleans()))


@st.composite
def scenes(draw, source: Path) -> Scene:
    """Scenes with every key drawn from its allowed values. The atmosphere's vertical physics keeps its defaults
    (condensation at step 353, 100 km at 3569) so that the steps can be drawn to fit; everything else varies."""
    steps = draw(st.integers(353, 3568))
    kind = draw(st.sampled_from(["fbm", "centre", "image"]))
    resolution = draw(st.one_of(st.none(), st.tuples(st.integers(8, 300), st.integers(8, 300))))
    if kind != "image" and resolution is None:
        resolution = (128, 128)
    map_spec = MapSpec(kind=kind, resolution=resolution, beta=draw(_unit(0, 5)), seed=draw(st.integers(0, 2**63 - 1)),
                       image="paint.png" if kind == "image" else None, sigma=draw(_unit(0.02, 1000)),
                       noise_amplitude=draw(_unit()))
    wp_min = draw(_unit(0, 8))
    atmosphere = AtmosphereParams(
        cell_size_m=draw(_unit(1, 10_000)), Wp_min=wp_min, Wp_max=draw(_unit(max(wp_min, 1e-3), 8)),
        height_spread=draw(st.sampled_from(["jitter", "paper"])), Pvz_jitter_m=draw(_unit(0, 1e5)))
    if draw(st.booleans()):
        speed = draw(_unit(0, 40))
        wind = WindProfile(speed_m_s=speed, direction_deg=draw(_unit(-360, 360)),
                           shear_per_km=draw(_unit(-speed / 15, 4)))
    else:
        layers = draw(st.integers(0, 4))
        heights = sorted(set(draw(st.lists(_unit(0, 1e5), min_size=layers, max_size=layers))))
        wind = WindProfile(heights_m=tuple(heights), speeds_m_s=tuple(draw(_unit(0, 100)) for _ in heights),
                           directions_deg=tuple(draw(_unit(-360, 360)) for _ in heights))
    levels = draw(st.integers(1, 16))
    mapping = MappingParams(
        max_level=levels,
        selection_ratio=tuple(draw(st.lists(_unit(), min_size=1, max_size=levels).filter(lambda m: m[0] >= 0.01))),
        first_window_steps=draw(st.integers(0, 10**6)), level_delay_steps=draw(st.integers(0, 10**6)),
        window_steps=tuple(draw(st.lists(st.integers(0, 10**6), min_size=1, max_size=max(1, levels - 1)))),
        size_scale=draw(_unit(1e-6, 100)), speed_scale=draw(_unit(0, 1000)), min_size=draw(_unit(0, 100)),
        count_rule=draw(st.sampled_from(["primitives", "literal"])), seed=draw(st.integers(0, 2**63 - 1)))
    particles = draw(st.integers(1, 2**20))
    primitive = PrimitiveParams(particles=particles, frames=draw(st.integers(2, min(10_000, 2**30 // particles))),
                                seed=draw(st.integers(0, 2**63 - 1)))
    start = draw(st.integers(-1, steps))
    end = draw(st.one_of(st.just(-1), st.integers(max(start, 0), steps)))
    renderer = draw(st.sampled_from(["builtin", "mitsuba"]))
    width, height = draw(st.integers(16, 2048)), draw(st.integers(16, 2048))
    render = RenderParams(
        width=width, height=height, every_steps=draw(st.integers(1, 10**6)), start_step=start, end_step=end,
        shading=draw(st.sampled_from(["physical", "paper"])),
        renderer=renderer, mitsuba_spp=draw(st.integers(1, 1024)), mitsuba_max_depth=draw(st.integers(2, 1024)),
        exposure=draw(_unit(1e-9, 1000)), sun_elevation_deg=draw(_unit(-90, 90)),
        sun_azimuth_deg=draw(_unit(-360, 360)), sun_strength=draw(_unit(0.1, 1000)),
        sky_strength=draw(_unit(0, 1000)), ground=draw(st.booleans()), octaves=draw(st.integers(1, 16)),
        max_voxels=draw(st.integers(1000, 2**30)), fps=draw(st.integers(1, 1000)))
    paper = PaperReference(cloud_particles=draw(st.one_of(st.none(), st.integers(0, 2**63 - 1))),
                           time_s=draw(st.one_of(st.none(), st.floats(min_value=1e-300, allow_infinity=False))),
                           frames_shown=tuple(draw(st.lists(st.integers(0, steps), max_size=6))))
    name = draw(TEXT.filter(lambda s: s.strip() != ""))
    try:
        return Scene(name=name, description=draw(TEXT), figure=draw(st.one_of(st.none(), st.integers(1, 2**63 - 1))),
                     steps=steps, seed=draw(st.integers(0, 2**63 - 1)), map=map_spec, atmosphere=atmosphere,
                     mapping=mapping, primitive=primitive, render=render, paper=paper, wind=wind,
                     camera=draw(cameras()), sky=draw(skies()), source=source)
    except ParameterError:  # a size rule across tables (e.g. Mitsuba samples or pixels of the whole animation)
        assume(False)
        raise


@SETTINGS
@given(data=st.data())
def test_generated_valid_scenes_round_trip_through_the_writer(picture, data):
    scene = data.draw(scenes(picture))
    again = parse_scene(scene_to_toml(scene), file=str(picture), name="other", source=picture)
    assert again == scene
    assert again.to_dict() == scene.to_dict()


@SETTINGS
@given(st.builds(RenderParams, width=st.integers(16, 4096), height=st.integers(16, 4096),
                 octaves=st.integers(1, 16), sun_elevation_deg=_unit(-90, 90), sun_azimuth_deg=_unit(-360, 360),
                 sun_strength=_unit(0, 1000), sky_strength=_unit(0.1, 1000), ground=st.booleans()))
def test_a_valid_render_table_builds_the_renderers_objects(params):
    """What [render] accepts at load, the renderer's objects accept later (octaves 1..16 included)."""
    settings_ = params.settings(threads=1)
    assert settings_.octaves == params.octaves
    params.lights()


@settings(max_examples=60, deadline=None)
@given(skies(), st.builds(RenderParams, sun_strength=_unit(0, 1000)))
def test_a_valid_sky_table_builds_the_atmosphere_and_the_ground(picture, sky, render):
    """What [sky] accepts at load, the sky's settings and the ground texture accept later."""
    settings_ = sky.settings(render)
    assert settings_.sun_irradiance == render.sun_strength and 0 <= settings_.aerosol_optical_depth <= 5
    ground = sky.ground(picture.parent)
    assert (ground.texture is None) == (sky.ground_texture == "none")


@settings(max_examples=60, deadline=None)
@given(cameras())
def test_a_valid_camera_table_builds_a_camera_at_every_step(camera_params):
    """What [camera] accepts at load, Camera accepts at any step (keyframes, fixed, named views)."""
    bounds = ((0.0, 0.0, 0.0), (10_000.0, 8_000.0, 6_000.0))
    for step in (0, 17, 2500, 10_000):
        camera = camera_params.camera(bounds, 64, 36, step)
        assert (camera.width, camera.height) == (64, 36)
