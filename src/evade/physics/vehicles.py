"""The two vehicles as data (mass, area, polar) plus a small force function each (scenario page,
"Escape flight vehicle" and "Pursuit flight vehicle")."""

from typing import NamedTuple

import jax.numpy as jnp

from evade.physics import vec
from evade.physics.frames import VelocityFrame


class GliderParams(NamedTuple):
    """The escape flight vehicle (EFV): a bank-to-turn glider, no thrust."""

    mass_kg: float
    area_m2: float
    cl0: float
    cla_per_rad: float
    cd0: float
    k_induced: float


class PursuerParams(NamedTuple):
    """The pursuit flight vehicle (PFV): axisymmetric, skid-to-turn, constant thrust along the body."""

    mass_kg: float
    area_m2: float
    cna_per_rad: float
    cd0: float
    k_induced: float
    thrust_n: float


class GliderCommand(NamedTuple):
    """The glider's commands with the heel's trigonometry done once per step, not once per RK stage."""

    alpha_rad: jnp.ndarray
    cos_heel: jnp.ndarray
    sin_heel: jnp.ndarray


def glider_command(alpha_rad, heel_rad) -> GliderCommand:
    return GliderCommand(alpha_rad, jnp.cos(heel_rad), jnp.sin(heel_rad))


class PursuerCommand(NamedTuple):
    """The pursuer's commands with their trigonometry done once per step."""

    alpha_rad: jnp.ndarray
    beta_rad: jnp.ndarray
    cos_alpha: jnp.ndarray
    sin_alpha: jnp.ndarray
    cos_beta: jnp.ndarray
    sin_beta: jnp.ndarray


def pursuer_command(alpha_rad, beta_rad) -> PursuerCommand:
    return PursuerCommand(
        alpha_rad, beta_rad, jnp.cos(alpha_rad), jnp.sin(alpha_rad), jnp.cos(beta_rad), jnp.sin(beta_rad)
    )


def dynamic_pressure_pa(density_kgpm3, v_mps):
    return 0.5 * density_kgpm3 * vec.dot(v_mps, v_mps)


def glider_lift_coefficient(alpha_rad, p: GliderParams):
    return p.cl0 + p.cla_per_rad * alpha_rad


def glider_force_n(q_pa, frame: VelocityFrame, cmd: GliderCommand, p: GliderParams):
    """q S_E [-C_D x_v + C_L (cos g y_v + sin g z_v)], C_L = C_L0 + C_La a, C_D = C_D0 + k C_L^2.
    Positive heel tilts the lift toward +z_v."""
    cl = glider_lift_coefficient(cmd.alpha_rad, p)
    cd = p.cd0 + p.k_induced * cl * cl
    lift_dir = cmd.cos_heel * frame.y + cmd.sin_heel * frame.z
    return q_pa * p.area_m2 * (cl * lift_dir - cd * frame.x)


def pursuer_force_n(q_pa, frame: VelocityFrame, cmd: PursuerCommand, p: PursuerParams):
    """Thrust T_P [cos a cos b x_v + sin a y_v - cos a sin b z_v] plus aerodynamics
    q S_P [-C_D x_v + C_Na a y_v - C_Na b z_v], C_D = C_D0 + k_P C_Na^2 (a^2 + b^2)."""
    ca, sa, cb, sb = cmd.cos_alpha, cmd.sin_alpha, cmd.cos_beta, cmd.sin_beta
    alpha, beta = cmd.alpha_rad, cmd.beta_rad
    cd = p.cd0 + p.k_induced * p.cna_per_rad**2 * (alpha * alpha + beta * beta)
    qs = q_pa * p.area_m2
    fx = p.thrust_n * ca * cb - qs * cd
    fy = p.thrust_n * sa + qs * p.cna_per_rad * alpha
    fz = -p.thrust_n * ca * sb - qs * p.cna_per_rad * beta
    return fx * frame.x + fy * frame.y + fz * frame.z
