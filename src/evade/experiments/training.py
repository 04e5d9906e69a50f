"""Training runs on disk: chunks of updates, per-episode metrics (CSV), checkpoints, resume, progress.

A run directory holds `run.json` (what was asked), `checkpoint.msgpack` (the whole training state,
written every `checkpoint_every` updates) and `episodes.csv` (one row per finished episode). A
resumed run continues from the checkpoint and is bitwise the run that was never stopped (on CPU):
the same chunks of the same compiled function, from the same state.
"""

from __future__ import annotations

import csv
import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from evade.engagement.scenario import Scenario
from evade.environment.env import EscapeEnv
from evade.experiments.tables import atomic_write
from evade.learners import checkpoint as ckpt
from evade.learners.ppo import PPO, PPOConfig, Schedule

EPISODE_COLUMNS = ("episode", "update", "env_steps", "evasion_distance_m", "residual_velocity_mps", "escaped")


class RunError(ValueError):
    """A run directory cannot be used as asked (exists without --resume, or differs from the request)."""


def _meta(config: PPOConfig, schedule: Schedule, seed: int, scenario: Scenario, env: EscapeEnv) -> dict:
    return {
        "algo": "ppo",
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


def train_ppo(out: Path, scenario: Scenario, config: PPOConfig, lr0: float, k: float, seed: int,
              resume: bool = False, checkpoint_every: int = 10, env: EscapeEnv | None = None,
              progress: bool = True, stop_after_updates: int | None = None) -> dict:
    """Train one PPO agent into `out`. `stop_after_updates` ends early (for tests of resume)."""
    out = Path(out)
    env = env or EscapeEnv()
    env_params = env.default_params(scenario)
    schedule = Schedule(jnp.float32(lr0), jnp.float32(k))
    meta = _meta(config, schedule, seed, scenario, env)
    learner = PPO(config, env)
    ckpt_path = out / ckpt.FILENAME
    episodes_path = out / "episodes.csv"

    template = jax.jit(learner.init)(jax.random.PRNGKey(seed), env_params, schedule)
    if ckpt_path.exists():
        if not resume:
            raise RunError(f"{out} already holds a run; pass --resume to continue it or choose another --out")
        ts, saved = ckpt.restore(ckpt_path, template)
        diff = sorted(k_ for k_ in meta if saved.get("run", {}).get(k_) != meta[k_])
        if diff:
            raise ckpt.CheckpointError(f"{ckpt_path} was trained with different settings ({', '.join(diff)}); "
                                       f"resume it with the same flags or choose another --out")
        rows = _read_episodes(episodes_path, int(ts.update))
    else:
        if resume and out.exists() and any(out.iterdir()):
            raise RunError(f"--resume: {out} has no {ckpt.FILENAME} to resume from")
        ts, rows = template, []
        out.mkdir(parents=True, exist_ok=True)
        atomic_write(out / "run.json", json.dumps(meta, indent=1) + "\n")

    chunk = jax.jit(learner.train_chunk, static_argnums=3)
    total = config.num_updates if stop_after_updates is None else min(config.num_updates, stop_after_updates)
    bar = _Progress(config.num_updates * config.batch_size, int(ts.update) * config.batch_size, progress)
    while int(ts.update) < total:
        n = min(checkpoint_every, total - int(ts.update))
        first = int(ts.update)
        t0 = time.perf_counter()
        ts, metrics = chunk(ts, env_params, schedule, n)
        metrics = jax.device_get(metrics)
        rows += _episode_rows(metrics, first, config.batch_size, rows[-1][0] if rows else 0)
        _write_episodes(episodes_path, rows)
        ckpt.save(ckpt_path, ts, {"run": meta, "update": int(ts.update), "env_steps": int(ts.update) * config.batch_size})
        bar.advance(n * config.batch_size, time.perf_counter() - t0, rows[-1] if rows else None)
    bar.close()
    return {"out": str(out), "updates": int(ts.update), "episodes": len(rows), "state": ts, "learner": learner}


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
