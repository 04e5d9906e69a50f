"""Engagement steps per second: one compiled engagement, and batches of 64, 1024 and 8192 that differ
in their schedules and share one scenario's parameters. Run: `.venv/bin/python benchmarks/bench_sim.py [--repeats N]`.

Steps are the engagements' own steps (the sum of `Outcome.steps`), not the padded work a batch does
while its longest engagement finishes. Times are medians over repeats, after a warm-up that compiles.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import evade  # noqa: E402,F401  (x64 and host devices before jax is used)
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from _common import machine_info, peak_rss_mib, report  # noqa: E402
from evade.engagement import schedule as sched  # noqa: E402
from evade.engagement import simulate as sim  # noqa: E402
from evade.engagement.scenario import build_scenario  # noqa: E402

BATCHES = (64, 1024, 8192)


def random_schedules(n: int, seed: int = 0) -> sched.CommandSchedule:
    """n three-segment schedules with random switch times and targets: a realistic mix of captures
    and escapes."""
    rng = np.random.default_rng(seed)
    t = np.sort(rng.uniform(0.0, 8.0, (n, 3)), axis=1)
    return sched.CommandSchedule(
        jnp.asarray(np.ceil(t / 0.01), jnp.int32),
        jnp.radians(jnp.asarray(rng.uniform(-4.0, 16.0, (n, 3)))),
        jnp.radians(jnp.asarray(rng.uniform(-60.0, 60.0, (n, 3)))),
    )


def median_time(fn, repeats: int) -> tuple[float, object]:
    out = jax.block_until_ready(fn())  # compile
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return statistics.median(times), out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--repeats", type=int, default=7)
    args = parser.parse_args()

    scenario = build_scenario()
    p, s0 = scenario.params, scenario.initial_state
    pull_up = sched.Schedule.from_dict({"t_s": [0.0], "alpha_deg": [16.0], "heel_deg": [-0.3755]}).to_jax(0.01)
    t_single, out = median_time(lambda: sim.run(p, s0, pull_up), args.repeats * 3)
    single_steps = int(out.steps)
    result = {
        "benchmark": "bench_sim",
        "single_steps_per_s": single_steps / t_single,
        "single_engagement_steps": single_steps,
        "single_engagement_ms": 1e3 * t_single,
    }
    best = (0.0, None)
    for n in BATCHES:
        batch = (sim.broadcast(s0, n), random_schedules(n))
        # Parameters shared by the batch (one scenario), or one copy per engagement (a sweep).
        for mode, params in (("shared", p), ("per_engagement", sim.broadcast(p, n))):
            t_b, out_b = median_time(lambda: sim.fly_schedule_batch(params, *batch), args.repeats)
            steps = int(np.sum(np.asarray(out_b.steps)))
            rate = steps / t_b
            best = max(best, (rate, f"batch_{n}_{mode}"), key=lambda b: b[0])
            key = f"batch_{n}_{mode}_params"
            result[f"{key}_steps_per_s"] = rate
            result[f"{key}_ms"] = 1e3 * t_b
            print(f"batch {n:5d}, {mode:14s} params: {rate / 1e6:6.2f} M steps/s ({1e3 * t_b:.1f} ms)",
                  file=sys.stderr)
        result[f"batch_{n}_escape_fraction"] = float(np.mean(np.asarray(out_b.escaped)))
        result[f"batch_{n}_padding_fraction"] = 1.0 - steps / (n * int(np.max(np.asarray(out_b.steps))))
    result["batched_steps_per_s"], result["batched_best_case"] = best
    result["peak_rss_mib"] = peak_rss_mib()
    result["goals"] = {"single_steps_per_s": 2e5, "batched_steps_per_s": 5e6, "peak_rss_mib": 2048}
    result["machine"] = machine_info()
    print(f"single: {result['single_steps_per_s'] / 1e3:.0f} k steps/s", file=sys.stderr)
    report("bench_sim", result)


if __name__ == "__main__":
    main()
