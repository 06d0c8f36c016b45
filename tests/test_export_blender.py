"""cumuliform's files and add-on in Blender: Debian's Blender 3.4 (headless; required under CI), and current Blender
as the ``bpy`` module where CUMULIFORM_BPY_PYTHON names a Python that has it (optional: the wheel is large;
``python3 -m venv V && V/bin/pip install 'bpy==4.5.*'``, then CUMULIFORM_BPY_PYTHON=V/bin/python).

Checked: an exported frame imports and renders; the add-on (zip, panel settings, operator) runs a scene in the
background and imports one Volume sequence, with frames, frame rate, material, sun and camera from the run, and its
Cycles picture has the cloud where cumuliform's own picture has it; the vel grid motion-blurs; the USD stage opens in
Blender's USD importer with its volume.
"""

import json
import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from cumuliform.blender import ADDON_FOLDER, ADDON_NAME, write_addon_zip
from cumuliform.blender.cumuliform_blender import plan
from cumuliform.cli import main
from cumuliform.export.vdb import pad_velocity, write_vdb
from cumuliform.grid import GridSpec
from cumuliform.render import tonemap
from cumuliform.render.camera import Camera
from cumuliform.render.registry import RENDERERS
from cumuliform.render.sky_params import SceneLights
from cumuliform.scene import load_scene

HERE = Path(__file__).parent
SCRIPTS = HERE / "blender"
TINY = HERE / "scenes" / "tiny.toml"
BLENDER = shutil.which("blender")
BPY_PYTHON = os.environ.get("CUMULIFORM_BPY_PYTHON")


def _blender(kind: str) -> str:
    if kind == "debian":
        if BLENDER is None:
            if os.environ.get("CI"):
                pytest.fail("CI must have Blender (Debian's blender package; .ci/run installs it)")
            pytest.skip("Blender is not installed (apt-get install blender)")
        return BLENDER
    if not BPY_PYTHON:
        pytest.skip("CUMULIFORM_BPY_PYTHON is not set (a Python with the bpy module, Blender 4.5 or later)")
    return BPY_PYTHON


KINDS = ["debian", "bpy"]


def run_in_blender(kind: str, script: str, args: list[str], home: Path, timeout: int = 900) -> dict:
    """Run a script of tests/blender in Blender (Debian's, headless, or the bpy module), with its user folders in
    ``home``; the JSON line it prints."""
    program = _blender(kind)
    command = ([program, "-b", "--factory-startup", "--python", str(SCRIPTS / script), "--", *args]
               if kind == "debian" else [program, str(SCRIPTS / script), *args])
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}
    env.update(BLENDER_USER_SCRIPTS=str(home / "scripts"), BLENDER_USER_CONFIG=str(home / "config"),
               BLENDER_USER_RESOURCES=str(home / "resources"), BLENDER_USER_DATAFILES=str(home / "datafiles"))
    done = subprocess.run(command, capture_output=True, text=True, timeout=timeout, env=env)
    lines = [line for line in done.stdout.splitlines() if line.startswith("CUMULIFORM_JSON ")]
    assert done.returncode == 0 and lines, (done.stdout[-3000:], done.stderr[-3000:])
    return json.loads(lines[-1].split(" ", 1)[1])


# --- an exported frame --------------------------------------------------------------------------------------------


@pytest.mark.parametrize("kind", KINDS)
def test_blender_imports_and_renders_an_exported_frame(tmp_path, kind):
    n = 48
    z, y, x = np.mgrid[0:n, 0:n, 0:n]
    blob = np.exp(-((x - 24) ** 2 + (y - 24) ** 2 + (z - 20) ** 2) / (2 * 8.0 ** 2))
    density = (2e-3 * blob * (blob > 0.05)).astype(np.float32)
    grid = GridSpec(origin=(-1200.0, -1200.0, 500.0), voxel_size=50.0, shape=density.shape)
    vdb = tmp_path / "cloud_0001.vdb"
    write_vdb(vdb, {"density": density}, grid=grid)
    out = tmp_path / "render.png"
    found = run_in_blender(kind, "render_vdb.py", [str(vdb), str(out)], tmp_path)
    assert "density" in found["grids"]
    # Blender places the volume where the file says, in world metres, z up: its box (whole 8^3 leaf nodes of
    # voxel centres) holds the active voxels' centres and ends within one leaf of them
    active = np.argwhere(density > 0)[:, ::-1]  # (i, j, k) = (x, y, z) indices
    lo_active = grid.origin + (active.min(axis=0) + 0.5) * grid.voxel_size
    hi_active = grid.origin + (active.max(axis=0) + 0.5) * grid.voxel_size
    leaf = 8 * grid.voxel_size
    assert np.all(np.asarray(found["lo"]) <= lo_active + 1e-3) and np.all(np.asarray(found["lo"]) > lo_active - leaf)
    assert np.all(np.asarray(found["hi"]) >= hi_active - 1e-3) and np.all(np.asarray(found["hi"]) < hi_active + leaf)
    image = np.asarray(Image.open(out).convert("L"), np.float64)
    assert image.shape == (60, 80)
    assert image.max() > 20 and image.std() > 3  # the lit cloud against the black world


