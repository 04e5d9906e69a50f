"""ES-enhanced PPO (paper Sec. III-C, Tables 6-7): the acceptance rules on hand-made outcomes, the
batched flight against `evade evaluate`'s, the never-worse guarantee when every candidate fails,
reproducible records and resume, the refined checkpoint, an evosax strategy, a miniature Table 6,
and the command line's errors.

The start is a hand-made agent: a (16, 16) PPO actor whose output layer is a constant action
(alpha rate 0.54 of its limit, heel rate 0). It escapes at 33.7 m with 64.4 m/s, so perturbations of
sigma = 0.01 find faster escapes closer to 30 m, and no candidate of sigma = 1 beats it.
"""

import json

import jax
import jax.numpy as jnp
import matplotlib.image as mpimg
import numpy as np
import pytest

import evade  # noqa: F401
from evade.cli import main
from evade.engagement.scenario import build_scenario
from evade.engagement.simulate import Outcome
from evade.environment.env import EscapeEnv
from evade.experiments import refine as rf
from evade.experiments.paper import paper_tables
from evade.learners.flight import fly_agent
from evade.learners.registry import load_agent
from evade.experiments.training import run_meta
from evade.learners import checkpoint as ckpt
from evade.learners import es
from evade.learners.common import LearningRateSchedule
from evade.learners.ppo import PPO, PPOConfig

CONFIG = PPOConfig(arch=(16, 16), total_steps=4 * 8 * 16, num_envs=8, rollout_steps=16, minibatches=2, epochs=2)
CONSTANT_ACTION = (0.54, 0.0)
CHUNK = 2  # every search below has S = 4: two chunks of two, one per device on a 2-core machine


@pytest.fixture(scope="module")
def start(tmp_path_factory):
    """A run directory holding the hand-made agent, in `evade train ppo`'s checkpoint format."""
    scenario = build_scenario()
    env = EscapeEnv()
    learner = PPO(CONFIG, env)
    schedule = LearningRateSchedule(jnp.float32(1e-3), jnp.float32(2.0))
    ts = learner.init(jax.random.PRNGKey(0), env.default_params(scenario), schedule)
    out_layer = ts.params["actor"]["params"]["MLP_0"]["Dense_2"]
    out_layer["kernel"] = jnp.zeros_like(out_layer["kernel"])
    out_layer["bias"] = jnp.asarray(CONSTANT_ACTION, jnp.float32)
    d = tmp_path_factory.mktemp("start")
    meta = run_meta(CONFIG, schedule, 0, scenario, env)
    ckpt.save(d / ckpt.FILENAME, ts, {"run": meta, "update": 0, "env_steps": 0})
    (d / "run.json").write_text(json.dumps(meta))
    agent = load_agent(d)
    return d, agent, fly_agent(agent).outcome


def _request(d, **kw):
    return rf.RefineRequest(agent=str(ckpt.resolve(d)), **({"generations": 3, "candidates": 4, "sigma": 0.01} | kw))


def _same(a: dict, b: dict) -> bool:
    """Two outcomes equal to float64 rounding (the same engagement, compiled in two programs)."""
    return a.keys() == b.keys() and all(a[k] == pytest.approx(b[k], rel=1e-12, abs=1e-12) for k in a)


def _elitist_by_hand(rows):
    """The paper's elitist search (Sec. III-C, sequential acceptance) replayed over the rows of an
    attempts.csv, the start first: a candidate succeeds when it escapes (evasion distance above R_c =
    30 m, no crash: the scenario page) and is accepted when it also beats the best residual velocity so
    far; the best is the last accepted. Checks the record's own success and acceptance flags against
    that and returns the best row and the number of accepted candidates."""
    best = rows[0]
    best_v = best[4] if best[3] > 30.0 and not best[6] else -np.inf
    accepted = 0
    for r in rows[1:]:
        ok = r[3] > 30.0 and not r[6]
        take = ok and r[4] > best_v
        assert (r[8], r[9]) == (ok, take), r
        if take:
            best, best_v, accepted = r, r[4], accepted + 1
    return best, accepted


def _refine(out, d, devices=None, **kw):
    return rf.refine(out, _request(d, **kw), chunk=CHUNK, devices=devices, log=lambda _: None, progress=False,
                     figures=False)


# --------------------------------------------------------------------------------------------------
# Pure pieces.


