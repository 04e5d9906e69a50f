"""The deterministic policy flight, once: a batch of engagements flown under a policy, each frozen at
its end, in one compiled loop. Evaluation, the sweep's per-update evaluation, robustness, the ES
candidates and reproduce all fly through here.

A *policy* here maps a batch of observations (B, 8) to a batch of actions (B, 2), or one observation
to one action for a single engagement (`batched=False`). Built in:
- `shared_policy(learner, params, norm)`: one agent's deterministic action (`learner.act`: PPO's and
  SAC's clipped mean, DDPG's actor without noise) for every engagement of the batch, its forward
  pass one batched matrix product (float32: its sums may round differently from a member's);
- `member_policy(learner, params, norm)`: engagement i flown by member i of a batch of agents
  (params and norm with a leading member axis), each forward pass its own matrix-vector products;
- `single_policy(learner, params, norm)`: one agent, one engagement, no batch axis (`evade evaluate`,
  the evaluations during training: the same bits as before the flights were one);
- any other callable, e.g. the ES's candidates with their forward passes unrolled (evade.learners.es).

`replay` flies given per-step actions instead (an open-loop expert's, for distillation) and keeps the
observations a policy would have seen on the way.

`fly` runs a `lax.while_loop` until every engagement has ended (or `max_steps`), so it costs the
longest flight's steps; `record` runs a `lax.scan` of `n_steps` and keeps every state (a trajectory).
Both step the environment with `fold_in(key_i, t)`, the key only the observation noise of a
randomised environment draws from (the dynamics are deterministic).
"""

from __future__ import annotations

from functools import partial
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from evade.engagement.scenario import Scenario
from evade.engagement.simulate import Outcome, Trajectory, outcome_dict

Policy = Callable[[jnp.ndarray], jnp.ndarray]


def shared_policy(learner, params, norm) -> Policy:
    """One agent's deterministic policy for every engagement of a batch."""
    return jax.vmap(lambda obs: learner.act(params, norm, obs))


def member_policy(learner, params, norm) -> Policy:
    """Engagement i under member i's deterministic policy (params, norm: a leading member axis)."""
    return lambda obs: jax.vmap(learner.act)(params, norm, obs)


def single_policy(learner, params, norm) -> Policy:
    """One agent's deterministic policy for one engagement (no batch axis: `fly(..., batched=False)`)."""
    return lambda obs: learner.act(params, norm, obs)


def hold(done, old, new):
    """`old` where the engagement had already ended before this step, else `new` (leading axis B, or
    none)."""
    return jnp.where(done.reshape(done.shape + (1,) * (old.ndim - done.ndim)), old, new)


def _advance(env, env_params, policy: Policy, keys, batched: bool):
    """One step of every engagement of the batch (or of the one engagement); finished ones stay as
    they were."""
    step = jax.vmap(env.step, in_axes=(0, 0, 0, None, None)) if batched else env.step
    fold = jax.vmap(jax.random.fold_in, in_axes=(0, None)) if batched else jax.random.fold_in

    def advance(obs, state, last: Outcome, t):
        obs2, state2, _, _, _, info = step(fold(keys, t), state, policy(obs), env_params, False)
        done = state.done
        state2 = jax.tree_util.tree_map(lambda a, b: hold(done, a, b), state, state2)
        outcome = Outcome(*(hold(done, a, info[k]) for k, a in zip(Outcome._fields, last)))
        return hold(done, obs, obs2), state2, outcome

    return advance


def no_outcome(env, env_params, state, batched: bool) -> Outcome:
    """A placeholder outcome (zeros of the step's outcome shapes) before the first step: every
    engagement takes at least one."""
    one = jax.tree_util.tree_map(lambda x: x[0], state) if batched else state
    info = jax.eval_shape(lambda: env.step(jax.random.PRNGKey(0), one, jnp.zeros(2), env_params, False)[5])
    lead = (state.done.shape[0],) if batched else ()
    return Outcome(*(jnp.zeros(lead + info[k].shape, info[k].dtype) for k in Outcome._fields))


def fly(env, env_params, policy: Policy, obs, state, keys, max_steps, batched: bool = True) -> Outcome:
    """Fly a batch of engagements (leading axis B on obs, state and keys; or one engagement, without
    `batched`) to their ends: the outcome of each (the `evade simulate --json` quantities). Not
    jitted: call it inside a jitted function."""
    advance = _advance(env, env_params, policy, keys, batched)

    def body(carry):
        obs, state, last, t = carry
        return (*advance(obs, state, last, t), t + 1)

    def live(carry):
        return jnp.any(~carry[1].done) & (carry[3] < max_steps)

    carry = (obs, state, no_outcome(env, env_params, state, batched), jnp.zeros((), jnp.int32))
    return jax.lax.while_loop(live, body, carry)[2]


def record(env, env_params, policy: Policy, obs, state, keys, n_steps: int, batched: bool = True):
    """`fly` for exactly n_steps steps, keeping the engagement state after every step:
    (outcome, states with a leading step axis). Not jitted."""
    advance = _advance(env, env_params, policy, keys, batched)

    def body(carry, t):
        obs, state, last = advance(*carry, t)
        return (obs, state, last), state.engagement

    carry = (obs, state, no_outcome(env, env_params, state, batched))
    (_, _, outcome), states = jax.lax.scan(body, carry, jnp.arange(n_steps, dtype=jnp.int32))
    return outcome, states


