"""Running a scene end to end: simulate, then compute every chosen step's frame, then the video and the sheet.

The frames (picture and per-frame exports) are ``cumuliform.frames.FrameJob`` tasks: run here one after another, or
on a Dask cluster (``cumuliform.cluster``) with the same bytes. The output folder's manifest
(``cumuliform.outputs``) lists every finished file with its checksum, so a rerun of a killed run computes only what
is missing or damaged, and a folder made from another scene or other settings is refused (or, with
``overwrite``, replaced) instead of mixed.
"""

from __future__ import annotations

import hashlib
import json
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numba
import numpy as np
import psutil

from cumuliform import __version__
from cumuliform.atomic import save_json
from cumuliform.cluster import ClusterOptions, FrameCluster
from cumuliform.export import contact_sheet, pick_contact_frames, write_gif, write_mp4
from cumuliform.export.particles import particle_attributes, write_usd_points
from cumuliform.frames import FRAME_FORMAT_VERSION, VDB_GRIDS, FrameJob, frame_file
from cumuliform.hybrid import HybridSimulation
from cumuliform.noise import save_map_png
from cumuliform.outputs import Manifest, OutputLock, sweep_temp_files
from cumuliform.render.params import RenderParams
from cumuliform.report import run_stats, save_counts_plot
from cumuliform.scene import Scene
from cumuliform.volume import SPLAT_GRID_BYTES, FrameBuffers, animation_grid, cloud_water_ceiling

__all__ = ["EXPORTS", "USD_FILE", "VDB_GRIDS", "MemoryBudgetError", "RunOutputs", "check_exports", "memory_estimate",
           "run_scene"]

Progress = Callable[[str, int, int], None]
"""progress(phase, done, total) for "primitive", "genealogy" and "render"."""


@dataclass
class RunOutputs:
    frames: list[Path]
    steps: list[int]
    video: Path | None
    gif: Path | None
    contact_sheet: Path
    stats: dict[str, Any] = field(default_factory=dict)


EXPORTS = ("vdb", "ply", "npz", "usd")
"""--export choices: OpenVDB density per frame, PLY and npz particle caches per frame, one time-sampled USD."""

USD_FILE = "exports/particles.usdc"
"""The USD export: every frame's particles as time samples of one file."""


def check_exports(kinds: list[str]) -> list[str]:
    unknown = [k for k in kinds if k not in EXPORTS]
    if unknown:
        raise ValueError(f"unknown export {unknown[0]!r}: expected a comma list of {', '.join(EXPORTS)}")
    return list(dict.fromkeys(kinds))


class MemoryBudgetError(ValueError):
    """A run that would not fit the memory it may use: refused before any frame is computed."""


def memory_estimate(sim: HybridSimulation, grid, params: RenderParams, threads: int, exports: list[str],
                    workers: int = 0) -> dict[str, Any]:
    """Bytes the run needs, by process and item. ``worker``: one process computing frames (``threads`` Numba
    threads): the frame buffers (12 B positions + 4 B water per particle of the busiest step), the density grid,
    its copy for the renderer and the splat's private grids, the renderer's scratch (136 B per pixel, measured
    with tracemalloc: rays, linear and tone-mapped images; 12 B per voxel: optical depths towards the sun and up,
    a reordered density), the particle attributes of ply/npz exports (21 B per particle, plus 25 B for PLY's
    table), the OpenVDB writer's copy, and its copy of the simulation (vapour record, genealogy, the primitive's
    frames); on a cluster also a frame's files, held twice (written, then read to send). ``driver``: the process
    that plans the run: the simulation, the USD export's frames (kept to the end), and on a cluster the frames
    arriving from ``workers`` workers. Serial runs (``workers=0``) compute frames in the driver.
    """
    particles = sim.mapper.max_count()
    voxels = int(np.prod(grid.shape))
    simulation = int(sim.record.nbytes + sim.genealogy.nbytes + sim.primitive.positions.nbytes
                     + sim.primitive.cloud_water.nbytes)
    worker = {
        "particle_buffers": 16 * particles,
        "density_grids": SPLAT_GRID_BYTES * voxels * threads + 4 * voxels * 2,
        "render_scratch": 136 * params.width * params.height + 12 * voxels,
        "simulation": simulation,
    }
    if "ply" in exports or "npz" in exports:
        worker["particle_attributes"] = (21 + (25 if "ply" in exports else 0)) * particles
    if "vdb" in exports:
        worker["vdb_writer"] = 8 * voxels
    files = 3 * params.width * params.height + (4 * voxels if "vdb" in exports else 0) + 25 * particles * sum(
        k in exports for k in ("ply", "npz"))
    driver: dict[str, int] = {"simulation": simulation}
    if "usd" in exports:
        frames = len(params.steps(sim.steps, sim.record.first_condensation_step))
        driver["usd_frames"] = 25 * int(sim.genealogy.cloud_counts.sum(axis=1).max(initial=0)) * frames
    if workers:
        worker["frame_files"] = 2 * files
        driver["frames_arriving"] = files * workers
    else:
        driver = {**worker, **driver}
        worker = {}
    worker["total"] = sum(worker.values())
    driver["total"] = sum(driver.values())
    return {"workers": workers, "worker": worker, "driver": driver,
            "total": driver["total"] + workers * worker["total"]}