def test_acceptance_rules_on_a_hand_made_generation():
    ok = jnp.array([True, False, True, True, True, True])
    v = jnp.array([9.0, 50.0, 11.0, 10.5, 12.0, 12.0])
    # sequential: 11 beats the parent's 10, 10.5 does not beat 11, the first 12 beats 11, the second
    # 12 does not beat it; the failed 50 never counts.
    seq = es.accept(10.0, ok, v, "sequential")
    np.testing.assert_array_equal(seq, [False, False, True, False, True, False])
    gen = es.accept(10.0, ok, v, "generation")
    np.testing.assert_array_equal(gen, [False, False, False, False, True, False])
    # Nothing beats 13; a parent that does not escape (-inf) is beaten by every success.
    assert not es.accept(13.0, ok, v, "sequential").any() and not es.accept(13.0, ok, v, "generation").any()
    np.testing.assert_array_equal(es.accept(-jnp.inf, ok, v, "sequential"), [True, False, True, False, True, False])
    with pytest.raises(ValueError, match="acceptance rule"):
        es.accept(0.0, ok, v, "best")


def test_archive_keeps_the_last_accepted_and_numbers_attempts_as_table_7():
    def outcome(d, v, escaped, crashed=False, truncated=False):
        z = jnp.zeros_like(jnp.asarray(d, jnp.float64))
        return Outcome(jnp.asarray(d, jnp.float64), z, jnp.asarray(v, jnp.float64), z, z, z.astype(jnp.int64),
                       jnp.asarray(escaped), jnp.asarray(crashed) | z.astype(bool), jnp.asarray(truncated) | z.astype(bool), z)

    state = es.init_search({"w": jnp.zeros(3)}, outcome(31.0, 60.0, True))
    state = state._replace(generation=jnp.asarray(2, jnp.int32))
    cands = {"w": jnp.arange(12.0).reshape(4, 3)}
    out = outcome([35.0, 31.0, 29.0, 30.5], [61.0, 62.0, 70.0, 61.5], [True, True, False, True],
                  truncated=[False, False, False, False])
    new, rec = es.archive(state, out, cands, "sequential")
    np.testing.assert_array_equal(rec.accepted, [True, True, False, False])
    np.testing.assert_array_equal(new.best["w"], [3.0, 4.0, 5.0])
    assert int(new.best_attempt) == 1 + 2 * 4 + 1 and int(new.successes) == 2 and int(new.generation) == 3
    assert float(new.best_outcome.residual_velocity_mps) == 62.0
    # Success is the simulator's verdict (evade.engagement.outcome), truncation included: a truncated
    # engagement over R_c is an escape by the scenario page's rule, one that did not escape is not.
    out_t = outcome([35.0, 40.0], [99.0, 98.0], [True, False], truncated=[True, True])
    kept, rec = es.archive(state, out_t, {"w": jnp.stack([jnp.ones(3), 2 * jnp.ones(3)])}, "generation")
    np.testing.assert_array_equal(rec.success, [True, False])
    assert int(kept.successes) == 1
    np.testing.assert_array_equal(kept.best["w"], jnp.ones(3))


def test_sigma_reading_fitness_and_flops():
    assert es.std_from_sigma(0.01) == 0.01
    assert es.std_from_sigma(0.01, sigma_is_variance=True) == pytest.approx(0.1)
    with pytest.raises(ValueError, match="positive"):
        es.std_from_sigma(0.0)
    z = jnp.zeros(3)
    o = Outcome(jnp.array([31.0, 15.0, 40.0]), z, jnp.array([60.0, 70.0, 80.0]), z, z, z,
                jnp.array([True, False, False]), jnp.array([False, False, True]), jnp.zeros(3, bool), z)
    # eq. 10-11: 10 v + 30 for an escape, 30 d/30 for a capture, 0 for a crash
    np.testing.assert_allclose(es.fitness_r_f(o, 30.0), [630.0, 15.0, 0.0])
    # with R_c = 50 m: the 31 m "escape" flag is the caller's; K_d R_c = min(d, 50)
    np.testing.assert_allclose(es.fitness_r_f(o, 50.0), [631.0, 15.0, 0.0])
    assert es.policy_flops((256, 256, 256)) == 2 * 133_632  # the paper's weight count (Sec. III-B)
    assert sum(s["generations"] * s["candidates"] for s in rf.paper_setups()) == 225_000
    assert [s["sigma"] for s in rf.paper_setups()] == [0.01] * 4 + [0.1] * 4 + [1.0] * 4


# --------------------------------------------------------------------------------------------------
# The batched flight and the search.


