"""Per-file wall times of a test run, from the JUnit XML file that scripts/test.sh writes.

    python scripts/suite_times.py [.test-results/junit.xml]

Prints a Markdown table: each test file's tests, and the sum of their times (setup, call and
teardown: a module fixture counts in the file's first test), slowest first, with the total. Under
`--dist loadfile` a file runs on one worker, so its sum is its share of that worker's wall time.
"""

import sys
import xml.etree.ElementTree as ET
from collections import defaultdict


def per_file(path: str) -> dict[str, list[float]]:
    files: dict[str, list[float]] = defaultdict(list)
    for case in ET.parse(path).getroot().iter("testcase"):
        module = case.get("classname", "").split(".")
        name = next((f"{part}.py" for part in module if part.startswith("test_")), case.get("file") or "?")
        files[name].append(float(case.get("time") or 0.0))
    return files


def main(argv: list[str]) -> int:
    path = argv[1] if len(argv) > 1 else ".test-results/junit.xml"
    files = per_file(path)
    rows = sorted(files.items(), key=lambda kv: -sum(kv[1]))
    print("| File | Tests | Wall time (s) |\n|---|---:|---:|")
    for name, times in rows:
        print(f"| {name} | {len(times)} | {sum(times):.0f} |")
    total = [t for times in files.values() for t in times]
    print(f"| all | {len(total)} | {sum(total):.0f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv))
