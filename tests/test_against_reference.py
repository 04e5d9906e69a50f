"""The JAX engagement against the independent float64 NumPy reference
(tests/reference/engagement_np.py, itself checked in test_reference_selfcheck.py): calibrations,
outcomes of whole engagements, and a trajectory state by state."""

import math

import evade  # noqa: F401  (x64 before any other jax use)

import numpy as np
import pytest

from evade.engagement import simulate as sim
from evade.engagement.config import ScenarioConfig
from evade.engagement.schedule import Schedule, hold
from evade.engagement.scenario import build_scenario

try:  # tests/ on sys.path (pytest's default rootdir-relative import, no tests/__init__.py)
    from reference import engagement_np as ref
except ImportError:  # tests/ is a package
    from tests.reference import engagement_np as ref

SCHEDULES = {
    "no_manoeuvre": None,
    "pull_up_16": {"t_s": [0.0], "alpha_deg": [16.0], "heel_deg": [-0.3755]},
    "heel_changes": {"t_s": [1.0, 5.0, 9.0], "alpha_deg": [14.0, 16.0, 8.0], "heel_deg": [45.0, -30.0, 0.0]},
    "mid_course_captured": {"t_s": [2.0, 6.5], "alpha_deg": [12.0, 4.0], "heel_deg": [30.0, -20.0]},
    "near_threshold": {"t_s": [0.0, 3.25, 8.0], "alpha_deg": [16.0, 10.0, 16.0], "heel_deg": [-0.3755, 60.0, -45.0]},
    "push_over_crash": {"t_s": [0.0], "alpha_deg": [-16.0], "heel_deg": [-0.3755]},
}

# Calibration field of evade <-> key of the reference.
CALIBRATION_KEYS = [
    ("theta_e0_local_deg", "theta_E0_local_deg"),
    ("theta_launch_deg", "theta_launch_deg"),
    ("efv_area_m2", "S_E_m2"),
    ("eps0_deg", "eps0_deg"),
    ("heading_offset_deg", "heading_offset_deg"),
    ("pfv_area_m2", "S_P_m2"),
    ("pfv_thrust_n", "T_P_N"),
    ("closing_speed_mps", "Vc0_mps"),
    ("k1_s", "K1_s"),
    ("k2_deg_per_g", "K2_deg_per_g"),
    ("efv_altitude_m", "efv_altitude_m"),
]


@pytest.fixture(scope="module")
def scenario():
    return build_scenario()


def _schedule(d):
    return None if d is None else Schedule.from_dict(d)


def _compare_calibrations(s, r):
    for ours, theirs in CALIBRATION_KEYS:
        assert getattr(s.calibration, ours) == pytest.approx(r[theirs], rel=1e-9), ours
    st = s.initial_state
    for ours, theirs in (("r_e", "r_E"), ("r_p", "r_P")):
        np.testing.assert_allclose(np.asarray(getattr(st, ours)), r[theirs], rtol=0, atol=1e-6, err_msg=ours)
    for ours, theirs in (("v_e", "v_E"), ("v_p", "v_P")):
        np.testing.assert_allclose(np.asarray(getattr(st, ours)), r[theirs], rtol=0, atol=1e-9, err_msg=ours)
    assert math.degrees(float(s.params.k2_rad_per_g)) == pytest.approx(r["K2_deg_per_g"], rel=1e-9)


def test_default_calibration_matches_reference(scenario):
    _compare_calibrations(scenario, ref.calibrate())


def test_non_default_calibration_matches_reference():
    """The config's fields reach the calibration as the reference's keywords do."""
    cfg = ScenarioConfig().replace(
        launch={"latitude_deg": 30.0, "longitude_deg": -60.0, "azimuth_deg": 45.0},
        pfv={"nav_ratio": 4.0},
        efv={"k_induced": 0.3},
        physics={"j2_enabled": False},
    )
    r = ref.calibrate(B0_deg=30.0, L0_deg=-60.0, A0_deg=45.0, nav_ratio=4.0, k_E=0.3, j2=0.0)
    _compare_calibrations(build_scenario(cfg), r)


