"""Float64 NumPy/SciPy reference of the pursuit-evasion engagement of docs/scenario.md.

Written for clarity, not speed, and independently of the JAX simulator it checks: vectors are
NumPy arrays of shape (3,), the integrator is a plain Python loop of classical RK4 steps, and the
calibration is solved with scipy.optimize from residual functions written here.

Conventions (scenario.md, plus those fixed by the project lead):
- State at t_i = i * dt (time from the step count). Step i goes t_i -> t_{i+1}:
  (1) the EFV's commands move toward the active schedule target by at most the rate limit
      (0.01 deg per step) in each angle, then are clipped to their ranges;
  (2) the PFV's PN commands are computed from the states at t_i;
  (3) both vehicles advance by one RK4 step, commands held.
- The engagement ends at the first n >= 1 with d(t_n) >= d(t_{n-1}) (and d(t_{n-1}) > 0), or when
  the EFV's altitude h(t_n) < 0 (crash, wins over the distance test), or is truncated at t_max.
- The PFV's lag (pfv_lag_s = tau > 0; docs/robustness.md): the angles flown over step i are the lag's
  state at t_{i+1} with PN's command u_i held over the step, delta_{i+1} = u_i + (delta_i - u_i)
  exp(-dt/tau); delta_0 is Table 4's (alpha_P, beta_P). tau = 0 flies u_i.
- Degrees appear only in the public API (config, schedule, commands, report); radians inside.

Public API: `calibrate`, `simulate`, `simulate_trajectory`, `integrate_segment_rk4`,
`integrate_segment_solve_ivp`, plus the physics functions (`gravity`, `atmosphere`, ...).
"""

from __future__ import annotations

import math

import numpy as np
from scipy.integrate import solve_ivp
from scipy.optimize import root

# --- Standard atmosphere constants (ICAO 1993 / US 1976), scenario.md "Gravity and atmosphere" ---
ATM_T0_K = 288.15  # sea-level temperature
ATM_P0_PA = 101325.0  # sea-level pressure
ATM_LAPSE_K_PER_M = 0.0065  # troposphere lapse rate (temperature falls with height)
ATM_H_TROPOPAUSE_M = 11000.0  # geopotential altitude of the tropopause
ATM_H_TOP_M = 20000.0  # top of the isothermal lower stratosphere (model validity)
# Base pressure of the isothermal layer: the ICAO 1993 table value (as `ambiance` uses). Carrying
# the troposphere formula up to 11 km instead gives 22632.040 Pa, 1.8e-6 relative above it, which
# would miss the scenario page's 1e-6 agreement with `ambiance` in the stratosphere.
ATM_P11_PA = 22632.0

# --- Defaults: every entry can be overridden by a keyword of calibrate()/simulate() ---
DEFAULTS = {
    # Earth (scenario.md "Frames", "Gravity and atmosphere")
    "earth_radius_m": 6378137.0,
    "mu_m3ps2": 3.986004418e14,
    "j2": 1.08263e-3,
    "g0_mps2": 9.80665,
    "atm_r0_m": 6356766.0,  # Earth radius used for geopotential altitude
    "atm_R_JpkgK": 287.05287,  # specific gas constant of air
    # Launch frame of the PFV
    "B0_deg": 0.0,
    "L0_deg": 0.0,
    "A0_deg": 0.0,
    # EFV: bank-to-turn glider
    "m_E_kg": 907.2,
    "C_L0_E": -0.15,
    "C_La_E_per_rad": 3.68,
    "C_D0_E": 0.051,
    "k_E": 0.45,
    "alpha_E_max_deg": 16.0,
    "heel_E_max_deg": 90.0,
    "rate_limit_deg": 0.01,  # per step, each command (Table 4)
    # PFV: skid-to-turn, PN
    "m_P_kg": 100.0,
    "C_Na_P_per_rad": 4.5,
    "C_D0_P": 0.04,
    "k_P": 0.10,
    "pfv_angle_max_deg": 20.0,
    "nav_ratio": 5.0,  # effective navigation ratio N'
    "b": 1.0,  # gravity compensation weight in n_y
    "pfv_lag_s": 0.0,  # first-order lag of the PFV's angles behind PN's commands (s); 0: none
    # Initial state (Table 4 and scenario.md "Initial state")
    "d0_m": 2000.0,
    "v_E0_mps": 98.0640,
    "a_E0_mps2": 0.9434,
    "alpha_E0_deg": 7.3443,
    "heel_E0_deg": -0.3755,
    "v_P0_mps": 72.2426,
    "a_P0_mps2": 0.5792,
    "alpha_P0_deg": 10.0898,
    "beta_P0_deg": 0.2869,
    "h_P0_m": 260.0,
    # Engagement
    "dt": 0.01,
    "t_max_s": 60.0,
    "capture_radius_m": 30.0,
}


