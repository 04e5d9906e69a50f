"""The paper's ES made robust (issue 15, part 3; docs/robustness.md): the elitist search of Tables 6-7
(perturb the best actor's weights, keep only improvements), with a fitness taken over a batch of
engagements of the robustness Domain instead of the one engagement of the paper.

The training engagements are `evade robustness --samples M --seed S`'s (the same draws), with a seed
that no held-out study uses (default 11; the studies of docs/robustness.md use 1 and 7). Each
generation flies its candidates, actor i = best + N(0, sigma^2) noise on every weight and bias of
the mean network (`es.perturb`, keyed by the generation and the index), through all M engagements
with the same observation noise (common random numbers), in one compiled call. A candidate's score
is escape-first, lexicographic: the number of the M engagements it escapes, then the mean over all M
of the residual velocity of its escapes (0 for a failure). The best candidate of a generation
replaces the best so far only when its score is higher (the paper's rule, "generation"), so the
score never falls and the training sample's escape count never drops.

With `resample_every` K > 0 the training engagements change every K generations: generations
(w K + 1)..(w + 1) K fly window w, engagements w M..(w + 1) M - 1 of `evade robustness --samples
(w + 1) M --seed S` (fresh engagements of the same seed, so still none of a held-out study's). When a
window opens, the best so far is scored again on it (`evade robustness`'s flight) and the
generations that follow must beat that score: the never-worse rule holds within a window, and a
perturbation that only fits one set of engagements is tested on the next. 0 (the default) keeps one
sample throughout, bit for bit the fixed-sample search.

Written to --out after every generation: `checkpoint.msgpack` (the best actor in the start's
checkpoint format, `meta["refined"]` holding the request, the generations done and the per-generation
record), `run.json`, `robust_es.csv`/`.md` (per generation: the best candidate's and the best-so-far's
escapes and mean velocity, accepted or not) and `robust_es.json`. A rerun of the same request resumes
after the last saved generation and continues bit for bit; another request in the same folder is
refused.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from evade.environment.randomize import Domain
from evade.experiments import robustness as rb
from evade.experiments.refine import save_refined, with_actor
from evade.experiments.tables import write_table
from evade.files import write_json
from evade.learners import checkpoint as ckpt
from evade.learners import es, flight
from evade.learners.registry import Agent, load_agent

METHOD = "robust_es"

HISTORY_COLUMNS = ("generation", "window", "candidate_escapes", "candidate_mean_velocity_mps", "accepted",
                   "best_escapes", "best_mean_velocity_mps", "wall_s")


class RobustESError(ValueError):
    """A request that cannot run, or a folder that holds another one."""


@dataclass(frozen=True)
class RobustESConfig:
    """The robust search's settings."""

    generations: int = 40
    """Generations to run in all (a rerun with more continues)."""
    candidates: int = 16
    """Candidates per generation."""
    sigma: float = 0.01
    """Standard deviation of the weight perturbation (Table 3's sigma read as a std, as `evade refine`)."""
    engagements: int = 64
    """Training engagements: those `evade robustness --samples M --seed S` flies."""
    sample_seed: int = 11
    """Seed of the training sample (hold out the seeds you judge on: 1 and 7 in docs/robustness.md)."""
    seed: int = 0
    """Seed of the perturbations."""
    resample_every: int = 0
    """Generations per training sample: every K generations the next M engagements of the seed's
    sample replace them and the best so far is scored again (module docstring); 0: one sample."""

    def __post_init__(self):
        for name in ("generations", "candidates", "engagements"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"{name} = {v!r} must be a positive integer")
        if not (isinstance(self.sigma, (int, float)) and np.isfinite(self.sigma) and self.sigma > 0):
            raise ValueError(f"sigma = {self.sigma!r} must be a positive number")
        r = self.resample_every
        if isinstance(r, bool) or not isinstance(r, int) or r < 0:
            raise ValueError(f"resample_every = {r!r} must be a whole number >= 0 (0: one training sample)")
        for name in ("sample_seed", "seed"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or not 0 <= v < 2 ** 31:
                raise ValueError(f"{name} = {v!r} must be a whole number in [0, 2^31)")

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        if not self.resample_every:  # the fixed-sample request of the searches made before the option
            del d["resample_every"]
        return d

    def window(self, generation: int) -> int:
        """The training sample's window that generation g (>= 1; 0 is the start) flies."""
        return (max(generation, 1) - 1) // self.resample_every if self.resample_every else 0

    def sample(self, env, env_params, window: int) -> rb.Engagements:
        """Window w's engagements: w M..(w + 1) M - 1 of the seed's sample."""
        m = self.engagements
        return rb.sample(env, env_params, (window + 1) * m, self.sample_seed, window * m, (window + 1) * m)


def better(a: tuple[int, float], b: tuple[int, float]) -> bool:
    """Whether score a = (escapes, mean velocity) beats b: more escapes, or as many and faster."""
    return a[0] > b[0] or (a[0] == b[0] and a[1] > b[1])


def scores(escaped, velocity_mps) -> tuple[np.ndarray, np.ndarray]:
    """Per candidate (rows) over the engagements (columns): the escapes, and the mean over all
    engagements of the residual velocity of the escapes (a failure counts 0). float64 sums of the
    float64 outcomes, so the score does not depend on the batch."""
    escaped = np.asarray(escaped, bool)
    v = np.where(escaped, np.asarray(velocity_mps, np.float64), 0.0)
    return escaped.sum(axis=1), v.mean(axis=1)


@partial(jax.jit, static_argnums=(0, 1, 9))
def fly_generation(learner, env, env_params, params, norm, batch: rb.Engagements, parent, key, std, n: int):
    """Candidates 0..n-1 of the generation keyed `key` (the parent actor perturbed) through every
    engagement of `batch`: (the candidates' actors and their outcomes, each with a leading candidate
    axis; the outcomes' second axis is the engagement's)."""
    keys = jax.vmap(jax.random.fold_in, in_axes=(0, None))(batch.keys, 3)  # as flight.fly_engagements

    def one(i):
        actor = es.perturb(parent, key, i, std)
        policy = flight.shared_policy(learner, {**params, "actor": actor}, norm)
        return actor, flight.fly(env, env_params, policy, batch.obs, batch.states, keys,
                                 env_params.engagement.max_steps)

    return jax.vmap(one)(jnp.arange(n))


def _score(agent: Agent, env, env_params, batch: rb.Engagements) -> tuple[int, float]:
    """An agent's score on a batch of engagements, flown as `evade robustness` flies it."""
    o = rb.fly(agent, env, env_params, batch)
    e, v = scores(o["escaped"][None], o["residual_velocity_mps"][None])
    return int(e[0]), float(v[0])


def _request(agent_path: Path, config: RobustESConfig) -> dict:
    return {"method": METHOD, "start": str(agent_path), **config.to_dict()}


def _same(a: dict, b: dict) -> bool:
    """The same search (generations aside: more of them continues it)."""
    return {k: v for k, v in a.items() if k != "generations"} == {k: v for k, v in b.items() if k != "generations"}


def _resume(out: Path, request: dict, start: Agent):
    """(the best actor, its score, the record) saved in out, or None for a fresh folder."""
    path = out / ckpt.FILENAME
    if not path.exists():
        if out.exists() and any(out.iterdir()):
            raise RobustESError(f"{out} is not empty and holds no robust search: give a new --out")
        return None
    try:
        saved = load_agent(path, start.scenario)
    except ckpt.CheckpointError as err:
        raise RobustESError(f"{out}: {err}") from err
    refined = saved.meta.get("refined") or {}
    if refined.get("method") != METHOD or not _same(refined.get("request", {}), request):
        raise RobustESError(f"{out} holds another search ({refined.get('request')}); give a new --out or the "
                            f"same request")
    record = [dict(r) for r in refined.get("record", [])]
    return saved.params["actor"], (int(refined["best_escapes"]), float(refined["best_mean_velocity_mps"])), record


def _windows(request: dict) -> str:
    k = request.get("resample_every", 0)
    return f", the next {request['engagements']} every {k} generations" if k else ""


def _write(out: Path, start: Agent, actor, request: dict, score, record: list[dict]) -> list[Path]:
    summary = {"method": METHOD, "request": request, "generations_done": len(record) - 1,
               "best_escapes": int(score[0]), "best_mean_velocity_mps": float(score[1]),
               "engagements": request["engagements"], "record": record}
    save_refined(out, start, actor, summary)
    rows = [tuple(r.get(c, 0) if c == "window" else r[c] for c in HISTORY_COLUMNS) for r in record]
    paths = list(write_table(out / "robust_es", HISTORY_COLUMNS, rows,
                             f"Robust ES from {request['start']}: {request['engagements']} engagements of seed "
                             f"{request['sample_seed']}{_windows(request)}, escapes then mean velocity "
                             f"(generation 0: the start)"))
    paths.append(write_json(out / "robust_es.json", {k: v for k, v in summary.items() if k != "record"}))
    return paths


def robust_es(out: Path, agent_path: str | Path, config: RobustESConfig = RobustESConfig(),
              log: Callable[[str], None] | None = None) -> dict:
    """Run (or resume) the robust search from the agent at agent_path into out. Returns the summary
    (the best score, the generations done, the record) and the written paths."""
    log = log or (lambda s: None)
    out = Path(out)
    try:
        start = load_agent(agent_path)
    except ckpt.CheckpointError as err:
        raise RobustESError(str(err)) from err
    if start.algo != "ppo":
        raise RobustESError(f"{agent_path}: a {start.algo} agent; the robust search refines PPO actors")
    request = _request(Path(agent_path), config)
    env, env_params = rb.environment(Domain(), start.scenario, start.learner.env.observation)
    std = es.std_from_sigma(config.sigma)
    resumed = _resume(out, request, start)
    if resumed is None:
        out.mkdir(parents=True, exist_ok=True)
        best = start.params["actor"]
        score = _score(start, env, env_params, config.sample(env, env_params, 0))
        record = [{"generation": 0, "window": 0, "candidate_escapes": score[0],
                   "candidate_mean_velocity_mps": score[1], "accepted": True, "best_escapes": score[0],
                   "best_mean_velocity_mps": score[1], "wall_s": 0.0}]
        paths = _write(out, start, best, request, score, record)
    else:
        best, score, record = resumed
        paths = []
        log(f"robust ES: resuming after generation {len(record) - 1} -> {out}")
    key0 = jax.random.PRNGKey(config.seed)
    t0 = time.time()
    first = len(record)
    window = record[-1].get("window", 0)
    batch = config.sample(env, env_params, window)
    for g in range(first, config.generations + 1):
        if config.window(g) != window:  # a fresh training sample: the best so far is scored on it first
            window = config.window(g)
            batch = config.sample(env, env_params, window)
            old, score = score, _score(with_actor(start, best), env, env_params, batch)
            log(f"robust ES generation {g}: window {window} (engagements {window * config.engagements}-"
                f"{(window + 1) * config.engagements - 1}); the best so far {old[0]}/{config.engagements} at "
                f"{old[1]:.2f} m/s there, {score[0]}/{config.engagements} at {score[1]:.2f} m/s here")
        actors, o = fly_generation(start.learner, env, env_params, start.params, start.obs_norm, batch, best,
                                   jax.random.fold_in(key0, g), std, config.candidates)
        o = jax.device_get(o)
        e, v = scores(o.escaped, o.residual_velocity_mps)
        i = max(range(config.candidates), key=lambda j: (int(e[j]), float(v[j]), -j))  # the first of the best
        cand = (int(e[i]), float(v[i]))
        accepted = better(cand, score)
        if accepted:
            best, score = jax.tree_util.tree_map(lambda x: x[i], actors), cand  # the actor flown
        done = g - first + 1
        wall = time.time() - t0
        record.append({"generation": g, "window": window, "candidate_escapes": cand[0],
                       "candidate_mean_velocity_mps": cand[1], "accepted": accepted, "best_escapes": score[0],
                       "best_mean_velocity_mps": score[1], "wall_s": round(wall, 2)})
        paths = _write(out, start, best, request, score, record)
        eta = wall / done * (config.generations - g)
        log(f"robust ES generation {g}/{config.generations}: best candidate {cand[0]}/{config.engagements} "
            f"escapes at {cand[1]:.2f} m/s mean, {'accepted' if accepted else 'kept'}; best {score[0]}/"
            f"{config.engagements}, {score[1]:.2f} m/s; {config.candidates * config.engagements * done / wall:.0f} "
            f"flights/s, ETA {eta:.0f} s")
    if not paths:
        paths = _write(out, start, best, request, score, record)
    return {"best_escapes": score[0], "best_mean_velocity_mps": score[1], "engagements": config.engagements,
            "generations_done": len(record) - 1, "record": record, "paths": paths,
            "agent": with_actor(start, best)}
