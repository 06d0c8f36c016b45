"""``cumuliform report``: the paper's results and ours side by side, in one self-contained HTML page.

Beside it, ``table1.md`` holds the page's Table 1 in Markdown, for a README or a pull request to quote unchanged.

Every number on the page is computed while the page is made (runs of the presets, their statistics, measurements
of the physics); only the paper's own values (Table 1, the frames its figures show) come from the presets'
``[paper]`` tables. The presets run through the normal ``run_scene`` (cached primitives, resumable frames), each
into ``OUT/runs/NAME``, rendering only the steps the paper's figure shows, so a second report reuses every frame.
"""

from __future__ import annotations

import base64
import dataclasses
import html
import io
import platform
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from cumuliform import __version__
from cumuliform.atomic import atomic_output
from cumuliform.cluster import available_cores
from cumuliform.export.images import PngOutput
from cumuliform.hybrid import HybridSimulation, species_parameters
from cumuliform.noise import radial_power_spectrum
from cumuliform.primitive.cache import cached_primitive
from cumuliform.primitive.preview import save_strip
from cumuliform.report import base_report
from cumuliform.run import RunOptions, run_scene
from cumuliform.scene import Scene, list_presets

__all__ = ["build_report"]

Progress = Callable[[str, int, int], None]

FIGURE_OF = {1: "Figure 1", 5: "Figure 5", 6: "Figure 6", 7: "Figure 7", 8: "Figure 8", 9: "Figure 9"}


def build_report(out: str | Path, presets: Sequence[str] | None = None, width: int = 480, height: int = 270,
                 progress: Progress | None = None) -> Path:
    """Run the presets (all by default) at the paper's steps and write ``OUT/report.html`` and ``OUT/table1.md``;
    returns the page's path."""
    out = Path(out)
    known = list_presets()
    unknown = sorted(set(presets or []) - {s.name for s in known})
    if unknown or (presets is not None and not presets):
        raise ValueError(f"--presets {','.join(presets or [])!r}: expected names among "
                         f"{', '.join(s.name for s in known)}")
    scenes = [s for s in known if presets is None or s.name in presets]
    rows, figures, bases, spectra = [], [], [], []
    for index, scene in enumerate(scenes):
        if progress is not None:
            progress("presets", index, len(scenes))
        row, figure, base, spectrum = _preset(scene, out / "runs" / scene.name, width, height)
        rows.append(row)
        figures.append(figure)
        bases.append(base)
        spectra.append(spectrum)
    if progress is not None:
        progress("presets", len(scenes), len(scenes))
    page = _page(rows, figures, bases, spectra, _primitive_section(scenes[0], out), _vapour_section(scenes))
    target = out / "report.html"
    with atomic_output(target) as f:
        f.write(page.encode("utf-8"))
    with atomic_output(out / "table1.md") as f:
        f.write(_table1_markdown(rows).encode("utf-8"))
    return target


# --- measuring ------------------------------------------------------------------------------------------------


def _preset(scene: Scene, folder: Path, width: int, height: int) -> tuple[dict, dict, dict, dict]:
    sim = HybridSimulation.build(scene)
    started = time.perf_counter()
    buffers = sim.step_buffers()
    for t in range(sim.steps + 1):  # the paper's time: generating every step's particles (primitive excluded)
        sim.step(t, buffers)
    evaluate = time.perf_counter() - started
    ours_s = sim.timings_s["atmosphere"] + sim.timings_s["genealogy"] + evaluate
    shown = [t for t in scene.paper.frames_shown if t <= sim.steps] or [sim.steps]
    params = dataclasses.replace(scene.render, width=width, height=height, frames=tuple(shown))
    run = run_scene(scene, folder, RunOptions(render=params, gif=False), simulation=sim)
    stats = run.stats
    row = {
        "preset": scene.name, "figure": scene.figure, "description": scene.description,
        "steps": scene.steps, "paper_particles": scene.paper.cloud_particles, "particles": stats["cloud_particles"],
        "ratio": stats["cloud_particles"] / scene.paper.cloud_particles if scene.paper.cloud_particles else None,
        "paper_time_s": scene.paper.time_s, "time_s": ours_s, "per_level": stats["cloud_particles_per_level"],
        "copies_per_level": stats["copies_per_level"], "species": list(scene.mapping.species),
    }
    frames = [(t, folder / PngOutput.path(t)) for t in run.steps]
    figure = {"preset": scene.name, "figure": scene.figure, "view": scene.camera.view, "frames": frames,
              "counts": folder / "counts.png", "map": folder / "density_map.png"}
    base = base_report(sim, sim.steps) | {"preset": scene.name}
    spectrum = {"preset": scene.name, "beta": scene.map.beta, "kind": scene.map.kind}
    if scene.map.kind == "fbm":
        freqs, power = radial_power_spectrum(sim.density)
        band = (freqs > 2.0 / min(sim.density.shape)) & (freqs < 0.25)
        spectrum["measured"] = -float(np.polyfit(np.log(freqs[band]), np.log(power[band]), 1)[0])
    return row, figure, base, spectrum


