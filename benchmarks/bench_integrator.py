"""Compile and run time of the engagement's integrator in its two forms, in one process: RK4's stages
written out (four traced derivatives a step, the textbook form) against evade's, whose stages after
the first run in a `lax.scan` (one traced derivative). Run:
`.venv/bin/python benchmarks/bench_integrator.py [--repeats N]`.

Two programs of the kinds the suite and the studies compile most:
- a flight: a batch of engagements, each with its own held commands, `steps` steps of `dynamics.step`;
- a gradient: reverse mode through such a flight, d(final distance)/d(commands) (the optimiser's kind).
Both forms' outputs are compared per engagement (the two agree to rounding, which the gradients of
engagements that end close to the pursuer amplify).
Compile time is `lower` + `compile` of a fresh `jax.jit` (the persistent cache is off here); run time is
the median over repeats after a warm-up.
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
from evade.engagement import dynamics as dyn  # noqa: E402
from evade.engagement.scenario import build_scenario  # noqa: E402
from evade.physics import integrate  # noqa: E402


def unrolled_rk4(f, y, dt):
    """The textbook classical RK4 step, each stage written out (the baseline)."""
    tm = jax.tree_util.tree_map
    k1 = f(y)
    k2 = f(tm(lambda yi, a: yi + 0.5 * dt * a, y, k1))
    k3 = f(tm(lambda yi, a: yi + 0.5 * dt * a, y, k2))
    k4 = f(tm(lambda yi, a: yi + dt * a, y, k3))
    return tm(lambda yi, a, b, c, d: yi + dt / 6.0 * (a + 2.0 * b + 2.0 * c + d), y, k1, k2, k3, k4), k1


def programs(scenario, integrator, steps: int):
    p, s0 = scenario.params, scenario.initial_state

    def fly(cmd):
        def body(state, _):
            nxt, _ = dyn.step(p, state, cmd, integrator)
            return nxt, None

        return dyn.distance_m(jax.lax.scan(body, s0, None, steps)[0])

    return jax.vmap(fly), jax.vmap(jax.grad(fly))


def measure(fn, args, repeats: int) -> dict:
    jitted = jax.jit(fn)
    t0 = time.perf_counter()
    compiled = jitted.lower(*args).compile()
    compile_s = time.perf_counter() - t0
    out = jax.block_until_ready(compiled(*args))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        times.append(time.perf_counter() - t0)
    return {"compile_s": compile_s, "run_ms": 1e3 * statistics.median(times), "out": np.asarray(out)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--steps", type=int, default=1000)
    args = parser.parse_args()
    jax.config.update("jax_enable_compilation_cache", False)  # every compile is a real one
    scenario = build_scenario()
    rng = np.random.default_rng(0)
    cmd = jnp.radians(jnp.asarray(np.stack([rng.uniform(-4, 16, args.batch), rng.uniform(-60, 60, args.batch)], 1)))
    result = {"benchmark": "bench_integrator", "batch": args.batch, "steps": args.steps}
    outs = {}
    for form, integrator in (("unrolled", unrolled_rk4), ("scanned", integrate.rk4_step)):
        fly, grad = programs(scenario, integrator, args.steps)
        for kind, fn, reps in (("flight", fly, args.repeats), ("gradient", grad, max(args.repeats // 2, 1))):
            m = measure(fn, (cmd,), reps)
            outs[(form, kind)] = m.pop("out")
            for k, v in m.items():
                result[f"{kind}_{form}_{k}"] = v
            print(f"{kind:8s} {form:8s} compile {m['compile_s']:6.2f} s, run {m['run_ms']:8.1f} ms", file=sys.stderr)
    for kind in ("flight", "gradient"):
        result[f"{kind}_compile_ratio"] = result[f"{kind}_unrolled_compile_s"] / result[f"{kind}_scanned_compile_s"]
        result[f"{kind}_run_ratio"] = result[f"{kind}_unrolled_run_ms"] / result[f"{kind}_scanned_run_ms"]
        a, b = outs[("scanned", kind)], outs[("unrolled", kind)]
        # Per engagement, the difference relative to the unrolled form's value (its gradient's norm):
        # near the pursuer the LOS rate grows without bound and the gradients amplify rounding.
        rel = np.linalg.norm((a - b).reshape(len(b), -1), axis=1) / np.linalg.norm(b.reshape(len(b), -1), axis=1)
        result[f"{kind}_relative_difference_median"] = float(np.median(rel))
        result[f"{kind}_relative_difference_max"] = float(np.max(rel))
    result["peak_rss_mib"] = peak_rss_mib()
    result["machine"] = machine_info()
    report("bench_integrator", result)


if __name__ == "__main__":
    main()
