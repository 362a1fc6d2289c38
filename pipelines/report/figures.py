"""The report's figures, each a matplotlib `Figure` built without pyplot.

Figures are made with the object API and the Agg canvas, so building a report never touches a
display, global pyplot state or an interactive backend (batch jobs, servers, threads). Each
function returns None when its inputs are absent, and the report says so instead.
"""

from __future__ import annotations

import io

import numpy as np
import polars as pl
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import LineCollection, PatchCollection, PolyCollection
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from matplotlib.patches import Patch, Rectangle
from matplotlib.ticker import FuncFormatter, NullFormatter


ORACLE = "#1f77b4"
PREDICTED = "#ff7f0e"
PREDICTED_SET = "#8c564b"
#: the rows of the trade-off figures: each mode source, its colour and its legend
SOURCES = (("oracle", ORACLE, "ERS, oracle mode"), ("predicted", PREDICTED, "ERS, predicted mode"),
           ("predicted_set", PREDICTED_SET, "ERS, predicted mode set (hull)"))
BASELINE = "#555555"
KEPT = "#7f7f7f"
REJECTED = "#d62728"
TUBE = "#1f77b4"
TEST_INSIDE = "#2ca02c"
TEST_LEFT = "#9467bd"
EXIT = "#000000"
STATUS_COLOURS = {"optimal": "#2ca02c", "work_limit": "#9467bd", "time_limit": "#ff7f0e",
                  "heuristic": "#7f7f7f"}
MODE_LABELS = {"lane_keep": "lane keeping", "lane_change": "lane changing",
               "lane_change_left": "lane changing, left",
               "lane_change_right": "lane changing, right"}


def _figure(width: float, height: float, layout: str | None = "constrained") -> Figure:
    fig = Figure(figsize=(width, height), dpi=110, layout=layout)
    FigureCanvasAgg(fig)
    return fig


def _margins(fig: Figure, left: float, right: float, top: float, bottom: float,
             wspace: float, hspace: float) -> None:
    """A fixed layout, margins in inches, for figures whose text has a known size: the
    constrained layout costs a fifth of their drawing (docs/benchmarks-report.md)."""
    w, h = fig.get_size_inches()
    fig.subplots_adjust(left=left / w, right=1 - right / w, top=1 - top / h, bottom=bottom / h,
                        wspace=wspace, hspace=hspace)


def render(fig: Figure, svg: bool = True) -> tuple[bytes, bytes | None]:
    """PNG and SVG bytes of `fig` (no SVG with `svg` false: it is a third of the drawing),
    free of timestamps so reruns give identical files."""
    png = io.BytesIO()
    # zlib level 3: 40% less encoding CPU than the default 6 for 3% more bytes
    fig.savefig(png, format="png", metadata={"Software": None},
                pil_kwargs={"compress_level": 3})
    if not svg:
        return png.getvalue(), None
    fig.set_layout_engine("none")  # keep the laid-out positions; layout is most of the cost
    import matplotlib

    vector = io.BytesIO()
    with matplotlib.rc_context({"svg.hashsalt": "ers-report"}):
        fig.savefig(vector, format="svg", metadata={"Date": None, "Creator": None})
    return png.getvalue(), vector.getvalue()


def mode_label(mode: str) -> str:
    return MODE_LABELS.get(mode, mode)


# ---------------------------------------------------------------------------------------------
# evaluation


def _share_panel(ax, mode: str, xlabel: str, ylabel: str, fontsize: int = 7) -> None:
    """Finish one mode's panel whose y axis is a share of windows (0 to 1); its legend goes
    below the axes, where it hides no point and no baseline."""
    ax.set(title=mode_label(mode), xlabel=xlabel, ylabel=ylabel, ylim=(-0.02, 1.02))
    ax.grid(alpha=0.3)
    labels = ax.get_legend_handles_labels()[1]
    ax.legend(fontsize=fontsize, loc="upper center", bbox_to_anchor=(0.5, -0.16),
              ncols=2 if len(labels) > 3 and max(map(len, labels)) < 24 else 1)


