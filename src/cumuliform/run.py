"""Running a scene end to end: simulate, then render every chosen step to a picture, then the video and sheet.

Frames are written atomically and a rerun of the same scene skips the frames already on disk, so a killed run
resumes where it stopped. A changed scene or [render] table never reuses stale frames: the frames folder records
a hash of both and is emptied when it differs.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numba
import numpy as np

from cumuliform import __version__
from cumuliform.atomic import save_json
from cumuliform.export import contact_sheet, pick_contact_frames, write_exr, write_gif, write_mp4, write_png
from cumuliform.export.particles import particle_attributes, write_npz, write_ply, write_usd_points
from cumuliform.export.vdb import write_vdb
from cumuliform.hybrid import HybridSimulation
from cumuliform.noise import save_map_png
from cumuliform.render import render, tonemap
from cumuliform.render.params import RenderParams
from cumuliform.report import run_stats, save_counts_plot
from cumuliform.scene import Scene
from cumuliform.volume import (FrameBuffers, animation_grid, cloud_water_ceiling, frame_density, particle_weights,
                               splat, weighted_mean)

Progress = Callable[[str, int, int], None]
"""progress(phase, done, total) for "primitive", "genealogy" and "render"."""

FRAME_FORMAT_VERSION = 3
"""Bumped when a change to simulation or rendering changes the pictures, so old frames are not reused."""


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


def frame_path(out: Path, step: int) -> Path:
    return out / "frames" / f"frame_{step:05d}.png"


def export_path(out: Path, kind: str, step: int | None = None) -> Path:
    """exports/density_00430.vdb, exports/particles_00430.ply|npz, exports/particles.usdc (all frames)."""
    if kind == "usd":
        return out / "exports" / "particles.usdc"
    name = "density" if kind == "vdb" else "particles"
    return out / "exports" / f"{name}_{step:05d}.{kind}"


VDB_GRIDS = ("density", "level", "temperature")
"""Grids an OpenVDB export may hold: cloud water (kg/kg), and the cloud-water-weighted mean recursion level and
temperature (K) of each voxel."""


def check_exports(kinds: list[str]) -> list[str]:
    unknown = [k for k in kinds if k not in EXPORTS]
    if unknown:
        raise ValueError(f"unknown export {unknown[0]!r}: expected a comma list of {', '.join(EXPORTS)}")
    return list(dict.fromkeys(kinds))


def _fingerprint(scene: Scene, params: RenderParams) -> str:
    text = json.dumps({"scene": scene.to_dict(), "render": asdict(params), "format": FRAME_FORMAT_VERSION},
                      sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _prepare_frames_dir(out: Path, fingerprint: str) -> None:
    """Keep earlier frames only if they were made from the same scene and render settings."""
    frames = out / "frames"
    stamp = frames / ".scene-hash"
    if frames.exists() and (not stamp.exists() or stamp.read_text().strip() != fingerprint):
        shutil.rmtree(frames)
    frames.mkdir(parents=True, exist_ok=True)
    stamp.write_text(fingerprint + "\n")


class MemoryBudgetError(ValueError):
    """A run that would not fit the memory it may use: refused before any frame is computed."""


def memory_estimate(sim: HybridSimulation, grid, params: RenderParams, threads: int,
                    exports: list[str]) -> dict[str, int]:
    """Bytes one process needs to render the animation, by item: the frame buffers (12 B positions + 4 B water
    per particle of the busiest step), the density grid and the splat's private grids (4 B per voxel each), the
    image (linear RGB float32 plus its tone-mapped copy), and what the run already holds (vapour record,
    genealogy, the primitive's memory-mapped frames). USD export keeps every frame's particles until the end."""
    particles = sim.mapper.max_count()
    voxels = int(np.prod(grid.shape))
    items = {
        "particle_buffers": 16 * particles,
        "density_grids": 4 * voxels * (threads + 2),
        "image": params.width * params.height * 3 * (4 + 8),
        "simulation": int(sim.record.nbytes + sim.genealogy.nbytes + sim.primitive.positions.nbytes
                          + sim.primitive.cloud_water.nbytes),
    }
    if "vdb" in exports:
        items["vdb_writer"] = 8 * voxels
    if "usd" in exports:
        frames = len(params.steps(sim.steps, sim.record.first_condensation_step))
        items["usd_frames"] = 25 * int(sim.genealogy.cloud_counts.sum(axis=1).max(initial=0)) * frames
    items["total"] = sum(items.values())
    return items


def run_scene(scene: Scene, out: str | Path, *, params: RenderParams | None = None, exr: bool = False,
              gif: bool = True, exports: tuple[str, ...] | list[str] = (), half_vdb: bool = False,
              vdb_grids: tuple[str, ...] | list[str] = ("density",),
              overwrite: bool = False, threads: int | None = None, progress: Progress | None = None,
              simulation: HybridSimulation | None = None, max_memory: int | None = None) -> RunOutputs:
    """Simulate ``scene`` and render its animation into ``out`` (frames/, animation.mp4, animation.gif,
    contact_sheet.png, stats.json, density_map.png, counts.png, and exports/ for ``exports``).

    ``params`` overrides the scene's [render]. Files already complete on disk (every write is atomic) are kept
    unless ``overwrite``; so a killed run resumes where it stopped. ``max_memory`` (bytes): refuse, before
    rendering anything, a run whose ``memory_estimate`` exceeds it.
    """
    out = Path(out)
    params = params or scene.render
    exports = check_exports(list(exports))
    unknown = [g for g in vdb_grids if g not in VDB_GRIDS]
    if unknown or "density" not in vdb_grids:
        raise ValueError(f"vdb grids {list(vdb_grids)!r}: expected density plus any of {', '.join(VDB_GRIDS[1:])}")
    out.mkdir(parents=True, exist_ok=True)
    sim = simulation or HybridSimulation.build(scene, progress=progress)
    steps = params.steps(sim.steps, sim.record.first_condensation_step)
    started = time.perf_counter()
    grid = animation_grid(sim, steps, max_voxels=params.max_voxels)
    sim.timings_s["grid"] = time.perf_counter() - started
    estimate = memory_estimate(sim, grid, params, threads or numba.get_num_threads(), exports)
    if max_memory is not None and estimate["total"] > max_memory:
        largest = max((k for k in estimate if k != "total"), key=estimate.get)
        raise MemoryBudgetError(
            f"this run needs about {estimate['total'] / 2**20:,.0f} MiB (most for {largest}: "
            f"{estimate[largest] / 2**20:,.0f} MiB), more than the {max_memory / 2**20:,.0f} MiB allowed; lower "
            f"[render] max_voxels or the resolution, render fewer steps, or drop the usd export")
    _prepare_frames_dir(out, _fingerprint(scene, params))
    camera = params.camera(grid)
    sun, sky, ground = params.lights()
    settings = params.settings(threads)
    buffers = FrameBuffers.for_simulation(sim)
    density = np.empty(grid.shape, np.float32)
    ceiling = cloud_water_ceiling(sim)
    splat_s, render_s, export_s, rendered = 0.0, 0.0, 0.0, 0
    per_frame_exports = [k for k in exports if k != "usd"]
    usd_frames: list[tuple[float, dict[str, np.ndarray]]] = []
    # a finished USD file is kept like every other output: then its frames need not be gathered again
    collect_usd = "usd" in exports and (overwrite or not export_path(out, "usd").exists())
    paths = []
    for i, step in enumerate(steps):
        path = frame_path(out, step)
        paths.append(path)
        wanted = {k: export_path(out, k, step) for k in per_frame_exports}
        wanted = {k: p for k, p in wanted.items() if overwrite or not p.exists()}
        need_picture = overwrite or not path.exists()
        if need_picture or "vdb" in wanted:
            t0 = time.perf_counter()
            frame_density(sim, step, grid, threads, buffers, out=density, ceiling=ceiling)
            splat_s += time.perf_counter() - t0
        if need_picture:
            t1 = time.perf_counter()
            hdr = _render_frame(params, density, grid, camera, sun, sky, ground, settings, step)
            render_s += time.perf_counter() - t1
            write_png(path, tonemap(hdr, params.exposure))
            if exr:
                write_exr(path.with_suffix(".exr"), hdr)
            rendered += 1
        t2 = time.perf_counter()
        if "vdb" in wanted:
            write_vdb(wanted["vdb"], _vdb_grids(sim, step, grid, density, vdb_grids, threads, buffers), transform=grid,
                      half=half_vdb, metadata={"scene": scene.name, "step": int(step)})
        if "ply" in wanted or "npz" in wanted or collect_usd:
            frame = sim.cloud_particles(step, out=buffers.positions)
            attributes = particle_attributes(sim, frame, sim.mapper.cloud_water(frame, out=buffers.water))
            if "ply" in wanted:
                write_ply(wanted["ply"], attributes, comments=(f"cumuliform scene {scene.name}, step {step}",))
            if "npz" in wanted:
                write_npz(wanted["npz"], attributes)
            if collect_usd:
                usd_frames.append((float(step), {k: np.array(v) for k, v in attributes.items()}))
        export_s += time.perf_counter() - t2
        if progress is not None:
            progress("render", i + 1, len(steps))
    if usd_frames:
        write_usd_points(export_path(out, "usd"), usd_frames, fps=params.fps)
    del usd_frames

    started = time.perf_counter()
    video = write_mp4(paths, out / "animation.mp4", fps=params.fps)
    animated = write_gif(paths, out / "animation.gif", fps=min(params.fps, 12)) if gif else None
    shown = pick_contact_frames(steps, 6, scene.paper.frames_shown)
    sheet = contact_sheet([frame_path(out, s) for s in shown], shown, out / "contact_sheet.png",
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
        "splat_s_per_frame": splat_s / rendered if rendered else None,
        "render_s_per_frame": render_s / rendered if rendered else None,
    }
    stats["timings_s"]["splat"] = splat_s
    stats["timings_s"]["render"] = render_s
    stats["timings_s"]["exports"] = export_s
    stats["memory_estimate_bytes"] = estimate
    stats["exports"] = {kind: _export_bytes(out, kind) for kind in exports}
    save_json(stats, out / "stats.json")
    return RunOutputs(paths, steps, video, animated, sheet, stats)


def _render_frame(params: RenderParams, density, grid, camera, sun, sky, ground, settings, step: int) -> np.ndarray:
    """Linear HDR RGB of one frame, by the builtin renderer or by Mitsuba 3 (path traced, seeded by the step)."""
    if params.renderer == "mitsuba":
        from cumuliform.render.mitsuba_reference import render_mitsuba

        return render_mitsuba(density, grid, camera, sun, settings, max_depth=params.mitsuba_max_depth,
                              spp=params.mitsuba_spp, seed=step, sky=sky, ground=ground)
    return render(density, grid, camera, sun, sky, ground, params.shading, settings)


def _vdb_grids(sim: HybridSimulation, step: int, grid, density: np.ndarray, names, threads,
               buffers: FrameBuffers) -> dict[str, np.ndarray]:
    grids = {"density": density}
    if len(names) > 1:
        frame = sim.cloud_particles(step, out=buffers.positions)
        weights = particle_weights(sim, frame)
        total = splat(frame.positions, weights, grid, threads)  # the weights' splat, shared by the extra grids
        if "level" in names:
            grids["level"] = weighted_mean(frame.positions, weights, frame.level.astype(np.float32), grid, threads,
                                           total=total)
        if "temperature" in names:
            grids["temperature"] = weighted_mean(frame.positions, weights, sim.mapper.temperature(frame), grid,
                                                 threads, total=total)
    return grids


def _export_bytes(out: Path, kind: str) -> dict[str, Any]:
    files = [export_path(out, "usd")] if kind == "usd" else sorted((out / "exports").glob(f"*.{kind}"))
    sizes = [f.stat().st_size for f in files if f.exists()]
    return {"files": len(sizes), "bytes": int(sum(sizes)), "bytes_per_file": int(sum(sizes) / max(len(sizes), 1))}
