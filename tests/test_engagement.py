"""The engagement layer: calibration, stepping, termination and outcome metrics
(evade.engagement.scenario / dynamics / schedule / simulate), against the scenario page
(shared/docs/scenario.md), the paper, and physics (conservation laws, invariance under rotation)."""

import math

import evade  # noqa: F401  (x64 before any other jax use)

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from evade.engagement import dynamics as dyn
from evade.engagement import schedule as sch
from evade.engagement import simulate as sim
from evade.engagement.config import ScenarioConfig
from evade.engagement.scenario import CalibrationError, build_scenario
from evade.physics import frames, gravity

RE = 6_378_137.0
MU = 3.986004418e14
J2 = 1.08263e-3
G0 = 9.80665
DT = 0.01
K = 4
"""Every schedule is padded to K entries and every rollout runs the full 6000 steps, so that `run`
and `rollout` compile once for the whole module."""

NO_MANOEUVRE = None
PULL_UP_16 = {"t_s": [0.0], "alpha_deg": [16.0], "heel_deg": [-0.3755]}
PUSH_OVER_16 = {"t_s": [0.0], "alpha_deg": [-16.0], "heel_deg": [-0.3755]}
MIXED = {"t_s": [1.0, 5.0, 9.0], "alpha_deg": [14.0, 16.0, 8.0], "heel_deg": [45.0, -30.0, 0.0]}
NEAR_THRESHOLD = {"t_s": [0.0, 3.25, 8.0], "alpha_deg": [16.0, 10.0, 16.0], "heel_deg": [-0.3755, 60.0, -45.0]}


def cmd_schedule(d):
    return sch.pad(sch.hold() if d is None else sch.Schedule.from_dict(d).to_jax(DT), K)


def run(scenario, d):
    return sim.outcome_dict(sim.run(scenario.params, scenario.initial_state, cmd_schedule(d)))


def rollout(scenario, d, n=6000):
    states = sim.rollout(scenario.params, scenario.initial_state, cmd_schedule(d), n)
    return jax.tree_util.tree_map(np.asarray, states)


def f64(x):
    return np.asarray(x, dtype=np.float64)


@pytest.fixture(scope="module")
def scenario():
    return build_scenario()


@pytest.fixture(scope="module")
def no_manoeuvre(scenario):
    return run(scenario, NO_MANOEUVRE)


# --- Calibration (scenario page, "Initial state, and the calibration ...") -------------------

# (Calibration field, value printed on the page, decimals printed)
PAGE_CALIBRATION = [
    ("theta_e0_local_deg", -22.1515, 4),
    ("theta_launch_deg", -22.1340, 4),
    ("efv_area_m2", 4.6567, 4),
    ("eps0_deg", 12.7658, 4),
    ("heading_offset_deg", -0.4106, 4),
    ("pfv_area_m2", 0.38417, 5),
    ("pfv_thrust_n", 183.948, 3),
    ("closing_speed_mps", 167.211, 3),
    ("k1_s", 85.2537, 4),
    ("k2_deg_per_g", 10.0829, 4),
    ("efv_altitude_m", 702.23, 2),
]


@pytest.mark.parametrize("field,printed,decimals", PAGE_CALIBRATION)
def test_calibration_reproduces_the_page(scenario, field, printed, decimals):
    value = getattr(scenario.calibration, field)
    assert round(value, decimals) == pytest.approx(printed, abs=1e-12), f"{field} = {value}"


def test_calibration_residual(scenario):
    assert scenario.calibration.residual_max < 1e-9


