"""What artists' tools get from a run: the OpenVDB sequence (names, one transform, the vel grid), exports/scene.json,
and the USD stage; checked against the simulation, OpenVDB (pyopenvdb) and USD's own validators."""

import dataclasses
import json
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest

from cumuliform.export import vdb
from cumuliform.export.base import FrameSizes
from cumuliform.export.particles import read_usd_points
from cumuliform.export.registry import choose_outputs
from cumuliform.grid import GridSpec
from cumuliform.hybrid import HybridSimulation
from cumuliform.render.lights import sun_direction
from cumuliform.render.sky import Atmosphere
from cumuliform.run import RunOptions, run_scene
from cumuliform.scene import load_scene
from cumuliform.volume import weighted_mean
from vdb_reader import read_vdb

TINY = Path(__file__).parent / "scenes" / "tiny.toml"
STEPS = [400, 405, 410, 415, 420]
DEBIAN_PYTHON = "/usr/bin/python3"


@pytest.fixture(scope="module")
def sim(default_primitive_set):
    return HybridSimulation.build(load_scene(TINY), primitive=default_primitive_set)


@pytest.fixture(scope="module")
def run(sim, tmp_path_factory):
    """The tiny scene, steps 400..420 every 5, as an artist's export: USD stage, OpenVDB with vel and temperature."""
    out = tmp_path_factory.mktemp("dcc") / "run"
    scene = sim.scene
    params = dataclasses.replace(scene.render, start_step=400, end_step=420, every_steps=5)
    outputs = tuple(choose_outputs(["usd"], {"grids": ("density", "velocity", "temperature")}))
    run_scene(scene, out, RunOptions(render=params, outputs=outputs, gif=False), simulation=sim)
    return out, params


# --- the velocity field ---------------------------------------------------------------------------------------


def _particles(step):
    """(keys, positions, order): each particle's key (its copy id and its number in the copy, as one int64) and its
    float64 position, sorted by key; ``order`` sorts the step's own arrays the same way."""
    index = np.arange(step.n_particles) - np.repeat(step.offsets[:-1], np.diff(step.offsets))
    keys = step.copy_id.astype(np.int64) << 32 | index
    order = np.argsort(keys)
    return keys[order], step.positions.astype(np.float64)[order], order


def _at(keys, table):
    """(found, positions) of ``keys`` in a ``_particles`` table."""
    table_keys, positions, _ = table
    where = np.minimum(np.searchsorted(table_keys, keys), max(table_keys.size - 1, 0))
    found = table_keys[where] == keys if table_keys.size else np.zeros(keys.size, bool)
    return found, positions[where] if table_keys.size else np.zeros((keys.size, 3))


@pytest.mark.parametrize("t", ["a copy's first step", 380, 401, 420])
def test_velocity_is_the_finite_difference_of_each_particles_positions(sim, t):
    """Central where the particle exists at t - 1 and t + 1, one-sided where it was born since t - 1 or the
    simulation ends at t (420 is the last step); matched by copy id and number, not by the mapper's own order."""
    born = isinstance(t, str)
    if born:  # a step at which a copy is selected: its particles did not exist a step before
        t0 = sim.genealogy.t0
        t = int(t0[(t0 > t0.min()) & (t0 < sim.steps)][0])
    step = sim.step(t)
    velocity = step.velocity
    assert velocity.shape == (step.n_particles, 3) and velocity.dtype == np.float32
    keys, here, order = _particles(step)
    velocity = velocity[order]
    had, before = _at(keys, _particles(sim.step(t - 1)))
    has, after = _at(keys, _particles(sim.step(t + 1))) if t < sim.steps else (np.zeros(keys.size, bool), None)
    dt = step.dt_s
    expected = np.zeros((keys.size, 3))
    central, forward, backward = had & has, has & ~had, had & ~has
    if central.any():
        expected[central] = (after[central] - before[central]) / (2 * dt)
    if forward.any():
        expected[forward] = (after[forward] - here[forward]) / dt
    if backward.any():
        expected[backward] = (here[backward] - before[backward]) / dt
    neither = ~(had | has)  # born at the last step: no neighbour to difference with, velocity 0
    np.testing.assert_allclose(velocity, expected, rtol=1e-5, atol=1e-4)
    if t == sim.steps:
        assert backward.sum() + neither.sum() == step.n_particles and neither.sum() < 0.05 * step.n_particles
    else:
        assert not backward.any() and not neither.any() and central.any()
    if born:
        assert forward.sum() >= np.diff(step.offsets)[step.copy_t0 == t].sum() > 0
    # growing cumulus: the particles rise (a copy past the primitive's last frame holds it and stands still), and
    # the tiny scene has no wind to carry them sideways
    mean = velocity.mean(axis=0)
    assert mean[2] > 1.0 and np.abs(mean[:2]).max() < 0.1 * mean[2]


