"""The reference every learned policy is measured against (issue 8, parts 1 and 2; docs/optimum.md).

- `find_optimum`: the optimal open-loop escape of `evade.engagement.optimize`, written as a per-step
  command schedule and re-flown by the plain simulator (`simulate.fly`), whose numbers are the ones
  reported.
- `classical_baselines`: hand-designed manoeuvres, each a command schedule searched over its own few
  parameters by batches of plain-simulator engagements: no manoeuvre, the latest full pull-up that
  still escapes, the best single rate-limited ramp, a break turn (bank with full pull) and a vertical
  weave.
- Tables: `write_baseline_table` (the baselines and the optimum) and `write_gap_table` (each learned
  agent's gap to the optimum, in m/s and %).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, NamedTuple

import jax
import numpy as np

from evade.engagement import outcome as objective
from evade.engagement import schedule as sched
from evade.engagement import simulate as sim
from evade.engagement.optimize import OptimizeConfig, Result, optimize
from evade.engagement.scenario import Scenario
from evade.engagement.schedule import Schedule
from evade.experiments import figures, tables

AGREEMENT_TOL = 1e-6
"""Largest accepted difference (m, m/s) between the optimiser's own flight of its answer and the plain
simulator's flight of the written schedule. Both fly the same float64 steps; only the degree <-> radian
round trip of the schedule file differs (~1e-16 rad)."""
BATCH = 512
"""Engagements per batched plain-simulator call of the baseline searches: one compile serves all."""
SCHEDULE_SLOTS = 48
"""Entries every baseline schedule is padded to, for the same reason."""


class OptimumError(RuntimeError):
    """The optimiser's answer does not survive the plain simulator, or a policy beats the optimum."""


# --------------------------------------------------------------------------------------------------
# Part 1: the optimum.


def commands_to_schedule(commands_rad: np.ndarray, dt_s: float, alpha_limit_deg: float,
                         heel_limit_deg: float) -> Schedule:
    """A per-step command history (n, 2), the commands in force from t_i to t_{i+1}, as a schedule of
    one target per step. Each target is within one step's rate of the command before it, so the plain
    simulator reaches it within that step: the schedule reproduces the history exactly (to the degree
    conversion's rounding). Targets are clamped into the ranges in degrees, where rounding could put
    16 deg a hair outside."""
    deg = np.degrees(np.asarray(commands_rad, np.float64))
    alpha = np.clip(deg[:, 0], -alpha_limit_deg, alpha_limit_deg)
    heel = np.clip(deg[:, 1], -heel_limit_deg, heel_limit_deg)
    t = [round(i * dt_s, 9) for i in range(len(deg))]
    return Schedule(tuple(t), tuple(float(a) for a in alpha), tuple(float(h) for h in heel))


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

    cmds = np.asarray(trajectory.states.efv_cmd)[1:]  # states[i + 1].efv_cmd was in force over step i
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
    schedule = commands_to_schedule(cmds, cfg.simulation.dt_s, cfg.efv.alpha_limit_deg, cfg.efv.heel_limit_deg)
    traj = sim.fly(scenario, schedule)
    o = traj.outcome
    gaps = (abs(o["evasion_distance_m"] - result.flight["evasion_distance_m"]),
            abs(o["residual_velocity_mps"] - result.flight["residual_velocity_mps"]))
    if max(gaps) > AGREEMENT_TOL or o["steps"] != n or not o["escaped"]:
        raise OptimumError(f"the plain simulator does not reproduce the optimiser's answer: {o} vs {result.flight}")
    return Optimum(o, schedule, result, traj)


# --------------------------------------------------------------------------------------------------
# Part 2: classical baselines.


class Baseline(NamedTuple):
    name: str
    description: str
    parameters: str  # the chosen values of the family's parameters
    schedule: Schedule | None  # None: no manoeuvre
    outcome: dict
    searched: int  # engagements flown to choose it


def _to_jax(scenario: Scenario, s: Schedule | None) -> sched.CommandSchedule:
    cs = sched.hold() if s is None else s.to_jax(scenario.config.simulation.dt_s)
    return sched.pad(cs, SCHEDULE_SLOTS)


def fly_schedules(scenario: Scenario, schedules: list[Schedule | None]) -> list[dict]:
    """The plain simulator's outcomes of many schedules, in batches of BATCH (padded), one compile."""
    out = []
    for lo in range(0, len(schedules), BATCH):
        chunk = [_to_jax(scenario, s) for s in schedules[lo:lo + BATCH]]
        real = len(chunk)
        chunk += [chunk[-1]] * (BATCH - real)
        stacked = sched.CommandSchedule(*(np.stack(col) for col in zip(*chunk)))
        o = jax.device_get(sim.fly_batch(scenario.params, sim.broadcast(scenario.initial_state, BATCH), stacked))
        for i in range(real):
            out.append(sim.outcome_dict(sim.Outcome(*(np.asarray(x)[i] for x in o))))
    return out


