"""The PPO sweep: the paper's grid, batched members equal to standalone runs, Table 5 with the paper's
numbers, the best-agent rule, resume after kill -9, and refusal of a different request."""

import csv
import signal
import subprocess
import sys
import time
from dataclasses import replace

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


def test_a_killed_sweep_resumes_to_the_same_parameters(tmp_path):
    """kill -9 the worker after its first checkpoint; the rerun resumes from it and ends with the
    parameters of a sweep that was never stopped (the same compiled chunks from the same state)."""
    args = ["sweep", "ppo", "--only", "7", "--steps", str(16 * 8 * 16), "--num-envs", "8", "--rollout-steps", "16",
            "--checkpoint-every", "1"]
    straight = tmp_path / "straight"
    assert main(args + ["--out", str(straight)]) == 0
    killed = tmp_path / "killed"
    proc = subprocess.Popen([sys.executable, "-m", "evade.cli"] + args + ["--out", str(killed)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    group_ckpt = killed / "groups" / "64x64" / ckpt.FILENAME
    deadline = time.time() + 300
    while not group_ckpt.exists() and time.time() < deadline and proc.poll() is None:
        time.sleep(0.05)
    import os

    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    assert group_ckpt.exists(), "the worker wrote no checkpoint before it was killed"
    meta, _ = ckpt.read_meta(group_ckpt)
    assert meta["update"] < 16, "the worker finished before it could be killed"
    assert not (killed / "groups" / "64x64" / "done.json").exists()
    assert main(args + ["--out", str(killed)]) == 0
    # The same state bit for bit; the metadata alike but for the wall time.
    (meta_a, a), (meta_b, b) = (ckpt.read_meta(d / "runs" / member_name(7, 0) / ckpt.FILENAME) for d in (straight, killed))
    leaves_a, leaves_b = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    assert len(leaves_a) == len(leaves_b) and all(np.array_equal(x, y) for x, y in zip(leaves_a, leaves_b))
    assert {k: v for k, v in meta_a.items() if k != "wall_s"} == {k: v for k, v in meta_b.items() if k != "wall_s"}
    assert meta_b["wall_s"] > 0
    for name in ("episodes.csv", "evaluations.csv", "best.msgpack"):
        assert (killed / "runs" / member_name(7, 0) / name).read_bytes() == \
            (straight / "runs" / member_name(7, 0) / name).read_bytes(), name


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