def test_initial_geometry(scenario):
    """Table 4's state as the page places it: PFV level at 260 m along +x_L above the launch-frame
    origin, EFV 2000 m away in the x_L-y_L plane on a collision course in pitch."""
    p, s, cal = scenario.params, scenario.initial_state, scenario.calibration
    c = f64(p.launch_axes)
    r_e, v_e, r_p, v_p = f64(s.r_e), f64(s.v_e), f64(s.r_p), f64(s.v_p)
    assert np.linalg.norm(r_e - r_p) == pytest.approx(2000.0, abs=1e-9)
    assert np.linalg.norm(v_e) == pytest.approx(98.0640, abs=1e-11)
    assert np.linalg.norm(v_p) == pytest.approx(72.2426, abs=1e-11)
    np.testing.assert_allclose(r_p, (RE + 260.0) * c[:, 1], rtol=1e-15)
    np.testing.assert_allclose(v_p, 72.2426 * c[:, 0], rtol=1e-15, atol=1e-12)
    delta = c.T @ (r_e - r_p)
    eps0 = math.radians(cal.eps0_deg)
    np.testing.assert_allclose(delta, 2000.0 * np.array([math.cos(eps0), math.sin(eps0), 0.0]), atol=1e-9)
    assert np.linalg.norm(r_e) - RE == pytest.approx(cal.efv_altitude_m, abs=1e-9)
    assert math.degrees(float(frames.flight_path_angle_rad(s.r_e, s.v_e))) == pytest.approx(cal.theta_e0_local_deg, abs=1e-12)
    # The EFV's velocity in launch axes: elevation theta, head-on psi = 180 deg + heading offset.
    w_e = c.T @ v_e
    theta = math.asin(w_e[1] / 98.0640)
    psi = math.atan2(-w_e[2], w_e[0])
    assert math.degrees(theta) == pytest.approx(cal.theta_launch_deg, abs=1e-10)
    assert math.degrees(psi) % 360.0 == pytest.approx(180.0 + cal.heading_offset_deg, abs=1e-10)
    # The local flight-path angle differs by the Earth's curvature over the ~1.95 km between the
    # two verticals (angle c, in the x_L-y_L plane): u_E = cos c y_L + sin c x_L, so
    # sin theta_loc = sin theta cos c + cos theta cos psi sin c (theta_loc ~ theta - c).
    c_arc = math.acos(np.dot(r_e, r_p) / (np.linalg.norm(r_e) * np.linalg.norm(r_p)))
    assert math.degrees(c_arc) == pytest.approx(0.0175, abs=1e-4)
    theta_loc = math.asin(math.sin(theta) * math.cos(c_arc) + math.cos(theta) * math.cos(psi) * math.sin(c_arc))
    assert math.degrees(theta_loc) == pytest.approx(cal.theta_e0_local_deg, abs=1e-10)
    np.testing.assert_allclose(np.degrees(f64(s.efv_cmd)), [7.3443, -0.3755], atol=1e-13)
    assert int(s.step) == 0
    # Collision course in pitch.
    los = dyn.line_of_sight(p, s)
    assert abs(float(los.eps_dot_radps)) < 1e-12
    # (1e-9 deg = 3e-8 m at 2 km: geocentric positions carry ~1e-9 m of rounding.)
    assert math.degrees(float(los.eps_rad)) == pytest.approx(cal.eps0_deg, abs=1e-9)


def test_pn_gains(scenario):
    """Vc0 = -Delta.w/|Delta|, K1 = N' Vc0 / g0, K2 = alpha_P / n_P0 with n_P0 = |g(r_P)|/g0 (level)."""
    p, s, cal = scenario.params, scenario.initial_state, scenario.calibration
    delta, w = f64(s.r_e - s.r_p), f64(s.v_e - s.v_p)
    vc0 = -np.dot(delta, w) / np.linalg.norm(delta)
    assert cal.closing_speed_mps == pytest.approx(vc0, rel=1e-14)
    assert cal.k1_s == pytest.approx(5.0 * vc0 / G0, rel=1e-14)
    assert float(p.k1_s) == cal.k1_s
    # On the equator |g| = mu/r^2 (1 + 1.5 J2 (Re/r)^2): K2 in closed form.
    r = RE + 260.0
    g_p = MU / r**2 * (1.0 + 1.5 * J2 * (RE / r) ** 2)
    assert cal.k2_deg_per_g == pytest.approx(10.0898 * G0 / g_p, rel=1e-13)
    assert math.degrees(float(p.k2_rad_per_g)) == pytest.approx(cal.k2_deg_per_g, rel=1e-15)


def test_pn_at_t0_gives_table_4(scenario):
    alpha, beta = np.degrees(f64(dyn.pn_commands(scenario.params, scenario.initial_state)))
    assert alpha == pytest.approx(10.0898, abs=1e-9)
    assert beta == pytest.approx(0.2869, abs=1e-9)


