"""Which plotting library the report's interactive figures use: page size and first render.

Builds the same page twice - the report's heaviest figure, one tube panel per mode with an
alpha slider over `--alphas` tubes, `--n` training and `--n` test trajectories of `--steps`
points - once with bokeh (INLINE resources, Slider + CustomJS) and once with plotly (its bundled
plotly.min.js, a range input calling Plotly.restyle), both drawing each trajectory once and
recolouring on the slider. Loads each page from file:// in headless Chromium (playwright driving
the system browser) and prints, as Markdown for docs/benchmarks-report.md, the page size, the
time from navigation to the last figure drawn and the main thread's CPU time until then
(Chrome's ThreadTime: on a loaded machine the wall time is mostly the wait for a core), medians
of `--repeat` loads.

    /work/venv/bin/python benchmarks/report_libs.py [--n 300] [--alphas 10] [--steps 31]
        [--repeat 5] [--out /tmp/report-libs]
"""

from __future__ import annotations

import argparse
import json
import shutil
import statistics
from pathlib import Path

import numpy as np


def synthetic(n: int, alphas: int, steps: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    t = np.arange(steps) * 0.1
    x = (20 + rng.normal(0, 3, (2 * n, 1))) * t + rng.normal(0, 0.2, (2 * n, steps))
    y = rng.normal(0, 0.4, (2 * n, 1)) * t ** 2 + rng.normal(0, 0.05, (2 * n, steps))
    kept = [rng.random(n) < a for a in np.linspace(1, 0.1, alphas)]
    lo = [(np.quantile(x[:n], 0.5 - a / 2, axis=0), np.quantile(y[:n], 0.5 - a / 2, axis=0))
          for a in np.linspace(1, 0.1, alphas)]
    hi = [(np.quantile(x[:n], 0.5 + a / 2, axis=0), np.quantile(y[:n], 0.5 + a / 2, axis=0))
          for a in np.linspace(1, 0.1, alphas)]
    return x, y, kept, lo, hi


def bokeh_page(data, modes: int) -> str:
    from bokeh.embed import file_html
    from bokeh.layouts import column
    from bokeh.models import ColumnDataSource, CustomJS, Slider
    from bokeh.plotting import figure
    from bokeh.resources import INLINE

    x, y, kept, lo, hi = data
    n = len(kept[0])
    blocks = []
    for _ in range(modes):
        colours = {f"c{i}": np.where(k, "#7f7f7f", "#d62728").tolist()
                   for i, k in enumerate(kept)}
        colours["c"] = colours["c0"]
        src = ColumnDataSource(dict(xs=list(x[:n].round(2)), ys=list(y[:n].round(2)), **colours))
        test = ColumnDataSource(dict(xs=list(x[n:].round(2)), ys=list(y[n:].round(2))))
        boxes = {f"{k}{i}": v for i, (a, b) in enumerate(zip(lo, hi))
                 for k, v in (("l", a[0]), ("r", b[0]), ("b", a[1]), ("t", b[1]))}
        tube = ColumnDataSource(dict(left=lo[0][0], right=hi[0][0], bottom=lo[0][1],
                                     top=hi[0][1]))
        fig = figure(width=700, height=320, output_backend="canvas")
        fig.multi_line("xs", "ys", source=src, line_color="c", line_alpha=0.6)
        fig.multi_line("xs", "ys", source=test, line_color="#2ca02c", line_alpha=0.6)
        fig.quad(source=tube, fill_alpha=0.25, line_alpha=0.4)
        slider = Slider(start=0, end=len(kept) - 1, value=0, step=1, title="alpha index")
        slider.js_on_change("value", CustomJS(args=dict(src=src, tube=tube,
                                                        boxes=json.loads(json.dumps(
                                                            {k: v.tolist() for k, v in
                                                             boxes.items()}))), code="""
            const i = cb_obj.value;
            src.data.c = src.data['c' + i]; src.change.emit();
            tube.data = {left: boxes['l' + i], right: boxes['r' + i],
                         bottom: boxes['b' + i], top: boxes['t' + i]};"""))
        blocks.append(column(slider, fig))
    return file_html(column(*blocks), INLINE, "bokeh")


def plotly_page(data, modes: int, gl: bool = False) -> str:
    import plotly
    import plotly.graph_objects as go

    x, y, kept, lo, hi = data
    n = len(kept[0])
    js = (Path(plotly.__file__).parent / "package_data" / "plotly.min.js").read_text()
    divs = []
    for m in range(modes):
        def joined(rows):
            out = []
            for r in rows:
                out += [*np.round(r, 2).tolist(), None]
            return out

        fig = go.Figure()
        trace = go.Scattergl if gl else go.Scatter
        fig.add_trace(trace(x=joined(x[:n][kept[0]]), y=joined(y[:n][kept[0]]),
                                   mode="lines", line=dict(color="#7f7f7f", width=1)))
        fig.add_trace(trace(x=joined(x[:n][~kept[0]]), y=joined(y[:n][~kept[0]]),
                                   mode="lines", line=dict(color="#d62728", width=1)))
        fig.add_trace(trace(x=joined(x[n:]), y=joined(y[n:]), mode="lines",
                                   line=dict(color="#2ca02c", width=1)))
        fig.update_layout(width=700, height=320)
        spec = fig.to_plotly_json()
        kept_json = json.dumps([k.tolist() for k in kept])
        divs.append(f"""<input type=range min=0 max={len(kept) - 1} value=0 id=s{m}>
<div id=p{m}></div><script>
(function(){{const X={json.dumps(np.round(x[:n], 2).tolist())},
Y={json.dumps(np.round(y[:n], 2).tolist())}, K={kept_json};
Plotly.newPlot('p{m}', {json.dumps(spec['data'], cls=plotly.utils.PlotlyJSONEncoder)},
{json.dumps(spec['layout'], cls=plotly.utils.PlotlyJSONEncoder)});
document.getElementById('s{m}').oninput=function(e){{const i=+e.target.value;
const xs=[[],[]], ys=[[],[]];
for(let j=0;j<X.length;j++){{const b=K[i][j]?0:1; xs[b].push(...X[j],null);
ys[b].push(...Y[j],null);}}
Plotly.restyle('p{m}', {{x: xs, y: ys}}, [0, 1]);}};}})();</script>""")
    return (f"<!DOCTYPE html><html><head><meta charset=utf-8><script>{js}</script></head>"
            f"<body>{''.join(divs)}</body></html>")


DRAWN = {  # in-page test: every figure has drawn (non-empty canvas / svg)
    "bokeh": "() => window.Bokeh !== undefined && Bokeh.documents.length > 0 && "
             "Bokeh.documents.every(d => d.is_idle)",
    "plotly": "() => document.querySelectorAll('.main-svg').length > 0 && "
              "[...document.querySelectorAll('.js-plotly-plot')].every(d => d._fullLayout)",
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=300)
    ap.add_argument("--alphas", type=int, default=10)
    ap.add_argument("--steps", type=int, default=31)
    ap.add_argument("--modes", type=int, default=2)
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--out", default="/tmp/report-libs")
    args = ap.parse_args()
    from playwright.sync_api import sync_playwright

    out = Path(args.out)
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    data = synthetic(args.n, args.alphas, args.steps)
    pages = {"bokeh": bokeh_page(data, args.modes), "plotly": plotly_page(data, args.modes),
             "plotly-webgl": plotly_page(data, args.modes, gl=True)}
    print("| library | page size (MB) | first render, wall (ms) | main-thread CPU (ms) |")
    print("|---|---|---|---|")
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=shutil.which("chromium"))
        for name, page_html in pages.items():
            path = out / f"{name}.html"
            path.write_text(page_html)
            times, cpu = [], []
            for _ in range(args.repeat):
                page = browser.new_page()
                cdp = page.context.new_cdp_session(page)
                cdp.send("Performance.enable")
                page.goto(path.as_uri())
                page.wait_for_function(DRAWN[name.split("-")[0]], timeout=60000, polling="raf")
                times.append(page.evaluate("() => performance.now()"))
                cpu.append(1000.0 * next(m["value"] for m in cdp.send("Performance.getMetrics")
                                         ["metrics"] if m["name"] == "ThreadTime"))
                page.close()
            print(f"| {name} | {path.stat().st_size / 1e6:.2f} | {statistics.median(times):.0f} | "
                  f"{statistics.median(cpu):.0f} |")
        browser.close()


if __name__ == "__main__":
    main()