def make_params(**overrides) -> dict:
    """The defaults with `overrides` applied; unknown keys are an error (no silent typos)."""
    unknown = set(overrides) - set(DEFAULTS)
    if unknown:
        raise KeyError(f"unknown parameter(s): {sorted(unknown)}")
    p = dict(DEFAULTS)
    p.update({k: float(v) for k, v in overrides.items()})
    return p


# =============================================================================================
# Small vector helpers
# =============================================================================================


def unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


# =============================================================================================
# Earth: altitude, gravity, atmosphere
# =============================================================================================


def altitude_m(r: np.ndarray, p: dict) -> float:
    """Spherical-Earth altitude h = |r| - Re."""
    return float(np.linalg.norm(r) - p["earth_radius_m"])


def local_up(r: np.ndarray) -> np.ndarray:
    return unit(r)


def gravity(r: np.ndarray, p: dict) -> np.ndarray:
    """Point mass + J2 gravity acceleration (scenario.md "Gravity and atmosphere")."""
    x, y, z = r
    rn = float(np.linalg.norm(r))
    s = z / rn
    f = 1.5 * p["j2"] * (p["earth_radius_m"] / rn) ** 2
    c = -p["mu_m3ps2"] / rn**3
    return np.array(
        [
            c * x * (1.0 + f * (1.0 - 5.0 * s * s)),
            c * y * (1.0 + f * (1.0 - 5.0 * s * s)),
            c * z * (1.0 + f * (3.0 - 5.0 * s * s)),
        ]
    )


def atmosphere(h_m: float, p: dict) -> tuple[float, float, float]:
    """ICAO standard atmosphere, closed form on geopotential altitude.

    Input: geometric altitude h (m). Returns (temperature K, pressure Pa, density kg/m^3).
    Troposphere (H <= 11 km geopotential, linear lapse from the sea-level values; also used below
    sea level) and the isothermal lower stratosphere (11-20 km, from the tabulated base pressure);
    above 20 km the model is not defined here and a ValueError is raised.
    """
    g0 = p["g0_mps2"]
    R = p["atm_R_JpkgK"]
    r0 = p["atm_r0_m"]
    H = r0 * h_m / (r0 + h_m)
    if H > ATM_H_TOP_M:
        raise ValueError(f"geopotential altitude {H} m above the modelled layers")
    if H <= ATM_H_TROPOPAUSE_M:
        T = ATM_T0_K - ATM_LAPSE_K_PER_M * H
        P = ATM_P0_PA * (T / ATM_T0_K) ** (g0 / (R * ATM_LAPSE_K_PER_M))
    else:
        T11 = ATM_T0_K - ATM_LAPSE_K_PER_M * ATM_H_TROPOPAUSE_M  # 216.65 K
        T = T11
        P = ATM_P11_PA * math.exp(-g0 * (H - ATM_H_TROPOPAUSE_M) / (R * T11))
    rho = P / (R * T)
    return T, P, rho


def density(r: np.ndarray, p: dict) -> float:
    return atmosphere(altitude_m(r, p), p)[2]


# =============================================================================================
# Frames
# =============================================================================================


def launch_frame(p: dict) -> tuple[np.ndarray, np.ndarray]:
    """(C, origin): C = [x_L y_L z_L] as columns (geocentric components), origin on the surface.

    x_L = cos A0 north + sin A0 east, y_L = up at (B0, L0), z_L = x_L x y_L.
    """
    B = math.radians(p["B0_deg"])
    L = math.radians(p["L0_deg"])
    A = math.radians(p["A0_deg"])
    up = np.array([math.cos(B) * math.cos(L), math.cos(B) * math.sin(L), math.sin(B)])
    north = np.array([-math.sin(B) * math.cos(L), -math.sin(B) * math.sin(L), math.cos(B)])
    east = np.array([-math.sin(L), math.cos(L), 0.0])
    x_L = math.cos(A) * north + math.sin(A) * east
    y_L = up
    z_L = np.cross(x_L, y_L)
    C = np.column_stack([x_L, y_L, z_L])
    origin = p["earth_radius_m"] * up
    return C, origin


