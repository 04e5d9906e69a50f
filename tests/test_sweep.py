"""The PPO sweep: the paper's grid, batched members equal to standalone runs, Table 5 with the paper's
numbers, the best-agent rule, and refusal of a different request. A sweep killed (kill -9) in its
worker resumes bit for bit: tests/test_reproduce.py kills it inside `evade reproduce` (the local
backend), tests/test_distributed.py kills the Ray node that runs `evade sweep ppo`'s group."""

import csv
import json
from dataclasses import replace
from pathlib import Path

import jax
import numpy as np
import pytest

import evade  # noqa: F401
from evade.cli import main
from evade.engagement.scenario import build_scenario
from evade.experiments.paper import paper_tables
from evade.experiments.sweep import Configuration, SweepError, member_name, paper_grid, sweep_ppo
from evade.experiments.training import train_ppo
from evade.learners import checkpoint as ckpt
from evade.learners.networks import PAPER_ARCHITECTURES
from evade.learners.ppo import PPOConfig

TINY = PPOConfig(arch=(64, 64), total_steps=4 * 8 * 16, num_envs=8, rollout_steps=16, minibatches=2, epochs=2)


@pytest.fixture(scope="module")
def scenario():
    return build_scenario()


def test_paper_grid_is_tables_1_2_and_5():
    grid = paper_grid()
    assert [c.index for c in grid] == list(range(1, 25))
    assert sorted({c.arch for c in grid}) == sorted(PAPER_ARCHITECTURES)
    for arch in PAPER_ARCHITECTURES:  # every architecture with the four schedules of Table 2
        assert sorted((c.lr0, c.k) for c in grid if c.arch == arch) == [(1e-4, 2.0), (1e-4, 3.0), (1e-3, 2.0), (1e-3, 3.0)]
    rows = paper_tables()["table5_ppo"]
    assert all(tuple(r["architecture"][1:-1]) == c.arch and r["lr0"] == c.lr0 and r["k"] == c.k for r, c in zip(rows, grid))


@pytest.fixture(scope="module")
def small_sweep(tmp_path_factory, scenario):
    out = tmp_path_factory.mktemp("sweep")
    grid = [Configuration(1, (64, 64), 1e-3, 2.0), Configuration(7, (64, 64), 1e-4, 2.0),
            Configuration(2, (128, 128), 1e-3, 2.0)]
    summary = sweep_ppo(out, scenario, TINY, grid, seeds=2, checkpoint_every=2, log=lambda m: None, progress=False)
    return out, grid, summary


def test_sweep_writes_every_output(small_sweep):
    out, grid, summary = small_sweep
    for name in ("sweep.json", "members.csv", "members.md", "table5.csv", "table5.md", "best.json",
                 "training_curves.png"):
        assert (out / name).is_file(), name
    for c in grid:
        for s in range(2):
            d = out / "runs" / member_name(c.index, s)
            assert {p.name for p in d.iterdir()} >= {"run.json", "checkpoint.msgpack", "episodes.csv"}
            meta, _ = ckpt.read_meta(d / ckpt.FILENAME)
            assert meta["run"]["lr0"] == pytest.approx(c.lr0) and meta["run"]["seed"] == s
            assert meta["run"]["config"]["arch"] == list(c.arch)
            assert meta["update"] == TINY.num_updates
    assert summary["members"] == 6 and summary["configurations"] == 3


def test_a_batched_member_is_the_standalone_run(small_sweep, scenario, tmp_path):
    """Configuration 7, seed 1, trained alone by `train_ppo`, has the member's parameters: the group
    vmaps over (lr0, k, seed), so only the order of floating-point operations may differ."""
    out, _, _ = small_sweep
    alone = train_ppo(tmp_path / "alone", scenario, TINY, 1e-4, 2.0, seed=1, checkpoint_every=2, progress=False)
    member = ckpt.restore(out / "runs" / member_name(7, 1) / ckpt.FILENAME, alone["state"])[0]
    a = jax.tree_util.tree_leaves(alone["state"].params)
    b = jax.tree_util.tree_leaves(member.params)
    for x, y in zip(a, b):
        np.testing.assert_allclose(np.asarray(y), np.asarray(x), rtol=1e-4, atol=1e-5)


