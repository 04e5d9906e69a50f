"""Why PPO walks back from the 30 m cliff (docs/training.md, "Judging a run by its best evaluation"):
a trained agent flown with the actions PPO itself trains on, beside its deterministic policy.

PPO judges its policy by the return of the noisy actions a = mean + exp(log_std) N(0, 1) (its
rollout), while a run is judged by the deterministic mean. A mean that rides just above R_c escapes
when flown as it is, yet under its own noise it is often captured, and its expected return is then
nearer a capture's; a mean with a wide margin (the full pull) escapes whatever the noise does. So we
fly each agent through the scenario's engagement with a = mean + s exp(log_std) N(0, 1) for noise
scales s (s = 1: the training rollout's action, s = 0: the deterministic policy), the environment
clipping the action as in training, and report per s the escape probability, the median evasion
distance, the mean terminal reward R_f (unscaled) and the mean discounted training return
sum_t gamma^t r_t reward_scale (truncation bootstrapped from the critic, as PPO does). The critic's
value at the initial observation stands beside them: trained on the s = 1 returns, it should
predict the s = 1 row's return. Beside each row, one deterministic flight of the expected action
the environment flies at that scale, E[clip(mean + s std N(0, 1), -1, 1)] (closed form,
`expected_clip`): where the noisy flights' median lies on it, the gap between the noisy and the
deterministic flight is the clip's bias (near a limit the clipped samples average less than the
mean), not their spread (docs/training.md, "The clip's bias"). The log-std is the learned one, or
the annealed one at the checkpoint's update (config.final_log_std); the reward weights are those
of that update.

All episodes of one scale fly in one jitted loop, vmapped over PRNG keys
`split(PRNGKey(seed), episodes)` shared by every scale (common random numbers); episode i draws its
step-t noise from fold_in(key_i, t). Output: retreat.{csv,md}, a row per agent and noise scale.
"""

from __future__ import annotations

import argparse
import sys
from functools import partial
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from evade.learners.checkpoint import CheckpointError
from evade.learners.flight import fly, fly_agent
from evade.learners.registry import Agent, load_agent
from evade.experiments.tables import markdown, write_table

NOISE_SCALES = (0.0, 0.1, 0.25, 0.5, 1.0)
"""Multiples s of the learned std: 0 is the deterministic policy, 1 the action PPO trains on."""
DEFAULT_EPISODES = 256
DEFAULT_SEED = 0
COLUMNS = ("label", "agent", "update", "std_alpha_rate", "std_heel_rate", "det_escaped", "det_evasion_distance_m",
           "det_residual_velocity_mps", "noise_scale", "episodes", "escape_probability", "evasion_distance_median_m",
           "reward_final_mean", "discounted_return_mean", "critic_value_initial", "expected_action_distance_m",
           "expected_action_velocity_mps")
"""std_*: exp(log_std) per action dimension (fractions of the rate limit); det_*: the deterministic
flight (evade.learners.flight.fly_agent); critic_value_initial: V(o_0), to compare with the s = 1
row's discounted_return_mean; expected_action_*: the deterministic flight of the expected clipped
action at the row's scale (expected_action_flight; at s = 0 the det_* flight)."""


EPISODE_KEYS = ("evasion_distance_m", "residual_velocity_mps", "escaped", "crashed", "reward_final",
                "discounted_return")
"""What `measure` keeps of every episode (a row's "per_episode", not written)."""


class RetreatError(ValueError):
    """The measurement cannot run as asked (a bad LABEL=PATH, too few episodes, not a PPO agent)."""


def final_update(agent: Agent) -> int:
    """The updates done at the agent's checkpoint (its annealing clock)."""
    return int(agent.meta.get("update", agent.learner.config.num_updates))


def expected_clip(mean, std):
    """E[clip(X, -1, 1)] for X ~ N(mean, std^2), elementwise; clip(mean) at std 0."""
    from jax.scipy.stats import norm

    safe = jnp.maximum(std, 1e-12)
    a, b = (-1.0 - mean) / safe, (1.0 - mean) / safe
    e = (norm.cdf(-b) - norm.cdf(a) + mean * (norm.cdf(b) - norm.cdf(a)) + safe * (norm.pdf(a) - norm.pdf(b)))
    return jnp.where(std > 0, e, jnp.clip(mean, -1.0, 1.0))


