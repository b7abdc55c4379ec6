"""The report in a real browser: Debian's headless Chromium, driven by its chromedriver
through selenium. The page loads, every image (the figures and the animated GIF) is
there and decoded, and the first heading is the verdict."""

from __future__ import annotations

import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path

import pytest

from corral.cli import main
from tests.conftest import PAPER

pytestmark = pytest.mark.slow

CHROMIUM, CHROMEDRIVER = shutil.which("chromium"), shutil.which("chromedriver")
# what Chromium needs here: no sandbox (root), no GPU, and nothing that reaches out
FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
         "--disable-component-update", "--disable-sync", "--no-first-run",
         "--disable-dev-shm-usage", "--window-size=1100,1400")


@pytest.fixture(scope="module")
def browser() -> Iterator[object]:
    if CHROMIUM is None or CHROMEDRIVER is None:
        pytest.skip("no chromium/chromedriver (make sysdeps installs them as root)")
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    with tempfile.TemporaryDirectory(prefix="corral-chromium-") as profile:
        for flag in (*FLAGS, f"--user-data-dir={profile}"):
            opts.add_argument(flag)
        driver = webdriver.Chrome(options=opts, service=Service(CHROMEDRIVER))
        driver.set_page_load_timeout(60)
        try:
            yield driver
        finally:
            driver.quit()


def _report(tmp: Path, duration_s: float, *sets: str) -> Path:
    args = [a for s in sets for a in ("--set", s)]
    assert main(["sim", str(PAPER), "--duration", repr(duration_s), *args, "--out", str(tmp),
                 "--report", "--quiet"]) == 0
    return tmp / "report.html"


@pytest.mark.parametrize(("duration_s", "sets", "verdict"), [
    # settled by 4.6 s, as printed (with the safety filter F2 is 0.23 outside at 6 s: the
    # last third of 8 s; the 15 s run is contained, test_safety_runs)
    (8.0, ("topology.switching=fixed", "safety.enabled=false"), "✔ Contained"),
    (3.0, (), "✘ Not contained"),  # the paper's switching every second
])
def test_report_loads_with_every_image_and_the_verdict_first(
        browser: object, tmp_path: Path, duration_s: float, sets: tuple[str, ...],
        verdict: str) -> None:
    from selenium.webdriver.support.ui import WebDriverWait

    page = _report(tmp_path, duration_s, *sets)
    driver = browser
    driver.get(page.as_uri())  # type: ignore[attr-defined]
    WebDriverWait(driver, 60).until(  # type: ignore[arg-type]
        lambda d: d.execute_script("return document.readyState") == "complete")
    images = driver.execute_script(  # type: ignore[attr-defined]
        "return Array.from(document.images).map(i => [i.getAttribute('src'), i.complete, i.naturalWidth])")
    srcs = {src for src, _c, _w in images}
    assert {"states.png", "observer_errors.png", "events.png", "weights.png",
            "hull_distance.png", "graphs.png", "plane.png", "plane.gif"} <= srcs
    broken = [src for src, complete, width in images if not complete or width == 0]
    assert not broken, f"images that did not load: {broken}"
    first = driver.execute_script(  # type: ignore[attr-defined]
        "const h = document.querySelector('h1, h2, h3, h4, h5, h6');"
        "return [h.tagName, h.closest('#verdict') !== null, h.textContent]")
    assert first[0] == "H1" and first[1], first
    assert first[2].startswith(verdict), first[2]
    # on the first screen: the verdict block ends within the window's height
    bottom = driver.execute_script(  # type: ignore[attr-defined]
        "return document.getElementById('verdict').getBoundingClientRect().bottom")
    assert bottom < 1400
