"""3-vector algebra written out component by component.

Written out so that the same code reads the same for a (3,) vector and, under `vmap`, a (B, 3) batch
(no reductions over the component axis). It is not a speed-up: an ad-hoc comparison on this 2-core
machine found the batched simulation no faster than with jnp.dot / jnp.cross / jnp.linalg.norm.
"""

import jax.numpy as jnp


def dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def norm(a):
    return jnp.sqrt(dot(a, a))


def unit(a):
    return a / norm(a)


def cross(a, b):
    return jnp.stack(
        [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
    )


def transpose_apply(m, v):
    """m^T v for a (3, 3) matrix: the components of v along m's columns."""
    return jnp.stack([dot(m[:, 0], v), dot(m[:, 1], v), dot(m[:, 2], v)])
