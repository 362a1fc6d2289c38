"""The report's interactive figures: bokeh models embedded in index.html with inlined BokehJS.

Bokeh was chosen over plotly by page size and first render (docs/benchmarks-report.md): its
JavaScript inlines in about 2 MB against plotly's 4.8 MB, and the heaviest figure (two tube
panels per mode with hundreds of trajectories) draws with about a third of plotly's CPU in
headless Chromium. Every trajectory is sent once; the alpha slider only regroups lines by
colour, moves the tube and refills the explorer's table, in a few lines of CustomJS.

Each builder returns a `Live` (a bokeh layout and the callbacks that draw its first state), or
None when its inputs are absent; `embed` turns them into one script, the divs to place in the
page and the inlined library. Large tables are down-sampled with a seeded draw and the figure
says how many of how many it draws.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field

import numpy as np
import polars as pl
from bokeh.document import Document
from bokeh.embed import components
from bokeh.layouts import column, row
from bokeh.models import (ColumnDataSource, CustomJS, DataTable, Div, HoverTool, Legend,
                          LegendItem, Line, NumberFormatter, Quad, Scatter, Slider, TableColumn,
                          VArea)
from bokeh.plotting import figure
from bokeh.resources import Resources

from pipelines.report.figures import (BASELINE, EXIT, KEPT, ORACLE, PREDICTED, REJECTED,
                                      SOURCES, TEST_INSIDE, TEST_LEFT, TUBE, mode_label)
from pipelines.report.tubeview import TubeView

PICKED = "#ff7f0e"
_PANEL = {"width": 460, "height": 330}


@dataclass
class Live:
    """A figure for the page and the callbacks that draw its first state once it has loaded."""

    model: object
    on_load: list = field(default_factory=list)


@dataclass
class Embedded:
    """What index.html needs: the library in <head>, one script, one div per figure."""

    resources: str
    script: str
    divs: dict[str, str]


def embed(figs: dict[str, Live | None]) -> Embedded | None:
    """One bokeh document for every figure, so the page loads BokehJS and renders once."""
    figs = {k: v for k, v in figs.items() if v is not None}
    if not figs:
        return None
    doc = Document()
    with doc.models.freeze():  # one walk over the models, not one per root
        for live in figs.values():
            doc.add_root(live.model)
            for cb in live.on_load:
                doc.js_on_event("document_ready", cb)
    script, divs = components({k: v.model for k, v in figs.items()})
    res = Resources(mode="inline", components=["bokeh", "bokeh-widgets", "bokeh-tables"])
    return Embedded(res.render_js(), script, divs)


def _round(values, digits: int = 3) -> list:
    """Floats rounded for the page (a few mm is below what a figure shows); NaN -> None."""
    out = []
    for v in values:
        if v is None or (isinstance(v, float) and math.isnan(v)):
            out.append(None)
        else:
            out.append(round(float(v), digits))
    return out


def _sample(df: pl.DataFrame, cap: int, seed: int) -> pl.DataFrame:
    if df.height <= cap:
        return df
    rng = np.random.default_rng(seed)
    return df[np.sort(rng.choice(df.height, cap, replace=False))]


def _line(f, source, x: str, y: str, **kw):
    """A line renderer with no selection/mute variants (the report selects nothing on it)."""
    return f.add_glyph(source, Line(x=x, y=y, **kw))


def _dots(f, source, x: str, y: str, colour: str, marker: str = "circle", size: float = 7,
          line_width: float = 1.0):
    return f.add_glyph(source, Scatter(x=x, y=y, marker=marker, size=size, fill_color=colour,
                                       line_color=colour, line_width=line_width))


def _legend_outside(fig, items: list[tuple[str, list]]) -> None:
    """A legend beside the plot, never over the data."""
    fig.toolbar.logo = None
    fig.add_layout(Legend(items=[LegendItem(label=k, renderers=r) for k, r in items if r],
                          label_text_font_size="8pt", spacing=0, padding=4), "below")


# ---------------------------------------------------------------------------------------------
# tubes with an alpha slider


def tubes(view: TubeView, start_alpha: float):
    """The tube of every fitted alpha of one scored mode over kept/rejected training and
    held-out trajectories, in the tube's coordinates (`tubeview`).

    A slider picks alpha; below the tube panels an explorer lists the drawn held-out windows
    that leave that tube (sortable, largest cumulative error first); the one picked is drawn
    thick over the tube panels, its first exit marked. The trajectories travel once, as flat
    float32 arrays; the page's script splits them by colour for the alpha shown (on load and
    on every slider move), so Python and the page never disagree on a colour.
    """
    mode, part = view.mode, view.part
    alphas = view.alphas
    dt, steps = view.dt, view.steps
    bounds = {k: [_round(v) for v in part[k].to_list()]
              for k in ("lower_x", "upper_x", "lower_y", "upper_y")}
    start = int(np.argmin(np.abs(np.asarray(alphas) - start_alpha)))
    train, test = view.train, view.test
    n_tr = 0 if train is None else train.height
    kept = view.kept if view.kept is not None else [[1] * n_tr for _ in alphas]
    first = view.first if view.first is not None else [[] for _ in alphas]
    cum = view.cum if view.cum is not None else [[] for _ in alphas]

    store = {"train": ColumnDataSource(_flat(train), name=f"train_{mode}"),
             "test": ColumnDataSource(_flat(test), name=f"test_{mode}")}
    empty = {"x": [], "y": [], "t": []}
    src = {k: ColumnDataSource(dict(empty), name=f"{k}_{mode}")
           for k in ("kept", "rejected", "inside", "left", "sel", "sel_exit")}
    src["exits"] = ColumnDataSource({**empty, "window": [], "cum": []}, name=f"exits_{mode}")
    # The first tube comes from here too, so every panel has data (and ranges) at first paint.
    tube_src = ColumnDataSource({"left": bounds["lower_x"][start],
                                 "right": bounds["upper_x"][start],
                                 "bottom": bounds["lower_y"][start],
                                 "top": bounds["upper_y"][start],
                                 "t": _round(np.arange(steps) * dt)}, name=f"tube_{mode}")
    colours = {"kept": KEPT, "rejected": REJECTED, "inside": TEST_INSIDE, "left": TEST_LEFT}

    def draw_tube(f, kind: str) -> object:
        if kind == "xy":
            return f.add_glyph(tube_src, Quad(left="left", right="right", bottom="bottom",
                                              top="top", fill_color=TUBE, fill_alpha=0.08,
                                              line_color=TUBE, line_alpha=0.35, line_width=0.5))
        return f.add_glyph(tube_src, VArea(x="t", y1="bottom", y2="top", fill_color=TUBE,
                                           fill_alpha=0.2))

    figs = []
    for kind in ("xy", "ty"):
        f = figure(title=("bird's-eye view" if kind == "xy" else "lateral offset over time"),
                   x_axis_label=(view.x_label if kind == "xy" else
                                 "time since window start (s)"),
                   y_axis_label=view.y_label, tools="pan,wheel_zoom,box_zoom,reset,save",
                   name=f"tubes_{mode}_{kind}", width=470, height=400)
        xs = "x" if kind == "xy" else "t"
        draw_tube(f, kind)
        for k, c in colours.items():
            _line(f, src[k], xs, "y", line_color=c,
                  line_width=0.9 if k in ("inside", "left") else 0.7,
                  line_alpha=0.75 if k in ("inside", "left") else 0.5)
        r_exit = _dots(f, src["exits"], xs, "y", marker="x", size=8, colour=EXIT,
                       line_width=1.5)
        _line(f, src["sel"], xs, "y", line_color=PICKED, line_width=3)
        _dots(f, src["sel_exit"], xs, "y", marker="x", size=14, colour=PICKED, line_width=3)
        f.add_tools(HoverTool(renderers=[r_exit], tooltips=[("window", "@window"),
                                                            ("first exit (s)", "@t{0.0}"),
                                                            ("cum. error (m)", "@cum{0.00}")]))
        f.toolbar.logo = None
        figs.append(f)
    figs[1].y_range = figs[0].y_range

    drawn = view.drawn() + (" " + view.note if view.note else "")

    data = {"alphas": alphas, "kept": kept, "first": first, "cum": [_round(c, 2) for c in cum],
            "bounds": bounds, "n_kept": part["n_kept"].to_list(),
            "n_train": part["n_train"].to_list(), "dt": dt, "steps": steps,
            "ids": [] if test is None else test["window_id"].to_list(),
            "drivers": [] if test is None else test["driver_id"].fill_null("").to_list(),
            "logs": [] if test is None else test["log_id"].to_list(),
            "t0": [] if test is None else _round(test["t0"].to_list(), 1), "drawn": drawn}
    info = Div(text="", name=f"tube_info_{mode}", styles={"font-size": "0.85em"}, width=940)
    slider = Slider(start=0, end=max(1, len(alphas) - 1), value=start, step=1,
                    title=f"{mode_label(mode)}: alpha from {alphas[0]:g} (left) to "
                          f"{alphas[-1]:g} (right)",
                    name=f"alpha_{mode}", width=470, disabled=len(alphas) < 2, show_value=False,
                    tags=[json.dumps(data)])
    rows = ColumnDataSource({k: [] for k in ("window", "driver", "log", "t0", "exit_t", "cum",
                                             "idx")}, name=f"explorer_rows_{mode}")
    columns = [TableColumn(field="window", title="window", width=190),
               TableColumn(field="driver", title="driver", width=70),
               TableColumn(field="t0", title="start in log (s)", width=80,
                           formatter=NumberFormatter(format="0.0")),
               TableColumn(field="exit_t", title="first exit (s)", width=70,
                           formatter=NumberFormatter(format="0.0")),
               TableColumn(field="cum", title="cum. error (m)", width=80,
                           formatter=NumberFormatter(format="0.00"))]
    table = DataTable(source=rows, columns=columns, width=500, height=300, sortable=True,
                      reorderable=False, index_position=None, name=f"explorer_table_{mode}")
    ex_info = Div(text="", name=f"explorer_info_{mode}", styles={"font-size": "0.85em"},
                  width=420)

    args = dict(tube=tube_src, train=store["train"], test=store["test"], rows=rows,
                info=info, ex_info=ex_info, slider=slider,
                **{k: v for k, v in src.items()})
    update = CustomJS(args=args, code=_SLIDER_JS)
    slider.js_on_change("value", update)
    rows.selected.js_on_change("indices", CustomJS(args=args, code=_PICK_JS))
    key = Div(text=_key([("training, kept", KEPT, "line"), ("training, rejected", REJECTED, "line"),
                         ("held-out, inside", TEST_INSIDE, "line"),
                         ("held-out, leaves the tube", TEST_LEFT, "line"),
                         ("first exit", EXIT, "x"), ("tube", TUBE, "box"), ("picked in the table", PICKED, "line")]),
              width=940)
    layout = column(slider, info, key, row(*figs), row(table, ex_info), name=f"tubes_{mode}")
    return Live(layout, [update])


def _key(items: list[tuple[str, str, str]]) -> str:
    """A legend in HTML above the panels: bokeh's own draws no sample for a line with no data
    (at alpha 1 nothing is rejected), and one Div is cheaper than a legend per panel."""
    marks = {"line": "<span style='display:inline-block;width:18px;height:0;border-top:2px solid "
                     "{c};vertical-align:middle'></span>",
             "x": "<b style='color:{c}'>&#x2715;</b>",
             "box": "<span style='display:inline-block;width:14px;height:10px;background:{c};"
                    "opacity:.35;vertical-align:middle'></span>"}
    return "<span style='font-size:0.8em'>" + " &nbsp; ".join(
        marks[kind].format(c=colour) + " " + label for label, colour, kind in items) + "</span>"


def _flat(df: pl.DataFrame | None) -> dict[str, np.ndarray]:
    """Every trajectory's x and y end to end (float32): one binary array each on the page."""
    if df is None or df.height == 0:
        return {"x": np.zeros(0, np.float32), "y": np.zeros(0, np.float32)}
    return {k: np.array(df[k].to_list(), dtype=np.float32).ravel() for k in ("x", "y")}


