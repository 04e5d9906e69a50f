"""Training runs on disk, the same for every learner (PPO, SAC, DDPG) and for one run or a sweep's
group of runs: one loop (`train_loop`) of compiled chunks of updates, per-episode metrics (CSV),
checkpoints, resume, progress, and optionally the deterministic policy evaluated as it trains.

A run directory holds `run.json` (what was asked), `checkpoint.msgpack` (the whole training state,
written every `checkpoint_every` updates; for SAC and DDPG it includes the replay buffer) and
`episodes.csv` (one row per finished training episode). With `eval_every`, also `evaluations.csv`
(the deterministic policy flown through the scenario every `eval_every` updates and at the end) and
`best.msgpack` (the state whose evaluation ranked best by evade.engagement.outcome.rank, the
paper's objective). A resumed run continues from the checkpoint and is bitwise the run that was never
stopped (on CPU): the same chunks of the same compiled function, from the same state. The
checkpoint's metadata carries `wall_s`, the training time (chunks, evaluations and files) summed over
the run's sessions.

A learner here is anything with PPO's interface: `config` (`total_steps`, `batch_size` = environment
steps per update, `num_updates`, `to_dict()`), `env`, `init(key, env_params, schedule)`,
`train_chunk(ts, env_params, schedule, n)` giving per-update `done` and episode outcomes, and a state
with `update` and `params`.
"""

from __future__ import annotations

import csv
import functools
import time
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from evade.engagement import outcome as objective
from evade.engagement.scenario import Scenario
from evade.environment.env import EscapeEnv
from evade.experiments import metrics as scalars
from evade.experiments.progress import Progress
from evade.files import atomic_write, write_json
from evade.learners import checkpoint as ckpt
from evade.learners import flight
from evade.learners.common import LearningRateSchedule
from evade.learners.ppo import PPO, PPOConfig
from evade.learners.registry import algo_name

EPISODE_COLUMNS = ("episode", "update", "env_steps", "evasion_distance_m", "residual_velocity_mps", "escaped")
EVALUATION_COLUMNS = ("update", "env_steps", "evasion_distance_m", "residual_velocity_mps", "escaped", "crashed")
BEST_FILENAME = "best.msgpack"
EPISODES_FILENAME = "episodes.csv"
RUN_FILENAME = "run.json"
EVALUATIONS_FILENAME = "evaluations.csv"


class RunError(ValueError):
    """A run directory cannot be used as asked (exists without --resume, or differs from the request)."""


def run_meta(config, schedule: LearningRateSchedule, seed: int, scenario: Scenario, env: EscapeEnv,
             algo: str = "ppo") -> dict:
    """What a run records in run.json and its checkpoints' metadata (`run`): the learner, its config, the
    eq. 14 schedule, the seed, the scenario and the virtual engagement."""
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


def _member_axes(state):
    """vmap axes of a batched training state: every field on the member axis but PPO's refresh clock
    `t`, which the members share (a real branch of the compiled step, not a select)."""
    return type(state)(*[None if name == "t" else 0 for name in state._fields])


def member_state(state, i: int):
    """Member i's state out of a batched one."""
    return type(state)(*[f if name == "t" else jax.tree_util.tree_map(lambda x, i=i: x[i], f)
                         for name, f in zip(state._fields, state)])


