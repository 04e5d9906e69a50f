"""Actor and critic networks shared by the learners.

The actor's hidden layers are the paper's Table 1 (ReLU); its Gaussian policy has a
state-independent log-std. The critic is an MLP of the same hidden sizes (ReLU): the paper does not
describe its critic, and matching the actor keeps the 24-configuration sweep one knob per network.
Parameters are float32 (evade turns on JAX's x64 for the physics; networks choose their own dtype).
"""

from __future__ import annotations

import functools
from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

PAPER_ARCHITECTURES = ((64, 64), (128, 128), (256, 256), (64, 64, 64), (128, 128, 128), (256, 256, 256))
"""Table 1's hidden layers (inputs 8, outputs 2)."""


def parse_arch(text: str) -> tuple[int, ...]:
    """'256,256,256' -> (256, 256, 256), with an error that names the problem."""
    try:
        sizes = tuple(int(s) for s in text.split(","))
    except ValueError:
        raise ValueError(f"--arch {text!r}: expected comma-separated layer sizes such as 256,256,256") from None
    if not sizes or any(s < 1 or s > 4096 for s in sizes):
        raise ValueError(f"--arch {text!r}: each layer size must be between 1 and 4096")
    return sizes


@functools.lru_cache(maxsize=64)
def _compiled_init(module: nn.Module):
    return jax.jit(module.init)


def init_network(module: nn.Module, key, x):
    """`module.init(key, x)`, compiled on its own and kept per module (flax modules compare by their
    fields). The learners' `init` runs outside jit and calls this for each network, so learners with
    the same network, in one process or (through the compile cache) in several, share its program:
    a network's initialisation (the orthogonal initialiser's normal draws and QR) took about 1.7 s to
    compile, a learner's whole `init` compiled as one program 4-5 s (docs/testing.md)."""
    return _compiled_init(module)(key, x)


class MLP(nn.Module):
    hidden: Sequence[int]
    out: int
    out_scale: float = 1.0

    @nn.compact
    def __call__(self, x):
        x = x.astype(jnp.float32)
        for h in self.hidden:
            x = nn.relu(nn.Dense(h, kernel_init=nn.initializers.orthogonal(jnp.sqrt(2.0)))(x))
        return nn.Dense(self.out, kernel_init=nn.initializers.orthogonal(self.out_scale))(x)


class GaussianActor(nn.Module):
    """Mean action (pre-clip) from the observation, and a state-independent log-std."""

    hidden: Sequence[int]
    action_size: int = 2
    init_log_std: float = -0.5

    @nn.compact
    def __call__(self, obs):
        mean = MLP(self.hidden, self.action_size, out_scale=0.01)(obs)
        log_std = self.param("log_std", nn.initializers.constant(self.init_log_std), (self.action_size,))
        return mean, log_std


class Critic(nn.Module):
    hidden: Sequence[int]

    @nn.compact
    def __call__(self, obs):
        return MLP(self.hidden, 1)(obs)[..., 0]


def gaussian_log_prob(mean, log_std, action):
    z = (action - mean) * jnp.exp(-log_std)
    return jnp.sum(-0.5 * z * z - log_std - 0.5 * jnp.log(2.0 * jnp.pi), axis=-1)


def gaussian_entropy(log_std):
    return jnp.sum(log_std + 0.5 * jnp.log(2.0 * jnp.pi * jnp.e), axis=-1)