def _primitive_section(scene: Scene, out: Path) -> dict[str, Any]:
    """Figure 2: the primitive set of the first preset's first species."""
    primitive = cached_primitive(species_parameters(scene, scene.mapping.species[0]))[0]
    strip = save_strip(primitive, out / "primitive_strip.png")
    return {"particles": primitive.n_particles, "frames": primitive.n_frames,
            "solver": primitive.stats, "strip": strip.read_bytes(), "species": scene.mapping.species[0]}


def _vapour_section(scenes: Sequence[Scene]) -> dict[str, Any]:
    """Figure 3 and the lapse rates of eq. (8)-(9): a map's vapour particles at their start and on their way up."""
    from matplotlib.figure import Figure

    scene = next((s for s in scenes if s.figure == 5), scenes[0])
    sim = HybridSimulation.build(scene)
    record, atmosphere = sim.record, scene.atmosphere
    z0, tv0 = record.z0, record.tv0
    cells = sim.density[record.cell_iy, record.cell_ix]
    # the lapse rates a particle follows: dry below its condensation, moist above (eq. 8)
    particle = int(np.argmin(record.condensed_step + (record.condensed_step < 0) * 10**9))
    heights, temperatures = [], []
    for t in range(0, record.n_steps + 1, 4):
        state = record.state(t, np.array([particle]))
        heights.append(state.positions[0, 2])
        temperatures.append(state.tv[0])
    heights, temperatures = np.array(heights), np.array(temperatures)
    dry = heights < atmosphere.Pvz_max_m + 400.0
    cold = temperatures < atmosphere.Tdp_C - 0.5
    lapse = {
        "dry_C_per_km": -1000.0 * float(np.polyfit(heights[dry], temperatures[dry], 1)[0]) if dry.sum() > 2 else None,
        "moist_C_per_km": -1000.0 * float(np.polyfit(heights[cold], temperatures[cold], 1)[0])
        if cold.sum() > 2 else None,
        "paper_dry": atmosphere.dry_lapse_C_per_km, "paper_moist": atmosphere.moist_lapse_C_per_km,
        "environment": atmosphere.Ce_C_per_km,
    }
    fig = Figure(figsize=(10, 3.6))
    ax = fig.add_subplot(1, 3, 1)
    ax.imshow(sim.density, origin="lower", cmap="viridis")
    ax.set_title(f"{scene.name}: density map fNoise")
    ax = fig.add_subplot(1, 3, 2)
    sc = ax.scatter(tv0, z0, c=cells, s=6, cmap="viridis")
    ax.set_xlabel("initial temperature Tv(t0) (C), eq. 5")
    ax.set_ylabel("initial height Pvz(t0) (m), eq. 4")
    fig.colorbar(sc, ax=ax, label="map value")
    ax = fig.add_subplot(1, 3, 3)
    ax.plot(temperatures, heights, label="a vapour particle")
    ax.axvline(atmosphere.Tdp_C, color="k", linestyle=":", label="dew point")
    ax.set_xlabel("Tv (C)")
    ax.set_ylabel("height (m)")
    ax.legend(fontsize=8)
    fig.tight_layout()
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", dpi=90)
    return {"preset": scene.name, "particles": int(record.n_particles), "lapse": lapse, "figure": buffer.getvalue(),
            "first_condensation": int(record.first_condensation_step),
            "condensation_heights_m": [float(np.nanmin(record.condensation_height)),
                                       float(np.nanmax(record.condensation_height))]}


# --- the page -------------------------------------------------------------------------------------------------


def _img(data: bytes | Path, alt: str, width: int | None = None) -> str:
    raw = data.read_bytes() if isinstance(data, Path) else data
    size = f' width="{width}"' if width else ""
    return (f'<img alt="{html.escape(alt)}"{size} src="data:image/png;base64,'
            f'{base64.b64encode(raw).decode("ascii")}">')


def _n(value: float | None, digits: int = 0) -> str:
    return "-" if value is None else f"{value:,.{digits}f}"


def _table1_markdown(rows: list[dict]) -> str:
    lines = ["| preset | paper figure | species | steps | cloud particles: paper | ours | ours / paper "
             "| time: paper (Pentium 4, s) | ours (this machine, s) |", "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['preset']} | {r['figure'] or '-'} | {', '.join(r['species'])} | {r['steps']} "
                     f"| {_n(r['paper_particles'])} | {_n(r['particles'])} | {_n(r['ratio'], 3)} "
                     f"| {_n(r['paper_time_s'], 1)} | {_n(r['time_s'], 2)} |")
    return "\n".join(lines) + "\n"


