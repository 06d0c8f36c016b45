"""The preview page in a real browser (Debian's Chromium, headless, driven by Playwright): load, a slider, a scrub,
a painted map, a bad value and a save, each checked on screenshots of the page's regions."""

import io
import json
import re
import subprocess
import sys
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from cumuliform.scene import load_scene, parse_scene
from cumuliform.scene.writing import scene_to_toml

pytestmark = pytest.mark.browser

from browser import launch, sync_playwright  # skips this module without Chromium

TINY = str(Path(__file__).parent / "scenes" / "tiny.toml")


@pytest.fixture
def server(cached_default_primitive, tmp_path):
    """`cumuliform preview tests/scenes/tiny.toml --no-browser` on a free port; yields its URL."""
    process = subprocess.Popen([sys.executable, "-m", "cumuliform.cli", "preview", TINY, "--no-browser",
                                "--out", str(tmp_path / "render")],
                               stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=tmp_path)
    try:
        lines = []
        for line in process.stdout:
            lines.append(line)
            found = re.search(r"http://127\.0\.0\.1:\d+/", line)
            if found:
                yield found.group(0)
                break
        else:
            pytest.fail("the preview did not start:\n" + "".join(lines))
    finally:
        process.terminate()
        process.wait(timeout=30)


def picture(locator) -> np.ndarray:
    return np.asarray(Image.open(io.BytesIO(locator.screenshot())).convert("RGB"), np.float64)


def changed(a: np.ndarray, b: np.ndarray) -> float:
    """Mean absolute difference of two screenshots of one region (0: identical)."""
    assert a.shape == b.shape
    return float(np.abs(a - b).mean())


def wait_for_picture(page, count: int) -> dict:
    """Wait until the page has answered ``count`` events with a picture or an error; the last answer."""
    page.wait_for_function(f"window.cumuliformPreview.latencies.length >= {count}", timeout=30_000)
    return page.evaluate("window.cumuliformPreview.latencies.at(-1)")