_HEAD_JS = """
const HEAD = '<b>Held-out windows that leave the tube</b> at this alpha, in the table at the ' +
  'left: click a row to draw that window (orange) over the tube above; click a column header ' +
  'to sort.<br><br>';
"""

_SLIDER_JS = _HEAD_JS + """
const cache = (window.ersData = window.ersData || {});
const D = cache[slider.id] = cache[slider.id] || JSON.parse(slider.tags[0]);
const i = slider.value, T = D.steps, b = D.bounds;
const tt = Array.from({length: T}, (_, k) => k * D.dt);
tube.data = {left: b.lower_x[i], right: b.upper_x[i], bottom: b.lower_y[i], top: b.upper_y[i],
             t: tt};
function split(store, flags) {  // lines end to end, NaN between them; flag true -> first group
  const X = store.data.x, Y = store.data.y, out = [];
  for (const g of [0, 1]) out.push({x: [], y: [], t: []});
  flags.forEach((f, j) => {
    const o = out[f ? 0 : 1];
    for (let k = 0; k < T; k++) { o.x.push(X[j * T + k]); o.y.push(Y[j * T + k]); o.t.push(tt[k]); }
    o.x.push(NaN); o.y.push(NaN); o.t.push(NaN);
  });
  return out;
}
const K = split(train, D.kept[i]);
kept.data = K[0]; rejected.data = K[1];
const F = D.first[i], I = split(test, F.map(f => f < 0));
inside.data = I[0]; left.data = I[1];
const X = test.data.x, Y = test.data.y;
const ex = {x: [], y: [], t: [], window: [], cum: []};
const r = {window: [], driver: [], log: [], t0: [], exit_t: [], cum: [], idx: []};
F.forEach((f, j) => {
  if (f < 0) return;
  ex.x.push(X[j * T + f]); ex.y.push(Y[j * T + f]); ex.t.push(tt[f]);
  ex.window.push(D.ids[j]); ex.cum.push(D.cum[i][j]);
  r.window.push(D.ids[j]); r.driver.push(D.drivers[j]); r.log.push(D.logs[j]);
  r.t0.push(D.t0[j]); r.exit_t.push(tt[f]); r.cum.push(D.cum[i][j]); r.idx.push(j);
});
exits.data = ex;
const order = r.idx.map((_, k) => k).sort((p, q) => r.cum[q] - r.cum[p]);
const sorted = {};
for (const k in r) sorted[k] = order.map(o => r[k][o]);
rows.data = sorted;
const n = ex.x.length;
info.text = `alpha = ${D.alphas[i]}: the set keeps ${D.n_kept[i]} of ${D.n_train[i]} training ` +
            `windows; ${n} of ${F.length} drawn held-out windows leave it. ${D.drawn}`;
if (n) {
  rows.selected.indices = [];
  rows.selected.indices = [0];
} else {
  rows.selected.indices = [];
  sel.data = {x: [], y: [], t: []}; sel_exit.data = {x: [], y: [], t: []};
  ex_info.text = HEAD + 'No drawn held-out window leaves this tube.';
}
"""

