"""The run report: the paper's table and figures for whatever a run directory holds.

`build_report(run_dir, out_dir)` reads a run directory (docs/architecture.md), writes
`index.html` (self-contained: figures embedded as data URIs), `report.md` (linking the PNGs) and
`figures/*.png|svg`, and returns the path of `index.html`. The trade-off, coverage and tube
figures are interactive in the page (bokeh, its JavaScript inlined: the page works offline and
from a file); their PNG and SVG stay beside it for papers (`[report] svg = false`: PNG only, a
third less drawing). Sets and metrics are required; every other section is skipped, with a note,
when its input is missing. The report folder is built beside the target and swapped in at the
end (`pipelines.outputs`), so a rerun replaces the report's own files as one, keeps any other
file, and a failure leaves the previous report.
"""

from __future__ import annotations

import base64
import html
import logging
from dataclasses import dataclass, field
from pathlib import Path

from pipelines import __version__, config, contracts, outputs
from pipelines.evaluate import beats_baseline
from pipelines.report import figures, interactive, tables, tubeview, world
from pipelines.report import scene as test_scene
from pipelines.report._inputs import RunInputs, choices_label, load_compare, load_run

log = logging.getLogger("ers")

__all__ = ["build_report"]


@dataclass
class _Section:
    title: str
    text: list[str] = field(default_factory=list)
    tables: list[tables.Table] = field(default_factory=list)
    side: list[list[tables.Table]] = field(default_factory=list)  # tables shown side by side
    figures: list[str] = field(default_factory=list)  # figure names (without extension)
    interactive: dict[str, str] = field(default_factory=dict)  # figure name -> its live version


def build_report(run_dir: str | Path, out_dir: str | Path, *, force: bool = False,
                 compare: str | Path | None = None, accept_mismatch: bool = False,
                 settings: dict | None = None) -> Path:
    """Write the report of `run_dir` into `out_dir` (our files replaced as one, `outputs`);
    return `index.html`. `force` writes beside foreign files, `accept_mismatch` reports stage
    folders that do not come from one chain of stages. `compare`, a second evaluate output
    (e.g. of the paper's none/pooled sets), puts its table of each mode beside the run's.
    `settings` is a loaded config (`config.load_config`) whose `[report]` section applies;
    the bundled defaults without it."""
    settings = config.defaults() if settings is None else settings
    conf = settings.get("report", {})
    tube_alphas = [float(a) for a in conf.get("tube_alphas", [1.0, 0.8, 0.5, 0.2])]
    max_traj = int(conf.get("max_trajectories", 300))
    static_traj = int(conf.get("static_trajectories", 100))
    start_alpha = float(conf.get("start_alpha", 0.8))
    svg = bool(conf.get("svg", True))
    out = Path(out_dir)
    with outputs.claim(out, "report", force=force) as target:
        run = load_run(run_dir, accept_mismatch=accept_mismatch)
        # the exits drawn must be the ones the metrics counted: their tolerance, when recorded
        tolerance = run.tolerance if run.tolerance is not None else float(
            settings.get("evaluate", {}).get("tolerance", 1e-6))
        if compare is not None:
            run.compare = load_compare(compare)
        with target.update() as staging:
            _write(run, staging, tube_alphas, (max_traj, static_traj), start_alpha, tolerance,
                   svg)
    return out / "index.html"


def _write(run: RunInputs, staging: Path, tube_alphas, max_traj, start_alpha: float,
           tolerance: float, svg: bool) -> None:
    rendered: dict[str, tuple[bytes, bytes | None]] = {}
    live: dict[str, object] = {}
    sections = _sections(run, rendered, live, tube_alphas, max_traj, start_alpha, tolerance,
                         svg)
    embedded = interactive.embed(live)
    for name, (png, svg_bytes) in rendered.items():
        contracts.write_bytes_atomic(png, staging / "figures" / f"{name}.png")
        if svg_bytes is not None:
            contracts.write_bytes_atomic(svg_bytes, staging / "figures" / f"{name}.svg")
    title = f"ers report: {run.run_dir.resolve().name}"
    contracts.write_bytes_atomic(_html(title, sections, rendered, embedded).encode(),
                                 staging / "index.html")
    contracts.write_bytes_atomic(_markdown(title, sections).encode(), staging / "report.md")


# ---------------------------------------------------------------------------------------------
# content