# --- the add-on without Blender -----------------------------------------------------------------------------------


def test_the_addon_zip_holds_the_addon_and_this_pythons_path(tmp_path, capsys):
    out = tmp_path / "cumuliform_blender.zip"
    assert main(["blender-addon", "--out", str(out)]) == 0
    with zipfile.ZipFile(out) as archive:
        names = archive.namelist()
        config = json.loads(archive.read(f"{ADDON_NAME}/config.json"))
    assert sorted(names) == sorted([f"{ADDON_NAME}/{p.name}" for p in ADDON_FOLDER.glob("*.py")]
                                   + [f"{ADDON_NAME}/config.json"])
    assert config["python"] == sys.executable and "fig6" in config["presets"]
    assert out.read_bytes() == write_addon_zip(tmp_path / "again.zip").read_bytes()  # no dates inside
    capsys.readouterr()
    assert main(["blender-addon", "--path"]) == 0
    assert capsys.readouterr().out.strip() == str(ADDON_FOLDER)
    assert main(["blender-addon", "--out", str(tmp_path / "addon.tar")]) == 2
    assert main(["blender-addon", "--python", str(tmp_path / "nowhere")]) == 2
    assert not (tmp_path / "addon.tar").exists()


def test_the_addon_reads_cumuliforms_progress_bars():
    progress = plan.Progress()
    text = ("\rprimitive:  10%|#         | 15/154 [00:01<00:10, 12.3frame/s]\rgenealogy: 100%|##########| "
            "421/421 [00:00<00:00]\n\rrender:   0%|          | 0/6 [00:00<?, ?step/s]\rrender:  50%|#####     | "
            "3/6 [00:01<00:01,  2.1step/s]")
    progress = plan.parse_progress(text, progress)
    assert (progress.phase, progress.done, progress.total) == ("render", 3, 6)
    assert progress.fraction == pytest.approx(0.1 + 0.9 * 0.5) and progress.text() == "render 3/6"
    assert plan.parse_progress("cumuliform: error: something", progress) == progress


def test_the_addon_runs_cumuliforms_own_command():
    command = plan.run_command("/py", "fig6", "/out/fig6", 400, -1, 2, ["velocity", "temperature"], True, False)
    assert command == ["/py", "-m", "cumuliform.cli", "run", "fig6", "--out", "/out/fig6", "--export", "vdb",
                       "--no-gif", "--frames", "400:", "--every", "2", "--vdb-grids", "velocity,temperature",
                       "--half"]
    from cumuliform.cli import build_parser

    args = build_parser().parse_args(command[3:])  # the command line cumuliform itself accepts
    assert (args.frames, args.every, args.grids, args.half) == ("400:", 2, ("density", "velocity", "temperature"),
                                                                True)


def test_blender_frames_map_to_the_steps_of_the_video():
    steps = [335, 355, 375, 395, 415, 420]  # every 20 steps, and the last one
    offsets = plan.frame_offsets(steps)
    # Blender's sequence loads file number k - frame_start + 1 + offset at frame k (frame_start = 1)
    assert [k + offset for k, offset in enumerate(offsets, start=1)] == steps
    assert plan.step_spacing(steps) == 20 and plan.step_spacing([7]) == 1
    assert len(set(plan.frame_offsets(range(400, 421)))) == 1  # every step: one constant offset


@pytest.mark.parametrize("view", ["side", "above", "below"])
def test_the_addon_camera_is_cumuliforms_camera(view):
    camera = Camera.view(((0.0, 0.0, 0.0), (3000.0, 2000.0, 1500.0)), view, width=96, height=64)
    m = np.array(plan.look_at_columns(list(camera.position), list(camera.target), list(camera.up)))
    forward, right, true_up = camera.basis()
    # Blender's camera looks along its local -z, with local +x to the right of the picture and +y up
    np.testing.assert_allclose(m[:3, 0], right, atol=1e-12)
    np.testing.assert_allclose(m[:3, 1], true_up, atol=1e-12)
    np.testing.assert_allclose(-m[:3, 2], forward, atol=1e-12)
    np.testing.assert_allclose(m[:3, 3], camera.position, atol=1e-9)
    sun = np.array(plan.sun_columns([0.3, -0.5, 0.8]))
    np.testing.assert_allclose(sun[:3, 2], np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8]))


