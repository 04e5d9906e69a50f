"""The cost of the open-loop optimiser's two programs (evade.engagement.optimize) against the batch
size: the augmented Lagrangian's gradient through the 1800-step differentiable engagement
(`loss_and_grad`) and the forward flight alone (`fly_rates_batch`), per start. These fix what a
per-engagement optimum over a family of engagements can cost (issue 15, `evade escapability`: 256
engagements in at most 15 minutes on this machine).
Run: `.venv/bin/python benchmarks/bench_optimizer.py [--quick]`.

Measured, on the scenario's engagement, random starts (`random_starts`, seed 0), the CLI's
horizon (1800 steps) and segments (60 steps):
- `compile_s`: the first call (trace and XLA compile; the persistent cache is off for this run);
- `grad_s` and `forward_s`: the median of the next calls, wall clock; `*_ms_per_start` the same per
  start of the batch;
- `study`: the gradients per engagement that 15 minutes buy for 256 engagements at the cheapest
  batch's per-start cost (the forward passes of a population method likewise). Batches above 256
  cost more per start here (1024: 32 ms per gradient against 21.7 ms at 256, measured 2026-12-17),
  so the default stops at 256.
The load average is recorded: other work on the machine slows every number.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
os.environ.setdefault("EVADE_JAX_CACHE", "off")  # compile times are part of what is measured

import evade  # noqa: E402,F401  (first: it gives XLA one device per core before jax starts)
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from _common import machine_info, peak_rss_mib, report  # noqa: E402
from evade.engagement import optimize as opt  # noqa: E402
from evade.engagement.scenario import build_scenario  # noqa: E402

STUDY_ENGAGEMENTS = 256
STUDY_BUDGET_S = 15 * 60


def _timed(fn, repeats: int) -> tuple[float, float]:
    """(first call, median of the next `repeats` calls) in seconds, each until its result is ready."""
    t = time.perf_counter()
    jax.block_until_ready(fn())
    first = time.perf_counter() - t
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t)
    return first, statistics.median(times)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="batches of 8 and 64 only, 2 repeats")
    args = ap.parse_args(argv)
    batches, repeats = ((8, 64), 2) if args.quick else ((8, 64, 256), 3)
    scenario = build_scenario()
    p, s0 = scenario.params, scenario.initial_state
    config = opt.OptimizeConfig()
    problem = opt.problem_of(p, config)
    rows = []
    for b in batches:
        rates = opt.random_starts(jax.random.PRNGKey(0), b, config.horizon_steps)
        lam = jnp.tile(jnp.asarray([config.initial_multiplier, 0.0]), (b, 1))
        c_grad, grad_s = _timed(lambda: opt.loss_and_grad(p, s0, problem, rates, lam,
                                                          segment_steps=config.segment_steps), repeats)
        c_fwd, fwd_s = _timed(lambda: opt.fly_rates_batch(p, s0, rates, segment_steps=config.segment_steps), repeats)
        rows.append({"batch": b, "compile_grad_s": round(c_grad - grad_s, 2), "grad_s": round(grad_s, 4),
                     "grad_ms_per_start": round(1e3 * grad_s / b, 3), "compile_forward_s": round(c_fwd - fwd_s, 2),
                     "forward_s": round(fwd_s, 4), "forward_ms_per_start": round(1e3 * fwd_s / b, 3),
                     "grad_over_forward": round(grad_s / fwd_s, 2)})
        print(rows[-1], flush=True)
    grad = min(rows, key=lambda r: r["grad_ms_per_start"])
    fwd = min(rows, key=lambda r: r["forward_ms_per_start"])
    per_engagement_s = STUDY_BUDGET_S / STUDY_ENGAGEMENTS
    study = {"engagements": STUDY_ENGAGEMENTS, "budget_s": STUDY_BUDGET_S,
             "gradients_per_engagement": int(per_engagement_s / (grad["grad_ms_per_start"] / 1e3)),
             "gradient_batch": grad["batch"],
             "forward_flights_per_engagement": int(per_engagement_s / (fwd["forward_ms_per_start"] / 1e3)),
             "forward_batch": fwd["batch"]}
    report("bench_optimizer", {"machine": machine_info(), "load_average": os.getloadavg(),
                               "horizon_steps": config.horizon_steps, "segment_steps": config.segment_steps,
                               "rows": rows, "study": study, "peak_rss_mib": round(peak_rss_mib(), 1)})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