def tradeoff(metrics: pl.DataFrame, curve: pl.DataFrame | None = None) -> Figure | None:
    """Accuracy against precision per mode: ERS (oracle, predicted mode, predicted mode set)
    and the uniform baseline.

    With `curve` (the baseline on a dense alpha grid) the dashed line spans every subset size,
    which is what the ERS is compared with at equal precision; the set alphas keep their error
    bars.
    """
    modes = sorted(metrics["mode"].unique().to_list())
    if not modes:
        return None
    fig = _figure(5.0 * len(modes), 5.4, layout=None)
    axes = fig.subplots(1, len(modes), squeeze=False)[0]
    for ax, mode in zip(axes, modes):
        part = metrics.filter(pl.col("mode") == mode).sort("alpha", descending=True)
        for source, colour, label in SOURCES:
            sub = part.filter(pl.col("mode_source") == source)
            if sub.height == 0:
                continue
            ax.plot(sub["precision"], sub["accuracy"], "-o", color=colour, ms=4, label=label)
            if source == "oracle":
                for a, p, acc in sub.select("alpha", "precision", "accuracy").iter_rows():
                    if p is not None:
                        ax.annotate(f"{a:g}", (p, acc), textcoords="offset points",
                                    xytext=(4, 3), fontsize=7, color=colour)
        base = part.filter(pl.col("mode_source") == "oracle").drop_nulls("baseline_accuracy")
        if base.height:
            xerr = base["baseline_precision_std"] if "baseline_precision_std" in base.columns \
                else None
            yerr = base["baseline_accuracy_std"] if "baseline_accuracy_std" in base.columns \
                else None
            dense = None if curve is None else curve.filter(
                (pl.col("mode") == mode) & (pl.col("mode_source") == "oracle")).sort("alpha")
            if dense is not None and dense.height:
                ax.plot(dense["precision"], dense["accuracy"], "--", color=BASELINE, lw=1.2,
                        label="uniform random rejection, every subset size")
            ax.errorbar(base["baseline_precision"], base["baseline_accuracy"], xerr=xerr,
                        yerr=yerr, fmt="s" if dense is not None and dense.height else "--s",
                        color=BASELINE, ms=3, lw=1.2, capsize=2,
                        label="uniform random rejection at the set alphas (mean ± std)")
        _share_panel(ax, mode, "precision  1 − size(ERS) / size(R(v₀))",
                     "accuracy (share of test windows inside)")
    fig.suptitle("Accuracy / precision trade-off (labels: alpha)", fontsize=10)
    _margins(fig, left=0.65, right=0.2, top=0.55, bottom=1.55, wspace=0.25, hspace=0)
    return fig


def coverage(plain: pl.DataFrame, calibrated: pl.DataFrame) -> Figure | None:
    """Held-out accuracy against alpha, plain and calibrated sets, over the diagonal.

    A set that keeps its promise on new trajectories lies on or above `accuracy = alpha`.
    """
    src = "oracle"
    modes = sorted(set(plain["mode"].to_list()) & set(calibrated["mode"].to_list()))
    if not modes:
        return None
    fig = _figure(5.0 * len(modes), 4.9, layout=None)
    axes = fig.subplots(1, len(modes), squeeze=False)[0]
    for ax, mode in zip(axes, modes):
        ax.plot([0, 1], [0, 1], color=BASELINE, ls="--", lw=1, label="accuracy = alpha")
        for table, label, colour in ((plain, "plain ERS", ORACLE),
                                     (calibrated, "conformal ERS", PREDICTED)):
            part = table.filter((pl.col("mode") == mode) & (pl.col("mode_source") == src)
                                ).sort("alpha")
            ax.plot(part["alpha"], part["accuracy"], marker="o", color=colour, label=label)
        _share_panel(ax, mode, "alpha (promised share inside)",
                     "held-out accuracy (share inside)", fontsize=8)
        ax.set(xlim=(0, 1.02), ylim=(0, 1.02))
    fig.suptitle("Coverage of held-out trajectories (labelled mode)")
    _margins(fig, left=0.65, right=0.2, top=0.6, bottom=1.25, wspace=0.25, hspace=0)
    return fig


