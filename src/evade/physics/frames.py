"""Frames and line-of-sight geometry (scenario page, "Frames" and "Line of sight").

Vectors are arrays of shape (3,) in the geocentric frame unless a name says otherwise ("_l" for launch
axes). Angles are radians.
"""

from typing import NamedTuple

import jax.numpy as jnp

from evade.physics import vec


def local_up(r_m):
    """Spherical-Earth local up u = r/|r|."""
    return vec.unit(r_m)


def altitude_m(r_m, radius_m):
    """Spherical-Earth altitude h = |r| - Re."""
    return vec.norm(r_m) - radius_m


class LaunchFrame(NamedTuple):
    """The pursuer's launch frame: axes as the columns of `axes` (C = [x_L y_L z_L]) and its origin on
    the surface below the launch point."""

    axes: jnp.ndarray  # (3, 3)
    origin_m: jnp.ndarray  # (3,)


def launch_frame(latitude_rad, longitude_rad, azimuth_rad, radius_m) -> LaunchFrame:
    """x_L = cos A0 north + sin A0 east (horizontal), y_L = up, z_L = x_L x y_L."""
    sb, cb = jnp.sin(latitude_rad), jnp.cos(latitude_rad)
    sl, cl = jnp.sin(longitude_rad), jnp.cos(longitude_rad)
    up = jnp.array([cb * cl, cb * sl, sb])
    north = jnp.array([-sb * cl, -sb * sl, cb])
    east = jnp.array([-sl, cl, 0.0])
    x_l = jnp.cos(azimuth_rad) * north + jnp.sin(azimuth_rad) * east
    z_l = vec.cross(x_l, up)
    return LaunchFrame(jnp.stack([x_l, up, z_l], axis=1), radius_m * up)


def to_launch_axes(axes, v):
    """Components of a geocentric vector in launch axes: C^T v."""
    return vec.transpose_apply(axes, v)


class VelocityFrame(NamedTuple):
    x: jnp.ndarray
    y: jnp.ndarray
    z: jnp.ndarray


def velocity_frame(r_m, v_mps) -> VelocityFrame:
    """x_v = v/|v|, z_v = unit(x_v x u), y_v = z_v x x_v (u the local up)."""
    x_v = vec.unit(v_mps)
    z_v = vec.unit(vec.cross(x_v, r_m))  # r and u differ only in length
    y_v = vec.cross(z_v, x_v)
    return VelocityFrame(x_v, y_v, z_v)


def flight_path_angle_rad(r_m, v_mps):
    """theta = asin(x_v . u), the local flight-path angle."""
    return jnp.arcsin(vec.dot(v_mps, r_m) / (vec.norm(v_mps) * vec.norm(r_m)))


def cos_flight_path_angle(r_m, v_mps):
    """cos(theta) = sqrt(1 - (x_v . u)^2), without the arcsine."""
    s = vec.dot(v_mps, r_m) / (vec.norm(v_mps) * vec.norm(r_m))
    return jnp.sqrt(1.0 - s * s)


class LineOfSight(NamedTuple):
    """Pitch and yaw angles of the LOS from pursuer to evader in the shifted launch frame, and their
    rates (paper eq. 1)."""

    eps_rad: jnp.ndarray
    eta_rad: jnp.ndarray
    eps_dot_radps: jnp.ndarray
    eta_dot_radps: jnp.ndarray


def line_of_sight(delta_l_m, w_l_mps) -> LineOfSight:
    """LOS angles and analytic rates from the relative position Delta and velocity w in launch axes:
    eps = atan2(Dy, rho), eta = atan2(-Dz, Dx), rho = sqrt(Dx^2 + Dz^2), R^2 = rho^2 + Dy^2,
    eps_dot = (w_y rho - Dy (Dx w_x + Dz w_z)/rho) / R^2, eta_dot = (Dz w_x - Dx w_z) / rho^2."""
    dx, dy, dz = delta_l_m[0], delta_l_m[1], delta_l_m[2]
    wx, wy, wz = w_l_mps[0], w_l_mps[1], w_l_mps[2]
    rho2 = dx * dx + dz * dz
    rho = jnp.sqrt(rho2)
    range2 = rho2 + dy * dy
    eps = jnp.arctan2(dy, rho)
    eta = jnp.arctan2(-dz, dx)
    eps_dot = (wy * rho - dy * (dx * wx + dz * wz) / rho) / range2
    eta_dot = (dz * wx - dx * wz) / rho2
    return LineOfSight(eps, eta, eps_dot, eta_dot)