def test_a_step_keeps_its_velocity_in_its_buffers(sim):
    buffers = sim.step_buffers()
    step = sim.step(410, buffers)
    velocity = step.velocity
    assert np.shares_memory(velocity, buffers.get("velocity", 3))
    np.testing.assert_array_equal(velocity, sim.step(410).velocity)


# --- the OpenVDB sequence -------------------------------------------------------------------------------------


def test_the_sequence_is_named_as_dccs_expect_with_one_transform(run):
    out, _ = run
    files = sorted((out / "exports" / "vdb").iterdir())
    assert [f.name for f in files] == [f"cloud.{s:04d}.vdb" for s in STEPS]
    transforms = set()
    for step, file in zip(STEPS, files):
        grids, meta = read_vdb(file)
        assert list(grids) == ["density", "temperature", "vel"] and meta["step"] == step
        transforms |= {(g.map_type, g.scale, g.translation) for g in grids.values()}
    assert len(transforms) == 1  # one constant transform for the whole sequence


def test_the_vel_grid_is_the_water_weighted_mean_particle_velocity_padded_around_the_cloud(run, sim):
    out, _ = run
    scene = json.loads((out / "exports" / "scene.json").read_text())
    g = scene["grid"]
    grid = GridSpec(tuple(g["origin"]), g["voxel_size"], tuple(g["shape_xyz"][::-1]))
    grids, _ = read_vdb(out / "exports" / "vdb" / "cloud.0410.vdb")
    vel, density = grids["vel"].dense(), grids["density"].dense()
    step = sim.step(410)
    mean = np.stack([weighted_mean(step.positions, step.weights, np.ascontiguousarray(step.velocity[:, a]), grid)
                     for a in range(3)], axis=-1)
    cloudy = density > 0
    np.testing.assert_allclose(vel[cloudy], mean[cloudy], rtol=1e-6, atol=1e-6)
    assert (np.linalg.norm(vel, axis=-1) > 0)[cloudy].mean() > 0.9
    # beyond the cloud, by the distance its fastest voxel moves in a step: the cloud's velocity, spread
    reach = int(np.ceil(np.linalg.norm(mean, axis=-1).max() * step.dt_s / grid.voxel_size))
    assert 1 <= reach <= vdb.VELOCITY_PAD_MAX_VOXELS
    np.testing.assert_array_equal(vel, vdb.pad_velocity(mean, density, reach))
    moving = np.linalg.norm(vel, axis=-1) > 0
    assert moving.sum() > 1.2 * cloudy.sum()
    k, j, i = np.nonzero(moving)
    ck, cj, ci = np.nonzero(cloudy)
    assert k.min() >= ck.min() - reach and k.max() <= ck.max() + reach and i.max() <= ci.max() + reach
    assert grids["vel"].metadata["class"] == "unknown"
    assert grids["vel"].metadata["vector_type"] == "contravariant relative" and grids["vel"].metadata["unit"] == "m/s"


def test_openvdb_reads_the_vel_grid_as_a_velocity(run):
    if not os.path.exists(DEBIAN_PYTHON) or subprocess.run([DEBIAN_PYTHON, "-c", "import pyopenvdb"],
                                                            capture_output=True).returncode:
        if os.environ.get("CI"):
            pytest.fail("pyopenvdb is required under CI")
        pytest.skip("pyopenvdb is not available (apt-get install python3-openvdb)")
    out, _ = run
    path = out / "exports" / "vdb" / "cloud.0420.vdb"
    code = ("import json, sys, numpy as np, pyopenvdb as vdb\n"
            "g = vdb.read(sys.argv[1], 'vel')\n"
            "nx, ny, nz = g['cumuliform_shape']\n"
            "a = np.zeros((nx, ny, nz, 3), np.float32); g.copyToArray(a)\n"
            "np.save(sys.argv[2], a)\n"
            "print(json.dumps({'type': g.valueTypeName, 'class': str(g.gridClass), 'vector': str(g.vectorType), "
            "'voxel': list(g.transform.voxelSize()), 'active': g.activeVoxelCount()}))\n")
    npy = out.parent / "vel.npy"
    proc = subprocess.run([DEBIAN_PYTHON, "-c", code, str(path), str(npy)], capture_output=True, text=True,
                          env={k: v for k, v in os.environ.items() if not k.startswith("PYTHON")})
    assert proc.returncode == 0, proc.stderr
    found = json.loads(proc.stdout)
    assert found["type"] == "vec3s" and found["class"] == "unknown" and found["vector"] == "contravariant relative"
    ours = read_vdb(path)[0]["vel"]
    assert found["active"] == ours.active_voxels
    np.testing.assert_array_equal(np.load(npy).transpose(2, 1, 0, 3), ours.dense())


