"""Soft actor-critic (Haarnoja et al. 2018, "Soft actor-critic algorithms and applications", the
paper's ref. 37): a tanh-squashed Gaussian actor, twin Q-critics with Polyak-averaged targets, and the
entropy temperature alpha tuned automatically toward a target entropy.

The replay buffer, the parallel environments, the loop and the critics' networks are shared with DDPG
(evade.learners.offpolicy); this file holds only SAC's actor, exploration and gradient step.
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

LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0
"""Bounds of the actor's log-std (CleanRL's -5 and SB3's 2): std in [0.0067, 7.4]."""


@dataclass(frozen=True)
class SACConfig(OffPolicyConfig):
    """SAC's settings: the shared off-policy ones (OffPolicyConfig) and these."""

    name: ClassVar[str] = "sac"

    lr0: float = field(default=3e-4, compare=False)
    """l_B of eq. 14, held constant by k = 0: SAC's usual rate (SB3's 3e-4)."""
    init_alpha: float = 1.0
    """Initial entropy temperature (SB3's "auto" starts at 1)."""
    target_entropy: float | None = None
    """Entropy the temperature is tuned toward, in nats; None: -(action size) = -2 (the paper's SAC
    reference, Haarnoja et al. 2018)."""
    init_log_std: float = 0.0
    """Added to the actor's log-std output, which starts near 0: the pre-squash std starts at 1, the
    full rate, as PPO's does (escaping needs sustained pulls; std 1 is what made PPO escape)."""

    def __post_init__(self):
        super().__post_init__()
        if not self.init_alpha > 0:
            raise ValueError(f"sac.init_alpha = {self.init_alpha!r} must be positive")
        if self.target_entropy is not None and not isinstance(self.target_entropy, (int, float)):
            raise ValueError(f"sac.target_entropy = {self.target_entropy!r} must be a number or None")


class SquashedGaussianActor(nn.Module):
    """A Gaussian over the pre-squash action, mean and log-std both from the observation."""

    hidden: Sequence[int]
    action_size: int = 2
    init_log_std: float = 0.0

    @nn.compact
    def __call__(self, obs):
        out = MLP(self.hidden, 2 * self.action_size, out_scale=0.01)(obs)
        mean, log_std = jnp.split(out, 2, axis=-1)
        return mean, jnp.clip(log_std + self.init_log_std, LOG_STD_MIN, LOG_STD_MAX)


def squashed_sample(mean, log_std, key):
    """a = tanh(u), u ~ N(mean, std), and log pi(a) by the change of variables (Haarnoja et al. 2018,
    appendix C): log N(u) - sum log(1 - tanh(u)^2), the last in the stable form 2 (log 2 - u - softplus(-2u))."""
    u = mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape, mean.dtype)
    return jnp.tanh(u), squashed_log_prob(mean, log_std, u)


def squashed_log_prob(mean, log_std, u):
    """log pi(tanh(u)) of the tanh-squashed Gaussian, from the pre-squash u."""
    z = (u - mean) * jnp.exp(-log_std)
    gauss = jnp.sum(-0.5 * z * z - log_std - 0.5 * jnp.log(2.0 * jnp.pi), axis=-1)
    log_det = jnp.sum(2.0 * (jnp.log(2.0) - u - jax.nn.softplus(-2.0 * u)), axis=-1)
    return gauss - log_det


def alpha_loss(log_alpha, log_prob, target_entropy):
    """The temperature's loss, -log alpha (log pi + H_target) averaged (SB3's form): its gradient
    raises alpha when the policy's entropy -log pi is below the target and lowers it above."""
    return -jnp.mean(log_alpha * jax.lax.stop_gradient(log_prob + target_entropy))