def _sections(run: RunInputs, rendered: dict[str, tuple[bytes, bytes | None]],
              live: dict[str, object], tube_alphas, max_traj, start_alpha: float,
              tolerance: float, svg: bool) -> list[_Section]:
    def add(sec: _Section, name: str, fig, model=None) -> None:
        if fig is None:
            return
        rendered[name] = figures.render(fig, svg=svg)
        sec.figures.append(name)
        if model is not None:
            live[name] = model
            sec.interactive[name] = name

    metrics, sets = run.metrics, run.sets
    modes = sorted(set(metrics["mode"].unique().to_list()) | set(sets["mode"].unique()
                                                                 .to_list()))
    out: list[_Section] = []

    head = _Section("Headline")
    verdict = beats_baseline(metrics)
    if run.calibrated_metrics is not None:
        for mode, rows in beats_baseline(run.calibrated_metrics).items():
            verdict.setdefault(mode, {}).update(rows)
    table = tables.verdicts(verdict, modes)
    if table.rows:
        head.tables.append(table)
    else:
        head.text.append("No alpha below 1 was evaluated, so there is nothing to compare with "
                         "the uniform baseline.")
    head.text.append("Accuracy = share of held-out windows that stay inside their tube at every "
                     "step; precision = 1 − size(ERS) / size(R(v₀)), R(v₀) the constant-speed "
                     "reachable tube; cumulative error = summed distance outside the tube (m). "
                     "Definitions: docs/metrics.md.")
    out.append(head)

    data = _Section("Dataset")
    if run.windows is not None or run.frames_summary is not None:
        data.tables.append(tables.dataset(run.windows, run.frames_summary))
        add(data, "dataset", figures.dataset(run.windows))
    _note_missing(data, run, ("frames", "windows"))
    out.append(data)

    res = _Section("Results per mode")
    res.text.append("Rows per alpha, as in the paper's table. `predicted` rows use the set of "
                    "the mode the intent classifier predicts at the window start, grouped by the "
                    "labelled mode; `predicted_set` rows the hull of the sets of every mode in "
                    "its conformal mode set (docs/metrics.md).")
    ours = choices_label(metrics, run.conditioning)
    modes_evaluated = sorted(metrics["mode"].unique().to_list())
    if run.compare is not None:
        label, other = run.compare
        res.text.append(f"The paper's columns (labelled mode) for this run's sets ({ours}) "
                        f"beside the compared evaluation's ({label}); this run's full tables "
                        "follow.")
        for mode in sorted(set(modes_evaluated) | set(other["mode"].to_list())):
            res.side.append([tables.paper(m, mode, lab) for m, lab in
                             ((metrics, ours), (other, label))])
    for mode in modes_evaluated:
        res.tables.append(tables.results(metrics, mode, ours))
    out.append(res)

    trade = _Section("Accuracy / precision trade-off")
    trade.text.append("The ERS curve should lie above the dashed uniform-rejection baseline: at "
                      "equal precision, more held-out windows inside.")
    add(trade, "tradeoff", figures.tradeoff(metrics, run.baseline_curve),
        interactive.tradeoff(metrics, run.baseline_curve))
    out.append(trade)

    leave = _Section("Where predictions fail")
    leave.text.append("Cumulative share of held-out windows that have left their tube by each "
                      "time; at alpha = 1 the curve ends at 1 − accuracy.")
    add(leave, "exits", figures.exits(run.window_metrics, sets, tube_alphas))
    _note_missing(leave, run, ("per-window metrics",))
    out.append(leave)

    if run.calibrated_metrics is not None:
        cov = _Section("Promises on new trajectories")
        cov.text.append("alpha is a share of the training trajectories; on new ones a plain set "
                        "may hold fewer. Conformal sets are fitted on part of the training "
                        "drivers and grown on the others until they promise alpha "
                        "(docs/calibration.md). Points on or above the diagonal keep the "
                        "promise; the gap in precision is its price.")
        for mode in sorted(run.calibrated_metrics["mode"].unique().to_list()):
            cov.tables.append(tables.coverage(metrics, run.calibrated_metrics, sets,
                                              run.calibrated_sets, mode))
        kept = [r[t.header.index("promise kept")] for t in cov.tables for r in t.rows]
        if "no" in kept:
            cov.text.append(
                f"{kept.count('no')} promise(s) are broken beyond sampling noise (`no`): the "
                "test drivers differ from the few calibration drivers more than windows of "
                "one population would. The window-unit promise is about windows like the "
                "calibration drivers'; `[fit] calibration_unit = \"driver\"` makes it one about "
                "new drivers, which needs many calibration drivers (K of them promise at most "
                "K/(K+1)).")
        add(cov, "coverage", figures.coverage(metrics, run.calibrated_metrics),
            interactive.coverage(metrics, run.calibrated_metrics))
        out.append(cov)

    area = _Section("Area reduction by rejection ratio")
    area.text.append("The paper's typical-set reading: a steep start means a few outlying "
                     "trajectories inflate the set; where the curve turns linear, rejection only "
                     "trims the boundary of typical behaviour.")
    add(area, "area_reduction", figures.area_reduction(sets))
    out.append(area)

    tube = _Section("Tubes over the trajectories")
    cond = run.conditioning
    scene = ("Each tube is drawn in the coordinates it holds: x less v0 t and less the "
             "displacement the scene at the window start predicts (the ego's acceleration, "
             "and its lead vehicle's presence, gap and closing speed), and y"
             + (" less the lateral displacement its start offset from the lane centre "
                "predicts" if cond.moves_y else "")
             + " (a window's predicted set is its own v0 t and nominal plus the tube). ")
    where = ("Each tube is drawn in the coordinates it holds: x - v0 t, the displacement from the "
             "constant-speed path of the window start (a window's predicted set is its own "
             "v0 t plus the tube), and y. " if cond.condition == "speed" else
             scene if cond.condition == "scene" else "")
    if cond.directions != "pooled":
        where += ("Lane changes to the left and to the right have a tube each"
                  + (" (one tube fitted on both, right changes reflected onto the left)"
                     if cond.directions == "mirror" else "") + ". ")
    tube.text.append(f"Sets fitted with condition `{cond.condition}`, directions "
                     f"`{cond.directions}`. " + where +
                     "Move alpha to watch the tube shrink: training trajectories it keeps are "
                     "grey, those it rejects red; held-out trajectories that stay inside green, "
                     "those that leave purple, with their first exit marked x. The static "
                     "figures (PNG/SVG) show a few alphas. Drawn samples always hold the "
                     "training windows that define the tube edges.")
    max_traj, static_traj = max_traj
    views = tubeview.views(sets, cond, run.windows, run.membership, run.window_metrics,
                           max_traj, tolerance)
    for view in views:
        add(tube, f"tubes_{view.mode}", figures.tubes(view, tube_alphas, static_traj),
            interactive.tubes(view, start_alpha))
    _note_missing(tube, run, ("windows", "membership"))
    out.append(tube)

    if run.windows is not None and run.frames_files:
        onmap = _Section("Predicted sets on the map")
        shown = world.cases(views, run.windows, run.frames_files, cond, start_alpha)
        onmap.text.append("A few held-out vehicles: the set predicted at the window start (its "
                          "labelled mode's tube at the alpha nearest "
                          f"{start_alpha:g}, placed in the window's frame"
                          + {"speed": " with its own v0 t",
                             "scene": " with its own v0 t and scene nominal"}.get(
                                 cond.condition, "")
                          + ") drawn in world coordinates over the path the vehicle drove.")
        add(onmap, "world", figures.world(shown))
        out.append(onmap)

    out.append(_scene_section(run, add, start_alpha))

    sol = _Section("Solver")
    sol.tables.append(tables.solver(sets))
    add(sol, "solver", figures.solver(sets))
    worst = sets.sort("gap", descending=True).row(0, named=True)
    sol.text.append(f"{(sets['status'] == 'optimal').sum()} of {sets.height} sets proven optimal; "
                    f"largest certified gap {worst['gap']:.2e} ({figures.mode_label(worst['mode'])}"
                    f", alpha {worst['alpha']:g}).")
    out.append(sol)

    intent = _Section("Intent classifier")
    if run.intent_metrics is not None and run.intent_metrics.height:
        intent.tables.append(tables.intent(run.intent_metrics))
        add(intent, "intent_confusion", figures.confusion(run.intent_metrics))
        add(intent, "intent_lead_time", figures.lead_time(run.intent_metrics,
                                                          _lead_times(run.intent_summary)))
    _note_missing(intent, run, ("intent",))
    out.append(intent)

    settings = _Section("Provenance")
    meta = contracts.read_parquet_metadata(run.run_dir / "metrics" / "metrics.parquet")
    settings.text.append(f"Run folder: {run.run_dir}. ers {__version__}.")
    if meta:
        settings.text.append("Evaluation settings: " + ", ".join(
            f"{k} = {v}" for k, v in sorted(meta.items()) if k.startswith("ers.")) + ".")
    out.append(settings)
    return out