def test_velocity_costs_memory_in_the_estimate():
    sizes = FrameSizes(particles=1_000_000, voxels=2_000_000, pixels=0)
    plain, moving = vdb.VdbOutput(), vdb.VdbOutput(grids=("density", "velocity"))
    assert moving.memory(sizes) - plain.memory(sizes) == (vdb.VdbOutput.VELOCITY_BYTES_PER_PARTICLE * 1_000_000
                                                         + vdb.VdbOutput.VELOCITY_BYTES_PER_VOXEL * 2_000_000)


# --- scene.json ---------------------------------------------------------------------------------------------------


def test_scene_file_describes_the_sequence_and_the_view(run, sim):
    out, params = run
    scene = json.loads((out / "exports" / "scene.json").read_text())
    assert (scene["format"], scene["version"], scene["scene"], scene["up_axis"]) == ("cumuliform scene", 1, "tiny",
                                                                                      "Z")
    assert scene["fps"] == params.fps and scene["dt_s"] == sim.scene.atmosphere.dt_s
    assert [f["frame"] for f in scene["frames"]] == [1, 2, 3, 4, 5]
    assert [f["step"] for f in scene["frames"]] == STEPS
    assert all((out / "exports" / f["file"]).is_file() for f in scene["frames"])
    assert scene["grids"] == ["density", "temperature", "vel"] and scene["velocity"] == {"grid": "vel", "unit": "m/s"}
    g = scene["grid"]
    grid = GridSpec(tuple(g["origin"]), g["voxel_size"], tuple(g["shape_xyz"][::-1]))
    for frame in scene["frames"]:
        # what the renderer used at that step: the scene file holds the same camera
        camera = sim.scene.camera.camera(grid, params.width, params.height, frame["step"])
        view = frame["camera"]
        np.testing.assert_allclose(view["position"], camera.position, rtol=1e-12)
        np.testing.assert_allclose(view["target"], camera.target, rtol=1e-12)
        assert view["up"] == list(camera.up) and view["fov_deg"] == camera.fov_deg
        assert (view["width"], view["height"]) == (params.width, params.height)
        # the physical sky as plain lights: the sun reddened and dimmed by the air down to the cloud's middle, a
        # uniform sky as bright as the sky's upper hemisphere there
        sky_view = Atmosphere(sim.scene.sky.settings(params)).view(camera.position, sun_direction(
            params.sun_elevation_deg, params.sun_azimuth_deg))
        centre = sum(grid.bounds()) / 2
        np.testing.assert_allclose(frame["sun"]["direction"], sky_view.sun_direction, rtol=1e-12)
        irradiance = sky_view.sun_irradiance(centre)
        np.testing.assert_allclose(np.multiply(frame["sun"]["colour"], frame["sun"]["strength"]), irradiance,
                                   rtol=1e-5)
        assert 0.5 * params.sun_strength < frame["sun"]["strength"] < params.sun_strength  # through the air
        assert frame["sun"]["colour"][2] < frame["sun"]["colour"][0]  # blue scattered out more than red
        if frame["frame"] == 1:  # the scene's one sky is the first frame's
            upper = sky_view.skylight(centre[2]).upper
            np.testing.assert_allclose(np.multiply(scene["sky"]["colour"], scene["sky"]["strength"]), upper,
                                       rtol=1e-5)
            assert scene["sky"]["colour"][2] > scene["sky"]["colour"][0]  # a blue sky
    assert scene["material"]["extinction_per_qc"] == params.settings().extinction_per_qc


# --- the USD stage ------------------------------------------------------------------------------------------------


