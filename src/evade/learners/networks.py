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


BETA_MIN = 1e-3
"""The smallest concentration (a mean at +-1 in float32 would make one 0)."""
BETA_EDGE = 1e-6
"""A Beta sample is kept this far inside (0, 1): float32 sampling can return 0 or 1 exactly, where the
log-density of concentrations above 1 is -inf."""


class BetaActor(nn.Module):
    """A Beta policy on the action range (Chou, Maturana and Scherer 2017), parameterised by its mean
    and a state-independent concentration, as the Gaussian by its mean and log-std: per action
    dimension the mean action m = tanh(.) of the MLP's output, the concentration kappa =
    exp(log_concentration) (a parameter), and a = 2 x - 1 with x ~ Beta((1 + m) kappa / 2,
    (1 - m) kappa / 2). kappa = 2 at m = 0 is the uniform distribution; below 2 the mass leans to
    the limits, as a clipped wide Gaussian's. Returns the mean action and log(kappa), as the
    Gaussian actor its mean and log-std (beta_concentrations makes alpha and beta of them). Every
    sample lies in the range, so the environment's clip never acts: the mean action is the average
    of the actions flown, where a Gaussian's clipped samples average less than its mean near a
    limit (docs/training.md, "The clip's bias")."""

    hidden: Sequence[int]
    action_size: int = 2
    init_concentration: float = 2.0

    @nn.compact
    def __call__(self, obs):
        mean = jnp.tanh(MLP(self.hidden, self.action_size, out_scale=0.01)(obs))
        log_conc = self.param("log_concentration", nn.initializers.constant(jnp.log(self.init_concentration)),
                              (self.action_size,))
        return mean, log_conc


def beta_concentrations(mean, log_concentration):
    """alpha, beta = (1 + m) kappa / 2, (1 - m) kappa / 2 stacked as (..., 2, action_size), each at
    least BETA_MIN."""
    kappa = jnp.exp(log_concentration)
    conc = jnp.stack([0.5 * (1.0 + mean) * kappa, 0.5 * (1.0 - mean) * kappa], axis=-2)
    return jnp.maximum(conc, BETA_MIN)


def beta_sample(key, conc):
    """An action in [-1, 1] per row of the concentrations (..., 2, action_size)."""
    conc = conc.astype(jnp.float32)
    x = jax.random.beta(key, conc[..., 0, :], conc[..., 1, :], dtype=jnp.float32)
    return 2.0 * jnp.clip(x, BETA_EDGE, 1.0 - BETA_EDGE) - 1.0


def beta_log_prob(conc, action):
    """Log-density of the action a = 2 x - 1 (the Jacobian's log 2 per dimension included)."""
    x = jnp.clip(0.5 * (action + 1.0), BETA_EDGE, 1.0 - BETA_EDGE)
    a, b = conc[..., 0, :], conc[..., 1, :]
    logp = (a - 1.0) * jnp.log(x) + (b - 1.0) * jnp.log1p(-x) - jax.scipy.special.betaln(a, b) - jnp.log(2.0)
    return jnp.sum(logp, axis=-1)


def beta_entropy(conc):
    """Differential entropy of the action (on [-1, 1]), summed over its dimensions."""
    a, b = conc[..., 0, :], conc[..., 1, :]
    dg = jax.scipy.special.digamma
    h = (jax.scipy.special.betaln(a, b) - (a - 1.0) * dg(a) - (b - 1.0) * dg(b) + (a + b - 2.0) * dg(a + b)
         + jnp.log(2.0))
    return jnp.sum(h, axis=-1)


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