def test_table5_puts_the_paper_beside_ours_and_best_is_the_rule(small_sweep):
    """Table 5 leads with the final policy (the paper's rule), the best evaluation during training
    beside it; `best/` is the best final policy (an escape first, then the residual velocity), the
    agent the ES stage refines, and `best_evaluation/` the best evaluated state."""
    out, grid, summary = small_sweep
    paper = {r["index"]: r for r in paper_tables()["table5_ppo"]}
    with open(out / "table5.csv") as f:
        rows = list(csv.DictReader(f))
    with open(out / "members.csv") as f:
        members = list(csv.DictReader(f))
    assert [int(r["index"]) for r in rows] == [c.index for c in grid]
    for r in rows:
        p = paper[int(r["index"])]
        assert float(r["paper_evasion_distance_m"]) == p["evasion_distance_m"]
        assert float(r["paper_residual_velocity_mps"]) == p["residual_velocity_mps"]
        assert r["paper_escaped"] == ("yes" if p["evasion_distance_m"] > 30 else "no")
        mine = [m for m in members if m["index"] == r["index"]]
        assert r["escaped"] == f"{sum(m['final_escaped'] == 'True' for m in mine)}/2"
        assert r["best_eval_escaped"] == f"{sum(m['escaped'] == 'True' for m in mine)}/2"
        final_d = [float(m["final_evasion_distance_m"]) for m in mine]
        assert float(r["evasion_distance_m"].split(" ± ")[0]) == pytest.approx(np.mean(final_d), abs=1e-4)
        final_cpa = [float(m["final_cpa_distance_m"]) for m in mine]
        assert float(r["cpa_distance_m"].split(" ± ")[0]) == pytest.approx(np.mean(final_cpa), abs=1e-4)
    for m in members:  # escaped means > 30 m and no crash; the CPA is never above the sampled distance
        for prefix in ("", "final_"):
            assert (m[prefix + "escaped"] == "True") == (float(m[prefix + "evasion_distance_m"]) > 30
                                                         and m[prefix + "crashed"] == "False")
            assert float(m[prefix + "cpa_distance_m"]) <= float(m[prefix + "evasion_distance_m"]) + 1e-9
    # Which branches run depends on what four updates learned (here, single CPU: 2 of 6 final policies
    # and 3 of 6 best evaluations escape); the rule itself, with escapes and without, is tested on
    # hand-made members by test_best_agents_are_the_papers_objective_over_members.
    final_escapes = [m for m in members if m["final_escaped"] == "True"]
    if final_escapes:
        top = max(final_escapes, key=lambda m: float(m["final_residual_velocity_mps"]))
        assert summary["best"]["index"] == int(top["index"]) and summary["best"]["seed"] == int(top["seed"])
        src = out / "runs" / member_name(int(top["index"]), int(top["seed"])) / ckpt.FILENAME
        assert (out / "best" / ckpt.FILENAME).read_bytes() == src.read_bytes()
    else:
        assert summary["best"] is None and not (out / "best").exists()
    evaluated = [m for m in members if m["escaped"] == "True"]
    if evaluated:
        top = max(evaluated, key=lambda m: float(m["residual_velocity_mps"]))
        src = out / "runs" / member_name(int(top["index"]), int(top["seed"])) / "best.msgpack"
        assert (out / "best_evaluation" / ckpt.FILENAME).read_bytes() == src.read_bytes()
    else:
        assert summary["best_evaluation"] is None and not (out / "best_evaluation").exists()


def _member_row(run, index, seed, best, final):
    """A members.csv row: `best` and `final` are (evasion distance m, residual velocity m/s, crashed),
    escaped by the scenario page's rule (above R_c = 30 m, no crash)."""
    def outcome(prefix, d, v, crashed):
        return {prefix + "evasion_distance_m": d, prefix + "cpa_distance_m": d - 0.01,
                prefix + "residual_velocity_mps": v, prefix + "escaped": d > 30.0 and not crashed,
                prefix + "crashed": crashed}

    return {"index": index, "seed": seed, "architecture": "64x64", "lr0": 1e-3, "k": 2.0, **outcome("", *best),
            "best_update": 3, **outcome("final_", *final), "run": str(run / member_name(index, seed))}


