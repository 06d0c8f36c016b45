"""Scale-out and resume: frames on Dask equal the serial run's bytes; runs killed at random moments resume to the
bytes of an uninterrupted run; the output folder's manifest, lock and clean-up."""

import json
import os
import pickle
import random
import signal
import subprocess
import sys
import time

import pytest

from cumuliform.cli import main
from cumuliform.outputs import (TEMP_FILE, Manifest, OutputFolderError, OutputLock, describe_difference,
                                sha256_file, sweep_temp_files)

RUN = ["run", "fig6", "--resolution", "96x64", "--every", "10", "--export", "vdb,npz", "--quiet", "--no-gif"]


def outputs(folder):
    """Every frame and export file of a run folder, name -> bytes."""
    return {str(p.relative_to(folder)): p.read_bytes()
            for sub in ("frames", "exports") for p in sorted((folder / sub).rglob("*")) if p.is_file()}


def temp_files(folder):
    return [p for p in folder.rglob("*") if TEMP_FILE.match(p.name)]


@pytest.fixture
def serial_run(tmp_path, cached_default_primitive):
    out = tmp_path / "serial"
    assert main([*RUN, "--out", str(out), "--export", "vdb,npz,usd", "--vdb-grids", "level", "--exr"]) == 0
    return out


def test_frames_on_local_dask_workers_have_the_serial_runs_bytes(serial_run, tmp_path):
    out = tmp_path / "dask"
    assert main([*RUN, "--out", str(out), "--export", "vdb,npz,usd", "--vdb-grids", "level", "--exr",
                 "--workers", "2"]) == 0
    serial, distributed = outputs(serial_run), outputs(out)
    assert len(serial) == 1 + 17 * 4  # USD + per frame: PNG, EXR, OpenVDB, npz
    assert distributed.keys() == serial.keys()
    assert [name for name in serial if distributed[name] != serial[name]] == []
    stats = json.loads((out / "stats.json").read_text())
    assert stats["render"]["workers"] == {"kind": "local", "count": 2, "numba_threads_per_worker": 1}
    assert stats["memory_estimate_bytes"]["workers"] == 2
    # the manifest lists the same files with the same checksums
    listed = json.loads((out / "manifest.json").read_text())["files"]
    assert listed == json.loads((serial_run / "manifest.json").read_text())["files"]
    # a rerun with nothing left to compute starts no cluster
    assert main([*RUN, "--out", str(out), "--export", "vdb,npz,usd", "--vdb-grids", "level", "--exr",
                 "--workers", "2"]) == 0
    stats = json.loads((out / "stats.json").read_text())["render"]
    assert stats["rendered_now"] == 0 and stats["cluster_start_s"] == 0.0


def test_runs_killed_at_random_moments_resume_to_the_uninterrupted_bytes(tmp_path, cached_default_primitive):
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    command = [sys.executable, "-m", "cumuliform.cli", *RUN]
    reference = tmp_path / "reference"
    started = time.perf_counter()
    subprocess.run([*command, "--out", str(reference)], check=True, env=env)
    whole = time.perf_counter() - started
    expected = outputs(reference)
    out = tmp_path / "killed"
    moments = random.Random(20261213)
    killed_with_work_done = 0
    for attempt in range(5):
        process = subprocess.Popen([*command, "--out", str(out)], env=env)
        time.sleep(moments.uniform(0.3, whole))
        if process.poll() is None:
            process.send_signal(signal.SIGKILL)
        process.wait()
        # whatever the moment, the manifest never lists a file that is not complete
        if (out / "manifest.json").exists():
            listed = json.loads((out / "manifest.json").read_text())["files"]
            killed_with_work_done += bool(listed)
            for name, entry in listed.items():
                assert sha256_file(out / name) == entry["sha256"], (attempt, name)
                assert (out / name).read_bytes() == expected[name]
    assert killed_with_work_done >= 2  # the kills landed while frames were being written, not only at start-up
    subprocess.run([*command, "--out", str(out)], check=True, env=env)
    assert outputs(out) == expected
    assert temp_files(out) == []
    stats = json.loads((out / "stats.json").read_text())
    assert stats["render"]["resumed"] + stats["render"]["rendered_now"] == stats["render"]["frames"] == 17


