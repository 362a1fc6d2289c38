"""Size and first render of a report page in headless Chromium (system browser via playwright).

First render = time from navigation start until every bokeh document on the page is idle (all
its figures drawn, BokehJS's own notion); for a page without interactive figures, until the
load event. On a loaded machine the wall time mostly measures the wait for a core, so the main
thread's CPU time up to that point (Chrome's ThreadTime, from the DevTools Performance domain)
is printed too. Prints one Markdown row per page for docs/benchmarks-report.md (median
of `--repeat` fresh loads, each in a new tab).

    /work/venv/bin/python benchmarks/report_page.py REPORT/index.html [...] [--repeat 5]
"""

from __future__ import annotations

import argparse
import shutil
import statistics
from pathlib import Path

IDLE = ("() => document.readyState === 'complete' && (window.Bokeh === undefined || "
        "(Bokeh.documents.length > 0 && Bokeh.documents.every(d => d.is_idle)))")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("pages", nargs="+", type=Path)
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    from playwright.sync_api import sync_playwright

    print("| page | size (MB) | first render, wall (ms) | main-thread CPU (ms) |")
    print("|---|---|---|---|")
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=shutil.which("chromium"))
        for path in args.pages:
            times, busy = [], []
            for _ in range(args.repeat):
                page = browser.new_page(viewport={"width": 1280, "height": 900})
                cdp = page.context.new_cdp_session(page)
                cdp.send("Performance.enable")
                page.goto(path.resolve().as_uri())
                page.wait_for_function(IDLE, timeout=60_000, polling="raf")
                times.append(page.evaluate("() => performance.now()"))
                metrics = {m["name"]: m["value"] for m in
                           cdp.send("Performance.getMetrics")["metrics"]}
                busy.append(1000.0 * metrics["ThreadTime"])
                page.close()
            print(f"| {path} | {path.stat().st_size / 1e6:.2f} | "
                  f"{statistics.median(times):.0f} | {statistics.median(busy):.0f} |")
        browser.close()


if __name__ == "__main__":
    main()