# --- the add-on in Blender ----------------------------------------------------------------------------------------


def _cloud_mask(cloud: np.ndarray, empty: np.ndarray, threshold: float) -> np.ndarray:
    return np.abs(cloud.astype(np.float64) - empty.astype(np.float64)).max(axis=2) > threshold


@pytest.mark.parametrize("kind", KINDS)
def test_the_addon_runs_a_scene_and_its_cloud_is_where_cumuliform_draws_it(tmp_path, cached_default_primitive,
                                                                          kind):
    scene_file = tmp_path / "tiny_no_ground.toml"  # no ground: the comparison is of the cloud, not its shadow
    scene_file.write_text(TINY.read_text().replace("max_voxels = 150000", "max_voxels = 150000\nground = false"))
    addon = write_addon_zip(tmp_path / "cumuliform_blender.zip")
    report = run_in_blender(kind, "addon_check.py", [str(addon), str(scene_file), str(tmp_path / "runs"),
                                                     str(tmp_path / "blender"), "400", "420", "5"], tmp_path)
    assert report["operator"] == ["FINISHED"], report["status"]
    run = tmp_path / "runs" / "tiny_no_ground"
    scene = json.loads((run / "exports" / "scene.json").read_text())
    steps = [f["step"] for f in scene["frames"]]
    assert steps == [400, 405, 410, 415, 420]
    # one Volume object playing the sequence: Blender frame k loads step k's file, at the video's frame rate
    assert sorted(t for t, _ in report["objects"]) == ["CAMERA", "LIGHT", "VOLUME"]
    assert report["fps"] == scene["fps"] and report["fps_base"] == 1.0
    assert report["frame_range"] == [1, 5] and report["resolution"] == [96, 64]
    volume = report["volume"]
    assert volume["is_sequence"] and (volume["frame_start"], volume["frame_duration"]) == (1, 5)
    assert {int(k): v["file"] for k, v in report["frames"].items()} == {
        k: f"cloud.{s:04d}.vdb" for k, s in enumerate(steps, start=1)}
    assert all(v["grids"] == ["density", "temperature", "vel"] for v in report["frames"].values())
    # motion blur from the vel grid, in metres per frame: a frame spans dt x 5 steps
    assert (volume["velocity_grid"], volume["velocity_unit"]) == ("vel", "FRAME")
    assert volume["velocity_scale"] == pytest.approx(scene["dt_s"] * 5)
    assert report["material"] == {"density": scene["material"]["extinction_per_qc"], "density_attribute": "density",
                                  "temperature_attribute": "temperature"}
    view = scene["frames"][-1]["camera"]
    np.testing.assert_allclose(report["camera"]["location"], view["position"], rtol=1e-6)
    forward = np.subtract(view["target"], view["position"])
    np.testing.assert_allclose(report["camera"]["forward"], forward / np.linalg.norm(forward), atol=1e-6)
    assert report["camera"]["fov_y_deg"] == pytest.approx(view["fov_deg"], rel=1e-6)
    np.testing.assert_allclose(report["sun"]["toward"], scene["frames"][-1]["sun"]["direction"], atol=1e-6)
    # a run with a ground gets a Lambertian plane at z = 0 (not a copy of the cloud's volume material)
    assert report["ground"]["nodes"] == ["ShaderNodeBsdfDiffuse", "ShaderNodeOutputMaterial"]
    assert report["ground"]["z"] == [0.0] * 4
    np.testing.assert_allclose(report["ground"]["colour"], [0.1, 0.2, 0.3], rtol=1e-6)
    assert report["world_nodes"] == ["ShaderNodeBackground", "ShaderNodeOutputWorld"]
    assert report["sun"]["energy"] == pytest.approx(scene["frames"][-1]["sun"]["strength"], rel=1e-6)

    # the cloud's pixels: Blender's (its picture minus the same without the volume) against cumuliform's (its frame
    # minus its renderer's picture of an empty grid from the same camera)
    loaded = load_scene(scene_file)
    params = loaded.render
    g = scene["grid"]
    grid = GridSpec(tuple(g["origin"]), g["voxel_size"], tuple(g["shape_xyz"][::-1]))
    camera = Camera(view["position"], view["target"], view["up"], view["fov_deg"], view["width"], view["height"])
    hdr = RENDERERS[params.renderer].render(np.zeros(grid.shape, np.float32), grid, camera,
                                            SceneLights.of_scene(loaded, params)(camera), params, 2, 420)
    ours = _cloud_mask(np.asarray(Image.open(run / "frames" / "frame_00420.png").convert("RGB")),
                       tonemap(hdr, params.exposure), 8)
    theirs = _cloud_mask(np.asarray(Image.open(tmp_path / "blender_cloud.png").convert("RGB")),
                         np.asarray(Image.open(tmp_path / "blender_empty.png").convert("RGB")), 10)
    assert ours.sum() > 200  # the cloud covers a good part of the 96 x 64 picture
    overlap = (ours & theirs).sum() / (ours | theirs).sum()
    shift = np.linalg.norm(np.argwhere(ours).mean(axis=0) - np.argwhere(theirs).mean(axis=0))
    assert overlap > 0.8 and shift < 1.5, (overlap, shift)  # measured: 0.93, 0.5 px (Blender 3.4); 0.92, 0.7 px (4.5)
    blurred = np.asarray(Image.open(tmp_path / "blender_blur.png").convert("RGB"), np.float64)
    assert np.abs(blurred - np.asarray(Image.open(tmp_path / "blender_cloud.png").convert("RGB"))).mean() > 0.5