def _schedule(scenario: Scenario, rows: list[tuple[float, float, float]]) -> Schedule:
    e = scenario.config.efv
    return Schedule.from_dict({"t_s": [r[0] for r in rows], "alpha_deg": [r[1] for r in rows],
                               "heel_deg": [r[2] for r in rows]}, e.alpha_limit_deg, e.heel_limit_deg)


def _step_times(scenario: Scenario, last_s: float, every_steps: int = 1) -> list[float]:
    dt = scenario.config.simulation.dt_s
    return [round(i * dt, 9) for i in range(0, int(round(last_s / dt)) + 1, every_steps)]


def classical_baselines(scenario: Scenario, log: Callable[[str], None] | None = None) -> list[Baseline]:
    """The five hand-designed manoeuvres (module docstring). Every family is searched with the plain
    simulator; start times run over every step up to the no-manoeuvre interception."""
    cfg = scenario.config
    a0, h0 = cfg.initial.efv_alpha_deg, cfg.initial.efv_heel_deg
    a_max, h_max = cfg.efv.alpha_limit_deg, cfg.efv.heel_limit_deg
    rate = cfg.efv.rate_limit_deg_per_step
    say = log or (lambda _: None)

    base = fly_schedules(scenario, [None])[0]
    t_end = base["time_s"]
    found = [Baseline("no_manoeuvre", "Table 4 commands held", "-", None, base, 1)]
    say(f"  no manoeuvre: {base['evasion_distance_m']:.3f} m")

    # The latest full pull-up: alpha to its limit at the full rate from t0, heel held.
    starts = _step_times(scenario, t_end)
    pulls = [_schedule(scenario, [(t, a_max, h0)]) for t in starts]
    outs = fly_schedules(scenario, pulls)
    ok = [i for i, o in enumerate(outs) if o["escaped"]]
    i = max(ok) if ok else int(np.argmax([o["evasion_distance_m"] for o in outs]))
    found.append(Baseline("latest_pull_up", f"alpha to {a_max:g} deg at the rate limit from t0, heel held; "
                          "the latest t0 that still escapes", f"t0 = {starts[i]:.2f} s", pulls[i], outs[i],
                          len(pulls)))
    say(f"  latest pull-up: t0 = {starts[i]:.2f} s")

    # The best single ramp: alpha at the full rate from t0 to a target alpha_T, then held.
    def ramps(times, targets):
        return [(t, a) for t in times for a in targets]

    grid = ramps(_step_times(scenario, t_end, 10), np.arange(-a_max, a_max + 1e-9, 1.0))
    outs = fly_schedules(scenario, [_schedule(scenario, [(t, a, h0)]) for t, a in grid])
    t_b, a_b = grid[max(range(len(grid)), key=lambda k: objective.rank(outs[k]))]
    dt = cfg.simulation.dt_s
    fine = ramps([round(t_b + k * dt, 9) for k in range(-10, 11) if t_b + k * dt >= 0],
                 [a for a in np.arange(a_b - 1.0, a_b + 1.0 + 1e-9, 0.05) if abs(a) <= a_max])
    fine_outs = fly_schedules(scenario, [_schedule(scenario, [(t, a, h0)]) for t, a in fine])
    k = max(range(len(fine)), key=lambda k: objective.rank(fine_outs[k]))
    t_b, a_b = fine[k]
    found.append(Baseline("best_ramp", "one rate-limited ramp of alpha: from t0 at the full rate to alpha_T, "
                          "then held (heel held)", f"t0 = {t_b:.2f} s, alpha_T = {a_b:.2f} deg",
                          _schedule(scenario, [(t_b, float(a_b), h0)]), fine_outs[k], len(grid) + len(fine)))
    say(f"  best ramp: t0 = {t_b:.2f} s, alpha_T = {a_b:.2f} deg")

    # The break turn: heel to +-90 deg and alpha to its limit, both at the full rate, from t0.
    turns = [(t, s) for s in (1.0, -1.0) for t in starts]
    outs = fly_schedules(scenario, [_schedule(scenario, [(t, a_max, s * h_max)]) for t, s in turns])
    k = max(range(len(turns)), key=lambda k: objective.rank(outs[k]))
    t_b, s_b = turns[k]
    found.append(Baseline("break_turn", f"heel to {'+' if s_b > 0 else '-'}{h_max:g} deg and alpha to {a_max:g} "
                          "deg, both at the rate limit, from t0 (the best t0)",
                          f"t0 = {t_b:.2f} s, heel {'right' if s_b > 0 else 'left'} (+z_v {'+' if s_b > 0 else '-'})",
                          _schedule(scenario, [(t_b, a_max, s_b * h_max)]), outs[k], len(turns)))
    say(f"  break turn: t0 = {t_b:.2f} s, sign {s_b:+g}")

    # The vertical weave: from t0, alpha targets alternate alpha_hi and alpha_lo every half period
    # (pull first), each approached at the full rate: a triangle wave when the half period is short.
    weaves = []
    for hi in (10.0, 12.0, 14.0, a_max):
        for lo in (-8.0, -4.0, 0.0, 4.0, a0):
            for half in (0.5, 1.0, 2.0, 3.0, 4.0, 6.0):
                for t0 in (0.0, 1.0, 2.0, 3.0):
                    n = min(int(math.ceil((t_end + 6.0 - t0) / half)), SCHEDULE_SLOTS)
                    rows = [(round(t0 + j * half, 9), hi if j % 2 == 0 else lo, h0) for j in range(n)]
                    weaves.append(((hi, lo, half, t0), _schedule(scenario, rows)))
    outs = fly_schedules(scenario, [w[1] for w in weaves])
    k = max(range(len(weaves)), key=lambda k: objective.rank(outs[k]))
    (hi, lo, half, t0), s = weaves[k]
    found.append(Baseline("vertical_weave", "from t0, alpha targets alternate alpha_hi and alpha_lo every half "
                          f"period (pull first), each approached at the {rate:g} deg/step limit (heel held)",
                          f"alpha_hi = {hi:g} deg, alpha_lo = {lo:g} deg, half period {half:g} s, t0 = {t0:g} s",
                          s, outs[k], len(weaves)))
    say(f"  vertical weave: {hi:g}/{lo:g} deg, half period {half:g} s, t0 = {t0:g} s")
    return found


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