def exits(window_metrics: pl.DataFrame | None, sets: pl.DataFrame, alphas: list[float]
          ) -> Figure | None:
    """Share of held-out windows (oracle mode) that have left their tube by each time."""
    if window_metrics is None or window_metrics.height == 0:
        return None
    wm = window_metrics.filter(pl.col("mode_source") == "oracle")
    modes = sorted(wm["mode"].unique().to_list())
    if not modes:
        return None
    dt = float(sets["dt"][0])
    steps = len(sets["lower_x"][0])
    t = np.arange(steps) * dt
    fig = _figure(5.0 * len(modes), 4.5, layout=None)
    axes = fig.subplots(1, len(modes), squeeze=False)[0]
    for ax, mode in zip(axes, modes):
        part = wm.filter(pl.col("mode") == mode)
        have = np.array(sorted(part["alpha"].unique().to_list(), reverse=True))
        shown = sorted({float(have[np.argmin(np.abs(have - a))]) for a in alphas}, reverse=True)
        for alpha in shown:
            sub = part.filter(pl.col("alpha") == alpha)
            first = sub["first_exit_step"].drop_nulls().to_numpy()
            counts = np.bincount(first, minlength=steps)[:steps].cumsum()
            ax.step(t, counts / max(1, sub.height), where="post", label=f"alpha = {alpha:g}")
        _share_panel(ax, mode, "time since window start (s)",
                     "share of test windows outside by then")
    fig.suptitle("When held-out windows leave their tube (first exit, labelled mode)", fontsize=10)
    _margins(fig, left=0.65, right=0.2, top=0.55, bottom=1.1, wspace=0.25, hspace=0)
    return fig


def area_reduction(sets: pl.DataFrame) -> Figure | None:
    """(size(alpha=1) − size(alpha)) / size(alpha=1) against the rejection ratio 1 − alpha."""
    fig = _figure(5.5, 4.2, layout=None)
    ax = fig.subplots()
    drawn = False
    for mode in sorted(sets["mode"].unique().to_list()):
        part = sets.filter(pl.col("mode") == mode).sort("alpha", descending=True)
        top = part.row(0, named=True)
        if top["objective"] <= 0:
            continue
        alpha = part["alpha"].to_numpy()
        size = part["objective"].to_numpy()
        reduction = (top["objective"] - size) / top["objective"]
        label = mode_label(mode) + ("" if top["alpha"] == 1.0 else f" (vs alpha={top['alpha']:g})")
        ax.plot(1.0 - alpha, reduction, "-o", ms=4, label=label)
        drawn = True
    if not drawn:
        return None
    ax.plot([0, 1], [0, 1], ":", color=BASELINE, lw=1, label="linear (uniform data)")
    ax.set_xlabel("rejection ratio 1 − alpha")
    ax.set_ylabel("normalised area reduction")
    ax.set_xlim(-0.02, 1.0)
    ax.set_ylim(-0.02, 1.02)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title("Area reduction by rejection ratio (typical set: where it flattens)", fontsize=9)
    _margins(fig, left=0.65, right=0.15, top=0.35, bottom=0.55, wspace=0, hspace=0)
    return fig