@functools.lru_cache(maxsize=8)
def compiled(learner, batched: bool = False):
    """The learner's `init` and jitted `train_chunk` (n static), kept per learner configuration so that
    runs of the same configuration in one process (a resume, a comparison, tests) compile once.
    `init` runs outside jit: what costs in it, each network's initialisation and the environments'
    reset, is compiled on its own (`networks.init_network`, `EscapeEnv.reset_batch`), so that
    learners with the same networks or environments share those programs (the rest is a few array
    operations).

    batched: `init` takes a list of member keys and schedules and returns their states stacked on a
    leading member axis; `train_chunk` is vmapped over that axis. Members are initialised one by one:
    a vmapped `init` of a three-layer network never returned on this machine (jax 0.10.2, CPU;
    reproducible in a fresh process, with or without the compile cache; two-layer networks and a
    single init were fine), most likely the batched QR of the orthogonal initialiser."""
    init_one = learner.init  # outside jit: its networks and reset are compiled on their own (shared)
    chunk_one = jax.jit(learner.train_chunk, static_argnums=3)
    if not batched:
        return init_one, chunk_one

    def init(keys, env_params, schedules):
        states = [init_one(key, env_params, jax.tree_util.tree_map(lambda x, i=i: x[i], schedules))
                  for i, key in enumerate(keys)]
        stacked = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *states)
        return stacked._replace(t=states[0].t) if "t" in stacked._fields else stacked

    cache = {}

    def chunk(ts, env_params, schedules, n):
        if "f" not in cache:
            axes = _member_axes(ts)
            cache["f"] = jax.jit(jax.vmap(learner.train_chunk, in_axes=(axes, None, 0, None), out_axes=(axes, 0)),
                                 static_argnums=3)
        return cache["f"](ts, env_params, schedules, n)

    return init, chunk


class Member(NamedTuple):
    """One run of a training loop: its directory, eq. 14 schedule (scalars), seed and run metadata."""

    out: Path
    schedule: LearningRateSchedule
    seed: int
    meta: dict


class NonFiniteError(RunError):
    """A loss or a parameter turned NaN or infinite; the run stops and keeps its last good checkpoint."""


class TrainingInterrupted(Exception):
    """Ctrl-C: the run saved its state at `update` into `path` (None: stopped before its first update,
    nothing to save) and stopped; rerunning resumes it."""

    def __init__(self, update: int, env_steps: int, path: Path | None):
        super().__init__("interrupted before the first update; nothing was saved" if path is None else
                         f"interrupted: saved update {update:,} ({env_steps:,} steps) to {path}")
        self.update, self.env_steps, self.path = update, env_steps, path


def _non_finite(ts, metrics: dict) -> list[str]:
    """What turned non-finite in a chunk: "parameters" (the trained networks), and the per-update loss
    metrics by name."""
    bad = [] if all(bool(np.isfinite(x).all()) for x in jax.tree_util.tree_leaves(jax.device_get(ts.params))
                    if np.issubdtype(np.asarray(x).dtype, np.floating)) else ["parameters"]
    return bad + sorted(k for k, v in metrics.items() if "loss" in k and not np.isfinite(np.asarray(v)).all())


def _extends(saved, asked) -> bool:
    """The run asked for is the saved one with more training steps (a finished run extended)."""
    if not (isinstance(saved, dict) and isinstance(asked, dict)):
        return False
    s_cfg, a_cfg = dict(saved.get("config", {})), dict(asked.get("config", {}))
    longer = a_cfg.pop("total_steps", 0) > s_cfg.pop("total_steps", 0)
    return longer and s_cfg == a_cfg and {k: v for k, v in saved.items() if k != "config"} == \
        {k: v for k, v in asked.items() if k != "config"}


