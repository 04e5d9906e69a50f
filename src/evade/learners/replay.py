"""The replay buffer of the off-policy learners (SAC, DDPG), on the device: fixed-size arrays in the
training state, written and sampled inside the compiled training loop, never copied to the host.

It is a ring: a batch of transitions (one from every parallel environment) goes to the slots after the
last one written, wrapping at the capacity, so the oldest are overwritten first. It is part of the
checkpoint, which keeps a resumed run bitwise the one never stopped.

`next_obs` is the observation the transition led to: for an episode that ended, the last one of that
episode (the environment's `final_observation`), not the next episode's first. `terminated` cuts the
bootstrap; a time-limit truncation does not (the value of `next_obs` is bootstrapped).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp


class Batch(NamedTuple):
    obs: jnp.ndarray  # (n, obs_size) float32
    action: jnp.ndarray  # (n, action_size) float32, in [-1, 1]
    reward: jnp.ndarray  # (n,) float32, as learned from (scaled)
    next_obs: jnp.ndarray  # (n, obs_size) float32
    terminated: jnp.ndarray  # (n,) bool: the episode ended by its own termination (no bootstrap)


class ReplayBuffer(NamedTuple):
    data: Batch  # arrays of leading size `capacity`
    pos: jnp.ndarray  # int32: the next slot written
    size: jnp.ndarray  # int32: slots filled (<= capacity)

    @property
    def capacity(self) -> int:
        return self.data.reward.shape[0]


def init(capacity: int, obs_size: int, action_size: int) -> ReplayBuffer:
    f = jnp.float32
    data = Batch(jnp.zeros((capacity, obs_size), f), jnp.zeros((capacity, action_size), f), jnp.zeros((capacity,), f),
                 jnp.zeros((capacity, obs_size), f), jnp.zeros((capacity,), bool))
    zero = jnp.zeros((), jnp.int32)
    return ReplayBuffer(data, zero, zero)


def add(buffer: ReplayBuffer, batch: Batch) -> ReplayBuffer:
    """Write a batch of n transitions (n <= capacity) into the slots pos, pos+1, ... (mod capacity)."""
    cap = buffer.capacity
    n = batch.reward.shape[0]
    if n > cap:
        raise ValueError(f"a batch of {n} transitions does not fit a replay buffer of {cap}")
    idx = (buffer.pos + jnp.arange(n, dtype=jnp.int32)) % cap
    data = jax.tree_util.tree_map(lambda store, x: store.at[idx].set(x.astype(store.dtype)), buffer.data, batch)
    return ReplayBuffer(data, (buffer.pos + n) % cap, jnp.minimum(buffer.size + n, cap))


def sample(buffer: ReplayBuffer, key, n: int) -> Batch:
    """n transitions drawn uniformly, with replacement, from the filled slots."""
    idx = jax.random.randint(key, (n,), 0, jnp.maximum(buffer.size, 1))
    return jax.tree_util.tree_map(lambda store: store[idx], buffer.data)
