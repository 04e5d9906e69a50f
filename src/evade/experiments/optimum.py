"""The reference every learned policy is measured against (issue 8, parts 1 and 2; docs/optimum.md).

- `find_optimum`: the optimal open-loop escape of `evade.engagement.optimize`, written as a per-step
  command schedule and re-flown by the plain simulator (`simulate.fly`), whose numbers are the ones
  reported.
- The classical manoeuvres it is set beside (hand-designed schedules: the break turn, the weave, ...)
  live in `evade.experiments.manoeuvres` (`classical_manoeuvres`).
- Tables: `write_manoeuvre_table` (the classical manoeuvres and the optimum, `manoeuvres.{csv,md}`)
  and `write_gap_table` (each learned agent's gap to the optimum, in m/s and %).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import jax
import numpy as np

from evade.engagement import simulate as sim
from evade.engagement.optimize import OptimizeConfig, Result, optimize
from evade.engagement.scenario import Scenario
from evade.engagement.schedule import Schedule, from_commands, trajectory_commands
from evade.experiments import figures, tables
from evade.experiments.manoeuvres import Manoeuvre, classical_manoeuvres
from evade.files import write_json

AGREEMENT_TOL = 1e-6
"""Largest accepted difference (m, m/s) between the optimiser's own flight of its answer and the plain
simulator's flight of the written schedule. Both fly the same float64 steps; only the degree <-> radian
round trip of the schedule file differs (~1e-16 rad)."""


def reproduces(outcome: dict, flight: dict) -> bool:
    """Whether the plain simulator's outcome of a written schedule is the optimiser's own flight of it:
    the same end step, an escape, distance and velocity within AGREEMENT_TOL."""
    gaps = (abs(outcome["evasion_distance_m"] - flight["evasion_distance_m"]),
            abs(outcome["residual_velocity_mps"] - flight["residual_velocity_mps"]))
    return max(gaps) <= AGREEMENT_TOL and outcome["steps"] == flight["steps"] and outcome["escaped"]


class OptimumError(RuntimeError):
    """The optimiser's answer does not survive the plain simulator, or a policy beats the optimum."""


# --------------------------------------------------------------------------------------------------
# Part 1: the optimum.


@dataclass
class Optimum:
    """The optimum as the plain simulator flies it."""

    outcome: dict  # the keys of `evade simulate --json`
    schedule: Schedule
    result: Result  # the optimiser's own record (starts, history)
    trajectory: sim.Trajectory


def warm_start_rates(scenario: Scenario, trajectory, horizon_steps: int) -> np.ndarray:
    """An engagement's command history (a `Trajectory`: an agent's flight, a schedule's) as the
    optimiser's per-step rates."""
    from evade.engagement.optimize import rates_from_commands

    cmds = trajectory_commands(trajectory)
    return rates_from_commands(scenario.params, scenario.initial_state, cmds[:horizon_steps], horizon_steps)


def find_optimum(scenario: Scenario, config: OptimizeConfig = OptimizeConfig(),
                 log: Callable[[str], None] | None = None, warm_starts: list | None = None) -> Optimum:
    """Run the optimiser, write its answer as a schedule, re-fly it with `simulate.fly` and check
    that the two flights agree (OptimumError otherwise). `warm_starts`: trajectories (agents' or
    schedules' flights) that seed the first starts, so the answer is at least as good as each
    feasible one."""
    cfg = scenario.config
    warm = None
    if warm_starts:
        warm = np.stack([warm_start_rates(scenario, t, config.horizon_steps) for t in warm_starts[: config.starts]])
    result = optimize(scenario.params, scenario.initial_state, config, log=log, warm_starts=warm)
    from evade.engagement.optimize import command_history

    n = int(result.flight["steps"])
    cmds = np.asarray(jax.jit(command_history)(scenario.params, scenario.initial_state, result.rates[:n]))
    schedule = from_commands(cmds, cfg.simulation.dt_s, cfg.efv.alpha_limit_deg, cfg.efv.heel_limit_deg)
    traj = sim.fly(scenario, schedule)
    o = traj.outcome
    if not reproduces(o, result.flight):
        raise OptimumError(f"the plain simulator does not reproduce the optimiser's answer: {o} vs {result.flight}")
    return Optimum(o, schedule, result, traj)


