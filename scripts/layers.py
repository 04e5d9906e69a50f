"""The import graph of evade by layer: physics -> engagement -> environment -> learners -> experiments
-> cli, with evade/files.py (and the package's __init__) beneath them all. Prints, per layer, its
modules' lines and the layers they import, and every import that points up (there should be none).

    .venv/bin/python scripts/layers.py [--json]

Imports are read from the source (ast: module level and inside functions alike), not executed."""

from __future__ import annotations

import ast
import json
import sys
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "src" / "evade"
LAYERS = ("base", "physics", "engagement", "environment", "learners", "experiments", "cli")


def layer_of(module: str) -> str:
    """'evade.learners.ppo' -> 'learners'; evade itself, evade.files and evade.data are the base."""
    parts = module.split(".")
    if len(parts) < 2 or parts[1] in ("files", "data"):
        return "base"
    return parts[1] if parts[1] in LAYERS else "base"


def modules() -> dict[str, Path]:
    out = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        rel = path.relative_to(PACKAGE.parent).with_suffix("")
        name = ".".join(rel.parts[:-1] if rel.name == "__init__" else rel.parts)
        out[name] = path
    return out


def imports(path: Path) -> set[str]:
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found |= {a.name for a in node.names if a.name.startswith("evade")}
        elif isinstance(node, ast.ImportFrom) and node.module and node.module.startswith("evade"):
            found.add(node.module)
    return found


def graph() -> dict:
    rows, upward = {}, []
    for name, path in modules().items():
        own = layer_of(name)
        row = rows.setdefault(own, {"modules": 0, "lines": 0, "imports": set()})
        row["modules"] += 1
        row["lines"] += len(path.read_text().splitlines())
        for target in imports(path):
            other = layer_of(target)
            if other != own:
                row["imports"].add(other)
            if LAYERS.index(other) > LAYERS.index(own):
                upward.append(f"{name} imports {target} ({own} -> {other})")
    return {"layers": {k: {**v, "imports": sorted(v["imports"], key=LAYERS.index)}
                       for k, v in sorted(rows.items(), key=lambda kv: LAYERS.index(kv[0]))},
            "upward": sorted(upward)}


def main(argv: list[str]) -> int:
    g = graph()
    if "--json" in argv:
        print(json.dumps(g, indent=1))
    else:
        print(f"{'layer':<12} {'modules':>7} {'lines':>6}  imports")
        for name, row in g["layers"].items():
            print(f"{name:<12} {row['modules']:>7} {row['lines']:>6}  {', '.join(row['imports']) or '-'}")
        print(f"imports pointing up: {len(g['upward'])}")
        for line in g["upward"]:
            print("  " + line)
    return 1 if g["upward"] else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