def test_a_rerun_clears_temp_files_left_by_a_killed_writer(serial_run):
    left = serial_run / "frames" / ".frame_00333.png.0123456789ab.tmp.png"
    left.write_bytes(b"torn")
    ours_not = serial_run / "frames" / ".notes.txt"
    ours_not.write_text("a user's file")
    assert main([*RUN, "--out", str(serial_run), "--export", "vdb,npz,usd", "--vdb-grids", "level", "--exr"]) == 0
    assert not left.exists() and ours_not.exists()
    assert json.loads((serial_run / "stats.json").read_text())["render"]["rendered_now"] == 0


def test_two_runs_cannot_write_one_folder(tmp_path):
    with OutputLock(tmp_path):
        with pytest.raises(OutputFolderError, match="another cumuliform run"):
            with OutputLock(tmp_path):
                pass
    with OutputLock(tmp_path):  # released when the first one ends
        pass


def test_manifest_refuses_another_run_and_names_the_difference(tmp_path):
    made = {"scene": {"scene": {"seed": 1}, "render": {"view": "side"}}, "render": {"width": 96}, "frame_format": 4}
    manifest = Manifest.open(tmp_path, made)
    manifest.write_file("frames/frame_00001.png", b"picture")
    manifest.save()
    assert Manifest.open(tmp_path, made).finished("frames/frame_00001.png")
    assert not Manifest.open(tmp_path, made).finished("frames/frame_00001.png", options="half=True")
    other = {**made, "render": {"width": 128}}
    with pytest.raises(OutputFolderError, match=r"render settings: width 96 -> 128.*--overwrite"):
        Manifest.open(tmp_path, other)
    assert (tmp_path / "frames/frame_00001.png").exists()
    newer = {**made, "frame_format": 5}
    assert "frame format version 4 -> 5" in describe_difference(made, newer)
    assert "scene: scene.seed 1 -> 2" in describe_difference(made, {**made, "scene": {**made["scene"],
                                                                                     "scene": {"seed": 2}}})
    replaced = Manifest.open(tmp_path, other, overwrite=True)
    assert replaced.files == {} and not (tmp_path / "frames/frame_00001.png").exists()
    (tmp_path / "manifest.json").write_text("{not json")
    with pytest.raises(OutputFolderError, match="not a cumuliform manifest"):
        Manifest.open(tmp_path, made)


def test_sweep_removes_only_atomic_temp_names(tmp_path):
    (tmp_path / "a").mkdir()
    ours = [tmp_path / "a" / ".frame.png.00112233aabb.tmp.png", tmp_path / ".stats.json.ffeeddccbbaa.tmp"]
    theirs = [tmp_path / ".hidden", tmp_path / "a" / "frame.tmp", tmp_path / ".x.tmp"]
    for path in ours + theirs:
        path.write_text("x")
    assert sorted(sweep_temp_files(tmp_path)) == sorted(ours)
    assert all(p.exists() for p in theirs)


def test_a_frame_job_ships_without_its_buffers(serial_run, default_primitive_set):
    from cumuliform.frames import FrameJob
    from cumuliform.hybrid import HybridSimulation
    from cumuliform.scene import load_scene
    from cumuliform.volume import animation_grid, cloud_water_ceiling

    sim = HybridSimulation.build(load_scene("fig6"), primitive=default_primitive_set)
    job = FrameJob(sim, animation_grid(sim, [491]), load_scene("fig6").render, cloud_water_ceiling(sim), "test")
    job.write(491, ["npz"], serial_run / "again")
    assert job._buffers is not None
    shipped = pickle.loads(pickle.dumps(job))
    assert shipped._buffers is None and shipped.sim.mapper.count(491) == sim.mapper.count(491)
    shipped.write(491, ["npz"], serial_run / "shipped")
    assert (serial_run / "shipped/exports/particles_00491.npz").read_bytes() == \
        (serial_run / "again/exports/particles_00491.npz").read_bytes()


