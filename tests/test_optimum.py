"""The optimal open-loop escape and the classical manoeuvres (issue 8, parts 1 and 2).

The optimiser runs here in a reduced configuration (REDUCED: 2 starts, two control-grid levels, 30
Adam iterations and 1 polish round, against the CLI's 32 starts, four levels, 320 iterations and 20
rounds), so that the file stays within minutes; what it asserts holds for any configuration: the
answer is a flown, feasible command history that the plain simulator reproduces, it respects the
rate limits and ranges exactly, and it is at least as good as every classical manoeuvre."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import evade  # noqa: F401
from evade.cli import main
from evade.engagement import optimize as opt
from evade.engagement import simulate as sim
from evade.engagement.scenario import build_scenario
from evade.engagement.schedule import Schedule, from_commands
from evade.experiments import manoeuvres, optimum

REDUCED = opt.OptimizeConfig(starts=2, block_steps=(100, 20), iterations=(20, 10), learning_rate=(0.08, 0.03),
                             polish_rounds=1)
SEEDS = (0,)
"""One seed's optimum from random starts (seed 0: 67.00 m/s here, above every classical manoeuvre's
escape, the best of which is best_ramp at 65.96 m/s). A second seed's answer from random starts alone
lands in another basin (an earlier 6-start REDUCED measured 67.905 vs 67.991 m/s; docs/optimum.md), so
its agreement was an expected failure that could not fail; that warm-started seeds agree is
test_a_warm_start_is_never_lost_and_makes_seeds_agree."""


@pytest.fixture(scope="module")
def scenario():
    return build_scenario()


@pytest.fixture(scope="module")
def optima(scenario):
    return {seed: optimum.find_optimum(scenario, dataclasses.replace(REDUCED, seed=seed))
            for seed in SEEDS}


@pytest.fixture(scope="module")
def classical(scenario):
    return manoeuvres.classical_manoeuvres(scenario)


def test_fly_rates_is_the_simulator(scenario):
    """Zero rates are the no-manoeuvre engagement, alpha at +1 every step the full pull-up from t = 0:
    the differentiable scan ends where simulate.run does, with the same discrete values."""
    p, s0, cfg = scenario.params, scenario.initial_state, scenario.config
    rates = jnp.zeros((2, REDUCED.horizon_steps, 2)).at[1, :, 0].set(1.0)
    f = jax.device_get(opt.fly_rates_batch(p, s0, rates, segment_steps=REDUCED.segment_steps))
    pull = Schedule((0.0,), (cfg.efv.alpha_limit_deg,), (cfg.initial.efv_heel_deg,))
    for i, schedule in enumerate((None, pull)):
        o = sim.fly(scenario, schedule).outcome
        assert int(f.steps[i]) == o["steps"] and bool(f.ended[i]) and not bool(f.crashed[i])
        assert float(f.evasion_distance_m[i]) == pytest.approx(o["evasion_distance_m"], abs=1e-9)
        assert float(f.residual_velocity_mps[i]) == pytest.approx(o["residual_velocity_mps"], abs=1e-9)
    assert float(f.evasion_distance_m[0]) < 1.0  # the no-manoeuvre engagement is a hit


def _check_limits(scenario, schedule: Schedule):
    """Every per-step target is within the rate limit of the one before (the first of the initial
    commands) and inside the ranges, so the plain simulator reaches it within its step."""
    cfg = scenario.config
    a = np.asarray((cfg.initial.efv_alpha_deg,) + schedule.alpha_deg)
    h = np.asarray((cfg.initial.efv_heel_deg,) + schedule.heel_deg)
    rate = cfg.efv.rate_limit_deg_per_step
    assert np.abs(np.diff(a)).max() <= rate * (1 + 1e-9) and np.abs(np.diff(h)).max() <= rate * (1 + 1e-9)
    assert np.abs(a).max() <= cfg.efv.alpha_limit_deg and np.abs(h).max() <= cfg.efv.heel_limit_deg
    dt = cfg.simulation.dt_s
    assert [round(t / dt) for t in schedule.t_s] == list(range(len(schedule.t_s)))


def test_a_rate_history_replays_exactly_as_a_schedule(scenario):
    """Fractional rates and a command held at the 16 deg limit (alpha at +1 for 10 s): the written
    schedule, flown by the plain simulator, gives the scan's outcome and stays within the limits."""
    p, s0, cfg = scenario.params, scenario.initial_state, scenario.config
    n = REDUCED.horizon_steps
    t = np.arange(n)
    rates = np.stack([np.where(t < 1000, 1.0, -0.37), 0.6 * np.sin(t / 150.0)], axis=1)
    f = jax.device_get(opt.fly_rates_batch(p, s0, jnp.asarray(rates)[None], segment_steps=REDUCED.segment_steps))
    steps = int(f.steps[0])
    cmds = np.asarray(jax.jit(opt.command_history)(p, s0, jnp.asarray(rates[:steps])))
    assert np.degrees(cmds[:, 0]).max() == pytest.approx(cfg.efv.alpha_limit_deg)  # the range clip was active
    schedule = from_commands(cmds, cfg.simulation.dt_s, cfg.efv.alpha_limit_deg, cfg.efv.heel_limit_deg)
    _check_limits(scenario, schedule)
    traj = sim.fly(scenario, schedule)
    assert traj.outcome["steps"] == steps
    assert traj.outcome["evasion_distance_m"] == pytest.approx(float(f.evasion_distance_m[0]), abs=1e-9)
    assert traj.outcome["residual_velocity_mps"] == pytest.approx(float(f.residual_velocity_mps[0]), abs=1e-9)
    # The simulator's commands are the schedule's targets, step by step.
    flown = np.degrees(np.asarray(traj.states.efv_cmd))[1:]
    np.testing.assert_allclose(flown[:, 0], schedule.alpha_deg[: len(flown)], rtol=0, atol=1e-9)