def _usd_problems(path: Path) -> list[str]:
    """Errors of USD's own checks: UsdUtils.ComplianceChecker where usd-core has it (up to 25.x), else the
    UsdValidation validators that replace it (26.x)."""
    try:
        from pxr.UsdUtils.complianceChecker import ComplianceChecker
    except ImportError:
        from pxr import Usd, UsdValidation

        validators = UsdValidation.ValidationRegistry().GetOrLoadAllValidators()
        errors = UsdValidation.ValidationContext(validators).Validate(Usd.Stage.Open(str(path)))
        return [f"{e.GetName()}: {e.GetMessage()}" for e in errors]
    checker = ComplianceChecker(arkit=False, skipARKitRootLayerCheck=False, rootPackageOnly=False,
                                skipVariants=False, verbose=False)
    checker.CheckCompliance(str(path))
    return [*checker.GetErrors(), *checker.GetFailedChecks()]


def test_usd_stage_has_the_volume_sequence_points_sun_and_camera(run, sim):
    from pxr import Gf, Usd, UsdGeom, UsdLux, UsdVol

    out, params = run
    path = out / "exports" / "scene.usda"
    assert _usd_problems(path) == []
    stage = Usd.Stage.Open(str(path))
    assert UsdGeom.GetStageUpAxis(stage) == "Z" and UsdGeom.GetStageMetersPerUnit(stage) == 1.0
    assert stage.GetTimeCodesPerSecond() == params.fps == stage.GetFramesPerSecond()
    assert (stage.GetStartTimeCode(), stage.GetEndTimeCode()) == (400, 420)
    assert stage.GetDefaultPrim().GetPath() == "/Cloud"

    volume = UsdVol.Volume(stage.GetPrimAtPath("/Cloud/Volume"))
    fields = volume.GetFieldPaths()
    assert sorted(fields) == ["density", "temperature", "vel"]
    for name, field_path in fields.items():
        field = UsdVol.OpenVDBAsset(stage.GetPrimAtPath(field_path))
        assert field.GetFieldNameAttr().Get() == name
        file_path = field.GetFilePathAttr()
        assert file_path.GetTimeSamples() == STEPS  # one sample per frame, at its step
        for step in STEPS:
            resolved = file_path.Get(step).resolvedPath
            assert Path(resolved) == (out / "exports" / "vdb" / f"cloud.{step:04d}.vdb").resolve()
        assert field.GetFieldDataTypeAttr().Get() == ("float3" if name == "vel" else "float")
    assert UsdVol.OpenVDBAsset(stage.GetPrimAtPath(fields["vel"])).GetVectorDataRoleHintAttr().Get() == "Vector"

    sun = UsdLux.DistantLight(stage.GetPrimAtPath("/Cloud/Sun"))
    shines = Gf.Matrix4d(UsdGeom.Xformable(sun).ComputeLocalToWorldTransform(0)).TransformDir(Gf.Vec3d(0, 0, -1))
    np.testing.assert_allclose(list(shines), -params.lights()[0].direction, atol=1e-12)  # light travels down to us
    described = json.loads((out / "exports" / "scene.json").read_text())["frames"][0]["sun"]
    assert sun.GetIntensityAttr().Get() == pytest.approx(described["strength"])  # the sun that lit the cloud

    camera = UsdGeom.Camera(stage.GetPrimAtPath("/Cloud/Camera")).GetCamera(400)
    assert camera.GetFieldOfView(Gf.Camera.FOVVertical) == pytest.approx(40.0)
    assert camera.aspectRatio == pytest.approx(params.width / params.height)
    scene = json.loads((out / "exports" / "scene.json").read_text())
    view = scene["frames"][0]["camera"]
    frustum = camera.frustum
    np.testing.assert_allclose(list(frustum.GetPosition()), view["position"], rtol=1e-9)
    forward = np.subtract(view["target"], view["position"])
    np.testing.assert_allclose(list(frustum.ComputeViewDirection()), forward / np.linalg.norm(forward), atol=1e-9)
    np.testing.assert_allclose(list(frustum.ComputeUpVector()), [0, 0, 1], atol=1e-9)

    points = read_usd_points(path)
    assert [t for t, _ in points] == STEPS
    assert [len(a["position"]) for _, a in points] == [sim.mapper.count(s) for s in STEPS]


def test_usd_export_brings_the_openvdb_sequence_along():
    names = [o.name for o in choose_outputs(["usd"])]
    assert names == ["png", "vdb", "usd"]  # the stage refers to the .vdb files and their scene.json
    assert [o.name for o in choose_outputs(["usd", "vdb"])] == ["png", "vdb", "usd"]