@partial(jax.jit, static_argnums=(0, 1))
def expected_action_flight(learner, max_steps: int, env_params, params, norm, update, scale) -> tuple:
    """The scenario's engagement flown (evade.learners.flight.fly) with a = expected_clip(mean, scale
    exp(log_std)) at every step: (evasion distance, residual velocity)."""
    def policy(obs):
        mean, log_std, _ = learner.policy(params, norm, obs, update)
        return expected_clip(mean, scale * jnp.exp(log_std))

    key = jax.random.PRNGKey(0)
    obs, state = learner.env.reset(key, env_params)
    o = fly(learner.env, env_params, policy, obs, state, key, max_steps, batched=False)
    return o.evasion_distance_m, o.residual_velocity_mps


@partial(jax.jit, static_argnums=(0, 1))
def noisy_flights(learner, max_steps: int, env_params, params, norm, update, scale, keys) -> dict:
    """One episode per key from the scenario's start under a = mean + scale exp(log_std) N(0, 1):
    per episode its outcome, R_f and discounted training return; and V(o_0) and exp(log_std)."""
    env, c, n = learner.env, learner.config, keys.shape[0]
    # Each episode's forward pass its own matrix-vector product, as in the deterministic flight (a
    # shared matrix product rounds otherwise, and s = 0 would not be that flight to the bit).
    policy = partial(jax.vmap(learner.policy, in_axes=(0, 0, 0, None)),
                     *jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (n,) + x.shape), (params, norm)))
    obs0, state0 = env.reset(jax.random.PRNGKey(0), env_params)
    _, log_std, value0 = learner.policy(params, norm, obs0, update)
    obs, state = jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (n,) + jnp.shape(x)), (obs0, state0))
    step = jax.vmap(env.step, in_axes=(0, 0, 0, None, None))
    fold = jax.vmap(jax.random.fold_in, in_axes=(0, None))
    zeros = jnp.zeros(n, jnp.float64)
    ends0 = {"evasion_distance_m": zeros, "residual_velocity_mps": zeros, "escaped": jnp.zeros(n, bool),
             "crashed": jnp.zeros(n, bool), "reward_final": zeros}

    def body(carry):
        obs, state, ret, ends, t = carry
        k = fold(keys, t)
        mean, log_std, _ = policy(obs, update)
        noise = jax.vmap(lambda key: jax.random.normal(key, (env.num_actions,), jnp.float32))(k)
        action = mean + scale * jnp.exp(log_std) * noise
        refresh = env.refresh_due(t + 1) if c.pv_weight else False  # the rollout's clock, t counted from 1
        obs2, state2, reward, _, truncated, info = step(k, state, action, env_params, refresh)
        live = ~state.done
        r = reward.astype(jnp.float32) * c.reward_scale + c.gamma * policy(obs2, None)[2] * truncated
        ret = ret + jnp.where(live, jnp.float64(c.gamma) ** t * r, 0.0)
        ends = {key: jnp.where(live, info[key], v) for key, v in ends.items()}
        held = jax.tree_util.tree_map(lambda a, b: jnp.where(live.reshape((n,) + (1,) * (a.ndim - 1)), b, a),
                                      (obs, state), (obs2, state2))
        return (*held, ret, ends, t + 1)

    def more(carry):
        return jnp.any(~carry[1].done) & (carry[4] < max_steps)

    _, _, ret, ends, _ = jax.lax.while_loop(more, body, (obs, state, zeros, ends0, jnp.zeros((), jnp.int32)))
    return {**ends, "discounted_return": ret, "value0": value0, "std": jnp.exp(log_std)}


