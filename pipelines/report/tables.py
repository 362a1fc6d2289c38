"""The report's tables as plain rows, rendered to HTML and to Markdown from the same data."""

from __future__ import annotations

import html
import math
import re
from dataclasses import dataclass

import polars as pl

from pipelines.report.figures import mode_label


def inline(text: str) -> str:
    """Text for HTML: escaped, its Markdown `code` spans as <code> (never raw backticks)."""
    return re.sub(r"`([^`]+)`", r"<code>\1</code>", html.escape(text)).replace("`", "&#96;")


@dataclass
class Table:
    header: list[str]
    rows: list[list[str]]
    caption: str = ""

    def html(self) -> str:
        head = "".join(f"<th>{inline(h)}</th>" for h in self.header)
        body = "".join("<tr>" + "".join(f"<td>{inline(c)}</td>" for c in row) + "</tr>"
                       for row in self.rows)
        cap = f"<caption>{inline(self.caption)}</caption>" if self.caption else ""
        return f"<table>{cap}<thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>"

    def markdown(self) -> str:
        def cell(c: str) -> str:
            return c.replace("|", "\\|")

        lines = ["| " + " | ".join(cell(h) for h in self.header) + " |",
                 "|" + "|".join("---" for _ in self.header) + "|"]
        lines += ["| " + " | ".join(cell(c) for c in row) + " |" for row in self.rows]
        if self.caption:
            lines = [f"*{self.caption}*", ""] + lines
        return "\n".join(lines)


def fmt(value, digits: int = 3) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "—"
    if isinstance(value, float):
        return f"{value:.{digits}f}"
    return str(value)


def _pm(mean, std) -> str:
    if mean is None:
        return "—"
    return fmt(mean) if std is None else f"{fmt(mean)} ± {fmt(std)}"


def results(metrics: pl.DataFrame, mode: str, label: str = "") -> Table:
    """The paper's table for one mode: alpha | accuracy | precision | cumulative error.
    `label` (the sets' condition and directions) heads the caption."""
    part = metrics.filter(pl.col("mode") == mode)
    sources = [s for s in ("oracle", "predicted", "predicted_set")
               if s in set(part["mode_source"])]
    header = ["alpha"]
    for s in sources:
        header += [f"accuracy ({s})", f"precision ({s})", f"cum. error m ({s})"]
    header += ["baseline accuracy", "baseline precision", "baseline accuracy at equal precision",
               "n test"]
    rows = []
    for alpha in sorted(part["alpha"].unique().to_list(), reverse=True):
        at = part.filter(pl.col("alpha") == alpha)
        row = [f"{alpha:.2f}"]
        for s in sources:
            r = at.filter(pl.col("mode_source") == s)
            if r.height == 0:
                row += ["—"] * 3
                continue
            r0 = r.row(0, named=True)
            row += [fmt(r0["accuracy"], 2), fmt(r0["precision"], 2),
                    fmt(r0["cumulative_error"], 2)]
        o = at.filter(pl.col("mode_source") == "oracle").row(0, named=True)
        row += [_pm(o["baseline_accuracy"], o.get("baseline_accuracy_std")),
                _pm(o["baseline_precision"], o.get("baseline_precision_std")),
                fmt(o.get("baseline_accuracy_at_precision"), 2), str(o["n_test"])]
        rows.append(row)
    head = f"{mode_label(mode)}" + (f", {label}" if label else "")
    if not rows:
        return Table(header, rows, f"{head}: not evaluated")
    return Table(header, rows, f"{head}: held-out metrics per alpha (baseline: "
                               "uniform random rejection on the labelled mode, mean ± std over "
                               "draws; cumulative error in metres)")


def paper(metrics: pl.DataFrame, mode: str, label: str) -> Table:
    """The paper's own columns for one mode (oracle mode), to set beside another run's."""
    part = metrics.filter((pl.col("mode") == mode) & (pl.col("mode_source") == "oracle")) \
        .sort("alpha", descending=True)
    rows = [[f"{r['alpha']:.2f}", fmt(r["accuracy"], 2), fmt(r["precision"], 2),
             fmt(r["cumulative_error"], 2), str(r["n_test"])] for r in part.iter_rows(named=True)]
    return Table(["alpha", "accuracy", "precision", "cum. error m", "n test"], rows,
                 f"{mode_label(mode)}, {label}" + ("" if rows else ": not evaluated"))


def verdicts(verdict: dict, modes: list[str]) -> Table:
    """The headline: per mode and mode source, does the ERS beat the uniform baseline? A
    "no" names the alphas where it does not."""
    def word(v: dict, what: str) -> str:
        if v[what] is None:
            return "not evaluated"
        if v[what]:
            return "yes"
        misses = v["misses"][what]
        return f"no (alpha {_alphas(misses)})" if misses else "no"

    rows = [[mode_label(m), source, word(v, "precision"), word(v, "accuracy"),
             word(v, "tradeoff")]
            for m in modes for source, v in sorted(verdict.get(m, {}).items())]
    return Table(["mode", "sets", "precision beats the baseline",
                  "accuracy beats it at equal alpha",
                  "accuracy beats it at equal precision (trade-off)"], rows,
                 "Does the ERS beat uniform random rejection at every alpha < 1? (sets: the "
                 "mode source, and the calibration where the sets are calibrated)")


def _alphas(values: list[float], cap: int = 3) -> str:
    """Alphas as the table writes them, the first `cap` named and the rest counted."""
    shown = ", ".join(f"{a:.2f}" for a in values[:cap])
    return shown + (f" and {len(values) - cap} more" if len(values) > cap else "")


