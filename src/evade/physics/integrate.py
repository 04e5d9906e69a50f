"""Explicit Runge-Kutta steps over pytrees: classical RK4 for the engagement (scenario page, "One
step", item 3), and Heun's second-order method, which the virtual engagement may use at half the
cost."""

import jax


def _axpy(a, x, y):
    return jax.tree_util.tree_map(lambda xi, yi: yi + a * xi, x, y)


def rk4_step(f, y, dt):
    """One classical RK4 step of dy/dt = f(y), autonomous over the step (commands held).

    Returns (y_next, k1); k1 = f(y) is the derivative at the start, reused for closest-approach
    refinement."""
    k1 = f(y)
    k2 = f(_axpy(0.5 * dt, k1, y))
    k3 = f(_axpy(0.5 * dt, k2, y))
    k4 = f(_axpy(dt, k3, y))
    y_next = jax.tree_util.tree_map(
        lambda yi, a, b, c_, d: yi + dt / 6.0 * (a + 2.0 * b + 2.0 * c_ + d), y, k1, k2, k3, k4
    )
    return y_next, k1


def heun_step(f, y, dt):
    """One step of Heun's method (explicit trapezoid, order 2). Returns (y_next, k1) like rk4_step."""
    k1 = f(y)
    k2 = f(_axpy(dt, k1, y))
    y_next = jax.tree_util.tree_map(lambda yi, a, b: yi + 0.5 * dt * (a + b), y, k1, k2)
    return y_next, k1


INTEGRATORS = {"rk4": rk4_step, "heun": heun_step}
