"""What SAC and DDPG share: parallel environments feeding a replay buffer on the device, gradient
steps interleaved with the environment steps, the Q-critics and their target networks. Each
algorithm's file (sac.py, ddpg.py) holds only its actor, its exploration and its gradient step.

The training loop is PureJaxRL-shaped: `init` and `train_chunk` are pure and jit end to end (the
environments, the buffer and the updates all inside one compiled `lax.scan`).

One *vector step* steps all `num_envs` environments once and writes their `num_envs` transitions to
the buffer; then `gradient_steps` gradient steps follow, each on `minibatch_size` transitions drawn
uniformly from the buffer. The update-to-data ratio (gradient steps per environment step) is
therefore `gradient_steps / num_envs`. An *update* (the unit of the metrics, the checkpoints and
`--checkpoint-every`, as for PPO) is `rollout_steps` vector steps, `num_envs * rollout_steps`
environment steps. The first `learning_starts` environment steps take uniform random actions and no
gradient step.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar, NamedTuple

import jax
import jax.numpy as jnp
import optax

from evade.environment.env import EnvParams, EnvState, EscapeEnv
from evade.learners import replay
from evade.learners.common import LearningRateSchedule, learning_rate, training_params
from evade.learners.config import LearnerConfig
from evade.learners.networks import Critic, init_network


@dataclass(frozen=True)
class OffPolicyConfig(LearnerConfig):
    """Settings shared by SAC and DDPG: the learners' shared ones (evade.learners.config.LearnerConfig)
    and these. The paper gives the actor's architecture (Table 1) and the budget (Table 2's S_T); it
    does not describe its SAC or DDPG, so the rest are the algorithms' usual values except where this
    environment measured otherwise (docs/offpolicy.md)."""

    name: ClassVar[str] = "offpolicy"
    positive_ints: ClassVar[tuple[str, ...]] = LearnerConfig.positive_ints + (
        "gradient_steps", "minibatch_size", "buffer_size")
    layer_fields: ClassVar[tuple[str, ...]] = ("arch", "critic_arch")

    arch: tuple[int, ...] = (256, 256, 256)
    """Actor hidden layers (Table 1, ReLU): the PPO sweep's best architecture, the paper's 6th."""
    num_envs: int = 32
    """Parallel environments stepped together (one vector step writes num_envs transitions)."""
    rollout_steps: int = 128
    """Vector steps per update (the unit of metrics and checkpoints): 32 x 128 = 4096 environment
    steps, PPO's batch, so --checkpoint-every means the same number of environment steps."""
    k: float = field(default=0.0, compare=False)
    """Exponent k of eq. 14 (0: a constant rate, the algorithms' usual)."""
    critic_arch: tuple[int, ...] = (256, 256)
    """Q-critic hidden layers (ReLU), input (observation, action). The paper does not describe its
    critics; two layers of 256 are SAC's and TD3's published size (and SB3's), and cost 2/3 of three."""
    gradient_steps: int = 2
    """Gradient steps after every vector step. The update-to-data ratio is gradient_steps / num_envs
    = 1/16: 219k gradient steps over 3.5M environment steps, ~25 min for SAC on this 2-core machine
    (docs/offpolicy.md); the usual ratio 1 would be 3.5M gradient steps, ~6.5 h."""
    minibatch_size: int = 256
    """Transitions per gradient step (SAC's and SB3's 256)."""
    buffer_size: int = 1_000_000
    """Replay capacity in transitions (~77 MB on the device and in each checkpoint): the last
    ~800 episodes of ~1250 steps."""
    learning_starts: int = 10_000
    """Environment steps of uniform random actions, with no gradient step, that fill the buffer first."""
    tau: float = 0.005
    """Polyak rate of the target networks: target <- (1 - tau) target + tau online, every gradient step."""

    def __post_init__(self):
        super().__post_init__()
        n = self.name
        if not isinstance(self.learning_starts, int) or isinstance(self.learning_starts, bool) or self.learning_starts < 0:
            raise ValueError(f"{n}.learning_starts = {self.learning_starts!r} must be an integer >= 0")
        if self.buffer_size < self.num_envs:
            raise ValueError(f"{n}.buffer_size = {self.buffer_size} is smaller than one vector step ({self.num_envs})")
        if not 0.0 < self.tau <= 1.0:
            raise ValueError(f"{n}.tau = {self.tau!r} must be in (0.0, 1.0]")

    @property
    def update_to_data(self) -> float:
        """Gradient steps per environment step."""
        return self.gradient_steps / self.num_envs


