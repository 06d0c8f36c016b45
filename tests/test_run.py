"""The main job end to end: simulate, render, video, contact sheet, exports, resume."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from cumuliform.cli import main
from cumuliform.export.particles import read_ply
from vdb_reader import read_vdb

TINY = str(Path(__file__).parent / "scenes" / "tiny.toml")
FAST = ["--quiet"]
STEPS = [335, 355, 375, 395, 415, 420]
"""The tiny scene's frames: every 20th step from 20 before the first condensation (355), and the last."""


@pytest.fixture
def tiny_run(tmp_path, cached_default_primitive):
    out = tmp_path / "run"
    assert main(["run", TINY, "--out", str(out), "--export", "vdb,ply", *FAST]) == 0
    return out


def test_run_writes_frames_video_sheet_stats_and_exports(tiny_run):
    out = tiny_run
    stats = json.loads((out / "stats.json").read_text())
    steps = STEPS
    assert stats["render"]["frames"] == len(steps) and stats["render"]["rendered_now"] == len(steps)
    for step in steps:
        frame = np.asarray(Image.open(out / "frames" / f"frame_{step:05d}.png"))
        assert frame.shape == (64, 96, 3)
    last = np.asarray(Image.open(out / "frames" / "frame_00420.png"), np.float64)
    first = np.asarray(Image.open(out / "frames" / "frame_00335.png"), np.float64)
    assert np.abs(last - first).mean() > 1.0  # a cloud appeared
    assert (out / "animation.mp4").read_bytes()[4:8] == b"ftyp"
    assert (out / "animation.gif").stat().st_size > 0
    sheet = Image.open(out / "contact_sheet.png")
    assert sheet.width > 4 * sheet.height
    assert {"render", "splat", "exports"} <= set(stats["timings_s"])
    assert stats["render"]["render_s_per_frame"] > 0
    # exports: one OpenVDB density and one PLY particle cache per frame, matching the simulation
    grids, _ = read_vdb(out / "exports" / "vdb" / "cloud.0420.vdb")
    assert "density" in grids and grids["density"].dense().max() > 0
    particles = read_ply(out / "exports" / "particles_00420.ply")
    assert len(particles["position"]) == stats["cloud_particles"]
    assert stats["exports"]["vdb"]["files"] == len(steps)


def test_rerun_keeps_finished_frames_and_redoes_missing_or_damaged_ones(tiny_run, capsys):
    out = tiny_run
    before = (out / "frames" / "frame_00420.png").stat().st_mtime_ns
    assert main(["run", TINY, "--out", str(out), "--export", "vdb,ply", *FAST]) == 0
    stats = json.loads((out / "stats.json").read_text())
    assert stats["render"]["rendered_now"] == 0 and stats["render"]["resumed"] == stats["render"]["frames"]
    assert (out / "frames" / "frame_00420.png").stat().st_mtime_ns == before
    # a damaged picture, a lost one and a truncated export are computed again, and only they
    manifest = json.loads((out / "manifest.json").read_text())["files"]
    good = {name: (out / name).read_bytes() for name in manifest}
    damaged = out / "frames" / "frame_00415.png"
    damaged.write_bytes(damaged.read_bytes()[:-1] + b"\0")
    (out / "frames" / "frame_00375.png").unlink()
    vdb = out / "exports" / "vdb" / "cloud.0395.vdb"
    vdb.write_bytes(vdb.read_bytes()[:100])
    kept = (out / "frames" / "frame_00335.png").stat().st_mtime_ns
    assert main(["run", TINY, "--out", str(out), "--export", "vdb,ply", *FAST]) == 0
    stats = json.loads((out / "stats.json").read_text())
    assert stats["render"]["rendered_now"] == 2
    assert (out / "frames" / "frame_00335.png").stat().st_mtime_ns == kept
    assert {name: (out / name).read_bytes() for name in manifest} == good
    # another view is another animation: refused in one line, nothing touched; --overwrite replaces it
    capsys.readouterr()
    assert main(["run", TINY, "--out", str(out), "--view", "above", *FAST]) == 2
    error = capsys.readouterr().err
    assert len(error.strip().splitlines()) == 1 and "view 'side' -> 'above'" in error and "--overwrite" in error
    assert {name: (out / name).read_bytes() for name in manifest} == good
    assert main(["run", TINY, "--out", str(out), "--view", "above", "--overwrite", *FAST]) == 0
    stats = json.loads((out / "stats.json").read_text())
    assert stats["render"]["rendered_now"] == stats["render"]["frames"]
    assert not list((out / "exports").rglob("*.vdb"))  # the old run's exports went with it
    assert json.loads((out / "manifest.json").read_text())["made_from"]["scene"]["camera"]["view"] == "above"


