"""The Ray backend (docs/distributed.md) on a real cluster on this machine: two nodes of one CPU each
(`ray start --head` and `ray start --address`), stopped at the end of the module even after a failure.
A robustness study in blocks and a PPO sweep give the local backend's files bit for bit; the sweep
does so although the node running its group is killed (kill -9) mid-training, and its retry on the
other node resumes from the group checkpoint.

The agent is test_robustness.py's, at the same shapes: the session's compile cache (scripts/test.sh)
then holds its flights' executables, and the Ray workers here load rather than compile them. The
sweep is the suite's test of a sweep killed in training on the command line (tests/test_reproduce.py
kills one inside `evade reproduce`)."""

import csv
import json
import logging
import subprocess
import sys
import threading
import time

import pytest

ray = pytest.importorskip("ray")

import evade  # noqa: E402,F401
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from evade.cli import main  # noqa: E402
from evade.engagement.scenario import build_scenario  # noqa: E402
from evade.environment.env import EscapeEnv  # noqa: E402
from evade.experiments import distributed  # noqa: E402
from evade.experiments import robustness as rb  # noqa: E402
from evade.experiments.distributed import LocalBackend, LocalCluster, Unit  # noqa: E402
from evade.experiments.sweep import ATTEMPTS, member_name  # noqa: E402
from evade.learners import checkpoint as ckpt  # noqa: E402
from evade.learners.common import LearningRateSchedule  # noqa: E402
from evade.learners.ppo import PPO, PPOConfig  # noqa: E402

UPDATES = 16
SWEEP = ["sweep", "ppo", "--only", "7", "--steps", str(UPDATES * 8 * 16), "--num-envs", "8", "--rollout-steps", "16",
         "--checkpoint-every", "1", "--quiet"]
"""The smallest sweep: one group (configuration 7, 64x64, one seed), a checkpoint every update."""
N_SAMPLES = 9
"""Engagements per robustness block (test_robustness.py's sample size)."""


@pytest.fixture(scope="module")
def cluster():
    """Two nodes, one CPU each (a test waits for them: `ready()`); this process's environment holds
    their token while the module runs. Stopped at the end, after a failure too."""
    c = LocalCluster(nodes=2, cpus=1)
    env = pytest.MonkeyPatch()
    for key, value in c.env.items():
        env.setenv(key, value)
    try:
        yield c
    finally:
        env.undo()
        c.stop()


@pytest.fixture(scope="module")
def agent_dir(tmp_path_factory):
    """An untrained 16x16 PPO agent saved as a run (test_robustness.py's: the flight is under test)."""
    scenario = build_scenario()
    learner = PPO(PPOConfig(arch=(16, 16), num_envs=2, rollout_steps=8, total_steps=16), EscapeEnv())
    ts = learner.init(jax.random.PRNGKey(0), EscapeEnv().default_params(scenario),
                      LearningRateSchedule(jnp.float32(1e-3), jnp.float32(2.0)))
    path = tmp_path_factory.mktemp("agent") / ckpt.FILENAME
    ckpt.save(path, ts, {"run": {"algo": "ppo", "config": learner.config.to_dict(), "lr0": 1e-3, "k": 2.0, "seed": 0,
                                 "scenario": scenario.config.to_dict()}})
    return path


def test_local_backend_runs_units_in_order_and_their_local_form():
    units = [Unit("a", rb.blocks, {"n": 9, "size": 4}), Unit("b", rb.blocks, {"n": 9}, local=lambda: "here")]
    seen = []
    expected = [[(0, 4), (4, 8), (8, 9)], "here"]
    results = LocalBackend().run(units, on_start=lambda u: seen.append(u.name), on_done=lambda u, r: seen.append(r))
    assert results == expected
    assert seen == ["a", expected[0], "b", "here"]