def tubes(view, alphas: list[float], cap: int) -> Figure | None:
    """One scored mode's tubes at several alphas, in the tube's coordinates, over its training
    trajectories (rejected in red) and held-out ones (leaving in purple, first exit x): at most
    `cap` of each (and every window that defines a tube edge), which is what a static figure
    can show and what it costs to draw."""
    rows_tr, rows_te = view.subset(cap)
    have = np.array(view.alphas)
    shown: list[int] = []
    for a in alphas:
        best = int(np.argmin(np.abs(have - a)))
        if best not in shown:
            shown.append(best)
    fig = _figure(3.6 * len(shown), 6.6, layout=None)
    # one scale per row across alphas: the eye compares tubes, and shared ticks cost less
    axes = fig.subplots(2, len(shown), squeeze=False, sharex="row", sharey=True)
    t = np.arange(view.steps) * view.dt
    # limits set once per shared axis below: autoscaling after each collection walks every
    # shared sibling, two fifths of building this figure
    extent: dict[str, list[float]] = {"x": [], "y": []}
    train_xy = _xy(view.train[rows_tr]) if rows_tr.size else None
    test_xy = _xy(view.test[rows_te]) if rows_te.size else None
    for col, i in enumerate(shown):
        lx, ux, ly, uy = view.bounds(i)
        row = view.part.row(i, named=True)
        ax_xy, ax_ty = axes[0, col], axes[1, col]
        boxes = [Rectangle((lx[k], ly[k]), ux[k] - lx[k], uy[k] - ly[k]) for k in range(lx.size)]
        # The tube goes over the trajectories so that it stays visible among many red lines.
        ax_xy.add_collection(PatchCollection(boxes, facecolor=TUBE, alpha=0.06, edgecolor=TUBE,
                                             linewidth=0.4, zorder=4), autolim=False)
        extent["x"] += [lx.min(), ux.max()]
        extent["y"] += [ly.min(), uy.max()]
        ax_ty.fill_between(t, ly, uy, color=TUBE, alpha=0.2, lw=0, zorder=4)
        ax_ty.plot(t, ly, color=TUBE, lw=1.0, zorder=5)
        ax_ty.plot(t, uy, color=TUBE, lw=1.0, zorder=5)
        groups = []
        if rows_tr.size:
            X, Y = train_xy
            k = np.asarray(view.kept[i], dtype=bool)[rows_tr]
            groups += [(X[k], Y[k], KEPT, 0.5, 3), (X[~k], Y[~k], REJECTED, 0.6, 2)]
        n_left = None
        if rows_te.size:
            X, Y = test_xy
            f = np.asarray(view.first[i])[rows_te]
            out = f >= 0
            n_left = int(out.sum())
            groups += [(X[~out], Y[~out], TEST_INSIDE, 0.6, 3), (X[out], Y[out], TEST_LEFT, 0.7, 3)]
            rows = np.flatnonzero(out)
            ex, ey = X[rows, f[out]], Y[rows, f[out]]
            ax_xy.scatter(ex, ey, marker="x", s=14, lw=0.9, color=EXIT, zorder=6)
            ax_ty.scatter(t[f[out]], ey, marker="x", s=14, lw=0.9, color=EXIT, zorder=6)
        for X, Y, colour, lw, z in groups:
            if not len(X):
                continue
            ax_xy.add_collection(LineCollection(np.stack([X, Y], axis=2), colors=colour,
                                                linewidths=lw, alpha=0.6, zorder=z),
                                 autolim=False)
            ts = np.broadcast_to(t, X.shape)
            ax_ty.add_collection(LineCollection(np.stack([ts, Y], axis=2), colors=colour,
                                                linewidths=lw, alpha=0.6, zorder=z),
                                 autolim=False)
            extent["x"] += [X.min(), X.max()]
            extent["y"] += [Y.min(), Y.max()]
        title = f"alpha = {row['alpha']:g}: kept {row['n_kept']}/{row['n_train']}"
        if n_left is not None:
            title += f"\n{n_left} of {rows_te.size} drawn held-out leave"
        ax_xy.set_title(title, fontsize=8)
        ax_xy.set_xlabel(view.x_label, fontsize=8)
        ax_ty.set_xlabel("time since window start (s)")
        if col == 0:
            ax_xy.set_ylabel(view.y_label)
            ax_ty.set_ylabel(view.y_label)
        for ax in (ax_xy, ax_ty):
            ax.grid(alpha=0.3)
            ax.tick_params(labelleft=col == 0)
    if view.train is not None:
        handles = [Line2D([], [], color=c, lw=1.5, label=lab) for lab, c in
                   (("training, kept", KEPT), ("training, rejected", REJECTED),
                    ("held-out, inside", TEST_INSIDE), ("held-out, leaves", TEST_LEFT))]
        handles.append(Line2D([], [], color=EXIT, marker="x", ls="none", label="first exit"))
        fig.legend(handles=handles, loc="lower center", ncols=5, fontsize=7, frameon=False)
    for set_lim, lo_hi in ((axes[0, 0].set_xlim, extent["x"]),
                           (axes[1, 0].set_xlim, [t[0], t[-1]]),
                           (axes[0, 0].set_ylim, extent["y"])):
        lo, hi = float(np.min(lo_hi)), float(np.max(lo_hi))
        pad = 0.05 * (hi - lo) or 0.5  # matplotlib's default margin
        set_lim(lo - pad, hi + pad)  # shared: the whole row (x) or figure (y)
    note = f"\n{view.note}" if view.note else ""
    fig.suptitle(f"ERS tubes, {mode_label(view.mode)}. {view.drawn(rows_tr.size, rows_te.size)}"
                 f"{note}", fontsize=9)
    _margins(fig, left=0.6, right=0.15, top=0.75, bottom=0.8, wspace=0.06, hspace=0.38)
    return fig