def test_the_start_flies_the_constant_action(start):
    """The hand-made agent is what the module docstring says: its flight's commands are alpha moving
    0.54 (float32, the network's output) of the 0.01 deg/step rate limit per step from Table 4's 7.3443
    deg (capped at 16 deg), heel held at -0.3755 deg; the plain simulator, flying those commands built
    here as a schedule, gives the start's outcome; and it escapes (above R_c = 30 m, no crash), the
    premise of the searches below. (The float64 reference, tests/reference, flies the same schedule
    to 33.7348 m / 64.3750 m/s: too slow, ~9 s, to run here.)"""
    from evade.engagement import schedule as sch
    from evade.engagement import simulate as sim

    _, agent, start_outcome = start
    traj = fly_agent(agent)
    flown = sch.trajectory_commands(traj)
    i = np.arange(1, len(flown) + 1)  # the command in force over step i - 1 has moved i times
    rate = float(np.float32(CONSTANT_ACTION[0])) * np.radians(0.01)  # rad per step
    alpha = np.minimum(np.radians(7.3443) + i * rate, np.radians(16.0))
    hand = np.stack([alpha, np.full(len(i), np.radians(-0.3755))], axis=1)
    np.testing.assert_allclose(flown, hand, rtol=0, atol=1e-12)
    assert hand[-1, 0] < np.radians(16.0)  # the flight ends before alpha reaches its limit
    schedule = sch.from_commands(hand, 0.01, 16.0, 90.0)
    replayed = sim.outcome_dict(sim.run(agent.scenario.params, agent.scenario.initial_state, schedule.to_jax(0.01)))
    assert (replayed["steps"], replayed["escaped"], replayed["crashed"]) == (start_outcome["steps"], True, False)
    for k in ("evasion_distance_m", "residual_velocity_mps", "cpa_distance_m"):
        assert replayed[k] == pytest.approx(start_outcome[k], rel=0, abs=1e-9), k
    assert start_outcome["evasion_distance_m"] > 30.0 and start_outcome == traj.outcome


def test_batched_flight_equals_evaluate_one_by_one(start):
    _, agent, start_outcome = start
    flight = es.CandidateFlight(agent.learner, agent.scenario.config.max_steps, chunk=CHUNK, devices=len(jax.devices()))
    out, cands = es.fly_perturbed(flight, es.flight_data(agent), agent.params["actor"], jax.random.PRNGKey(7), 0.01, 4)
    assert out.evasion_distance_m.shape == (4,)
    for i in range(4):
        actor = jax.tree_util.tree_map(lambda x, i=i: x[i], cands)
        one = fly_agent(rf.with_actor(agent, actor)).outcome
        for k in ("evasion_distance_m", "residual_velocity_mps", "cpa_distance_m", "time_s"):
            assert float(getattr(out, k)[i]) == pytest.approx(one[k], rel=1e-12, abs=1e-12), k
        assert int(out.steps[i]) == one["steps"] and bool(out.escaped[i]) == one["escaped"]
    # the candidates differ from each other and from the start (the comparison is not vacuous)
    assert len({round(float(v), 6) for v in out.residual_velocity_mps}) == 4


def test_never_worse_when_every_candidate_fails(tmp_path, start):
    d, agent, start_outcome = start
    s = _refine(tmp_path / "r", d, generations=2, sigma=1.0)
    rows = rf.read_attempts(tmp_path / "r" / "attempts.csv")
    # Every candidate fails: it is captured or crashes, or escapes slower than the start (sigma = 1
    # saturates the actions; full alpha rate escapes at ~46 m/s), as in Table 6's rows 9-12.
    assert len(rows) == 1 + 2 * 4 and not any(r[9] for r in rows[1:])
    assert all(not r[8] or r[4] < start_outcome["residual_velocity_mps"] for r in rows[1:])
    assert s["successes"] == 0 and not s["better_than_initial"] and s["best_attempt"] == 0
    assert s["best"]["residual_velocity_mps"] == start_outcome["residual_velocity_mps"]
    refined = load_agent(tmp_path / "r")
    for a, b in zip(jax.tree_util.tree_leaves(refined.params["actor"]), jax.tree_util.tree_leaves(agent.params["actor"])):
        np.testing.assert_array_equal(a, b)
    assert _same(fly_agent(refined).outcome, start_outcome)
    assert rf.record_rows(rows) == [{"attempt": 0, "generation": -1, "candidate": -1,
                                     "evasion_distance_m": start_outcome["evasion_distance_m"],
                                     "residual_velocity_mps": start_outcome["residual_velocity_mps"]}]