def _scene_section(run: RunInputs, add, start_alpha: float) -> _Section:
    """One test scene over time with the sets `ers predict` gives its vehicles."""
    sec = _Section("One test scene")
    sc, why = test_scene.build(run.run_dir, run.windows, run.frames_files, start_alpha)
    if sc is None:
        sec.text.append(f"Skipped the test scene: {why}.")
        return sec
    who = "; ".join(f"{a}: {figures.mode_label(m)} (score {s:.2f})"
                    for a, m, s in zip(sc.agents, sc.modes, sc.scores))
    sec.text.append(
        f"Log {sc.log_id} at t = {sc.t:g} s, the start of test window {sc.window_id} (the test "
        f"window start with the most other vehicles within {test_scene.RADIUS:g} m), drawn at "
        + ", ".join(f"t + {o:.1f} s" for o in sc.offsets) + ". Its vehicle and the nearest "
        "others are predicted at t as `ers predict` does (pipelines.predict: the mode the "
        f"intent classifier gives at t, that mode's set at alpha {sc.alpha:g}, the fitted "
        f"alpha nearest {start_alpha:g}); each panel fills the boxes of the steps up to its "
        "time and outlines the rest, over the path each drove (solid up to the panel's time). "
        f"Modes: {who}. Grey: the other vehicles.")
    add(sec, "scene", figures.scene(sc))
    return sec