def _xy(df: pl.DataFrame) -> tuple[np.ndarray, np.ndarray]:
    return (np.array(df["x"].to_list(), dtype=float), np.array(df["y"].to_list(), dtype=float))


def world(cases) -> Figure | None:
    """Small multiples: each held-out window's predicted set (a box per step, placed in the
    window's frame and turned into the world) over the path the vehicle drove."""
    if not cases:
        return None
    cols = min(4, len(cases))
    rows = -(-len(cases) // cols)
    fig = _figure(3.4 * cols, 3.3 * rows + 0.5, layout=None)
    axes = fig.subplots(rows, cols, squeeze=False).ravel()
    for ax, case in zip(axes, cases):
        ax.add_collection(PolyCollection(case.boxes, facecolor=TUBE, alpha=0.07, edgecolor=TUBE,
                                         linewidth=0.3, zorder=2))
        if len(case.context):
            ax.plot(case.context[:, 0], case.context[:, 1], color=KEPT, lw=0.8, ls=":",
                    zorder=3)
        leaves = case.first_exit >= 0
        ax.plot(case.path[:, 0], case.path[:, 1], color=TEST_LEFT if leaves else TEST_INSIDE,
                lw=1.6, zorder=4)
        ax.plot(*case.path[0], "o", color="black", ms=3, zorder=5)
        what = "stays inside"
        if leaves:
            ax.plot(*case.path[case.first_exit], "x", color=EXIT, ms=7, mew=1.5, zorder=6)
            what = f"leaves at {case.first_exit * case.dt:.1f} s"
        ax.autoscale_view()
        ax.grid(alpha=0.3)
        ax.tick_params(labelsize=7)
        ax.set_title(f"{case.window_id}\n{mode_label(case.mode)}, alpha {case.alpha:g}: {what}",
                     fontsize=7)
        ax.set_xlabel("world x (m)", fontsize=7)
        ax.set_ylabel("world y (m; axes not to the same scale)", fontsize=7)
    for ax in axes[len(cases):]:
        ax.set_axis_off()
    handles = [Patch(facecolor=TUBE, alpha=0.3, label="predicted set (a box per step)"),
               Line2D([], [], color=TEST_INSIDE, lw=1.6, label="path driven, inside"),
               Line2D([], [], color=TEST_LEFT, lw=1.6, label="path driven, leaves"),
               Line2D([], [], color=KEPT, lw=0.8, ls=":", label="its frames 3 s before and after"),
               Line2D([], [], color=EXIT, marker="x", ls="none", label="first exit")]
    fig.legend(handles=handles, loc="lower center", ncols=5, fontsize=7, frameon=False)
    fig.suptitle("Held-out vehicles: predicted sets in world coordinates along their actual "
                 "paths (start: dot)", fontsize=9)
    _margins(fig, left=0.6, right=0.15, top=0.85, bottom=0.85, wspace=0.4, hspace=0.6)
    return fig


# ---------------------------------------------------------------------------------------------
# solver, intent, data


def solver(sets: pl.DataFrame) -> Figure | None:
    """Solve time and certified gap of every set, coloured by status."""
    if sets.height == 0:
        return None
    part = sets.sort(["mode", "alpha"], descending=[False, True])
    labels = [f"{mode_label(m)}\n{a:g}" for m, a in part.select("mode", "alpha").iter_rows()]
    pos = np.arange(part.height)
    colours = [STATUS_COLOURS.get(s, "#000000") for s in part["status"]]
    fig = _figure(max(6.0, 0.45 * part.height + 2), 5.2, layout=None)
    ax_t, ax_g = fig.subplots(2, 1, sharex=True)
    ax_t.bar(pos, part["seconds"].to_numpy(), color=colours)
    ax_t.set_ylabel("solve time (s)")
    ax_t.set_yscale("symlog", linthresh=0.01)
    gap = np.maximum(part["gap"].fill_null(np.nan).to_numpy(), 1e-12)
    ax_g.bar(pos, gap, color=colours)
    ax_g.set_yscale("log")
    ax_g.set_ylabel("certified gap (objective − bound) / objective")
    ax_g.set_xticks(pos, labels, fontsize=6, rotation=90)
    ax_g.set_xlabel("mode, alpha")
    ax_t.legend(handles=[Patch(color=c, label=s) for s, c in STATUS_COLOURS.items()
                         if s in set(part["status"])], fontsize=7)
    methods = ", ".join(sorted(set(part["method"])))
    fig.suptitle(f"Solver per set (method: {methods}; gaps below 1e-12 drawn at 1e-12)",
                 fontsize=10)
    for ax in (ax_t, ax_g):
        ax.grid(alpha=0.3, axis="y")
        # plain numbers (0.01, 1e-06): the default 10^k labels are mathtext, parsed and laid
        # out for each of the PNG and the SVG, a quarter of this figure's drawing
        ax.yaxis.set_major_formatter(FuncFormatter(lambda v, _: f"{v:g}"))
        ax.yaxis.set_minor_formatter(NullFormatter())
    _margins(fig, left=0.95, right=0.15, top=0.35, bottom=1.2, wspace=0, hspace=0.12)
    return fig


def confusion(intent_metrics: pl.DataFrame) -> Figure | None:
    """Confusion matrix of the intent classifier on the test windows, per predictor."""
    need = {"tn", "fp", "fn", "tp"}
    if intent_metrics is None or not need <= set(intent_metrics.columns):
        return None
    rows = intent_metrics.drop_nulls(list(need))
    if rows.height == 0:
        return None
    fig = _figure(3.4 * rows.height + 0.6, 3.4, layout=None)
    axes = fig.subplots(1, rows.height, squeeze=False)[0]
    for ax, row in zip(axes, rows.iter_rows(named=True)):
        m = np.array([[row["tn"], row["fp"]], [row["fn"], row["tp"]]], dtype=float)
        ax.imshow(m, cmap="Blues")
        for i in range(2):
            for j in range(2):
                share = m[i, j] / m[i].sum() if m[i].sum() else 0.0
                ax.text(j, i, f"{int(m[i, j])}\n({share:.0%})", ha="center", va="center",
                        fontsize=9, color="white" if m[i, j] > m.max() / 2 else "black")
        ax.set_xticks([0, 1], ["lane keeping", "lane changing"], fontsize=8)
        ax.set_yticks([0, 1], ["lane keeping", "lane changing"], fontsize=8)
        ax.set_xlabel("predicted mode")
        ax.set_ylabel("labelled mode")
        ax.set_title(str(row.get("predictor", "")), fontsize=9)
    fig.suptitle("Intent classifier on the test windows", fontsize=10)
    _margins(fig, left=1.15, right=0.15, top=0.6, bottom=0.6, wspace=0.5, hspace=0)
    return fig


def lead_time(intent_metrics: pl.DataFrame, lead_times: list[float] | None) -> Figure | None:
    """Detection lead time before the lane crossing: histogram, else the 10/50/90 percentiles."""
    fig = _figure(5.5, 3.4)
    ax = fig.subplots()
    if lead_times:
        arr = np.asarray([v for v in lead_times if v is not None], dtype=float)
        finite = arr[np.isfinite(arr)]
        if finite.size:
            ax.hist(finite, bins=min(30, max(5, finite.size // 5)), color=ORACLE)
            ax.axvline(float(np.median(finite)), color="black", ls="--", lw=1,
                       label=f"median {np.median(finite):.2f} s")
            ax.set_ylabel("lane changes")
            ax.legend(fontsize=8)
            ax.set_title(f"{finite.size} detected of {arr.size} lane changes", fontsize=9)
        else:
            return None
    else:
        need = {"lead_time_p10", "lead_time_median", "lead_time_p90"}
        if intent_metrics is None or not need <= set(intent_metrics.columns):
            return None
        rows = intent_metrics
        if rows.height == 0:
            return None
        for i, row in enumerate(rows.iter_rows(named=True)):
            # Undetected lane changes count as -inf, so a percentile can be undefined (null).
            pts = {q: row[f"lead_time_{q}"] for q in ("p10", "median", "p90")
                   if row.get(f"lead_time_{q}") is not None}
            if pts:
                ax.plot([min(pts.values()), max(pts.values())], [i, i], color=ORACLE, lw=3,
                        solid_capstyle="butt")
                for q, v in pts.items():
                    ax.plot([v], [i], "o" if q == "median" else "|", color="black", ms=8)
                    ax.annotate(q, (v, i), textcoords="offset points", xytext=(0, -14),
                                ha="center", fontsize=7)
            det, tot = row.get("detected"), row.get("lane_changes")
            text = f"{det}/{tot} lane changes detected" if tot else "no lane changes scored"
            if "median" not in pts:
                text += "; median undefined (fewer than half detected in time)"
            ax.annotate(text, (0.02, i), xycoords=("axes fraction", "data"),
                        textcoords="offset points", xytext=(0, 10), fontsize=8)
        ax.set_yticks(range(rows.height), rows["predictor"].to_list()
                      if "predictor" in rows.columns else [""] * rows.height)
        ax.set_ylim(-0.7, rows.height - 0.2)
        ax.set_title("10th, 50th and 90th percentiles (undetected = never)", fontsize=9)
    ax.axvline(0.0, color=REJECTED, lw=0.8)
    ax.set_xlabel("lead time before the lane crossing (s); negative = after")
    ax.grid(alpha=0.3)
    fig.suptitle("Lane-change detection lead time", fontsize=10)
    return fig


def dataset(windows: pl.DataFrame) -> Figure | None:
    """Windows per mode and split."""
    if windows is None or windows.height == 0:
        return None
    counts = windows.group_by(["mode", "split"]).len()
    modes = sorted(counts["mode"].unique().to_list())
    fig = _figure(5.0, 3.2, layout=None)
    ax = fig.subplots()
    width = 0.38
    for k, (split, colour) in enumerate((("train", ORACLE), ("test", PREDICTED))):
        vals = [int(counts.filter((pl.col("mode") == m) & (pl.col("split") == split))["len"]
                    .sum()) for m in modes]
        bars = ax.bar(np.arange(len(modes)) + (k - 0.5) * width, vals, width, color=colour,
                      label=split)
        ax.bar_label(bars, fontsize=8)
    ax.set_xticks(range(len(modes)), [mode_label(m) for m in modes])
    ax.set_ylabel("windows")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3, axis="y")
    ax.set_title("Maneuver windows per mode and split", fontsize=10)
    _margins(fig, left=0.75, right=0.15, top=0.35, bottom=0.4, wspace=0, hspace=0)
    return fig


# ---------------------------------------------------------------------------------------------
# one test scene

SCENE_COLOURS = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b")
CAR = (2.25, 0.9)  # half length, half width of a drawn vehicle (m)


def scene(sc) -> Figure | None:
    """Small multiples of one test scene at t and later: every vehicle's pose, and for the
    predicted ones the boxes of the steps up to the panel's time (the rest outlined) over the
    path they drove."""
    if sc is None:
        return None
    from pipelines.predict import corners

    n = len(sc.offsets)
    pts = np.concatenate([sc.boxes.reshape(-1, 2)] + [p for p in sc.paths if len(p)])
    lo, hi = pts.min(axis=0) - 8.0, pts.max(axis=0) + 8.0
    mid, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
    wide = half[1] < 0.5 * half[0]  # a road along x: panels one above the other
    if wide:
        half[1] = max(half[1], 0.1 * half[0])
        panel_h = 9.0 * half[1] / half[0]
        fig = _figure(10.0, n * (panel_h + 0.55) + 1.2, layout=None)
        axes = fig.subplots(n, 1, squeeze=False).ravel()
    else:
        half[0] = max(half[0], 0.5 * half[1])
        fig = _figure(3.3 * n, 3.2 * half[1] / half[0] + 1.6, layout=None)
        axes = fig.subplots(1, n, squeeze=False).ravel()
    lo, hi = mid - half, mid + half
    colour = {a: SCENE_COLOURS[i % len(SCENE_COLOURS)] for i, a in enumerate(sc.agents)}
    for ax, off, poses in zip(axes, sc.offsets, sc.poses):
        k = int(round(off / sc.dt))
        # each box once: filled up to the panel's time, outlined after it (two collections
        # for all agents: the figure's cost is its polygon count)
        c_of = [colour[a] for a in sc.agents]
        if k:
            ax.add_collection(PolyCollection(
                sc.boxes[:, :k].reshape(-1, 4, 2), alpha=0.12, linewidth=0.3, zorder=2,
                facecolor=np.repeat(c_of, k), edgecolor=np.repeat(c_of, k)))
        if k < sc.boxes.shape[1]:
            rest = sc.boxes.shape[1] - k
            ax.add_collection(PolyCollection(
                sc.boxes[:, k:].reshape(-1, 4, 2), facecolor="none", linewidth=0.2, alpha=0.4,
                edgecolor=np.repeat(c_of, rest), zorder=2))
        for i, agent in enumerate(sc.agents):
            c = colour[agent]
            path = sc.paths[i]
            if len(path):
                ax.plot(path[:, 0], path[:, 1], color=c, lw=1.0, ls=":", zorder=3)
                ax.plot(path[:k + 1, 0], path[:k + 1, 1], color=c, lw=1.4, zorder=3)
        car = corners(poses["x"].to_numpy(), poses["y"].to_numpy(),
                      poses["heading"].to_numpy(), *CAR)
        face = [colour.get(a, KEPT) for a in poses["agent_id"]]
        ax.add_collection(PolyCollection(car, facecolor=face, edgecolor="black",
                                         linewidth=0.4, zorder=4))
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        ax.set_aspect("equal", adjustable="box")
        ax.grid(alpha=0.3)
        ax.tick_params(labelsize=6)
        ax.set_title(f"t + {off:.1f} s", fontsize=8)
        ax.set_ylabel("world y (m)", fontsize=7)
    axes[-1].set_xlabel("world x (m)", fontsize=7)
    handles = [Patch(facecolor=colour[a], alpha=0.5,
                     label=f"{a}: {mode_label(m)}" + (" (the test window's)" if i == 0 else ""))
               for i, (a, m) in enumerate(zip(sc.agents, sc.modes))]
    handles += [Patch(facecolor=KEPT, edgecolor="black", label="other vehicles"),
                Line2D([], [], color="black", lw=1.0, ls=":", label="path driven")]
    fig.legend(handles=handles, loc="lower center", ncols=min(6, len(handles)), fontsize=7,
               frameon=False)
    fig.suptitle(f"Log {sc.log_id} at t = {sc.t:g} s: sets predicted at t (alpha "
                 f"{sc.alpha:g}), filled up to each panel's time", fontsize=9)
    _margins(fig, left=0.6, right=0.15, top=0.45, bottom=0.9, wspace=0.3,
             hspace=0.55 if wide else 0.3)
    return fig
