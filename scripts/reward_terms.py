"""The training reward of an agent's deterministic flight, term by term, and around it.

    python scripts/reward_terms.py RUN [RUN ...] [--pull EPS [EPS ...]]

For each agent (a run's --out directory or its checkpoint), flies its deterministic policy through
the scenario's engagement in the environment it trained in (its reward weights, R_pv's form and, in
the lagrange mode, its final multiplier and annealed weights), records its actions, and replays them
open loop with the angle-of-attack-rate action (action 0) scaled by 1 + EPS for each EPS (default:
0 alone, the flight itself): a one-parameter family of flights that pull harder (EPS > 0) or less.
Prints one JSON line per agent and EPS: the outcome, and each term's sum (R_f, R_pe, R_pv, already
weighted) both plain and discounted at the learner's gamma, the return PPO credits.
docs/training.md uses it to show which term pays what along a flight, and which way the return rises.
"""

import argparse
import json

import evade  # noqa: F401  (sets jax's precision before jax is imported)
import jax
import jax.numpy as jnp
import numpy as np

from evade.learners.checkpoint import CheckpointError
from evade.learners.registry import load_agent

TERMS = {"final": "reward_final", "pe": "reward_pe", "pv": "reward_pv"}


def reward_terms(path: str, pulls=(0.0,)) -> list[dict]:
    agent = load_agent(path)
    learner, c = agent.learner, agent.learner.config
    multiplier = agent.params.get("multiplier") if isinstance(agent.params, dict) else None
    # After the run's last update: the annealed weights (final_pe_weight, final_ramp_m) are the final ones.
    params = learner.training_params(learner.env.default_params(agent.scenario), c.num_updates, multiplier)
    rp = params.reward
    weights = {"final": float(rp.final_weight), "pe": float(rp.pe_weight), "pv": float(rp.pv_weight)}
    key = jax.random.PRNGKey(0)  # the scenario's engagement, as `evade evaluate` flies it
    obs0, state0 = learner.env.reset(key, params)
    act = jax.jit(lambda obs: learner.act(agent.params, agent.obs_norm, obs))
    step = jax.jit(lambda state, action: learner.env.step(key, state, action, params))
    max_steps = agent.scenario.config.max_steps

    obs, state, actions = obs0, state0, []
    for _ in range(max_steps):
        actions.append(np.asarray(act(obs)))
        obs, state, _, terminated, truncated, _ = step(state, actions[-1])
        if bool(terminated) or bool(truncated):
            break
    actions = np.array(actions)

    rows = []
    for pull in pulls:
        flown = actions.copy()
        flown[:, 0] *= 1.0 + pull
        state, plain, discounted = state0, dict.fromkeys(TERMS, 0.0), dict.fromkeys(TERMS, 0.0)
        for t in range(max_steps):  # past the recorded flight, its last action is held
            _, state, _, terminated, truncated, info = step(state, jnp.asarray(flown[min(t, len(flown) - 1)]))
            for name, info_key in TERMS.items():
                value = weights[name] * float(info[info_key])
                plain[name] += value
                discounted[name] += c.gamma**t * value
            if bool(terminated) or bool(truncated):
                break
        rows.append({"agent": str(path), "pull": pull, "multiplier": None if multiplier is None else float(multiplier),
                     "evasion_distance_m": round(float(info["evasion_distance_m"]), 4),
                     "residual_velocity_mps": round(float(info["residual_velocity_mps"]), 4),
                     "escaped": bool(info["escaped"]), "steps": t + 1, "gamma": c.gamma,
                     "sum": {k: round(v, 2) for k, v in plain.items()},
                     "discounted_sum": {k: round(v, 2) for k, v in discounted.items()},
                     "discounted_return": round(sum(discounted.values()), 2)})
    return rows


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.strip().splitlines()[0])
    parser.add_argument("agents", nargs="+", metavar="RUN")
    parser.add_argument("--pull", nargs="+", type=float, default=[0.0], metavar="EPS",
                        help="scale the angle-of-attack-rate action by 1 + EPS (default: 0)")
    args = parser.parse_args()
    for path in args.agents:
        try:
            rows = reward_terms(path, args.pull)
        except CheckpointError as e:
            parser.error(str(e))
        for row in rows:
            print(json.dumps(row), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
