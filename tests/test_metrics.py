"""Run metrics (evade.experiments.metrics): the TensorBoard event files read back, the CSV's columns
equal to the tags, resume without duplicated steps; PPO's diagnostics against hand-computed numbers;
the metrics each learner's train_chunk returns; chunk rows and episode returns; and `evade refine`'s
per-generation rows, resumed.

The refine test flies no engagement: the flights are replaced by a hand-made outcome of each
candidate (its residual velocity grows with the candidate's alpha-rate bias), so the search, its
checkpoints and its resume are the real ones at no compile (tests/test_es.py flies them)."""

import functools
import json
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import evade  # noqa: F401
from evade.engagement.scenario import build_scenario
from evade.engagement.simulate import Outcome
from evade.environment.env import EscapeEnv
from evade.experiments import metrics as mx
from evade.experiments import refine as rf
from evade.experiments.training import run_meta
from evade.learners import checkpoint as ckpt
from evade.learners import es
from evade.learners.common import LearningRateSchedule
from evade.learners.ddpg import DDPG, DDPGConfig
from evade.learners.ppo import PPO, PPOConfig, approx_kl, clip_fraction, explained_variance
from evade.learners.sac import SAC, SACConfig

PPO_TINY = PPOConfig(arch=(16, 16), total_steps=4 * 8 * 16, num_envs=8, rollout_steps=16, minibatches=2, epochs=2)
OFF_TINY = dict(arch=(16, 16), critic_arch=(16, 16), total_steps=4 * 2 * 320, num_envs=2, rollout_steps=320,
                gradient_steps=1, minibatch_size=32, buffer_size=1000, learning_starts=200)
SCHEDULE = LearningRateSchedule(jnp.float32(1e-3), jnp.float32(2.0))


@pytest.fixture(scope="module")
def scenario():
    return build_scenario()


# --- PPO's diagnostics, by hand ---------------------------------------------------------------------


def test_ppo_diagnostics_by_hand():
    # ratios 1, 2, 1/2: (r - 1) - log r = 0, 1 - ln 2, ln 2 - 1/2, whose mean is 1/6
    logratio = jnp.log(jnp.array([1.0, 2.0, 0.5]))
    assert float(approx_kl(logratio)) == pytest.approx(1.0 / 6.0, rel=1e-12)
    assert float(approx_kl(jnp.zeros(5))) == 0.0  # the first minibatch: the policy that acted
    # |r - 1| = 0, 1, 0.5, 0.1, 0.15 against a clip of 0.2: two of five outside
    assert float(clip_fraction(jnp.array([1.0, 2.0, 0.5, 1.1, 0.85]), 0.2)) == pytest.approx(0.4)
    assert float(clip_fraction(jnp.ones(4), 0.2)) == 0.0
    # returns 1..4 (variance 1.25), values off by 1 at the last: Var(0, 0, 0, 1) = 0.1875
    returns = jnp.array([1.0, 2.0, 3.0, 4.0])
    assert float(explained_variance(jnp.array([1.0, 2.0, 3.0, 3.0]), returns)) == pytest.approx(0.85)
    assert float(explained_variance(returns, returns)) == 1.0
    assert float(explained_variance(jnp.full(4, 2.5), returns)) == 0.0  # the mean explains nothing
    assert math.isnan(float(explained_variance(returns, jnp.ones(4))))  # no variance to explain


LEARNERS = {
    "ppo": (lambda env: PPO(PPO_TINY, env), (16, 8),
            {"loss", "policy_loss", "value_loss", "entropy", "approx_kl", "clip_fraction", "explained_variance"}),
    "sac": (lambda env: SAC(SACConfig(**OFF_TINY), env), (320, 2),
            {"critic_loss", "actor_loss", "alpha_loss", "alpha", "entropy", "gradient_steps"}),
    "ddpg": (lambda env: DDPG(DDPGConfig(**OFF_TINY), env), (320, 2),
             {"critic_loss", "actor_loss", "q", "gradient_steps"}),
}