_PICK_JS = _HEAD_JS + """
const cache = (window.ersData = window.ersData || {});
const D = cache[slider.id] = cache[slider.id] || JSON.parse(slider.tags[0]);
const i = slider.value, T = D.steps, k = rows.selected.indices[0];
if (k === undefined || rows.data.idx[k] === undefined) return;
const j = rows.data.idx[k], f = D.first[i][j];
const tt = Array.from({length: T}, (_, s) => s * D.dt);
const X = Array.from(test.data.x.slice(j * T, (j + 1) * T));
const Y = Array.from(test.data.y.slice(j * T, (j + 1) * T));
sel.data = {x: X, y: Y, t: tt};
sel_exit.data = {x: [X[f]], y: [Y[f]], t: [tt[f]]};
ex_info.text = HEAD + `<b>${D.ids[j]}</b> (driver ${D.drivers[j]}, log ${D.logs[j]}): leaves at ` +
               `${tt[f].toFixed(1)} s, cumulative error ${D.cum[i][j].toFixed(2)} m`;
"""


# ---------------------------------------------------------------------------------------------
# hover figures


_HOVER = [("", "@label"), ("alpha", "@alpha{0.00}"), ("accuracy", "@accuracy{0.000}"),
          ("precision", "@precision{0.000}"), ("n test", "@n")]