def test_best_agents_are_the_papers_objective_over_members(tmp_path, monkeypatch):
    """`summarize` on members with escapes (the sweep's flights replaced by hand-made outcomes): `best/`
    is the final policy (checkpoint.msgpack) of the member whose final policy ranks first by the
    paper's objective (an escape first, then the residual velocity), `best_evaluation/` the best
    evaluated state (best.msgpack) of the member whose best evaluation ranks first; the two rules
    pick different members here, and the faster captures and crashes are passed over."""
    from evade.experiments import figures, sweep

    grid = [Configuration(1, (64, 64), 1e-3, 2.0), Configuration(2, (64, 64), 1e-4, 2.0)]
    runs = tmp_path / "runs"
    rows = [  # (distance m, residual m/s, crashed) of the best evaluation, then of the final policy
        _member_row(runs, 1, 0, (45.0, 60.0, False), (40.0, 55.0, False)),
        _member_row(runs, 1, 1, (31.0, 70.0, False), (29.0, 80.0, False)),  # final: captured, however fast
        _member_row(runs, 2, 0, (50.0, 58.0, False), (33.0, 57.5, False)),  # the best escaping final policy
        _member_row(runs, 2, 1, (90.0, 99.0, True), (95.0, 99.0, True)),  # crashes, both
    ]
    for r in rows:
        d = Path(r["run"])
        d.mkdir(parents=True)
        (d / ckpt.FILENAME).write_bytes(f"final policy of {d.name}".encode())
        (d / "best.msgpack").write_bytes(f"best evaluation of {d.name}".encode())
        (d / "episodes.csv").write_text("episode,update,env_steps,evasion_distance_m,residual_velocity_mps,escaped\n")
    (tmp_path / "sweep.json").write_text(json.dumps({"scenario": {"simulation": {"capture_radius_m": 30.0}}}))
    monkeypatch.setattr(sweep, "evaluate_members", lambda out, grid, seeds: rows)
    monkeypatch.setattr(figures, "plot_sweep_curves", lambda *a, **k: None)
    groups = {"64x64": {"wall_s": 1.0, "peak_rss_mib": 10.0}}
    s = sweep.summarize(tmp_path, grid, 2, 512, groups, log=lambda m: None)

    assert (s["best"]["index"], s["best"]["seed"]) == (2, 0)
    assert s["best"]["residual_velocity_mps"] == 57.5 and s["best"]["evasion_distance_m"] == 33.0
    assert (tmp_path / "best" / ckpt.FILENAME).read_bytes() == b"final policy of c02-s0"
    assert not (tmp_path / "best" / "best.msgpack").exists()  # the final policy's copy holds no other state
    assert (s["best_evaluation"]["index"], s["best_evaluation"]["seed"]) == (1, 1)
    assert (tmp_path / "best_evaluation" / ckpt.FILENAME).read_bytes() == b"best evaluation of c01-s1"
    assert s["members_escaping"] == 2 and s["configurations_escaping"] == 2  # final policies: c01-s0 and c02-s0
    assert s["configurations_escaping_best_eval"] == 2
    with open(tmp_path / "table5.csv") as f:
        t5 = {int(r["index"]): r for r in csv.DictReader(f)}
    assert (t5[1]["escaped"], t5[1]["best_eval_escaped"], t5[2]["escaped"], t5[2]["best_eval_escaped"]) == \
        ("1/2", "2/2", "1/2", "1/2")
    assert t5[2]["residual_velocity_mps"] == f"{(57.5 + 99.0) / 2:.4f} ± {np.std([57.5, 99.0], ddof=1):.4f}"
    # Nothing escapes: no best agent of either kind.
    captured = [dict(r, escaped=False, final_escaped=False) for r in rows]
    monkeypatch.setattr(sweep, "evaluate_members", lambda out, grid, seeds: captured)
    s = sweep.summarize(tmp_path, grid, 2, 512, groups, log=lambda m: None)
    assert s["best"] is None and s["best_evaluation"] is None and s["members_escaping"] == 0


