"""The classical evasion manoeuvres (issue 8, part 2; docs/optimum.md): hand-designed command
schedules, each searched over its own few parameters by batches of plain-simulator engagements, the
reference a learned policy and the optimum (`evade.experiments.optimum`) are set beside: no manoeuvre,
the latest full pull-up that still escapes, the best single rate-limited ramp, a break turn (bank with
full pull) and a vertical weave. Each family's best is chosen by the paper's ranking
(`evade.engagement.outcome.rank`).
"""

from __future__ import annotations

import math
from typing import Callable, NamedTuple

import jax
import numpy as np

from evade.engagement import outcome as objective
from evade.engagement import schedule as sched
from evade.engagement import simulate as sim
from evade.engagement.scenario import Scenario
from evade.engagement.schedule import Schedule

BATCH = 512
"""Engagements per batched plain-simulator call of the manoeuvre searches: one compile serves all."""
SCHEDULE_SLOTS = 48
"""Entries every manoeuvre's schedule is padded to, for the same reason."""


class Manoeuvre(NamedTuple):
    """One hand-designed manoeuvre, chosen within its family by the plain simulator."""

    name: str
    description: str
    parameters: str  # the chosen values of the family's parameters
    schedule: Schedule | None  # None: no manoeuvre
    outcome: dict
    searched: int  # engagements flown to choose it


def _padded(scenario: Scenario, s: Schedule | None) -> sched.CommandSchedule:
    """The schedule as padded arrays (NumPy: thousands are built per search, each a device call in JAX)."""
    cs = (sched.CommandSchedule(*(np.asarray(x) for x in sched.hold())) if s is None
          else s.to_numpy(scenario.config.simulation.dt_s))
    return sched.pad_numpy(cs, SCHEDULE_SLOTS)


def fly_schedules(scenario: Scenario, schedules: list[Schedule | None]) -> list[dict]:
    """The plain simulator's outcomes of many schedules, in batches of BATCH (padded), one compile."""
    out = []
    for lo in range(0, len(schedules), BATCH):
        chunk = [_padded(scenario, s) for s in schedules[lo:lo + BATCH]]
        real = len(chunk)
        chunk += [chunk[-1]] * (BATCH - real)
        stacked = sched.CommandSchedule(*(np.stack(col) for col in zip(*chunk)))
        o = jax.device_get(sim.fly_schedule_batch(scenario.params, sim.broadcast(scenario.initial_state, BATCH),
                                                  stacked))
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


def classical_manoeuvres(scenario: Scenario, log: Callable[[str], None] | None = None) -> list[Manoeuvre]:
    """The five hand-designed manoeuvres (module docstring). Every family is searched with the plain
    simulator; start times run over every step up to the no-manoeuvre interception."""
    cfg = scenario.config
    a0, h0 = cfg.initial.efv_alpha_deg, cfg.initial.efv_heel_deg
    a_max, h_max = cfg.efv.alpha_limit_deg, cfg.efv.heel_limit_deg
    rate = cfg.efv.rate_limit_deg_per_step
    say = log or (lambda _: None)

    base = fly_schedules(scenario, [None])[0]
    t_end = base["time_s"]
    found = [Manoeuvre("no_manoeuvre", "Table 4 commands held", "-", None, base, 1)]
    say(f"  no manoeuvre: {base['evasion_distance_m']:.3f} m")

    # The latest full pull-up: alpha to its limit at the full rate from t0, heel held.
    starts = _step_times(scenario, t_end)
    pulls = [_schedule(scenario, [(t, a_max, h0)]) for t in starts]
    outs = fly_schedules(scenario, pulls)
    ok = [i for i, o in enumerate(outs) if o["escaped"]]
    i = max(ok) if ok else int(np.argmax([o["evasion_distance_m"] for o in outs]))
    found.append(Manoeuvre("latest_pull_up", f"alpha to {a_max:g} deg at the rate limit from t0, heel held; "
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
    found.append(Manoeuvre("best_ramp", "one rate-limited ramp of alpha: from t0 at the full rate to alpha_T, "
                          "then held (heel held)", f"t0 = {t_b:.2f} s, alpha_T = {a_b:.2f} deg",
                          _schedule(scenario, [(t_b, float(a_b), h0)]), fine_outs[k], len(grid) + len(fine)))
    say(f"  best ramp: t0 = {t_b:.2f} s, alpha_T = {a_b:.2f} deg")

    # The break turn: heel to +-90 deg and alpha to its limit, both at the full rate, from t0.
    turns = [(t, s) for s in (1.0, -1.0) for t in starts]
    outs = fly_schedules(scenario, [_schedule(scenario, [(t, a_max, s * h_max)]) for t, s in turns])
    k = max(range(len(turns)), key=lambda k: objective.rank(outs[k]))
    t_b, s_b = turns[k]
    found.append(Manoeuvre("break_turn", f"heel to {'+' if s_b > 0 else '-'}{h_max:g} deg and alpha to {a_max:g} "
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
    found.append(Manoeuvre("vertical_weave", "from t0, alpha targets alternate alpha_hi and alpha_lo every half "
                          f"period (pull first), each approached at the {rate:g} deg/step limit (heel held)",
                          f"alpha_hi = {hi:g} deg, alpha_lo = {lo:g} deg, half period {half:g} s, t0 = {t0:g} s",
                          s, outs[k], len(weaves)))
    say(f"  vertical weave: {hi:g}/{lo:g} deg, half period {half:g} s, t0 = {t0:g} s")
    return found