def _points(df: pl.DataFrame, label: str, acc: str = "accuracy", prec: str = "precision"
            ) -> ColumnDataSource:
    return ColumnDataSource({"alpha": df["alpha"].to_list(),
                             "accuracy": _round(df[acc].to_list()),
                             "precision": _round(df[prec].to_list()),
                             "n": df["n_test"].to_list(), "label": [label] * df.height})


def tradeoff(metrics: pl.DataFrame, curve: pl.DataFrame | None = None):
    """Accuracy against precision per mode, ERS and uniform baseline, hover for the numbers."""
    modes = sorted(metrics["mode"].unique().to_list())
    if not modes:
        return None
    panels = []
    for mode in modes:
        part = metrics.filter(pl.col("mode") == mode).sort("alpha", descending=True)
        f = figure(title=mode_label(mode), x_axis_label="precision 1 − size(ERS) / size(R(v₀))",
                   y_axis_label="accuracy (share of test windows inside)", y_range=(-0.02, 1.02),
                   tools="pan,wheel_zoom,box_zoom,reset,save", name=f"tradeoff_{mode}",
                   **_PANEL)
        items, hover = [], []
        for source, colour, label in SOURCES:
            sub = part.filter(pl.col("mode_source") == source).drop_nulls("precision")
            if sub.height == 0:
                continue
            src = _points(sub, label)
            ln = _line(f, src, "precision", "accuracy", line_color=colour, line_width=2)
            pt = _dots(f, src, "precision", "accuracy", colour=colour, size=7)
            items.append((label, [ln, pt]))
            hover.append(pt)
        base = part.filter(pl.col("mode_source") == "oracle").drop_nulls("baseline_accuracy")
        dense = None if curve is None else curve.filter(
            (pl.col("mode") == mode) & (pl.col("mode_source") == "oracle")).sort("alpha")
        if dense is not None and dense.height:
            dsrc = ColumnDataSource({"precision": _round(dense["precision"].to_list()),
                                     "accuracy": _round(dense["accuracy"].to_list()),
                                     "alpha": dense["alpha"].to_list(),
                                     "n": [base["n_test"][0] if base.height else None]
                                     * dense.height,
                                     "label": ["uniform rejection"] * dense.height})
            dl = _line(f, dsrc, "precision", "accuracy", line_color=BASELINE,
                       line_dash="dashed", line_width=1.5)
            items.append(("uniform random rejection, every subset size", [dl]))
        if base.height:
            bsrc = _points(base, "uniform rejection (mean of draws)", "baseline_accuracy",
                           "baseline_precision")
            bp = _dots(f, bsrc, "precision", "accuracy", colour=BASELINE, marker="square",
                       size=6)
            items.append(("uniform random rejection at the set alphas (mean)", [bp]))
            hover.append(bp)
        f.add_tools(HoverTool(renderers=hover, tooltips=_HOVER))
        _legend_outside(f, items)
        panels.append(f)
    return Live(row(*panels, name="tradeoff"))