@pytest.mark.parametrize("algo", sorted(LEARNERS))
def test_train_chunk_metric_keys_and_shapes(scenario, algo):
    """Traced, not compiled: the keys and shapes train_chunk returns, per step (n_updates, rollout
    steps, environments) and per update (n_updates,)."""
    make, per_step, per_update = LEARNERS[algo]
    env = EscapeEnv()
    learner, params = make(env), env.default_params(scenario)
    ts = jax.eval_shape(learner.init, jax.random.PRNGKey(0), params, SCHEDULE)
    _, m = jax.eval_shape(functools.partial(learner.train_chunk, n_updates=3), ts, params, SCHEDULE)
    common = {"done", "evasion_distance_m", "residual_velocity_mps", "escaped", "reward"}
    assert set(m) == common | per_update
    assert all(m[k].shape == (3,) + per_step for k in common)
    assert all(m[k].shape == (3,) for k in per_update)


# --- MetricsLog -------------------------------------------------------------------------------------


def test_events_read_back_and_csv_columns_are_the_tags(tmp_path):
    with mx.MetricsLog(tmp_path) as log:
        log.log(4096, {"train/policy_loss": 0.5, "train/approx_kl": np.float32(0.01)})
        log.log(8192, {"train/policy_loss": float("nan"), "eval/escaped": True,  # a tag that appears later
                       "eval/residual_velocity_mps": 46.25, "episode/evasion_distance_m": None})
        log.log(12288, {"train/policy_loss": float("inf"), "train/approx_kl": 0.02})
    columns, rows = mx.read_csv(tmp_path)
    assert columns == ["train/policy_loss", "train/approx_kl", "eval/escaped", "eval/residual_velocity_mps"]
    assert (tmp_path / "metrics.csv").read_text().splitlines() == [
        "step,train/policy_loss,train/approx_kl,eval/escaped,eval/residual_velocity_mps",
        f"4096,0.5,{float(np.float32(0.01))!r},,",
        "8192,nan,,1,46.25",
        "12288,inf,0.02,,",
    ]
    events = mx.read_scalars(tmp_path)
    assert sorted(events) == sorted(columns)
    for tag in columns:  # the same steps and values (the events hold float32)
        csv_points = [(r["step"], r[tag]) for r in rows if tag in r]
        assert [s for s, _ in events[tag]] == [s for s, _ in csv_points]
        np.testing.assert_array_equal([v for _, v in events[tag]], np.float32([v for _, v in csv_points]))
    with mx.MetricsLog(tmp_path / "other") as log, pytest.raises(ValueError, match="metric tag"):
        log.log(1, {"train/a,b": 1.0})


def test_resume_drops_the_steps_past_the_checkpoint(tmp_path):
    with mx.MetricsLog(tmp_path) as log:
        for step in (1, 2, 3, 4):
            log.log(step, {"es/best_fitness": float(step), **({"es/late": 9.0} if step == 4 else {})})
    with mx.MetricsLog(tmp_path, start_step=2) as log:  # resumed from a checkpoint at step 2
        for step in (3, 4):
            log.log(step, {"es/best_fitness": 10.0 * step})
    _, rows = mx.read_csv(tmp_path)
    assert [(r["step"], r["es/best_fitness"]) for r in rows] == [(1, 1.0), (2, 2.0), (3, 30.0), (4, 40.0)]
    assert all("es/late" not in r for r in rows)
    events = mx.read_scalars(tmp_path)
    assert events == {"es/best_fitness": [(1, 1.0), (2, 2.0), (3, 30.0), (4, 40.0)]}
    files = sorted((tmp_path / "tensorboard").iterdir())
    assert len(files) == 2  # the first file still holds steps 3 and 4: the second's purge hides them


# --- train_chunk's metrics as rows ------------------------------------------------------------------


def _chunk(done, reward, **per_update):
    shape = done.shape
    d = np.where(done, np.arange(done.size, dtype=np.float32).reshape(shape), 0.0)  # distance = flat index
    return {"done": done, "reward": reward, "evasion_distance_m": d, "residual_velocity_mps": 2.0 * d,
            "escaped": done & (d > 3), **per_update}


