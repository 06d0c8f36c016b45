"""Scale-out and resume: frames on Dask equal the serial run's bytes; runs killed at random moments resume to the
bytes of an uninterrupted run; the output folder's manifest, lock and clean-up."""

import json
import os
import pickle
import subprocess
import sys
from pathlib import Path

import pytest

from cumuliform.cli import main
from cumuliform.outputs import (TEMP_FILE, Manifest, OutputFolderError, OutputLock, describe_difference,
                                sha256_file, sweep_temp_files)

TINY = str(Path(__file__).parent / "scenes" / "tiny.toml")
OPTIONS = ["--export", "vdb,npz", "--quiet", "--no-gif"]
RUN = ["run", TINY, "--every", "10", *OPTIONS]
FRAMES = 10
"""The tiny scene's frames at every 10th step: 335 ... 415, and its last step 420."""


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
    assert len(serial) == 4 + FRAMES * 5  # USD stage (3 files), scene.json + per frame: PNG, EXR, OpenVDB, npz, USD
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


KILLER = """
import os, signal, sys
from contextlib import contextmanager
import cumuliform.atomic as atomic

kill_at, counter = int(sys.argv[1]), sys.argv[2]
real, writes = atomic.atomic_path, [0]

@contextmanager
def dying(path, suffix=None):
    # the kill_at-th atomic write of this process dies: odd ones before any byte, even ones with the temp file
    # complete but not yet renamed into place
    writes[0] += 1
    with open(counter, "w") as f:
        f.write(str(writes[0]))
    with real(path, suffix) as temp:
        if writes[0] == kill_at and kill_at % 2:
            os.kill(os.getpid(), signal.SIGKILL)
        yield temp
        if writes[0] == kill_at:
            os.kill(os.getpid(), signal.SIGKILL)

atomic.atomic_path = dying  # before the writers import it
from cumuliform.cli import main
sys.exit(main(sys.argv[3:]))
"""


KILLED_RUN = ["run", TINY, "--every", "20", "--shading", "paper", *OPTIONS]
KILLED_FRAMES = 6
"""The runs to kill: frames 335 ... 415 and 420, shaded as the paper does, which takes a twentieth of the time of
the path tracer and writes the same files; which writes die is what the test is about."""


def test_runs_killed_mid_write_resume_to_the_uninterrupted_bytes(tmp_path, cached_default_primitive):
    """Five runs into one folder, each killed by SIGKILL in the middle of one of its file writes (chosen, not
    timed: the verdict does not depend on the machine's speed), then a run to the end."""
    def run(kill_at: int, out: Path) -> tuple[int, int]:
        counter = tmp_path / "writes"
        done = subprocess.run([sys.executable, "-c", KILLER, str(kill_at), str(counter), *KILLED_RUN, "--out",
                               str(out)])
        return done.returncode, int(counter.read_text())

    reference = tmp_path / "reference"
    assert run(0, reference)[0] == 0
    expected = outputs(reference)
    out = tmp_path / "killed"
    for kill_at in (4, 9, 1, 6, 3):  # early and late writes, frames and manifest saves, before and after the data
        code, writes = run(kill_at, out)
        assert code == -9 and writes == kill_at
        # whatever the moment, the manifest never lists a file that is not complete
        if (out / "manifest.json").exists():
            listed = json.loads((out / "manifest.json").read_text())["files"]
            for name, entry in listed.items():
                assert sha256_file(out / name) == entry["sha256"], (kill_at, name)
                assert (out / name).read_bytes() == expected[name]
    assert run(0, out)[0] == 0
    assert outputs(out) == expected
    assert temp_files(out) == []
    stats = json.loads((out / "stats.json").read_text())
    assert stats["render"]["resumed"] + stats["render"]["rendered_now"] == stats["render"]["frames"] == KILLED_FRAMES
    assert stats["render"]["resumed"] > 0  # the killed runs had finished frames


def test_a_rerun_clears_temp_files_left_by_a_killed_writer(serial_run):
    left = serial_run / "frames" / ".frame_00335.png.0123456789ab.tmp.png"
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


def _job(params=None, outputs=("npz",), primitive=None):
    from cumuliform.export.registry import choose_outputs
    from cumuliform.frames import FrameJob
    from cumuliform.hybrid import HybridSimulation
    from cumuliform.scene import load_scene

    scene = load_scene(TINY)
    sim = HybridSimulation.build(scene, primitive=primitive)
    return FrameJob.for_steps(sim, [380, 420], params or scene.render, tuple(choose_outputs(list(outputs))), "test")


def test_a_frame_job_ships_without_its_buffers(serial_run, default_primitive_set):
    job = _job(primitive=default_primitive_set)
    job.write(420, ["npz"], serial_run / "again")
    assert job._buffers is not None
    shipped = pickle.loads(pickle.dumps(job))
    assert shipped._buffers is None and shipped.sim.mapper.count(420) == job.sim.mapper.count(420)
    shipped.write(420, ["npz"], serial_run / "shipped")
    assert (serial_run / "shipped/exports/particles_00420.npz").read_bytes() == \
        (serial_run / "again/exports/particles_00420.npz").read_bytes()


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
    _refuse_if_too_big(estimate, None, False, {"a": 400 * mib, "b": 0})
    with pytest.raises(MemoryBudgetError, match=r"each worker needs about 350 MiB \(most for particle_buffers: "
                                                r"300 MiB\), more than the smallest Dask worker memory limit"):
        _refuse_if_too_big(estimate, None, False, {"a": 400 * mib, "b": 200 * mib})
    with pytest.raises(MemoryBudgetError, match="this run needs about 1,100,000 MiB.*use fewer --workers"):
        huge = {**estimate, "worker": {"particle_buffers": 366_650 * mib, "total": 366_650 * mib},
                "total": 1_100_000 * mib}
        _refuse_if_too_big(huge, None, True, {})


def test_the_memory_estimate_bounds_what_a_frame_allocates(serial_run, default_primitive_set):
    """The worker's estimate (less its copy of the simulation, which exists before) covers the peak of what
    computing frames allocates, traced, and is not wildly above it."""
    import dataclasses
    import tracemalloc

    import numba

    from cumuliform.run import memory_estimate
    from cumuliform.scene import load_scene

    params = dataclasses.replace(load_scene(TINY).render, width=320, height=180, max_voxels=2_000_000)
    job = _job(params, ("png", "vdb", "npz"), default_primitive_set)
    estimate = memory_estimate(job, numba.get_num_threads(), workers=1)["worker"]
    frame_items = estimate["total"] - estimate["simulation"] - estimate["frame_files"]
    tracemalloc.start()
    try:
        for step in (380, 420):
            job.write(step, ["png", "vdb", "npz"], serial_run / "traced")
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert 0.3 * frame_items < peak <= frame_items, (peak, estimate)