def _names(values: list[str], cap: int = 12) -> str:
    """A list of ids, the first `cap` named and the rest counted."""
    shown = ", ".join(values[:cap])
    return shown + (f" and {len(values) - cap} more" if len(values) > cap else "")


def solver(sets: pl.DataFrame) -> Table:
    part = sets.sort(["mode", "alpha"], descending=[False, True])
    rows = [[mode_label(r["mode"]), f"{r['alpha']:.2f}", r["method"], f"{r['n_kept']}/{r['n_train']}",
             fmt(r["objective"], 2), fmt(r["bound"], 2), f"{r['gap']:.2e}", r["status"],
             fmt(r["seconds"], 2)] for r in part.iter_rows(named=True)]
    return Table(["mode", "alpha", "method", "kept/train", "size (m·s)", "bound", "gap",
                  "status", "seconds"], rows, "Every fitted set with its certificate")


def intent(intent_metrics: pl.DataFrame) -> Table:
    keys = [c for c in ("predictor", "classifier", "n_train", "n_test", "accuracy",
                        "balanced_accuracy", "f1", "roc_auc", "lead_time_p10",
                        "lead_time_median", "lead_time_p90", "detected", "lane_changes",
                        "false_alarms_per_minute") if c in intent_metrics.columns]
    rows = [[fmt(r[k]) for k in keys] for r in intent_metrics.iter_rows(named=True)]
    return Table(keys, rows, "Intent classifier on the test split (lead times in s)")


def dataset(windows: pl.DataFrame | None, frames_summary: dict | None) -> Table:
    rows = []
    if frames_summary:
        rows += [["logs", str(frames_summary["logs"])],
                 ["drivers (frames)", str(frames_summary["drivers"])],
                 ["frames (rows)", str(frames_summary["rows"])],
                 ["vehicle-hours of driving (modelled agents)", fmt(frames_summary["hours"], 2)]]
    if windows is not None:
        rows += [["logs with windows", str(windows["log_id"].n_unique())],
                 ["drivers with windows", str(windows.select(pl.coalesce(
                     "driver_id", pl.lit("log:") + pl.col("log_id")).n_unique()).item())]]
        counts = windows.group_by(["mode", "split"]).len().sort(["mode", "split"])
        for m, s, n in counts.iter_rows():
            rows.append([f"windows: {mode_label(m)}, {s}", str(n)])
        rows.append(["window horizon (s)",
                     fmt(float((windows["x"].list.len()[0] - 1) * windows["dt"][0]), 1)])
        test = windows.filter(pl.col("split") == "test")
        rows += [["test drivers", _names(sorted(test["driver_id"].drop_nulls().unique()
                                                .to_list())) or "—"],
                 ["test logs", _names(sorted(test["log_id"].unique().to_list())) or "—"]]
    return Table(["quantity", "value"], rows, "Dataset")


def coverage(plain: pl.DataFrame, calibrated: pl.DataFrame, sets: pl.DataFrame,
             calibrated_sets: pl.DataFrame, mode: str) -> Table:
    """Plain against conformal sets per alpha: held-out accuracy, precision and the promises."""
    key = ["mode", "alpha"]
    pick = (pl.col("mode") == mode) & (pl.col("mode_source") == "oracle")
    p = plain.filter(pick).select(*key, "n_test", pl.col("accuracy").alias("acc_p"),
                                  pl.col("precision").alias("prec_p"))
    c = calibrated.filter(pick).select(*key, pl.col("accuracy").alias("acc_c"),
                                       pl.col("precision").alias("prec_c"))
    extra = [x for x in ("violation_bound",) if x in sets.columns]
    promise = [x for x in ("coverage_guarantee", "n_cal", "n_cal_drivers")
               if x in calibrated_sets.columns]
    rows = (p.join(c, on=key, how="left")
            .join(sets.filter(pl.col("mode") == mode).select(*key, *extra), on=key, how="left")
            .join(calibrated_sets.filter(pl.col("mode") == mode).select(*key, *promise), on=key,
                  how="left")
            .sort("alpha", descending=True))
    out = []
    for r in rows.iter_rows(named=True):
        drivers = r.get("n_cal_drivers")
        out.append([fmt(r["alpha"], 2), fmt(r["acc_p"]), fmt(r["acc_c"]),
                    fmt(r.get("coverage_guarantee")),
                    promise_kept(r["acc_c"], r.get("coverage_guarantee"), r["n_test"]),
                    fmt(r.get("violation_bound")), fmt(r["prec_p"]), fmt(r["prec_c"]),
                    str(r.get("n_cal", "")) + (f" ({drivers} driver{'s' * (drivers > 1)})"
                                               if drivers else ""),
                    str(r["n_test"])])
    return Table(["alpha", "accuracy (plain)", "accuracy (conformal)", "conformal promise",
                  "promise kept", "plain: violation bound", "precision (plain)",
                  "precision (conformal)", "n calibration", "n test"], out,
                 f"{mode_label(mode)}: held-out coverage of plain and conformally calibrated "
                 "sets (labelled mode). The conformal promise holds for exchangeable "
                 "trajectories; the violation bound holds with confidence 1 - beta.")


def promise_kept(accuracy, promise, n_test: int) -> str:
    """`yes`, `within noise` (less than 3 binomial standard errors short) or `no`.

    The standard error treats test windows as independent. Windows of one driver are not, so
    `within noise` is generous and `no` is a promise broken beyond doubt: the test drivers
    differ from the calibration drivers more than the window unit assumes.
    """
    if accuracy is None or promise is None or not n_test:
        return "—"
    if accuracy >= promise:
        return "yes"
    se = math.sqrt(promise * (1.0 - promise) / n_test)
    return "within noise" if accuracy >= promise - 3.0 * se else "no"
