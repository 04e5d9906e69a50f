"""The side-by-side of docs/robustness.md (issue 15, part 4): agents and open-loop schedules on one
held-out sample, each set beside an `evade escapability` study of the same engagements.

    .venv/bin/python benchmarks/study_reference.py --reference ESC_DIR --samples 256 --seed 1 --out DIR \
        --schedule "full pull-up=pull.json" --agent "ES (Table 6)=docs/results/agents/es_table6_best" ...

Each entry is flown as `evade robustness --agent PATH` (or `--schedule FILE`) `--samples N --seed S
--reference ESC_DIR` flies it, into DIR/<label>/ (robustness.csv, robustness_reference*.{csv,md},
reference_heatmap.png); its nominal outcome is `evade evaluate` (or `evade simulate --schedule`).
Writes DIR/side_by_side.{csv,md} and benchmarks/results/study_reference.json (machine, timings,
numbers).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import evade  # noqa: E402, F401

from _common import machine_info, report  # noqa: E402

from evade.engagement import simulate as sim  # noqa: E402
from evade.engagement.scenario import build_scenario  # noqa: E402
from evade.engagement.schedule import Schedule  # noqa: E402
from evade.experiments import escapability as esc  # noqa: E402
from evade.experiments import robustness as rb  # noqa: E402
from evade.experiments.tables import write_table  # noqa: E402
from evade.learners.flight import fly_agent  # noqa: E402
from evade.learners.registry import load_agent  # noqa: E402

HEADER = ("entry", "what", "nominal escaped", "nominal evasion distance (m)", "nominal residual velocity (m/s)",
          "escape rate", "escapable escaped", "escapable escape rate", "v_policy / v_optimal",
          "median residual velocity of escapes (m/s)", "faster than the reference", "escapes the reference missed")


def _pair(text: str) -> tuple[str, str]:
    label, sep, path = text.partition("=")
    if not sep or not label or not path:
        raise argparse.ArgumentTypeError(f"{text!r}: expected LABEL=PATH")
    return label, path


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reference", required=True, help="an `evade escapability` --out of the same sample")
    ap.add_argument("--samples", type=int, default=256)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--out", required=True)
    ap.add_argument("--agent", type=_pair, action="append", default=[], metavar="LABEL=PATH")
    ap.add_argument("--schedule", type=_pair, action="append", default=[], metavar="LABEL=FILE.json")
    args = ap.parse_args()
    out, ref = Path(args.out), Path(args.reference)
    scenario = build_scenario()
    e = scenario.config.efv
    rows, numbers, timings = [], {}, {}
    entries = [("schedule", label, path) for label, path in args.schedule] + [("agent", label, path)
                                                                              for label, path in args.agent]
    for kind, label, path in entries:
        t0 = time.perf_counter()
        sub = out / rb.safe_label(label)  # the folder reproduce's side by side gives the same label
        if kind == "schedule":
            what = Schedule.from_json(path, e.alpha_limit_deg, e.heel_limit_deg)
            nominal = sim.fly(scenario, what).outcome
        else:
            what = load_agent(path)
            nominal = fly_agent(what).outcome
        entry = esc.set_beside(scenario, sub, label, what, args.samples, args.seed, ref)
        s, against = entry["summary"], entry["reference"]
        rows.append((label, f"{kind} {path}", nominal["escaped"], nominal["evasion_distance_m"],
                     nominal["residual_velocity_mps"], s["escape_rate"],
                     f"{against['escapable_escaped']} of {against['escapable']}", against["escapable_escape_rate"],
                     against["residual_velocity_vs_optimum"], s["residual_velocity_median_mps"],
                     against["faster_than_the_reference"], against["escapes_the_reference_missed"]))
        numbers[label] = {"path": path, "kind": kind, "nominal": nominal, "summary": s,
                          **{k: against[k] for k in esc.REFERENCE_KEYS}}
        timings[label] = time.perf_counter() - t0
        print(f"{label}: escapable escape rate {against['escapable_escape_rate']:.3f}, v ratio "
              f"{against['residual_velocity_vs_optimum']:.3f} ({timings[label]:.1f} s)", flush=True)
    write_table(out / "side_by_side", HEADER, rows,
                f"Side by side on {args.samples} held-out engagements (seed {args.seed}), against {ref}")
    report("study_reference", {"machine": machine_info(), "reference": str(ref), "samples": args.samples,
                               "seed": args.seed, "wall_s": timings, "entries": numbers})


if __name__ == "__main__":
    main()
