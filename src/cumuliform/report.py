"""What a hybrid run reports: statistics as JSON-ready dicts and pictures of the counts over steps."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from cumuliform.atomic import save_figure
from cumuliform.hybrid import HybridSimulation


def run_stats(sim: HybridSimulation) -> dict[str, Any]:
    """The numbers of a run at its last step, next to the paper's Table 1 values when the scene has them."""
    counts = sim.step_counts()
    last = sim.steps
    per_level = counts["cloud_particles_per_level"][last]
    stats: dict[str, Any] = {
        "preset": sim.scene.name,
        "figure": sim.scene.figure,
        "steps": sim.steps,
        "cloud_particles": int(per_level.sum()),
        "cloud_particles_per_level": [int(v) for v in per_level],
        "copies_per_level": [int(v) for v in counts["copies_per_level"][last]],
        "condensation_particles": int(counts["condensation_particles"][last]),
        "vapour_particles": int(sim.record.n_particles),
        "first_condensation_step": int(sim.record.first_condensation_step),
        "max_level_reached": int(counts["max_level"][last]),
        "timings_s": dict(sim.timings_s),
    }
    paper = sim.scene.paper
    if paper is not None and paper.cloud_particles:
        stats["paper_cloud_particles"] = paper.cloud_particles
        stats["ratio_to_paper"] = stats["cloud_particles"] / paper.cloud_particles
    return stats


def save_counts_plot(sim: HybridSimulation, path: str | os.PathLike[str]) -> Path:
    """Cloud particles per recursion level over the steps (stacked), with condensation particles and copies."""
    from matplotlib.figure import Figure

    counts = sim.step_counts()
    steps = np.arange(sim.steps + 1)
    per_level = counts["cloud_particles_per_level"]
    used = max(1, int(counts["max_level"].max()))
    fig = Figure(figsize=(10, 3.8))
    ax = fig.add_subplot(1, 2, 1)
    ax.stackplot(steps, per_level[:, :used].T / 1e6, labels=[f"level {L}" for L in range(1, used + 1)])
    paper = sim.scene.paper
    if paper is not None and paper.cloud_particles:
        ax.axhline(paper.cloud_particles / 1e6, color="k", linestyle="--", linewidth=1,
                   label=f"paper, Table 1: {paper.cloud_particles:,}")
    ax.set_xlabel("step t")
    ax.set_ylabel("cloud particles (millions)")
    ax.set_title(f"{sim.scene.name}: cloud particles per recursion level")
    ax.legend(fontsize=8, loc="upper left")
    ax = fig.add_subplot(1, 2, 2)
    ax.plot(steps, counts["condensation_particles"], color="k", label="condensation particles Nv(t)")
    for L in range(used):
        ax.plot(steps, counts["copies_per_level"][:, L], label=f"copies, level {L + 1}")
    ax.set_xlabel("step t")
    ax.set_ylabel("count")
    ax.set_yscale("symlog")
    ax.set_title("sources")
    ax.legend(fontsize=8, loc="upper left")
    fig.tight_layout()
    return save_figure(fig, path)