def _refuse_if_too_big(estimate: dict[str, Any], max_memory: int | None, local_workers: bool,
                       worker_limits: dict[str, int], exports: list[str]) -> None:
    """MemoryBudgetError, in one line, if a process would exceed ``max_memory``, a worker the smallest Dask memory
    limit, or the processes on this machine together its available memory."""
    workers, worker, driver = estimate["workers"], estimate["worker"], estimate["driver"]
    checks = []
    if max_memory is not None:
        if workers:
            checks.append(("each worker", worker, max_memory, "--max-memory"))
        checks.append(("this process", driver, max_memory, "--max-memory"))
    limits = [limit for limit in worker_limits.values() if limit > 0]
    if workers and limits:
        checks.append(("each worker", worker, min(limits), "the smallest Dask worker memory limit"))
    here = (driver if not (workers and local_workers) else
            {"driver": driver["total"], f"{workers} workers": workers * worker["total"], "total": estimate["total"]})
    checks.append(("this run" if local_workers else "this process", here, int(psutil.virtual_memory().available),
                   "this machine's available memory"))
    for who, items, limit, what in checks:
        if items["total"] > limit:
            largest = max((k for k in items if k != "total"), key=items.get)
            advice = "lower [render] max_voxels or the resolution, render fewer steps"
            if workers:
                advice += ", use fewer --workers" if local_workers else ", use workers with more memory"
            if "usd" in exports:
                advice += ", or drop the usd export"
            raise MemoryBudgetError(
                f"{who} needs about {items['total'] / 2**20:,.0f} MiB (most for {largest}: "
                f"{items[largest] / 2**20:,.0f} MiB), more than {what} ({limit / 2**20:,.0f} MiB); {advice}")


def _made_from(scene: Scene, params: RenderParams) -> dict[str, Any]:
    """What the frames are a function of: the manifest's record, and (hashed) the run's id."""
    return {"scene": scene.to_dict(), "render": asdict(params), "frame_format": FRAME_FORMAT_VERSION}