@pytest.mark.parametrize("kind", KINDS)
def test_the_vel_grid_motion_blurs_the_cloud_along_its_velocity(tmp_path, kind):
    """A thin ball (optical depth 0.5 through its middle) moving 20 m a frame along +x (its vel grid padded as a
    run pads it), one frame of shutter: Cycles smears it along x and not along z, so Blender reads the vec3s grid,
    its components and its units as written. A box blur of length L adds L^2 / 12 to the variance of the ball's
    (nearly linear) shadow along x: 33 m^2 here."""
    n, speed = 48, 20.0
    z, y, x = np.mgrid[0:n, 0:n, 0:n] - (n - 1) / 2
    density = np.where(x ** 2 + y ** 2 + z ** 2 < 12 ** 2, 1e-4, 0.0).astype(np.float32)
    vel = np.zeros((n, n, n, 3), np.float32)
    vel[density > 0] = (speed, 0.0, 0.0)
    grid = GridSpec(origin=(-n, -n, -n), voxel_size=2.0, shape=density.shape)  # centred on the origin
    path = tmp_path / "moving.0001.vdb"
    write_vdb(path, {"density": density, "vel": pad_velocity(vel, density, 8)}, grid=grid,
              grid_class={"vel": "unknown"})
    found = run_in_blender(kind, "motion_blur.py", [str(path), str(tmp_path / "blob")], tmp_path)
    assert found["grids"] == ["density", "vel"]
    spread = {}
    for name in ("sharp", "blur"):
        srgb = np.asarray(Image.open(tmp_path / f"blob_{name}.png"), np.float64)[..., :3].mean(axis=2) / 65535
        linear = np.where(srgb <= 0.04045, srgb / 12.92, ((srgb + 0.055) / 1.055) ** 2.4)
        shadow = 1.0 - linear / np.median(linear[:, :10])  # black smoke before a white sky, one metre a pixel
        shadow[shadow < 0.01] = 0.0  # the sky's noise
        rows, cols = np.indices(shadow.shape)
        mass = shadow.sum()
        spread[name] = [((c - (c * shadow).sum() / mass) ** 2 * shadow).sum() / mass for c in (cols, rows)]
    (x0, z0), (x1, z1) = spread["sharp"], spread["blur"]
    assert abs(x0 - z0) < 0.05 * z0  # a ball
    assert 0.5 * speed ** 2 / 12 < x1 - x0 < 1.5 * speed ** 2 / 12 and abs(z1 - z0) < 0.1 * speed ** 2 / 12, spread


@pytest.mark.parametrize("kind", ["bpy"])
def test_blenders_usd_importer_opens_the_stage_with_its_volume(tmp_path, cached_default_primitive, kind):
    """Every step rendered (Blender's importer reads a time-sampled filePath as a numbered sequence, one number a
    time code); Debian's Blender 3.4 has no USD importer, so only current Blender (bpy) is asked."""
    _blender(kind)
    out = tmp_path / "run"
    assert main(["run", str(TINY), "--out", str(out), "--frames", "410:414", "--every", "1", "--export", "usd",
                 "--vdb-grids", "velocity", "--quiet", "--no-gif"]) == 0
    report = run_in_blender(kind, "usd_import.py", [str(out / "exports" / "scene.usda")], tmp_path)
    types = [t for t, _ in report["objects"]]
    assert types.count("VOLUME") == 1 and "CAMERA" in types and "LIGHT" in types and "POINTCLOUD" in types
    assert report["volume"]["is_sequence"] and report["frame_range"] == [410, 414]
    assert {int(k): v["file"] for k, v in report["frames"].items()} == {s: f"cloud.{s:04d}.vdb"
                                                                         for s in range(410, 415)}
    assert all(v["grids"] == ["density", "vel"] for v in report["frames"].values())
