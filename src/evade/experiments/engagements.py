"""The engagement stage of `evade reproduce`: the calibrated initial state beside the paper's Table 4,
and reference engagements (the no-manoeuvre case of the paper's Fig. 4 and a full pull-up), each with
its table row and figures."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from evade.engagement import dynamics
from evade.engagement.schedule import Schedule
from evade.engagement.scenario import Scenario
from evade.engagement.simulate import fly
from evade.experiments import figures, paper, tables
from evade.physics import frames, vec
from evade.files import write_json

OUTCOME_COLUMNS = (
    "evasion_distance_m", "cpa_distance_m", "residual_velocity_mps", "cpa_residual_velocity_mps",
    "time_s", "steps", "escaped", "crashed", "truncated", "pursuer_speed_mps",
)


def reference_schedules(scenario: Scenario) -> dict[str, tuple[str, Schedule | None]]:
    """Named open-loop engagements: (description, schedule)."""
    alpha_max = scenario.config.efv.alpha_limit_deg
    heel0 = scenario.config.initial.efv_heel_deg
    return {
        "no_manoeuvre": ("no manoeuvre: Table 4 commands held (paper Fig. 4)", None),
        "pull_up": (
            f"full pull-up to {alpha_max:g} deg from t = 0, heel held",
            Schedule.from_dict({"t_s": [0.0], "alpha_deg": [alpha_max], "heel_deg": [heel0]},
                               alpha_max, scenario.config.efv.heel_limit_deg),
        ),
    }


def initial_state_rows(scenario: Scenario) -> list[tuple]:
    """Table 4 beside the state the calibration built, each quantity measured from that state."""
    p, s = scenario.params, scenario.initial_state
    t4 = paper.paper_tables()["table4_initial_state"]
    a_e = dynamics.efv_acceleration(p, s.r_e, s.v_e, s.efv_cmd)
    a_p = dynamics.pfv_acceleration(p, s.r_p, s.v_p, s.pfv_cmd)
    pn = np.degrees(np.asarray(dynamics.pn_commands(p, s)))
    along = lambda a, v: float(vec.dot(a, v) / vec.norm(v))  # noqa: E731
    ours = {
        "distance_m": float(vec.norm(s.r_e - s.r_p)),
        "dt_s": scenario.config.simulation.dt_s,
        "rate_limit_alpha_deg_per_step": scenario.config.efv.rate_limit_deg_per_step,
        "rate_limit_heel_deg_per_step": scenario.config.efv.rate_limit_deg_per_step,
        "efv_speed_mps": float(vec.norm(s.v_e)),
        "efv_accel_mps2": along(a_e, s.v_e),
        "efv_alpha_deg": float(np.degrees(s.efv_cmd[0])),
        "efv_heel_deg": float(np.degrees(s.efv_cmd[1])),
        "pfv_speed_mps": float(vec.norm(s.v_p)),
        "pfv_accel_mps2": along(a_p, s.v_p),
        "pfv_alpha_deg": float(pn[0]),
        "pfv_beta_deg": float(pn[1]),
    }
    return [(k, t4[k], ours[k], ours[k] - t4[k]) for k in t4]


def calibration_rows(scenario: Scenario) -> list[tuple]:
    cal = scenario.calibration
    s = scenario.initial_state
    return [
        ("EFV local flight-path angle theta_E0 (deg)", cal.theta_e0_local_deg),
        ("EFV velocity elevation in launch axes (deg)", cal.theta_launch_deg),
        ("EFV reference area S_E (m^2)", cal.efv_area_m2),
        ("LOS elevation eps0 (deg)", cal.eps0_deg),
        ("EFV heading offset (deg)", cal.heading_offset_deg),
        ("PFV reference area S_P (m^2)", cal.pfv_area_m2),
        ("PFV thrust T_P (N)", cal.pfv_thrust_n),
        ("closing speed Vc0 (m/s)", cal.closing_speed_mps),
        ("PN gain K1 (s)", cal.k1_s),
        ("PN gain K2 (deg/g)", cal.k2_deg_per_g),
        ("EFV altitude (m)", cal.efv_altitude_m),
        ("PFV altitude (m)", float(frames.altitude_m(s.r_p, scenario.params.earth_radius_m))),
        ("largest calibration residual", cal.residual_max),
    ]


def run_engagement_stage(scenario: Scenario, out_dir: Path) -> dict:
    """Both halves below. Returns the reference outcomes by name."""
    write_calibration(scenario, out_dir)
    return run_reference_engagements(scenario, out_dir)


def write_calibration(scenario: Scenario, out_dir: Path) -> None:
    """initial_state.{csv,md} (the Table 4 analogue) and calibration.{csv,md} under out_dir."""
    out_dir = Path(out_dir)
    tables.write_table(
        out_dir / "initial_state", ("quantity", "paper (Table 4)", "ours", "ours - paper"),
        initial_state_rows(scenario), "Initial state: the paper's Table 4 beside the calibrated scenario",
    )
    tables.write_table(
        out_dir / "calibration", ("solved quantity", "value"), calibration_rows(scenario),
        "Calibration: the scenario page's six unknowns and the derived PN gains",
    )


def run_reference_engagements(scenario: Scenario, out_dir: Path) -> dict:
    """engagements.{csv,md}, the schedules and the figures of each reference engagement (the Fig. 4
    analogue) under out_dir. Returns the outcomes by name."""
    out_dir = Path(out_dir)
    outcomes, rows = {}, []
    for name, (description, schedule) in reference_schedules(scenario).items():
        traj = fly(scenario, schedule)
        outcomes[name] = traj.outcome
        figures.plot_engagement(scenario, traj, out_dir / "figures", name, description)
        if schedule is not None:
            write_json(out_dir / "schedules" / f"{name}.json", schedule.to_dict(), indent=None)
        paper_value = paper.NO_MANOEUVRE_EVASION_M if name == "no_manoeuvre" else ""
        rows.append((name, description, paper_value) + tuple(traj.outcome[k] for k in OUTCOME_COLUMNS))
    tables.write_table(
        out_dir / "engagements", ("engagement", "description", "paper evasion distance (m)") + OUTCOME_COLUMNS,
        rows, "Reference engagements (discrete values at t_{n-1}; cpa_ values inside the last step)",
    )
    return outcomes
