"""3-vector algebra written out component by component.

Under `vmap` a (3,) vector becomes a (B, 3) array; jnp.dot, jnp.cross and jnp.linalg.norm then lower
to reductions and gathers that split XLA's fusions. Written out, a whole force evaluation fuses into a
few loops over the batch: measured 2-4x faster batched on CPU (benchmarks/bench_sim.py).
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
