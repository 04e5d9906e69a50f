"""From a scenario config to a calibrated engagement: parameters as JAX data and the initial state
(scenario page, "Initial state, and the calibration that fixes the free parameters").

The six unknowns are solved together at construction by scipy's hybrid Powell root finder on a
jitted float64 residual (finite-difference Jacobian: it converges to ~1e-13 in about 35 evaluations,
and compiles in a quarter of the time jax.jacfwd needs), to a residual below 1e-9.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import scipy.optimize

from evade.engagement.config import ScenarioConfig
from evade.engagement.dynamics import (
    EngagementParams,
    EngagementState,
    density_at,
    efv_acceleration,
    gravity_at,
    pfv_acceleration,
    relative_launch,
)
from evade.physics import frames, vec, vehicles
from evade.physics.constants import G0_MPS2

RESIDUAL_TOLERANCE = 1e-9
"""Largest accepted calibration residual (each equation in its own SI unit: m/s^2, m/s^2, m/s^2,
m/s^2, rad/s, rad)."""

# The unknowns x, in order: the EFV's velocity elevation in launch axes (rad), S_E (m^2), T_P (N),
# S_P (m^2), the LOS elevation eps0 (rad) and the EFV's heading offset (rad).


class CalibrationError(RuntimeError):
    """The calibration did not converge for this config."""


class _Targets(NamedTuple):
    distance_m: float
    efv_speed_mps: float
    efv_accel_mps2: float
    efv_cmd: jnp.ndarray  # (2,) alpha, heel
    pfv_speed_mps: float
    pfv_accel_mps2: float
    pfv_cmd: jnp.ndarray  # (2,) alpha, beta
    pfv_altitude_m: float
    nav_ratio: float


def _initial_kinematics(x, params: EngagementParams, t: _Targets):
    """Initial geocentric positions and velocities for the unknowns x."""
    theta, _, _, _, eps0, heading_offset = x
    axes = params.launch_axes
    x_l, y_l = axes[:, 0], axes[:, 1]
    r_p = (params.earth_radius_m + t.pfv_altitude_m) * y_l
    v_p = t.pfv_speed_mps * x_l
    r_e = r_p + t.distance_m * (jnp.cos(eps0) * x_l + jnp.sin(eps0) * y_l)
    psi = jnp.pi + heading_offset
    v_e_l = t.efv_speed_mps * jnp.array(
        [jnp.cos(theta) * jnp.cos(psi), jnp.sin(theta), -jnp.cos(theta) * jnp.sin(psi)]
    )
    return r_e, axes @ v_e_l, r_p, v_p


def _with_unknowns(x, params: EngagementParams) -> EngagementParams:
    return params._replace(
        efv=params.efv._replace(area_m2=x[1]), pfv=params.pfv._replace(area_m2=x[3], thrust_n=x[2])
    )


def _pn_gains(params: EngagementParams, r_e, v_e, r_p, v_p, t: _Targets):
    """Vc0, K1 = N' Vc0 / g0 and K2 = alpha_P / n_P0 at t0."""
    delta, w = relative_launch(params, r_e, v_e, r_p, v_p)
    vc0 = -vec.dot(delta, w) / vec.norm(delta)
    k1 = t.nav_ratio * vc0 / G0_MPS2
    n_p0 = vec.norm(gravity_at(params, r_p)) * jnp.cos(frames.flight_path_angle_rad(r_p, v_p)) / G0_MPS2
    return vc0, k1, t.pfv_cmd[0] / n_p0


@jax.jit
def _residual(x, params: EngagementParams, t: _Targets):
    p = _with_unknowns(x, params)
    r_e, v_e, r_p, v_p = _initial_kinematics(x, p, t)
    # 1. EFV dV/dt
    a_e = efv_acceleration(p, r_e, v_e, t.efv_cmd)
    res1 = vec.dot(a_e, v_e) / vec.norm(v_e) - t.efv_accel_mps2
    # 2. EFV specific lift along the lift direction = |g| cos(theta_loc): a straight glide
    rho = density_at(p, r_e)
    q = vehicles.dynamic_pressure_pa(rho, v_e)
    lift = q * p.efv.area_m2 * vehicles.glider_lift_coefficient(t.efv_cmd[0], p.efv) / p.efv.mass_kg
    g_e = vec.norm(gravity_at(p, r_e))
    res2 = lift - g_e * jnp.cos(frames.flight_path_angle_rad(r_e, v_e))
    # 3. PFV dV/dt
    a_p = pfv_acceleration(p, r_p, v_p, t.pfv_cmd)
    res3 = vec.dot(a_p, v_p) / vec.norm(v_p) - t.pfv_accel_mps2
    # 4. PFV specific force of aerodynamics and thrust along y_v = n_P0 g0 (straight flight)
    frame_p = frames.velocity_frame(r_p, v_p)
    q_p = vehicles.dynamic_pressure_pa(density_at(p, r_p), v_p)
    f_p = vehicles.pursuer_force_n(q_p, frame_p, vehicles.pursuer_command(t.pfv_cmd[0], t.pfv_cmd[1]), p.pfv) / p.pfv.mass_kg
    g_p = vec.norm(gravity_at(p, r_p))
    res4 = vec.dot(f_p, frame_p.y) - g_p * jnp.cos(frames.flight_path_angle_rad(r_p, v_p))
    # 5. collision course in pitch; 6. PN's beta at t0 equals Table 4's
    los = frames.line_of_sight(*relative_launch(p, r_e, v_e, r_p, v_p))
    _, k1, k2 = _pn_gains(p, r_e, v_e, r_p, v_p, t)
    res5 = los.eps_dot_radps
    res6 = k2 * k1 * los.eta_dot_radps - t.pfv_cmd[1]
    return jnp.stack([res1, res2, res3, res4, res5, res6])


