"""The paper's ES made robust (evade.experiments.robust_es, `evade refine-robust`): the escape-first
score by hand, its training engagements are the robustness sample's, the start's score is what
`evade robustness` flies, the score never falls, the written agent flies its recorded score, a
resume is the uninterrupted search bit for bit, and a folder holding another search is refused."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

import evade  # noqa: F401  (64-bit mode before jax)
import jax

from evade.cli import main
from evade.environment.randomize import Domain
from evade.experiments import robust_es as res
from evade.experiments import robustness as rb
from evade.learners.registry import load_agent

START = Path(__file__).resolve().parents[1] / "docs" / "results" / "agents" / "es_table6_best"
TINY = res.RobustESConfig(generations=2, candidates=2, engagements=4, sigma=0.05)


def test_the_score_by_hand():
    """Escapes first, then the mean over all engagements of the escapes' residual velocities."""
    escaped = np.array([[True, False, True], [False, False, False], [True, True, True]])
    v = np.array([[60.0, 99.0, 40.0], [80.0, 80.0, 80.0], [10.0, 20.0, 30.0]])
    e, m = res.scores(escaped, v)
    assert e.tolist() == [2, 0, 3]
    assert m.tolist() == [pytest.approx(100.0 / 3, abs=1e-12), 0.0, pytest.approx(20.0, abs=1e-12)]
    assert res.better((3, 20.0), (2, 33.3)) and res.better((2, 33.4), (2, 33.3))
    assert not res.better((2, 33.3), (2, 33.3)) and not res.better((1, 99.0), (2, 0.0))
    with pytest.raises(ValueError, match="candidates"):
        res.RobustESConfig(candidates=0)
    with pytest.raises(ValueError, match="sigma"):
        res.RobustESConfig(sigma=float("nan"))


@pytest.fixture(scope="module")
def search(tmp_path_factory):
    out = tmp_path_factory.mktemp("robust") / "run"
    return out, res.robust_es(out, START, TINY)


def _flown(agent, config):
    env, params = rb.environment(Domain(), agent.scenario)
    return rb.fly(agent, env, params, rb.sample(env, params, config.engagements, config.sample_seed))


def test_the_start_is_scored_on_the_robustness_sample(search, tmp_path):
    """Generation 0 is the start's score on the engagements `evade robustness --samples 4 --seed 11`
    flies, recomputed from its robustness.csv."""
    _, r = search
    assert main(["robustness", "--agent", str(START), "--samples", "4", "--seed", "11",
                 "--out", str(tmp_path / "rob")]) == 0
    with open(tmp_path / "rob" / "robustness.csv") as f:
        rows = list(csv.DictReader(f))
    escaped = np.array([x["escaped"] == "True" for x in rows])
    v = np.array([float(x["residual_velocity_mps"]) for x in rows])
    first = r["record"][0]
    assert first["best_escapes"] == int(escaped.sum())
    assert first["best_mean_velocity_mps"] == pytest.approx(float(np.where(escaped, v, 0.0).mean()), abs=1e-9)


def test_the_score_never_falls_and_the_agent_flies_it(search):
    """Each generation's best-so-far is the better of the last one and its best candidate; the
    written agent (the start's checkpoint, its actor replaced) flies the recorded best score on the
    training sample."""
    out, r = search
    rec = r["record"]
    assert [x["generation"] for x in rec] == list(range(TINY.generations + 1))
    for a, b in zip(rec, rec[1:]):
        cand, before = (b["candidate_escapes"], b["candidate_mean_velocity_mps"]), (a["best_escapes"], a["best_mean_velocity_mps"])
        assert b["accepted"] == res.better(cand, before)
        assert (b["best_escapes"], b["best_mean_velocity_mps"]) == (cand if b["accepted"] else before)
    agent = load_agent(out)
    o = _flown(agent, TINY)
    e, m = res.scores(o["escaped"][None], o["residual_velocity_mps"][None])
    assert int(e[0]) == r["best_escapes"]
    assert float(m[0]) == pytest.approx(r["best_mean_velocity_mps"], abs=1e-4)
    start = load_agent(START)
    assert jax.tree_util.tree_structure(agent.params) == jax.tree_util.tree_structure(start.params)
    np.testing.assert_array_equal(np.asarray(agent.params["actor"]["params"]["log_std"]),
                                  np.asarray(start.params["actor"]["params"]["log_std"]))
    summary = json.loads((out / "robust_es.json").read_text())
    assert summary["best_escapes"] == r["best_escapes"] and summary["generations_done"] == TINY.generations


