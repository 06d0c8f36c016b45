"""cumuliform report: the paper reproduced in one page, opened in a real browser (headless Chromium)."""

import pytest

from browser import launch, sync_playwright  # skips this module without Chromium

pytestmark = [pytest.mark.browser, pytest.mark.slow]


def test_the_report_shows_table_1_and_every_figure_loads(tmp_path, cached_default_primitive):
    from cumuliform.cli import main

    out = tmp_path / "report"
    assert main(["report", "--out", str(out), "--presets", "fig6,fig9", "--resolution", "96x54", "--quiet"]) == 0
    page_file = out / "report.html"
    with sync_playwright() as p:
        browser = launch(p)
        try:
            page = browser.new_page()
            page.goto(page_file.as_uri())
            rows = page.locator("#table1 tr.row")
            assert rows.count() == 2
            assert "492,646" in rows.nth(0).inner_text()  # the paper's Table 1 count for figure 6, beside ours
            images = page.locator("img")
            assert images.count() >= 7
            loaded = page.evaluate("Array.from(document.images).every(i => i.complete && i.naturalWidth > 0)")
            assert loaded
            text = page.inner_text("body")
            assert "Figure 2" in text and "Figure 3" in text and "Figure 9" in text and "Lapse rates" in text
        finally:
            browser.close()
    table = (out / "table1.md").read_text().splitlines()
    assert len(table) == 4 and table[2].startswith("| fig6 | 6 |") and "| 492,646 |" in table[2]
    # a second report reuses every frame of the first
    before = sorted(p.stat().st_mtime_ns for p in (out / "runs").rglob("frame_*.png"))
    assert main(["report", "--out", str(out), "--presets", "fig6,fig9", "--resolution", "96x54", "--quiet"]) == 0
    assert sorted(p.stat().st_mtime_ns for p in (out / "runs").rglob("frame_*.png")) == before
