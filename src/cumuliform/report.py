"""What a hybrid run reports: statistics as JSON-ready dicts and pictures of the counts over steps."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from cumuliform.atomic import save_figure
from cumuliform.cloudstep import CloudStep
from cumuliform.hybrid import HybridSimulation
from cumuliform.primitive.primitive_set import CLOUDY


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


def level1_ancestors(genealogy) -> np.ndarray:
    """For every copy, the level-1 copy its family grows from (itself for level 1)."""
    ancestor = np.arange(genealogy.n_copies)
    deeper = genealogy.level > 1
    ancestor[deeper] = genealogy.parent[deeper]
    for _ in range(int(genealogy.level.max(initial=1)) - 2):  # copies come after their parents: climb level by level
        up = genealogy.level[ancestor] > 1
        ancestor[up] = genealogy.parent[ancestor[up]]
    return ancestor


def copy_bases(cloud: CloudStep, percentile: float = 1.0) -> np.ndarray:
    """(k,) the cloud base of each copy of a step: the ``percentile`` of its cloudy particles' heights (NaN for a
    copy without cloud)."""
    cloudy = cloud.cloud_water > CLOUDY
    copy_index = np.repeat(np.arange(cloud.copies.size), np.diff(cloud.offsets))[cloudy]
    z = cloud.positions[cloudy, 2].astype(np.float64)
    order = np.lexsort((z, copy_index))
    copy_index, z = copy_index[order], z[order]
    starts = np.searchsorted(copy_index, np.arange(cloud.copies.size))
    ends = np.searchsorted(copy_index, np.arange(cloud.copies.size), side="right")
    bases = np.full(cloud.copies.size, np.nan)
    for k in np.flatnonzero(ends > starts):
        bases[k] = np.percentile(z[starts[k]:ends[k]], percentile)
    return bases


def base_report(sim: HybridSimulation, t: int) -> dict[str, Any]:
    """How the clouds of step t sit on the condensation level (docs/reproduction.md, issue 11's measures): each
    level-1 copy's base against the height where its source condensed, the spread of those bases, the share of a
    copy's cloud water more than 100 m below its family's level-1 base (the worst copy), particles below ground."""
    g, record = sim.genealogy, sim.record
    cloud = sim.step(t)
    bases = copy_bases(cloud)
    level1 = (cloud.copy_level == 1) & np.isfinite(bases)
    condensed = record.condensation_height[record.condensation_order[g.parent[cloud.copies[level1]]]]
    family_base = np.full(g.n_copies, np.nan)
    family_base[cloud.copies] = bases
    ancestor = level1_ancestors(g)[cloud.copies]
    floor = family_base[ancestor] - 100.0
    per_particle_floor = np.repeat(floor, np.diff(cloud.offsets))
    weights = cloud.weights.astype(np.float64)
    low = np.where(cloud.positions[:, 2] < per_particle_floor, weights, 0.0)
    copy_index = np.repeat(np.arange(cloud.copies.size), np.diff(cloud.offsets))
    mass = np.bincount(copy_index, weights=weights, minlength=cloud.copies.size)
    below = np.bincount(copy_index, weights=low, minlength=cloud.copies.size)
    share = np.divide(below, mass, out=np.zeros(mass.shape), where=mass > 0)
    offset = bases[level1] - condensed
    return {
        "step": t, "level1_copies": int(level1.sum()),
        "level1_base_minus_condensation_m": {"max_abs": float(np.abs(offset).max(initial=0.0)),
                                             "mean": float(offset.mean()) if offset.size else 0.0},
        "level1_base_std_m": float(bases[level1].std()) if level1.any() else 0.0,
        "level1_base_mean_m": float(bases[level1].mean()) if level1.any() else float("nan"),
        "worst_share_of_water_100m_below_family_base": float(share.max(initial=0.0)),
        "particles_below_ground": int((cloud.positions[:, 2] < 0).sum()),
    }