def test_a_resume_is_the_uninterrupted_search(search, tmp_path):
    """One generation, then a rerun asking for two: the same record (wall times aside) and the same
    actor, bit for bit; another request in the folder is refused by name."""
    out, r = search
    part = tmp_path / "part"
    res.robust_es(part, START, res.RobustESConfig(**{**TINY.to_dict(), "generations": 1}))
    again = res.robust_es(part, START, TINY)
    strip = lambda rec: [{k: v for k, v in x.items() if k != "wall_s"} for x in rec]  # noqa: E731
    assert strip(again["record"]) == strip(r["record"])
    for a, b in zip(jax.tree_util.tree_leaves(load_agent(part).params["actor"]),
                    jax.tree_util.tree_leaves(load_agent(out).params["actor"])):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    with pytest.raises(res.RobustESError, match="another search"):
        res.robust_es(part, START, res.RobustESConfig(**{**TINY.to_dict(), "sigma": 0.1}))
    (tmp_path / "busy").mkdir()
    (tmp_path / "busy" / "x.txt").write_text("keep")
    assert main(["refine-robust", "--agent", str(START), "--out", str(tmp_path / "busy"), "--engagements", "4"]) == 2
    assert (tmp_path / "busy" / "x.txt").read_text() == "keep"


def test_a_fresh_sample_every_generation(search, tmp_path):
    """resample_every 1: generation 1 flies window 0, the fixed search's sample (the same record);
    generation 2 flies window 1, engagements 4-7 of `evade robustness --samples 8 --seed 11`'s, on
    which the best so far after generation 1 is scored again before the never-worse rule compares
    with it. A resume across the change of window is the straight search, bit for bit."""
    _, fixed = search
    config = res.RobustESConfig(**{**TINY.to_dict(), "resample_every": 1})
    assert [config.window(g) for g in range(4)] == [0, 0, 1, 2] and TINY.window(5) == 0
    r = res.robust_es(tmp_path / "fresh", START, config)
    rec = r["record"]
    strip = lambda rec: [{k: v for k, v in x.items() if k != "wall_s"} for x in rec]  # noqa: E731
    assert [x["window"] for x in rec] == [0, 0, 1]
    assert strip(rec[:2]) == strip(fixed["record"][:2])
    start = load_agent(START)
    env, params = rb.environment(Domain(), start.scenario)
    eight, window1 = rb.sample(env, params, 8, 11), config.sample(env, params, 1)
    np.testing.assert_array_equal(np.asarray(window1.keys), np.asarray(eight.keys)[4:])
    np.testing.assert_array_equal(np.asarray(window1.obs), np.asarray(eight.obs)[4:])
    part = tmp_path / "part"
    res.robust_es(part, START, res.RobustESConfig(**{**config.to_dict(), "generations": 1}))
    o = rb.fly(load_agent(part), env, params, window1)  # the best after generation 1, on window 1
    e, m = res.scores(o["escaped"][None], o["residual_velocity_mps"][None])
    before, b = (int(e[0]), float(m[0])), rec[2]
    cand = (b["candidate_escapes"], b["candidate_mean_velocity_mps"])
    assert b["accepted"] == res.better(cand, before)
    assert (b["best_escapes"], b["best_mean_velocity_mps"]) == (cand if b["accepted"] else before)
    again = res.robust_es(part, START, config)
    assert strip(again["record"]) == strip(rec)
    with pytest.raises(ValueError, match="resample_every"):
        res.RobustESConfig(resample_every=-1)
    assert "resample_every" not in TINY.to_dict()  # the fixed search's request is the one it always was
