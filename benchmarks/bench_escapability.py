"""The cost and the answer of `evade escapability` (issue 15, part 1: 256 engagements in at most 15
minutes on this 2-core machine), and how often its search misses a better basin: the first block of
the sample searched again with another seed of the random starts, engagement by engagement.
Run: `.venv/bin/python benchmarks/bench_escapability.py [--samples N] [--out DIR]`.

Measured (the study's defaults, `EscapabilityConfig()`, the robustness sample of seed 1, a fresh
--out, the persistent compile cache as the CLI uses it):
- `wall_s`: the whole study, compiles included; `summary`: its headline numbers;
- `agreement`: the first block (64 engagements) with random-start seed 1 against seed 0: how many
  escapable verdicts agree, and the residual velocities' differences where both escape.
The load average is recorded: other work on the machine slows every number.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import evade  # noqa: E402,F401  (first: it gives XLA one device per core before jax starts)
import numpy as np  # noqa: E402

from _common import machine_info, peak_rss_mib, report  # noqa: E402
from evade.engagement.scenario import build_scenario  # noqa: E402
from evade.experiments import escapability as esc  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--samples", type=int, default=256)
    ap.add_argument("--out", default=None, help="the study's folder (default: a fresh temporary one)")
    args = ap.parse_args(argv)
    out = Path(args.out or tempfile.mkdtemp(prefix="escapability-"))
    scenario = build_scenario()
    t = time.perf_counter()
    main_run = esc.escapability(scenario, out / "seed0", args.samples, seed=1, log=print)
    wall = time.perf_counter() - t
    first = esc.CONFIG.block_engagements
    t = time.perf_counter()
    other = esc.escapability(scenario, out / "seed1", min(first, args.samples), seed=1,
                             config=dataclasses.replace(esc.CONFIG, seed=1), log=print)
    wall_other = time.perf_counter() - t
    a, b = main_run["rows"], other["rows"]
    n = len(b["index"])
    ea, eb = np.asarray(a["escapable"][:n], bool), np.asarray(b["escapable"], bool)
    both = ea & eb
    dv = np.asarray(b["optimal_residual_velocity_mps"])[both] - np.asarray(a["optimal_residual_velocity_mps"][:n])[both]
    agreement = {"engagements": n, "verdicts_agree": int((ea == eb).sum()), "escapable_seed0": int(ea.sum()),
                 "escapable_seed1": int(eb.sum()), "both_escapable": int(both.sum()),
                 "residual_velocity_seed1_minus_seed0_mps": {
                     "mean": float(dv.mean()) if dv.size else None,
                     "median_abs": float(np.median(np.abs(dv))) if dv.size else None,
                     "max_abs": float(np.abs(dv).max()) if dv.size else None,
                     "within_0.5": int((np.abs(dv) <= 0.5).sum()), "within_2": int((np.abs(dv) <= 2.0).sum())},
                 "wall_s": round(wall_other, 1)}
    report("bench_escapability", {"machine": machine_info(), "load_average": os.getloadavg(),
                                  "samples": args.samples, "config": dataclasses.asdict(esc.CONFIG),
                                  "wall_s": round(wall, 1), "summary": main_run["summary"], "agreement": agreement,
                                  "out": str(out), "peak_rss_mib": round(peak_rss_mib(), 1)})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
