"""The preview's session without a browser: the staged simulation, what each change rebuilds, the loader's errors,
saving, the data-driven controls, the render job and the command line."""

import dataclasses
import socket
import time
from pathlib import Path

import numpy as np
import pytest

from cumuliform.cli import main
from cumuliform.hybrid import HybridSimulation
from cumuliform.preview.controls import CONTROLS, Control, control_specs
from cumuliform.preview.jobs import RenderJob
from cumuliform.preview.session import STAGES, PreviewSession, SessionError
from cumuliform.scene import SceneError, load_scene, parse_scene

TINY = str(Path(__file__).parent / "scenes" / "tiny.toml")
FRAME_STAGES = {"grid", "splat", "render", "tone map"}


@pytest.fixture
def session(cached_default_primitive, tmp_path):
    work = tmp_path / "work"
    work.mkdir()
    return PreviewSession.open(TINY, work)


def test_staged_simulation_is_hybrid_build_to_the_byte(session):
    built = HybridSimulation.build(load_scene(TINY))
    for name in ("x0", "y0", "z0", "tv0", "condensed_step", "condensation_order", "n_condensed"):
        assert np.array_equal(getattr(session.sim.record, name), getattr(built.record, name)), name
    for f in dataclasses.fields(built.genealogy):
        assert np.array_equal(getattr(session.sim.genealogy, f.name), getattr(built.genealogy, f.name)), f.name
    t = session.scene.steps
    assert np.array_equal(session.sim.step(t).positions, built.step(t).positions)


@pytest.mark.parametrize("table, key, value, rebuilt", [
    ("render", "exposure", 3.0, {"tone map"}),
    ("render", "sun_elevation_deg", 20.0, {"sky", "render", "tone map"}),
    ("sky", "aerosol_optical_depth", 0.3, {"sky", "render", "tone map"}),
    ("camera", "view", "above", {"render", "tone map"}),
    ("wind", "shear_per_km", 3.0, {"vapour", "genealogy", "grid", "splat", "render", "tone map"}),
    ("mapping", "selection_ratio", [0.25, 0.6], {"genealogy"} | FRAME_STAGES),
    ("map", "sigma", 0.3, {"density map", "vapour", "genealogy"} | FRAME_STAGES),
    ("scene", "seed", 4, {"density map", "vapour", "genealogy"} | FRAME_STAGES),
])
def test_each_change_rebuilds_what_it_invalidates_and_never_the_primitive(session, table, key, value, rebuilt):
    t = session.scene.steps
    before, _ = session.frame(t)
    state = session.apply([(table, key, value)])
    after, frame_rebuilt = session.frame(t)
    assert state["error"] is None and state["values"][f"{table}.{key}"] == value
    assert set(state["rebuilt"]) | set(frame_rebuilt) == rebuilt
    assert after != before
    assert session.frame(t) == (after, {})  # asked again: the cached picture


def test_stage_names_are_the_pipeline(session):
    session.apply([("map", "beta", 2.5)])
    _, frame_rebuilt = session.frame(300)
    assert list(session.last_rebuilt) + list(frame_rebuilt) == [s for s in STAGES if s != "primitive"]


def test_scene_seed_is_followed_by_the_seeds_the_file_leaves_out(session):
    values = session.apply([("scene", "seed", 11)])["values"]
    assert values["map.seed"] == 11 and values["mapping.seed"] == 11
    values = session.apply([("map", "seed", 5), ("scene", "seed", 12)])["values"]
    assert values["map.seed"] == 5 and values["mapping.seed"] == 12


