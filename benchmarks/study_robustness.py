"""The robustness study of docs/robustness.md: agents on one held-out sample (compare_robustness), the
escape rate by factor, and an open-loop reference on the same engagements (a full pull-up, with and
without heel: which engagements a simple manoeuvre escapes, a lower bound on the escapable fraction).

    .venv/bin/python benchmarks/study_robustness.py --out DIR --samples 1024 --seed 7 \
        --agent paper=/work/runs/sweep_paper/runs/c13-s0 --agent randomized=runs/rand

Writes DIR/robustness_compare.{csv,md} (and each agent's robustness.csv), DIR/factors.md,
DIR/open_loop.md, and benchmarks/results/study_robustness.json (machine, timings, numbers).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import evade  # noqa: E402, F401

import jax  # noqa: E402
import numpy as np  # noqa: E402
from _common import machine_info, report  # noqa: E402

from evade.engagement import simulate as sim  # noqa: E402
from evade.engagement.schedule import Schedule  # noqa: E402
from evade.environment import randomize  # noqa: E402
from evade.environment.randomize import Domain  # noqa: E402
from evade.experiments import robustness as rb  # noqa: E402
from evade.experiments.tables import atomic_write, markdown  # noqa: E402

BINS = {
    "gravity_compensation": [(-0.5, 0.5, "b = 0"), (0.5, 1.5, "b = 1")],
    "nav_ratio": [(3.0, 4.0, "N' 3-4"), (4.0, 5.0, "N' 4-5"), (5.0, 6.0, "N' 5-6")],
    "pfv_lag_s": [(0.0, 0.1, "lag 0-0.1 s"), (0.1, 0.2, "lag 0.1-0.2 s"), (0.2, 0.3, "lag 0.2-0.3 s")],
    "obs_noise_std": [(0.0, 0.025, "noise 0-2.5 %"), (0.025, 0.05, "noise 2.5-5 %")],
    "range_m": [(0.0, 1833.3, "range < 1.83 km"), (1833.3, 2166.7, "range 1.83-2.17 km"),
                (2166.7, 1e9, "range > 2.17 km")],
    "aspect_deg": [(-30.0, -10.0, "aspect < -10 deg"), (-10.0, 10.0, "|aspect| < 10 deg"),
                   (10.0, 30.1, "aspect > 10 deg")],
    "heading_deg": [(-10.0, -10 / 3, "heading < -3.3 deg"), (-10 / 3, 10 / 3, "|heading| < 3.3 deg"),
                    (10 / 3, 10.1, "heading > 3.3 deg")],
    "efv_speed_mps": [(0.0, 98.064 - 10 / 3, "v_E < 94.7 m/s"), (98.064 - 10 / 3, 98.064 + 10 / 3, "v_E 94.7-101.4 m/s"),
                      (98.064 + 10 / 3, 1e9, "v_E > 101.4 m/s")],
}
OPEN_LOOP = {"hold": None, **{f"pull-up 16 deg, heel toward {h:+.0f} deg": {"t_s": [0.0], "alpha_deg": [16.0], "heel_deg": [h]}
                              for h in (0.0, 90.0, -90.0)}}
"""At the rate limit (0.01 deg per step) the heel turns 1 deg/s: within a ~15 s engagement every target
beyond 15 deg is the same flight, so the heel variants are a turn to either side."""


def factor_table(rows: dict[str, dict]) -> str:
    labels = list(rows)
    first = rows[labels[0]]
    lines = []
    for field, bins in BINS.items():
        for lo, hi, name in bins:
            m = (first[field] >= lo) & (first[field] < hi)
            lines.append([name, int(m.sum())] + [f"{np.mean(rows[k]['escaped'][m]):.2f}" for k in labels])
    return markdown(["bin", "engagements"] + labels, lines)


def open_loop(scenario, n: int, seed: int) -> tuple[dict, np.ndarray]:
    """Escape rate and residual-velocity median of each open-loop schedule on the sample's engagements
    (their pursuer and geometry; noise does not touch open-loop commands), and which engagements any
    of them escapes."""
    env, params = rb.environment(Domain(), scenario)
    batch = rb.sample(env, params, n, seed)
    eps = jax.vmap(lambda d: randomize.apply_episode(params.engagement, d, params.episode, True))(batch.states.episode)
    result, escaped = {}, []
    for name, d in OPEN_LOOP.items():
        cmd = sim.sched.hold() if d is None else Schedule.from_dict(d).to_jax(scenario.config.simulation.dt_s)
        o = sim.run_batch(eps, batch.states.engagement, sim.broadcast(cmd, n))
        e = np.asarray(o.escaped)
        v = np.asarray(o.residual_velocity_mps)[e]
        result[name] = {"escape_rate": float(e.mean()), "residual_velocity_median_mps": float(np.median(v)) if v.size else None}
        escaped.append(e)
    return result, np.any(escaped, axis=0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--agent", action="append", required=True, metavar="LABEL=PATH")
    ap.add_argument("--samples", type=int, default=1024)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--out", required=True)
    args = ap.parse_args()
    agents = dict(a.split("=", 1) for a in args.agent)
    out = Path(args.out)
    t0 = time.perf_counter()
    cmp = rb.compare_robustness(out, agents, args.samples, args.seed, log=lambda m: print(m, file=sys.stderr))
    t_compare = time.perf_counter() - t0
    rows = {label: r["rows"] for label, r in cmp["results"].items()}
    atomic_write(out / "factors.md", f"### Escape rate by factor ({args.samples} engagements, seed {args.seed})\n\n"
                 + factor_table(rows))
    scenario = rb.load_agent(next(iter(agents.values()))).scenario  # compare_robustness checked: one scenario
    t1 = time.perf_counter()
    ol, any_escape = open_loop(scenario, args.samples, args.seed)
    t_open = time.perf_counter() - t1
    paired = {label: {"agent_only": int(np.sum(r["escaped"] & ~any_escape)),
                      "open_loop_only": int(np.sum(~r["escaped"] & any_escape)),
                      "neither": int(np.sum(~r["escaped"] & ~any_escape))} for label, r in rows.items()}
    lines = [[name, f"{v['escape_rate']:.3f}", "-" if v["residual_velocity_median_mps"] is None
              else f"{v['residual_velocity_median_mps']:.2f}"] for name, v in ol.items()]
    lines.append(["any of these", f"{any_escape.mean():.3f}", "-"])
    text = (f"### Open-loop schedules on the same {args.samples} engagements\n\n"
            + markdown(["schedule", "escape rate", "residual velocity median (m/s)"], lines)
            + "\n### Each agent against them (engagements)\n\n"
            + markdown(["agent", "agent escapes, no schedule does", "a schedule escapes, the agent does not",
                        "neither"], [[k, v["agent_only"], v["open_loop_only"], v["neither"]] for k, v in paired.items()]))
    atomic_write(out / "open_loop.md", text)
    report("study_robustness", {"machine": machine_info(), "samples": args.samples, "seed": args.seed,
                                "compare_s": round(t_compare, 1), "open_loop_s": round(t_open, 1),
                                "agents": {r["label"]: {k: r[k] for k in ("escape_rate", "escapes",
                                                                          "residual_velocity_median_mps",
                                                                          "nominal_residual_velocity_mps")}
                                           for r in cmp["rows"]},
                                "open_loop": ol, "open_loop_any": float(any_escape.mean()), "paired": paired})


if __name__ == "__main__":
    main()
