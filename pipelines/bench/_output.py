"""Staging of a benchmark's files and the small report (Markdown + self-contained HTML).

A sub-benchmark writes into a staging folder beside BENCH; only when it finishes is the folder
swapped in with the earlier results carried over (`pipelines.outputs`), so a crash or Ctrl-C
leaves the previous results intact and no half-written table behind. Each sub-benchmark
leaves a `sections/<name>.json` of report blocks; `report.md` and `index.html` are rebuilt
from every section present, so running `ers bench sigma` after `ers bench timing` into the
same folder reports both.
"""

from __future__ import annotations

import base64
import html
import json
from pathlib import Path
from typing import Any

import polars as pl

from pipelines.contracts import write_bytes_atomic, write_parquet_atomic

ORDER = ("distributions", "sigma", "timing", "nested")


class Section:
    """Report blocks of one sub-benchmark, and the files it stages."""

    def __init__(self, name: str, title: str, stage: Path):
        self.name, self.title, self.stage = name, title, stage
        self.blocks: list[dict[str, Any]] = []

    def text(self, markdown: str) -> None:
        self.blocks.append({"kind": "p", "text": markdown})

    def table(self, headers: list[str], rows: list[list[str]], caption: str = "") -> None:
        self.blocks.append({"kind": "table", "headers": headers, "rows": rows,
                            "caption": caption})

    def parquet(self, df: pl.DataFrame, name: str) -> Path:
        path = self.stage / f"{name}.parquet"
        write_parquet_atomic(df, path)
        return path

    def figure(self, fig, name: str, caption: str) -> None:
        path = self.stage / "figures" / f"{name}.png"
        path.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, dpi=110, bbox_inches="tight")
        import matplotlib.pyplot as plt

        plt.close(fig)
        self.blocks.append({"kind": "img", "path": f"figures/{name}.png", "caption": caption})

    def close(self) -> None:
        data = json.dumps({"name": self.name, "title": self.title, "blocks": self.blocks},
                          indent=1, ensure_ascii=False)
        write_bytes_atomic(data.encode(), self.stage / "sections" / f"{self.name}.json")


def _sections(out_dir: Path) -> list[dict[str, Any]]:
    found = {}
    for path in (out_dir / "sections").glob("*.json"):
        data = json.loads(path.read_text(encoding="utf-8"))
        found[data["name"]] = data
    return [found[n] for n in ORDER if n in found] + \
        [v for k, v in sorted(found.items()) if k not in ORDER]


def write_report(out_dir: Path, header: str, into: Path | None = None) -> tuple[Path, Path]:
    """Rebuild `report.md` and `index.html` (images embedded) from the sections in `out_dir`,
    written into `into` (a staging folder; `out_dir` itself by default)."""
    sections = _sections(out_dir)
    md = ["# ers bench", "", header, ""]
    body = [f"<h1>ers bench</h1><p>{html.escape(header)}</p>"]
    for sec in sections:
        md += [f"## {sec['title']}", ""]
        body.append(f"<h2>{html.escape(sec['title'])}</h2>")
        for b in sec["blocks"]:
            if b["kind"] == "p":
                md += [b["text"], ""]
                body.append(f"<p>{html.escape(b['text'])}</p>")
            elif b["kind"] == "table":
                if b["caption"]:
                    md += [f"*{b['caption']}*", ""]
                md.append("| " + " | ".join(b["headers"]) + " |")
                md.append("|" + "|".join("---" for _ in b["headers"]) + "|")
                md += ["| " + " | ".join(r) + " |" for r in b["rows"]]
                md.append("")
                head = "".join(f"<th>{html.escape(h)}</th>" for h in b["headers"])
                rows = "".join("<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in r)
                               + "</tr>" for r in b["rows"])
                cap = f"<caption>{html.escape(b['caption'])}</caption>" if b["caption"] else ""
                body.append(f"<table>{cap}<tr>{head}</tr>{rows}</table>")
            elif b["kind"] == "img":
                md += [f"![{b['caption']}]({b['path']})", "", f"*{b['caption']}*", ""]
                img = out_dir / b["path"]
                src = ("data:image/png;base64," + base64.b64encode(img.read_bytes()).decode()
                       if img.is_file() else html.escape(b["path"]))
                body.append(f"<figure><img src=\"{src}\" alt=\"{html.escape(b['caption'])}\">"
                            f"<figcaption>{html.escape(b['caption'])}</figcaption></figure>")
    page = ("<!doctype html><html><head><meta charset=\"utf-8\"><title>ers bench</title><style>"
            "body{font-family:sans-serif;max-width:60em;margin:2em auto;padding:0 1em}"
            "table{border-collapse:collapse;margin:1em 0}td,th{border:1px solid #bbb;"
            "padding:.2em .5em;text-align:right}caption{text-align:left;font-style:italic}"
            "img{max-width:100%}</style></head><body>" + "\n".join(body) + "</body></html>\n")
    into = out_dir if into is None else into
    md_path, html_path = into / "report.md", into / "index.html"
    write_bytes_atomic("\n".join(md).encode(), md_path)
    write_bytes_atomic(page.encode(), html_path)
    return md_path, html_path