def test_accelerations_at_t0_give_table_4(scenario):
    """dV/dt = a.v/|v|: the EFV's 0.9434 and the PFV's 0.5792 m/s^2 (Table 4), under Table 4's
    commands; and the straight-flight conditions that fix S_E and S_P."""
    p, s = scenario.params, scenario.initial_state
    pfv_cmd = dyn.pn_commands(p, s)
    a_e = f64(dyn.efv_acceleration(p, s.r_e, s.v_e, s.efv_cmd))
    a_p = f64(dyn.pfv_acceleration(p, s.r_p, s.v_p, pfv_cmd))
    v_e, v_p = f64(s.v_e), f64(s.v_p)
    assert np.dot(a_e, v_e) / np.linalg.norm(v_e) == pytest.approx(0.9434, abs=1e-10)
    assert np.dot(a_p, v_p) / np.linalg.norm(v_p) == pytest.approx(0.5792, abs=1e-10)
    # Straight glide: specific aerodynamic force along the lift direction = |g| cos(theta_loc).
    g_e = f64(gravity.gravity_mps2(s.r_e, MU, J2, RE))
    vf = frames.velocity_frame(s.r_e, s.v_e)
    heel = math.radians(-0.3755)
    lift_dir = math.cos(heel) * f64(vf.y) + math.sin(heel) * f64(vf.z)
    theta = math.radians(scenario.calibration.theta_e0_local_deg)
    assert np.dot(a_e - g_e, lift_dir) == pytest.approx(np.linalg.norm(g_e) * math.cos(theta), abs=1e-10)
    # Straight level flight of the PFV: y_v force = |g| (theta_P0 = 0).
    g_p = f64(gravity.gravity_mps2(s.r_p, MU, J2, RE))
    vf_p = frames.velocity_frame(s.r_p, s.v_p)
    assert np.dot(a_p - g_p, f64(vf_p.y)) == pytest.approx(np.linalg.norm(g_p), abs=1e-10)


def test_calibration_is_resolved_from_the_config(scenario):
    """The calibration follows the config: N' = 4 scales K1 (same Vc0 geometry up to the re-solved
    heading), leaves K2; J2 off changes K2 to its point-mass closed form; PN at t0 still gives
    Table 4's angles."""
    s4 = build_scenario(ScenarioConfig().replace(pfv={"nav_ratio": 4.0}))
    assert s4.calibration.residual_max < 1e-9
    assert s4.calibration.k1_s == pytest.approx(4.0 * s4.calibration.closing_speed_mps / G0, rel=1e-14)
    assert s4.calibration.k2_deg_per_g == pytest.approx(scenario.calibration.k2_deg_per_g, rel=1e-14)
    # beta_P = K2 K1 eta_dot: a smaller K1 needs a larger LOS yaw rate, so the heading moves.
    assert abs(s4.calibration.heading_offset_deg - scenario.calibration.heading_offset_deg) > 0.05
    np.testing.assert_allclose(np.degrees(f64(dyn.pn_commands(s4.params, s4.initial_state))), [10.0898, 0.2869], atol=1e-9)

    s0 = build_scenario(ScenarioConfig().replace(physics={"j2_enabled": False}))
    assert s0.calibration.residual_max < 1e-9
    assert float(s0.params.j2) == 0.0
    assert s0.calibration.k2_deg_per_g == pytest.approx(10.0898 * G0 / (MU / (RE + 260.0) ** 2), rel=1e-13)


def test_infeasible_initial_state_is_rejected():
    """With alpha_E = 2 deg the glider's lift coefficient is negative (C_L = -0.15 + 3.68 * 0.0349 =
    -0.022): no positive reference area gives a straight glide, so the calibration must fail
    (CalibrationError) instead of returning a non-physical root."""
    cfg = ScenarioConfig().replace(initial={"efv_alpha_deg": 2.0})
    try:
        s = build_scenario(cfg)
    except CalibrationError:
        return
    cal = s.calibration
    assert cal.efv_area_m2 > 0.0 and cal.pfv_area_m2 > 0.0 and cal.pfv_thrust_n > 0.0 and cal.efv_altitude_m > 0.0, (
        "SRC BUG (evade.engagement.scenario.calibrate): an infeasible config was accepted with a "
        f"non-physical solution: S_E = {cal.efv_area_m2:.4g} m^2, EFV altitude = {cal.efv_altitude_m:.4g} m, "
        f"theta_E0 = {cal.theta_e0_local_deg:.4g} deg (residual {cal.residual_max:.2g}); it should raise "
        "CalibrationError"
    )