def write_baseline_table(out_dir: Path, baselines: list[Baseline], optimum: dict | None) -> Path:
    """baselines.{csv,md} (and each schedule under schedules/): every baseline's outcome and, with the
    optimum, its gap to it. Returns the .md path."""
    out_dir = Path(out_dir)
    rows = []
    for b in baselines:
        o = b.outcome
        g = gap(optimum["residual_velocity_mps"], o["residual_velocity_mps"]) if optimum and o["escaped"] else ("", "")
        rows.append((b.name, b.description, b.parameters, b.searched) + tuple(o[k] for k in OUTCOME_COLUMNS) + g)
        if b.schedule is not None:
            tables.atomic_write(out_dir / "schedules" / f"{b.name}.json", json.dumps(b.schedule.to_dict()) + "\n")
    if optimum is not None:
        rows.append(("optimum", "optimal open-loop command history (evade optimize)", "per-step rates", "")
                    + tuple(optimum[k] for k in OUTCOME_COLUMNS) + (0.0, 0.0))
    header = ("manoeuvre", "description", "parameters", "engagements searched") + OUTCOME_COLUMNS + (
        "gap to optimum (m/s)", "gap to optimum (%)")
    return tables.write_table(out_dir / "baselines", header, rows,
                              "Classical evasion baselines against the PN pursuer (plain simulator; gap: escapes only)")[1]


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
    tables.atomic_write(out_dir / "schedules" / "optimum.json", json.dumps(opt.schedule.to_dict()) + "\n")
    return [md] + figures.plot_engagement(scenario, opt.trajectory, out_dir / "figures", "optimum",
                                          "optimal open-loop escape")


def run_optimum_stage(scenario: Scenario, out_dir: Path, config: OptimizeConfig = OptimizeConfig(),
                      log: Callable[[str], None] | None = None, optimum: Optimum | None = None,
                      strict: bool = True, warm_starts: list | None = None) -> dict:
    """Parts 1 and 2 into out_dir: optimum.md, baselines.md, schedules/*.json, figures/optimum_*.png
    (`optimum`: one already found, else `find_optimum` runs). A baseline that beats the optimum means
    the optimiser stopped short: with `strict` that raises OptimumError; without (a reduced budget),
    the baseline table is written without gaps and the names are returned under "beaten". Returns
    {"optimum": outcome, "baselines": {name: outcome}, "beaten": [names], "paths": [the .md and .png
    files, relative to out_dir]}, JSON-ready."""
    out_dir = Path(out_dir)
    opt = optimum if optimum is not None else find_optimum(scenario, config, log, warm_starts)
    paths = write_optimum(scenario, out_dir, opt, config)
    baselines = classical_baselines(scenario, log)
    beaten = bound_violations(opt.outcome, {b.name: b.outcome for b in baselines})
    if beaten and strict:
        raise OptimumError(f"classical baseline(s) {', '.join(beaten)} beat the optimum: rerun with more starts")
    paths.insert(1, write_baseline_table(out_dir, baselines, None if beaten else opt.outcome))
    return {"optimum": opt.outcome, "baselines": {b.name: b.outcome for b in baselines}, "beaten": beaten,
            "paths": [str(Path(p).relative_to(out_dir)) for p in paths]}
