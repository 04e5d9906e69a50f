"""The objective, once (evade.engagement.outcome): the capture radius of the scenario decides every
verdict. A scenario with `capture_radius_m = 50` turns two flights that escape the scenario page's
30 m (the 30.00 m optimum schedule, the shipped 30.33 m PPO agent) into captures everywhere: in
`simulate`, `evaluate`, the reward R_f, the ES's fitness and acceptance, the sweep's tables and the
optimiser's constraint; the no-manoeuvre engagement (0.595 m) and the full pull-up (70.69 m) keep
their verdicts."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import flax.serialization
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from evade.cli import main
from evade.engagement import optimize
from evade.engagement import outcome as objective
from evade.engagement.config import ScenarioConfig
from evade.engagement.optimize import OptimizeConfig
from evade.engagement.scenario import build_scenario
from evade.engagement.schedule import Schedule
from evade.engagement.simulate import Outcome, fly
from evade.environment.env import EscapeEnv, final_reward
from evade.experiments import sweep
from evade.experiments.optimum import warm_start_rates
from evade.learners import checkpoint as ckpt
from evade.learners import es
from evade.learners.flight import fly_agent
from evade.learners.registry import load_agent

ROOT = Path(__file__).resolve().parents[1]
OPTIMUM = ROOT / "docs" / "results" / "optimum" / "optimum_schedule.json"
AGENT = ROOT / "docs" / "results" / "agents" / "ppo_sweep_best"
PULL_UP = {"t_s": [0.0], "alpha_deg": [16.0], "heel_deg": [-0.3755]}


@pytest.fixture(scope="module")
def scenarios():
    return {r: build_scenario(ScenarioConfig().replace(simulation={"capture_radius_m": r})) for r in (30.0, 50.0)}


@pytest.fixture(scope="module")
def optimum_flights(scenarios):
    out = {}
    for r, sc in scenarios.items():
        e = sc.config.efv
        out[r] = fly(sc, Schedule.from_json(OPTIMUM, e.alpha_limit_deg, e.heel_limit_deg))
    return out


def test_the_verdict_and_the_ranking():
    assert bool(objective.escaped(30.000001, False, 30.0)) and not bool(objective.escaped(30.0, False, 30.0))
    assert not bool(objective.escaped(45.0, True, 30.0)) and not bool(objective.escaped(45.0, False, 50.0))
    o = lambda d, v, e, c=False: {"evasion_distance_m": d, "residual_velocity_mps": v, "escaped": e,  # noqa: E731
                                  "crashed": c}
    assert objective.rank(o(31, 40, True)) > objective.rank(o(29, 90, False))  # an escape beats any capture
    assert objective.rank(o(31, 60, True)) > objective.rank(o(80, 50, True))  # then the residual velocity
    assert objective.rank(o(20, 50, False)) > objective.rank(o(10, 90, False))  # captures: the distance
    assert objective.rank(o(0.5, 100, False)) > objective.rank(o(350, 130, False, True))  # a crash is last
    pool = [o(20, 50, False), o(31, 60, True), o(33, 61, True), o(80, 40, True)]
    assert objective.best(pool) is pool[2]  # the fastest escape, not the widest margin
    ties = [o(31, 60, True), o(31, 60, True)]
    assert objective.best(ties) is ties[0]  # the first of equals (the training loop keeps the earliest)
    assert objective.best([]) is None


def test_simulate_follows_the_capture_radius(scenarios, optimum_flights, tmp_path, capsys):
    d30, d50 = (optimum_flights[r].outcome for r in (30.0, 50.0))
    assert d30["evasion_distance_m"] == d50["evasion_distance_m"]  # the same flight
    assert 30.0 < d30["evasion_distance_m"] < 30.01
    assert d30["escaped"] and not d50["escaped"]
    for r, sc in scenarios.items():  # the manoeuvres far from both radii keep their verdicts
        e = sc.config.efv
        assert not fly(sc).outcome["escaped"]
        assert fly(sc, Schedule.from_dict(PULL_UP, e.alpha_limit_deg, e.heel_limit_deg)).outcome["escaped"]
    toml = tmp_path / "r50.toml"
    toml.write_text("[simulation]\ncapture_radius_m = 50.0\n")
    assert main(["simulate", "--scenario", str(toml), "--schedule", str(OPTIMUM), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["escaped"] is False


def test_the_reward_follows_the_capture_radius(scenarios, optimum_flights):
    """R_f = K_v v + K_d R_c (eqs. 10-11): 10 v + 30 for the 30.00 m escape at R_c = 30; at R_c = 50 a
    capture, K_d R_c = d."""
    for r, sc in scenarios.items():
        params = EscapeEnv().default_params(sc)
        o = Outcome(**{k: jnp.asarray(v) for k, v in optimum_flights[r].outcome.items()})
        rf = float(final_reward(params.reward, o, params.engagement.capture_radius_m))
        d, v = float(o.evasion_distance_m), float(o.residual_velocity_mps)
        assert rf == pytest.approx(10.0 * v + 30.0 if r == 30.0 else d, rel=1e-12)


def test_evaluate_and_the_es_follow_the_capture_radius(scenarios, tmp_path, capsys):
    """The shipped agent (30.33 m at 68.27 m/s) escapes R_c = 30 and not 50: in `evade evaluate`, in the
    ES's candidate flight, its fitness and its acceptance rule."""
    for r, sc in scenarios.items():
        agent = load_agent(AGENT, sc)
        o = fly_agent(agent).outcome
        assert o["evasion_distance_m"] == pytest.approx(30.3274, abs=1e-4)
        assert o["escaped"] is (r == 30.0)
        flight = es.CandidateFlight(agent.learner, sc.config.max_steps, chunk=1, devices=1)
        data = es.flight_data(agent)
        cand = es.fly_candidates(flight, data, jax.tree_util.tree_map(lambda x: x[None], agent.params["actor"]))
        assert bool(cand.escaped[0]) is (r == 30.0)
        fit = float(es.fitness_r_f(cand, data.env_params.engagement.capture_radius_m)[0])
        assert fit == pytest.approx(10.0 * o["residual_velocity_mps"] + 30.0 if r == 30.0 else o["evasion_distance_m"],
                                    rel=1e-6)
        start = es.init_search(agent.params["actor"], jax.tree_util.tree_map(lambda x: x[0], cand))
        _, record = es.archive(start._replace(best_outcome=start.best_outcome._replace(escaped=jnp.asarray(False))),
                               cand, jax.tree_util.tree_map(lambda x: x[None], agent.params["actor"]))
        assert bool(record.success[0]) is (r == 30.0)
    toml = tmp_path / "r50.toml"
    toml.write_text("[simulation]\ncapture_radius_m = 50.0\n")
    assert main(["evaluate", "--agent", str(AGENT), "--scenario", str(toml), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["escaped"] is False


def _member_with_radius(src: Path, dst: Path, radius: float) -> None:
    """A copy of a run whose checkpoint records a scenario with another capture radius."""
    shutil.copytree(src, dst)
    path = dst / ckpt.FILENAME
    raw = flax.serialization.msgpack_restore(path.read_bytes())
    meta = json.loads(raw["meta"])
    meta["run"]["scenario"]["simulation"]["capture_radius_m"] = radius
    raw["meta"] = json.dumps(meta)
    path.write_bytes(flax.serialization.msgpack_serialize(raw))
    (dst / "evaluations.csv").unlink(missing_ok=True)


def test_the_sweep_tables_follow_the_capture_radius(tmp_path):
    (config,) = [c for c in sweep.paper_grid() if c.index == 13]
    escaped = {}
    for r in (30.0, 50.0):
        out = tmp_path / f"r{r:g}"
        _member_with_radius(AGENT, out / "runs" / sweep.member_name(13, 0), r)
        scenario = ScenarioConfig().replace(simulation={"capture_radius_m": r}).to_dict()
        (out / "sweep.json").write_text(json.dumps({"scenario": scenario}))
        summary = sweep.summarize(out, [config], 1, 4096, {"64x64": {"wall_s": 1.0, "peak_rss_mib": 1.0}},
                                  log=lambda _: None)
        members = (out / "members.csv").read_text().splitlines()
        escaped[r] = (summary["members_escaping"], members[1].split(",")[members[0].split(",").index("escaped")])
        table = (out / "table5.csv").read_text().splitlines()[1]
        assert (",1/1," in table) is (r == 30.0) and (",0/1," in table) is (r == 50.0)
    assert escaped == {30.0: (1, "True"), 50.0: (0, "False")}


def test_the_optimisers_constraint_follows_the_capture_radius(scenarios, optimum_flights):
    config = OptimizeConfig()
    for r, sc in scenarios.items():
        problem = optimize.problem_of(sc.params, config)
        assert float(problem.capture_radius_m) == r
        assert float(problem.target_distance_m) == pytest.approx(r + config.margin_m)
        rates = warm_start_rates(sc, optimum_flights[r], config.horizon_steps)
        f = optimize.fly_rates_batch(sc.params, sc.initial_state, jnp.asarray(rates[None]), config.segment_steps)
        assert float(f.evasion_distance_m[0]) == pytest.approx(optimum_flights[r].outcome["evasion_distance_m"], abs=1e-9)
        assert bool(optimize.feasible(problem, f)[0]) is (r == 30.0)
        g_d = float(optimize.constraints(problem, jax.tree_util.tree_map(lambda x: x[0], f))[0])
        assert g_d == pytest.approx(r + config.margin_m - float(f.evasion_distance_m[0]), abs=1e-12)
        assert (g_d > 19.0) is (r == 50.0)  # 50 m wants ~20 m more than the 30.00 m flight has


def test_robustness_follows_the_capture_radius(scenarios, tmp_path, capsys):
    """Over the zero-width domain every engagement is the nominal one: the 30.33 m agent escapes all of
    them at R_c = 30 and none at 50; `evade robustness --scenario` judges by the file's radius."""
    from evade.environment.randomize import Domain
    from evade.experiments import robustness as rb

    for r, sc in scenarios.items():  # 16 engagements, as the command below: one compiled block for both
        result = rb.robustness(load_agent(AGENT, sc), None, 16, seed=1, domain=Domain.nominal(sc))
        assert result["summary"]["escapes"] == (16 if r == 30.0 else 0)
    import csv

    for r in (30.0, 50.0):
        toml = tmp_path / f"r{r:g}.toml"
        toml.write_text(f"[simulation]\ncapture_radius_m = {r}\n")
        assert main(["robustness", "--agent", str(AGENT), "--scenario", str(toml), "--samples", "16",
                     "--out", str(tmp_path / f"rob{r:g}"), "--json"]) == 0
        json.loads(capsys.readouterr().out)
        with open(tmp_path / f"rob{r:g}" / "robustness.csv", newline="") as f:
            rows = list(csv.DictReader(f))
        assert len(rows) == 16
        for row in rows:  # every engagement's verdict is the file's radius's
            expect = float(row["evasion_distance_m"]) > r and row["crashed"] != "True"
            assert (row["escaped"] == "True") is expect, row


def test_refine_follows_the_capture_radius(tmp_path, capsys):
    """`evade refine --scenario`: the start (30.33 m) is not a success at R_c = 50, so no candidate of
    a tiny search near it is, and the refined agent records the scenario it was judged in."""
    toml = tmp_path / "r50.toml"
    toml.write_text("[simulation]\ncapture_radius_m = 50.0\n")
    out = tmp_path / "es"
    assert main(["refine", "--agent", str(AGENT), "--scenario", str(toml), "--generations", "1", "--candidates", "2",
                 "--sigma", "0.001", "--out", str(out), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["start"]["escaped"] is False and summary["successes"] == 0
    assert summary["start"]["evasion_distance_m"] == pytest.approx(30.3274, abs=1e-4)
    meta, _ = ckpt.read_meta(out / ckpt.FILENAME)
    assert meta["run"]["scenario"]["simulation"]["capture_radius_m"] == 50.0
    assert fly_agent(load_agent(out)).outcome["escaped"] is False