def velocity_frame(r: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """x_v = v/|v|, z_v = unit(x_v x u), y_v = z_v x x_v, with u the local up at r."""
    u = local_up(r)
    x_v = unit(v)
    z_v = unit(np.cross(x_v, u))
    y_v = np.cross(z_v, x_v)
    return x_v, y_v, z_v


def flight_path_angle_rad(r: np.ndarray, v: np.ndarray) -> float:
    """theta = asin(x_v . u), the local flight-path angle."""
    return math.asin(float(np.dot(unit(v), local_up(r))))


# =============================================================================================
# Line of sight (paper eq. 1)
# =============================================================================================


def los_angles_and_rates(r_E, v_E, r_P, v_P, C) -> tuple[float, float, float, float]:
    """(eps, eta, eps_dot, eta_dot) in rad and rad/s, in the (shifted) launch axes."""
    D = C.T @ (r_E - r_P)
    w = C.T @ (v_E - v_P)
    Dx, Dy, Dz = D
    wx, wy, wz = w
    rho = math.hypot(Dx, Dz)
    R2 = rho * rho + Dy * Dy
    eps = math.atan2(Dy, rho)
    eta = math.atan2(-Dz, Dx)
    eps_dot = (wy * rho - Dy * (Dx * wx + Dz * wz) / rho) / R2
    eta_dot = (Dz * wx - Dx * wz) / (rho * rho)
    return eps, eta, eps_dot, eta_dot


# =============================================================================================
# Vehicle forces
# =============================================================================================


def efv_acceleration(r, v, alpha_rad, heel_rad, S_E, p) -> np.ndarray:
    """EFV glider: aero (lift rotated by heel about the velocity) / m_E + gravity."""
    x_v, y_v, z_v = velocity_frame(r, v)
    V = float(np.linalg.norm(v))
    q = 0.5 * density(r, p) * V * V
    C_L = p["C_L0_E"] + p["C_La_E_per_rad"] * alpha_rad
    C_D = p["C_D0_E"] + p["k_E"] * C_L * C_L
    lift_dir = math.cos(heel_rad) * y_v + math.sin(heel_rad) * z_v
    F = q * S_E * (-C_D * x_v + C_L * lift_dir)
    return F / p["m_E_kg"] + gravity(r, p)


def pfv_acceleration(r, v, alpha_rad, beta_rad, S_P, T_P, p) -> np.ndarray:
    """PFV: constant thrust along the body axis + aero, / m_P, + gravity."""
    x_v, y_v, z_v = velocity_frame(r, v)
    V = float(np.linalg.norm(v))
    q = 0.5 * density(r, p) * V * V
    ca, sa = math.cos(alpha_rad), math.sin(alpha_rad)
    cb, sb = math.cos(beta_rad), math.sin(beta_rad)
    thrust = T_P * (ca * cb * x_v + sa * y_v - ca * sb * z_v)
    C_Na = p["C_Na_P_per_rad"]
    C_D = p["C_D0_P"] + p["k_P"] * C_Na**2 * (alpha_rad**2 + beta_rad**2)
    aero = q * S_P * (-C_D * x_v + C_Na * alpha_rad * y_v - C_Na * beta_rad * z_v)
    return (thrust + aero) / p["m_P_kg"] + gravity(r, p)


def pn_commands_rad(r_E, v_E, r_P, v_P, cal: dict, p: dict) -> tuple[float, float]:
    """PN (paper eqs. 2, 3) with gravity compensation b, each angle saturated on its own."""
    C, _ = launch_frame(p)
    _, _, eps_dot, eta_dot = los_angles_and_rates(r_E, v_E, r_P, v_P, C)
    g_mag = float(np.linalg.norm(gravity(r_P, p)))
    theta_P = flight_path_angle_rad(r_P, v_P)
    K1 = cal["K1_s"]
    K2 = cal["K2_rad_per_g"]
    n_y = K1 * eps_dot + p["b"] * (g_mag / p["g0_mps2"]) * math.cos(theta_P)
    n_z = K1 * eta_dot
    lim = math.radians(p["pfv_angle_max_deg"])
    alpha = min(max(K2 * n_y, -lim), lim)
    beta = min(max(K2 * n_z, -lim), lim)
    return alpha, beta


# =============================================================================================
# Calibration (scenario.md "Initial state, and the calibration that fixes the free parameters")
# =============================================================================================


def _initial_states(theta_rad, eps0_rad, offset_rad, p):
    """Geocentric r_E, v_E, r_P, v_P for a given velocity elevation, LOS elevation, heading offset."""
    C, origin = launch_frame(p)
    x_L, y_L, z_L = C[:, 0], C[:, 1], C[:, 2]
    r_P = origin + p["h_P0_m"] * y_L
    v_P = p["v_P0_mps"] * x_L
    r_E = r_P + p["d0_m"] * (math.cos(eps0_rad) * x_L + math.sin(eps0_rad) * y_L)
    psi = math.pi + offset_rad
    v_launch = p["v_E0_mps"] * np.array(
        [
            math.cos(theta_rad) * math.cos(psi),
            math.sin(theta_rad),
            -math.cos(theta_rad) * math.sin(psi),
        ]
    )
    v_E = C @ v_launch
    return r_E, v_E, r_P, v_P


def _calibration_quantities(x, p):
    """All derived quantities for unknowns x = [theta_rad, S_E, eps0_rad, offset_rad, S_P, T_P]."""
    theta, S_E, eps0, offset, S_P, T_P = x
    r_E, v_E, r_P, v_P = _initial_states(theta, eps0, offset, p)
    C, _ = launch_frame(p)
    g0 = p["g0_mps2"]
    aE = math.radians(p["alpha_E0_deg"])
    gE = math.radians(p["heel_E0_deg"])
    aP = math.radians(p["alpha_P0_deg"])
    bP = math.radians(p["beta_P0_deg"])

    # EFV
    xE, yE, zE = velocity_frame(r_E, v_E)
    acc_E = efv_acceleration(r_E, v_E, aE, gE, S_E, p)
    dVE = float(np.dot(acc_E, xE))
    qE = 0.5 * density(r_E, p) * float(np.dot(v_E, v_E))
    C_L = p["C_L0_E"] + p["C_La_E_per_rad"] * aE
    specific_lift_E = qE * S_E * C_L / p["m_E_kg"]
    gmag_E = float(np.linalg.norm(gravity(r_E, p)))
    theta_loc_E = flight_path_angle_rad(r_E, v_E)

    # PFV
    xP, yP, zP = velocity_frame(r_P, v_P)
    acc_P = pfv_acceleration(r_P, v_P, aP, bP, S_P, T_P, p)
    dVP = float(np.dot(acc_P, xP))
    specific_force_P_y = float(np.dot(acc_P - gravity(r_P, p), yP))  # aero + thrust only
    gmag_P = float(np.linalg.norm(gravity(r_P, p)))
    theta_P0 = flight_path_angle_rad(r_P, v_P)
    n_P0 = gmag_P * math.cos(theta_P0) / g0

    # Gains
    Delta = r_E - r_P
    w = v_E - v_P
    Vc0 = -float(np.dot(Delta, w)) / float(np.linalg.norm(Delta))
    K1 = p["nav_ratio"] * Vc0 / g0
    K2 = aP / n_P0  # rad per g
    _, _, eps_dot, eta_dot = los_angles_and_rates(r_E, v_E, r_P, v_P, C)

    residuals = np.array(
        [
            dVE - p["a_E0_mps2"],  # 1. dV_E/dt (m/s^2)
            specific_lift_E - gmag_E * math.cos(theta_loc_E),  # 2. straight glide (m/s^2)
            dVP - p["a_P0_mps2"],  # 3. dV_P/dt (m/s^2)
            specific_force_P_y - n_P0 * g0,  # 4. straight flight at alpha_P (m/s^2)
            eps_dot,  # 5. collision course in pitch (rad/s)
            K2 * K1 * eta_dot - bP,  # 6. PN gives beta_P at t0 (rad)
        ]
    )
    info = {
        "r_E": r_E,
        "v_E": v_E,
        "r_P": r_P,
        "v_P": v_P,
        "theta_loc_E": theta_loc_E,
        "Vc0": Vc0,
        "K1": K1,
        "K2": K2,
        "n_P0": n_P0,
    }
    return residuals, info


def calibrate(**overrides) -> dict:
    """Solve the six unknowns of the calibration together, to a residual below 1e-9.

    Returns the page's printed quantities (degrees at the edge), the gains and the geocentric
    initial states r_E, v_E, r_P, v_P (m, m/s).
    """
    p = make_params(**overrides)
    x0 = np.array([math.radians(-22.0), 4.5, math.radians(12.5), math.radians(-0.4), 0.4, 180.0])
    sol = root(lambda x: _calibration_quantities(x, p)[0], x0, method="hybr", options={"xtol": 1e-15})
    x = sol.x
    res, info = _calibration_quantities(x, p)
    # Newton polish with a finite-difference Jacobian (hybr stops at xtol, not at a residual).
    for _ in range(5):
        if np.max(np.abs(res)) < 1e-13:
            break
        J = np.empty((6, 6))
        for j in range(6):
            h = 1e-7 * max(1.0, abs(x[j]))
            xp = x.copy()
            xp[j] += h
            J[:, j] = (_calibration_quantities(xp, p)[0] - res) / h
        x = x - np.linalg.solve(J, res)
        res, info = _calibration_quantities(x, p)
    max_res = float(np.max(np.abs(res)))
    if not max_res < 1e-9:
        raise RuntimeError(f"calibration did not converge: residuals {res}")
    theta, S_E, eps0, offset, S_P, T_P = (float(v) for v in x)
    return {
        "theta_E0_local_deg": math.degrees(info["theta_loc_E"]),
        "theta_launch_deg": math.degrees(theta),
        "S_E_m2": S_E,
        "eps0_deg": math.degrees(eps0),
        "heading_offset_deg": math.degrees(offset),
        "S_P_m2": S_P,
        "T_P_N": T_P,
        "Vc0_mps": info["Vc0"],
        "K1_s": info["K1"],
        "K2_deg_per_g": math.degrees(info["K2"]),
        "K2_rad_per_g": info["K2"],
        "n_P0": info["n_P0"],
        "efv_altitude_m": altitude_m(info["r_E"], p),
        "r_E": info["r_E"],
        "v_E": info["v_E"],
        "r_P": info["r_P"],
        "v_P": info["v_P"],
        "max_residual": max_res,
        "residuals": res,
        "params": p,
    }


# =============================================================================================
# Dynamics and integrators
# =============================================================================================
# A state is an array of shape (4, 3): rows r_E, v_E, r_P, v_P (geocentric, m and m/s).


def state_derivative(y: np.ndarray, cmd_E_rad, cmd_P_rad, cal: dict, p: dict) -> np.ndarray:
    r_E, v_E, r_P, v_P = y
    a_E = efv_acceleration(r_E, v_E, cmd_E_rad[0], cmd_E_rad[1], cal["S_E_m2"], p)
    a_P = pfv_acceleration(r_P, v_P, cmd_P_rad[0], cmd_P_rad[1], cal["S_P_m2"], cal["T_P_N"], p)
    return np.array([v_E, a_E, v_P, a_P])


def rk4_step(y, cmd_E_rad, cmd_P_rad, dt, cal, p) -> np.ndarray:
    """One classical RK4 step, commands held."""
    k1 = state_derivative(y, cmd_E_rad, cmd_P_rad, cal, p)
    k2 = state_derivative(y + 0.5 * dt * k1, cmd_E_rad, cmd_P_rad, cal, p)
    k3 = state_derivative(y + 0.5 * dt * k2, cmd_E_rad, cmd_P_rad, cal, p)
    k4 = state_derivative(y + dt * k3, cmd_E_rad, cmd_P_rad, cal, p)
    return y + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def _as_state(state0) -> np.ndarray:
    if isinstance(state0, dict):
        return np.array([state0["r_E"], state0["v_E"], state0["r_P"], state0["v_P"]], dtype=float)
    return np.asarray(state0, dtype=float).reshape(4, 3)


def _state_dict(y) -> dict:
    return {"r_E": y[0].copy(), "v_E": y[1].copy(), "r_P": y[2].copy(), "v_P": y[3].copy()}


def integrate_segment_rk4(state0, commands_efv, commands_pfv, t_span, calibration=None, **overrides):
    """RK4 at dt over t_span = (t0, t1) with commands held (degrees: (alpha, heel), (alpha, beta)).

    (t1 - t0) must be a whole number of steps. Returns {r_E, v_E, r_P, v_P} at t1.
    """
    p = make_params(**overrides)
    cal = calibration if calibration is not None else calibrate(**overrides)
    dt = p["dt"]
    n = int(round((t_span[1] - t_span[0]) / dt))
    if abs(n * dt - (t_span[1] - t_span[0])) > 1e-9:
        raise ValueError("t_span must be a whole number of steps")
    cE = np.radians(np.asarray(commands_efv, dtype=float))
    cP = np.radians(np.asarray(commands_pfv, dtype=float))
    y = _as_state(state0)
    for _ in range(n):
        y = rk4_step(y, cE, cP, dt, cal, p)
    return _state_dict(y)


def integrate_segment_solve_ivp(state0, commands_efv, commands_pfv, t_span, calibration=None, **overrides):
    """Cross-check of RK4: scipy solve_ivp (DOP853, rtol=1e-12, atol=1e-12), commands held.

    Integrates the displacement from the initial state (positions r - r(t0), velocities v - v(t0))
    so that the tolerances act on metres of motion rather than on the 6.4e6 m geocentric radius.
    Returns {r_E, v_E, r_P, v_P} at t_span[1] and the solver's number of evaluations.
    """
    p = make_params(**overrides)
    cal = calibration if calibration is not None else calibrate(**overrides)
    cE = np.radians(np.asarray(commands_efv, dtype=float))
    cP = np.radians(np.asarray(commands_pfv, dtype=float))
    y0 = _as_state(state0)

    def f(_t, dy_flat):
        y = y0 + dy_flat.reshape(4, 3)
        return state_derivative(y, cE, cP, cal, p).ravel()

    sol = solve_ivp(
        f, t_span, np.zeros(12), method="DOP853", rtol=1e-12, atol=1e-12, dense_output=False
    )
    if not sol.success:
        raise RuntimeError(sol.message)
    y1 = y0 + sol.y[:, -1].reshape(4, 3)
    out = _state_dict(y1)
    out["nfev"] = int(sol.nfev)
    return out


# =============================================================================================
# Engagement
# =============================================================================================


def _schedule_steps(schedule, dt):
    """[(first active step, alpha_deg, heel_deg), ...] from {"t_s", "alpha_deg", "heel_deg"}."""
    if schedule is None:
        return []
    t_s = list(schedule["t_s"])
    a = list(schedule["alpha_deg"])
    g = list(schedule["heel_deg"])
    if not (len(t_s) == len(a) == len(g)):
        raise ValueError("schedule lists must have equal lengths")
    if any(t_s[k + 1] < t_s[k] for k in range(len(t_s) - 1)):
        raise ValueError("schedule t_s must be non-decreasing")
    return [(math.ceil(t / dt - 1e-6), float(ak), float(gk)) for t, ak, gk in zip(t_s, a, g)]


def _target(steps, i, current):
    """Latest target active at step i, else the current commands (hold)."""
    target = current
    for k_step, a, g in steps:
        if i >= k_step:
            target = np.array([a, g])
    return target


def _outcome(y, cmd_E_deg, n_report, steps, crashed, truncated, cal, p):
    """Reported values at the state y = state(t_{n_report}), commands of the step from it."""
    r_E, v_E, r_P, v_P = y
    dt = p["dt"]
    Delta = r_E - r_P
    w = v_E - v_P
    tau = -float(np.dot(Delta, w)) / float(np.dot(w, w))
    tau = min(max(tau, -dt), dt)
    a_E = efv_acceleration(
        r_E, v_E, math.radians(cmd_E_deg[0]), math.radians(cmd_E_deg[1]), cal["S_E_m2"], p
    )
    evasion = float(np.linalg.norm(Delta))
    return {
        "evasion_distance_m": evasion,
        "cpa_distance_m": float(np.linalg.norm(Delta + w * tau)),
        "residual_velocity_mps": float(np.linalg.norm(v_E)),
        "cpa_residual_velocity_mps": float(np.linalg.norm(v_E + tau * a_E)),
        # t = n dt from the step count; rounded to 1e-12 s so 1429 steps print as 14.29, not
        # 14.290000000000001 (the float product's last-bit noise).
        "time_s": round(n_report * dt, 12),
        "steps": int(steps),
        "escaped": bool(evasion > p["capture_radius_m"] and not crashed),
        "crashed": bool(crashed),
        "truncated": bool(truncated),
        "pursuer_speed_mps": float(np.linalg.norm(v_P)),
    }


def _engage(schedule, record, overrides):
    p = make_params(**overrides)
    cal = calibrate(**overrides)
    dt = p["dt"]
    n_max = int(round(p["t_max_s"] / dt))
    rl = p["rate_limit_deg"]
    a_max = p["alpha_E_max_deg"]
    g_max = p["heel_E_max_deg"]
    targets = _schedule_steps(schedule, dt)

    y = np.array([cal["r_E"], cal["v_E"], cal["r_P"], cal["v_P"]])
    cmd_E = np.array([p["alpha_E0_deg"], p["heel_E0_deg"]])
    tau = p["pfv_lag_s"]
    flown_P = np.radians([p["alpha_P0_deg"], p["beta_P0_deg"]])  # the lag's state (rad)
    d_prev = float(np.linalg.norm(y[0] - y[2]))

    states = [y.copy()]
    cmds_E, cmds_P = [], []
    outcome = None
    for i in range(n_max):
        # (1) EFV commands: rate limit toward the target, then the ranges.
        target = _target(targets, i, cmd_E)
        cmd_E = cmd_E + np.clip(target - cmd_E, -rl, rl)
        cmd_E = np.array([min(max(cmd_E[0], -a_max), a_max), min(max(cmd_E[1], -g_max), g_max)])
        # (2) PFV PN commands from the states at t_i.
        cmd_P = np.array(pn_commands_rad(y[0], y[1], y[2], y[3], cal, p))
        if tau > 0.0:  # the lag's exact solution over the step, PN's command held
            cmd_P = cmd_P + (flown_P - cmd_P) * math.exp(-dt / tau)
        flown_P = cmd_P
        # (3) Both vehicles, RK4, commands held.
        y_new = rk4_step(y, np.radians(cmd_E), np.array(cmd_P), dt, cal, p)
        n = i + 1
        if record:
            states.append(y_new.copy())
            cmds_E.append(cmd_E.copy())
            cmds_P.append(np.degrees(cmd_P))
        d_new = float(np.linalg.norm(y_new[0] - y_new[2]))
        crashed = altitude_m(y_new[0], p) < 0.0
        closest = d_new >= d_prev and d_prev > 0.0
        if crashed or closest:
            outcome = _outcome(y, cmd_E, n - 1, n, crashed, False, cal, p)
            break
        y = y_new
        d_prev = d_new
    if outcome is None:
        # Truncated: values at the last state t_{n_max}, a_E with the last commands.
        outcome = _outcome(y, cmd_E, n_max, n_max, False, True, cal, p)
    if not record:
        return outcome, None
    traj = {
        "t": np.arange(len(states)) * dt,
        "r_E": np.array([s[0] for s in states]),
        "v_E": np.array([s[1] for s in states]),
        "r_P": np.array([s[2] for s in states]),
        "v_P": np.array([s[3] for s in states]),
        "commands_efv_deg": np.array(cmds_E).reshape(-1, 2),
        "commands_pfv_deg": np.array(cmds_P).reshape(-1, 2),
        "calibration": cal,
        "outcome": outcome,
    }
    return outcome, traj


def simulate(schedule=None, **overrides) -> dict:
    """Run one engagement; schedule None holds the initial EFV commands (no manoeuvre).

    schedule: {"t_s": [...], "alpha_deg": [...], "heel_deg": [...]}, piecewise-constant targets;
    target k is active at step i if i >= ceil(t_s[k]/dt - 1e-6), the latest active one wins.
    Returns evasion_distance_m, cpa_distance_m, residual_velocity_mps, cpa_residual_velocity_mps,
    time_s, steps, escaped, crashed, truncated, pursuer_speed_mps.
    """
    outcome, _ = _engage(schedule, False, overrides)
    return outcome


def simulate_trajectory(schedule=None, **overrides) -> dict:
    """As simulate, recording every state: t (N+1,), r_E, v_E, r_P, v_P (N+1, 3) at t_0..t_N,
    commands_efv_deg and commands_pfv_deg (N, 2) used over step i (t_i -> t_{i+1}), the
    calibration and the outcome. N is the last step integrated (the step n whose distance test
    or floor fired, or n_max)."""
    _, traj = _engage(schedule, True, overrides)
    return traj