def replay(env, env_params, actions, obs, state, keys):
    """A batch flown under given per-step actions (B, n, 2) instead of a policy (an open-loop
    schedule's rates), keeping what the agent would have seen: (observations before each step
    (n, B, 8), whether the engagement was still flying then (n, B), the outcome). Steps after an
    engagement's end hold it, as `fly` does; an engagement still flying after n steps is truncated
    there (its outcome says so only if the environment's own horizon ended it). Not jitted."""

    def body(carry, t):
        obs, state, last = carry
        act = jax.lax.dynamic_index_in_dim(actions, t, axis=1, keepdims=False)
        nxt = _advance(env, env_params, lambda _: act, keys, True)(obs, state, last, t)
        return nxt, (obs, ~state.done)

    carry = (obs, state, no_outcome(env, env_params, state, True))
    n = actions.shape[1]
    (_, _, outcome), (seen, live) = jax.lax.scan(body, carry, jnp.arange(n, dtype=jnp.int32))
    return seen, live, outcome


def starts(env, env_params, batch: int):
    """`batch` copies of the environment's reset from PRNGKey(0) (the scenario's engagement) and
    their keys."""
    keys = jnp.broadcast_to(jax.random.PRNGKey(0), (batch, 2))
    obs, state = jax.vmap(env.reset, in_axes=(0, None))(keys, env_params)
    return obs, state, keys


@partial(jax.jit, static_argnums=(0, 4))
def fly_members(learner, env_params, params, norm, max_steps: int) -> Outcome:
    """Every member of a batch of agents (params and norm with a leading member axis) through the
    scenario's engagement, outcomes only (the sweep's per-update evaluation)."""
    batch = jax.tree_util.tree_leaves(params)[0].shape[0]
    obs, state, keys = starts(learner.env, env_params, batch)
    return fly(learner.env, env_params, member_policy(learner, params, norm), obs, state, keys, max_steps)


def fly_nominal(learner, env_params, params, norm, max_steps) -> Outcome:
    """One agent through the engagement of reset key 0 (the scenario's), its outcome (no batch axis).
    Not jitted: `fly_agent_outcome` compiles it alone; PPO's lagrange mode flies it inside its update."""
    key = jax.random.PRNGKey(0)
    obs, state = learner.env.reset(key, env_params)
    return fly(learner.env, env_params, single_policy(learner, params, norm), obs, state, key, max_steps,
               batched=False)


@partial(jax.jit, static_argnums=(0, 4))
def fly_agent_outcome(learner, env_params, params, norm, max_steps: int) -> Outcome:
    """One agent through the scenario's engagement, its outcome (no batch axis)."""
    return fly_nominal(learner, env_params, params, norm, max_steps)


@partial(jax.jit, static_argnums=(0, 4))
def record_agent(learner, env_params, params, norm, n_steps: int):
    """One agent through the scenario's engagement, recorded: (initial engagement state, states of the
    n_steps steps, outcome), without a batch axis."""
    key = jax.random.PRNGKey(0)
    obs, state = learner.env.reset(key, env_params)
    outcome, states = record(learner.env, env_params, single_policy(learner, params, norm), obs, state, key,
                             n_steps, batched=False)
    return state.engagement, states, outcome


@partial(jax.jit, static_argnums=(0, 1))
def fly_engagements(learner, env, env_params, params, norm, keys, obs, state) -> Outcome:
    """One agent through a batch of given engagements of `env` (their first observations and states,
    e.g. a randomised environment's resets) to their ends; step t draws its observation noise from
    fold_in(fold_in(key, 3), t) (the first observation's came from fold_in(key, 2))."""
    keys = jax.vmap(jax.random.fold_in, in_axes=(0, None))(keys, 3)
    return fly(env, env_params, shared_policy(learner, params, norm), obs, state, keys,
               env_params.engagement.max_steps)


# --------------------------------------------------------------------------------------------------
# Agents through the scenario's engagement: outcomes (`evade simulate --json` keys) and trajectories.


def _outcomes(o: Outcome) -> list[dict]:
    o = jax.device_get(o)
    return [outcome_dict(Outcome(*(np.asarray(x)[i] for x in o))) for i in range(len(o.steps))]


def evaluate_batch(learner, scenario: Scenario, params, norm, env_params=None) -> list[dict]:
    """`evaluate_params` for a batch of policies (a leading member axis on params and norm), flown in
    one compiled call: one outcome dict per member."""
    env_params = learner.env.default_params(scenario) if env_params is None else env_params
    return _outcomes(fly_members(learner, env_params, params, norm, scenario.config.max_steps))


def evaluate_params(learner, scenario: Scenario, params, norm, env_params=None) -> dict:
    """The deterministic policy's outcome (the `evade simulate --json` keys) from trained parameters
    (`env_params`: the scenario's, passed to save recomputing them)."""
    env_params = learner.env.default_params(scenario) if env_params is None else env_params
    o = fly_agent_outcome(learner, env_params, params, norm, scenario.config.max_steps)
    return outcome_dict(Outcome(*(np.asarray(x) for x in jax.device_get(o))))


def fly_agent(agent) -> Trajectory:
    """One engagement under a loaded agent's (evade.learners.registry.Agent) deterministic policy,
    without the virtual engagement (no reward is needed), recorded from t_0 to its end."""
    scenario = agent.scenario
    env_params = agent.learner.env.default_params(scenario)
    initial, states, o = record_agent(agent.learner, env_params, agent.params, agent.obs_norm,
                                             scenario.config.max_steps)
    result = outcome_dict(Outcome(*(np.asarray(x) for x in jax.device_get(o))))
    last = int(round(result["time_s"] / scenario.config.simulation.dt_s))
    states = jax.tree_util.tree_map(
        lambda first, rest: np.concatenate([np.asarray(first)[None], np.asarray(rest)])[: last + 1], initial, states)
    return Trajectory(np.arange(last + 1) * scenario.config.simulation.dt_s, states, result)