class TrainState(NamedTuple):
    params: dict  # the algorithm's networks (online and target) and, for SAC, log alpha
    opt_state: dict  # Adam moments per trained part
    buffer: replay.ReplayBuffer
    env_state: EnvState
    obs: jnp.ndarray  # (num_envs, obs_size)
    noise: jnp.ndarray  # (num_envs, action_size): the exploration process's state (DDPG's OU); reset per episode
    key: jnp.ndarray
    update: jnp.ndarray  # updates done
    t: jnp.ndarray  # vector steps done (the virtual engagement's refresh clock; t * num_envs env steps)


def mean_over_gradient_steps(losses: dict) -> dict:
    """One update's losses from its vector steps' (each the mean over that step's gradient steps,
    with `gradient_steps` their count, 0 before learning starts): the mean over all its gradient
    steps, and their count. An update with none has losses 0, not NaN (the training loop stops a run
    whose losses turn non-finite); its count 0 tells them apart."""
    counts = losses["gradient_steps"]
    total = counts.sum(dtype=jnp.int32)
    weight = counts.astype(jnp.float32)
    means = {name: jnp.sum(v * weight) / jnp.maximum(total, 1).astype(jnp.float32)
             for name, v in losses.items() if name != "gradient_steps"}
    return dict(means, gradient_steps=total)


def polyak(target, online, tau):
    """target <- (1 - tau) target + tau online, leaf by leaf."""
    return jax.tree_util.tree_map(lambda t, o: (1.0 - tau) * t + tau * o, target, online)


ADAM = optax.scale_by_adam()
"""Adam's moments (b1 0.9, b2 0.999, eps 1e-8); the step size is applied by `adam_step` so that it can
follow eq. 14 in environment steps."""


def adam_step(params, grads, opt_state, lr):
    """One Adam step of size lr (a traced scalar)."""
    updates, opt_state = ADAM.update(grads, opt_state, params)
    return jax.tree_util.tree_map(lambda p, u: p - lr * u, params, updates), opt_state


class QCritics:
    """n Q-functions Q(s, a), each the shared `Critic` MLP on the concatenated observation and action;
    their parameters are stacked on a leading axis (one batched matmul for all)."""

    def __init__(self, hidden: tuple[int, ...], n: int):
        self.net = Critic(hidden)
        self.n = n

    def init(self, key, obs_size: int, action_size: int):
        # One by one, then stacked (bitwise the vmapped init, measured): a vmapped init of a 3-layer
        # network was seen to hang in jax 0.10.2 on CPU (evade.experiments.sweep).
        dummy = jnp.zeros((obs_size + action_size,), jnp.float32)
        inits = [init_network(self.net, k, dummy) for k in jax.random.split(key, self.n)]
        return jax.tree_util.tree_map(lambda *leaves: jnp.stack(leaves), *inits)

    def __call__(self, params, obs, action):
        """(n, batch) Q-values."""
        x = jnp.concatenate([obs.astype(jnp.float32), action.astype(jnp.float32)], axis=-1)
        return jax.vmap(self.net.apply, in_axes=(0, None))(params, x)


