"""Self-checks of the float64 NumPy reference (tests/reference/engagement_np.py).

The reference is what the JAX simulator is checked against, so it is checked first against what
the scenario page (docs/scenario.md) prints, against `ambiance`, and against scipy's DOP853.
"""

import math

import numpy as np
import pytest
from ambiance import Atmosphere

try:  # tests/ on sys.path (pytest's default rootdir-relative import, no tests/__init__.py)
    from reference import engagement_np as ref
except ImportError:  # tests/ is a package
    from tests.reference import engagement_np as ref

PULL_UP_16 = {"t_s": [0.0], "alpha_deg": [16.0], "heel_deg": [-0.3755]}


@pytest.fixture(scope="module")
def cal():
    return ref.calibrate()


@pytest.fixture(scope="module")
def no_manoeuvre_traj():
    return ref.simulate_trajectory(None)


# --- Calibration (scenario.md "Initial state, and the calibration ...") ---------------------

# (key, value printed on the page, number of decimals printed)
PAGE_VALUES = [
    ("theta_E0_local_deg", -22.1515, 4),
    ("theta_launch_deg", -22.1340, 4),
    ("S_E_m2", 4.6567, 4),
    ("eps0_deg", 12.7658, 4),
    ("heading_offset_deg", -0.4106, 4),
    ("S_P_m2", 0.38417, 5),
    ("T_P_N", 183.948, 3),
    ("Vc0_mps", 167.211, 3),
    ("K1_s", 85.2537, 4),
    ("K2_deg_per_g", 10.0829, 4),
    ("efv_altitude_m", 702.23, 2),
]


@pytest.mark.parametrize("key,printed,decimals", PAGE_VALUES)
def test_calibration_reproduces_page_digits(cal, key, printed, decimals):
    assert round(cal[key], decimals) == pytest.approx(printed, abs=1e-12)


def test_calibration_residual_and_initial_conditions(cal):
    p = cal["params"]
    assert cal["max_residual"] < 1e-9
    r_E, v_E, r_P, v_P = cal["r_E"], cal["v_E"], cal["r_P"], cal["v_P"]
    assert np.linalg.norm(r_E - r_P) == pytest.approx(2000.0, abs=1e-9)
    assert np.linalg.norm(v_E) == pytest.approx(98.0640, abs=1e-10)
    assert np.linalg.norm(v_P) == pytest.approx(72.2426, abs=1e-10)
    assert ref.altitude_m(r_P, p) == pytest.approx(260.0, abs=1e-9)
    # Table 4's accelerations, and PN (b = 1) at t0 gives Table 4's alpha_P, beta_P.
    a_E = ref.efv_acceleration(r_E, v_E, math.radians(7.3443), math.radians(-0.3755), cal["S_E_m2"], p)
    assert float(np.dot(a_E, v_E)) / np.linalg.norm(v_E) == pytest.approx(0.9434, abs=1e-12)
    alpha, beta = ref.pn_commands_rad(r_E, v_E, r_P, v_P, cal, p)
    assert math.degrees(alpha) == pytest.approx(10.0898, abs=1e-10)
    assert math.degrees(beta) == pytest.approx(0.2869, abs=1e-10)
    a_P = ref.pfv_acceleration(r_P, v_P, alpha, beta, cal["S_P_m2"], cal["T_P_N"], p)
    assert float(np.dot(a_P, v_P)) / np.linalg.norm(v_P) == pytest.approx(0.5792, abs=1e-9)


def test_calibration_is_resolved_from_config():
    no_j2 = ref.calibrate(j2=0.0)
    assert no_j2["max_residual"] < 1e-9
    # Without J2, |g| at the equator is smaller, so the PFV's load at t0 and K2 change.
    assert no_j2["K2_deg_per_g"] > ref.calibrate()["K2_deg_per_g"] + 1e-3


# --- Atmosphere ------------------------------------------------------------------------------


@pytest.mark.parametrize("h_m", [0.0, 260.0, 702.23, 1000.0, 3000.0, 8000.0, 11000.0, 12500.0, 15000.0])
def test_atmosphere_matches_ambiance(h_m):
    T, P, rho = ref.atmosphere(h_m, ref.make_params())
    atm = Atmosphere(h_m)
    assert T == pytest.approx(float(atm.temperature[0]), rel=1e-6)
    assert P == pytest.approx(float(atm.pressure[0]), rel=1e-6)
    assert rho == pytest.approx(float(atm.density[0]), rel=1e-6)


