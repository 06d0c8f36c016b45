"""Scene files: presets against the paper, defaults, one-line errors, round trip, density maps, generated docs."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from cumuliform.atmosphere import AtmosphereParams
from cumuliform.mapping import MappingParams
from cumuliform.primitive.params import PrimitiveParams
from cumuliform.wind import WindProfile
from cumuliform.scene import (
    EXAMPLE_SCENE, MapSpec, PaperReference, Scene, SceneError, list_presets, load_scene, parse_scene, preset_names,
    preset_text, reference_markdown, scene_to_toml,
)

DOCS = Path(__file__).resolve().parents[1] / "docs" / "scenes.md"

# What the paper gives (section 6 and Table 1), written out here, not read from the preset files.
# None: the paper does not give it (the preset chooses).
PAPER = {
    "fig1": dict(figure=1, resolution=None, beta=None, kind="fbm", max_level=None, ratios=None, windows=None,
                 steps=488, particles=1_592_646, time_s=359.0),
    "fig5": dict(figure=5, resolution=(300, 125), beta=None, kind="fbm", max_level=None, ratios=None, windows=None,
                 steps=612, particles=4_534_381, time_s=559.0),
    "fig6": dict(figure=6, resolution=(64, 64), beta=None, kind="centre", max_level=5, ratios=(0.2,),
                 windows=(100, 50, (60,)), steps=491, particles=492_646, time_s=159.6),
    "fig7a": dict(figure=7, resolution=(150, 100), beta=3.3, kind="fbm", max_level=4, ratios=(0.3,),
                  windows=(100, 50, (60,)), steps=500, particles=1_405_644, time_s=354.0),
    "fig7b": dict(figure=7, resolution=(200, 100), beta=2.7, kind="fbm", max_level=4, ratios=(0.3,),
                  windows=(100, 50, (60,)), steps=503, particles=1_707_802, time_s=380.8),
    "fig8": dict(figure=8, resolution=(300, 100), beta=3.0, kind="fbm", max_level=4, ratios=(0.2, 0.5),
                 windows=(60, 60, (40, 50, 60)), steps=500, particles=1_973_087, time_s=423.9),
    "fig9": dict(figure=9, resolution=(300, 300), beta=None, kind="fbm", max_level=None, ratios=(0.1,),
                 windows=None, steps=None, particles=None, time_s=None),
}


def _load_text(tmp_path: Path, text: str, name: str = "my.toml") -> Scene:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return load_scene(str(path))


def _error(tmp_path: Path, text: str, name: str = "my.toml") -> str:
    with pytest.raises(SceneError) as info:
        _load_text(tmp_path, text, name)
    message = str(info.value)
    assert "\n" not in message
    assert message.startswith(str(tmp_path / name) + ": ")
    return message


# --- presets -----------------------------------------------------------------------------------------------------


def test_preset_names():
    assert preset_names() == ["fig1", "fig5", "fig6", "fig7a", "fig7b", "fig8", "fig9"]


@pytest.mark.parametrize("name", sorted(PAPER))
def test_preset_has_the_papers_values(name):
    paper = PAPER[name]
    scene = load_scene(name)
    assert scene.name == name
    assert scene.figure == paper["figure"]
    assert scene.map.kind == paper["kind"]
    if paper["resolution"] is not None:
        assert scene.map.resolution == paper["resolution"]
    if paper["beta"] is not None:
        assert scene.map.beta == paper["beta"]
    if paper["max_level"] is not None:
        assert scene.mapping.max_level == paper["max_level"]
    if paper["ratios"] is not None:
        assert scene.mapping.selection_ratio == paper["ratios"]
    if paper["windows"] is not None:
        first, chi, windows = paper["windows"]
        assert (scene.mapping.first_window_steps, scene.mapping.level_delay_steps) == (first, chi)
        assert scene.mapping.window_steps == windows
    if paper["steps"] is not None:
        assert scene.steps == paper["steps"]
    assert scene.paper.cloud_particles == paper["particles"]
    assert scene.paper.time_s == paper["time_s"]
    # Every figure uses the primitive set of Figure 2 (16,401 particles, 154 steps).
    assert scene.primitive == PrimitiveParams()
    assert (scene.primitive.particles, scene.primitive.frames) == (16_401, 154)
    # Only the vapour particles per cell differ from the atmosphere's defaults: calibrated against Table 1.
    assert scene.atmosphere.Wp_min == 0.0 and 0.0 < scene.atmosphere.Wp_max < 1.0
    assert dataclasses.replace(scene.atmosphere, Wp_min=0.0, Wp_max=4.0) == AtmosphereParams()


def test_preset_choices_where_the_paper_is_silent():
    fig5, fig1, fig9 = load_scene("fig5"), load_scene("fig1"), load_scene("fig9")
    assert fig5.map.beta == 3.0 and fig1.map.beta == 3.0  # the middle of the paper's 2.7-3.3
    assert fig1.map.resolution == (300, 150)
    for scene in (fig1, fig5, fig9):  # like figure 7: Lmax 4, time ranges of figure 6
        assert scene.mapping.max_level == 4
        assert (scene.mapping.first_window_steps, scene.mapping.level_delay_steps) == (100, 50)
        assert scene.mapping.window_steps == (60,)
    assert fig1.mapping.selection_ratio == fig5.mapping.selection_ratio == (0.3,)
    assert fig9.steps == 500
    # Figure 8: the paper's "te = ts + (40..60) dt, set differently for each level".
    assert all(40 <= w <= 60 for w in load_scene("fig8").mapping.window_steps)


def test_presets_frames_shown():
    assert load_scene("fig5").paper.frames_shown == (200, 380, 430, 500, 550, 612)
    assert load_scene("fig8").paper.frames_shown == (320, 360, 400, 430, 460, 490)
    assert load_scene("fig7a").paper.frames_shown[-1] == 500
    assert load_scene("fig7b").paper.frames_shown[-1] == 503


def test_presets_have_distinct_seeds_and_cite_the_paper():
    scenes = list_presets()
    assert len({scene.seed for scene in scenes}) == len(scenes)
    for scene in scenes:
        text = preset_text(scene.name)
        header = text.split("[scene]")[0]
        assert f"Figure {scene.figure}" in header
        assert "Table 1" in header
        assert "# paper" in text and "chosen" in text


def test_list_presets_sorted_by_figure():
    figures = [scene.figure for scene in list_presets()]
    assert figures == sorted(figures) == [1, 5, 6, 7, 7, 8, 9]


def test_preset_maps_look_like_the_papers_figures():
    def ends_minus_middle(density):
        profile = density.mean(axis=0)
        nx = profile.size
        ends = np.r_[profile[: nx // 5], profile[-(nx // 5):]].mean()
        return ends - profile[int(0.35 * nx): int(0.65 * nx)].mean()

    assert ends_minus_middle(load_scene("fig7a").density_map()) > 0.2  # "grow larger on both end regions"
    assert ends_minus_middle(load_scene("fig7b").density_map()) < -0.2  # "on the central region"
    fig6 = load_scene("fig6").density_map()  # "high density at the center"
    iy, ix = np.unravel_index(np.argmax(fig6), fig6.shape)
    assert abs(iy - 31.5) < 8 and abs(ix - 31.5) < 8
    assert fig6[0].max() < 0.5 and fig6[-1].max() < 0.5


def test_preset_text_loads_to_the_preset(tmp_path):
    scene = _load_text(tmp_path, preset_text("fig8"), "fig8.toml")
    assert scene == load_scene("fig8")


def test_unknown_preset():
    with pytest.raises(SceneError, match=r"^fig10: no such preset or scene file \(did you mean 'fig1'\?"):
        load_scene("fig10")


# --- defaults and values ------------------------------------------------------------------------------------------


def test_empty_file_gives_all_defaults(tmp_path):
    scene = _load_text(tmp_path, "", "empty.toml")
    assert scene == Scene(name="empty")
    assert scene.steps == 500 and scene.seed == 0 and scene.figure is None
    assert scene.map == MapSpec(resolution=(128, 128))
    assert scene.atmosphere == AtmosphereParams()
    assert scene.mapping == MappingParams()
    assert scene.primitive == PrimitiveParams()
    assert scene.paper == PaperReference()
    assert scene.source == tmp_path / "empty.toml"


def test_empty_tables_give_defaults(tmp_path):
    text = "[scene]\n[map]\n[atmosphere]\n[mapping]\n[primitive]\n[paper]\n"
    assert _load_text(tmp_path, text, "tables.toml") == Scene(name="tables")


def test_master_seed_seeds_map_and_mapping_unless_given(tmp_path):
    scene = _load_text(tmp_path, "[scene]\nseed = 7\n")
    assert (scene.seed, scene.map.seed, scene.mapping.seed, scene.primitive.seed) == (7, 7, 7, 1)
    scene = _load_text(tmp_path, "[scene]\nseed = 7\n[map]\nseed = 3\n[mapping]\nseed = 4\n")
    assert (scene.seed, scene.map.seed, scene.mapping.seed) == (7, 3, 4)


def test_ints_where_numbers_are_expected_and_single_numbers_for_arrays(tmp_path):
    scene = _load_text(tmp_path, "[map]\nbeta = 3\n[atmosphere]\nWp_max = 6\n[mapping]\nselection_ratio = 0.25\n"
                                 "window_steps = 40\n")
    assert scene.map.beta == 3.0 and isinstance(scene.map.beta, float)
    assert scene.atmosphere.Wp_max == 6.0 and isinstance(scene.atmosphere.Wp_max, float)
    assert scene.mapping.selection_ratio == (0.25,)
    assert scene.mapping.window_steps == (40,)


def test_resolution_forms(tmp_path):
    assert _load_text(tmp_path, '[map]\nresolution = "300x125"\n').map.resolution == (300, 125)
    assert _load_text(tmp_path, '[map]\nresolution = "300 X 125"\n').map.resolution == (300, 125)
    assert _load_text(tmp_path, "[map]\nresolution = [300, 125]\n").map.resolution == (300, 125)


def test_name_and_description(tmp_path):
    scene = _load_text(tmp_path, '[scene]\nname = "storm"\ndescription = "a line of towers"\nfigure = 8\n')
    assert (scene.name, scene.description, scene.figure) == ("storm", "a line of towers", 8)


def test_path_without_suffix_and_pathlib(tmp_path, monkeypatch):
    (tmp_path / "storm").write_text("[scene]\nsteps = 412\n")
    monkeypatch.chdir(tmp_path)
    assert load_scene("storm").steps == 412
    assert load_scene(tmp_path / "storm").name == "storm"


def test_example_scene_of_the_docs_loads(tmp_path):
    scene = _load_text(tmp_path, EXAMPLE_SCENE, "example.toml")
    assert scene.map.resolution == (200, 100)
    assert scene.mapping.selection_ratio == (0.2, 0.4)
    assert scene.density_map().shape == (100, 200)


# --- errors ---------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("text, expected", [
    ("[atmosphere]\nWpmax = 3\n", "[atmosphere] unknown key 'Wpmax' (did you mean 'Wp_max'?)"),
    ("[mapping]\nstep = 3\n", "[mapping] unknown key 'step' (did you mean [scene] steps?)"),
    ("[mapping]\nzzz = 3\n", "[mapping] unknown key 'zzz' (keys of [mapping]: max_level,"),
    ('[scene]\nsteps = "many"\n', '[scene] steps = "many": expected an integer'),
    ("[scene]\nsteps = 1.5\n", "[scene] steps = 1.5: expected an integer"),
    ("[scene]\nsteps = true\n", "[scene] steps = true: expected an integer"),
    ('[atmosphere]\nWp_max = "4"\n', '[atmosphere] Wp_max = "4": expected a number'),
    ("[atmosphere]\nWp_max = nan\n", "[atmosphere] Wp_max = nan: expected a finite number"),
    ("[scene]\nsteps = -5\n", "[scene] steps = -5: expected a whole number of steps in [1,"),
    ("[scene]\nseed = -1\n", "[scene] seed = -1: expected an integer >= 0"),
    ("[mapping]\nselection_ratio = [1.5]\n", "[mapping] selection_ratio = [1.5]: expected one or more ratios in [0, 1]"),
    ('[mapping]\nselection_ratio = [0.2, "x"]\n', '[mapping] selection_ratio = [0.2, "x"]: item 2: expected a number'),
    ("[mapping]\nmax_level = 0\n", "[mapping] max_level = 0: expected an integer in [1, 16]"),
    ("[mapping]\nwindow_steps = [60, -1]\n", "[mapping] window_steps = [60, -1]: expected"),
    ('[mapping]\ncount_rule = "exact"\n', '[mapping] count_rule = "exact": expected "primitives" or "literal"'),
    ("[atmosphere]\nWp_min = 5\nWp_max = 1\n", "[atmosphere] Wp_max = 1: expected >= Wp_min = 5.0"),
    ("[atmosphere]\ndt_s = 5\n", "[atmosphere] dt_s = 5: expected the primitive's frame_dt_s = 10.0"),
    ("[primitive]\nparticles = 0\n", "[primitive] particles = 0: expected an integer in [1, 1048576] particles"),
    ("[primitive]\nseed = -1\n", "[primitive] seed = -1: expected an integer >= 0"),
    ("[primitive]\nviscosity_m2_s = 1.0\n", "[primitive] unknown key 'viscosity_m2_s'"),
    ('[map]\nkind = "perlin"\n', '[map] kind = "perlin": expected "fbm", "centre" or "image"'),
    ('[map]\nresolution = "300by100"\n', '[map] resolution = "300by100": expected "NXxNY"'),
    ('[map]\nresolution = "4x4"\n', '[map] resolution = "4x4": expected (nx, ny) with sides >= 8 cells'),
    ("[map]\nbeta = 7\n", "[map] beta = 7: expected a number in [0, 5]"),
    ('[map]\nkind = "image"\n', "[map] image (not set): expected a path to a picture"),
    ('[map]\nimage = "a.png"\n', '[map] image = "a.png": expected no image with kind = "fbm"'),
    ('[map]\nkind = "image"\nimage = "nope.png"\n', '[map] image = "nope.png": no such picture'),
    ("[paper]\ncloud_particles = -1\n", "[paper] cloud_particles = -1: expected an integer >= 0"),
    ("[renders]\nwidth = 512\n", "unknown table [renders] (did you mean [render]?)"),
    ("[render]\nwidth = 8\n", "[render] width = 8: expected an integer in [16, 16384] pixels"),
    ("[render]\noctaves = 17\n", "[render] octaves = 17: expected an integer in [1, 16]"),
    ("[camera]\nview = \"top\"\n", "[camera] view = \"top\""),
    ("[render]\nview = \"side\"\n", "[render] unknown key 'view' (did you mean [camera] view?)"),
    ("[render]\nsun_elevation_deg = 120\n", "[render] sun_elevation_deg = 120: expected a number in [-90, 90] degrees"),
    ("[mappings]\nmax_level = 4\n", "unknown table [mappings] (did you mean [mapping]?)"),
    ("steps = 500\n", "unknown top-level key 'steps' (did you mean [scene] steps?)"),
    ("scene = 5\n", "scene = 5: expected a table [scene]"),
    ('[scene]\nsteps = "x"\nseed = "y"\n', '[scene] steps = "x": expected an integer (and 1 more problem)'),
    ('[scene]\nname = "a"\nsteps = = 3\n', "line 3: invalid TOML (invalid value at column 9)"),
    ("[scene]\nsteps = 1\nsteps = 2\n", "line 3: invalid TOML ("),
])
def test_one_line_errors(tmp_path, text, expected):
    message = _error(tmp_path, text)
    assert message.startswith(f"{tmp_path / 'my.toml'}: {expected}")


def test_error_names_file_as_given(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    Path("fig6.toml").write_text("[mapping]\nselection_ratio = [1.5]\n")
    with pytest.raises(SceneError) as info:
        load_scene("fig6.toml")
    assert str(info.value) == "fig6.toml: [mapping] selection_ratio = [1.5]: expected one or more ratios in [0, 1]"
    assert (info.value.file, info.value.table, info.value.key) == ("fig6.toml", "mapping", "selection_ratio")
    assert isinstance(info.value, ValueError)


def test_missing_file_directory_and_not_utf8(tmp_path):
    with pytest.raises(SceneError, match=r"missing\.toml: no such scene file$"):
        load_scene(str(tmp_path / "missing.toml"))
    with pytest.raises(SceneError, match=r": is a directory, expected a scene file"):
        load_scene(str(tmp_path))
    path = tmp_path / "latin1.toml"
    path.write_bytes(b'[scene]\ndescription = "caf\xe9"\n')
    with pytest.raises(SceneError, match=r"latin1\.toml: not UTF-8 text \(byte 0xe9 at offset 26\)"):
        load_scene(str(path))


def test_scene_in_code_is_validated():
    with pytest.raises(ValueError, match="steps"):
        Scene(steps=0)
    with pytest.raises(ValueError, match="only particles, frames and seed"):
        Scene(primitive=PrimitiveParams(viscosity_m2_s=1.0))
    with pytest.raises(ValueError, match="resolution"):
        MapSpec(resolution=(300,))
    assert MapSpec(kind="image", image="a.png").resolution is None
    assert Scene(primitive=PrimitiveParams(particles=2000, frames=40, seed=3)).primitive.frames == 40


# --- round trip ------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", sorted(PAPER))
def test_round_trip_presets(tmp_path, name):
    scene = load_scene(name)
    assert _load_text(tmp_path, scene_to_toml(scene), f"{name}.toml") == scene


def test_round_trip_everything_changed(tmp_path):
    Image.fromarray(np.arange(48, dtype=np.uint8).reshape(6, 8), mode="L").save(tmp_path / "paint.png")
    scene = Scene(
        name="odd \"name\" \u00e9", description="two\nlines\tand \\ a backslash", figure=3, steps=377, seed=12,
        map=MapSpec(kind="image", image="paint.png", resolution=(40, 30), beta=2.5, seed=4, sigma=0.5,
                    noise_amplitude=0.5),
        atmosphere=dataclasses.replace(AtmosphereParams(), Wp_min=0.5, Wp_max=7.25, height_spread="paper",
                                       Cb_N_per_C=3.1e-5),
        wind=WindProfile(heights_m=(0.0, 1500.0), speeds_m_s=(2.0, 9.5), directions_deg=(270.0, 300.0)),
        mapping=MappingParams(max_level=3, selection_ratio=(0.1, 0.45, 1.0), first_window_steps=70,
                              level_delay_steps=20, window_steps=(30, 40), size_scale=0.25, count_rule="literal",
                              seed=99),
        primitive=PrimitiveParams(particles=3000, frames=30, seed=5),
        paper=PaperReference(cloud_particles=123, time_s=4.5, frames_shown=(1, 2, 3)),
    )
    text = scene_to_toml(scene)
    again = _load_text(tmp_path, text, "changed.toml")
    assert again == scene
    assert again.source == tmp_path / "changed.toml"
    assert "# Vapour particles generated in a cell of density 1 (eq. 3). [particles per cell]" in text


def test_scene_to_toml_writes_every_key(tmp_path):
    text = scene_to_toml(load_scene("fig6"))
    for table, values in load_scene("fig6").to_dict().items():
        assert f"[{table}]" in text
        for key in values:
            assert f"\n{key} = " in text


# --- density maps ---------------------------------------------------------------------------------------------------


def test_density_map_fbm_and_centre(tmp_path):
    fbm = _load_text(tmp_path, '[map]\nresolution = "300x125"\nbeta = 2.7\n').density_map()
    assert fbm.shape == (125, 300) and fbm.dtype == np.float64
    assert fbm.min() == 0.0 and fbm.max() == 1.0
    centre = _load_text(tmp_path, '[map]\nkind = "centre"\nresolution = "40x20"\n').density_map()
    assert centre.shape == (20, 40)
    np.testing.assert_allclose(centre, centre[::-1, ::-1], atol=1e-12)  # no noise: exactly symmetric
    assert load_scene("fig6").density_map().shape == (64, 64)
    # Deterministic for a seed, different between seeds.
    a = _load_text(tmp_path, "[scene]\nseed = 1\n").density_map()
    assert np.array_equal(a, _load_text(tmp_path, "[scene]\nseed = 1\n").density_map())
    assert not np.array_equal(a, _load_text(tmp_path, "[scene]\nseed = 2\n").density_map())


def test_density_map_image_relative_to_the_scene_file(tmp_path, monkeypatch):
    folder = tmp_path / "scenes"
    (folder / "maps").mkdir(parents=True)
    pixels = np.zeros((6, 10), np.uint8)
    pixels[:, 5:] = 255  # right half bright
    Image.fromarray(pixels, mode="L").save(folder / "maps" / "tiny.png")
    (folder / "painted.toml").write_text('[map]\nkind = "image"\nimage = "maps/tiny.png"\n')
    (folder / "resampled.toml").write_text('[map]\nkind = "image"\nimage = "maps/tiny.png"\nresolution = "20x12"\n')
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)  # relative to the scene file, not the working directory

    scene = load_scene(str(folder / "painted.toml"))
    assert scene.map.resolution is None and scene.map.shape is None
    assert scene.image_path() == folder / "maps" / "tiny.png"
    density = scene.density_map()
    assert density.shape == (6, 10)
    assert density[:, :5].max() == 0.0 and density[:, 5:].min() == 1.0
    assert load_scene(str(folder / "resampled.toml")).density_map().shape == (12, 20)
    # Relative path from the working directory works too.
    monkeypatch.chdir(tmp_path)
    assert load_scene("scenes/painted.toml").density_map().shape == (6, 10)


# --- docs -----------------------------------------------------------------------------------------------------------


def test_docs_scenes_md_is_up_to_date():
    expected = reference_markdown()
    assert DOCS.read_text(encoding="utf-8") == expected, (
        "docs/scenes.md is out of date; regenerate it with: python -c \"import cumuliform.scene as s; "
        "open('docs/scenes.md', 'w').write(s.reference_markdown())\"")


def test_reference_documents_every_key():
    text = reference_markdown()
    for table, values in Scene(name="x").to_dict().items():
        assert f"## [{table}]" in text
        for key in values:
            assert f"| `{key}` |" in text
    for field in dataclasses.fields(AtmosphereParams):  # meanings come from the dataclass docstrings
        row = next(line for line in text.splitlines() if line.startswith(f"| `{field.name}` |"))
        assert row.rstrip(" |").split("|")[-1].strip(), f"{field.name} has no meaning in the reference"


def test_parse_scene_from_text(tmp_path):
    scene = parse_scene("[scene]\nsteps = 400\n", file="inline", name="mine")
    assert (scene.name, scene.steps, scene.source) == ("mine", 400, None)
    with pytest.raises(SceneError, match=r"^inline: \[scene\] steps = 0: expected"):
        parse_scene("[scene]\nsteps = 0\n", file="inline")


def test_the_readmes_scene_example_loads(tmp_path):
    """The README shows species, wind, lifetime and a camera path in one example: it must stay a valid scene."""
    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text(encoding="utf-8")
    example = readme.split("## Shaping the clouds", 1)[1].split("```toml\n", 1)[1].split("```", 1)[0]
    scene = _load_text(tmp_path, example)
    assert scene.mapping.species == ("humilis", "mediocris", "congestus") and scene.wind.shear_per_km == 3.0
    assert scene.camera.moves and scene.mapping.lifetime_s == 1200.0
