"""Flying a trained agent: load it from a run directory or checkpoint (PPO, SAC or DDPG, by the run's
`algo`), and fly the deterministic policy (PPO's and SAC's mean action, DDPG's actor without noise)
through one engagement, recorded like `simulate.fly`.

A run trained over a distribution of engagements (`evade train ppo --randomize`) holds its
`randomize.Domain` in `randomization.json` beside the checkpoint: its training state has the
randomised environment's structure. Loaded, its agent flies like any other (the nominal engagement
here; `evade.experiments.robustness` for the distribution)."""

from __future__ import annotations

import json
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
from evade.environment.randomize import Domain
from evade.learners import checkpoint as ckpt
from evade.learners.common import Schedule
from evade.learners.ddpg import DDPG, DDPGConfig
from evade.learners.ppo import PPO, PPOConfig
from evade.learners.sac import SAC, SACConfig

DOMAIN_FILENAME = "randomization.json"
"""Beside a run's checkpoint: the Domain it was trained over (absent: the paper's single engagement)."""


def run_domain(run_dir: str | Path) -> Domain | None:
    """The Domain a run directory was trained over, None for the paper's single engagement."""
    path = Path(run_dir) / DOMAIN_FILENAME
    if not path.exists():
        return None
    try:
        return Domain.from_dict(json.loads(path.read_text())["domain"])
    except (OSError, KeyError, TypeError, ValueError) as err:
        raise ckpt.CheckpointError(f"{path}: not a readable randomisation domain: {err}") from err


def write_run_domain(run_dir: str | Path, domain: Domain) -> Path:
    from evade.experiments.tables import atomic_write

    return atomic_write(Path(run_dir) / DOMAIN_FILENAME, json.dumps({"domain": domain.to_dict()}, indent=1) + "\n")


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
    domain: Domain | None = None  # what it was trained over (None: the paper's single engagement)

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
    domain = run_domain(path.parent)
    env = EscapeEnv(domain=domain)  # the training environment: its state is in the checkpoint
    learner_cls = LEARNERS[algo][0]
    learner = learner_cls(config, env)
    schedule = Schedule(jnp.float32(run["lr0"]), jnp.float32(run["k"]))
    template = jax.jit(learner.init)(jax.random.PRNGKey(run["seed"]), env.default_params(scenario), schedule)
    ts, meta = ckpt.restore(path, template)
    if domain is not None:  # the agent flies the scenario's engagement unless asked otherwise
        learner = learner_cls(config, EscapeEnv())
    return Agent(learner, ts.params, getattr(ts, "obs_norm", None), scenario, meta, path, domain)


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


@partial(jax.jit, static_argnums=(0, 4))
def _fly_outcomes(learner, env_params, params, norm, max_steps: int):
    """The deterministic policy of every member of a batch (params and norm with a leading member
    axis) through one engagement each, outcomes only: a while loop that ends when every flight has,
    so it costs the longest flight's steps, not max_steps."""
    env = learner.env
    key = jax.random.PRNGKey(0)

    def one(params, norm):
        obs, state = env.reset(key, env_params)
        _, _, _, _, _, info0 = env.step(key, state, jnp.zeros(2), env_params, False)
        info0 = {k: jnp.zeros_like(info0[k]) for k in Outcome._fields}

        def body(carry):
            obs, state, _, i = carry
            obs2, state2, _, _, _, info = env.step(key, state, learner.act(params, norm, obs), env_params, False)
            return obs2, state2, {k: info[k] for k in Outcome._fields}, i + 1

        def cond(carry):
            return ~carry[1].done & (carry[3] < max_steps)

        return jax.lax.while_loop(cond, body, (obs, state, info0, jnp.zeros((), jnp.int32)))[2]

    return jax.vmap(one)(params, norm)


def evaluate_batch(learner, scenario: Scenario, params, norm, env_params=None) -> list[dict]:
    """`evaluate_params` for a batch of policies (a leading member axis on params and norm), flown in
    one compiled, vmapped call: one outcome dict per member."""
    env_params = learner.env.default_params(scenario) if env_params is None else env_params
    info = jax.device_get(_fly_outcomes(learner, env_params, params, norm, scenario.config.max_steps))
    n = len(jax.tree_util.tree_leaves(info)[0])
    return [outcome_dict(Outcome(**{k: info[k][i] for k in Outcome._fields})) for i in range(n)]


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