def _compare_outcomes(ours, theirs):
    for key in ("evasion_distance_m", "cpa_distance_m"):
        assert abs(ours[key] - theirs[key]) < 1e-3, (key, ours[key], theirs[key])
    for key in ("residual_velocity_mps", "cpa_residual_velocity_mps"):
        assert abs(ours[key] - theirs[key]) < 1e-4, (key, ours[key], theirs[key])
    for key in ("steps", "escaped", "crashed", "truncated"):
        assert ours[key] == theirs[key], (key, ours[key], theirs[key])
    # Both are t_{n-1} = (n - 1) dt from the step count; the reference rounds to 1e-12 s.
    assert ours["time_s"] == pytest.approx(theirs["time_s"], abs=1e-12)


# What each schedule is there to cover: (escaped, crashed, evasion distance range in m).
REGIMES = {
    "no_manoeuvre": (False, False, 0.0, 1.0),
    "pull_up_16": (True, False, 60.0, 1e4),
    "heel_changes": (True, False, 30.0, 1e4),
    "mid_course_captured": (False, False, 0.0, 1.0),
    "near_threshold": (True, False, 30.0, 32.0),
    "push_over_crash": (False, True, 30.0, 1e4),
}


@pytest.mark.parametrize("name", list(SCHEDULES))
def test_engagement_outcome_matches_reference(scenario, name):
    d = SCHEDULES[name]
    ours = sim.fly(scenario, _schedule(d)).outcome
    _compare_outcomes(ours, ref.simulate(d))
    escaped, crashed, lo, hi = REGIMES[name]
    assert (ours["escaped"], ours["crashed"], ours["truncated"]) == (escaped, crashed, False)
    assert lo < ours["evasion_distance_m"] < hi


def test_truncated_engagement_matches_reference():
    s = build_scenario(ScenarioConfig().replace(simulation={"max_time_s": 5.0}))
    ours = sim.outcome_dict(sim.run(s.params, s.initial_state, hold()))
    theirs = ref.simulate(None, t_max_s=5.0)
    assert theirs["truncated"] and theirs["steps"] == 500
    _compare_outcomes(ours, theirs)


def test_trajectory_matches_reference_state_by_state(scenario):
    """The heel-changing schedule, every state t_0 .. t_{n-1} and every command flown: positions to
    1e-6 m and velocities to 1e-7 m/s (the miss distance needs 1e-3 m), commands to 1e-9 / 1e-7 deg."""
    d = SCHEDULES["heel_changes"]
    traj = sim.fly(scenario, _schedule(d))
    r = ref.simulate_trajectory(d)
    n = traj.outcome["steps"]
    assert r["outcome"]["steps"] == n
    assert len(traj.t_s) == n  # t_0 .. t_{n-1}
    np.testing.assert_allclose(traj.t_s, r["t"][:n], rtol=0, atol=1e-12)
    for ours, theirs, tol in (("r_e", "r_E", 1e-6), ("r_p", "r_P", 1e-6), ("v_e", "v_E", 1e-7), ("v_p", "v_P", 1e-7)):
        diff = np.max(np.abs(np.asarray(getattr(traj.states, ours)) - r[theirs][:n]))
        assert diff < tol, (ours, diff)
    # states[i].efv_cmd / pfv_cmd are the commands flown over step i-1; the reference lists them
    # by step.
    np.testing.assert_allclose(np.degrees(np.asarray(traj.states.efv_cmd[1:])), r["commands_efv_deg"][: n - 1], rtol=0, atol=1e-9)
    # PN's commands are K1 K2 times LOS rates ~ w x Delta / |Delta|^2: near the end (|Delta| ~ 50 m)
    # they amplify the states' ~1e-10 rounding differences, hence 1e-7 deg.
    np.testing.assert_allclose(np.degrees(np.asarray(traj.states.pfv_cmd[1:])), r["commands_pfv_deg"][: n - 1], rtol=0, atol=1e-7)
    # The distance history, the quantity that ends the engagement, to a micrometre.
    d_ours = np.linalg.norm(np.asarray(traj.states.r_e) - np.asarray(traj.states.r_p), axis=1)
    d_ref = np.linalg.norm(r["r_E"][:n] - r["r_P"][:n], axis=1)
    assert np.max(np.abs(d_ours - d_ref)) < 1e-6