def test_backend_errors_say_what_to_do(tmp_path, capsys, monkeypatch):
    assert main(["sweep", "ppo", "--only", "1", "--ray-address", "10.0.0.1:6379", "--out", str(tmp_path / "a")]) == 2
    assert "--ray-address 10.0.0.1:6379: needs --backend ray" in capsys.readouterr().err
    assert main(["refine-sweep", "--agent", str(tmp_path), "--ray-address", "10.0.0.1:6379", "--out",
                 str(tmp_path / "a")]) == 2
    assert "--ray-address 10.0.0.1:6379: needs --backend ray" in capsys.readouterr().err
    nobody = f"127.0.0.1:{distributed._free_port()}"
    assert main(["robustness", "--agent", str(tmp_path), "--backend", "ray", "--ray-address", nobody]) == 2
    assert f"no Ray cluster answers at {nobody}" in capsys.readouterr().err
    real = distributed.importlib.util.find_spec
    monkeypatch.setattr(distributed.importlib.util, "find_spec",
                        lambda name, *a: None if name == "ray" else real(name, *a))
    for argv in (["sweep", "ppo", "--only", "1"], ["robustness", "--agent", str(tmp_path)], ["reproduce"],
                 ["refine-sweep", "--agent", str(tmp_path)]):
        assert main(argv + ["--backend", "ray", "--out", str(tmp_path / "b")]) == 2
        assert "pip install 'evade[distributed]'" in capsys.readouterr().err
    assert not (tmp_path / "b").exists()


def test_robustness_blocks_on_the_cluster_equal_the_local_ones(cluster, agent_dir, tmp_path, monkeypatch):
    """Two blocks of engagements: two Ray tasks, whose rows come back through the object store and are
    written here, the local backend's files byte for byte."""
    monkeypatch.setattr(rb, "BLOCK_ENGAGEMENTS", N_SAMPLES)
    args = ["robustness", "--agent", str(agent_dir), "--samples", str(2 * N_SAMPLES), "--seed", "4", "--quiet"]
    assert main(args + ["--out", str(tmp_path / "local")]) == 0
    cluster.ready()
    assert main(args + ["--backend", "ray", "--ray-address", cluster.address, "--out", str(tmp_path / "ray")]) == 0
    for name in ("robustness.csv", "robustness_summary.csv", "robustness_summary.md"):
        assert (tmp_path / "ray" / name).read_bytes() == (tmp_path / "local" / name).read_bytes(), name
    with open(tmp_path / "ray" / "robustness.csv") as f:
        assert [int(r["index"]) for r in csv.DictReader(f)] == list(range(2 * N_SAMPLES))


def test_refine_sweep_setups_on_the_cluster_equal_the_local_ones(cluster, agent_dir, tmp_path, monkeypatch):
    """A miniature Table 6 of two ES setups: two Ray tasks, one fresh worker process each, writing
    their folders into --out themselves; every setup's record and the tables are the local backend's
    bit for bit (the wall times aside)."""
    from evade.experiments import refine as rf

    # Both generations of 2 candidates: one compiled block of candidates serves both setups.
    setups = [{"index": 1, "generations": 2, "candidates": 2, "sigma": 0.01},
              {"index": 9, "generations": 2, "candidates": 2, "sigma": 1.0}]
    monkeypatch.setattr(rf, "paper_setups", lambda: [dict(s) for s in setups])  # read here, on the driver
    args = ["refine-sweep", "--agent", str(agent_dir), "--only", "1,9", "--chunk", "2", "--devices", "1", "--quiet"]
    assert main(args + ["--out", str(tmp_path / "local")]) == 0
    cluster.ready()
    assert main(args + ["--backend", "ray", "--ray-address", cluster.address, "--out", str(tmp_path / "ray")]) == 0
    for name in ("01-G2-S2-sigma0.01", "09-G2-S2-sigma1"):
        rows = [(tmp_path / d / "setups" / name / "attempts.csv").read_text() for d in ("local", "ray")]
        assert rows[0] == rows[1] and len(rows[0].splitlines()) == 1 + 1 + 4, name  # header, start, 4 candidates
    for name in ("table6.csv", "table7.csv"):
        tables = []
        for d in ("local", "ray"):
            with open(tmp_path / d / name) as f:
                tables.append([{k: v for k, v in row.items() if k != "wall_s"} for row in csv.DictReader(f)])
        assert tables[0] == tables[1] and tables[0], name


def test_a_unit_that_raises_on_the_cluster_is_named_and_the_others_finish(cluster):
    """A unit's own exception comes back as UnitError naming it and its message, after the other units
    have run to their end (importable functions: the workers unpickle them by name)."""
    import math

    cluster.ready()
    units = [Unit("good", json.dumps, {"obj": [1, 2]}), Unit("bad", math.sqrt, {"x": -1.0})]
    done = []
    with pytest.raises(distributed.UnitError) as exc:
        distributed.RayBackend(cluster.address).run(units, on_done=lambda unit, result: done.append((unit.name, result)))
    assert done == [("good", "[1, 2]")]
    assert [name for name, _ in exc.value.failures] == ["bad"]
    assert exc.value.failures[0][1].startswith("TypeError") and "keyword" in exc.value.failures[0][1]