def test_same_seed_same_record_resume_and_the_refined_checkpoint(tmp_path, start, capsys):
    d, _, start_outcome = start
    a = _refine(tmp_path / "a", d)
    rf.refine(tmp_path / "b", _request(d), chunk=CHUNK, log=lambda _: None, progress=False, figures=False,
              stop_after_generations=1)
    b = rf.refine(tmp_path / "b", _request(d), chunk=CHUNK, log=lambda _: None, progress=False, figures=False)
    text = (tmp_path / "a" / "attempts.csv").read_text()
    assert text == (tmp_path / "b" / "attempts.csv").read_text()
    assert a["best"] == b["best"] and a["best_attempt"] == b["best_attempt"]
    # not vacuous: the search improved, and another seed searches elsewhere; each keeps exactly the
    # improvements the elitist rule keeps, replayed here over its record
    assert a["successes"] >= 1 and a["best"]["residual_velocity_mps"] > start_outcome["residual_velocity_mps"]
    assert a["best"]["evasion_distance_m"] > 30.0
    c = _refine(tmp_path / "c", d, seed=1)
    assert (tmp_path / "c" / "attempts.csv").read_text() != text
    for name, summary in (("a", a), ("c", c)):
        best, accepted = _elitist_by_hand(rf.read_attempts(tmp_path / name / "attempts.csv"))
        assert (summary["best_attempt"], summary["successes"]) == (best[0], accepted), name
        assert (summary["best"]["evasion_distance_m"], summary["best"]["residual_velocity_mps"]) == (best[3], best[4])
    # the refined agent is a checkpoint every tool loads: `evade evaluate` flies what the search recorded
    assert main(["evaluate", "--agent", str(tmp_path / "a"), "--json"]) == 0
    assert _same(json.loads(capsys.readouterr().out), a["best"])
    meta, _ = ckpt.read_meta(tmp_path / "a" / ckpt.FILENAME)
    assert meta["run"]["algo"] == "ppo" and meta["refined"]["best_attempt"] == a["best_attempt"]
    # the generation rule picks the same parents; its record is the last success of each generation
    g = _refine(tmp_path / "g", d, acceptance="generation")
    assert g["best"] == a["best"]
    seq = [r for r in rf.read_attempts(tmp_path / "a" / "attempts.csv")[1:] if r[9]]
    last = {r[1]: r for r in seq}
    assert [r for r in rf.read_attempts(tmp_path / "g" / "attempts.csv")[1:] if r[9]] == sorted(last.values())
    # a rerun with other settings into the same folder is refused
    with pytest.raises(rf.RefineError, match="different settings"):
        _refine(tmp_path / "a", d, sigma=0.1)


def test_an_evosax_strategy_keeps_the_guarantee(tmp_path, start):
    d, _, start_outcome = start
    s = _refine(tmp_path / "s", d, devices=1, strategy="sep_cma_es", generations=2)  # one compile, not two
    assert s["best"]["residual_velocity_mps"] >= start_outcome["residual_velocity_mps"]
    assert _same(fly_agent(load_agent(tmp_path / "s")).outcome, s["best"])
    rows = rf.read_attempts(tmp_path / "s" / "attempts.csv")
    accepted = [r for r in rows[1:] if r[9]]
    assert all(r[8] for r in accepted) and [r[4] for r in accepted] == sorted(r[4] for r in accepted)
    # the strategy's state resumes too: stopped after one generation and rerun, the same record
    req = _request(d, strategy="sep_cma_es", generations=2)
    rf.refine(tmp_path / "r", req, chunk=CHUNK, devices=1, log=lambda _: None, progress=False, figures=False,
              stop_after_generations=1)
    rf.refine(tmp_path / "r", req, chunk=CHUNK, devices=1, log=lambda _: None, progress=False, figures=False)
    assert (tmp_path / "r" / "attempts.csv").read_text() == (tmp_path / "s" / "attempts.csv").read_text()