def test_tune_scrub_paint_refuse_and_save_in_chromium(server, tmp_path):
    with sync_playwright() as p:
        browser = launch(p)
        page = browser.new_page(viewport={"width": 1400, "height": 900})
        errors = []
        page.on("pageerror", lambda error: errors.append(str(error)))
        page.goto(server)

        # load: a frame of the last step, the map and the counts plot
        assert wait_for_picture(page, 1)["kind"] == "load"
        page.wait_for_function("document.getElementById('counts').complete && "
                               "document.getElementById('counts').naturalWidth > 0")
        frame, paper_map, counts = page.locator("#frame"), page.locator("#map"), page.locator("#counts")
        assert page.locator("#frame").get_attribute("data-step") == "420"
        loaded = {"frame": picture(frame), "map": picture(paper_map), "counts": picture(counts)}
        assert loaded["frame"].std() > 5  # sky, ground and clouds, not a blank

        # a slider: the sun, dragged by the mouse, rebuilds the sky and re-renders the cached density, nothing else
        slider = page.locator('.control[data-id="render.sun_elevation_deg"] input[type=range]')
        slider.scroll_into_view_if_needed()
        box = slider.bounding_box()
        page.mouse.click(box["x"] + 0.85 * box["width"], box["y"] + box["height"] / 2)
        answer = wait_for_picture(page, 2)
        assert answer["kind"] == "change" and not answer["refused"]
        assert set(answer["rebuilt"]) == {"sky", "render", "tone map"}
        elevation = float(page.locator('.control[data-id="render.sun_elevation_deg"] input.value').input_value())
        assert 55 < elevation < 70
        sunny = picture(frame)
        assert changed(sunny, loaded["frame"]) > 1.0
        assert changed(picture(paper_map), loaded["map"]) == 0 and changed(picture(counts), loaded["counts"]) == 0

        # a scrub: the first step has no cloud yet; back at the last step the same picture comes from the cache
        page.locator("#step").focus()
        page.keyboard.press("Home")
        answer = wait_for_picture(page, 3)
        assert answer["kind"] == "scrub" and frame.get_attribute("data-step") == "0"
        assert set(answer["rebuilt"]) == {"splat", "render", "tone map"}
        early = picture(frame)
        assert changed(early, sunny) > 1.0
        assert changed(picture(paper_map), loaded["map"]) == 0
        page.keyboard.press("End")
        answer = wait_for_picture(page, 4)
        assert answer["rebuilt"] == {} and changed(picture(frame), sunny) == 0

        # paint: a stroke across the map re-simulates from the vapour up
        paper_map.scroll_into_view_if_needed()
        mbox = paper_map.bounding_box()
        page.mouse.move(mbox["x"] + 0.2 * mbox["width"], mbox["y"] + 0.5 * mbox["height"])
        page.mouse.down()
        for f in np.linspace(0.2, 0.8, 12):
            page.mouse.move(mbox["x"] + f * mbox["width"], mbox["y"] + 0.5 * mbox["height"])
        page.mouse.up()
        answer = wait_for_picture(page, 5)
        assert answer["kind"] == "paint" and {"density map", "vapour", "genealogy"} <= set(answer["rebuilt"])
        assert "primitive" not in answer["rebuilt"]
        painted = {"frame": picture(frame), "map": picture(paper_map)}
        assert changed(painted["map"], loaded["map"]) > 1.0 and changed(painted["frame"], sunny) > 1.0
        assert page.locator('.control[data-id="map.kind"] select').input_value() == "image"

        # a bad value: the loader's own one-line error, the pictures stay
        size = page.locator('.control[data-id="mapping.size_scale"] input.value')
        size.fill("1000")
        size.press("Enter")
        answer = wait_for_picture(page, 6)
        assert answer["refused"]
        with pytest.raises(ValueError) as expected:
            parse_scene(Path(TINY).read_text().replace("[mapping]\n", "[mapping]\nsize_scale = 1000\n"), file=TINY)
        assert page.locator("#error").inner_text() == str(expected.value)
        assert page.locator('.control[data-id="mapping.size_scale"]').get_attribute("class") == "control bad"
        assert changed(picture(frame), painted["frame"]) == 0
        size.fill("1.5")
        size.press("Enter")
        answer = wait_for_picture(page, 7)
        assert not answer["refused"] and page.locator("#error").is_hidden()

        # save: the file loads back as the scene on screen, the painted map beside it
        target = tmp_path / "tuned.toml"
        page.locator("#save-path").fill(str(target))
        page.locator("#save").click()
        page.wait_for_function("document.getElementById('save-message').textContent.startsWith('saved')")
        scene = load_scene(target)
        assert scene.render.sun_elevation_deg == elevation
        assert scene.map.kind == "image" and scene.map.image == "tuned_map.png"
        assert (tmp_path / "tuned_map.png").is_file()
        shown = np.frombuffer(page.request.get(server + "api/map").body(), "<f4").reshape(scene.map.shape)
        assert np.array_equal(np.flipud(shown), scene.density_map().astype(np.float32))
        assert scene_to_toml(scene) == target.read_text()
        assert not errors
        browser.close()

    # what another site could send: a POST without the page's header, a request naming another host
    refused = urllib.request.Request(server + "api/save", data=json.dumps({"path": str(tmp_path / "x.toml")}).encode(),
                                     headers={"Content-Type": "text/plain"})
    with pytest.raises(urllib.error.HTTPError) as answer:
        urllib.request.urlopen(refused)
    assert answer.value.code == 403 and not (tmp_path / "x.toml").exists()
    with pytest.raises(urllib.error.HTTPError) as answer:
        urllib.request.urlopen(urllib.request.Request(server + "api/state", headers={"Host": "evil.example"}))
    assert answer.value.code == 400

