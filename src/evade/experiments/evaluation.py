"""Flying a trained agent: load it from a run directory or checkpoint, and fly the deterministic
policy (the mean action) through one engagement, recorded like `simulate.fly`."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from evade.engagement.config import ScenarioConfig
from evade.engagement.scenario import Scenario, build_scenario
from evade.engagement.simulate import Outcome, Trajectory, outcome_dict
from evade.environment.env import EscapeEnv
from evade.learners import checkpoint as ckpt
from evade.learners.ppo import PPO, PPOConfig, Schedule


@dataclass
class Agent:
    learner: PPO
    params: dict
    obs_norm: object
    scenario: Scenario
    meta: dict
    path: Path


def load_agent(path: str | Path) -> Agent:
    path = ckpt.resolve(path)
    meta, _ = ckpt.read_meta(path)
    run = meta.get("run", {})
    if run.get("algo") != "ppo":
        raise ckpt.CheckpointError(f"{path}: unknown algorithm {run.get('algo')!r}")
    cfg_dict = dict(run["config"])
    cfg_dict["arch"] = tuple(cfg_dict["arch"])
    config = PPOConfig(**cfg_dict)
    scenario = build_scenario(ScenarioConfig.from_dict(run["scenario"]))
    env = EscapeEnv()
    learner = PPO(config, env)
    schedule = Schedule(jnp.float32(run["lr0"]), jnp.float32(run["k"]))
    template = jax.jit(learner.init)(jax.random.PRNGKey(run["seed"]), env.default_params(scenario), schedule)
    ts, meta = ckpt.restore(path, template)
    return Agent(learner, ts.params, ts.obs_norm, scenario, meta, path)


def fly_agent(agent: Agent) -> Trajectory:
    """One engagement under the deterministic policy, without the virtual engagement (no reward is
    needed), recorded from t_0 to its end."""
    env = agent.learner.env
    scenario = agent.scenario
    env_params = env.default_params(scenario)
    n = scenario.config.max_steps

    @jax.jit
    def run(params, norm):
        obs, state = env.reset(jax.random.PRNGKey(0), env_params)

        def one(carry, _):
            obs, state, info_last = carry
            action = agent.learner.act(params, norm, obs)
            obs2, state2, _, terminated, truncated, info = env.step(jax.random.PRNGKey(0), state, action, env_params,
                                                                    False)
            keep = state.done
            state2 = jax.tree_util.tree_map(lambda a, b: jnp.where(keep, a, b), state, state2)
            obs2 = jnp.where(keep, obs, obs2)
            info_out = {k: jnp.where(keep, info_last[k], info[k]) for k in info_last}
            return (obs2, state2, info_out), state2.engagement

        _, _, _, _, _, info0 = env.step(jax.random.PRNGKey(0), state, jnp.zeros(2), env_params, False)
        info0 = {k: jnp.zeros_like(v) for k, v in info0.items() if not k.startswith(("prospective", "reward"))}
        (_, _, info), states = jax.lax.scan(one, (obs, state, info0), None, n)
        return state.engagement, states, info

    initial, states, info = run(agent.params, agent.obs_norm)
    result = outcome_dict(Outcome(**{k: info[k] for k in Outcome._fields}))
    last = int(round(result["time_s"] / scenario.config.simulation.dt_s))
    states = jax.tree_util.tree_map(
        lambda first, rest: np.concatenate([np.asarray(first)[None], np.asarray(rest)])[: last + 1], initial, states)
    return Trajectory(np.arange(last + 1) * scenario.config.simulation.dt_s, states, result)
