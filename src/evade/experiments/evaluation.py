"""Flying a trained agent: load it from a run directory or checkpoint, and fly the deterministic
policy (the mean action) through one engagement, recorded like `simulate.fly`."""

from __future__ import annotations

from dataclasses import dataclass
from functools import partial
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


@partial(jax.jit, static_argnums=(0, 4))
def _fly(learner: PPO, env_params, params, norm, n_steps: int):
    """The deterministic policy through one engagement, frozen after its end; compiled once per
    learner configuration."""
    env = learner.env
    obs, state = env.reset(jax.random.PRNGKey(0), env_params)
    key = jax.random.PRNGKey(0)
    _, _, _, _, _, info0 = env.step(key, state, jnp.zeros(2), env_params, False)
    info0 = {k: jnp.zeros_like(info0[k]) for k in Outcome._fields}

    def one(carry, _):
        obs, state, info_last = carry
        obs2, state2, _, _, _, info = env.step(key, state, learner.act(params, norm, obs), env_params, False)
        keep = state.done
        state2 = jax.tree_util.tree_map(lambda a, b: jnp.where(keep, a, b), state, state2)
        obs2 = jnp.where(keep, obs, obs2)
        info_out = {k: jnp.where(keep, info_last[k], info[k]) for k in info_last}
        return (obs2, state2, info_out), state2.engagement

    (_, _, info), states = jax.lax.scan(one, (obs, state, info0), None, n_steps)
    return state.engagement, states, info


def fly_agent(agent: Agent) -> Trajectory:
    """One engagement under the deterministic policy (the mean action), without the virtual
    engagement (no reward is needed), recorded from t_0 to its end."""
    scenario = agent.scenario
    env_params = agent.learner.env.default_params(scenario)
    initial, states, info = _fly(agent.learner, env_params, agent.params, agent.obs_norm, scenario.config.max_steps)
    result = outcome_dict(Outcome(**{k: info[k] for k in Outcome._fields}))
    last = int(round(result["time_s"] / scenario.config.simulation.dt_s))
    states = jax.tree_util.tree_map(
        lambda first, rest: np.concatenate([np.asarray(first)[None], np.asarray(rest)])[: last + 1], initial, states)
    return Trajectory(np.arange(last + 1) * scenario.config.simulation.dt_s, states, result)
