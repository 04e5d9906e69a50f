"""Flying a trained agent: load it from a run directory or checkpoint (PPO, SAC or DDPG, by the run's
`algo`), and fly the deterministic policy (PPO's and SAC's mean action, DDPG's actor without noise)
through one engagement, recorded like `simulate.fly`."""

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
from evade.learners.common import Schedule
from evade.learners.ddpg import DDPG, DDPGConfig
from evade.learners.ppo import PPO, PPOConfig
from evade.learners.sac import SAC, SACConfig

LEARNERS = {"ppo": (PPO, PPOConfig), "sac": (SAC, SACConfig), "ddpg": (DDPG, DDPGConfig)}
"""Every learner by the `algo` name its runs record: (learner class, config class)."""


def algo_name(learner) -> str:
    for name, (cls, _) in LEARNERS.items():
        if type(learner) is cls:
            return name
    raise TypeError(f"not a known learner: {type(learner).__name__}")


def config_from_dict(algo: str, d: dict):
    """A learner's config from its `to_dict()` (lists back to tuples), with a CheckpointError that
    names the problem when it does not fit this version's config."""
    _, config_cls = LEARNERS[algo]
    d = {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}
    try:
        return config_cls(**d)
    except (TypeError, ValueError) as err:
        raise ckpt.CheckpointError(f"the run's {algo} config does not fit this version of evade: {err}") from err


@dataclass
class Agent:
    learner: PPO | SAC | DDPG
    params: dict
    obs_norm: object  # PPO's running observation statistics; None for SAC and DDPG (fixed scales)
    scenario: Scenario
    meta: dict
    path: Path

    @property
    def algo(self) -> str:
        return algo_name(self.learner)


def load_agent(path: str | Path) -> Agent:
    """A trained agent from a run directory or a checkpoint file (`checkpoint.msgpack`, `best.msgpack`)."""
    path = ckpt.resolve(path)
    meta, _ = ckpt.read_meta(path)
    run = meta.get("run", {})
    algo = run.get("algo")
    if algo not in LEARNERS:
        raise ckpt.CheckpointError(f"{path}: unknown algorithm {algo!r} (known: {', '.join(LEARNERS)})")
    config = config_from_dict(algo, run["config"])
    scenario = build_scenario(ScenarioConfig.from_dict(run["scenario"]))
    env = EscapeEnv()
    learner = LEARNERS[algo][0](config, env)
    schedule = Schedule(jnp.float32(run["lr0"]), jnp.float32(run["k"]))
    template = jax.jit(learner.init)(jax.random.PRNGKey(run["seed"]), env.default_params(scenario), schedule)
    ts, meta = ckpt.restore(path, template)
    return Agent(learner, ts.params, getattr(ts, "obs_norm", None), scenario, meta, path)


@partial(jax.jit, static_argnums=(0, 4))
def _fly(learner, env_params, params, norm, n_steps: int):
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


def outcome_rank(o: dict) -> tuple:
    """The paper's objective as an order on evaluated outcomes (problem 8): an escape (evasion distance
    over 30 m, not crashed) beats any capture, a capture beats a crash; among escapes the higher
    residual velocity, among the others the larger evasion distance."""
    escaped = bool(o["escaped"])
    return (escaped, not bool(o.get("crashed", False)),
            float(o["residual_velocity_mps"]) if escaped else float(o["evasion_distance_m"]))


def evaluate_params(learner, scenario: Scenario, params, norm, env_params=None) -> dict:
    """The deterministic policy's outcome (the `evade simulate --json` keys) from trained parameters
    (`env_params`: the scenario's, passed to save recomputing them)."""
    env_params = learner.env.default_params(scenario) if env_params is None else env_params
    _, _, info = _fly(learner, env_params, params, norm, scenario.config.max_steps)
    return outcome_dict(Outcome(**{k: info[k] for k in Outcome._fields}))