def test_optimum_replays_in_the_plain_simulator_and_respects_the_limits(tmp_path, scenario, optima):
    for seed, o in optima.items():
        assert o.outcome["escaped"] and not o.outcome["crashed"]
        assert o.outcome["evasion_distance_m"] > scenario.config.simulation.capture_radius_m
        _check_limits(scenario, o.schedule)
        path = tmp_path / f"optimum{seed}.json"
        path.write_text(json.dumps(o.schedule.to_dict()))
        again = sim.fly(scenario, Schedule.from_json(path)).outcome
        assert again == o.outcome
        # The optimiser's own record of the best start is the simulator's flight.
        assert o.result.flight["residual_velocity_mps"] == pytest.approx(o.outcome["residual_velocity_mps"], abs=1e-6)


def test_cli_simulate_replays_the_optimum(tmp_path, capsys, optima):
    o = optima[SEEDS[0]]
    path = tmp_path / "optimum.json"
    path.write_text(json.dumps(o.schedule.to_dict()))
    assert main(["simulate", "--schedule", str(path), "--json"]) == 0
    assert json.loads(capsys.readouterr().out) == o.outcome


def test_optimum_is_at_least_every_manoeuvre(optima, classical):
    names = [b.name for b in classical]
    assert names == ["no_manoeuvre", "latest_pull_up", "best_ramp", "break_turn", "vertical_weave"]
    by = {b.name: b.outcome for b in classical}
    assert not by["no_manoeuvre"]["escaped"] and by["no_manoeuvre"]["evasion_distance_m"] < 1.0
    assert by["latest_pull_up"]["escaped"] and by["best_ramp"]["escaped"]
    # The ramp family contains the full pull-up at every start time.
    assert by["best_ramp"]["residual_velocity_mps"] >= by["latest_pull_up"]["residual_velocity_mps"]
    for o in optima.values():
        assert optimum.bound_violations(o.outcome, by) == []
        for b in classical:
            if b.outcome["escaped"]:
                assert o.outcome["residual_velocity_mps"] >= b.outcome["residual_velocity_mps"]


