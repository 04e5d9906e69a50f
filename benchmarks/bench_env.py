"""Environment steps per second: the functional core batched at 1, 256 and 4096 environments, with and
without the virtual engagement, and the Gymnasium wrapper stepped one environment at a time from
Python. Run: `.venv/bin/python benchmarks/bench_env.py [--quick]`.

The batched core runs `step_autoreset` under vmap inside one compiled lax.scan with random actions.
With the virtual engagement (default VirtualConfig: Heun at the simulation's dt, re-flown every
refresh_every agent steps), the cost of a step depends on how much of the engagement is left, so the
batch is first run `--warmup` steps without it (random actions), to mid-episode, and then measured.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import evade  # noqa: E402,F401
import gymnasium  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from _common import machine_info, peak_rss_mib, report  # noqa: E402
from evade.engagement.scenario import build_scenario  # noqa: E402
from evade.engagement.simulate import shard_batch  # noqa: E402
from evade.environment.env import EscapeEnv  # noqa: E402


def make_rollout(env: EscapeEnv, n_envs: int, n_steps: int, lookahead: bool):
    """A compiled rollout of n_steps auto-resetting steps of a batch, random actions."""
    batched_step = jax.vmap(env.step_autoreset, in_axes=(0, 0, 0, None, None))

    @jax.jit
    def rollout(key, state, params):
        def one_step(carry, t):
            key, state = carry
            key, k_act, k_env = jax.random.split(key, 3)
            actions = jax.random.uniform(k_act, (n_envs, 2), minval=-1.0, maxval=1.0)
            refresh = env.refresh_due(t) if lookahead else jnp.asarray(False)
            _, state, reward, *_ = batched_step(jax.random.split(k_env, n_envs), state, actions, params, refresh)
            return (key, state), reward.sum()

        (key, state), rewards = jax.lax.scan(one_step, (key, state), jnp.arange(1, n_steps + 1))
        return key, state, rewards.sum()

    return rollout


def time_batched(env, params, n_envs, n_steps, lookahead, warmup, repeats):
    key = jax.random.PRNGKey(0)
    _, state = jax.vmap(env.reset, in_axes=(0, None))(jax.random.split(key, n_envs), params)
    state = shard_batch(state, n_envs)  # both cores, for batches large enough to gain from it
    params = shard_batch(params, n_envs)
    if warmup:
        key, state, _ = jax.block_until_ready(make_rollout(env, n_envs, warmup, False)(key, state, params))
    run = make_rollout(env, n_envs, n_steps, lookahead)
    jax.block_until_ready(run(key, state, params))  # compile
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(run(key, state, params))
        times.append(time.perf_counter() - t0)
    return n_envs * n_steps / statistics.median(times)


def time_gym(n_steps: int) -> float:
    env = gymnasium.make("evade/Escape-v0")
    rng = np.random.default_rng(0)
    env.reset(seed=0)
    env.step(np.zeros(2))  # compile
    t0 = time.perf_counter()
    for _ in range(n_steps):
        _, _, terminated, truncated, _ = env.step(rng.uniform(-1, 1, 2))
        if terminated or truncated:
            env.reset()
    return n_steps / (time.perf_counter() - t0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true", help="fewer steps (a smoke run)")
    parser.add_argument("--warmup", type=int, default=600)
    args = parser.parse_args()
    steps_plain, steps_look, repeats = (100, 20, 1) if args.quick else (1000, 100, 3)

    scenario = build_scenario()
    env = EscapeEnv()
    params = env.default_params(scenario)
    result = {"benchmark": "bench_env", "virtual": repr(env.virtual), "warmup_steps": args.warmup}
    for n in (1, 256, 4096):
        for lookahead in (False, True):
            rate = time_batched(env, params, n, steps_look if lookahead else steps_plain, lookahead,
                                args.warmup if lookahead else 0, repeats)
            key = f"batch_{n}_{'lookahead' if lookahead else 'plain'}_steps_per_s"
            result[key] = rate
            print(f"{key}: {rate:,.0f}", file=sys.stderr)
    result["env_steps_per_s"] = result["batch_4096_plain_steps_per_s"]
    result["env_steps_per_s_lookahead"] = result["batch_4096_lookahead_steps_per_s"]
    result["gym_loop_steps_per_s"] = time_gym(200 if args.quick else 2000)
    result["batched_over_gym_loop"] = result["env_steps_per_s"] / result["gym_loop_steps_per_s"]
    result["peak_rss_mib"] = peak_rss_mib()
    result["goals"] = {"env_steps_per_s": 1e6, "env_steps_per_s_lookahead": 5e4}
    result["machine"] = machine_info()
    print(f"gym loop: {result['gym_loop_steps_per_s']:,.0f} steps/s", file=sys.stderr)
    report("bench_env", result)


if __name__ == "__main__":
    main()