def test_chunk_rows_and_episode_returns():
    done = np.zeros((2, 3, 2), bool)  # 2 updates of 3 steps of 2 environments
    done[0, 1, 0] = True  # flat index 2
    done[1, 0, 1] = done[1, 2, 0] = True  # 7 and 10
    reward = np.ones((2, 3, 2), np.float32)
    m = _chunk(done, reward, policy_loss=np.array([0.5, 0.25]))
    m["episode_return"] = mx.EpisodeReturns(2)(m)
    rows = mx.chunk_scalars(m, first_update=5, batch_size=6)
    assert [s for s, _ in rows] == [36, 42]
    assert rows[0][1] == {"train/policy_loss": 0.5, "episode/finished": 1, "episode/evasion_distance_m": 2.0,
                          "episode/residual_velocity_mps": 4.0, "episode/escaped": 0.0, "episode/return": 2.0}
    # env 1's first episode ran 4 steps, and so did env 0's second
    assert rows[1][1] == {"train/policy_loss": 0.25, "episode/finished": 2, "episode/evasion_distance_m": 8.5,
                          "episode/residual_velocity_mps": 17.0, "episode/escaped": 1.0, "episode/return": 4.0}
    # a resumed tracker does not know how the episodes in flight began: only env 0's second is whole
    resumed = mx.EpisodeReturns(2, complete=False)(m)
    assert np.count_nonzero(~np.isnan(resumed)) == 1 and resumed[1, 2, 0] == 4.0
    # episodes span chunks
    tracker = mx.EpisodeReturns(1)
    first = tracker({"done": np.zeros((1, 4, 1), bool), "reward": np.full((1, 4, 1), 0.5)})
    assert np.isnan(first).all()
    second = tracker({"done": np.array([True, False]).reshape(1, 2, 1), "reward": np.full((1, 2, 1), 0.5)})
    assert second[0, 0, 0] == 2.5
    # an update without finished episodes has no episode/ tags; one without gradient steps no losses
    quiet = _chunk(np.zeros((2, 3, 2), bool), reward, critic_loss=np.array([0.0, 1.5]),
                   gradient_steps=np.array([0, 3]))
    assert mx.chunk_scalars(quiet, 0, 6) == [(6, {"train/gradient_steps": 0.0}),
                                            (12, {"train/critic_loss": 1.5, "train/gradient_steps": 3.0})]


# --- evade refine: per-generation rows --------------------------------------------------------------


@pytest.fixture(scope="module")
def start(tmp_path_factory, scenario):
    """tests/test_es.py's hand-made start: a (16, 16) PPO actor whose output is the constant action
    (0.54, 0) of the alpha and heel rates, as `evade train ppo` checkpoints it."""
    env = EscapeEnv()
    learner = PPO(PPO_TINY, env)
    ts = learner.init(jax.random.PRNGKey(0), env.default_params(scenario), SCHEDULE)
    out_layer = ts.params["actor"]["params"]["MLP_0"]["Dense_2"]
    out_layer["kernel"] = jnp.zeros_like(out_layer["kernel"])
    out_layer["bias"] = jnp.asarray((0.54, 0.0), jnp.float32)
    d = tmp_path_factory.mktemp("start")
    meta = run_meta(PPO_TINY, SCHEDULE, 0, scenario, env)
    ckpt.save(d / ckpt.FILENAME, ts, {"run": meta, "update": 0, "env_steps": 0})
    (d / "run.json").write_text(json.dumps(meta))
    return d


def _outcomes(actors) -> Outcome:
    """A hand-made escape of each actor (leading axis): 33 m, at 64 + 100 (bias - 0.54) m/s."""
    v = 64.0 + 100.0 * (jnp.asarray(actors["params"]["MLP_0"]["Dense_2"]["bias"][:, 0], jnp.float64) - 0.54)
    n = v.shape[0]
    full = functools.partial(jnp.full, (n,))
    return Outcome(full(33.0, jnp.float64), full(33.0, jnp.float64), v, v, full(12.0, jnp.float64),
                   full(1200, jnp.int32), full(True), full(False), full(False), full(900.0, jnp.float64))


@functools.partial(jax.jit, static_argnums=3)
def _candidates(parent, key, std, n):
    candidates = jax.vmap(lambda i: es.perturb(parent, key, i, std))(jnp.arange(n, dtype=jnp.int32))
    return _outcomes(candidates), candidates