def train_loop(learner, scenario: Scenario, members: list[Member], state_path: Path, request: dict, *,
               batched: bool, checkpoint_every: int = 10, eval_every: int | None = None, progress: bool = True,
               stop_after_updates: int | None = None, heartbeat: Path | None = None, log=None) -> dict:
    """The one training loop of evade: `evade train` (one member, its state in its own run directory)
    and a sweep group (several members of one learner configuration in lockstep, `batched`, their
    stacked state in the group's checkpoint) both run here.

    Chunks of updates run compiled; after each, every member's finished episodes go to its
    episodes.csv. Every `eval_every` updates (and after the last) each member's deterministic policy
    is flown (evade.learners.flight; all members in one call) and ranked by the paper's objective
    (evade.engagement.outcome.rank): a new best goes to the member's best.msgpack. Every
    `checkpoint_every` updates (and at the end) the members' files are written first, then the state
    checkpoint at `state_path` with `request` in its metadata (the one it replaces is kept as
    checkpoint.prev.msgpack): a kill between the two redoes the chunk, and a resume (the checkpoint
    exists) continues bitwise where the run stopped; a damaged latest checkpoint falls back to the
    previous one. A request whose `run` is the saved one with more steps extends a finished run.

    Every member's scalars (losses, entropy, KL, clip fraction, explained variance; the episodes'
    return, evasion distance and residual velocity; the evaluations) go to its TensorBoard event files
    and metrics.csv (evade.experiments.metrics), flushed before each checkpoint; a resume drops what
    came after the checkpoint.

    Ctrl-C saves the last completed chunk's state (files, then checkpoint) and raises
    TrainingInterrupted. A chunk whose parameters or losses turn non-finite is not saved: NonFiniteError,
    the last good checkpoint kept. `stop_after_updates` ends early (tests of resume); `heartbeat` is
    touched once the state is ready (a fresh run's compiled init has run; a resume reads only the
    state's shapes, `jax.eval_shape`) and after every checkpoint (the sweep's watchdog reads it); `log` gets
    one-line notes (a fallback, an extension)."""
    log = log or (lambda msg: None)
    config = learner.config
    env_params = learner.env.default_params(scenario)
    init, chunk = compiled(learner, batched)
    if batched:
        schedule = LearningRateSchedule(jnp.asarray([m.schedule.lr0 for m in members], jnp.float32),
                            jnp.asarray([m.schedule.k for m in members], jnp.float32))
        keys = [jax.random.PRNGKey(m.seed) for m in members]
    else:
        (member,) = members
        schedule = member.schedule
        keys = jax.random.PRNGKey(member.seed)
    if ckpt.exists(state_path):  # a resume reads only the state's shapes: nothing compiled or run for it
        template = jax.eval_shape(init, keys, env_params, schedule)
    else:
        template = jax.block_until_ready(init(keys, env_params, schedule))
    if heartbeat is not None:
        heartbeat.touch()

    def updates(ts) -> int:
        return int(ts.update[0]) if batched else int(ts.update)

    def state_of(ts, i):
        return member_state(ts, i) if batched else ts

    extended = False
    if ckpt.exists(state_path):
        ts, saved, used, why = ckpt.load_latest(state_path, template)
        if why:
            log(f"{why}: resuming from {used.name} (update {saved.get('update')})")
        for key, value in request.items():
            if saved.get(key) != value:
                if key == "run" and _extends(saved.get(key), value):
                    extended = True
                    log(f"extending the run from {saved[key]['config']['total_steps']:,} to "
                        f"{value['config']['total_steps']:,} steps (eq. 14's schedule now runs to the new end)")
                    continue
                if key == "run" and _extends(value, saved.get(key)):
                    raise ckpt.CheckpointError(
                        f"{state_path.parent} was started for {saved[key]['config']['total_steps']:,} steps; "
                        f"--steps {value['config']['total_steps']:,} cannot shorten it (a larger --steps extends it)")
                raise ckpt.CheckpointError(_differs(state_path, key, saved.get(key), value))
        done = updates(ts)
        rows = [_read_episodes(m.out / EPISODES_FILENAME, done) for m in members]
        evals = [_read_evaluations(m.out / EVALUATIONS_FILENAME, done) for m in members]
        wall_s = float(saved.get("wall_s", 0.0))
    else:
        ts, wall_s = template, 0.0
        rows, evals = [[] for _ in members], [[] for _ in members]
    for m in members:
        m.out.mkdir(parents=True, exist_ok=True)
        if extended or not (m.out / RUN_FILENAME).exists():
            write_json(m.out / RUN_FILENAME, m.meta)
    best = [objective.best(e) for e in evals]
    pending_best: dict[int, tuple] = {}  # member -> (state, row): saved with the next checkpoint
    done = updates(ts)
    logs = [scalars.MetricsLog(m.out, start_step=done * config.batch_size) for m in members]
    returns = [scalars.EpisodeReturns(config.num_envs, complete=done == 0) for _ in members]

    def save(ts, wall_s: float) -> None:
        """The members' files up to ts's update, then the state checkpoint (keeping the previous one)."""
        upto = updates(ts)
        for i, m in enumerate(members):
            _write_episodes(m.out / EPISODES_FILENAME, [r for r in rows[i] if r[1] <= upto])
            if eval_every:
                _write_evaluations(m.out / EVALUATIONS_FILENAME, [r for r in evals[i] if r["update"] <= upto])
        for i, (state, row) in pending_best.items():
            if row["update"] <= upto:
                ckpt.save(members[i].out / BEST_FILENAME, state,
                          {"run": members[i].meta, "update": row["update"], "env_steps": row["env_steps"],
                           "evaluation": row})
        pending_best.clear()
        for log_ in logs:
            log_.flush()
        ckpt.save(state_path, ts, {**request, "update": upto, "env_steps": upto * config.batch_size,
                                   "wall_s": round(wall_s, 3)}, keep_previous=True)
        if heartbeat is not None:
            heartbeat.touch()

    total = config.num_updates if stop_after_updates is None else min(config.num_updates, stop_after_updates)
    steps = config.batch_size * len(members)
    bar = Progress(config.num_updates * steps, updates(ts) * steps, progress)
    good, good_wall, t0 = ts, wall_s, time.perf_counter()  # the last chunk whose bookkeeping is complete
    try:
        while updates(ts) < total:
            first = updates(ts)
            n = min(checkpoint_every - first % checkpoint_every, total - first)
            if eval_every:
                n = min(n, eval_every - first % eval_every)
            t0 = time.perf_counter()
            ts, metrics = chunk(ts, env_params, schedule, n)
            metrics = jax.device_get(metrics)
            update = updates(ts)
            bad = _non_finite(ts, metrics)
            if bad:
                kept = f"update {updates(good):,}" if ckpt.exists(state_path) else "nothing (no checkpoint yet)"
                raise NonFiniteError(f"updates {first + 1}-{update}: {', '.join(bad)} turned non-finite (NaN or inf); "
                                     f"the run stopped, its checkpoint in {state_path.parent} keeps {kept}")
            for i in range(len(members)):
                mine = {k: v[i] for k, v in metrics.items()} if batched else dict(metrics)
                rows[i] += _episode_rows(mine, first, config.batch_size, rows[i][-1][0] if rows[i] else 0)
                mine["episode_return"] = returns[i](mine)
                for step, values in scalars.chunk_scalars(mine, first, config.batch_size):
                    logs[i].log(step, values)
            if eval_every and (update % eval_every == 0 or update == config.num_updates):
                if batched:
                    outcomes = flight.evaluate_batch(learner, scenario, ts.params, ts.obs_norm, env_params)
                else:
                    outcomes = [flight.evaluate_params(learner, scenario, ts.params, getattr(ts, "obs_norm", None),
                                                       env_params)]
                for i, o in enumerate(outcomes):
                    row = {"update": update, "env_steps": update * config.batch_size,
                           **{k: o[k] for k in EVALUATION_COLUMNS[2:]}}
                    evals[i].append(row)
                    logs[i].log(row["env_steps"], scalars.evaluation_scalars(row))
                    if best[i] is None or objective.rank(row) > objective.rank(best[i]):
                        best[i] = row
                        pending_best[i] = (state_of(ts, i), row)
            if update % checkpoint_every == 0 or update == total:
                save(ts, wall_s + time.perf_counter() - t0)
            seconds = time.perf_counter() - t0  # the chunk, its evaluation and its files
            wall_s += seconds
            good, good_wall = ts, wall_s
            latest = max((r[-1] for r in rows if r), key=lambda r: r[2], default=None)
            bar.advance(n * steps, seconds, None if latest is None else dict(zip(EPISODE_COLUMNS, latest)))
    except KeyboardInterrupt:
        bar.close()
        if updates(good) == 0:
            raise TrainingInterrupted(0, 0, None) from None
        save(good, good_wall + time.perf_counter() - t0)
        raise TrainingInterrupted(updates(good), updates(good) * config.batch_size, state_path) from None
    finally:
        for log_ in logs:
            log_.close()
    bar.close()
    return {"state": ts, "updates": updates(ts), "episodes": [len(r) for r in rows], "wall_s": wall_s,
            "best": best, "evaluations": evals}