@dataclass(frozen=True)
class Calibration:
    """The solved unknowns and the quantities derived from them, for reports (degrees at this edge)."""

    theta_e0_local_deg: float
    theta_launch_deg: float
    efv_area_m2: float
    eps0_deg: float
    heading_offset_deg: float
    pfv_area_m2: float
    pfv_thrust_n: float
    closing_speed_mps: float
    k1_s: float
    k2_deg_per_g: float
    efv_altitude_m: float
    residual_max: float
    iterations: int


@dataclass(frozen=True)
class Scenario:
    """A calibrated scenario: its config, the calibration, the JAX parameters and the initial state."""

    config: ScenarioConfig
    calibration: Calibration
    params: EngagementParams
    initial_state: EngagementState


def _uncalibrated_params(cfg: ScenarioConfig) -> EngagementParams:
    f64 = partial(jnp.asarray, dtype=jnp.float64)
    rad = lambda deg: f64(math.radians(deg))  # noqa: E731
    launch = frames.launch_frame(
        rad(cfg.launch.latitude_deg), rad(cfg.launch.longitude_deg), rad(cfg.launch.azimuth_deg),
        f64(cfg.earth.radius_m),
    )
    e, p = cfg.efv, cfg.pfv
    return EngagementParams(
        dt_s=f64(cfg.simulation.dt_s),
        max_steps=jnp.asarray(cfg.max_steps, dtype=jnp.int32),
        capture_radius_m=f64(cfg.simulation.capture_radius_m),
        earth_radius_m=f64(cfg.earth.radius_m),
        mu_m3ps2=f64(cfg.earth.mu_m3ps2),
        j2=f64(cfg.earth.j2 if cfg.physics.j2_enabled else 0.0),
        aero_scale=f64(1.0),
        floor_enabled=jnp.asarray(cfg.physics.floor_enabled),
        launch_axes=launch.axes,
        efv=vehicles.GliderParams(
            f64(e.mass_kg), f64(float("nan")), f64(e.cl0), f64(e.cla_per_rad), f64(e.cd0), f64(e.k_induced)
        ),
        pfv=vehicles.PursuerParams(
            f64(p.mass_kg), f64(float("nan")), f64(p.cna_per_rad), f64(p.cd0), f64(p.k_induced),
            f64(float("nan")),
        ),
        efv_alpha_limit_rad=rad(e.alpha_limit_deg),
        efv_heel_limit_rad=rad(e.heel_limit_deg),
        efv_rate_limit_rad=rad(e.rate_limit_deg_per_step),
        pfv_command_limit_rad=rad(p.command_limit_deg),
        k1_s=f64(float("nan")),
        k2_rad_per_g=f64(float("nan")),
        gravity_compensation=f64(p.gravity_compensation),
    )


def _targets(cfg: ScenarioConfig) -> _Targets:
    i = cfg.initial
    return _Targets(
        i.distance_m, i.efv_speed_mps, i.efv_accel_mps2,
        jnp.radians(jnp.array([i.efv_alpha_deg, i.efv_heel_deg])),
        i.pfv_speed_mps, i.pfv_accel_mps2,
        jnp.radians(jnp.array([i.pfv_alpha_deg, i.pfv_beta_deg])),
        i.pfv_altitude_m, cfg.pfv.nav_ratio,
    )


