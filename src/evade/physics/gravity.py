"""Point-mass plus J2 gravity (scenario page, "Gravity and atmosphere")."""

import jax.numpy as jnp

from evade.physics import vec


def j2_potential(r_m, mu_m3ps2, j2, radius_m):
    """Gravitational potential U (m^2/s^2, with g = grad U) of point mass plus J2:
    U = mu/|r| [1 - J2 (Re/|r|)^2 (3 s^2 - 1)/2], s = z/|r|."""
    r = vec.norm(r_m)
    s = r_m[2] / r
    return mu_m3ps2 / r * (1.0 - j2 * (radius_m / r) ** 2 * (3.0 * s * s - 1.0) / 2.0)


def gravity_mps2(r_m, mu_m3ps2, j2, radius_m):
    """Gravitational acceleration at geocentric position r_m (3,), the gradient of j2_potential:
    g = -mu/|r|^3 [x(1 + f(1 - 5s^2)), y(1 + f(1 - 5s^2)), z(1 + f(3 - 5s^2))], f = 1.5 J2 (Re/|r|)^2.
    Set j2 = 0 for point-mass gravity."""
    r2 = vec.dot(r_m, r_m)
    r = jnp.sqrt(r2)
    s2 = r_m[2] * r_m[2] / r2
    f = 1.5 * j2 * radius_m * radius_m / r2
    scale = -mu_m3ps2 / (r2 * r)
    equatorial = 1.0 + f * (1.0 - 5.0 * s2)
    polar = 1.0 + f * (3.0 - 5.0 * s2)
    return scale * jnp.array([equatorial, equatorial, polar]) * r_m