def _page(rows: list[dict], figures: list[dict], bases: list[dict], spectra: list[dict], primitive: dict,
          vapour: dict) -> str:
    table = ["<table id='table1'><tr><th>preset</th><th>paper figure</th><th>scene</th><th>species</th>"
             "<th>steps</th><th>cloud particles: paper</th><th>ours</th><th>ours / paper</th>"
             "<th>copies per level</th><th>time: paper (Pentium 4, s)</th><th>ours (this machine, s)</th></tr>"]
    for r in rows:
        table.append(
            f"<tr class='row'><td>{r['preset']}</td><td>{r['figure'] or '-'}</td><td>{html.escape(r['description'])}"
            f"</td><td>{', '.join(r['species'])}</td><td>{r['steps']}</td><td>{_n(r['paper_particles'])}</td>"
            f"<td>{_n(r['particles'])}</td><td>{_n(r['ratio'], 3)}</td><td>{r['copies_per_level']}</td>"
            f"<td>{_n(r['paper_time_s'], 1)}</td><td>{_n(r['time_s'], 2)}</td></tr>")
    table.append("</table>")
    figs = []
    for f in figures:
        title, name = FIGURE_OF.get(f["figure"], f["preset"]), f["preset"]
        cells = "".join(f"<figure>{_img(path, f'{name} step {t}', 300)}<figcaption>step {t}</figcaption></figure>"
                        for t, path in f["frames"])
        figs.append(f"<h3>{title}: {f['preset']} ({f['view']} view)</h3><div class='strip'>{cells}</div>"
                    f"<div class='strip'>{_img(f['counts'], f['preset'] + ' counts', 640)}"
                    f"{_img(f['map'], f['preset'] + ' map', 320)}</div>")
    base_rows = "".join(
        f"<tr><td>{b['preset']}</td><td>{b['level1_copies']}</td><td>{b['level1_base_mean_m']:.0f}</td>"
        f"<td>{b['level1_base_minus_condensation_m']['max_abs']:.1f}</td><td>{b['level1_base_std_m']:.1f}</td>"
        f"<td>{100 * b['worst_share_of_water_100m_below_family_base']:.2f} %</td>"
        f"<td>{b['particles_below_ground']}</td></tr>" for b in bases)
    spectrum_rows = "".join(
        f"<tr><td>{s['preset']}</td><td>{s['kind']}</td><td>{s['beta']:g}</td>"
        f"<td>{_n(s.get('measured'), 2)}</td></tr>" for s in spectra)
    lapse = vapour["lapse"]
    solver = primitive["solver"] or {}
    return f"""<!doctype html>
<html><head><meta charset="utf-8"><title>cumuliform: the paper reproduced</title>
<style>body{{font-family:sans-serif;max-width:1400px;margin:2em auto;color:#222}}
table{{border-collapse:collapse;margin:1em 0}}td,th{{border:1px solid #bbb;padding:3px 8px;text-align:right}}
th{{background:#eee}}.strip{{display:flex;flex-wrap:wrap;gap:6px}}figure{{margin:0}}
figcaption{{text-align:center;font-size:small}}</style></head><body>
<h1>Abdukadir, Chiba, Fujimoto, Geni: the hybrid method for growing cumulus, reproduced by cumuliform</h1>
<p>cumuliform {__version__}, made {time.strftime("%Y-%m-%d %H:%M")} on {html.escape(platform.platform())},
{available_cores()} cores. The paper's numbers come from the presets' [paper] tables (its Table 1 and captions);
every other number on this page was computed while the page was made.</p>
<h2>Table 1: particles and times</h2>
<p>Our time is the paper's: generating every step's cloud particles (vapour rise, genealogy and evaluating all
steps), the primitive set excluded.</p>
{"".join(table)}
<h2>Figure 2: the 3D cloud primitive set ({html.escape(primitive['species'])})</h2>
<p>{primitive['particles']:,} particles at the last of {primitive['frames']} frames (paper: 16,401 and 154);
solver steps {solver.get('steps', '-')}, simulated in {_n(solver.get('wall_s'), 1)} s here when it was built
(paper: 458.2 s).</p>
{_img(primitive['strip'], 'the primitive set', 1200)}
<h2>Figure 3: the density map and the water-vapour particles (eq. 3-5)</h2>
<p>{vapour['particles']:,} vapour particles of {vapour['preset']}; the first condenses at step
{vapour['first_condensation']}; condensation heights {vapour['condensation_heights_m'][0]:.0f}-
{vapour['condensation_heights_m'][1]:.0f} m (a flat base). Lapse rates along a particle's path (eq. 8): dry
{_n(lapse['dry_C_per_km'], 2)} C/km (paper {lapse['paper_dry']:g}), moist {_n(lapse['moist_C_per_km'], 2)} C/km
(paper {lapse['paper_moist']:g}); environment {lapse['environment']:g} C/km (eq. 9).</p>
{_img(vapour['figure'], 'density map and vapour particles', 1100)}
<h2>Figures 5-9: the runs at the steps the paper shows</h2>
{"".join(figs)}
<h2>The checks that hold the physics</h2>
<h3>Flat bases on the condensation level (last step)</h3>
<table><tr><th>preset</th><th>level-1 copies</th><th>mean base (m)</th><th>worst base - condensation height (m)
</th><th>spread of bases (m)</th><th>worst share of a copy's water 100 m below its base</th>
<th>particles below ground</th></tr>{base_rows}</table>
<h3>Spectral slopes of the 1/f^beta maps</h3>
<table><tr><th>preset</th><th>map</th><th>beta asked</th><th>beta measured</th></tr>{spectrum_rows}</table>
</body></html>
"""