# --- Integrator ------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "cmd_efv,cmd_pfv", [((7.3443, -0.3755), (10.0898, 0.2869)), ((16.0, 30.0), (-5.0, 12.0))]
)
def test_rk4_matches_solve_ivp_over_one_second(cal, cmd_efv, cmd_pfv):
    s0 = {k: cal[k] for k in ("r_E", "v_E", "r_P", "v_P")}
    a = ref.integrate_segment_rk4(s0, cmd_efv, cmd_pfv, (0.0, 1.0), calibration=cal)
    b = ref.integrate_segment_solve_ivp(s0, cmd_efv, cmd_pfv, (0.0, 1.0), calibration=cal)
    for k in ("r_E", "r_P"):
        assert np.max(np.abs(a[k] - b[k])) < 1e-6
    for k in ("v_E", "v_P"):
        assert np.max(np.abs(a[k] - b[k])) < 1e-8


def test_rk4_is_fourth_order(cal):
    s0 = {k: cal[k] for k in ("r_E", "v_E", "r_P", "v_P")}
    cmd_efv, cmd_pfv = (16.0, 30.0), (-5.0, 12.0)
    exact = ref.integrate_segment_solve_ivp(s0, cmd_efv, cmd_pfv, (0.0, 1.0), calibration=cal)
    errs = []
    for dt in (0.25, 0.125):
        a = ref.integrate_segment_rk4(s0, cmd_efv, cmd_pfv, (0.0, 1.0), calibration=cal, dt=dt)
        errs.append(np.linalg.norm(a["r_E"] - exact["r_E"]))
    assert 12.0 < errs[0] / errs[1] < 20.0


# --- Engagement ------------------------------------------------------------------------------


def test_no_manoeuvre_is_captured(no_manoeuvre_traj):
    out = no_manoeuvre_traj["outcome"]
    assert out["evasion_distance_m"] < 1.0
    assert out["cpa_distance_m"] < 0.1
    assert not out["escaped"] and not out["crashed"] and not out["truncated"]
    assert out == ref.simulate(None)


def test_termination_convention(no_manoeuvre_traj):
    tr = no_manoeuvre_traj
    out = tr["outcome"]
    d = np.linalg.norm(tr["r_E"] - tr["r_P"], axis=1)
    n = out["steps"]
    assert len(d) == n + 1  # states t_0 .. t_n
    assert np.all(np.diff(d[:n]) < 0.0)  # strictly closing until t_{n-1}
    assert d[n] >= d[n - 1]
    assert out["evasion_distance_m"] == pytest.approx(d[n - 1], rel=1e-14)
    assert out["time_s"] == round((n - 1) * 0.01, 12)
    assert out["residual_velocity_mps"] == pytest.approx(np.linalg.norm(tr["v_E"][n - 1]), rel=1e-14)
    assert out["pursuer_speed_mps"] == pytest.approx(np.linalg.norm(tr["v_P"][n - 1]), rel=1e-14)
    # Held commands: the EFV's commands never move from Table 4's.
    assert np.all(tr["commands_efv_deg"] == np.array([7.3443, -0.3755]))


def test_pull_up_escapes():
    out = ref.simulate(PULL_UP_16)
    assert out["escaped"] and not out["crashed"] and not out["truncated"]
    assert out["evasion_distance_m"] > 50.0
    assert out["residual_velocity_mps"] < 98.064  # escaping costs speed


def test_schedule_activation_and_rate_limit():
    schedule = {"t_s": [3.25], "alpha_deg": [16.0], "heel_deg": [10.0]}
    tr = ref.simulate_trajectory(schedule, t_max_s=4.0)
    cmds = tr["commands_efv_deg"]
    # Step 325 (t = 3.25 s) is the first to move; before it the commands hold.
    assert np.all(cmds[:325] == np.array([7.3443, -0.3755]))
    assert cmds[325] == pytest.approx([7.3543, -0.3655], abs=1e-12)
    moves = np.abs(np.diff(cmds, axis=0))
    assert np.all(moves <= 0.01 + 1e-12)
    assert tr["outcome"]["truncated"] and tr["outcome"]["steps"] == 400
    assert tr["outcome"]["time_s"] == 4.0


def test_push_over_dive_crashes():
    out = ref.simulate({"t_s": [0.0], "alpha_deg": [-16.0], "heel_deg": [-0.3755]})
    assert out["crashed"] and not out["escaped"] and not out["truncated"]
    assert out["evasion_distance_m"] > 30.0  # far away, yet a capture