# --- Engagement outcomes ---------------------------------------------------------------------


def test_no_manoeuvre_is_captured(no_manoeuvre):
    """The paper's Fig. 4: ignoring the PFV the EFV is hit (evasion 0.2 m there)."""
    out = no_manoeuvre
    assert out["evasion_distance_m"] < 1.0
    assert out["cpa_distance_m"] < 0.1
    assert not out["escaped"] and not out["crashed"] and not out["truncated"]
    # The time is that of t_{n-1}, from the step count.
    assert out["time_s"] == pytest.approx((out["steps"] - 1) * DT, abs=1e-12)
    # Holding alpha_E = 7.34 deg the glider dives and gains speed (dV/dt = +0.94 m/s^2 at t0).
    assert 98.064 < out["residual_velocity_mps"] < 110.0


def test_full_pull_up_escapes_at_a_cost(scenario, no_manoeuvre):
    out = run(scenario, PULL_UP_16)
    assert out["escaped"] and not out["crashed"] and not out["truncated"]
    assert out["evasion_distance_m"] > 60.0  # far beyond the 30 m capture radius
    # Escaping costs speed: far below both the no-manoeuvre residual (~102.5) and the start (98.06).
    assert out["residual_velocity_mps"] < 0.6 * no_manoeuvre["residual_velocity_mps"]
    assert out["residual_velocity_mps"] < 98.064


def test_outcome_is_the_state_before_the_distance_grows(scenario):
    """Evasion distance = d(t_{n-1}), residual velocity = |v_E(t_{n-1})|, with d(t_n) >= d(t_{n-1})
    the first growth (paper Fig. 2); the cpa values refine them inside the step."""
    for d in (NO_MANOEUVRE, MIXED):
        out = run(scenario, d)
        states = rollout(scenario, d)
        n = out["steps"]
        r_e = np.concatenate([f64(scenario.initial_state.r_e)[None], states.r_e])
        r_p = np.concatenate([f64(scenario.initial_state.r_p)[None], states.r_p])
        v_e = np.concatenate([f64(scenario.initial_state.v_e)[None], states.v_e])
        v_p = np.concatenate([f64(scenario.initial_state.v_p)[None], states.v_p])
        dist = np.linalg.norm(r_e - r_p, axis=1)
        assert np.all(np.diff(dist[:n]) < 0.0)  # closing up to t_{n-1}
        assert dist[n] >= dist[n - 1]
        assert out["evasion_distance_m"] == pytest.approx(dist[n - 1], rel=1e-13)
        assert out["residual_velocity_mps"] == pytest.approx(np.linalg.norm(v_e[n - 1]), rel=1e-13)
        assert out["pursuer_speed_mps"] == pytest.approx(np.linalg.norm(v_p[n - 1]), rel=1e-13)
        # Closest approach inside the step from the relative state at t_{n-1}.
        delta, w = r_e[n - 1] - r_p[n - 1], v_e[n - 1] - v_p[n - 1]
        tau = float(np.clip(-np.dot(delta, w) / np.dot(w, w), -DT, DT))
        assert out["cpa_distance_m"] == pytest.approx(np.linalg.norm(delta + w * tau), rel=1e-9, abs=1e-9)
        assert out["cpa_distance_m"] <= out["evasion_distance_m"]


# --- Time from the step count, commands, rate limit ------------------------------------------


@pytest.mark.parametrize(
    "t_s,step",
    [(0.0, 0), (0.07, 7), (0.29, 29), (0.3, 30), (0.57, 57), (1.1, 110), (3.25, 325), (14.29, 1429), (0.005, 1)],
)
def test_switch_time_is_a_step_count(t_s, step):
    """0.3/0.01 = 29.999999999999996 and 0.07/0.01 = 7.000000000000001 in floating point: both are
    whole steps. A time between steps switches at the next one."""
    s = sch.Schedule.from_dict({"t_s": [t_s], "alpha_deg": [10.0], "heel_deg": [0.0]})
    assert int(s.to_jax(DT).switch_step[0]) == step


