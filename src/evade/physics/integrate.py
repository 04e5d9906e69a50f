"""Explicit Runge-Kutta steps over pytrees: classical RK4 for the engagement (scenario page, "One
step", item 3), and Heun's second-order method, which the virtual engagement may use at half the
cost.

Both methods have a Butcher tableau whose only nonzero entries below the diagonal are a_{i,i-1}, so
stage i is y + a_i dt k_{i-1}, and the step is y + dt/d (b_1 k_1 + ... + b_s k_s). The stages after
the first run in a `lax.scan`, so a step traces the derivative twice (the first stage, and the scan's
body), not once per stage: the programs that fly an engagement compile two to three times faster
(benchmarks/bench_integrator.py). The arithmetic is the unrolled
formula's, in the same order; XLA compiles it apart, so the two agree to rounding, a few ulps a step
(tests/test_physics.py)."""

import jax
import jax.numpy as jnp


def _tree(f, *trees):
    return jax.tree_util.tree_map(f, *trees)


def _explicit_step(f, y, dt, a, b, d):
    """One step of the explicit method with stage coefficients a_i (i >= 2), weights b_i (b_1 = 1) and
    the weights' divisor d: y + dt/d (k1 + b_2 k2 + ...). Returns (y_next, k1), k1 = f(y) the
    derivative at the start."""
    k1 = f(y)

    def stage(carry, ab):
        total, k = carry
        a_i, b_i = ab[0], ab[1]
        # The coefficients in each leaf's dtype (a float32 state stays float32, as it does with the
        # Python floats of the unrolled formula and a Python dt).
        k_i = f(_tree(lambda yi, ki: yi + (a_i * dt).astype(ki.dtype) * ki, y, k))
        return (_tree(lambda s, ki: s + b_i.astype(ki.dtype) * ki, total, k_i), k_i), None

    (total, _), _ = jax.lax.scan(stage, (k1, k1), jnp.stack([jnp.asarray(a), jnp.asarray(b)], axis=1))
    return _tree(lambda yi, s: yi + dt / d * s, y, total), k1


def rk4_step(f, y, dt):
    """One classical RK4 step of dy/dt = f(y), autonomous over the step (commands held):
    y + dt/6 (k1 + 2 k2 + 2 k3 + k4), k2 = f(y + dt/2 k1), k3 = f(y + dt/2 k2), k4 = f(y + dt k3).

    Returns (y_next, k1); k1 = f(y) is the derivative at the start, reused for closest-approach
    refinement."""
    return _explicit_step(f, y, dt, (0.5, 0.5, 1.0), (2.0, 2.0, 1.0), 6.0)


def heun_step(f, y, dt):
    """One step of Heun's method (explicit trapezoid, order 2): y + dt/2 (k1 + k2), k2 = f(y + dt k1).
    Returns (y_next, k1) like rk4_step."""
    return _explicit_step(f, y, dt, (1.0,), (1.0,), 2.0)


INTEGRATORS = {"rk4": rk4_step, "heun": heun_step}
