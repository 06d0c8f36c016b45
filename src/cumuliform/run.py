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
import psutil

from cumuliform import __version__
from cumuliform.atomic import save_json
from cumuliform.cloudstep import FIELD_BYTES
from cumuliform.cluster import ClusterOptions, FrameCluster
from cumuliform.export import contact_sheet, pick_contact_frames, write_gif, write_mp4
from cumuliform.export.base import Output
from cumuliform.export.images import PngOutput
from cumuliform.export.registry import choose_outputs
from cumuliform.frames import DENSITY_GRIDS, FRAME_FORMAT_VERSION, FrameJob
from cumuliform.hybrid import HybridSimulation
from cumuliform.noise import save_map_png
from cumuliform.outputs import Manifest, OutputLock, sweep_temp_files
from cumuliform.render.params import RenderParams
from cumuliform.render.registry import RENDERERS
from cumuliform.render.renderer import ms_path_budget
from cumuliform.report import run_stats, save_counts_plot
from cumuliform.scene import Scene
from cumuliform.volume import splat_bytes

__all__ = ["MemoryBudgetError", "RunOptions", "RunOutputs", "memory_estimate", "run_scene"]

Progress = Callable[[str, int, int], None]
"""progress(phase, done, total) for "primitive", "genealogy" and "render"."""


@dataclass(frozen=True)
class RunOptions:
    """How to run a scene, beyond the scene itself."""

    render: RenderParams | None = None
    """Overrides the scene's [render] table."""
    outputs: tuple[Output, ...] = field(default_factory=lambda: tuple(choose_outputs([])))
    """What to write per frame (``cumuliform.export.registry.choose_outputs``; the PNG picture is always among
    them)."""
    gif: bool = True
    overwrite: bool = False
    """Redo files already finished; replace a folder made by another run."""
    threads: int | None = None
    """Numba threads of a serial run (None: Numba's count)."""
    max_memory: int | None = None
    """Refuse, before any frame, a run whose ``memory_estimate`` has a process above this many bytes (also refused:
    above this machine's available memory)."""
    cluster: ClusterOptions | None = None
    """Compute the frames on Dask (a script that starts local workers needs the usual
    ``if __name__ == "__main__":`` guard: Dask spawns worker processes that import it)."""

    def __post_init__(self) -> None:
        if not any(isinstance(o, PngOutput) for o in self.outputs):
            raise ValueError("a run always writes its PNG frames: outputs must include the png output")


@dataclass
class RunOutputs:
    frames: list[Path]
    steps: list[int]
    video: Path | None
    gif: Path | None
    contact_sheet: Path
    stats: dict[str, Any] = field(default_factory=dict)


class MemoryBudgetError(ValueError):
    """A run that would not fit the memory it may use: refused before any frame is computed."""


def memory_estimate(job: FrameJob, threads: int, workers: int = 0) -> dict[str, Any]:
    """Bytes the run needs, by process and item. ``worker``: one process computing frames (``threads`` Numba
    threads): the step's positions, cloud water and weights (particles of the busiest step), the density grids and
    the splat's private grids, the renderer's scratch, each output's own need, and its copy of the simulation;
    on a cluster also a frame's files, held twice (written, then read to send). ``driver``: the process that plans
    the run: the simulation, and on a cluster the frames arriving from ``workers`` workers. Serial runs
    (``workers=0``) compute frames in the driver. Every item comes from the module that allocates it."""
    sizes = job.sizes()
    params = job.params
    paths = ms_path_budget(params.width, params.height, params.settings()) if params.shading == "physical" else 0
    per_particle = sum(FIELD_BYTES[name] for name in ("positions", "cloud_water", "weights"))
    worker = {
        "step_buffers": per_particle * sizes.particles,
        "density_grids": 4 * DENSITY_GRIDS * sizes.voxels + splat_bytes(sizes.voxels, threads),
        "render_scratch": RENDERERS[job.params.renderer].memory(sizes.pixels, sizes.voxels, paths),
        "simulation": job.sim.nbytes,
    }
    for output in job.outputs:
        need = output.memory(sizes)
        if need:
            worker[f"{output.name}_output"] = need
    files = sum(output.file_bytes(sizes) for output in job.outputs)
    driver: dict[str, int] = {"simulation": job.sim.nbytes}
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
                       worker_limits: dict[str, int]) -> None:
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
            advice = "lower [render] max_voxels or the resolution, render fewer steps, write fewer exports"
            if workers:
                advice += ", use fewer --workers" if local_workers else ", use workers with more memory"
            raise MemoryBudgetError(
                f"{who} needs about {items['total'] / 2**20:,.0f} MiB (most for {largest}: "
                f"{items[largest] / 2**20:,.0f} MiB), more than {what} ({limit / 2**20:,.0f} MiB); {advice}")


