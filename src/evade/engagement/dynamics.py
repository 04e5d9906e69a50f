"""The engagement's state, its parameters as data, and one step of the paper's Fig. 3
(scenario page, "One step").

Everything here is a pure function of pytrees, so one engagement jits and a batch is a vmap away,
over initial states and over parameters alike.
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp

from evade.physics import atmosphere, frames, gravity, integrate, vec, vehicles
from evade.physics.constants import G0_MPS2


class EngagementParams(NamedTuple):
    """Every constant of one engagement, as JAX data (radians, SI)."""

    dt_s: jnp.ndarray
    max_steps: jnp.ndarray
    capture_radius_m: jnp.ndarray
    earth_radius_m: jnp.ndarray
    mu_m3ps2: jnp.ndarray
    j2: jnp.ndarray  # 0 when J2 is switched off
    aero_scale: jnp.ndarray  # 1 with aerodynamics, 0 without
    floor_enabled: jnp.ndarray  # bool
    launch_axes: jnp.ndarray  # (3, 3), columns x_L, y_L, z_L
    efv: vehicles.GliderParams
    pfv: vehicles.PursuerParams
    efv_alpha_limit_rad: jnp.ndarray
    efv_heel_limit_rad: jnp.ndarray
    efv_rate_limit_rad: jnp.ndarray  # per step
    pfv_command_limit_rad: jnp.ndarray
    k1_s: jnp.ndarray  # PN gain: load (g) per LOS rate (rad/s)
    k2_rad_per_g: jnp.ndarray  # angle per load
    gravity_compensation: jnp.ndarray  # b
    pfv_lag_s: jnp.ndarray | None = None
    """Time constant of a first-order lag between PN's commands and the angles the PFV flies (s);
    None (the scenario page's PFV): no lag, and none compiled, so the engagement is bitwise the
    unlagged one. Not a scenario-config field: set it on the calibrated parameters,
    `params._replace(pfv_lag_s=jnp.asarray(0.1))` (docs/robustness.md)."""


class EngagementState(NamedTuple):
    """The state at t_i = step * dt: geocentric positions and velocities, the EFV's commands
    (alpha, heel) in force over the step that ended at t_i, and the PFV's angles (alpha, beta) flown
    over that step: PN's commands, through the lag when `pfv_lag_s` > 0 (then also the lag's state)."""

    r_e: jnp.ndarray
    v_e: jnp.ndarray
    r_p: jnp.ndarray
    v_p: jnp.ndarray
    efv_cmd: jnp.ndarray  # (2,) alpha, heel
    pfv_cmd: jnp.ndarray  # (2,) alpha, beta
    step: jnp.ndarray  # int


class Kinematics(NamedTuple):
    """What RK4 integrates: both vehicles' positions and velocities."""

    r_e: jnp.ndarray
    v_e: jnp.ndarray
    r_p: jnp.ndarray
    v_p: jnp.ndarray


def gravity_at(params: EngagementParams, r_m):
    return gravity.gravity_mps2(r_m, params.mu_m3ps2, params.j2, params.earth_radius_m)


def density_at(params: EngagementParams, r_m):
    """Air density at r_m, zero when aerodynamics are switched off."""
    return params.aero_scale * atmosphere.density_kgpm3(frames.altitude_m(r_m, params.earth_radius_m))


def efv_acceleration(params: EngagementParams, r_m, v_mps, efv_cmd):
    """Specific force of the glider plus gravity (paper eq. 4, EFV); efv_cmd is (alpha, heel) or a
    GliderCommand."""
    if not isinstance(efv_cmd, vehicles.GliderCommand):
        efv_cmd = vehicles.glider_command(efv_cmd[0], efv_cmd[1])
    q = vehicles.dynamic_pressure_pa(density_at(params, r_m), v_mps)
    force = vehicles.glider_force_n(q, frames.velocity_frame(r_m, v_mps), efv_cmd, params.efv)
    return force / params.efv.mass_kg + gravity_at(params, r_m)


def pfv_acceleration(params: EngagementParams, r_m, v_mps, pfv_cmd):
    """Specific force of the pursuer (thrust and aerodynamics) plus gravity (paper eq. 4, PFV);
    pfv_cmd is (alpha, beta) or a PursuerCommand."""
    if not isinstance(pfv_cmd, vehicles.PursuerCommand):
        pfv_cmd = vehicles.pursuer_command(pfv_cmd[0], pfv_cmd[1])
    q = vehicles.dynamic_pressure_pa(density_at(params, r_m), v_mps)
    force = vehicles.pursuer_force_n(q, frames.velocity_frame(r_m, v_mps), pfv_cmd, params.pfv)
    return force / params.pfv.mass_kg + gravity_at(params, r_m)


