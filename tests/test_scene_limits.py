"""Load-time limits of scene files: every rule across keys refuses in one line naming its key, and each limit is the
one the code that uses the key applies (renderer, video encoder, noise, atmosphere)."""

from __future__ import annotations

import dataclasses
import struct
import zlib
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from cumuliform import noise
from cumuliform.atmosphere import MAX_PARTICLES, AtmosphereParams, generate, simulate
from cumuliform.declare import rules_of
from cumuliform.export.video import even_size, write_mp4
from cumuliform.render.params import MAX_IMAGE_SIDE, RenderParams
from cumuliform.render.renderer import RenderSettings
from cumuliform.scene import Scene, SceneError, load_scene
from cumuliform.scene.schema import MIN_SIGMA, _rise, table_classes
from cumuliform.validation import ParameterError


def _error(tmp_path: Path, text: str) -> SceneError:
    path = tmp_path / "limits.toml"
    path.write_text(text, encoding="utf-8")
    with pytest.raises(SceneError) as info:
        load_scene(str(path))
    message = str(info.value)
    assert "\n" not in message and message.startswith(f"{path}: [")
    return info.value


# (scene file, table, key, a fragment of the message: the limit or the estimate)
RULE_CASES = [
    ("[atmosphere]\nWp_min = 5\nWp_max = 1\n", "atmosphere", "Wp_max", ">= Wp_min = 5.0"),
    ("[atmosphere]\nPvz_min_m = 300\nPvz_max_m = 300\n", "atmosphere", "Pvz_max_m", "> Pvz_min_m = 300.0"),
    ("[atmosphere]\nTv_max_C = 20\n", "atmosphere", "Tv_max_C", ">= Tv_min_C = 26.0"),
    ("[atmosphere]\ndt_s = 5\n", "atmosphere", "dt_s", "frame_dt_s = 10.0"),
    ('[map]\nresolution = "300x125"\n[atmosphere]\nWp_max = 448\n', "atmosphere", "Wp_max",
     "up to 16,800,000 on 37,500 cells"),
    ('[map]\nresolution = "8x8"\n[atmosphere]\nWp_max = 0.5\n[mapping]\nselection_ratio = 0.01\n', "mapping",
     "selection_ratio", "M[1] = 0.01 of at most 64"),
    ("[mapping]\nselection_ratio = 0\n", "mapping", "selection_ratio", "M[1] > 0"),
    ("[mapping]\nmax_level = 2\nselection_ratio = [0.2, 0.3, 0.4]\n", "mapping", "selection_ratio",
     "at most max_level = 2 values"),
    ("[mapping]\nmax_level = 3\nwindow_steps = [60, 50, 40]\n", "mapping", "window_steps", "at most 2 values"),
    ("[primitive]\nparticles = 1048576\nframes = 2000\n", "primitive", "particles", "39 GiB of frames"),
    ("[scene]\nsteps = 300\n", "scene", "steps", "no vapour particle condenses before step 353"),
    ("[scene]\nsteps = 5000\n", "scene", "steps", "<= 3568"),
    ('[scene]\nsteps = 3000\n[map]\nresolution = "4096x4096"\n[atmosphere]\nWp_max = 1\n', "scene", "steps",
     "the vapour record would take up to 119 GiB"),
    ("[render]\nstart_step = 600\n", "render", "start_step", "<= [scene] steps = 500"),
    ("[wind]\nheights_m = [0, 1000]\nspeeds_m_s = [1]\ndirections_deg = [0, 0]\n", "wind", "heights_m",
     "one speed and one direction per height"),
    ("[wind]\nspeed_m_s = 90\nshear_per_km = 10\n", "wind", "shear_per_km", "keeps the wind within 100 m/s"),
    ('[camera]\nview = "custom"\nposition_m = [0, 0, 2]\n', "camera", "view", "3 numbers each"),
    ('[mapping]\nspecies = ["figure2", "congestus"]\n', "mapping", "species_thresholds", "1 map value for 2 species"),
    ('[camera]\nview = "custom"\nkey_steps = [10, 5]\n', "camera", "key_steps", "ascending steps"),
    ("[render]\nstart_step = 300\nend_step = 200\n", "render", "start_step", "<= end_step = 200"),
    ("[render]\nend_step = 501\n", "render", "end_step", "<= [scene] steps = 500"),
    ("[render]\nframes = [100, 600]\n", "render", "frames", "600 is not"),
    ("[paper]\nframes_shown = [100, 501]\n", "paper", "frames_shown", "<= [scene] steps = 500"),
    ("[render]\nwidth = 9000\nheight = 9000\n", "render", "width", "9000 x 9000 = 81,000,000"),
    ('[render]\nrenderer = "mitsuba"\nmitsuba_spp = 4096\nwidth = 1920\nheight = 1080\n', "render", "mitsuba_spp",
     "4096 x 1920 x 1080 = 8,493,465,600"),
    ("[render]\nsun_strength = 0\nsky_strength = 0\n", "render", "sun_strength", "every frame would be black"),
    ("[scene]\nsteps = 1200\n[render]\nwidth = 8192\nheight = 8192\nevery_steps = 1\n", "render", "every_steps",
     "1,201 frames of 8192x8192"),
    ('[map]\nresolution = "8193x8192"\n', "map", "resolution", "8193 x 8192 = 67,117,056"),
    ('[map]\nimage = "a.png"\n', "map", "image", 'no image with kind = "fbm"'),
    ('[map]\nkind = "image"\nimage = "huge.png"\n', "map", "image", "8193x8192 = 67,117,056"),
    ("[sky]\nturbidity = 3\naerosol_optical_depth = 0.2\n", "sky", "turbidity", "not set together"),
    ("[sky]\nground_albedo = [0.1, 0.2]\n", "sky", "ground_albedo", "3 albedos (red, green, blue), not 2"),
    ('[sky]\nground_texture = "image"\n', "sky", "ground_image", 'a path to a picture'),
    ('[sky]\nground_image = "a.png"\n', "sky", "ground_image", 'not set with ground_texture = "none"'),
]


