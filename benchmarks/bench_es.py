"""Candidate evaluations per second of the ES refinement (evade.learners.es) for Table 1's 256x3
actor at population 200, the achieved GFLOP/s of its policy forward passes against this machine's
measured float32 matmul peak, and the projected time of all of Table 6 (225,000 evaluations).
Run: `.venv/bin/python benchmarks/bench_es.py [--quick] [--agent PATH]`.

The actor is a PPO actor of hidden layers 256x3 with random weights (seed 0) whose output bias is a
constant escaping manoeuvre (alpha rate 0.54 of its limit), so that its engagements last as long as a
real escape's (~1330 steps; the best PPO agents' are ~1300) and its forward passes cost what a
trained network's do. `--agent` takes a trained agent instead.

Measured:
- `evals_per_s`: whole generations of the paper's elitist search (noise drawn, 200 candidates flown,
  accepted), in the default layout (every device, `auto_chunk` candidates per chunk), wall clock.
- `gflops`: the policy forward passes' floating-point operations in those generations
  (2 x 133,632 per step per candidate) divided by their wall time: what the workload achieves.
- `forward_only_gflops`: the same forward passes alone, in the same layout.
- `peak_gflops`: a jitted float32 matmul (2048 x 2048), best of several, all cores.
- layouts: chunks of 1, 2 and 4 candidates, and one vmapped batch per device ("one batched forward
  pass per step"), each one generation.
The load average is recorded: other work on the machine slows every number.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import evade  # noqa: E402,F401  (first: it gives XLA one device per core before jax starts)
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from _common import machine_info, peak_rss_mib, report  # noqa: E402
from evade.experiments.refine import auto_chunk  # noqa: E402
from evade.learners import es  # noqa: E402

POPULATION = 200
SIGMA = 0.1
TABLE6_EVALUATIONS = 225_000
CONSTANT_ACTION = (0.54, 0.0)


def synthetic_agent():
    from evade.engagement.scenario import build_scenario
    from evade.environment.env import EscapeEnv
    from evade.learners.registry import Agent
    from evade.learners.common import LearningRateSchedule
    from evade.learners.ppo import PPO, PPOConfig

    scenario = build_scenario()
    env = EscapeEnv()
    learner = PPO(PPOConfig(arch=(256, 256, 256)), env)
    ts = learner.init(jax.random.PRNGKey(0), env.default_params(scenario),
                      LearningRateSchedule(jnp.float32(1e-3), jnp.float32(2.0)))
    out = ts.params["actor"]["params"]["MLP_0"]["Dense_3"]
    out["bias"] = jnp.asarray(CONSTANT_ACTION, jnp.float32)
    return Agent(learner, ts.params, ts.obs_norm, scenario, {}, Path("synthetic"))


def matmul_peak_gflops(n: int = 2048, repeats: int = 7) -> float:
    a = jax.random.normal(jax.random.PRNGKey(0), (n, n), jnp.float32)
    f = jax.jit(lambda x: x @ x)
    jax.block_until_ready(f(a))
    best = np.inf
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(f(a))
        best = min(best, time.perf_counter() - t0)
    return 2 * n**3 / best / 1e9


def time_generations(flight, data, actor, start_outcome, generations: int) -> dict:
    """Whole generations of the elitist search (one untimed first, for the compile)."""
    state = es.init_search(actor, start_outcome)
    key = jax.random.PRNGKey(0)
    t0 = time.perf_counter()
    state, rec = es.elitist_generation(flight, data, state, key, jnp.float32(SIGMA), POPULATION)
    jax.block_until_ready(rec)
    compile_s = time.perf_counter() - t0
    steps, wall, cpu = 0, 0.0, 0.0
    for _ in range(generations):
        t0, c0 = time.perf_counter(), time.process_time()
        state, rec = es.elitist_generation(flight, data, state, key, jnp.float32(SIGMA), POPULATION)
        jax.block_until_ready(rec)
        wall += time.perf_counter() - t0
        cpu += time.process_time() - c0
        steps += int(np.asarray(rec.outcome.steps).sum())
    evals = generations * POPULATION
    return {"chunk": flight.chunk, "devices": flight.devices, "generations": generations, "evals_per_s": evals / wall,
            "evals_per_cpu_s": evals / cpu, "candidate_steps_per_s": steps / wall, "mean_steps": steps / evals,
            "first_generation_s": compile_s, "wall_s": wall, "successes": int(state.successes)}


def forward_only_gflops(flight, data, actor, n_steps: int = 300) -> float:
    """The policy forward passes alone, in the flight's layout: per device, chunks of `chunk`
    candidates, each running n_steps forward passes on its own weights (the observation fed back)."""
    c = flight.chunk
    per_device = flight.padded(POPULATION) // flight.devices

    @jax.jit
    def run(actors, obs0):
        def chunk(block):
            members = [jax.tree_util.tree_map(lambda x, j=j: x[j], block) for j in range(c)]

            def step(obs, _):
                if c <= es.UNROLL_MAX:
                    act = jnp.stack([es.mean_action(flight.learner, data, members[j], obs[j]) for j in range(c)])
                else:
                    act = jax.vmap(lambda a, o: es.mean_action(flight.learner, data, a, o))(block, obs)
                return obs.at[:, :2].add(1e-3 * act.astype(obs.dtype)), None

            return jax.lax.scan(step, jnp.broadcast_to(obs0, (c,) + obs0.shape), None, n_steps)[0]

        blocks = jax.tree_util.tree_map(lambda x: x.reshape((per_device // c, c) + x.shape[1:]), actors)
        return jax.lax.map(chunk, blocks)

    keys = jnp.arange(per_device, dtype=jnp.int32)
    actors = jax.vmap(lambda i: es.perturb(actor, jax.random.PRNGKey(1), i, SIGMA))(keys)
    obs0 = jnp.full((8,), 0.1, jnp.float32)
    devices = jax.devices()[: flight.devices]
    placed = [(jax.device_put(actors, d), jax.device_put(obs0, d)) for d in devices]
    jax.block_until_ready([run(*p) for p in placed])
    best = np.inf
    for _ in range(3):
        t0 = time.perf_counter()
        jax.block_until_ready([run(*p) for p in placed])
        best = min(best, time.perf_counter() - t0)
    return es.policy_flops(flight.learner.config.arch) * per_device * flight.devices * n_steps / best / 1e9


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true", help="one timed generation, no other layouts (a smoke run)")
    parser.add_argument("--agent", metavar="PATH", help="a trained agent instead of the synthetic 256x3 one")
    args = parser.parse_args()

    load_start = os.getloadavg()[0]
    if args.agent:
        from evade.learners.registry import load_agent

        agent = load_agent(args.agent)
    else:
        agent = synthetic_agent()
    arch = tuple(agent.learner.config.arch)
    data = es.flight_data(agent)
    actor = agent.params["actor"]
    n_steps = agent.scenario.config.max_steps
    one = es.CandidateFlight(agent.learner, n_steps, 1, 1)
    start = jax.tree_util.tree_map(lambda x: x[0], es.fly_candidates(one, data, jax.tree_util.tree_map(
        lambda x: x[None], actor)))
    n_dev = len(jax.devices())
    default = es.CandidateFlight(agent.learner, n_steps, auto_chunk(actor), n_dev)

    peak = matmul_peak_gflops()
    print(f"matmul peak: {peak:.1f} GFLOP/s", file=sys.stderr)
    main_run = time_generations(default, data, actor, start, 1 if args.quick else 3)
    flops_per_eval = es.policy_flops(arch) * main_run["mean_steps"]
    gflops = main_run["evals_per_s"] * flops_per_eval / 1e9
    print(f"default layout (chunk {default.chunk}, {n_dev} devices): {main_run['evals_per_s']:.1f} evals/s, "
          f"{gflops:.1f} GFLOP/s of policy forward passes", file=sys.stderr)
    fwd = forward_only_gflops(default, data, actor)
    print(f"forward passes alone: {fwd:.1f} GFLOP/s", file=sys.stderr)
    layouts = [main_run]
    if not args.quick:
        for chunk in (1, 2, 4, default.padded(POPULATION) // n_dev):
            if chunk == default.chunk:
                continue
            r = time_generations(es.CandidateFlight(agent.learner, n_steps, chunk, n_dev), data, actor, start, 1)
            layouts.append(r)
            print(f"chunk {chunk}: {r['evals_per_s']:.1f} evals/s", file=sys.stderr)
    load_end = os.getloadavg()[0]
    projected = TABLE6_EVALUATIONS / main_run["evals_per_s"]
    result = {
        "benchmark": "bench_es",
        "actor": "x".join(map(str, arch)) + (f" ({args.agent})" if args.agent else " (synthetic: random weights, "
                                                                                  "constant escaping output bias)"),
        "population": POPULATION,
        "sigma": SIGMA,
        "policy_flops_per_step": es.policy_flops(arch),
        "mean_steps_per_evaluation": main_run["mean_steps"],
        "evals_per_s": main_run["evals_per_s"],
        "evals_per_cpu_s": main_run["evals_per_cpu_s"],
        "gflops": gflops,
        "forward_only_gflops": fwd,
        "peak_gflops": peak,
        "gflops_over_peak": gflops / peak,
        "layouts": layouts,
        "table6_evaluations": TABLE6_EVALUATIONS,
        "table6_projected_s": projected,
        "table6_projected_s_idle_cores": TABLE6_EVALUATIONS / (main_run["evals_per_cpu_s"] * n_dev),
        "peak_rss_mib": peak_rss_mib(),
        "load_average": [load_start, load_end],
        "goals": {"table6_s": 3600, "peak_rss_mib": 4096},
        "machine": machine_info(),
    }
    print(f"Table 6 projected: {projected:.0f} s at this rate ({result['table6_projected_s_idle_cores']:.0f} s if "
          f"every core were ours), peak {result['peak_rss_mib']:.0f} MiB; load average {load_start:.1f} -> "
          f"{load_end:.1f} on {os.cpu_count()} cores", file=sys.stderr)
    report("bench_es", result)


if __name__ == "__main__":
    main()