def _initial_guess(cfg: ScenarioConfig) -> np.ndarray:
    """A physical first guess: level flight and a level line of sight, areas from the lift balance at
    sea level, thrust from drag-free acceleration."""
    i = cfg.initial
    q_e = 0.5 * 1.2 * i.efv_speed_mps**2
    cl = cfg.efv.cl0 + cfg.efv.cla_per_rad * math.radians(i.efv_alpha_deg)
    area_e = cfg.efv.mass_kg * G0_MPS2 / (q_e * cl) if cl > 0 else 1.0
    q_p = 0.5 * 1.2 * i.pfv_speed_mps**2
    cn = cfg.pfv.cna_per_rad * math.radians(i.pfv_alpha_deg)
    area_p = cfg.pfv.mass_kg * G0_MPS2 / (q_p * cn) if cn > 0 else 0.1
    thrust = cfg.pfv.mass_kg * (i.pfv_accel_mps2 + 2.0)
    return np.array([0.0, area_e, thrust, area_p, 0.0, math.radians(i.efv_heading_offset_guess_deg)])


def _check_physical(cfg: ScenarioConfig, x, base: EngagementParams, targets: _Targets) -> None:
    """A root of the equations is not always a vehicle: a negative lift coefficient, for one, solves
    the lift balance with a negative area. Reject such configs by name."""
    problems = []
    if not x[1] > 0:
        problems.append(f"EFV reference area S_E = {float(x[1]):.4g} m^2 (the lift coefficient at "
                        f"initial.efv_alpha_deg = {cfg.initial.efv_alpha_deg} deg must be positive)")
    if not x[3] > 0:
        problems.append(f"PFV reference area S_P = {float(x[3]):.4g} m^2")
    if not x[2] >= 0:
        problems.append(f"PFV thrust T_P = {float(x[2]):.4g} N (initial.pfv_accel_mps2 is more than thrust can give)")
    r_e = _initial_kinematics(x, _with_unknowns(x, base), targets)[0]
    h_e = float(frames.altitude_m(r_e, base.earth_radius_m))
    if not h_e > 0:
        problems.append(f"EFV initial altitude {h_e:.4g} m (below the ground)")
    if problems:
        raise CalibrationError("the calibration has no physical solution for this config: " + "; ".join(problems))


def calibrate(cfg: ScenarioConfig) -> tuple[EngagementParams, EngagementState, Calibration]:
    """Solve the six unknowns for cfg; raise CalibrationError if the residual stays above 1e-9."""
    base = _uncalibrated_params(cfg)
    targets = _targets(cfg)
    fun = lambda x: np.asarray(_residual(jnp.asarray(x), base, targets))  # noqa: E731
    x = _initial_guess(cfg)
    sol = None
    for _ in range(3):  # restart from the last iterate: hybr sometimes stalls short of 1e-9
        sol = scipy.optimize.root(fun, x, method="hybr", options={"xtol": 1e-15})
        x = sol.x
        if np.max(np.abs(fun(x))) < RESIDUAL_TOLERANCE:
            break
    residual = float(np.max(np.abs(fun(x))))
    if not residual < RESIDUAL_TOLERANCE:
        raise CalibrationError(
            f"the scenario calibration did not converge (largest residual {residual:.3g} > "
            f"{RESIDUAL_TOLERANCE:g}; {sol.message}). The config's initial state may be infeasible: "
            f"check [initial] and the vehicles' polars."
        )
    x = jnp.asarray(x)
    _check_physical(cfg, x, base, targets)
    params = _with_unknowns(x, base)
    r_e, v_e, r_p, v_p = _initial_kinematics(x, params, targets)
    vc0, k1, k2 = _pn_gains(params, r_e, v_e, r_p, v_p, targets)
    params = params._replace(k1_s=k1, k2_rad_per_g=k2)
    state = EngagementState(
        r_e, v_e, r_p, v_p, targets.efv_cmd, targets.pfv_cmd, jnp.asarray(0, dtype=jnp.int32)
    )
    deg = lambda v: float(np.degrees(float(v)))  # noqa: E731
    cal = Calibration(
        theta_e0_local_deg=deg(frames.flight_path_angle_rad(r_e, v_e)),
        theta_launch_deg=deg(x[0]),
        efv_area_m2=float(x[1]),
        eps0_deg=deg(x[4]),
        heading_offset_deg=deg(x[5]),
        pfv_area_m2=float(x[3]),
        pfv_thrust_n=float(x[2]),
        closing_speed_mps=float(vc0),
        k1_s=float(k1),
        k2_deg_per_g=deg(k2),
        efv_altitude_m=float(frames.altitude_m(r_e, params.earth_radius_m)),
        residual_max=residual,
        iterations=int(sol.nfev),
    )
    return params, state, cal


def build_scenario(cfg: ScenarioConfig | None = None) -> Scenario:
    """Calibrate cfg (the scenario page's defaults when None) and apply the simulation-only switches."""
    cfg = cfg or ScenarioConfig()
    params, state, cal = calibrate(cfg)
    if not cfg.physics.aerodynamics_enabled:
        params = params._replace(aero_scale=jnp.asarray(0.0))
    if not cfg.physics.thrust_enabled:
        params = params._replace(pfv=params.pfv._replace(thrust_n=jnp.asarray(0.0)))
    return Scenario(cfg, cal, params, state)