def coverage(plain: pl.DataFrame, calibrated: pl.DataFrame):
    """Held-out accuracy against alpha for plain and conformal sets, hover for the numbers."""
    modes = sorted(set(plain["mode"].to_list()) & set(calibrated["mode"].to_list()))
    if not modes:
        return None
    panels = []
    for mode in modes:
        f = figure(title=mode_label(mode), x_axis_label="alpha (promised share inside)",
                   y_axis_label="held-out accuracy (share inside)", x_range=(0, 1.02),
                   y_range=(0, 1.02), tools="pan,wheel_zoom,box_zoom,reset,save",
                   name=f"coverage_{mode}", **_PANEL)
        diag = _line(f, ColumnDataSource({"x": [0, 1], "y": [0, 1]}), "x", "y",
                     line_color=BASELINE, line_dash="dashed")
        items, hover = [("accuracy = alpha", [diag])], []
        for table, label, colour in ((plain, "plain ERS", ORACLE),
                                     (calibrated, "conformal ERS", PREDICTED)):
            part = table.filter((pl.col("mode") == mode) & (pl.col("mode_source") == "oracle")
                                ).sort("alpha")
            src = _points(part, label)
            ln = _line(f, src, "alpha", "accuracy", line_color=colour, line_width=2)
            pt = _dots(f, src, "alpha", "accuracy", colour=colour, size=7)
            items.append((label, [ln, pt]))
            hover.append(pt)
        f.add_tools(HoverTool(renderers=hover, tooltips=_HOVER))
        _legend_outside(f, items)
        panels.append(f)
    return Live(row(*panels, name="coverage"))
