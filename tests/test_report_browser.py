"""The report of a small run opened from file:// in headless Chromium (the system browser,
driven by playwright): no console error, every interactive figure draws, the alpha slider and
the explorer change what is drawn, every image and link resolves. A screenshot of the whole
page is left in the test's temporary folder.

Skips only where no Chromium is installed (`.ci/run` installs the Debian package)."""

from __future__ import annotations

import io
import shutil
from pathlib import Path
from urllib.parse import unquote, urlparse

import pytest
from conftest import run_ers
from test_report import run_dir  # noqa: F401  (the module-scoped run folder fixture)

BROWSERS = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")

# Every bokeh document has drawn every root (BokehJS's own notion of "idle").
IDLE = ("() => window.Bokeh !== undefined && Bokeh.documents.length > 0 && "
        "Bokeh.documents.every(d => d.is_idle)")


def _browser() -> str:
    for name in BROWSERS:
        path = shutil.which(name)
        if path:
            return path
    pytest.skip(f"no Chromium found on PATH (looked for {', '.join(BROWSERS)}); "
                "install it with `apt-get install chromium`")


def _ink(png: bytes) -> int:
    """Pixels of a screenshot that carry colour: data, not grey axes, text or white space."""
    import numpy as np
    from PIL import Image

    rgb = np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), dtype=np.int16)
    return int(((rgb.max(axis=2) - rgb.min(axis=2)) > 40).sum())


@pytest.fixture(scope="module")
def report(run_dir, tmp_path_factory):  # noqa: F811
    out = tmp_path_factory.mktemp("browser") / "report"
    run_ers("report", run_dir, "-o", out, "-q")
    return out


def _model(page, name: str, attr: str):
    return page.evaluate(f"() => Bokeh.documents[0].get_model_by_name({name!r}).{attr}")


def test_report_in_headless_chromium(report, tmp_path, record_property):
    exe = _browser()
    from playwright.sync_api import sync_playwright  # the `test` extra: a missing one fails

    problems: list[str] = []
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=exe)
        page = browser.new_page(viewport={"width": 1280, "height": 900})
        page.on("console", lambda m: problems.append(f"console {m.type}: {m.text}")
                if m.type == "error" or (m.type == "warning" and "bokeh" in m.text) else None)
        page.on("pageerror", lambda e: problems.append(f"page error: {e}"))
        page.on("requestfailed", lambda r: problems.append(f"request failed: {r.url}"))
        page.goto((report / "index.html").as_uri())
        page.wait_for_function(IDLE, timeout=30_000)
        # First render: navigation start until every figure is drawn (issue 20's target is
        # 2 s on 2 idle cores; a loaded machine only waits longer, so it is recorded, not
        # asserted: docs/benchmarks-report.md)
        first_ms = page.evaluate("() => performance.now()")
        record_property("first_render_ms", round(first_ms))
        (tmp_path / "first_render_ms.txt").write_text(f"{first_ms:.0f}\n")

        # Every interactive figure draws something coloured; the static ones are real images.
        figures = page.query_selector_all("figure.ers-live")
        names = [f.get_attribute("data-figure") for f in figures]
        assert {"tradeoff", "tubes_lane_keep", "tubes_lane_change"} <= set(names)
        for name, fig in zip(names, figures):
            assert _ink(fig.screenshot()) > 500, f"{name} draws nothing"
        images = page.evaluate("() => [...document.images].map(i => [i.alt, i.complete, "
                               "i.naturalWidth])")
        assert images, "no static figure in the page"
        for alt, complete, width in images:
            assert complete and width > 0, f"image {alt} does not load"

        # Every link points at a file of the report folder.
        links = page.evaluate("() => [...document.querySelectorAll('a[href]')].map(a => a.href)")
        assert links
        for href in links:
            url = urlparse(href)
            assert url.scheme == "file", f"link leaves the report: {href}"
            assert Path(unquote(url.path)).is_file(), f"broken link {href}"

        # Moving the alpha slider recolours the lines, moves the tube and refills the explorer.
        tube = page.query_selector("figure[data-figure='tubes_lane_change']")
        before = tube.screenshot()
        start, end = _model(page, "alpha_lane_change", "value"), _model(page, "alpha_lane_change",
                                                                         "end")
        rows_before = _model(page, "explorer_rows_lane_change", "data.window.length")
        rejected_before = _model(page, "rejected_lane_change", "data.x.length")
        page.evaluate("() => { const s = Bokeh.documents[0].get_model_by_name('alpha_lane_change');"
                      " s.value = s.end; }")
        page.wait_for_function(IDLE, timeout=10_000)
        page.wait_for_timeout(300)  # one animation frame at least, for the repaint
        assert end != start
        assert _model(page, "rejected_lane_change", "data.x.length") > rejected_before
        assert _model(page, "explorer_rows_lane_change", "data.window.length") >= rows_before
        assert tube.screenshot() != before, "the alpha slider changed nothing on screen"
        info = _model(page, "tube_info_lane_change", "text")
        assert info.startswith("alpha = 0.2:"), info

        # Picking another row of the explorer draws that window.
        n_rows = _model(page, "explorer_rows_lane_change", "data.window.length")
        assert n_rows >= 2, "too few windows leave the smallest tube to exercise the explorer"
        first_pick = _model(page, "sel_lane_change", "data.y")
        page.evaluate("() => Bokeh.documents[0].get_model_by_name("
                      "'explorer_rows_lane_change').selected.indices = [1]")
        assert _model(page, "sel_lane_change", "data.y") != first_pick
        picked = _model(page, "explorer_info_lane_change", "text")
        second = _model(page, "explorer_rows_lane_change", "data.window[1]")
        assert f"<b>{second}</b> (driver" in picked, picked

        shot = tmp_path / "report.png"
        page.screenshot(path=str(shot), full_page=True)
        browser.close()
    assert shot.stat().st_size > 10_000
    assert not problems, "\n".join(problems)