def measure(label: str, agent: Agent, episodes: int = DEFAULT_EPISODES, seed: int = DEFAULT_SEED,
            scales=NOISE_SCALES) -> list[dict]:
    """The agent's rows (COLUMNS), one per noise scale."""
    if agent.algo != "ppo" or agent.learner.beta:
        kind = "a Beta-policy PPO" if agent.algo == "ppo" else f"a {agent.algo}"
        raise RetreatError(f"{label}: {kind} agent; the retreat is measured on PPO's Gaussian policy")
    if episodes < 1:
        raise RetreatError(f"--episodes {episodes}: need at least one episode")
    learner, scenario = agent.learner, agent.scenario
    update = final_update(agent)
    env_params = learner.training_params(learner.env.default_params(scenario), jnp.int32(update))
    det = fly_agent(agent).outcome
    keys = jax.random.split(jax.random.PRNGKey(seed), episodes)
    rows = []
    for s in scales:
        f = jax.device_get(noisy_flights(learner, scenario.config.max_steps, env_params, agent.params,
                                         agent.obs_norm, jnp.int32(update), jnp.float32(s), keys))
        std = np.asarray(f["std"], float)
        exp_d, exp_v = jax.device_get(expected_action_flight(learner, scenario.config.max_steps, env_params,
                                                             agent.params, agent.obs_norm, jnp.int32(update),
                                                             jnp.float32(s)))
        rows.append({"label": label, "agent": str(agent.path), "update": update, "std_alpha_rate": float(std[0]),
                     "std_heel_rate": float(std[1]), "det_escaped": det["escaped"],
                     "det_evasion_distance_m": det["evasion_distance_m"],
                     "det_residual_velocity_mps": det["residual_velocity_mps"], "noise_scale": float(s),
                     "episodes": episodes, "escape_probability": float(np.mean(f["escaped"])),
                     "evasion_distance_median_m": float(np.median(f["evasion_distance_m"])),
                     "reward_final_mean": float(np.mean(f["reward_final"])),
                     "discounted_return_mean": float(np.mean(f["discounted_return"])),
                     "critic_value_initial": float(f["value0"]),
                     "expected_action_distance_m": float(exp_d), "expected_action_velocity_mps": float(exp_v),
                     "per_episode": {k: np.asarray(f[k]) for k in EPISODE_KEYS}})
    return rows


def parse_agents(specs: list[str]) -> dict[str, Path]:
    """LABEL=PATH pairs, checked: a label, an existing path, no label twice."""
    agents = {}
    for spec in specs:
        label, sep, path = spec.partition("=")
        if not sep or not label or not path:
            raise RetreatError(f"{spec!r}: expected LABEL=PATH (e.g. full_pull=/runs/ppo)")
        if label in agents:
            raise RetreatError(f"label {label!r} given twice")
        if not Path(path).exists():
            raise RetreatError(f"{label}: no agent at {path}")
        agents[label] = Path(path)
    if not agents:
        raise RetreatError("no agents given (LABEL=PATH ...)")
    return agents


def retreat(out_dir: Path, agents: dict[str, Path | Agent], episodes: int = DEFAULT_EPISODES,
            seed: int = DEFAULT_SEED) -> dict:
    """Measure every agent; write out_dir/retreat.{csv,md}. Returns {"rows", "paths", "markdown"}."""
    rows = []
    for label, a in agents.items():
        rows += measure(label, a if isinstance(a, Agent) else load_agent(a), episodes, seed)
    table = [[r[k] for k in COLUMNS] for r in rows]
    title = f"PPO agents under their own exploration noise: {episodes} episodes per row, seed {seed}"
    paths = write_table(Path(out_dir) / "retreat", COLUMNS, table, title=title)
    return {"rows": rows, "paths": list(paths), "markdown": markdown(COLUMNS, table)}


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="python -m evade.experiments.retreat", description=__doc__.splitlines()[0])
    ap.add_argument("agents", nargs="+", metavar="LABEL=PATH", help="a PPO run directory or checkpoint")
    ap.add_argument("--out", type=Path, required=True, help="folder for retreat.csv and retreat.md")
    ap.add_argument("--episodes", type=int, default=DEFAULT_EPISODES, help="episodes per agent and noise scale")
    ap.add_argument("--seed", type=int, default=DEFAULT_SEED, help="seed of the noise keys")
    args = ap.parse_args(argv)
    try:
        result = retreat(args.out, parse_agents(args.agents), args.episodes, args.seed)
    except (RetreatError, CheckpointError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(result["markdown"], end="")
    return 0


if __name__ == "__main__":
    import evade  # noqa: F401  (x64 and device setup before jax is used)

    sys.exit(main(sys.argv[1:]))
