"""Deep deterministic policy gradient (Lillicrap et al. 2016, the paper's ref. 36): a deterministic
tanh actor, one Q-critic, Polyak-averaged target actor and critic, and exploration by noise added
to the actor's action, either Gaussian (independent every step) or Ornstein-Uhlenbeck (correlated in
time, DDPG's original choice).

The replay buffer, the parallel environments, the loop and the critic's network are shared with SAC
(evade.learners.offpolicy); this file holds only DDPG's actor, exploration and gradient step.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar, Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

from evade.learners.networks import MLP, init_network
from evade.learners.offpolicy import OffPolicy, OffPolicyConfig, QCritics, adam_step, polyak
from evade.learners.replay import Batch

NOISES = ("ou", "gaussian")


@dataclass(frozen=True)
class DDPGConfig(OffPolicyConfig):
    """DDPG's settings: the shared off-policy ones (OffPolicyConfig) and these."""

    name: ClassVar[str] = "ddpg"

    lr0: float = field(default=1e-3, compare=False)
    """l_B of eq. 14 (the critic's rate; the actor's is actor_lr_ratio of it), held constant by k = 0:
    DDPG's usual rate (SB3's 1e-3)."""
    noise: str = field(default="ou", metadata={"choices": NOISES})
    """Exploration noise: "ou" (Ornstein-Uhlenbeck, correlated over `ou_correlation_steps`) or
    "gaussian" (independent every step). OU by default: an action is a command *rate*, and escaping
    needs hundreds of steps of sustained pull; independent noise averages out within a few steps
    (its commands random-walk by ~sqrt(n) steps' worth), correlated noise holds a pull."""
    noise_std: float = 0.3
    """Standard deviation of the noise added to the action in [-1, 1] (the stationary one for OU)."""
    ou_correlation_steps: float = 667.0
    """OU correlation time in agent steps, 1/(theta dt): 667 is SB3's and DDPG's theta = 0.15 with
    SB3's dt = 0.01 (here also the step time, so 6.7 s)."""
    actor_lr_ratio: float = 0.1
    """The actor's learning rate as a fraction of the critic's (eq. 14's l_C): 0.1 is Lillicrap et
    al.'s 1e-4 actor and 1e-3 critic. Measured: with the actor at the critic's 1e-3 (SB3's default),
    the policy escaped at 41k steps, then saturated into the crash dive by 102k and stayed there to
    the end of the 410k-step run; at 0.1 it escaped from 102k on (docs/offpolicy.md)."""

    def __post_init__(self):
        super().__post_init__()
        if self.noise not in NOISES:
            raise ValueError(f"ddpg.noise = {self.noise!r}; allowed: {', '.join(NOISES)}")
        if not self.noise_std >= 0:
            raise ValueError(f"ddpg.noise_std = {self.noise_std!r} must be >= 0")
        if not self.ou_correlation_steps >= 1:
            raise ValueError(f"ddpg.ou_correlation_steps = {self.ou_correlation_steps!r} must be >= 1")
        if not self.actor_lr_ratio > 0:
            raise ValueError(f"ddpg.actor_lr_ratio = {self.actor_lr_ratio!r} must be positive")


class DeterministicActor(nn.Module):
    hidden: Sequence[int]
    action_size: int = 2

    @nn.compact
    def __call__(self, obs):
        return jnp.tanh(MLP(self.hidden, self.action_size, out_scale=0.01)(obs))


def ou_step(noise, key, std, correlation_steps):
    """One step of the Ornstein-Uhlenbeck process with mean 0, stationary std `std` and correlation
    time `correlation_steps`, sampled exactly: x' = rho x + std sqrt(1 - rho^2) N(0, 1),
    rho = 1 - 1/correlation_steps (SB3's Euler step x + theta (0 - x) dt + sigma sqrt(dt) N with
    theta dt = 1/correlation_steps and sigma = std sqrt(2 theta), to first order in theta dt)."""
    rho = 1.0 - 1.0 / correlation_steps
    return rho * noise + std * jnp.sqrt(1.0 - rho * rho) * jax.random.normal(key, noise.shape, noise.dtype)


class DDPG(OffPolicy):
    loss_names = ("critic_loss", "actor_loss", "q")
    """Per gradient step: the losses and q, the mean of the critic's target over the minibatch."""
    trained = ("actor", "critic")

    def __init__(self, config: DDPGConfig, env):
        super().__init__(config, env)
        self.actor = DeterministicActor(config.arch, env.num_actions)
        self.critics = QCritics(config.critic_arch, 1)

    def init_params(self, key):
        k_actor, k_critic = jax.random.split(key)
        actor = init_network(self.actor, k_actor, jnp.zeros((self.env.obs_size,), jnp.float32))
        critic = self.critics.init(k_critic, self.env.obs_size, self.env.num_actions)
        params = {"actor": actor, "critic": critic, "target_actor": actor, "target_critic": critic}
        return params

    def explore(self, params, noise, obs, key):
        c = self.config
        if c.noise == "ou":
            noise = ou_step(noise, key, c.noise_std, c.ou_correlation_steps)
            eps = noise
        else:
            eps = c.noise_std * jax.random.normal(key, noise.shape, noise.dtype)
        return jnp.clip(self.actor.apply(params["actor"], obs) + eps, -1.0, 1.0), noise

    def critic_target(self, params, batch: Batch):
        """r + gamma (1 - terminated) Q'(s', mu'(s'))."""
        a_next = self.actor.apply(params["target_actor"], batch.next_obs)
        q_next = self.critics(params["target_critic"], batch.next_obs, a_next)[0]
        not_done = 1.0 - batch.terminated.astype(jnp.float32)
        return batch.reward + self.config.gamma * not_done * q_next

    def learn(self, params, opt_state, batch: Batch, key, lr):
        """One gradient step: the critic toward the target, the actor up the updated critic's gradient
        in the action, then both targets."""
        del key  # deterministic given the batch
        c = self.config
        target = jax.lax.stop_gradient(self.critic_target(params, batch))

        def critic_loss(cp):
            return jnp.mean((self.critics(cp, batch.obs, batch.action)[0] - target) ** 2)

        loss_q, g = jax.value_and_grad(critic_loss)(params["critic"])
        critic, opt_critic = adam_step(params["critic"], g, opt_state["critic"], lr)

        def actor_loss(ap):
            return -jnp.mean(self.critics(critic, batch.obs, self.actor.apply(ap, batch.obs))[0])

        loss_pi, g = jax.value_and_grad(actor_loss)(params["actor"])
        actor, opt_actor = adam_step(params["actor"], g, opt_state["actor"], c.actor_lr_ratio * lr)
        params = {"actor": actor, "critic": critic, "target_actor": polyak(params["target_actor"], actor, c.tau),
                  "target_critic": polyak(params["target_critic"], critic, c.tau)}
        return params, {"actor": opt_actor, "critic": opt_critic}, {
            "critic_loss": loss_q, "actor_loss": loss_pi, "q": jnp.mean(target)}

    def act(self, params, norm, obs):
        """The actor's action, without noise. (`norm` is unused; see SAC.act.)"""
        del norm
        return self.actor.apply(params["actor"], obs)