@pytest.mark.parametrize("t_s,step", [(3.25, 325), (0.3, 30)])
def test_first_command_change_at_the_switch_step(scenario, t_s, step):
    """rollout's state k is t_{k+1}; its efv_cmd is the command flown over step k (t_k -> t_{k+1})."""
    d = {"t_s": [t_s], "alpha_deg": [16.0], "heel_deg": [10.0]}
    cmds = np.degrees(rollout(scenario, d).efv_cmd)
    np.testing.assert_array_equal(cmds[:step], np.broadcast_to(np.degrees(f64(scenario.initial_state.efv_cmd)), (step, 2)))
    np.testing.assert_allclose(cmds[step], [7.3443 + 0.01, -0.3755 + 0.01], atol=1e-12)
    np.testing.assert_allclose(cmds[step + 99], [7.3443 + 1.0, -0.3755 + 1.0], atol=1e-10)


def test_commands_move_by_at_most_the_rate_limit(scenario):
    d = {"t_s": [0.0, 2.0, 5.0, 20.0], "alpha_deg": [16.0, -16.0, 7.0, 7.005], "heel_deg": [90.0, -90.0, 10.0, 10.0]}
    states = rollout(scenario, d)
    cmds = np.degrees(np.concatenate([f64(scenario.initial_state.efv_cmd)[None], states.efv_cmd]))
    moves = np.abs(np.diff(cmds, axis=0))
    assert np.max(moves) <= 0.01 + 1e-12
    assert np.max(moves) >= 0.01 - 1e-12  # the limit is used, not undercut
    # Over steps 0..199 both commands climb at exactly the limit toward (16, 90).
    np.testing.assert_allclose(cmds[1:201, 0], 7.3443 + 0.01 * np.arange(1, 201), atol=1e-10)
    np.testing.assert_allclose(cmds[1:201, 1], -0.3755 + 0.01 * np.arange(1, 201), atol=1e-10)
    # A target closer than one step's change is reached exactly and held (t = 20 s: 7.005 deg).
    assert np.all(np.abs(cmds[3000:, 0] - 7.005) < 1e-12)
    assert np.all(np.abs(cmds[-1] - [7.005, 10.0]) < 1e-12)
    assert np.all(np.abs(cmds[:, 0]) <= 16.0 + 1e-12) and np.all(np.abs(cmds[:, 1]) <= 90.0 + 1e-12)
    assert np.all(np.abs(np.degrees(states.pfv_cmd)) <= 20.0 + 1e-12)


def test_commands_stay_inside_their_ranges():
    """Targets beyond the ranges (possible in a CommandSchedule, which is not validated like the
    JSON file) end at +-16 deg and +-90 deg; a faster rate limit gets there within the horizon."""
    s = build_scenario(ScenarioConfig().replace(efv={"rate_limit_deg_per_step": 0.1}))
    schedule = sch.pad(
        sch.CommandSchedule(
            jnp.asarray([0, 2000], jnp.int32),
            jnp.radians(jnp.asarray([30.0, -30.0])),
            jnp.radians(jnp.asarray([120.0, -120.0])),
        ),
        K,
    )
    cmds = np.degrees(np.asarray(sim.rollout(s.params, s.initial_state, schedule, 6000).efv_cmd))
    assert np.max(np.abs(np.diff(cmds, axis=0))) <= 0.1 + 1e-12
    assert np.max(cmds[:, 0]) == pytest.approx(16.0, abs=1e-12) and np.max(cmds[:, 1]) == pytest.approx(90.0, abs=1e-12)
    assert np.min(cmds[:, 0]) == pytest.approx(-16.0, abs=1e-12) and np.min(cmds[:, 1]) == pytest.approx(-90.0, abs=1e-12)
    np.testing.assert_allclose(cmds[1500], [16.0, 90.0], atol=1e-12)
    np.testing.assert_allclose(cmds[-1], [-16.0, -90.0], atol=1e-12)