def _differs(path: Path, key: str, saved, asked) -> str:
    if key == "run" and isinstance(saved, dict) and isinstance(asked, dict):
        diff = sorted(k for k in asked if saved.get(k) != asked[k])
        return (f"{path} was trained with different settings ({', '.join(diff)}); "
                f"resume it with the same flags or choose another --out")
    return f"{path} belongs to a different request ({key}); choose another --out"


def train_run(out: Path, learner, scenario: Scenario, schedule: LearningRateSchedule, seed: int, resume: bool = False,
              checkpoint_every: int = 10, progress: bool = True, stop_after_updates: int | None = None,
              eval_every: int | None = None, log=None) -> dict:
    """Train `learner` (PPO, SAC or DDPG) into `out`, or continue the run there with `resume`
    (`train_loop` with one member whose state checkpoint is its own `checkpoint.msgpack`).
    `eval_every` (updates) flies the deterministic policy as it trains (evaluations.csv, best.msgpack);
    `stop_after_updates` ends early (for tests of resume). A resume with more steps than the run was
    started with extends it (train_loop)."""
    out = Path(out)
    meta = run_meta(learner.config, schedule, seed, scenario, learner.env, algo_name(learner))
    ckpt_path = out / ckpt.FILENAME
    if out.exists() and not out.is_dir():
        raise RunError(f"--out {out} is a file, not a run directory; choose another --out")
    if ckpt.exists(ckpt_path) and not resume:
        raise RunError(f"{out} already holds a run; pass --resume to continue it or choose another --out")
    if not ckpt.exists(ckpt_path) and resume and out.exists() and any(out.iterdir()):
        raise RunError(f"--resume: {out} has no {ckpt.FILENAME} to resume from")
    result = train_loop(learner, scenario, [Member(out, schedule, seed, meta)], ckpt_path, {"run": meta},
                        batched=False, checkpoint_every=checkpoint_every, eval_every=eval_every, progress=progress,
                        stop_after_updates=stop_after_updates, log=log)
    return {"out": str(out), "updates": result["updates"], "episodes": result["episodes"][0],
            "state": result["state"], "learner": learner, "wall_s": result["wall_s"], "best": result["best"][0],
            "evaluations": result["evaluations"][0]}