def test_a_refused_value_shows_the_loaders_error_and_keeps_the_picture(session):
    t = session.scene.steps
    shown, _ = session.frame(t)
    scene = session.scene
    state = session.apply([("map", "beta", 9)])
    with pytest.raises(SceneError) as expected:
        parse_scene(Path(TINY).read_text().replace("[map]\n", "[map]\nbeta = 9\n"), file=TINY)
    assert state["error"] == str(expected.value) == f"{TINY}: [map] beta = 9: expected a number in [0, 5]"
    assert state["error_key"] == "map.beta"
    assert session.scene is scene and session.frame(t)[0] == shown
    # a text where a number belongs, a rule across tables: the loader's words too
    assert session.apply([("map", "beta", "abc")])["error"].endswith('[map] beta = "abc": expected a number')
    state = session.apply([("map", "beta", 3.0), ("mapping", "max_level", 1)])
    assert "[mapping] selection_ratio = [0.3, 0.6]: expected at most max_level = 1 values" in state["error"]
    with pytest.raises(SessionError, match="fix it first"):
        session.save(session.workdir / "x.toml")
    state = session.apply([("mapping", "max_level", 3)])
    assert state["error"] is None and session.scene.mapping.max_level == 3


def test_a_refusal_of_the_simulation_is_one_line_too(session, monkeypatch):
    import cumuliform.preview.session as module
    from cumuliform.mapping import MappingError

    def refuse(*args, **kwargs):
        raise MappingError("the genealogy would pass 400,000,000 cloud particles")

    monkeypatch.setattr(module, "map_copies", refuse)
    state = session.apply([("mapping", "selection_ratio", [0.9])])
    assert state["error"] == f"{TINY}: the genealogy would pass 400,000,000 cloud particles"
    assert session.scene.mapping.selection_ratio == (0.3, 0.6)


def test_save_writes_what_is_on_screen_and_a_painted_map_beside_it(session, tmp_path):
    session.apply([("render", "sun_azimuth_deg", 120.0)])
    picture = session.map_picture()
    picture[:6, :] = 1.0  # a ridge along the far edge
    assert session.paint_map(picture)["error"] is None
    assert session.scene.map.kind == "image" and session.scene.map.resolution == (24, 24)
    target = tmp_path / "tuned.toml"
    files = session.save(target)
    assert files == [target, tmp_path / "tuned_map.png"]
    saved = load_scene(target)
    assert saved.map.image == "tuned_map.png" and saved.render.sun_azimuth_deg == 120.0
    assert np.array_equal(saved.density_map(), session.sim.density)
    assert np.allclose(np.flipud(saved.density_map())[:6], 1.0)  # picture order: row 0 is the far edge
    assert dataclasses.replace(saved, map=session.scene.map) == session.scene
    with pytest.raises(SessionError, match="exists"):
        session.save(target)
    assert session.save(target, overwrite=True) == files
    # back to noise: the picture is dropped, and comes back with kind = "image"
    assert session.apply([("map", "kind", "centre")])["error"] is None and session.scene.map.image is None
    assert session.apply([("map", "kind", "image")])["error"] is None and session.scene.map.image is not None
    assert session.reset_map()["error"] is None and session.scene.map == load_scene(TINY).map


def test_a_loaded_picture_becomes_the_map_at_its_resolution(session, tmp_path):
    from PIL import Image

    gradient = np.tile(np.linspace(0, 255, 200).astype(np.uint8), (100, 1))
    path = tmp_path / "paint.jpg"
    Image.fromarray(gradient).convert("RGB").save(path)
    state = session.load_picture(path.read_bytes(), "paint.jpg")
    assert state["error"] is None and session.sim.density.shape == (24, 24)
    assert np.all(np.diff(session.sim.density[12]) >= 0)  # brighter to the east
    state = session.load_picture(b"not a picture", "broken.png")
    assert "[map] image" in state["error"] and "not a readable image" in state["error"]


def test_frames_outside_the_scene_are_refused(session):
    with pytest.raises(SessionError, match="0 to 420"):
        session.frame(421)


def test_controls_come_from_the_declarations():
    specs = {spec["id"]: spec for spec in control_specs()}
    assert len(specs) == len(CONTROLS)
    beta = specs["map.beta"]
    assert (beta["kind"], beta["min"], beta["max"], beta["slider"]) == ("float", 0.0, 5.0, [0.0, 5.0])
    assert specs["camera.view"]["choices"] == ["side", "above", "below", "ground", "aerial", "custom"]
    assert specs["mapping.species"]["kind"] == "choices" and "congestus" in specs["mapping.species"]["choices"]
    assert specs["mapping.selection_ratio"]["kind"] == "floats" and specs["mapping.selection_ratio"]["item"] == "float"
    assert specs["scene.seed"]["slider"] == [0, 999] and specs["scene.seed"]["max"] is None
    assert specs["map.resolution"]["slider"] is None  # a pair: typed as "NXxNY"
    # a new key is one more line: it appears with the range and words of its declaration
    wind = control_specs((Control("wind", "speed_m_s"),))[0]
    assert wind["unit"] == "m/s" and wind["slider"] == [wind["min"], wind["max"]] and "wind" in wind["doc"].lower()
    with pytest.raises(KeyError, match=r"\[wind\] wind_speed: no such scene key"):
        Control("wind", "wind_speed").spec()