def test_limit_efv_command(scenario):
    p = scenario.params
    r = math.radians
    new = np.degrees(f64(dyn.limit_efv_command(p, jnp.asarray([r(15.995), r(0.0)]), jnp.asarray([r(1.0), r(-1.0)]))))
    np.testing.assert_allclose(new, [16.0, -0.01], atol=1e-12)  # rate limit, then range
    new = np.degrees(f64(dyn.limit_efv_command(p, jnp.asarray([r(7.0), r(89.999)]), jnp.asarray([r(0.004), r(0.5)]))))
    np.testing.assert_allclose(new, [7.004, 90.0], atol=1e-12)


# --- The floor and truncation ----------------------------------------------------------------


def test_push_over_crashes(scenario):
    """The push-over dive (alpha -16 deg) reaches the ground: a crash, a capture, although far away."""
    out = run(scenario, PUSH_OVER_16)
    assert out["crashed"] and not out["escaped"] and not out["truncated"]
    assert out["evasion_distance_m"] > 30.0
    states = rollout(scenario, PUSH_OVER_16)
    n = out["steps"]
    alt = np.linalg.norm(states.r_e, axis=1) - RE  # index k is t_{k+1}
    assert alt[n - 1] < 0.0 <= alt[n - 2]  # h(t_n) < 0 is the first below the floor
    assert np.all(alt[: n - 1] >= 0.0)
    assert out["time_s"] == pytest.approx((n - 1) * DT, abs=1e-12)
    assert out["evasion_distance_m"] == pytest.approx(np.linalg.norm(states.r_e[n - 2] - states.r_p[n - 2]), rel=1e-13)


def test_push_over_without_floor_does_not_crash():
    s = build_scenario(ScenarioConfig().replace(physics={"floor_enabled": False}))
    out = run(s, PUSH_OVER_16)
    assert not out["crashed"] and not out["truncated"]
    assert out["escaped"]  # without the floor the dive escapes at no cost: why the floor exists
    assert out["evasion_distance_m"] > 30.0


def test_crash_wins_over_the_distance_test(scenario):
    """When the floor and the distance test fire at the same step, the crash wins."""
    p, prev = scenario.params, scenario.initial_state
    up = f64(prev.r_e) / np.linalg.norm(f64(prev.r_e))
    away = f64(prev.r_e - prev.r_p) / 2000.0
    nxt = prev._replace(r_e=jnp.asarray(f64(prev.r_e) - 900.0 * up + 500.0 * away), step=prev.step + 1)
    assert float(dyn.distance_m(nxt)) > float(dyn.distance_m(prev))
    assert float(jnp.linalg.norm(nxt.r_e)) - RE < 0.0
    end = sim.termination(p, prev, nxt)
    assert bool(end.crashed) and not bool(end.closest) and not bool(end.truncated) and bool(end.ended)
    no_floor = sim.termination(p._replace(floor_enabled=jnp.asarray(False)), prev, nxt)
    assert not bool(no_floor.crashed) and bool(no_floor.closest)


def test_truncation():
    s = build_scenario(ScenarioConfig().replace(simulation={"max_time_s": 5.0}))
    out = run(s, NO_MANOEUVRE)
    assert out["truncated"] and not out["crashed"]
    assert out["steps"] == 500
    assert out["time_s"] == 5.0
    # The values at the last step, t_500.
    states = rollout(s, NO_MANOEUVRE, n=6000)
    assert out["evasion_distance_m"] == pytest.approx(np.linalg.norm(states.r_e[499] - states.r_p[499]), rel=1e-13)
    assert out["residual_velocity_mps"] == pytest.approx(np.linalg.norm(states.v_e[499]), rel=1e-13)
    assert out["escaped"] == (out["evasion_distance_m"] > 30.0)  # the page's definition


# --- Conservation in vacuum ------------------------------------------------------------------


