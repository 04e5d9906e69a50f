"""What every learner shares besides its networks: the paper's learning-rate schedule (eq. 14) and the
training reward (the environment's reward with a learner's weights and discount).

PPO, SAC and DDPG all train on the same reward, formed here from the same config fields
(`final_weight`, `pe_weight`, `pv_weight`, `pv_mode`, `gamma`), so a comparison between them differs
only in the algorithm.
"""

from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp

from evade.environment.env import EnvParams, reward_params, terminal_reward


class LearningRateSchedule(NamedTuple):
    """Eq. 14's l_B and k, as data (a batch of them vmaps)."""

    lr0: jnp.ndarray
    k: jnp.ndarray


def learning_rate(schedule: LearningRateSchedule, env_steps, total_steps):
    """Eq. 14: l_C = l_B ((S_T - S_E)/S_T)^k, S_E counted in environment steps."""
    frac = jnp.clip((total_steps - env_steps) / total_steps, 0.0, 1.0)
    return schedule.lr0 * frac**schedule.k


def training_params(env_params: EnvParams, config, multiplier=None) -> EnvParams:
    """The environment's parameters with `config`'s reward weights (R_f, R_pe, R_pv and the R_pv form),
    and the shaping discount set to `config.gamma` (potential-based shaping must use the learner's
    discount). The scenario's own gains (K_v, n_ref) are kept; R_c is the scenario's. `multiplier`:
    the Lagrangian mode's current multiplier (a traced scalar), 0 without one."""
    base = env_params.reward
    rp = reward_params(config.final_weight, config.pe_weight, config.pv_weight, config.pv_mode,
                       discount=config.gamma, final_mode=config.final_mode, margin_m=config.margin_m,
                       ramp_m=config.ramp_m, escape_bonus=config.escape_bonus)
    rp = rp._replace(speed_gain=base.speed_gain,
                     prospective_steps=base.prospective_steps)
    if multiplier is not None:
        rp = rp._replace(multiplier=jnp.asarray(multiplier, rp.multiplier.dtype))
    # Phi (R_pv's potential) is the terminal reward of the prospective outcome: the initial state's
    # follows the terminal reward's mode.
    phi0 = terminal_reward(rp, env_params.initial_prospective, env_params.engagement.capture_radius_m)
    return env_params._replace(reward=rp, initial_potential=phi0)