# --------------------------------------------------------------------------------------------------
# Tables and the bound.

OUTCOME_COLUMNS = ("escaped", "evasion_distance_m", "residual_velocity_mps", "time_s", "crashed")


def gap(optimum_v_mps: float, v_mps: float) -> tuple[float, float]:
    """(optimum - v in m/s, the same as % of the optimum)."""
    d = optimum_v_mps - v_mps
    return d, 100.0 * d / optimum_v_mps


def bound_violations(optimum: dict, outcomes: dict[str, dict], tol_mps: float = 1e-6) -> list[str]:
    """Names of escaping outcomes whose residual velocity exceeds the optimum's: each one means the
    optimiser missed a better command history (an agent's flight is itself one)."""
    v = optimum["residual_velocity_mps"]
    return [k for k, o in outcomes.items() if o["escaped"] and o["residual_velocity_mps"] > v + tol_mps]


def write_manoeuvre_table(out_dir: Path, manoeuvres: list[Manoeuvre], optimum: dict | None) -> Path:
    """manoeuvres.{csv,md} (and each schedule under schedules/): every classical manoeuvre's outcome and,
    with the optimum, its gap to it. Returns the .md path."""
    out_dir = Path(out_dir)
    rows = []
    for b in manoeuvres:
        o = b.outcome
        g = gap(optimum["residual_velocity_mps"], o["residual_velocity_mps"]) if optimum and o["escaped"] else ("", "")
        rows.append((b.name, b.description, b.parameters, b.searched) + tuple(o[k] for k in OUTCOME_COLUMNS) + g)
        if b.schedule is not None:
            write_json(out_dir / "schedules" / f"{b.name}.json", b.schedule.to_dict(), indent=None)
    if optimum is not None:
        rows.append(("optimum", "optimal open-loop command history (evade optimize)", "per-step rates", "")
                    + tuple(optimum[k] for k in OUTCOME_COLUMNS) + (0.0, 0.0))
    header = ("manoeuvre", "description", "parameters", "engagements searched") + OUTCOME_COLUMNS + (
        "gap to optimum (m/s)", "gap to optimum (%)")
    return tables.write_table(out_dir / "manoeuvres", header, rows,
                              "Classical evasion manoeuvres against the PN pursuer (plain simulator; gap: escapes only)")[1]


def write_gap_table(out_dir: Path, optimum: dict, agents: dict[str, dict]) -> Path:
    """gap_to_optimum.{csv,md}: each learned agent's outcome (name -> the `evade simulate --json` keys,
    e.g. `fly_agent(agent).outcome`) and its gap to the optimum's residual velocity, in m/s and %.
    A captured agent's gap is left empty. Raises OptimumError if an escaping agent beats the optimum.
    Returns the .md path."""
    bad = bound_violations(optimum, agents)
    if bad:
        raise OptimumError(f"{', '.join(bad)} beat the optimum ({optimum['residual_velocity_mps']:.4f} m/s): the "
                           "optimiser missed a better command history; rerun evade optimize with more starts")
    rows = []
    for name, o in agents.items():
        g = gap(optimum["residual_velocity_mps"], o["residual_velocity_mps"]) if o["escaped"] else ("", "")
        rows.append((name,) + tuple(o[k] for k in OUTCOME_COLUMNS) + g)
    rows.append(("optimum (open loop)",) + tuple(optimum[k] for k in OUTCOME_COLUMNS) + (0.0, 0.0))
    header = ("agent",) + OUTCOME_COLUMNS + ("gap to optimum (m/s)", "gap to optimum (%)")
    return tables.write_table(Path(out_dir) / "gap_to_optimum", header, rows,
                              "Learned agents against the optimal open-loop escape (gap: escapes only)")[1]


