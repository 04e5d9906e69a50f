"""Training runs on disk, the same for every learner (PPO, SAC, DDPG): chunks of updates, per-episode
metrics (CSV), checkpoints, resume, progress, and optionally the deterministic policy evaluated as it
trains.

A run directory holds `run.json` (what was asked), `checkpoint.msgpack` (the whole training state,
written every `checkpoint_every` updates; for SAC and DDPG it includes the replay buffer) and
`episodes.csv` (one row per finished training episode). With `eval_every`, also `evaluations.csv`
(the deterministic policy flown through the scenario every `eval_every` updates and at the end) and
`best.msgpack` (the state whose evaluation ranked best by `evaluation.outcome_rank`, the paper's
objective). A resumed run continues from the checkpoint and is bitwise the run that was never
stopped (on CPU): the same chunks of the same compiled function, from the same state. The
checkpoint's metadata carries `wall_s`, the training time summed over the run's sessions.

A learner here is anything with PPO's interface: `config` (`total_steps`, `batch_size` = environment
steps per update, `num_updates`, `to_dict()`), `env`, `init(key, env_params, schedule)`,
`train_chunk(ts, env_params, schedule, n)` giving per-update `done` and episode outcomes, and a state
with `update` and `params`.
"""

from __future__ import annotations

import csv
import functools
import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from evade.engagement.scenario import Scenario
from evade.environment.env import EscapeEnv
from evade.experiments.evaluation import algo_name, evaluate_params, outcome_rank
from evade.experiments.tables import atomic_write
from evade.learners import checkpoint as ckpt
from evade.learners.common import Schedule
from evade.learners.ppo import PPO, PPOConfig

EPISODE_COLUMNS = ("episode", "update", "env_steps", "evasion_distance_m", "residual_velocity_mps", "escaped")
EVALUATION_COLUMNS = ("update", "env_steps", "evasion_distance_m", "residual_velocity_mps", "escaped", "crashed")
BEST_FILENAME = "best.msgpack"
EVALUATIONS_FILENAME = "evaluations.csv"


class RunError(ValueError):
    """A run directory cannot be used as asked (exists without --resume, or differs from the request)."""


def _meta(config, schedule: Schedule, seed: int, scenario: Scenario, env: EscapeEnv, algo: str = "ppo") -> dict:
    return {
        "algo": algo,
        "config": config.to_dict(),
        "lr0": float(schedule.lr0),
        "k": float(schedule.k),
        "seed": seed,
        "scenario": scenario.config.to_dict(),
        "virtual": repr(env.virtual),
    }


def _episode_rows(metrics: dict, first_update: int, batch_size: int, start_episode: int) -> list[tuple]:
    done = np.asarray(metrics["done"])  # (updates, steps, envs)
    rows, episode = [], start_episode
    for u in range(done.shape[0]):
        update = first_update + u + 1
        for s, e in zip(*np.nonzero(done[u])):
            episode += 1
            rows.append((episode, update, update * batch_size,
                         float(metrics["evasion_distance_m"][u, s, e]), float(metrics["residual_velocity_mps"][u, s, e]),
                         bool(metrics["escaped"][u, s, e])))
    return rows


def _read_episodes(path: Path, max_update: int) -> list[tuple]:
    """The episodes.csv rows up to max_update (rows past the checkpoint are recomputed on resume)."""
    if not path.exists():
        return []
    with open(path, newline="") as f:
        return [
            (int(r["episode"]), int(r["update"]), int(r["env_steps"]), float(r["evasion_distance_m"]),
             float(r["residual_velocity_mps"]), r["escaped"] == "True")
            for r in csv.DictReader(f) if int(r["update"]) <= max_update
        ]


def _write_episodes(path: Path, rows: list[tuple]) -> None:
    lines = [",".join(EPISODE_COLUMNS)] + [",".join(str(v) for v in r) for r in rows]
    atomic_write(path, "\n".join(lines) + "\n")


def _read_evaluations(path: Path, max_update: int) -> list[dict]:
    if not path.exists():
        return []
    with open(path, newline="") as f:
        return [{"update": int(r["update"]), "env_steps": int(r["env_steps"]),
                 "evasion_distance_m": float(r["evasion_distance_m"]),
                 "residual_velocity_mps": float(r["residual_velocity_mps"]),
                 "escaped": r["escaped"] == "True", "crashed": r["crashed"] == "True"}
                for r in csv.DictReader(f) if int(r["update"]) <= max_update]


def read_evaluations(run_dir: Path) -> list[dict]:
    """A run's evaluations.csv as dicts (empty when it was trained without evaluation)."""
    return _read_evaluations(Path(run_dir) / EVALUATIONS_FILENAME, 2**62)


def _write_evaluations(path: Path, rows: list[dict]) -> None:
    lines = [",".join(EVALUATION_COLUMNS)] + [",".join(str(r[c]) for c in EVALUATION_COLUMNS) for r in rows]
    atomic_write(path, "\n".join(lines) + "\n")


@functools.lru_cache(maxsize=8)
def compiled(learner):
    """The learner's jitted `init` and `train_chunk` (n static), kept per learner configuration so that
    runs of the same configuration in one process (a resume, a comparison, tests) compile once."""
    return jax.jit(learner.init), jax.jit(learner.train_chunk, static_argnums=3)


