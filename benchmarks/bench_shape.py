"""Benchmark: the shape of the clouds, per preset (issue 11's measures).

For each preset: the level-1 cloud bases against the heights where their sources condensed, over every
``--every``-th step from the first condensation (worst offset and worst spread of a step), the share of cloud water
hanging more than 100 m below a family's base, particles below ground; and at the last step the field seen from
above (``report.field_shape``): cover, the number and sizes of the clouds, depth / width, the deepest cloud's
anvil ratio and the area-perimeter fractal dimension of the outlines (real fields: about 1.35, Lovejoy 1982).
Prints one JSON object. Run: python benchmarks/bench_shape.py [--presets fig5,fig7a] [--every 4]
"""

from __future__ import annotations

import argparse
import json
import sys
import time

from cumuliform import default_primitive
from cumuliform.hybrid import HybridSimulation
from cumuliform.report import base_report, field_shape
from cumuliform.scene import load_scene, preset_names


def preset_shape(name: str, every: int) -> dict:
    scene = load_scene(name)
    sim = HybridSimulation.build(scene, primitive=default_primitive())
    started = time.perf_counter()
    reports = [base_report(sim, t) for t in range(sim.record.first_condensation_step, sim.steps + 1, every)]
    last = reports[-1] if reports[-1]["step"] == sim.steps else base_report(sim, sim.steps)
    return {
        "steps_checked": len(reports),
        "base_mean_m": round(last["level1_base_mean_m"], 1),
        "worst_base_offset_m": round(max(r["level1_base_minus_condensation_m"]["max_abs"] for r in reports), 1),
        "worst_base_spread_m": round(max(r["level1_base_std_m"] for r in reports), 1),
        "worst_water_share_100m_below_base": round(max(r["worst_share_of_water_100m_below_family_base"]
                                                       for r in reports), 5),
        "particles_below_ground": max(r["particles_below_ground"] for r in reports),
        "field_at_last_step": field_shape(sim, sim.steps),
        "seconds": round(time.perf_counter() - started, 1),
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--presets", default=",".join(preset_names()))
    parser.add_argument("--every", type=int, default=4, help="check the bases every N-th step")
    args = parser.parse_args()
    presets = {name: preset_shape(name, args.every) for name in args.presets.split(",")}
    goals = {"base_offset_m": "<= 50", "base_spread_m": "<= 30", "water_share_100m_below_base": "<= 0.005",
             "particles_below_ground": "0", "fractal_dimension_of_real_fields": "about 1.35"}
    met = all(p["worst_base_offset_m"] <= 50 and p["worst_base_spread_m"] <= 30
              and p["worst_water_share_100m_below_base"] <= 0.005 and p["particles_below_ground"] == 0
              for p in presets.values())
    print(json.dumps({"benchmark": "shape", "presets": presets, "goals": goals, "goals_met": met}, indent=2))
    return 0 if met else 1


if __name__ == "__main__":
    sys.exit(main())
