"""Our SAC against Stable-Baselines3's SAC on the same environment, in one run; and the speed of our
SAC and DDPG at their defaults, projected to a 3.5M-step run.

Both SACs train on the escape environment with the same training reward (SACConfig's weights, scaled
by its reward_scale), the same parallel environments (32) and update-to-data ratio (2 gradient steps
per vector step, 1/16), minibatch (256), buffer, warm-up of uniform random actions, gamma, tau,
learning rate (constant), initial temperature 1 with the target entropy -2, actor 256x256x256 and
twin critics 256x256 (ReLU). SB3 steps the environment through the Gymnasium face (`EscapeGymEnv`
in a DummyVecEnv), as an SB3 user would; ours runs the functional core inside its compiled training
loop. Torch runs one thread. What differs: the networks' initialisation (orthogonal here, torch's
default there) and the log-std bounds ([-5, 2] here, [-20, 2] there).

Reported: env-steps/s of each over the whole budget and after the warm-up (once gradient steps run),
their ratio, and the deterministic evaluation outcome of each after the same budget; for our SAC and
DDPG, the projected wall time of a 3.5M-step run from the measured rates (the warm-up at its rate,
the rest at the learning rate). Run: `.venv/bin/python benchmarks/bench_offpolicy.py [--steps N]`.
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
from evade.learners.common import LearningRateSchedule  # noqa: E402
from evade.learners.ddpg import DDPG, DDPGConfig  # noqa: E402
from evade.learners.sac import SAC, SACConfig  # noqa: E402

PAPER_STEPS = 3_500_000
LR = {"sac": 3e-4, "ddpg": 1e-3}


def _outcome(o: dict) -> dict:
    return {"evasion_distance_m": o["evasion_distance_m"], "residual_velocity_mps": o["residual_velocity_mps"],
            "escaped": bool(o["escaped"])}


def ours(scenario, algo: str, steps: int) -> dict:
    cls, config = (SAC, SACConfig(total_steps=steps)) if algo == "sac" else (DDPG, DDPGConfig(total_steps=steps))
    env = EscapeEnv()
    learner = cls(config, env)
    params = env.default_params(scenario)
    schedule = LearningRateSchedule(jnp.float32(LR[algo]), jnp.float32(0.0))
    ts = learner.init(jax.random.PRNGKey(0), params, schedule)
    chunk = jax.jit(learner.train_chunk, static_argnums=3)
    t0 = time.perf_counter()
    jax.block_until_ready(chunk(ts, params, schedule, 1))  # compile (state discarded)
    compile_s = time.perf_counter() - t0
    warm, learning = [], []
    t_all = time.perf_counter()
    while int(ts.update) < config.num_updates:
        first_step = int(ts.update) * config.batch_size
        t0 = time.perf_counter()
        ts, _ = chunk(ts, params, schedule, 1)
        jax.block_until_ready(ts.params)
        rate = config.batch_size / (time.perf_counter() - t0)
        (learning if first_step >= config.learning_starts else warm).append(rate)
    wall = time.perf_counter() - t_all
    done = int(ts.update) * config.batch_size
    o = evaluate_params(learner, scenario, ts.params, None, params)
    warm_rate = statistics.median(warm) if warm else None
    learn_rate = statistics.median(learning) if learning else None
    projected = None
    if learn_rate:
        ls = config.learning_starts
        projected = compile_s + (ls / warm_rate if warm_rate else 0.0) + (PAPER_STEPS - ls) / learn_rate
    return {"steps": done, "steps_per_s": done / wall, "warmup_steps_per_s": warm_rate,
            "learning_steps_per_s": learn_rate, "wall_s": round(wall, 2), "compile_s": round(compile_s, 2),
            "update_to_data": config.update_to_data, "num_envs": config.num_envs,
            "projected_wall_s_3p5M": None if projected is None else round(projected, 0), "outcome": _outcome(o)}


def sb3_sac(scenario, steps: int) -> dict:
    import gymnasium
    import torch
    from stable_baselines3 import SAC as SB3SAC
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.vec_env import DummyVecEnv

    torch.set_num_threads(1)
    c = SACConfig(total_steps=steps)
    reward = reward_params(c.final_weight, c.pe_weight, c.pv_weight, c.pv_mode, discount=c.gamma)

    def make():
        return gymnasium.wrappers.TransformReward(EscapeGymEnv(scenario, reward=reward), lambda r: c.reward_scale * r)

    venv = DummyVecEnv([make for _ in range(c.num_envs)])
    model = SB3SAC(
        "MlpPolicy", venv, learning_rate=LR["sac"], buffer_size=c.buffer_size, learning_starts=c.learning_starts,
        batch_size=c.minibatch_size, tau=c.tau, gamma=c.gamma, train_freq=1, gradient_steps=c.gradient_steps,
        ent_coef=f"auto_{c.init_alpha}", target_entropy="auto", seed=0, device="cpu",
        policy_kwargs=dict(net_arch=dict(pi=list(c.arch), qf=list(c.critic_arch)), activation_fn=torch.nn.ReLU),
    )

    class Clock(BaseCallback):
        """The time at which the warm-up ends (gradient steps start)."""

        t_learn = None

        def _on_step(self) -> bool:
            if self.t_learn is None and self.num_timesteps >= c.learning_starts:
                Clock.t_learn = (time.perf_counter(), self.num_timesteps)
            return True

    t0 = time.perf_counter()
    model.learn(total_timesteps=steps, callback=Clock())
    t_end = time.perf_counter()
    wall = t_end - t0
    learn_rate = None
    if Clock.t_learn is not None and model.num_timesteps > Clock.t_learn[1]:
        learn_rate = (model.num_timesteps - Clock.t_learn[1]) / (t_end - Clock.t_learn[0])
    env = EscapeGymEnv(scenario, reward=reward)
    obs, _ = env.reset(seed=0)
    done, info = False, {}
    while not done:
        action, _ = model.predict(obs, deterministic=True)
        obs, _, terminated, truncated, info = env.step(action)
        done = terminated or truncated
    return {"steps": int(model.num_timesteps), "steps_per_s": model.num_timesteps / wall,
            "learning_steps_per_s": learn_rate, "wall_s": round(wall, 2), "outcome": _outcome(info)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=40_960, help="environment steps per learner (multiple of 4096)")
    args = ap.parse_args()
    if args.steps < 4 * 4096:
        ap.error("--steps must be at least 16384 (one timed update wholly after the 10k-step warm-up)")
    scenario = build_scenario()
    results = {}
    for algo in ("sac", "ddpg"):
        print(f"ours {algo} ...", file=sys.stderr, flush=True)
        results[f"ours_{algo}"] = ours(scenario, algo, args.steps)
        r = results[f"ours_{algo}"]
        print(f"ours {algo}: {r['steps_per_s']:,.0f} steps/s ({r['learning_steps_per_s']:,.0f} once learning); "
              f"a 3.5M-step run projected at {r['projected_wall_s_3p5M']:,.0f} s", file=sys.stderr, flush=True)
    print("SB3 sac ...", file=sys.stderr, flush=True)
    results["sb3_sac"] = sb3_sac(scenario, args.steps)
    b = results["sb3_sac"]
    print(f"SB3 sac: {b['steps_per_s']:,.0f} steps/s ({b['learning_steps_per_s'] or 0:,.0f} learning)",
          file=sys.stderr, flush=True)
    a = results["ours_sac"]
    report("bench_offpolicy", {
        "benchmark": "bench_offpolicy",
        "machine": machine_info(),
        "torch_threads": 1,
        "budget_steps": args.steps,
        "results": results,
        "sac_ratio_ours_over_sb3": a["steps_per_s"] / b["steps_per_s"],
        "sac_learning_ratio_ours_over_sb3": (a["learning_steps_per_s"] / b["learning_steps_per_s"]
                                             if b["learning_steps_per_s"] else None),
        "projected_wall_s_3p5M": {"sac": a["projected_wall_s_3p5M"], "ddpg": results["ours_ddpg"]["projected_wall_s_3p5M"]},
        "peak_rss_mib": peak_rss_mib(),
    })


if __name__ == "__main__":
    main()