def write_optimum(scenario: Scenario, out_dir: Path, opt: Optimum, config: OptimizeConfig) -> list[Path]:
    """optimum.{csv,md} (the outcome and the optimiser's settings), schedules/optimum.json and the
    optimum's figures under figures/. Returns the .md and .png paths."""
    out_dir = Path(out_dir)
    r = opt.result
    found = np.isfinite(r.start_velocity_mps)
    rows = [(k, opt.outcome[k]) for k in opt.outcome] + [
        ("starts", config.starts), ("seed", config.seed), ("starts that found an escape", int(found.sum())),
        ("best start", r.best_start),
        ("second-best start's residual velocity (m/s)", float(np.sort(r.start_velocity_mps[found])[-2])
         if found.sum() > 1 else ""),
        ("control grid (steps per block, by level)", " ".join(map(str, config.block_steps))),
        ("Adam iterations (by level)", " ".join(map(str, config.iterations))),
        ("optimiser wall time (s)", round(r.wall_s, 1)),
    ]
    md = tables.write_table(out_dir / "optimum", ("quantity", "value"), rows,
                            "The optimal open-loop escape (plain simulator)")[1]
    write_json(out_dir / "schedules" / "optimum.json", opt.schedule.to_dict(), indent=None)
    return [md] + figures.plot_engagement(scenario, opt.trajectory, out_dir / "figures", "optimum",
                                          "optimal open-loop escape")


def run_optimum_stage(scenario: Scenario, out_dir: Path, config: OptimizeConfig = OptimizeConfig(),
                      log: Callable[[str], None] | None = None, optimum: Optimum | None = None,
                      strict: bool = True, warm_starts: list | None = None) -> dict:
    """Parts 1 and 2 into out_dir: optimum.md, manoeuvres.md (the classical manoeuvres),
    schedules/*.json, figures/optimum_*.png (`optimum`: one already found, else `find_optimum` runs).
    A classical manoeuvre that beats the optimum means the optimiser stopped short: with `strict` that
    raises OptimumError; without (a reduced budget), the manoeuvre table is written without gaps and
    the names are returned under "beaten". Returns {"optimum": outcome, "manoeuvres": {name: outcome}
    (the classical manoeuvres; the key kept for the stage records), "beaten": [names], "paths": [the
    .md and .png files, relative to out_dir]}, JSON-ready."""
    out_dir = Path(out_dir)
    opt = optimum if optimum is not None else find_optimum(scenario, config, log, warm_starts)
    paths = write_optimum(scenario, out_dir, opt, config)
    manoeuvres = classical_manoeuvres(scenario, log)
    beaten = bound_violations(opt.outcome, {b.name: b.outcome for b in manoeuvres})
    if beaten and strict:
        raise OptimumError(f"classical manoeuvre(s) {', '.join(beaten)} beat the optimum: rerun with more starts")
    paths.insert(1, write_manoeuvre_table(out_dir, manoeuvres, None if beaten else opt.outcome))
    return {"optimum": opt.outcome, "manoeuvres": {b.name: b.outcome for b in manoeuvres}, "beaten": beaten,
            "paths": [str(Path(p).relative_to(out_dir)) for p in paths]}


def warm_starts(paths: list[str], scenario: Scenario) -> list:
    """`evade optimize --warm-start PATH`: a schedule file (.json) flown by the simulator, or an agent
    (a run directory or checkpoint) flown deterministically; each flight's commands seed one start.
    OptimumError names the path that cannot be used."""
    from evade.engagement.schedule import ScheduleError
    from evade.learners.flight import fly_agent
    from evade.learners.registry import load_agent
    from evade.learners.checkpoint import CheckpointError

    efv = scenario.config.efv
    flights = []
    for path in map(str, paths):
        try:
            if path.endswith(".json"):
                flights.append(sim.fly(scenario, Schedule.from_json(path, efv.alpha_limit_deg, efv.heel_limit_deg)))
            else:
                agent = load_agent(path)
                if agent.scenario.config != scenario.config:
                    raise OptimumError(f"--warm-start {path}: the agent was trained on another scenario")
                flights.append(fly_agent(agent))
        except (CheckpointError, ScheduleError) as err:
            raise OptimumError(f"--warm-start {path}: {err}") from err
    return flights