def test_an_existing_dask_cluster_renders_the_same_frames(serial_run, tmp_path):
    from distributed import LocalCluster

    out = tmp_path / "scheduler"
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True, dashboard_address=None) as cluster:
        assert main([*RUN, "--out", str(out), "--export", "vdb,npz,usd", "--vdb-grids", "level", "--exr",
                     "--scheduler", cluster.scheduler_address, "--threads-per-worker", "1"]) == 0
        assert main([*RUN, "--out", str(out), "--export", "vdb,npz,usd", "--vdb-grids", "level", "--exr",
                     "--scheduler", cluster.scheduler_address]) == 0  # finished: nothing to send
    assert outputs(out) == outputs(serial_run)
    assert json.loads((out / "stats.json").read_text())["render"]["workers"]["kind"] == "scheduler"


def test_an_unreachable_scheduler_is_one_line(tmp_path, cached_default_primitive):
    env = {**os.environ, "DASK_DISTRIBUTED__COMM__TIMEOUTS__CONNECT": "2s"}
    run = subprocess.run([sys.executable, "-m", "cumuliform.cli", *RUN, "--out", str(tmp_path / "x"),
                          "--scheduler", "tcp://127.0.0.1:9"], capture_output=True, text=True, env=env)
    assert run.returncode == 2
    assert run.stderr.strip().count("\n") == 0 and "no Dask scheduler answers" in run.stderr


def test_worker_memory_limits_and_this_machine_bound_a_run():
    from cumuliform.run import MemoryBudgetError, _refuse_if_too_big

    mib = 2**20
    estimate = {"workers": 3, "worker": {"particle_buffers": 300 * mib, "simulation": 50 * mib, "total": 350 * mib},
                "driver": {"simulation": 50 * mib, "total": 50 * mib}, "total": 1100 * mib}
    _refuse_if_too_big(estimate, None, False, {"a": 400 * mib, "b": 0}, [])
    with pytest.raises(MemoryBudgetError, match=r"each worker needs about 350 MiB \(most for particle_buffers: "
                                                r"300 MiB\), more than the smallest Dask worker memory limit"):
        _refuse_if_too_big(estimate, None, False, {"a": 400 * mib, "b": 200 * mib}, [])
    with pytest.raises(MemoryBudgetError, match="this run needs about 1,100,000 MiB.*use fewer --workers"):
        huge = {**estimate, "worker": {"particle_buffers": 366_650 * mib, "total": 366_650 * mib},
                "total": 1_100_000 * mib}
        _refuse_if_too_big(huge, None, True, {}, ["usd"])


def test_the_memory_estimate_bounds_what_a_frame_allocates(serial_run, default_primitive_set):
    """The worker's estimate (less its copy of the simulation, which exists before) covers the peak of what
    computing frames allocates, traced, and is not wildly above it."""
    import dataclasses
    import tracemalloc

    from cumuliform.frames import FrameJob
    from cumuliform.hybrid import HybridSimulation
    from cumuliform.run import memory_estimate
    from cumuliform.scene import load_scene
    from cumuliform.volume import animation_grid, cloud_water_ceiling

    scene = load_scene("fig6")
    sim = HybridSimulation.build(scene, primitive=default_primitive_set)
    params = dataclasses.replace(scene.render, width=320, height=180, max_voxels=2_000_000)
    grid = animation_grid(sim, [451, 491], max_voxels=params.max_voxels)
    job = FrameJob(sim, grid, params, cloud_water_ceiling(sim), "test")
    import numba

    estimate = memory_estimate(sim, grid, params, numba.get_num_threads(), ["vdb", "npz"], workers=1)["worker"]
    frame_items = estimate["total"] - estimate["simulation"] - estimate["frame_files"]
    tracemalloc.start()
    try:
        for step in (451, 491):
            job.write(step, ["png", "vdb", "npz"], serial_run / "traced")
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert 0.3 * frame_items < peak <= frame_items, (peak, estimate)