@pytest.mark.slow
def test_render_animation_runs_cumuliform_run_and_reports_progress(session, tmp_path):
    session.apply([("render", "every_steps", 40)])
    out = tmp_path / "render"
    scene_file, scene = session.save_for_run(out)
    job = RenderJob(scene_file, out, scene.to_dict(), session.animation_steps())
    assert job.shown_command == f"cumuliform run {scene_file} --out {out} --quiet"
    deadline = time.monotonic() + 120
    while job.status()["state"] == "running" and time.monotonic() < deadline:
        time.sleep(0.2)
    status = job.status()
    assert status["state"] == "done", status
    assert status["done"] == status["total"] == len(session.animation_steps()) == 4  # 335, 375, 415, 420
    assert set(status["files"]) == {"animation.mp4", "animation.gif", "contact_sheet.png"}
    assert load_scene(scene_file) == scene
    # the same folder for another scene: refused before its scene.toml is touched, unless overwrite
    session.apply([("camera", "view", "above")])
    with pytest.raises(SessionError, match="holds the output of another run"):
        session.save_for_run(out)
    assert load_scene(scene_file) == scene
    scene_file, scene = session.save_for_run(out, overwrite=True)
    job = RenderJob(scene_file, out, scene.to_dict(), session.animation_steps(), overwrite=True)
    job.cancel()
    assert job.status()["state"] in ("cancelled", "done")


def test_preview_command_errors_are_one_line(cached_default_primitive, capsys):
    assert main(["preview", "fig77"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("cumuliform: error: fig77: no such preset or scene file (did you mean") and "\n" not in err
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        assert main(["preview", TINY, "--no-browser", "--port", str(port)]) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err.startswith(f"cumuliform: error: --host 127.0.0.1 --port {port}: cannot listen there (")


def test_the_preview_trades_noise_for_speed_but_keeps_the_frames_light(cached_default_primitive):
    """PREVIEW_SETTINGS (fewer paths, longer steps, no adaptive anti-aliasing) against a frame's defaults on the
    same grid, camera and lights: the clouds' mean radiance within 3 %, the pixels within 12 % RMSE (measured:
    0.994 and 5.7 %)."""
    from cumuliform.frames import simulation_grid
    from cumuliform.preview.session import preview_params, render_preview
    from cumuliform.render import render
    from cumuliform.render.sky_params import SceneLights
    from cumuliform.volume import step_density

    scene = load_scene(TINY)
    sim = HybridSimulation.build(scene)
    params = preview_params(scene.render, 160)
    grid = simulation_grid(sim, params.steps(sim.steps, sim.record.first_condensation_step), params.max_voxels)
    density = step_density(sim.step(sim.steps), grid, 1, ceiling=sim.max_cloud_water()).density
    camera = scene.camera.camera(grid, params.width, params.height, sim.steps)
    lights = SceneLights.of_scene(scene, params)(camera)
    quick = render_preview(density, grid, camera, lights, params).sum(axis=2)
    full = render(density, grid, camera, *lights, params.shading, params.settings()).sum(axis=2)
    background = render(np.zeros_like(density), grid, camera, *lights, params.shading, params.settings()).sum(axis=2)
    cloud = np.abs(full - background) > 0.05 * full.max()
    assert cloud.sum() > 200
    assert abs(quick[cloud].mean() / full[cloud].mean() - 1.0) < 0.03
    assert np.sqrt(np.mean((quick[cloud] - full[cloud]) ** 2)) / full[cloud].mean() < 0.12