def _huge_png_header(path: Path, width: int, height: int) -> None:
    """A PNG that claims width x height pixels but holds one row: its header is all a size check may read."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    header = struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", header) + chunk(b"IDAT", zlib.compress(b"\0" * 10))
                     + chunk(b"IEND", b""))


@pytest.mark.parametrize("text, table, key, fragment", RULE_CASES, ids=[f"{c[1]}.{c[2]}" for c in RULE_CASES])
def test_every_rule_refuses_in_one_line_naming_its_key(tmp_path, text, table, key, fragment):
    _huge_png_header(tmp_path / "huge.png", 8193, 8192)
    error = _error(tmp_path, text)
    assert (error.table, error.key) == (table, key)
    assert error.problem.startswith(f"[{table}] {key}")
    assert fragment in error.problem, error.problem


def test_every_declared_rule_has_a_case():
    declared = Counter((r.table or cls.TABLE, r.key) for cls in table_classes().values() for r in rules_of(cls))
    declared -= Counter({("scene", "primitive"): 1})  # only code can change the primitive's physics
    covered = Counter((table, key) for _, table, key, _ in RULE_CASES)
    assert not declared - covered, f"rules without a case in RULE_CASES: {declared - covered}"


def test_the_limits_hold_at_their_edges(tmp_path):
    edges = ('[scene]\nsteps = 3568\n[map]\nresolution = "4096x4096"\n[atmosphere]\nWp_max = 1\n'
             "[render]\nevery_steps = 3568\n")  # vapour particles exactly 2^24, but a 141 GiB record
    assert "vapour record" in _error(tmp_path, edges).problem
    path = tmp_path / "edge.toml"
    path.write_text('[scene]\nsteps = 3000\n[map]\nresolution = "4096x4096"\n[atmosphere]\nWp_max = 0.5\n'
                    '[render]\nwidth = 8192\nheight = 8192\nrenderer = "mitsuba"\nmitsuba_spp = 64\n'
                    "every_steps = 8\n[primitive]\nparticles = 1048576\nframes = 1024\n", encoding="utf-8")
    scene = load_scene(str(path))  # every size exactly at, or just under, its limit
    assert scene.map_cells() * 1 == MAX_PARTICLES
    assert scene.render.mitsuba_spp * scene.render.width * scene.render.height == 2**32


def test_a_scene_changed_with_replace_is_checked_across_tables():
    scene = load_scene("fig6")
    with pytest.raises(ParameterError) as info:
        dataclasses.replace(scene, render=dataclasses.replace(scene.render, start_step=600))
    assert (info.value.table, info.value.key, info.value.value) == ("render", "start_step", 600)
    with pytest.raises(ParameterError, match="octaves = 17"):
        dataclasses.replace(scene.render, octaves=17)


def test_bad_values_from_several_tables_are_counted(tmp_path):
    error = _error(tmp_path, "[scene]\nsteps = 0\n[render]\noctaves = 17\nfps = 0\n")
    assert error.problem == "[scene] steps = 0: expected a whole number of steps in [1, 100000] (and 2 more problems)"


def test_unreadable_and_flat_pictures_are_refused_at_load(tmp_path):
    (tmp_path / "junk.png").write_bytes(b"not a picture")
    Image.fromarray(np.full((16, 16), 7, np.uint8), mode="L").save(tmp_path / "flat.png")
    assert "not a readable image" in _error(tmp_path, '[map]\nkind = "image"\nimage = "junk.png"\n').problem
    assert "image is constant" in _error(tmp_path, '[map]\nkind = "image"\nimage = "flat.png"\n').problem


# --- each limit is the one the code that uses the key applies -------------------------------------------------


def test_octaves_are_what_render_settings_take():
    assert RenderParams(octaves=16).settings().octaves == 16
    with pytest.raises(ValueError):
        RenderSettings(octaves=17)
    with pytest.raises(ValueError, match="octaves = 17"):
        RenderParams(octaves=17)


def test_the_widest_image_is_the_widest_libx264_encodes(tmp_path):
    """libx264 (imageio-ffmpeg's ffmpeg) refuses frames over 16384 pixels on a side; an odd side is padded."""
    assert even_size(MAX_IMAGE_SIDE - 1, 17) == (MAX_IMAGE_SIDE, 18)
    write_mp4([np.zeros((16, MAX_IMAGE_SIDE - 1, 3), np.uint8)], tmp_path / "widest.mp4", preset="ultrafast")
    with pytest.raises(RuntimeError, match="invalid width x height"):
        write_mp4([np.zeros((16, MAX_IMAGE_SIDE + 1, 3), np.uint8)], tmp_path / "too_wide.mp4", preset="ultrafast")
    with pytest.raises(ValueError, match="width = 16385"):
        RenderParams(width=MAX_IMAGE_SIDE + 1)


def test_fps_is_what_the_video_writer_takes(tmp_path):
    frames = [np.zeros((16, 16, 3), np.uint8)] * 2
    write_mp4(frames, tmp_path / "fast.mp4", fps=RenderParams(fps=1000).fps, preset="ultrafast")
    with pytest.raises(ValueError, match="fps"):
        write_mp4(frames, tmp_path / "faster.mp4", fps=1001)
    with pytest.raises(ValueError, match="fps = 1001"):
        RenderParams(fps=1001)


@pytest.mark.parametrize("shape", [(8, 8), (9, 9), (8, 64), (1000, 1000)])
def test_the_narrowest_centre_bump_still_makes_a_map(shape):
    density = noise.centre_high_map(shape, sigma=MIN_SIGMA)
    assert density.min() == 0.0 and density.max() == 1.0
    with pytest.raises(ValueError, match="flat"):  # far below it, an even-sided map underflows to nothing
        noise.centre_high_map((8, 8), sigma=0.002)


def test_the_vapour_bound_is_the_one_generate_applies(tmp_path):
    wp_max = MAX_PARTICLES / 64 + 1  # an 8x8 map
    error = _error(tmp_path, f'[map]\nresolution = "8x8"\n[atmosphere]\nWp_max = {wp_max!r}\n')
    assert error.key == "Wp_max"
    with pytest.raises(ValueError, match="more than"):
        generate(AtmosphereParams(Wp_max=wp_max), np.full((8, 8), 0.5), np.random.default_rng(0))


@pytest.mark.parametrize("changes", [{}, {"Tv_min_C": 24.0}, {"Tv_min_C": 24.0, "Pvz_max_m": 700.0}])
def test_the_replayed_first_condensation_is_the_runs_earliest(changes):
    """The two extreme particles condense no later than any particle of a run, and exactly at its first
    condensation when the run has particles at both extremes (eq. 4 "paper" heights, densities 0 and 1)."""
    params = AtmosphereParams(height_spread="paper", Wp_min=1.0, Wp_max=1.0, **changes)
    density = noise.fbm_noise((16, 16), 3.0, seed=2)
    record = simulate(params, density, 450, seed=3)
    earliest, _ = _rise(params, 450)
    assert record.first_condensation_step == earliest >= 0
    jittered = simulate(dataclasses.replace(params, height_spread="jitter"), density, 450, seed=3)
    assert jittered.first_condensation_step >= earliest


def test_scene_in_code_checks_sizes_without_reading_a_file():
    with pytest.raises(ParameterError, match="no vapour particle condenses"):
        Scene(steps=100)
    assert Scene(steps=353).steps == 353


def test_errors_pickle_whole(tmp_path):
    """Errors cross process boundaries (Dask workers) with their fields."""
    import pickle

    error = _error(tmp_path, "[render]\noctaves = 17\n")
    again = pickle.loads(pickle.dumps(error))
    assert (str(again), again.table, again.key, again.value, again.expected) == (
        str(error), "render", "octaves", 17, "an integer in [1, 16]")
    with pytest.raises(ParameterError) as info:
        RenderParams(octaves=17)
    copy = pickle.loads(pickle.dumps(info.value))
    assert (str(copy), copy.table, copy.key, copy.value) == (str(info.value), "render", "octaves", 17)