def test_vacuum_point_mass_conserves_energy_and_angular_momentum():
    """No air, no thrust, no J2, no floor: each vehicle flies a Kepler orbit; over 6000 steps its
    specific energy v^2/2 - mu/r and angular momentum r x v stay constant to 1e-9."""
    cfg = ScenarioConfig().replace(
        physics={"aerodynamics_enabled": False, "thrust_enabled": False, "j2_enabled": False, "floor_enabled": False}
    )
    s = build_scenario(cfg)
    states = rollout(s, NO_MANOEUVRE)
    s0 = s.initial_state
    for r0, v0, r, v in ((s0.r_e, s0.v_e, states.r_e, states.v_e), (s0.r_p, s0.v_p, states.r_p, states.v_p)):
        r = np.concatenate([f64(r0)[None], r])
        v = np.concatenate([f64(v0)[None], v])
        energy = 0.5 * np.sum(v * v, axis=1) - MU / np.linalg.norm(r, axis=1)
        h = np.cross(r, v)
        assert np.max(np.abs(energy - energy[0])) / abs(energy[0]) < 1e-9
        assert np.max(np.linalg.norm(h - h[0], axis=1)) / np.linalg.norm(h[0]) < 1e-9
        assert np.linalg.norm(r[-1] - r[0]) > 4000.0  # the vehicles did move (and fell)


def test_vacuum_with_j2_conserves_energy_and_polar_angular_momentum():
    """With J2 the field is still conservative and axisymmetric: v^2/2 - U (U the J2 potential) and
    the polar component of r x v are conserved, while the full angular momentum is not."""
    cfg = ScenarioConfig().replace(
        physics={"aerodynamics_enabled": False, "thrust_enabled": False, "floor_enabled": False},
        launch={"latitude_deg": 35.0, "longitude_deg": 20.0, "azimuth_deg": 60.0},
    )
    s = build_scenario(cfg)
    states = rollout(s, NO_MANOEUVRE)
    potential = jax.vmap(lambda r: gravity.j2_potential(r, MU, J2, RE))
    for r, v in ((states.r_e, states.v_e), (states.r_p, states.v_p)):
        energy = 0.5 * np.sum(v * v, axis=1) - f64(potential(jnp.asarray(r)))
        h = np.cross(r, v)
        assert np.max(np.abs(energy - energy[0])) / abs(energy[0]) < 1e-9
        assert np.max(np.abs(h[:, 2] - h[0, 2])) / abs(h[0, 2]) < 1e-9
        assert np.max(np.linalg.norm(h - h[0], axis=1)) / np.linalg.norm(h[0]) > 1e-4  # J2 torques the orbit


# --- Batches ---------------------------------------------------------------------------------


def _stack(trees):
    return jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *trees)


@pytest.mark.parametrize("batched", [sim.run_batch, sim.fly_schedule_batch], ids=["run_batch", "fly_schedule_batch"])
def test_batch_equals_single_runs(scenario, batched):
    """A batch that differs in parameters (N' = 5 and 4, two calibrations) and in schedules gives
    each engagement's single-run outcome. Integers and flags exactly; floats to 1e-12 relative
    (vmap changes XLA's fusion, hence the last bits, never a step)."""
    s4 = build_scenario(ScenarioConfig().replace(pfv={"nav_ratio": 4.0}))
    cases = [(scenario, PULL_UP_16), (s4, NEAR_THRESHOLD), (scenario, NO_MANOEUVRE), (s4, MIXED)]
    params = _stack([c.params for c, _ in cases])
    initial = _stack([c.initial_state for c, _ in cases])
    schedules = sch.stack([cmd_schedule(d) for _, d in cases])
    out = batched(params, initial, schedules)
    for k, (c, d) in enumerate(cases):
        single = run(c, d)
        got = sim.outcome_dict(jax.tree_util.tree_map(lambda x: x[k], out))
        for key, value in single.items():
            if isinstance(value, float):
                assert got[key] == pytest.approx(value, rel=1e-12, abs=1e-15), (k, key)
            else:
                assert got[key] == value, (k, key)
    # The batch really differs: different steps and outcomes.
    assert len({int(x) for x in np.asarray(out.steps)}) == 4