def _hold(started: str, release: str) -> None:
    """A task that keeps its node's CPU until the file `release` exists."""
    from pathlib import Path

    Path(started).touch()
    while not Path(release).exists():
        time.sleep(0.05)


def _members(path):
    with open(path) as f:
        return [{k: v for k, v in row.items() if k != "run"} for row in csv.DictReader(f)]


def test_sweep_on_the_cluster_survives_a_killed_node_and_equals_the_local_sweep(cluster, tmp_path):
    """The head's CPU is held, so the group starts on node 1; node 1 is killed (kill -9, every process)
    after the group's first checkpoint and the head released: Ray retries the group there, it resumes
    from its checkpoint (at most one checkpoint interval lost), and the sweep's tables and members
    equal those of the local backend (run meanwhile) bit for bit."""
    local, dist, release = tmp_path / "local", tmp_path / "ray", tmp_path / "release"
    with open(tmp_path / "local.err", "w") as err:
        reference = subprocess.Popen([sys.executable, "-m", "evade.cli"] + SWEEP + ["--out", str(local)],
                                     stdout=subprocess.DEVNULL, stderr=err)
    try:
        killed = _sweep_with_a_killed_node(cluster, dist, tmp_path, release)
        assert reference.wait(timeout=300) == 0, (tmp_path / "local.err").read_text()
    finally:
        if reference.poll() is None:
            reference.kill()
            reference.wait()
    nodes = killed["nodes"]
    assert killed.get("pids"), "the group finished before node 1 could be killed"
    assert 1 <= killed["update"] < UPDATES and killed["attempt"]["node_id"] == nodes["node1"]
    attempts = [json.loads(line) for line in (dist / "groups" / "64x64" / ATTEMPTS).read_text().splitlines()]
    assert [a["node_id"] for a in attempts] == [nodes["node1"], nodes["node0"]]
    assert attempts[0]["start_update"] == 0 and attempts[1]["start_update"] >= killed["update"]
    for name in ("table5.csv", "table5.md"):
        assert (dist / name).read_bytes() == (local / name).read_bytes(), name
    assert _members(dist / "members.csv") == _members(local / "members.csv")
    name = member_name(7, 0)
    (meta_a, a), (meta_b, b) = (ckpt.read_meta(d / "runs" / name / ckpt.FILENAME) for d in (local, dist))
    assert all(np.array_equal(x, y) for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)))
    assert meta_a["update"] == meta_b["update"] == UPDATES
    for file in ("episodes.csv", "evaluations.csv", "best.msgpack"):
        assert (dist / "runs" / name / file).read_bytes() == (local / "runs" / name / file).read_bytes(), file


def _sweep_with_a_killed_node(cluster, dist, tmp_path, release) -> dict:
    """`evade sweep ppo --backend ray` into dist with the head held and node 1 killed after the
    group's first checkpoint: what was killed, when, and the nodes' ids."""
    cluster.ready()
    ray.init(address=cluster.address, logging_level=logging.WARNING)
    killed = {}
    try:
        ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])  # the workers cannot import this file
        killed["nodes"] = {next(k for k in n["Resources"] if k.startswith("node") and k[4:].isdigit()): n["NodeID"]
                           for n in ray.nodes() if n["Alive"]}
        ray.remote(num_cpus=1, resources={"node0": 1})(_hold).remote(str(tmp_path / "held"), str(release))
        deadline = time.time() + 60
        while not (tmp_path / "held").exists():
            assert time.time() < deadline, "the head's CPU was not taken"
            time.sleep(0.05)

        def kill_after_first_checkpoint():
            group = dist / "groups" / "64x64"
            while time.time() < deadline + 120 and not (group / "done.json").exists():
                if (group / ATTEMPTS).exists() and ckpt.exists(group / ckpt.FILENAME):
                    try:
                        killed["update"] = ckpt.read_meta(group / ckpt.FILENAME)[0]["update"]
                    except (OSError, ckpt.CheckpointError):  # caught between the checkpoint's two renames
                        continue
                    killed["attempt"] = json.loads((group / ATTEMPTS).read_text().splitlines()[0])
                    killed["pids"] = cluster.kill_node(1)
                    break
                time.sleep(0.02)
            release.touch()

        watcher = threading.Thread(target=kill_after_first_checkpoint, daemon=True)
        watcher.start()
        assert main(SWEEP + ["--backend", "ray", "--ray-address", cluster.address, "--out", str(dist)]) == 0
        watcher.join()
    finally:
        release.touch()
        ray.shutdown()
    return killed