class OffPolicy:
    """The shared off-policy learner. Subclasses (SAC, DDPG) define:
    `init_params(key) -> params` and `trained` (the names of the parts Adam updates),
    `explore(params, noise, obs, key) -> (action in [-1, 1], noise)`,
    `learn(params, opt_state, batch, key, lr) -> (params, opt_state, losses)` (one gradient step),
    `act(params, norm, obs)` (the deterministic action) and `loss_names`."""

    loss_names: tuple[str, ...] = ()
    trained: tuple[str, ...] = ()

    def __init__(self, config: OffPolicyConfig, env: EscapeEnv):
        self.config = config
        self.env = env.observing(config.observation)  # the config decides what the actor observes

    def __hash__(self):
        return hash((type(self), self.config, self.env))

    def __eq__(self, other):
        return type(other) is type(self) and (other.config, other.env) == (self.config, self.env)

    def init(self, key, env_params: EnvParams, schedule: LearningRateSchedule) -> TrainState:
        """A fresh state: networks, Adam moments, an empty buffer, the environments reset. (`schedule`
        is taken for the signature PPO's `init` has; eq. 14 is applied in `train_chunk`.)"""
        del schedule
        c = self.config
        k_params, k_env, key = jax.random.split(key, 3)
        params = self.init_params(k_params)
        opt_state = {name: ADAM.init(params[name]) for name in self.trained}
        obs, env_state = self.env.reset_batch(jax.random.split(k_env, c.num_envs), env_params)
        buffer = replay.init(c.buffer_size, self.env.obs_size, self.env.num_actions)
        noise = jnp.zeros((c.num_envs, self.env.num_actions), jnp.float32)
        zero = jnp.zeros((), jnp.int32)
        return TrainState(params, opt_state, buffer, env_state, obs, noise, key, zero, zero)

    def _gradient_steps(self, params, opt_state, buffer, key, lr):
        c = self.config

        def one(carry, k):
            params, opt_state = carry
            k_sample, k_learn = jax.random.split(k)
            batch = replay.sample(buffer, k_sample, c.minibatch_size)
            params, opt_state, losses = self.learn(params, opt_state, batch, k_learn, lr)
            return (params, opt_state), losses

        (params, opt_state), losses = jax.lax.scan(one, (params, opt_state), jax.random.split(key, c.gradient_steps))
        return params, opt_state, jax.tree_util.tree_map(jnp.mean, losses)

    def vector_step(self, ts: TrainState, env_params: EnvParams, schedule: LearningRateSchedule):
        """One step of every environment into the buffer, then `gradient_steps` gradient steps (once
        `learning_starts` environment steps are in). `env_params` must already carry the training
        reward (`training_params`)."""
        c = self.config
        n = c.num_envs
        key, k_act, k_rand, k_env, k_learn = jax.random.split(ts.key, 5)
        t = ts.t + 1
        policy_action, noise = self.explore(ts.params, ts.noise, ts.obs, k_act)
        random_action = jax.random.uniform(k_rand, policy_action.shape, jnp.float32, -1.0, 1.0)
        warmup = (t - 1) * n < c.learning_starts
        action = jnp.where(warmup, random_action, policy_action)
        obs, env_state, reward, terminated, truncated, info = jax.vmap(
            self.env.step_autoreset, in_axes=(0, 0, 0, None, None))(
            jax.random.split(k_env, n), ts.env_state, action, env_params,
            self.env.refresh_due(t) if c.pv_weight else False)
        done = terminated | truncated
        # The transition leads to the episode's own last observation, not the next episode's first.
        next_obs = jnp.where(done[:, None], info["final_observation"], obs)
        buffer = replay.add(ts.buffer, replay.Batch(ts.obs, action, reward.astype(jnp.float32) * c.reward_scale,
                                                    next_obs, terminated))
        noise = jnp.where(done[:, None], 0.0, noise)
        lr = learning_rate(schedule, t * n, c.total_steps)
        zeros = {name: jnp.zeros((), jnp.float32) for name in self.loss_names}
        learning = t * n >= c.learning_starts
        params, opt_state, losses = jax.lax.cond(
            learning,
            lambda: self._gradient_steps(ts.params, ts.opt_state, buffer, k_learn, lr),
            lambda: (ts.params, ts.opt_state, zeros))
        ts = ts._replace(params=params, opt_state=opt_state, buffer=buffer, env_state=env_state, obs=obs,
                         noise=noise, key=key, t=t)
        outcome = {"done": done, "evasion_distance_m": info["evasion_distance_m"].astype(jnp.float32),
                   "residual_velocity_mps": info["residual_velocity_mps"].astype(jnp.float32),
                   "escaped": info["escaped"], "reward": reward.astype(jnp.float32)}
        return ts, outcome, dict(losses, gradient_steps=jnp.where(learning, c.gradient_steps, 0).astype(jnp.int32))

    def train_chunk(self, ts: TrainState, env_params: EnvParams, schedule: LearningRateSchedule, n_updates: int):
        """n_updates updates of rollout_steps vector steps each. Returns the new state and the metrics
        PPO's train_chunk gives: per vector step, shape (n_updates, rollout_steps, num_envs), the done
        flags, the episode outcomes where done and the environment's `reward` (unscaled); per update,
        shape (n_updates,), `gradient_steps` (the update's count; 0 while the buffer fills) and the
        means over those gradient steps of the algorithm's `loss_names` (0 for an update with none)."""
        env_params = training_params(env_params, self.config)

        def update(ts, _):
            def step(ts, _):
                ts, outcome, losses = self.vector_step(ts, env_params, schedule)
                return ts, (outcome, losses)

            ts, (outcome, losses) = jax.lax.scan(step, ts, None, self.config.rollout_steps)
            metrics = dict(outcome, **mean_over_gradient_steps(losses))
            return ts._replace(update=ts.update + 1), metrics

        return jax.lax.scan(update, ts, None, n_updates)

    # --- what each algorithm defines -------------------------------------------------------------

    def init_params(self, key):
        raise NotImplementedError

    def explore(self, params, noise, obs, key):
        raise NotImplementedError

    def learn(self, params, opt_state, batch: replay.Batch, key, lr):
        raise NotImplementedError

    def act(self, params, norm, obs):
        raise NotImplementedError