def train_ppo(out: Path, scenario: Scenario, config: PPOConfig, lr0: float, k: float, seed: int,
              resume: bool = False, checkpoint_every: int = 10, env: EscapeEnv | None = None,
              progress: bool = True, stop_after_updates: int | None = None, eval_every: int | None = None) -> dict:
    """Train one PPO agent into `out` (`train_run` with PPO)."""
    learner = PPO(config, env or EscapeEnv())
    return train_run(out, learner, scenario, LearningRateSchedule(jnp.float32(lr0), jnp.float32(k)), seed, resume=resume,
                     checkpoint_every=checkpoint_every, progress=progress, stop_after_updates=stop_after_updates,
                     eval_every=eval_every)


def randomized_env(out: Path, randomize: bool, resume: bool) -> EscapeEnv | None:
    """`evade train ppo --randomize`: the environment over the robustness Domain (None without it),
    recorded beside the run's checkpoint (randomization.json) so that loading and resuming rebuild it.
    A resume must agree with how the run was started (CheckpointError otherwise)."""
    from evade.environment.randomize import Domain
    from evade.learners.registry import DOMAIN_FILENAME, run_domain, write_run_domain

    out = Path(out)
    domain = Domain() if randomize else None
    recorded = run_domain(out)
    if ckpt.exists(out / ckpt.FILENAME):
        if resume and recorded != domain:
            how = "without --randomize" if recorded is None else "with --randomize"
            if recorded is not None and domain is not None:
                how = "over another randomisation domain (its randomization.json)"
            raise ckpt.CheckpointError(f"{out} was trained {how}; resume it the way it was started")
        return None if domain is None else EscapeEnv(domain=domain)
    others = [p for p in out.iterdir() if p.name != DOMAIN_FILENAME] if out.is_dir() else []
    if resume and others:
        return None if domain is None else EscapeEnv(domain=domain)  # train_run refuses it, by name
    if domain is None:
        (out / DOMAIN_FILENAME).unlink(missing_ok=True)  # left by a randomised start that never checkpointed
        return None
    write_run_domain(out, domain)
    return EscapeEnv(domain=domain)