def _perturbed(flight, data, parent, key, std, n):
    return _candidates(parent, key, std, n)


def test_refine_writes_a_row_per_generation_and_resumes(tmp_path, start, monkeypatch):
    monkeypatch.setattr(es, "fly_candidates", lambda flight, data, actors: _outcomes(actors))
    monkeypatch.setattr(es, "fly_perturbed", _perturbed)
    request = rf.RefineRequest(agent=str(ckpt.resolve(start)), generations=3, candidates=4, sigma=0.01)
    out = tmp_path / "r"

    def refine(stop):
        rf.refine(out, request, chunk=1, devices=1, log=lambda _: None, progress=False, figures=False,
                  stop_after_generations=stop)

    refine(1)
    with mx.MetricsLog(out, start_step=1) as log:  # as if killed after generation 2's row, before its checkpoint
        log.log(2, {"es/best_fitness": -1.0, "es/sigma": -1.0})
    refine(2)  # resumes from generation 1's checkpoint
    columns, rows = mx.read_csv(out)
    events = mx.read_scalars(out)
    assert sorted(events) == sorted(columns)
    assert all(events[t] == [(r["step"], float(np.float32(r[t]))) for r in rows if t in r] for t in columns)
    assert [r["step"] for r in rows] == [0, 1, 2]  # the start, then each generation, once
    attempts = rf.read_attempts(out / "attempts.csv")
    for r in rows[1:]:
        mine = [x for x in attempts if x[1] == r["step"] - 1]
        assert r["es/accepted"] == sum(x[9] for x in mine) and r["es/success_rate"] == 1.0
        assert r["es/max_fitness"] == pytest.approx(max(10.0 * x[4] + 30.0 for x in mine), rel=1e-12)
        assert r["es/successes"] == sum(x[9] for x in attempts[1:] if x[1] < r["step"])
    assert rows[0]["es/best_fitness"] == pytest.approx(10.0 * 64.0 + 30.0)  # R_f = K_v v + R_c (eq. 10)
    assert [r["es/best_fitness"] for r in rows] == sorted(r["es/best_fitness"] for r in rows)
    assert rows[-1]["es/successes"] >= 1 and all(r["es/sigma"] == 0.01 for r in rows)


def test_a_training_run_logs_its_diagnostics_and_a_resume_repeats_no_step(tmp_path, scenario):
    """`evade train` writes the scalars of every update to TensorBoard and metrics.csv; a run stopped
    and resumed logs each step once, with the straight run's values (the same updates, bitwise)."""
    from evade.experiments.training import train_ppo

    train_ppo(tmp_path / "a", scenario, PPO_TINY, 1e-3, 2.0, seed=3, checkpoint_every=2, progress=False)
    train_ppo(tmp_path / "b", scenario, PPO_TINY, 1e-3, 2.0, seed=3, checkpoint_every=2, progress=False,
              stop_after_updates=3)
    latest = tmp_path / "b" / ckpt.FILENAME  # damaged: the resume falls back to update 2 and redoes update 3
    latest.write_bytes(latest.read_bytes()[:-1] + b"\0")
    train_ppo(tmp_path / "b", scenario, PPO_TINY, 1e-3, 2.0, seed=3, checkpoint_every=2, progress=False, resume=True)
    steps = [u * PPO_TINY.batch_size for u in range(1, PPO_TINY.num_updates + 1)]
    columns, rows = mx.read_csv(tmp_path / "a")
    for tag in ("train/policy_loss", "train/value_loss", "train/entropy", "train/approx_kl", "train/clip_fraction",
                "train/explained_variance"):
        assert tag in columns
    assert [r["step"] for r in rows] == steps
    assert mx.read_csv(tmp_path / "b") == (columns, rows)
    events = mx.read_scalars(tmp_path / "b")
    assert [s for s, _ in events["train/approx_kl"]] == steps  # update 3 was logged twice, purged once
    assert [v for _, v in events["train/approx_kl"]] == pytest.approx([r["train/approx_kl"] for r in rows], rel=1e-6)
