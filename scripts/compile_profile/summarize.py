"""Summarise a compile log of scripts/compile_profile/sitecustomize.py: the compile seconds per test
file, per program name (with the tests that compiled it) and the programs compiled more than once.

    python scripts/compile_profile/summarize.py LOG.jsonl [--top N]
"""

import argparse
import collections
import json


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("log")
    p.add_argument("--top", type=int, default=15, help="rows per table (default: 15)")
    a = p.parse_args()
    rows = [json.loads(line) for line in open(a.log)]
    misses = [r for r in rows if r["kind"] == "miss"]
    test = lambda r: r["test"].split(" ")[0] or "(outside a test)"  # noqa: E731
    total = sum(r["dur"] for r in misses)
    print(f"{len(misses)} compiles, {total:.1f} s; {sum(r['kind'] == 'hit' for r in rows)} cache hits; "
          f"{len({r['pid'] for r in rows})} processes")
    by_file = collections.Counter()
    for r in misses:
        by_file[test(r).split("::")[0]] += r["dur"]
    print("\n| test file | compile (s) |\n|---|---:|")
    for name, s in by_file.most_common(a.top):
        print(f"| {name} | {s:.1f} |")
    by_name = collections.defaultdict(list)
    for r in misses:
        by_name[r["name"]].append(r)
    print("\n| program | compiles | compile (s) | tests that compiled it |\n|---|---:|---:|---|")
    for name, rs in sorted(by_name.items(), key=lambda kv: -sum(r["dur"] for r in kv[1]))[: a.top]:
        tests = collections.Counter(test(r).split("::")[-1] for r in rs)
        print(f"| {name} | {len(rs)} | {sum(r['dur'] for r in rs):.1f} | "
              + ", ".join(f"{t} ({n})" if n > 1 else t for t, n in tests.most_common(4)) + " |")
    keys = collections.Counter(r["key"] for r in misses)
    again = [r for r in misses if keys[r["key"]] > 1]
    print(f"\nprograms compiled more than once (the same cache key): {len({r['key'] for r in again})}, "
          f"{sum(r['dur'] for r in again):.1f} s in all")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