def train_run(out: Path, learner, scenario: Scenario, schedule: Schedule, seed: int, resume: bool = False,
              checkpoint_every: int = 10, progress: bool = True, stop_after_updates: int | None = None,
              eval_every: int | None = None) -> dict:
    """Train `learner` (PPO, SAC or DDPG) into `out`, or continue the run there with `resume`.
    `eval_every` (updates) flies the deterministic policy as it trains (evaluations.csv, best.msgpack);
    `stop_after_updates` ends early (for tests of resume)."""
    out = Path(out)
    env = learner.env
    config = learner.config
    env_params = env.default_params(scenario)
    meta = _meta(config, schedule, seed, scenario, env, algo_name(learner))
    ckpt_path = out / ckpt.FILENAME
    episodes_path = out / "episodes.csv"
    evals_path = out / EVALUATIONS_FILENAME

    if ckpt_path.exists() and not resume:
        raise RunError(f"{out} already holds a run; pass --resume to continue it or choose another --out")
    if not ckpt_path.exists() and resume and out.exists() and any(out.iterdir()):
        raise RunError(f"--resume: {out} has no {ckpt.FILENAME} to resume from")
    init, chunk = compiled(learner)
    template = init(jax.random.PRNGKey(seed), env_params, schedule)
    wall_s = 0.0
    if ckpt_path.exists():
        ts, saved = ckpt.restore(ckpt_path, template)
        diff = sorted(k_ for k_ in meta if saved.get("run", {}).get(k_) != meta[k_])
        if diff:
            raise ckpt.CheckpointError(f"{ckpt_path} was trained with different settings ({', '.join(diff)}); "
                                       f"resume it with the same flags or choose another --out")
        rows = _read_episodes(episodes_path, int(ts.update))
        evals = _read_evaluations(evals_path, int(ts.update))
        wall_s = float(saved.get("wall_s", 0.0))
    else:
        ts, rows, evals = template, [], []
        out.mkdir(parents=True, exist_ok=True)
        atomic_write(out / "run.json", json.dumps(meta, indent=1) + "\n")
    best = max(evals, key=outcome_rank, default=None)

    total = config.num_updates if stop_after_updates is None else min(config.num_updates, stop_after_updates)
    bar = _Progress(config.num_updates * config.batch_size, int(ts.update) * config.batch_size, progress)
    while int(ts.update) < total:
        n = min(checkpoint_every, total - int(ts.update))
        if eval_every:
            n = min(n, eval_every - int(ts.update) % eval_every)
        first = int(ts.update)
        t0 = time.perf_counter()
        ts, metrics = chunk(ts, env_params, schedule, n)
        metrics = jax.device_get(metrics)
        seconds = time.perf_counter() - t0
        wall_s += seconds
        update = int(ts.update)
        rows += _episode_rows(metrics, first, config.batch_size, rows[-1][0] if rows else 0)
        _write_episodes(episodes_path, rows)
        if eval_every and (update % eval_every == 0 or update == config.num_updates):
            o = evaluate_params(learner, scenario, ts.params, getattr(ts, "obs_norm", None), env_params)
            row = {"update": update, "env_steps": update * config.batch_size, **{k: o[k] for k in EVALUATION_COLUMNS[2:]}}
            evals.append(row)
            _write_evaluations(evals_path, evals)
            if best is None or outcome_rank(row) > outcome_rank(best):
                best = row
                ckpt.save(out / BEST_FILENAME, ts, {"run": meta, "update": update,
                                                    "env_steps": update * config.batch_size, "evaluation": row})
        ckpt.save(ckpt_path, ts, {"run": meta, "update": update, "env_steps": update * config.batch_size,
                                  "wall_s": round(wall_s, 3)})
        bar.advance(n * config.batch_size, seconds, rows[-1] if rows else None)
    bar.close()
    return {"out": str(out), "updates": int(ts.update), "episodes": len(rows), "state": ts, "learner": learner,
            "wall_s": wall_s, "best": best, "evaluations": evals}


def train_ppo(out: Path, scenario: Scenario, config: PPOConfig, lr0: float, k: float, seed: int,
              resume: bool = False, checkpoint_every: int = 10, env: EscapeEnv | None = None,
              progress: bool = True, stop_after_updates: int | None = None, eval_every: int | None = None) -> dict:
    """Train one PPO agent into `out` (`train_run` with PPO)."""
    learner = PPO(config, env or EscapeEnv())
    return train_run(out, learner, scenario, Schedule(jnp.float32(lr0), jnp.float32(k)), seed, resume=resume,
                     checkpoint_every=checkpoint_every, progress=progress, stop_after_updates=stop_after_updates,
                     eval_every=eval_every)


class _Progress:
    """steps/s, ETA, and the latest episode's evasion distance and residual velocity, on stderr."""

    def __init__(self, total: int, done: int, enabled: bool):
        self.total, self.done, self.enabled = total, done, enabled
        self.rates: list[float] = []

    def advance(self, steps: int, seconds: float, last_row) -> None:
        self.done += steps
        self.rates.append(steps / max(seconds, 1e-9))
        if not self.enabled:
            return
        rate = float(np.median(self.rates[-5:]))
        eta = (self.total - self.done) / rate if rate else float("inf")
        frac = self.done / self.total
        bar = "#" * int(30 * frac) + "-" * (30 - int(30 * frac))
        latest = (f"evasion {last_row[3]:7.2f} m  residual {last_row[4]:6.2f} m/s" if last_row else "no episode yet")
        print(f"\r[{bar}] {self.done:>9,}/{self.total:,} steps  {rate:8,.0f} steps/s  ETA {eta:6.0f} s  {latest}",
              end="", file=sys.stderr, flush=True)

    def close(self) -> None:
        if self.enabled:
            print(file=sys.stderr, flush=True)