def _note_missing(sec: _Section, run: RunInputs, keys) -> None:
    for k in keys:
        if k in run.missing:
            sec.text.append(f"Skipped {k}: {run.missing[k]} in the run folder.")
    if not sec.tables and not sec.figures and not sec.text:
        sec.text.append("Nothing to show.")


def _lead_times(summary: dict | None) -> list[float] | None:
    """A per-lane-change list of lead times, if the intent stage recorded one anywhere."""
    if not isinstance(summary, dict):
        return None
    stack = [summary]
    while stack:
        node = stack.pop()
        if isinstance(node, dict):
            for k, v in node.items():
                if "lead_times" in str(k) and isinstance(v, list) and v and \
                        all(isinstance(x, (int, float)) or x is None for x in v):
                    return v
                stack.append(v)
    return None


# ---------------------------------------------------------------------------------------------
# rendering

_CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Helvetica,Arial,sans-serif;max-width:1200px;
margin:2em auto;padding:0 1em;color:#222;line-height:1.45}
h1{font-size:1.6em}h2{font-size:1.25em;border-bottom:1px solid #ddd;padding-bottom:.2em;
margin-top:2em}table{border-collapse:collapse;margin:1em 0;font-size:.85em}
th,td{border:1px solid #ccc;padding:.25em .6em;text-align:right}th{background:#f3f3f3}
caption{caption-side:top;text-align:left;font-style:italic;padding:.3em 0}
figure{margin:1em 0}img{max-width:100%;height:auto}figcaption{font-size:.8em;color:#555}
code{background:#f3f3f3;padding:0 .2em;border-radius:3px}
.side{display:flex;flex-wrap:wrap;gap:1.5em;align-items:flex-start}.side table{margin:.5em 0}
"""


_text = tables.inline


def _html(title: str, sections: list[_Section], rendered: dict[str, tuple[bytes, bytes | None]],
          embedded: interactive.Embedded | None) -> str:
    head = "" if embedded is None else embedded.resources
    parts = [(f"<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'>"
              f"<title>{html.escape(title)}</title><style>{_CSS}</style>{head}</head><body>"),
             f"<h1>{html.escape(title)}</h1>"]
    for sec in sections:
        parts.append(f"<h2>{html.escape(sec.title)}</h2>")
        parts += [f"<p>{_text(t)}</p>" for t in sec.text]
        parts += ["<div class='side'>" + "".join(t.html() for t in group) + "</div>"
                  for group in sec.side]
        parts += [t.html() for t in sec.tables]
        for name in sec.figures:
            links = f"<a href='figures/{name}.png'>PNG</a>" + (
                f" · <a href='figures/{name}.svg'>SVG</a>" if rendered[name][1] is not None
                else "")
            live = sec.interactive.get(name)
            if embedded is not None and live in embedded.divs:
                parts.append(f"<figure class='ers-live' data-figure='{html.escape(name)}'>"
                             f"{embedded.divs[live]}<figcaption>interactive; static version for "
                             f"papers: {links}</figcaption></figure>")
                continue
            data = base64.b64encode(rendered[name][0]).decode()
            parts.append(f"<figure><img alt='{html.escape(name)}' "
                         f"src='data:image/png;base64,{data}'><figcaption>{links}"
                         f"</figcaption></figure>")
    if embedded is not None:
        parts.append(embedded.script)
    parts.append("</body></html>\n")
    return "\n".join(parts)


def _markdown(title: str, sections: list[_Section]) -> str:
    lines = [f"# {title}", ""]
    for sec in sections:
        lines += [f"## {sec.title}", ""]
        for t in sec.text:
            lines += [t, ""]
        for t in [t for group in sec.side for t in group] + sec.tables:
            lines += [t.markdown(), ""]
        for name in sec.figures:
            lines += [f"![{name}](figures/{name}.png)", ""]
    return "\n".join(lines)