def test_a_single_frame_and_bad_options(tmp_path, cached_default_primitive):
    out = tmp_path / "one"
    assert main(["run", TINY, "--out", str(out), "--frames", "400", *FAST]) == 0
    assert sorted(p.name for p in (out / "frames").glob("*.png")) == ["frame_00400.png"]
    for bad, message in ((["--resolution", "big"], "--resolution"), (["--export", "vdb,obj"], "unknown export"),
                         (["--frames", "a:b"], "--frames")):
        run = subprocess.run([sys.executable, "-m", "cumuliform.cli", "run", TINY, "--out", str(tmp_path / "x"),
                              *bad], capture_output=True, text=True)
        assert run.returncode == 2
        assert len(run.stderr.strip().splitlines()) == 1 and message in run.stderr


def test_an_unwritable_output_is_one_line_and_earlier_frames_stay(tmp_path, cached_default_primitive):
    out = tmp_path / "run"
    assert main(["run", TINY, "--out", str(out), "--frames", "400:420", *FAST]) == 0
    kept = {p.name: p.read_bytes() for p in (out / "frames").glob("*.png")}
    exports = out / "exports"
    exports.write_text("a file where the exports folder should be")
    run = subprocess.run([sys.executable, "-m", "cumuliform.cli", "run", TINY, "--out", str(out), "--frames",
                          "400:420", "--export", "ply", *FAST], capture_output=True, text=True)
    assert run.returncode == 1
    assert len(run.stderr.strip().splitlines()) == 1 and "exports" in run.stderr and "Traceback" not in run.stderr
    assert {p.name: p.read_bytes() for p in (out / "frames").glob("*.png")} == kept


def test_openvdb_export_can_carry_level_and_temperature_grids(tmp_path, cached_default_primitive):
    out = tmp_path / "grids"
    assert main(["run", TINY, "--out", str(out), "--frames", "420", "--export", "vdb",
                 "--vdb-grids", "level,temperature", *FAST]) == 0
    grids, _ = read_vdb(out / "exports" / "vdb" / "cloud.0420.vdb")
    assert set(grids) == {"density", "level", "temperature"}
    density, level, temperature = (grids[name].dense() for name in ("density", "level", "temperature"))
    cloud = density > 0
    assert 1.0 <= level[cloud].min() and level[cloud].max() <= 3.0  # the tiny scene allows 3 levels
    assert 250.0 < temperature[cloud].min() and temperature[cloud].max() < 310.0  # kelvin, in-cloud air


def test_mitsuba_renderer_makes_final_frames_of_the_same_scene(tmp_path, cached_default_primitive):
    builtin, traced = tmp_path / "builtin", tmp_path / "mitsuba"
    assert main(["run", TINY, "--out", str(builtin), "--frames", "420", *FAST]) == 0
    assert main(["run", TINY, "--out", str(traced), "--frames", "420", "--renderer", "mitsuba", "--spp", "4",
                 *FAST]) == 0
    a = np.asarray(Image.open(builtin / "frames" / "frame_00420.png"), np.float64)
    b = np.asarray(Image.open(traced / "frames" / "frame_00420.png"), np.float64)
    assert a.shape == b.shape == (64, 96, 3)
    # same camera, sun, sky and ground: the pictures agree on average (the path tracer is noisy at 4 spp)
    assert abs(a.mean() - b.mean()) < 0.15 * a.mean()
    assert json.loads((traced / "stats.json").read_text())["render"]["renderer"] == "mitsuba"


def test_a_run_that_cannot_fit_its_memory_budget_is_refused_before_rendering(tmp_path, cached_default_primitive):
    out = tmp_path / "tight"
    run = subprocess.run([sys.executable, "-m", "cumuliform.cli", "run", TINY, "--out", str(out),
                          "--max-memory", "5M", *FAST], capture_output=True, text=True)
    assert run.returncode == 2
    line = run.stderr.strip().splitlines()
    assert len(line) == 1 and "this process needs about" in line[0] and "--max-memory (5 MiB)" in line[0]
    assert "max_voxels" in line[0]
    assert not (out / "frames").exists()
    # with local workers each one holds a copy of the simulation: refused before the cluster starts
    run = subprocess.run([sys.executable, "-m", "cumuliform.cli", "run", TINY, "--out", str(out),
                          "--max-memory", "5M", "--workers", "2", *FAST], capture_output=True, text=True)
    line = run.stderr.strip().splitlines()
    assert run.returncode == 2 and len(line) == 1
    assert "each worker needs about" in line[0] and "use fewer --workers" in line[0]
    # the same run within a generous budget goes ahead and reports its estimate
    assert main(["run", TINY, "--out", str(out), "--max-memory", "4G", "--frames", "420", *FAST]) == 0
    stats = json.loads((out / "stats.json").read_text())
    estimate = stats["memory_estimate_bytes"]["driver"]  # a serial run: frames computed in this process
    assert estimate["total"] == sum(v for k, v in estimate.items() if k != "total")
    # copies only grow, so the busiest step is the last: 12 B of positions, 4 B of water, 4 B of weights
    assert estimate["step_buffers"] == 20 * stats["cloud_particles"]