def _made_from(scene: Scene, params: RenderParams) -> dict[str, Any]:
    """What the frames are a function of: the manifest's record, and (hashed) the run's id."""
    return {"scene": scene.to_dict(), "render": asdict(params), "frame_format": FRAME_FORMAT_VERSION}


def run_scene(scene: Scene, out: str | Path, options: RunOptions | None = None, *,
              progress: Progress | None = None, simulation: HybridSimulation | None = None) -> RunOutputs:
    """Simulate ``scene`` and render its animation into ``out`` (frames/, animation.mp4, animation.gif,
    contact_sheet.png, stats.json, density_map.png, counts.png, manifest.json, and each output's files).

    Files the manifest lists with the bytes they still have are kept unless ``options.overwrite``, so a killed run
    resumes where it stopped; a folder made from another scene or other settings is an ``OutputFolderError``
    unless ``overwrite``. ``simulation``: one already built for ``scene``.
    """
    options = options or RunOptions()
    out = Path(out)
    params = options.render or scene.render
    made_from = _made_from(scene, params)
    run_id = hashlib.sha256(json.dumps(made_from, sort_keys=True).encode()).hexdigest()[:16]
    out.mkdir(parents=True, exist_ok=True)
    with OutputLock(out):
        sweep_temp_files(out)
        # a folder of another run is refused before the simulation; --overwrite empties it only once the run fits
        manifest = None if options.overwrite else Manifest.open(out, made_from)
        sim = simulation or HybridSimulation.build(scene, progress=progress)
        steps = params.steps(sim.steps, sim.record.first_condensation_step)
        started = time.perf_counter()
        job = FrameJob.for_steps(sim, steps, params, options.outputs, run_id, scene.camera)
        grid = job.grid
        sim.timings_s["grid"] = time.perf_counter() - started
        cluster = options.cluster
        local = cluster is not None and cluster.workers is not None
        frame_threads = (cluster.numba_threads() if cluster else options.threads) or numba.get_num_threads()
        estimate = memory_estimate(job, frame_threads, cluster.workers if local else 0)
        if cluster is None or local:  # refused before a cluster starts; an existing one is asked for its limits
            _refuse_if_too_big(estimate, options.max_memory, local, {})
        if manifest is None:
            manifest = Manifest.open(out, made_from, overwrite=True)
        tasks = _unfinished(job, steps, manifest, options.overwrite)
        todo_of = dict(tasks)
        rendered = sum("png" in names for _, names in tasks)
        timings = {"splat": 0.0, "render": 0.0, "exports": 0.0}
        done = len(steps) - len(tasks)

        def frame_done(step: int, files: dict[str, bytes] | None, spent: dict[str, float]) -> None:
            nonlocal done
            for name in todo_of[step]:
                output = job.output(name)
                for file in output.files(step):
                    if files is None:
                        manifest.record_file(file, output.manifest_options())
                    else:
                        manifest.write_file(file, files[file], output.manifest_options())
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
            _run_serially(job, tasks, out, options.threads, frame_done)
        else:
            with FrameCluster(cluster) as frames_cluster:
                if not local:
                    limits = frames_cluster.memory_limits()
                    estimate = memory_estimate(job, frame_threads, len(limits))
                    _refuse_if_too_big(estimate, options.max_memory, False, limits)
                frames_cluster.run(job, tasks, frame_done)
            fixed_costs = {"cluster_start_s": frames_cluster.start_s, "ship_job_s": frames_cluster.ship_s}
        frames_wall_s = time.perf_counter() - started
        for output in job.outputs:
            _finish(output, steps, out, params.fps, manifest, options.overwrite)
        paths = [out / PngOutput.path(step) for step in steps]

        started = time.perf_counter()
        video = write_mp4(paths, out / "animation.mp4", fps=params.fps)
        animated = write_gif(paths, out / "animation.gif", fps=min(params.fps, 12)) if options.gif else None
        shown = pick_contact_frames(steps, 6, scene.paper.frames_shown)
        sheet = contact_sheet([out / PngOutput.path(s) for s in shown], shown, out / "contact_sheet.png",
                              columns=6 if len(shown) > 4 else len(shown))
        save_map_png(sim.density, out / "density_map.png", title=f"{scene.name}: density map")
        save_counts_plot(sim, out / "counts.png")
        sim.timings_s["video_and_pictures"] = time.perf_counter() - started

        stats = run_stats(sim)
        stats["version"] = __version__
        stats["render"] = {
            "frames": len(steps), "rendered_now": rendered, "resumed": len(steps) - rendered,
            "first_step": steps[0], "last_step": steps[-1], "every_steps": params.every_steps,
            "resolution": [params.width, params.height], "view": scene.camera.view, "shading": params.shading,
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
        stats["exports"] = {o.name: _export_bytes(out, o, steps) for o in job.outputs if not isinstance(o, PngOutput)}
        save_json(stats, out / "stats.json")
    return RunOutputs(paths, steps, video, animated, sheet, stats)


def _unfinished(job: FrameJob, steps: list[int], manifest: Manifest, overwrite: bool) -> list[tuple[int, list[str]]]:
    """(step, names of the outputs with a file to write) for every step that has one."""
    tasks = []
    for step in steps:
        names = [o.name for o in job.outputs
                 if overwrite or not all(manifest.finished(f, o.manifest_options()) for f in o.files(step))]
        if names:
            tasks.append((step, names))
    return tasks


def _finish(output: Output, steps: list[int], out: Path, fps: int, manifest: Manifest, overwrite: bool) -> None:
    """The output's files for the whole run, unless the manifest has them as they are."""
    files = output.run_files()
    options = output.manifest_options()
    if not files or (not overwrite and all(manifest.finished(f, options) for f in files)):
        return
    output.finish(steps, out, fps)
    for file in files:
        manifest.record_file(file, options)
    manifest.save()


def _run_serially(job: FrameJob, tasks: list[tuple[int, list[str]]], out: Path, threads: int | None,
                  frame_done: Callable[[int, dict[str, bytes] | None, dict[str, float]], None]) -> None:
    """The frames in this process, written straight into ``out`` (files=None: read them back for the manifest)."""
    before = numba.get_num_threads()
    if threads is not None:
        numba.set_num_threads(min(int(threads), numba.config.NUMBA_NUM_THREADS))
    try:
        for step, names in tasks:
            frame_done(step, None, job.write(step, names, out))
    finally:
        numba.set_num_threads(before)


def _export_bytes(out: Path, output: Output, steps: list[int]) -> dict[str, Any]:
    files = [out / f for step in steps for f in output.files(step)]
    sizes = [f.stat().st_size for f in files if f.exists()]
    return {"files": len(sizes), "bytes": int(sum(sizes)), "bytes_per_file": int(sum(sizes) / max(len(sizes), 1))}
