"""Our PPO against Stable-Baselines3's PPO on the same environment, in one run.

Both train on the escape environment with the same training reward (PPOConfig's weights), the same
actor and critic sizes (ReLU), the same rollout (64 environments x 64 steps per update), epochs,
minibatch size, gamma, lambda, clip range, gradient clipping, initial log-std, and eq. 14's learning
rate schedule (SB3 takes it as a function of the remaining progress). SB3 steps the environment
through the Gymnasium face (`gymnasium.make("evade/Escape-v0")` in a DummyVecEnv), as an SB3 user
would; ours runs the functional core inside its compiled training loop. Torch runs one thread.

For MLP 64x2 and 256x3 it reports env-steps/s of each (median over the timed chunks for ours, the
whole `learn` for SB3), their ratio, and the deterministic evaluation outcome of each after the same
step budget. Run: `.venv/bin/python benchmarks/bench_ppo.py [--steps N]`.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parent))

import evade  # noqa: E402,F401
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from _common import machine_info, peak_rss_mib, report  # noqa: E402
from evade.engagement.scenario import build_scenario  # noqa: E402
from evade.environment.env import EscapeEnv, reward_params  # noqa: E402
from evade.environment.gym import EscapeGymEnv  # noqa: E402
from evade.learners.flight import evaluate_params  # noqa: E402
from evade.learners.ppo import PPO, PPOConfig, LearningRateSchedule  # noqa: E402

ARCHS = {"64x2": (64, 64), "256x3": (256, 256, 256)}
LR0, K = 1e-3, 2.0


def ours(scenario, arch, steps: int, chunk_updates: int) -> dict:
    config = PPOConfig(arch=arch, total_steps=steps)
    env = EscapeEnv()
    learner = PPO(config, env)
    params = env.default_params(scenario)
    schedule = LearningRateSchedule(jnp.float32(LR0), jnp.float32(K))
    ts = learner.init(jax.random.PRNGKey(0), params, schedule)
    chunk = jax.jit(learner.train_chunk, static_argnums=3)
    t0 = time.perf_counter()
    jax.block_until_ready(chunk(ts, params, schedule, chunk_updates))  # compile (state discarded)
    compile_s = time.perf_counter() - t0
    rates = []
    t_all = time.perf_counter()
    while int(ts.update) < config.num_updates:
        t0 = time.perf_counter()
        ts, _ = chunk(ts, params, schedule, chunk_updates)
        jax.block_until_ready(ts.params)
        rates.append(chunk_updates * config.batch_size / (time.perf_counter() - t0))
    wall = time.perf_counter() - t_all
    info = evaluate_params(learner, scenario, ts.params, ts.obs_norm)
    o = {k: float(info[k]) for k in ("evasion_distance_m", "residual_velocity_mps")}
    o["escaped"] = bool(info["escaped"])
    return {"steps": int(ts.update) * config.batch_size, "steps_per_s": statistics.median(rates),
            "wall_s": round(wall, 2), "compile_s": round(compile_s, 2), "outcome": o}


def sb3(scenario, arch, steps: int) -> dict:
    import torch
    from stable_baselines3 import PPO as SB3PPO
    from stable_baselines3.common.vec_env import DummyVecEnv

    torch.set_num_threads(1)
    c = PPOConfig(arch=arch, total_steps=steps)
    reward = reward_params(c.final_weight, c.pe_weight, c.pv_weight, c.pv_mode, discount=c.gamma)
    venv = DummyVecEnv([lambda: EscapeGymEnv(scenario, reward=reward) for _ in range(c.num_envs)])
    model = SB3PPO(
        "MlpPolicy", venv, n_steps=c.rollout_steps, batch_size=c.batch_size // c.minibatches, n_epochs=c.epochs,
        gamma=c.gamma, gae_lambda=c.gae_lambda, clip_range=c.clip_eps, ent_coef=c.ent_coef, vf_coef=c.vf_coef,
        max_grad_norm=c.max_grad_norm, learning_rate=lambda progress: LR0 * progress**K, seed=0, device="cpu",
        policy_kwargs=dict(net_arch=dict(pi=list(arch), vf=list(arch)), activation_fn=torch.nn.ReLU,
                           log_std_init=c.init_log_std),
    )
    t0 = time.perf_counter()
    model.learn(total_timesteps=steps)
    wall = time.perf_counter() - t0
    env = EscapeGymEnv(scenario, reward=reward)
    obs, _ = env.reset(seed=0)
    done, info = False, {}
    while not done:
        action, _ = model.predict(obs, deterministic=True)
        obs, _, terminated, truncated, info = env.step(action)
        done = terminated or truncated
    o = {k: float(info[k]) for k in ("evasion_distance_m", "residual_velocity_mps")}
    o["escaped"] = bool(info["escaped"])
    return {"steps": int(model.num_timesteps), "steps_per_s": model.num_timesteps / wall, "wall_s": round(wall, 2),
            "outcome": o}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=131_072, help="environment steps per learner and architecture")
    ap.add_argument("--chunk-updates", type=int, default=4, help="updates per timed chunk of ours")
    args = ap.parse_args()
    if args.steps < 4096 * args.chunk_updates:
        ap.error(f"--steps must be at least {4096 * args.chunk_updates} (one timed chunk)")
    scenario = build_scenario()
    results = {}
    for name, arch in ARCHS.items():
        print(f"{name}: ours ...", file=sys.stderr, flush=True)
        a = ours(scenario, arch, args.steps, args.chunk_updates)
        print(f"{name}: ours {a['steps_per_s']:,.0f} steps/s; SB3 ...", file=sys.stderr, flush=True)
        b = sb3(scenario, arch, args.steps)
        print(f"{name}: SB3 {b['steps_per_s']:,.0f} steps/s", file=sys.stderr, flush=True)
        results[name] = {"ours": a, "sb3": b, "ratio": a["steps_per_s"] / b["steps_per_s"]}
    report("bench_ppo", {
        "benchmark": "bench_ppo",
        "machine": machine_info(),
        "torch_threads": 1,
        "budget_steps": args.steps,
        "results": results,
        "peak_rss_mib": peak_rss_mib(),
        "ppo_steps_per_s": {n: round(r["ours"]["steps_per_s"]) for n, r in results.items()},
        "sb3_steps_per_s": {n: round(r["sb3"]["steps_per_s"], 1) for n, r in results.items()},
    })


if __name__ == "__main__":
    main()
