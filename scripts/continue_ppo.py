"""Continue PPO from a run's final checkpoint with the lagrange multiplier held, at a constant rate.

    python scripts/continue_ppo.py RUN [--updates N] [--lr LR] [--multiplier MU] [--noise-hold H ...]

For each noise hold H, trains the run's own config (the lagrange mode's multiplier fixed at MU, eq.
14's rate constant at LR, a fresh Adam, fresh environments, the annealed settings at their final
values) from its final actor, critic and observation statistics for N updates, and prints the
judged policy's evasion distance / residual velocity after every 10th update. docs/training.md
uses it to ask which way PPO moves a captured policy when nothing else moves.
"""

import argparse
import dataclasses

import evade  # noqa: F401  (sets jax's precision before jax is imported)
import jax
import jax.numpy as jnp
import numpy as np

from evade.learners.checkpoint import CheckpointError
from evade.learners.config import LearningRateSchedule
from evade.learners.registry import load_agent


def continue_ppo(path: str, updates: int, lr: float, multiplier: float, hold: int) -> list[tuple[float, float]]:
    agent = load_agent(path)
    if agent.algo != "ppo" or agent.learner.config.final_mode != "lagrange":
        raise CheckpointError(f"{path}: not a PPO run in the lagrange mode (its multiplier is what is held)")
    c = dataclasses.replace(agent.learner.config, noise_hold=hold, lagrange_init=multiplier, lagrange_lr=0.0,
                            lagrange_kp=0.0, lagrange_min=min(multiplier, 0.0), lagrange_max=max(multiplier, 0.0))
    ppo = type(agent.learner)(c, agent.learner.env)
    env_params = ppo.env.default_params(agent.scenario)
    schedule = LearningRateSchedule(jnp.float32(lr), jnp.float32(0.0))  # k = 0: a constant rate
    ts = ppo.init(jax.random.PRNGKey(1), env_params, schedule)
    ts = ts._replace(params={**ts.params, "actor": agent.params["actor"], "critic": agent.params["critic"]},
                     obs_norm=agent.obs_norm, update=jnp.int32(c.num_updates))
    chunk = jax.jit(lambda ts: ppo.train_chunk(ts, env_params, schedule, 10))
    flights = []
    for _ in range(updates // 10):
        ts, metrics = chunk(ts)
        flights.append((float(np.asarray(metrics["deterministic_distance_m"])[-1]),
                        float(np.asarray(metrics["deterministic_velocity_mps"])[-1])))
    return flights


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    parser.add_argument("run", metavar="RUN")
    parser.add_argument("--updates", type=int, default=150, help="updates to train, a multiple of 10 (default 150)")
    parser.add_argument("--lr", type=float, default=5e-4, help="the constant learning rate (default 5e-4)")
    parser.add_argument("--multiplier", type=float, default=-1.0, help="mu, held (default -1), in [-1, 0.62]")
    parser.add_argument("--noise-hold", type=int, nargs="+", default=[16, 1], metavar="H",
                        help="noise holds to compare (each must divide rollout_steps; default 16 1)")
    args = parser.parse_args()
    if args.updates < 10 or args.updates % 10:
        parser.error(f"--updates {args.updates} must be a positive multiple of 10")
    if not args.lr > 0:
        parser.error(f"--lr {args.lr} must be positive")
    if not -1.0 <= args.multiplier <= 0.62:
        parser.error(f"--multiplier {args.multiplier} must be in [-1, 0.62] (every escape then pays more than "
                     "any capture)")
    for hold in args.noise_hold:
        try:
            flights = continue_ppo(args.run, args.updates, args.lr, args.multiplier, hold)
        except (CheckpointError, ValueError) as e:
            parser.error(str(e))
        print(f"{args.run} noise_hold {hold}, lr {args.lr}, mu {args.multiplier}: "
              + " ".join(f"{d:.1f}/{v:.1f}" for d, v in flights), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