def test_miniature_table_6(tmp_path, start, monkeypatch):
    d, _, start_outcome = start
    monkeypatch.setattr(rf, "paper_setups", lambda: [{"index": 1, "generations": 1, "candidates": 4, "sigma": 0.01},
                                                     {"index": 9, "generations": 1, "candidates": 2, "sigma": 1.0}])
    s = rf.refine_sweep_paper(tmp_path / "t6", str(ckpt.resolve(d)), chunk=CHUNK, log=lambda _: None, progress=False)
    t6 = tmp_path / "t6"
    lines = (t6 / "table6.csv").read_text().splitlines()
    header = lines[0].split(",")
    rows = [dict(zip(header, line.split(","))) for line in lines[1:]]
    assert [r["index"] for r in rows] == ["1", "9"]
    assert rows[1]["better_than_initial"] == "False" and rows[1]["paper_better_than_initial"] == "False"
    assert float(rows[1]["residual_velocity_mps"]) == start_outcome["residual_velocity_mps"]
    assert float(rows[0]["paper_residual_velocity_mps"]) == 67.5453
    # The paper's setup 9 did not improve, so it reports its start, Table 7's attempt 0 (the PPO agent).
    p0 = paper_tables()["table7_es_record_setup8"][0]
    assert (float(rows[1]["paper_evasion_distance_m"]), float(rows[1]["paper_residual_velocity_mps"])) == \
        (p0["evasion_distance_m"], p0["residual_velocity_mps"])
    # Each row is its setup's search: the elitist rule replayed over the setup's record.
    best_rows, records = {}, {}
    for r, name in zip(rows, ("01-G1-S4-sigma0.01", "09-G1-S2-sigma1")):
        attempts = records[r["index"]] = rf.read_attempts(t6 / "setups" / name / "attempts.csv")
        assert len(attempts) == 1 + int(r["evaluations"]) and int(r["evaluations"]) == int(r["candidates"])
        best, accepted = _elitist_by_hand(attempts)
        assert (int(r["best_attempt"]), int(r["successes"]), r["better_than_initial"]) == \
            (best[0], accepted, str(accepted > 0))
        assert (float(r["evasion_distance_m"]), float(r["residual_velocity_mps"])) == (best[3], best[4])
        best_rows[r["index"]] = best
    # best/ is the setup whose best escapes fastest; flown again, its outcome is that row's.
    top = max(best_rows, key=lambda i: best_rows[i][4])
    assert s["best_setup"] == int(top) and s["best"]["residual_velocity_mps"] == best_rows[top][4]
    refined = fly_agent(load_agent(t6 / "best")).outcome
    assert refined["residual_velocity_mps"] == pytest.approx(best_rows[top][4], rel=0, abs=1e-9)
    assert refined["evasion_distance_m"] == pytest.approx(best_rows[top][3], rel=0, abs=1e-9)
    # The Markdown tables hold the CSVs' rows; Table 7 is the best setup's accepted attempts beside the paper's.
    md = [ln for ln in (t6 / "table6.md").read_text().splitlines() if ln.startswith("| ")]
    assert [c.strip() for c in md[0].strip("|").split("|")] == header
    assert [ln.split("|")[1].strip() for ln in md[1:]] == ["1", "9"]
    t7 = [ln for ln in (t6 / "table7.md").read_text().splitlines() if ln.startswith("| ")][1:]
    record = [r for r in records[top] if r[9]]
    assert [ln.split("|")[1].strip() for ln in t7][: len(record)] == [str(r[0]) for r in record]
    assert [ln.split("|")[4].strip() for ln in t7][:2] == ["0", "1"]  # the paper's Table 7: attempts 0, 1, ...
    assert all(ln.split("|")[1].strip() == "" for ln in t7[len(record):])  # then only the paper's
    for name in ("fig10.png", "fig11.png"):  # decodable images with something drawn on them
        image = mpimg.imread(t6 / name)
        ink = np.mean(image[..., :3] < 0.9)
        assert image.ndim == 3 and image.shape[0] > 200 and image.shape[1] > 400 and ink > 0.01, (name, ink)


# --------------------------------------------------------------------------------------------------
# The command line.


@pytest.mark.parametrize("flags, message", [
    (["--sigma", "0"], "--sigma 0.0 must be a positive number"),
    (["--sigma", "-1"], "--sigma -1.0 must be a positive number"),
    (["--generations", "0"], "--generations 0 must be a positive integer"),
    (["--candidates", "-3"], "--candidates -3 must be a positive integer"),
    (["--strategy", "pgpe", "--candidates", "5"], "antithetic"),
    (["--strategy", "snes", "--acceptance", "generation"], "elitist search only"),
    (["--chunk", "0"], "--chunk/--devices"),
])
def test_cli_rejects_bad_flags(tmp_path, start, capsys, flags, message):
    d, _, _ = start
    assert main(["refine", "--agent", str(d), "--out", str(tmp_path / "o")] + flags) == 2
    assert message in capsys.readouterr().err


def test_cli_rejects_an_agent_that_is_not_a_checkpoint(tmp_path, capsys):
    assert main(["refine", "--agent", str(tmp_path), "--out", str(tmp_path / "o")]) == 2
    assert "no checkpoint at" in capsys.readouterr().err
    bad = tmp_path / "bad.msgpack"
    bad.write_bytes(b"not a checkpoint")
    assert main(["refine", "--agent", str(bad), "--out", str(tmp_path / "o")]) == 2
    assert "not a readable evade checkpoint" in capsys.readouterr().err
    assert main(["refine-sweep", "--grid", "table5", "--agent", str(bad), "--out", str(tmp_path / "o")]) == 2
