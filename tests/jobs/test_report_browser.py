"""The report in headless Chromium at 1,400 px: the verdict above the fold, no table wider
than its box (Debian's chromium driven by Playwright, as tests/service/test_pages.py)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from gimbal_mc.jobs.run import run_campaign
from gimbal_mc.jobs.spec import CampaignSpec

pytestmark = pytest.mark.browser

CHROMIUM = os.environ.get("CHROMIUM_PATH", "/usr/bin/chromium")
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]
WIDTH, HEIGHT = 1400, 900


@pytest.fixture(scope="module")
def report(tmp_path_factory) -> Path:
    # a level sweep: every table kind, the level table and the per-level verdict
    spec = CampaignSpec.from_mapping({
        "name": "report-layout", "seed": 3, "n_samples": 60, "t_end_s": 60.0, "levels_pct": [0, 25],
        "requirements": ["settling_time_2pct_s <= 50", "overshoot_pct <= 15"],
        "dispersions": {p: {"kind": "uniform", "pct": 25} for p in ("K_V", "T_C", "T_DL", "T_S", "sigma")}})
    out = tmp_path_factory.mktemp("report")
    run_campaign(spec, out, chunk=60)
    return out / "report.html"


def test_verdict_above_the_fold_and_no_table_overflows(report):
    from playwright.sync_api import sync_playwright

    if not Path(CHROMIUM).exists():
        pytest.fail(f"{CHROMIUM} not found: install Debian's chromium (apt-get install -y chromium)")
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS, headless=True)
        try:
            page = browser.new_page(viewport={"width": WIDTH, "height": HEIGHT})
            page.goto(report.as_uri())
            box = page.locator("#verdict").bounding_box()
            first = page.locator("#verdict li .conclusion").first
            first_box = first.bounding_box()
            assert box is not None and box["y"] < HEIGHT / 3, box
            assert first_box["y"] + first_box["height"] <= HEIGHT, first_box  # the first conclusion is in view
            assert "in the mean" in first.inner_text()
            # every table fits its container and the page does not scroll sideways
            widths = page.evaluate("""() => Array.from(document.querySelectorAll('.tbl-wrap'), (d) => ({
                id: d.closest('section') ? d.closest('section').id : '', scroll: d.scrollWidth, client: d.clientWidth,
                right: d.querySelector('table').getBoundingClientRect().right}))""")
            assert len(widths) >= 6
            over = [w for w in widths if w["scroll"] > w["client"] or w["right"] > WIDTH]
            assert not over, over
            assert page.evaluate("document.documentElement.scrollWidth") <= WIDTH
            assert page.locator("#headline").inner_text().count("W/O") > 0
            assert "-2.206e+05" not in page.locator("#headline table").first.inner_text()
        finally:
            browser.close()