def run_scene(scene: Scene, out: str | Path, *, params: RenderParams | None = None, exr: bool = False,
              gif: bool = True, exports: tuple[str, ...] | list[str] = (), half_vdb: bool = False,
              vdb_grids: tuple[str, ...] | list[str] = ("density",),
              overwrite: bool = False, threads: int | None = None, progress: Progress | None = None,
              simulation: HybridSimulation | None = None, max_memory: int | None = None,
              cluster: ClusterOptions | None = None) -> RunOutputs:
    """Simulate ``scene`` and render its animation into ``out`` (frames/, animation.mp4, animation.gif,
    contact_sheet.png, stats.json, density_map.png, counts.png, manifest.json, and exports/ for ``exports``).

    ``params`` overrides the scene's [render]. Files the manifest lists with the bytes they still have are kept
    unless ``overwrite``, so a killed run resumes where it stopped; a folder made from another scene or other
    settings is an ``OutputFolderError`` unless ``overwrite``. ``threads``: Numba threads of a serial run.
    ``cluster``: compute the frames on Dask instead (a script that starts local workers needs the usual
    ``if __name__ == "__main__":`` guard: Dask spawns worker processes that import it). ``max_memory`` (bytes):
    refuse, before any frame, a run whose ``memory_estimate`` has a process above it (also refused: above this
    machine's available memory).
    """
    out = Path(out)
    params = params or scene.render
    exports = check_exports(list(exports))
    made_from = _made_from(scene, params)
    run_id = hashlib.sha256(json.dumps(made_from, sort_keys=True).encode()).hexdigest()[:16]
    out.mkdir(parents=True, exist_ok=True)
    with OutputLock(out):
        sweep_temp_files(out)
        # a folder of another run is refused before the simulation; --overwrite empties it only once the run fits
        manifest = None if overwrite else Manifest.open(out, made_from)
        sim = simulation or HybridSimulation.build(scene, progress=progress)
        steps = params.steps(sim.steps, sim.record.first_condensation_step)
        started = time.perf_counter()
        grid = animation_grid(sim, steps, max_voxels=params.max_voxels)
        sim.timings_s["grid"] = time.perf_counter() - started
        job = FrameJob(sim, grid, params, cloud_water_ceiling(sim), run_id, half_vdb, tuple(vdb_grids))
        local = cluster is not None and cluster.workers is not None
        frame_threads = (cluster.numba_threads() if cluster else threads) or numba.get_num_threads()

        def estimate_for(workers: int) -> dict[str, Any]:
            return memory_estimate(sim, grid, params, frame_threads, exports, workers=workers)

        estimate = estimate_for(cluster.workers if local else 0)  # an existing cluster's workers are counted later
        if cluster is None or local:  # refused before a cluster starts; an existing one is asked for its limits
            _refuse_if_too_big(estimate, max_memory, local, {}, exports)
        if manifest is None:
            manifest = Manifest.open(out, made_from, overwrite=True)
        kinds = ["png", *(["exr"] if exr else []), *(k for k in exports if k != "usd")]
        todo_of = {step: [k for k in kinds if overwrite or not manifest.finished(frame_file(k, step), job.options(k))]
                   for step in steps}
        tasks = [(step, todo) for step, todo in todo_of.items() if todo]
        rendered = sum("png" in todo for _, todo in tasks)
        timings = {"splat": 0.0, "render": 0.0, "exports": 0.0}
        done = len(steps) - len(tasks)

        def frame_done(step: int, files: dict[str, bytes] | None, spent: dict[str, float]) -> None:
            nonlocal done
            for kind in todo_of[step]:
                name = frame_file(kind, step)
                if files is None:
                    manifest.record_file(name, job.options(kind))
                else:
                    manifest.write_file(name, files[name], job.options(kind))
            manifest.save()
            for part, seconds in spent.items():
                timings[part] += seconds
            done += 1
            if progress is not None:
                progress("render", done, len(steps))

        if progress is not None:
            progress("render", done, len(steps))
        started = time.perf_counter()
        fixed_costs = {"cluster_start_s": 0.0, "ship_job_s": 0.0}
        if cluster is None or not tasks:  # no cluster is started for a run that has nothing left to compute
            _run_serially(job, tasks, out, threads, frame_done)
        else:
            with FrameCluster(cluster) as frames_cluster:
                if not local:
                    limits = frames_cluster.memory_limits()
                    estimate = estimate_for(len(limits))
                    _refuse_if_too_big(estimate, max_memory, False, limits, exports)
                frames_cluster.run(job, tasks, frame_done)
            fixed_costs = {"cluster_start_s": frames_cluster.start_s, "ship_job_s": frames_cluster.ship_s}
        frames_wall_s = time.perf_counter() - started
        if "usd" in exports and (overwrite or not manifest.finished(USD_FILE)):
            _write_usd(sim, steps, out / USD_FILE, params.fps)
            manifest.record_file(USD_FILE)
            manifest.save()
        paths = [out / frame_file("png", step) for step in steps]

        started = time.perf_counter()
        video = write_mp4(paths, out / "animation.mp4", fps=params.fps)
        animated = write_gif(paths, out / "animation.gif", fps=min(params.fps, 12)) if gif else None
        shown = pick_contact_frames(steps, 6, scene.paper.frames_shown)
        sheet = contact_sheet([out / frame_file("png", s) for s in shown], shown, out / "contact_sheet.png",
                              columns=6 if len(shown) > 4 else len(shown))
        save_map_png(sim.density, out / "density_map.png", title=f"{scene.name}: density map")
        save_counts_plot(sim, out / "counts.png")
        sim.timings_s["video_and_pictures"] = time.perf_counter() - started

        stats = run_stats(sim)
        stats["version"] = __version__
        stats["render"] = {
            "frames": len(steps), "rendered_now": rendered, "resumed": len(steps) - rendered,
            "first_step": steps[0], "last_step": steps[-1], "every_steps": params.every_steps,
            "resolution": [params.width, params.height], "view": params.view, "shading": params.shading,
            "renderer": params.renderer,
            "grid_shape_zyx": list(grid.shape), "voxel_size_m": float(grid.voxel_size),
            "splat_s_per_frame": timings["splat"] / rendered if rendered else None,
            "render_s_per_frame": timings["render"] / rendered if rendered else None,
            "frames_wall_s": frames_wall_s,
            "frames_per_minute": 60.0 * len(tasks) / frames_wall_s if tasks and frames_wall_s > 0 else None,
            **fixed_costs,
            "workers": {"kind": "serial" if cluster is None else ("local" if local else "scheduler"),
                        "count": (cluster.workers if local else None) if cluster else 1,
                        "numba_threads_per_worker": frame_threads if cluster is None or local else
                        cluster.threads_per_worker},
        }
        stats["timings_s"].update(timings)
        stats["memory_estimate_bytes"] = estimate
        stats["exports"] = {kind: _export_bytes(out, kind) for kind in exports}
        save_json(stats, out / "stats.json")
    return RunOutputs(paths, steps, video, animated, sheet, stats)