class SAC(OffPolicy):
    loss_names = ("critic_loss", "actor_loss", "alpha_loss", "alpha", "entropy")
    """Per gradient step: the losses, the temperature the step used, and the policy's entropy
    estimate -mean log pi(a|s) over the minibatch's sampled actions (nats)."""
    trained = ("actor", "critic", "log_alpha")

    def __init__(self, config: SACConfig, env):
        super().__init__(config, env)
        self.actor = SquashedGaussianActor(config.arch, env.num_actions, config.init_log_std)
        self.critics = QCritics(config.critic_arch, 2)

    @property
    def target_entropy(self) -> float:
        te = self.config.target_entropy
        return -float(self.env.num_actions) if te is None else float(te)

    def init_params(self, key):
        k_actor, k_critic = jax.random.split(key)
        critic = self.critics.init(k_critic, self.env.obs_size, self.env.num_actions)
        params = {
            "actor": init_network(self.actor, k_actor, jnp.zeros((self.env.obs_size,), jnp.float32)),
            "critic": critic,
            "target_critic": critic,
            "log_alpha": jnp.log(jnp.asarray(self.config.init_alpha, jnp.float32)),
        }
        return params

    def explore(self, params, noise, obs, key):
        mean, log_std = self.actor.apply(params["actor"], obs)
        action, _ = squashed_sample(mean, log_std, key)
        return action, noise

    def critic_target(self, params, batch: Batch, key, alpha):
        """r + gamma (1 - terminated) (min_i Q'_i(s', a') - alpha log pi(a'|s')), a' ~ pi(s')."""
        mean, log_std = self.actor.apply(params["actor"], batch.next_obs)
        a_next, logp_next = squashed_sample(mean, log_std, key)
        q_next = self.critics(params["target_critic"], batch.next_obs, a_next).min(axis=0)
        not_done = 1.0 - batch.terminated.astype(jnp.float32)
        return batch.reward + self.config.gamma * not_done * (q_next - alpha * logp_next)

    def learn(self, params, opt_state, batch: Batch, key, lr):
        """One gradient step: the temperature (from the current policy's entropy), the twin critics
        (toward the soft target), the actor (against the updated critics), then the targets."""
        c = self.config
        k_target, k_pi = jax.random.split(key)
        alpha = jnp.exp(params["log_alpha"])

        target = jax.lax.stop_gradient(self.critic_target(params, batch, k_target, alpha))

        def critic_loss(cp):
            q = self.critics(cp, batch.obs, batch.action)
            return 0.5 * jnp.sum(jnp.mean((q - target[None]) ** 2, axis=1))

        loss_q, g = jax.value_and_grad(critic_loss)(params["critic"])
        critic, opt_critic = adam_step(params["critic"], g, opt_state["critic"], lr)

        def actor_loss(ap):
            mean, log_std = self.actor.apply(ap, batch.obs)
            a, logp = squashed_sample(mean, log_std, k_pi)
            q = self.critics(critic, batch.obs, a).min(axis=0)
            return jnp.mean(alpha * logp - q), logp

        (loss_pi, logp), g = jax.value_and_grad(actor_loss, has_aux=True)(params["actor"])
        actor, opt_actor = adam_step(params["actor"], g, opt_state["actor"], lr)

        loss_a, g = jax.value_and_grad(alpha_loss)(params["log_alpha"], logp, self.target_entropy)
        log_alpha, opt_alpha = adam_step(params["log_alpha"], g, opt_state["log_alpha"], lr)

        params = {"actor": actor, "critic": critic, "target_critic": polyak(params["target_critic"], critic, c.tau),
                  "log_alpha": log_alpha}
        opt_state = {"actor": opt_actor, "critic": opt_critic, "log_alpha": opt_alpha}
        losses = {"critic_loss": loss_q, "actor_loss": loss_pi, "alpha_loss": loss_a, "alpha": alpha,
                  "entropy": -jnp.mean(logp)}
        return params, opt_state, losses

    def act(self, params, norm, obs):
        """The deterministic action tanh(mean). (`norm` is unused: observations are already scaled by
        fixed physical scales; it is taken for the evaluation's shared signature.)"""
        del norm
        mean, _ = self.actor.apply(params["actor"], obs)
        return jnp.tanh(mean)
