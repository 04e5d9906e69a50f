"""The report of `evade reproduce`: REPORT.md from the stages' records, and report.html, the same
rendered by a small Markdown-to-HTML converter of its own (headings, lists, pipe tables, images,
paragraphs) with every figure embedded, so the HTML stands alone.

`summary` is the object `reproduce` builds: {"preset", "budgets", "machine", "versions", "scenario",
"stages": {name: record}}, a stage record holding "status", "wall_s", optionally "headline"
{"note"} and "sections" [(title, [paths relative to out: .md tables, .png figures])].
"""

from __future__ import annotations

import base64
import html
import json
import os
import platform
import re
from pathlib import Path

import evade
from evade.files import atomic_write


def cpu_model() -> str:
    """The CPU's model name (/proc/cpuinfo on Linux, else what `platform` knows)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor()


def machine() -> str:
    """The CPU model, its core count and the OS, for the run summary."""
    return f"{cpu_model()}, {os.cpu_count()} cores, {platform.system()} {platform.machine()}"


def versions() -> dict:
    """The versions of evade, Python and the numerical libraries, for the run summary."""
    import flax
    import jax
    import numpy
    import optax
    import scipy

    return {"evade": evade.__version__, "python": platform.python_version(), "jax": jax.__version__,
            "flax": flax.__version__, "optax": optax.__version__, "numpy": numpy.__version__, "scipy": scipy.__version__}


def report_markdown(out: Path, summary: dict) -> str:
    """REPORT.md: the run summary (preset, budgets, machine, versions, each stage's status and wall
    time), then every finished stage's sections (its tables inlined, its figures linked; `out`-relative
    paths from the stage records' "sections")."""
    lines = ["# evade: the paper reproduced", "",
             "Hu et al., *Guidance Design for Escape Flight Vehicle Using Evolution Strategy Enhanced Deep "
             "Reinforcement Learning* (IEEE Access 2024): the paper's published numbers beside ours.", "",
             "## Run summary", "",
             f"- preset: `{summary['preset']}`; budgets: `{json.dumps(summary['budgets'])}`",
             f"- seeds: PPO seeds 0..{summary['budgets']['ppo']['seeds'] - 1}",
             f"- machine: {summary['machine']}",
             "- versions: " + ", ".join(f"{k} {v}" for k, v in summary["versions"].items()), "",
             "| stage | status | wall time (s) |", "|---|---|---|"]
    for name, rec in summary["stages"].items():
        lines.append(f"| {name} | {rec['status']} | {rec.get('wall_s', '')} |")
    lines.append("")
    for name, rec in summary["stages"].items():
        if rec.get("status") != "done":
            continue
        note = rec.get("headline", {}).get("note")
        if note:
            lines += [f"**Note ({name}):** {note}", ""]
        for title, paths in rec.get("sections", []):
            lines += [f"## {title}", ""]
            for rel in paths:
                path = out / rel
                if not path.exists():
                    continue
                if rel.endswith(".md"):
                    lines += [path.read_text().strip(), ""]
                else:
                    lines += [f"![{Path(rel).stem}]({rel})", ""]
    return "\n".join(lines) + "\n"


def md_to_html(md: str, out: Path) -> str:
    """The report's own small Markdown (headings, lists, pipe tables, images, paragraphs) as HTML,
    with every image embedded (base64), so report.html stands alone."""
    body, table = [], []

    def inline(text: str) -> str:
        text = html.escape(text)
        text = re.sub(r"`([^`]*)`", r"<code>\1</code>", text)
        text = re.sub(r"\*\*([^*]+)\*\*", r"<b>\1</b>", text)
        return re.sub(r"\*([^*]+)\*", r"<i>\1</i>", text)

    def flush_table():
        if not table:
            return
        rows = [r for r in table if not re.fullmatch(r"\|(\s*-+\s*\|)+", r.replace(":", ""))]
        cells = [[c.strip() for c in r.strip().strip("|").split("|")] for r in rows]
        out_rows = ["<tr>" + "".join(f"<th>{inline(c)}</th>" for c in cells[0]) + "</tr>"]
        out_rows += ["<tr>" + "".join(f"<td>{inline(c)}</td>" for c in r) + "</tr>" for r in cells[1:]]
        body.append("<table>" + "".join(out_rows) + "</table>")
        table.clear()

    for line in md.splitlines():
        if line.startswith("|"):
            table.append(line)
            continue
        flush_table()
        m = re.fullmatch(r"!\[([^\]]*)\]\(([^)]+)\)", line.strip())
        if m:
            data = base64.b64encode((out / m.group(2)).read_bytes()).decode()
            body.append(f'<p><img alt="{html.escape(m.group(1))}" src="data:image/png;base64,{data}"></p>')
        elif line.startswith("#"):
            level = len(line) - len(line.lstrip("#"))
            body.append(f"<h{level}>{inline(line[level:].strip())}</h{level}>")
        elif line.startswith("- "):
            body.append(f"<ul><li>{inline(line[2:])}</li></ul>")
        elif line.strip():
            body.append(f"<p>{inline(line)}</p>")
    flush_table()
    style = ("body{font-family:sans-serif;max-width:1100px;margin:2em auto;padding:0 1em}"
             "table{border-collapse:collapse;font-size:0.85em;margin:1em 0}td,th{border:1px solid #bbb;padding:2px 6px}"
             "th{background:#eee}img{max-width:100%}")
    return (f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>evade report</title><style>{style}</style>"
            f"</head><body>{''.join(body)}</body></html>\n")


def write_report(out: Path, summary: dict) -> None:
    """REPORT.md and report.html (the same, images embedded) into `out`, atomically."""
    md = report_markdown(out, summary)
    atomic_write(out / "REPORT.md", md)
    atomic_write(out / "report.html", md_to_html(md, out))