def relative_launch(params: EngagementParams, r_e, v_e, r_p, v_p):
    """Relative position Delta and velocity w of the EFV from the PFV, in launch axes."""
    axes = params.launch_axes
    return frames.to_launch_axes(axes, r_e - r_p), frames.to_launch_axes(axes, v_e - v_p)


def line_of_sight(params: EngagementParams, state: EngagementState) -> frames.LineOfSight:
    return frames.line_of_sight(*relative_launch(params, state.r_e, state.v_e, state.r_p, state.v_p))


def pn_commands(params: EngagementParams, state: EngagementState):
    """The PFV's proportional navigation (paper eqs. 2, 3, with the scenario page's b):
    n_y = K1 eps_dot + b |g|/g0 cos theta_P, n_z = K1 eta_dot, alpha = sat(K2 n_y), beta = sat(K2 n_z),
    from the states at the start of the step."""
    los = line_of_sight(params, state)
    g_p = vec.norm(gravity_at(params, state.r_p))
    cos_theta_p = frames.cos_flight_path_angle(state.r_p, state.v_p)
    n_y = params.k1_s * los.eps_dot_radps + params.gravity_compensation * g_p / G0_MPS2 * cos_theta_p
    n_z = params.k1_s * los.eta_dot_radps
    lim = params.pfv_command_limit_rad
    return jnp.clip(params.k2_rad_per_g * jnp.stack([n_y, n_z]), -lim, lim)


def lag_pfv_command(params: EngagementParams, flown, commanded):
    """The angles the PFV flies over the coming step: a first-order lag d(delta)/dt = (u - delta)/tau
    from the angles `flown` over the step before toward PN's `commanded` u, held over the step.
    The update is the lag's exact solution over one step with u held,
    delta_{i+1} = delta_i + (1 - exp(-dt/tau)) (u_i - delta_i), and delta_{i+1} is flown over step i
    (so that tau = 0 flies u_i itself). A convex combination of saturated angles, it stays
    inside the saturation."""
    tau = params.pfv_lag_s
    lagged = tau > 0.0
    gain = -jnp.expm1(-params.dt_s / jnp.where(lagged, tau, 1.0))
    return jnp.where(lagged, flown + gain * (commanded - flown), commanded)


def limit_efv_command(params: EngagementParams, efv_cmd, delta):
    """Clip a command change to the rate limit, then the commands to their ranges (Fig. 3, stage 1)."""
    rate = params.efv_rate_limit_rad
    new = efv_cmd + jnp.clip(delta, -rate, rate)
    limits = jnp.stack([params.efv_alpha_limit_rad, params.efv_heel_limit_rad])
    return jnp.clip(new, -limits, limits)


def derivative(params: EngagementParams, efv_cmd, pfv_cmd):
    """d/dt of both vehicles' kinematics with the commands held."""
    efv_cmd = vehicles.glider_command(efv_cmd[0], efv_cmd[1])
    pfv_cmd = vehicles.pursuer_command(pfv_cmd[0], pfv_cmd[1])

    def f(y: Kinematics) -> Kinematics:
        return Kinematics(
            y.v_e,
            efv_acceleration(params, y.r_e, y.v_e, efv_cmd),
            y.v_p,
            pfv_acceleration(params, y.r_p, y.v_p, pfv_cmd),
        )

    return f


def step(params: EngagementParams, state: EngagementState, efv_cmd, integrator=integrate.rk4_step):
    """Advance t_i -> t_{i+1} with the EFV's (already limited) commands for this step: PN from the
    states at t_i (through the PFV's lag, `lag_pfv_command`), then classical RK4 (or another
    `integrate` step) with all commands held.

    Returns (next_state, efv_accel_at_start): the EFV's acceleration at t_i under this step's commands,
    which the closest-approach refinement needs."""
    pfv_cmd = pn_commands(params, state)
    if params.pfv_lag_s is not None:  # static: without a lag the graph is the unlagged one
        pfv_cmd = lag_pfv_command(params, state.pfv_cmd, pfv_cmd)
    y = Kinematics(state.r_e, state.v_e, state.r_p, state.v_p)
    y_next, k1 = integrator(derivative(params, efv_cmd, pfv_cmd), y, params.dt_s)
    nxt = EngagementState(*y_next, efv_cmd, pfv_cmd, state.step + 1)
    return nxt, k1.v_e


def distance_m(state: EngagementState):
    return vec.norm(state.r_e - state.r_p)


def select(pred, on_true, on_false):
    """Tree-wise jnp.where with a scalar predicate."""
    return jax.tree_util.tree_map(lambda a, b: jnp.where(pred, a, b), on_true, on_false)
