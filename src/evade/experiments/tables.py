"""Tables as CSV and Markdown, written atomically (a temporary file, then a rename)."""

from __future__ import annotations

import csv
import io
from pathlib import Path
from typing import Sequence

from evade.files import atomic_write

__all__ = ["atomic_write", "markdown", "write_table"]


def _fmt(v) -> str:
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.6g}" if abs(v) < 1e6 else f"{v:.6e}"
    return str(v)


def markdown(header: Sequence[str], rows: Sequence[Sequence]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(_fmt(v) for v in row) + " |" for row in rows]
    return "\n".join(lines) + "\n"


def write_table(stem: Path, header: Sequence[str], rows: Sequence[Sequence], title: str = "") -> tuple[Path, Path]:
    """Write stem.csv (full precision) and stem.md (readable)."""
    stem = Path(stem)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    w.writerows(rows)
    csv_path = atomic_write(stem.with_suffix(".csv"), buf.getvalue())
    md = (f"### {title}\n\n" if title else "") + markdown(header, rows)
    md_path = atomic_write(stem.with_suffix(".md"), md)
    return csv_path, md_path
