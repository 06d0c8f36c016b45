"""How long the preview page takes to answer, in a real browser: ``python -m cumuliform.preview.benchmark fig7a``.

Starts ``cumuliform preview SCENE --no-browser``, drives headless Chromium (Playwright, Debian's /usr/bin/chromium)
through ``--repeat`` changes of each kind, each to a value not shown before (so no cached frame answers), and
prints one JSON object: for each kind, the time from the page's event to the new picture on screen (median and
worst, milliseconds) and the stages the server rebuilt with their median seconds. The reference, measured in the
same run in this process: one frame of the scene's last step at the preview's size computed directly (step,
splat, render, tone map), the floor a page answer cannot beat. ``--screenshot PATH`` also saves the page as loaded
(docs/images/preview.png).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import statistics
import subprocess
import sys
import time
from typing import Any

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--no-sandbox", "--headless", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run"]


def direct_frame_s(scene_name: str, size: int, repeat: int) -> dict[str, float]:
    """Best seconds of one preview frame of the last step computed directly, by stage."""

    import numba

    from cumuliform.frames import simulation_grid
    from cumuliform.hybrid import HybridSimulation
    from cumuliform.preview.session import preview_params, render_preview
    from cumuliform.render import tonemap
    from cumuliform.render.sky_params import SceneLights
    from cumuliform.scene import load_scene
    from cumuliform.volume import step_density

    scene = load_scene(scene_name)
    sim = HybridSimulation.build(scene)
    params = preview_params(scene.render, size)
    grid = simulation_grid(sim, params.steps(sim.steps, sim.record.first_condensation_step), params.max_voxels)
    lights = SceneLights.of_scene(scene, params)
    threads, t = numba.get_num_threads(), sim.steps
    best: dict[str, float] = {}
    for _ in range(repeat + 1):  # the first compiles or loads the kernels
        times = {}
        started = time.perf_counter()
        cloud = sim.step(t)
        times["step"] = time.perf_counter() - started
        started = time.perf_counter()
        density = step_density(cloud, grid, threads, ceiling=sim.max_cloud_water()).density
        times["splat"] = time.perf_counter() - started
        started = time.perf_counter()
        camera = sim.scene.camera.camera(grid, params.width, params.height, t)
        hdr = render_preview(density, grid, camera, lights(camera), params)
        times["render"] = time.perf_counter() - started
        started = time.perf_counter()
        tonemap(hdr, params.exposure)
        times["tone map"] = time.perf_counter() - started
        times["total"] = sum(times.values())
        best = times if not best or times["total"] < best["total"] else best
    return best


def _changes(repeat: int, steps: int, first: int) -> list[tuple[str, str | None, Any]]:
    """(kind, control id or None for a scrub, value) for every event, each value new."""
    events: list[tuple[str, str | None, Any]] = []
    for i in range(repeat):
        events.append(("sun elevation", "render.sun_elevation_deg", 25 + 3 * i))
    for i in range(repeat):
        events.append(("exposure", "render.exposure", round(1.6 + 0.1 * i, 2)))
    for i in range(repeat):
        events.append(("scrub", None, max(0, steps - 7 - 11 * i) if first < 0 else
                       min(steps, first + 5 + (steps - first - 5) * i // max(1, repeat))))
    for i in range(repeat):
        events.append(("mapping: selection ratio", "mapping.selection_ratio", [round(0.27 + 0.01 * i, 2)]))
    for i in range(repeat):
        events.append(("map: beta", "map.beta", round(3.2 + 0.02 * i, 2)))
    return events


def measure(scene_name: str, repeat: int, size: int, screenshot: str | None) -> dict[str, Any]:
    from playwright.sync_api import sync_playwright

    process = subprocess.Popen([sys.executable, "-m", "cumuliform.cli", "preview", scene_name, "--no-browser",
                                "--size", str(size)], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        url = None
        for line in process.stdout:
            found = re.search(r"http://\S+/", line)
            if found:
                url = found.group(0)
                break
        if url is None:
            raise RuntimeError("the preview did not start")
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
            page = browser.new_page(viewport={"width": 1400, "height": 900})
            page.goto(url)
            page.wait_for_function("window.cumuliformPreview.latencies.length >= 1", timeout=120_000)
            state = page.evaluate("window.cumuliformPreview.state")
            if screenshot:  # the scene as loaded, with its counts plot
                page.wait_for_function("document.getElementById('counts').naturalWidth > 0", timeout=60_000)
                page.screenshot(path=screenshot)
            results: dict[str, list[dict[str, Any]]] = {}
            for count, (kind, control, value) in enumerate(_changes(repeat, state["steps"],
                                                                    state["first_condensation_step"]), start=2):
                if control is None:
                    page.evaluate("(step) => { const s = document.getElementById('step'); s.value = step; "
                                  "s.dispatchEvent(new Event('input')); }", value)
                else:
                    page.evaluate("([id, value]) => { const row = document.querySelector("
                                  "`.control[data-id=\"${id}\"]`); const box = row.querySelector('input.value'); "
                                  "box.value = String(value); box.dispatchEvent(new Event('change')); }",
                                  [control, value[0] if isinstance(value, list) else value])
                page.wait_for_function(f"window.cumuliformPreview.latencies.length >= {count}", timeout=60_000)
                results.setdefault(kind, []).append(page.evaluate("window.cumuliformPreview.latencies.at(-1)"))
            browser.close()
    finally:
        process.terminate()
        process.wait(timeout=30)

    def summary(answers: list[dict[str, Any]]) -> dict[str, Any]:
        ms = [a["ms"] for a in answers]
        stages = sorted({s for a in answers for s in a["rebuilt"]})
        return {"n": len(ms), "median_ms": round(statistics.median(ms), 1), "max_ms": round(max(ms), 1),
                "refused": sum(a["refused"] for a in answers),
                "rebuilt_median_s": {s: round(statistics.median(a["rebuilt"].get(s, 0.0) for a in answers), 4)
                                     for s in stages}}

    return {kind: summary(answers) for kind, answers in results.items()}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("scene", nargs="?", default="fig7a")
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--size", type=int, default=480)
    parser.add_argument("--screenshot", metavar="PNG")
    args = parser.parse_args(argv)
    reference = direct_frame_s(args.scene, args.size, 3)
    page = measure(args.scene, args.repeat, args.size, args.screenshot)
    print(json.dumps({"scene": args.scene, "preview_size": args.size, "cores": os.cpu_count(),
                      "reference_direct_frame_s": {k: round(v, 4) for k, v in reference.items()},
                      "page": page}, indent=2))


if __name__ == "__main__":
    main()