def _run_serially(job: FrameJob, tasks: list[tuple[int, list[str]]], out: Path, threads: int | None,
                  frame_done: Callable[[int, dict[str, bytes] | None, dict[str, float]], None]) -> None:
    """The frames in this process, written straight into ``out`` (files=None: read them back for the manifest)."""
    before = numba.get_num_threads()
    if threads is not None:
        numba.set_num_threads(min(int(threads), numba.config.NUMBA_NUM_THREADS))
    try:
        for step, kinds in tasks:
            frame_done(step, None, job.write(step, kinds, out))
    finally:
        numba.set_num_threads(before)


def _write_usd(sim: HybridSimulation, steps: list[int], path: Path, fps: int) -> None:
    """Every frame's particles as time samples of one USD file (gathered here: the steps are cheap to evaluate)."""
    buffers = FrameBuffers.for_simulation(sim)
    frames = []
    for step in steps:
        frame = sim.cloud_particles(step, out=buffers.positions)
        attributes = particle_attributes(sim, frame, sim.mapper.cloud_water(frame, out=buffers.water))
        frames.append((float(step), {k: np.array(v) for k, v in attributes.items()}))
    write_usd_points(path, frames, fps=fps)


def _export_bytes(out: Path, kind: str) -> dict[str, Any]:
    files = [out / USD_FILE] if kind == "usd" else sorted((out / "exports").glob(f"*.{kind}"))
    sizes = [f.stat().st_size for f in files if f.exists()]
    return {"files": len(sizes), "bytes": int(sum(sizes)), "bytes_per_file": int(sum(sizes) / max(len(sizes), 1))}