def test_each_member_is_judged_by_its_best_evaluation(small_sweep):
    """Every update each member's deterministic policy is flown (batched); members.csv reports the
    best by the paper's objective, which is the state saved in best.msgpack and flown again."""
    from evade.engagement.outcome import rank as outcome_rank
    from evade.learners.flight import evaluate_params
    from evade.learners.registry import load_agent

    out, grid, _ = small_sweep
    with open(out / "members.csv") as f:
        members = list(csv.DictReader(f))
    for m in members:
        d = out / "runs" / member_name(int(m["index"]), int(m["seed"]))
        with open(d / "evaluations.csv") as f:
            evals = list(csv.DictReader(f))
        assert [int(e["update"]) for e in evals] == list(range(1, TINY.num_updates + 1))
        for e in evals:
            e["escaped"] = e["escaped"] == "True"
            e["crashed"] = e["crashed"] == "True"
        top = max(evals, key=outcome_rank)
        meta, _ = ckpt.read_meta(d / "best.msgpack")
        assert meta["update"] == int(top["update"]) == int(m["best_update"])
        agent = load_agent(d / "best.msgpack")
        o = evaluate_params(agent.learner, agent.scenario, agent.params, agent.obs_norm)
        assert o["residual_velocity_mps"] == pytest.approx(float(top["residual_velocity_mps"]), rel=1e-9)
        assert o["evasion_distance_m"] == pytest.approx(float(m["evasion_distance_m"]), rel=1e-9)
        # The final state is reported beside it and ranks no higher.
        final = {"escaped": m["final_escaped"] == "True", "crashed": False,
                 "residual_velocity_mps": float(m["final_residual_velocity_mps"]),
                 "evasion_distance_m": float(m["final_evasion_distance_m"])}
        best = {"escaped": m["escaped"] == "True", "crashed": m["crashed"] == "True",
                "residual_velocity_mps": float(m["residual_velocity_mps"]),
                "evasion_distance_m": float(m["evasion_distance_m"])}
        assert outcome_rank(final) <= outcome_rank(best)


def test_rerun_skips_finished_groups_and_refuses_another_request(small_sweep, scenario):
    out, grid, _ = small_sweep
    stamp = (out / "groups" / "64x64" / ckpt.FILENAME).stat().st_mtime_ns
    logs = []
    sweep_ppo(out, scenario, TINY, grid, seeds=2, checkpoint_every=2, log=logs.append, progress=False)
    assert (out / "groups" / "64x64" / ckpt.FILENAME).stat().st_mtime_ns == stamp
    assert any("finished earlier" in m for m in logs)
    with pytest.raises(SweepError, match="different sweep"):
        sweep_ppo(out, scenario, replace(TINY, total_steps=2 * TINY.total_steps), grid, seeds=2, log=lambda m: None)


def test_sweep_cli_rejects_bad_input(tmp_path, capsys):
    assert main(["sweep", "ppo", "--grid", "mine", "--out", str(tmp_path / "a")]) == 2
    assert "only 'paper'" in capsys.readouterr().err
    assert main(["sweep", "ppo", "--only", "25", "--out", str(tmp_path / "b")]) == 2
    assert "no configuration [25]" in capsys.readouterr().err
    assert main(["sweep", "ppo", "--seeds", "0", "--out", str(tmp_path / "c")]) == 2
    assert "--seeds" in capsys.readouterr().err
    assert main(["sweep", "ppo", "--eval-every", "-1", "--out", str(tmp_path / "e")]) == 2
    assert "--eval-every" in capsys.readouterr().err
    (tmp_path / "d").mkdir()
    (tmp_path / "d" / "keep.txt").write_text("mine")
    assert main(["sweep", "ppo", "--only", "1", "--steps", "4096", "--out", str(tmp_path / "d")]) == 2
    assert "not empty" in capsys.readouterr().err
    assert (tmp_path / "d" / "keep.txt").read_text() == "mine"