def test_broadcast_batch(scenario):
    """One scenario broadcast over a batch of schedules (batch of 4: the compiled run_batch above)."""
    ds = [PULL_UP_16, NO_MANOEUVRE, PUSH_OVER_16, MIXED]
    out = sim.run_batch(
        sim.broadcast(scenario.params, 4), sim.broadcast(scenario.initial_state, 4),
        sch.stack([cmd_schedule(d) for d in ds]),
    )
    np.testing.assert_array_equal(np.asarray(out.escaped), [True, False, False, True])
    np.testing.assert_array_equal(np.asarray(out.crashed), [False, False, True, False])
    for k, d in enumerate(ds):
        single = run(scenario, d)
        assert int(out.steps[k]) == single["steps"]
        assert float(out.evasion_distance_m[k]) == pytest.approx(single["evasion_distance_m"], rel=1e-12)


# --- Precision: the miss distance to a millimetre ----------------------------------------------


@pytest.mark.parametrize("d", [NO_MANOEUVRE, PULL_UP_16, MIXED, NEAR_THRESHOLD], ids=["hold", "pull_up", "mixed", "near_threshold"])
def test_miss_distance_does_not_depend_on_where_the_engagement_is(d):
    """Without J2 the physics is invariant under rotations of the Earth: the same engagement launched
    at 0/0/0 and at 41.3 N, 73.2 W, azimuth 123.4 (every geocentric coordinate different) must give
    the same miss distance to well under a millimetre (float64 at |r| = 6.4e6 m)."""
    base = ScenarioConfig().replace(physics={"j2_enabled": False})
    a = build_scenario(base)
    b = build_scenario(base.replace(launch={"latitude_deg": 41.3, "longitude_deg": -73.2, "azimuth_deg": 123.4}))
    assert np.linalg.norm(f64(a.initial_state.r_e) - f64(b.initial_state.r_e)) > 1e6
    oa, ob = run(a, d), run(b, d)
    assert oa["steps"] == ob["steps"]
    assert (oa["escaped"], oa["crashed"], oa["truncated"]) == (ob["escaped"], ob["crashed"], ob["truncated"])
    assert abs(oa["evasion_distance_m"] - ob["evasion_distance_m"]) < 1e-3
    assert abs(oa["cpa_distance_m"] - ob["cpa_distance_m"]) < 1e-3
    assert abs(oa["residual_velocity_mps"] - ob["residual_velocity_mps"]) < 1e-6


# --- Schedules -------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "data,match",
    [
        ({"t_s": [1.0], "alpha_deg": [17.0], "heel_deg": [0.0]}, r"alpha_deg\[0\]"),
        ({"t_s": [1.0], "alpha_deg": [10.0], "heel_deg": [-91.0]}, r"heel_deg\[0\]"),
        ({"t_s": [1.0, 1.0], "alpha_deg": [10.0, 5.0], "heel_deg": [0.0, 0.0]}, r"t_s must increase"),
        ({"t_s": [-0.5], "alpha_deg": [10.0], "heel_deg": [0.0]}, r"negative"),
        ({"t_s": [1.0, 2.0], "alpha_deg": [10.0], "heel_deg": [0.0, 0.0]}, r"differ in length"),
        ({"t_s": [1.0], "alpha_deg": [10.0]}, r"missing heel_deg"),
        ({"t_s": [1.0], "alpha_deg": [True], "heel_deg": [0.0]}, r"alpha_deg\[0\]"),
        ({"t_s": [1.0], "alpha_deg": [10.0], "heel_deg": [0.0], "beta": [0.0]}, r"unknown"),
    ],
)
def test_schedule_validation(data, match):
    with pytest.raises(sch.ScheduleError, match=match):
        sch.Schedule.from_dict(data)


def test_schedule_target_holds_before_the_first_switch():
    s = sch.pad(sch.Schedule.from_dict({"t_s": [1.0, 2.0], "alpha_deg": [10.0, 12.0], "heel_deg": [5.0, -5.0]}).to_jax(DT), K)
    current = jnp.asarray([0.1, 0.2])
    np.testing.assert_array_equal(f64(sch.target(s, 99, current)), [0.1, 0.2])
    np.testing.assert_allclose(f64(sch.target(s, 100, current)), np.radians([10.0, 5.0]), rtol=1e-15)
    np.testing.assert_allclose(f64(sch.target(s, 199, current)), np.radians([10.0, 5.0]), rtol=1e-15)
    np.testing.assert_allclose(f64(sch.target(s, 5999, current)), np.radians([12.0, -5.0]), rtol=1e-15)