def test_latest_pull_up_is_the_latest(scenario, classical):
    """One step later than the reported start, the full pull-up no longer escapes."""
    b = {x.name: x for x in classical}["latest_pull_up"]
    t0 = b.schedule.t_s[0]
    later = Schedule((round(t0 + scenario.config.simulation.dt_s, 9),), b.schedule.alpha_deg, b.schedule.heel_deg)
    assert b.outcome["escaped"] and not sim.fly(scenario, later).outcome["escaped"]


def test_gap_table_and_the_bound(tmp_path, optima, classical):
    o = optima[SEEDS[0]].outcome
    agents = {"slow": dict(o, residual_velocity_mps=o["residual_velocity_mps"] - 6.5),
              "captured": dict(o, escaped=False, evasion_distance_m=3.0)}
    md = optimum.write_gap_table(tmp_path, o, agents).read_text()
    assert "| slow |" in md and "6.5" in md
    gap_mps, gap_pct = optimum.gap(o["residual_velocity_mps"], o["residual_velocity_mps"] - 6.5)
    assert gap_mps == pytest.approx(6.5) and gap_pct == pytest.approx(650.0 / o["residual_velocity_mps"])
    with pytest.raises(optimum.OptimumError, match="beat the optimum"):
        optimum.write_gap_table(tmp_path, o, {"too good": dict(o, residual_velocity_mps=o["residual_velocity_mps"] + 1)})
    md = optimum.write_manoeuvre_table(tmp_path, classical, o).read_text()
    assert all(f"| {b.name} |" in md for b in classical) and "| optimum |" in md


def test_cli_optimize(tmp_path, capsys, optima):
    """`evade optimize --json --schedule-out`: the keys of `evade simulate --json`, for the schedule
    it writes (the reduced run's shapes, so the compiled gradient is reused)."""
    out = tmp_path / "opt.json"
    args = ["optimize", "--starts", str(REDUCED.starts), "--iterations", "3,0,0,0", "--polish-rounds", "0",
            "--json", "--schedule-out", str(out)]
    assert main(args) == 0
    got = json.loads(capsys.readouterr().out)
    assert main(["simulate", "--schedule", str(out), "--json"]) == 0
    assert json.loads(capsys.readouterr().out) == got
    assert set(got) == set(sim.Outcome._fields) and got["escaped"]
    assert main(["optimize", "--starts", "0"]) == 2
    assert main(["optimize", "--iterations", "1,2"]) == 2


def test_a_warm_start_is_never_lost_and_makes_seeds_agree(scenario):
    """A flight's commands as a warm start (here the best optimum found, docs/results/optimum): its
    per-step rates replay it exactly through the optimiser's own flight, and the answer is at least
    as good, whatever the seed of the other starts."""
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "docs" / "results" / "optimum" / "optimum_schedule.json"
    cfg = scenario.config
    flight = sim.fly(scenario, Schedule.from_json(path, cfg.efv.alpha_limit_deg, cfg.efv.heel_limit_deg))
    v0 = flight.outcome["residual_velocity_mps"]
    assert flight.outcome["escaped"] and v0 > 69.0
    rates = optimum.warm_start_rates(scenario, flight, REDUCED.horizon_steps)
    replay = opt.fly_rates(scenario.params, scenario.initial_state, rates, REDUCED.segment_steps)
    assert abs(float(replay.residual_velocity_mps) - v0) < 1e-9
    assert abs(float(replay.evasion_distance_m) - flight.outcome["evasion_distance_m"]) < 1e-9
    short = dataclasses.replace(REDUCED, iterations=(2, 2), polish_rounds=1)
    found = [optimum.find_optimum(scenario, dataclasses.replace(short, seed=s), warm_starts=[flight]).outcome
             for s in (0, 1)]
    for o in found:
        assert o["escaped"] and o["residual_velocity_mps"] >= v0 - 1e-9
    assert abs(found[0]["residual_velocity_mps"] - found[1]["residual_velocity_mps"]) <= 0.05
    with pytest.raises(opt.OptimizeError, match="warm start"):
        opt.rates_from_commands(scenario.params, scenario.initial_state, np.zeros((5, 3)), 1800)
