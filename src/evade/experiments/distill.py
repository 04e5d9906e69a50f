"""Distillation of the per-engagement optima into a closed-loop policy (issue 15, part 3;
docs/robustness.md): behaviour cloning of an `evade escapability` study's open-loop escapes.

Each escapable engagement of the study comes with the schedule of its best escape, one command per
step. Its rates, a_i = (c_i - c_{i-1}) / rate limit with c_{-1} the engagement's initial command,
are the environment's actions (a fraction of the rate limit per step), so flying them through the
randomised environment (`flight.replay`, the engagements and observation noise `evade robustness
--samples N --seed S` flies) re-flies the escape and yields what the agent would have seen on the way:
pairs (observation, expert action) over every step of every escape. The replay must escape where the
study did; an engagement whose replay does not (the study's 2 mm margin, flown by the environment's
step instead of the plain simulator) is left out and counted.

The start agent's actor (a PPO run: its network, its observation normaliser, which is kept) is then
fitted to those pairs by Adam on the mean squared error between its mean action and the expert's, in
minibatches over shuffled steps, every engagement's steps weighted alike (a long flight is not worth
more). The critic is untouched: PPO or the robust ES (`evade refine-robust --agent OUT`) can
fine-tune the result.

The expert is open loop and knows its engagement, the pursuer's N', b and lag among it; the policy
sees only its observation. What it learns is the average of the optima over what it cannot tell
apart, and the optima ride the capture radius (most within 1.5 m of it), so its errors fall on
either side. A study of a scenario that differs from the agent's only in a larger capture radius
(`evade escapability --scenario` with, e.g., `capture_radius_m = 35`) is accepted: its escapes keep
that much more distance, a margin for the policy's errors. (`--margin-m` is not such a margin: the
study still keeps the fastest iterate above R_c.)

DAgger-style relabelling (`dagger_rounds` > 0, `relabel`): the fitted policy flies the study's
engagements, the study's optimiser (`escapability.optimise_states`) finds the best escape from the
policy's state at each of `dagger_times_s` (with `dagger_margin_m`, one that keeps R_c + margin),
those continuations are flown after the policy's own first steps and labelled from there, and the
fit continues on all pairs; round after round.

Outputs in --out: `checkpoint.msgpack` (the start's checkpoint with the actor replaced,
`meta["refined"]` the request and the summary; rewritten after every DAgger round), `run.json`,
`request.json`, `relabel_roundK_studyI.npz` (a round's relabelled pairs), `distill.csv`/`.md` (the
loss per epoch and round) and `distill.json` (the summary: the data, the fit, the rounds, and the
distilled policy flown through the training engagements beside the expert). A rerun with the same
request returns the saved result, or, for an unfinished one, fits again (deterministically) and
reuses the rounds' relabelled pairs; another request in the same folder is refused.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from dataclasses import dataclass
from functools import partial
from pathlib import Path
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
import optax

from evade.engagement.schedule import Schedule, ScheduleError
from evade.environment.randomize import Domain
from evade.experiments import escapability as esc
from evade.experiments import robustness as rb
from evade.experiments.refine import save_refined, with_actor
from evade.experiments.tables import write_table
from evade.files import write_json
from evade.learners import checkpoint as ckpt
from evade.learners import flight
from evade.learners.networks import init_network
from evade.learners.registry import Agent, load_agent

METHOD = "distill"
LOSS_COLUMNS = ("epoch", "round", "loss", "wall_s")


class DistillError(ValueError):
    """A request that cannot run (a bad reference or start), or a folder that holds another one."""


@dataclass(frozen=True)
class DistillConfig:
    """The fit's settings."""

    epochs: int = 60
    """Passes over the expert's steps."""
    batch_size: int = 4096
    """Steps per Adam update (drawn without replacement within an epoch)."""
    learning_rate: float = 1e-3
    """Adam's step, cosine-decayed to a tenth over the fit."""
    seed: int = 0
    """Seed of the minibatches' shuffles (and of a fresh actor)."""
    fresh: bool = False
    """Start the fit from a freshly initialised actor (the learner's initialiser) instead of the start
    agent's weights; the network's shape and the observation normaliser are the start's either way."""
    dagger_rounds: int = 0
    """Rounds of DAgger-style relabelling after the fit (`relabel`): the policy flies the study's
    engagements, the optimiser finds the best escape from its state at each of dagger_times_s, those
    pairs join the data and the fit continues (epochs again); 0: behaviour cloning alone."""
    dagger_times_s: tuple[float, ...] = (2.0, 5.0)
    """The times of the policy's flights from which the relabelling optimises."""
    dagger_margin_m: float = 0.0
    """The relabelling's escapes keep this much more than the capture radius (the optimiser's escape
    test at R_c + margin): the optima from the policy's states otherwise ride R_c."""
    weights: tuple[float, ...] = ()
    """The reference studies' weights in the fit, one per --reference in their order (empty: 1 each):
    each escapable engagement of a study weighs its study's weight in all (e.g. a one-engagement study
    of the nominal engagement beside a sample of 256)."""

    def __post_init__(self):
        for name in ("epochs", "batch_size"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"{name} = {v!r} must be a positive integer")
        lr = self.learning_rate
        if isinstance(lr, bool) or not isinstance(lr, (int, float)) or not (math.isfinite(lr) and lr > 0):
            raise ValueError(f"learning_rate = {lr!r} must be a positive number")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or not 0 <= self.seed < 2 ** 31:
            raise ValueError(f"seed = {self.seed!r} must be a whole number in [0, 2^31)")
        r = self.dagger_rounds
        if isinstance(r, bool) or not isinstance(r, int) or r < 0:
            raise ValueError(f"dagger_rounds = {r!r} must be a whole number >= 0")
        times = self.dagger_times_s
        if not times or not all(isinstance(t, (int, float)) and not isinstance(t, bool) and math.isfinite(t) and t > 0
                                for t in times):
            raise ValueError(f"dagger_times_s = {times!r} must be one or more positive times (s)")
        m = self.dagger_margin_m
        if isinstance(m, bool) or not isinstance(m, (int, float)) or not (math.isfinite(m) and m >= 0):
            raise ValueError(f"dagger_margin_m = {m!r} must be a distance >= 0 (m)")
        if not all(isinstance(w, (int, float)) and not isinstance(w, bool) and math.isfinite(w) and w > 0
                   for w in self.weights):
            raise ValueError(f"weights = {self.weights!r} must be positive numbers, one per reference study")

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        if not self.dagger_rounds:  # behaviour cloning alone: the request of the runs before DAgger
            del d["dagger_rounds"], d["dagger_times_s"]
        if not self.dagger_margin_m:
            del d["dagger_margin_m"]
        if not self.weights:  # every study weighs 1: the request of the runs before weights
            del d["weights"]
        return d


def expert_actions(commands_rad: np.ndarray, initial_cmd_rad: np.ndarray, rate_limit_rad: float,
                   n_steps: int) -> np.ndarray:
    """The environment's actions (n_steps, 2) that fly a per-step command history (m, 2), the command
    in force over step i, from the initial command: each step's change over the rate limit, clipped
    to [-1, 1] (the degree files' rounding), and 0 (hold) after the history's end."""
    c = np.asarray(commands_rad, np.float64)
    if c.ndim != 2 or c.shape[1] != 2:
        raise DistillError(f"a command history must be (steps, 2), got {c.shape}")
    m = min(len(c), n_steps)
    prev = np.concatenate([np.asarray(initial_cmd_rad, np.float64)[None], c[:m - 1]])
    out = np.zeros((n_steps, 2))
    out[:m] = np.clip((c[:m] - prev) / rate_limit_rad, -1.0, 1.0)
    return out


def _commands(path: Path, scenario) -> np.ndarray:
    efv = scenario.config.efv
    try:
        s = Schedule.from_json(path, efv.alpha_limit_deg, efv.heel_limit_deg)
    except (ScheduleError, OSError) as err:
        raise DistillError(f"the reference's schedule {path}: {err}") from err
    steps = np.round(np.asarray(s.t_s) / scenario.config.simulation.dt_s).astype(int)
    if not np.array_equal(steps, np.arange(len(steps))):
        raise DistillError(f"the reference's schedule {path} is not one command per step from t = 0")
    return np.radians(np.stack([s.alpha_deg, s.heel_deg], axis=1))


def read_study(ref_dir: str | Path) -> tuple[dict, dict]:
    """(the study's request, its per-engagement columns) from an `evade escapability --out` folder."""
    ref_dir = Path(ref_dir)
    try:
        request = json.loads((ref_dir / "request.json").read_text())
    except (OSError, ValueError) as err:
        raise DistillError(f"--reference {ref_dir}: no readable request.json ({err}); give an `evade "
                           f"escapability --out` folder") from None
    try:
        columns = esc.read_reference(ref_dir)
    except esc.EscapabilityError as err:
        raise DistillError(str(err)) from None
    if len(columns["index"]) != request.get("samples"):
        raise DistillError(f"--reference {ref_dir}: {len(columns['index'])} engagements in escapability.csv, "
                           f"its request asks for {request.get('samples')} (an unfinished study: rerun it)")
    return request, columns


def _expert_radius(theirs, scenario, ref_dir: Path) -> float:
    """The study's capture radius, which may exceed the agent's (its escapes then keep that much
    more distance: a margin); every other setting of the two scenarios must agree."""
    mine = json.loads(json.dumps(scenario.config.to_dict()))
    try:
        radius = float(theirs["simulation"]["capture_radius_m"])
        mine_radius = mine["simulation"]["capture_radius_m"]
        rest = {**theirs, "simulation": {**theirs["simulation"], "capture_radius_m": mine_radius}}
    except (KeyError, TypeError, ValueError):
        raise DistillError(f"--reference {ref_dir}: its request's scenario is not readable") from None
    if rest != mine:
        raise DistillError(f"--reference {ref_dir}: its study is of another scenario than the agent's (only a larger "
                           f"capture radius may differ)")
    if radius < mine["simulation"]["capture_radius_m"]:
        raise DistillError(f"--reference {ref_dir}: its capture radius {radius:g} m is below the agent's "
                           f"{mine['simulation']['capture_radius_m']:g} m, so its escapes need not escape the agent's")
    return radius


@partial(jax.jit, static_argnums=(0,))
def _replay(env, env_params, batch: rb.Engagements, actions):
    keys = jax.vmap(jax.random.fold_in, in_axes=(0, None))(batch.keys, 3)  # as flight.fly_engagements
    return flight.replay(env, env_params, actions, batch.obs, batch.states, keys)


def _study(start: Agent, ref_dir: str | Path) -> dict:
    """A reference study's engagements as the agent flies them: the request's numbers, the columns,
    the environment, and the escapable engagements' batch (`chosen` their indices)."""
    request, columns = read_study(ref_dir)
    radius = _expert_radius(request.get("scenario"), start.scenario, ref_dir)
    try:
        domain = Domain.from_dict(request["domain"])
    except (KeyError, TypeError, ValueError) as err:
        raise DistillError(f"--reference {ref_dir}: its request's domain is not readable ({err})") from None
    samples, seed = int(request["samples"]), int(request["seed"])
    env, env_params = rb.environment(domain, start.scenario, start.learner.env.observation)
    chosen = np.flatnonzero(columns["escapable"])
    if chosen.size == 0:
        raise DistillError(f"--reference {ref_dir}: no escapable engagement to learn from")
    parts = [rb.sample(env, env_params, samples, seed, a, b) for a, b in rb.blocks(samples)]
    batch = jax.tree_util.tree_map(lambda *x: jnp.concatenate(x)[chosen], *parts)
    return {"dir": Path(ref_dir), "columns": columns, "capture_radius_m": radius, "domain": domain,
            "samples": samples, "seed": seed, "env": env, "env_params": env_params, "chosen": chosen, "batch": batch}


def _pairs(study: dict, batch: rb.Engagements, actions: np.ndarray, first: np.ndarray | None = None) -> dict:
    """The (observation, action) pairs of the given per-step actions (B, n, 2) flown through the
    study's engagements `batch`, from each row's step first[i] on (default 0) and only where the
    flight escapes; every row's pairs weigh 1 in all."""
    seen, live, o = jax.device_get(_replay(study["env"], study["env_params"], batch, jnp.asarray(actions)))
    escaped = np.asarray(o.escaped, bool)
    live = np.asarray(live, bool).T & escaped[:, None]  # (B, n)
    if first is not None:
        live &= np.arange(live.shape[1])[None, :] >= np.asarray(first)[:, None]
    steps = live.sum(axis=1)
    weights = np.where(live, 1.0 / np.maximum(steps, 1)[:, None], 0.0)
    sel = live.ravel()
    obs = np.asarray(seen).transpose(1, 0, 2).reshape(-1, seen.shape[-1])[sel]
    return {"obs": obs, "actions": actions.reshape(-1, 2)[sel], "weights": weights.ravel()[sel],
            "escaped": escaped, "outcome": o, "steps": int(sel.sum())}


def _summary_of(study: dict, pairs: dict, escapable: int, dv: np.ndarray) -> dict:
    o, escaped = pairs["outcome"], pairs["escaped"]
    return {"obs": pairs["obs"], "actions": pairs["actions"], "weights": pairs["weights"],
            "samples": study["samples"], "seed": study["seed"], "capture_radius_m": study["capture_radius_m"],
            "escapable": escapable, "kept": int(escaped.sum()), "steps": pairs["steps"],
            "expert_velocity_mps": float(np.asarray(o.residual_velocity_mps)[escaped].mean()) if escaped.any() else 0.0,
            "expert_distance_m": float(np.asarray(o.evasion_distance_m)[escaped].mean()) if escaped.any() else 0.0,
            "largest_speed_difference_mps": float(dv.max()) if dv.size else 0.0,
            "env": study["env"], "env_params": study["env_params"], "batch": study["batch"]}


def expert_data(start: Agent, ref_dir: str | Path, log: Callable[[str], None]) -> dict:
    """The expert's (observation, action) pairs on the study's escapable engagements: {"obs" (N, 8),
    "actions" (N, 2), "weights" (N,), the counts, the replays' outcomes}."""
    study = _study(start, ref_dir)
    columns, chosen, batch = study["columns"], study["chosen"], study["batch"]
    n_steps = int(max(columns["optimal_steps"][chosen])) + 1
    initial = np.asarray(batch.states.engagement.efv_cmd)
    rate = float(study["env_params"].engagement.efv_rate_limit_rad)
    actions = np.stack([expert_actions(_commands(Path(ref_dir) / columns["schedule"][i], start.scenario), initial[j],
                                       rate, n_steps) for j, i in enumerate(chosen)])
    pairs = _pairs(study, batch, actions)
    escaped = pairs["escaped"]
    dv = np.abs(np.asarray(pairs["outcome"].residual_velocity_mps) - columns["optimal_residual_velocity_mps"][chosen])
    dv = dv[escaped]
    log(f"distill: {chosen.size} escapable engagements of {study['samples']} (seed {study['seed']}, R_c "
        f"{study['capture_radius_m']:g} m); the environment re-flies {int(escaped.sum())} of their escapes (largest "
        f"speed difference {dv.max() if dv.size else 0:.2e} m/s)")
    data = _summary_of(study, pairs, int(chosen.size), dv)
    data["batch"] = jax.tree_util.tree_map(lambda x: x[escaped], batch)
    return data


@partial(jax.jit, static_argnums=(0, 1, 8))
def _record(learner, env, env_params, params, norm, keys, obs, states, n: int):
    keys = jax.vmap(jax.random.fold_in, in_axes=(0, None))(keys, 3)  # as flight.fly_engagements
    return flight.record(env, env_params, flight.shared_policy(learner, params, norm), obs, states, keys, n)


def relabel(start: Agent, actor, ref_dir: str | Path, times_s: tuple[float, ...], config: esc.EscapabilityConfig,
            log: Callable[[str], None], margin_m: float = 0.0) -> dict:
    """DAgger's relabelling: the policy (start with `actor`) flies the study's escapable
    engagements; from its state at each of `times_s` (where it is still flying) the optimiser finds
    the best escape from there on (`escapability.optimise_states`: the full pull-up from that state,
    the policy's own continuation as a warm start, random starts), and the pairs are the
    observations of the policy's flight up to that time followed by the optimum's, labelled from
    that time on; with `margin_m` the optimiser's escapes keep R_c + margin_m. `expert_data`'s form:
    the pairs of every continuation that escapes."""
    study = _study(start, ref_dir)
    env, env_params, batch = study["env"], study["env_params"], study["batch"]
    scenario, n = start.scenario, config.horizon_steps
    dt = scenario.config.simulation.dt_s
    params = {**start.params, "actor": actor}
    outcome, states = jax.device_get(_record(start.learner, env, env_params, params, start.obs_norm, batch.keys,
                                             batch.obs, batch.states, n))
    _, base, per_row_all, _ = rb.engagements(scenario, study["domain"], study["samples"], study["seed"], 0,
                                             study["samples"])
    per_row_all = jax.tree_util.tree_map(lambda x: np.asarray(x)[study["chosen"]], per_row_all)
    base = base._replace(capture_radius_m=base.capture_radius_m + margin_m)  # the optimiser's escape test
    cmds = np.asarray(states.efv_cmd)  # (n, B, 2): states[k] is after step k, its command in force over k
    ended = np.asarray(outcome.steps)
    rate = float(env_params.engagement.efv_rate_limit_rad)
    c0 = np.asarray(batch.states.engagement.efv_cmd)
    parts, tried, found, per_time = [], 0, 0, []
    for t_s in times_s:
        t = int(round(t_s / dt))
        rows = np.flatnonzero(ended > t + 1)  # still flying after step t
        if rows.size == 0 or t < 1:
            continue
        initial = jax.tree_util.tree_map(lambda x: np.asarray(x)[t - 1][rows], states)  # at step t
        own = np.concatenate([cmds[t:, rows], np.repeat(cmds[-1:, rows], t, axis=0)])  # the policy from t, held
        prev = np.concatenate([cmds[t - 1:t, rows], own[:-1]])
        warm = np.clip((own - prev) / rate, -1.0, 1.0).transpose(1, 0, 2)[:, None]  # (r, 1, n, 2)
        answers = []
        size = config.block_engagements
        for lo in range(0, rows.size, size):
            hi = min(lo + size, rows.size)
            pad = lambda x: np.concatenate([x[lo:hi], np.repeat(x[hi - 1:hi], size - (hi - lo), axis=0)])  # noqa: E731
            per_row = jax.tree_util.tree_map(lambda x: jnp.asarray(pad(x[rows])), per_row_all)
            init = jax.tree_util.tree_map(lambda x: jnp.asarray(pad(x)), initial)
            tb = time.time()
            answers.append(esc.optimise_states(scenario, base, per_row, init, np.arange(lo, lo + size) + 7919 * t,
                                               config, pad(warm), None, hi - lo))
            blocks_left = -(-(rows.size - hi) // size)
            took = time.time() - tb
            log(f"distill relabel at {t_s:g} s: states {lo}-{hi - 1} of {rows.size} optimised in {took:.0f} s, "
                f"{int(answers[-1]['escapable'].sum())} escapes found; ETA {blocks_left * took:.0f} s for this time")
        ok = np.concatenate([a["escapable"] for a in answers])
        schedules = [s for a in answers for s in a["schedules"]]
        tried, found = tried + rows.size, found + int(ok.sum())
        per_time.append({"t_s": t_s, "flying": int(rows.size), "found": int(ok.sum()),
                         "own_escapes": int(np.asarray(outcome.escaped)[rows].sum())})
        log(f"distill relabel at {t_s:g} s: {rows.size} flights still flying, an escape from there found for "
            f"{int(ok.sum())} (the policy's own continuation escapes {int(np.asarray(outcome.escaped)[rows].sum())})")
        keep = rows[ok]
        if keep.size == 0:
            continue
        m = max(t + len(s.t_s) for s in schedules if s is not None) + 1
        actions = np.zeros((keep.size, m, 2))
        for j, (row, sch) in enumerate(zip(keep, [s for s in schedules if s is not None])):
            later = np.radians(np.stack([sch.alpha_deg, sch.heel_deg], axis=1))
            history = np.concatenate([cmds[:t, row], later])
            actions[j] = expert_actions(history, c0[row], rate, m)
        sub = jax.tree_util.tree_map(lambda x: x[keep], batch)
        pairs = _pairs(study, sub, actions, np.full(keep.size, t))
        parts.append(pairs)
    if not parts:
        raise DistillError("the relabelling found no escape from any of the policy's states")
    joined = {k: np.concatenate([p[k] for p in parts]) for k in ("obs", "actions", "weights")}
    kept = sum(int(p["escaped"].sum()) for p in parts)
    v = np.concatenate([np.asarray(p["outcome"].residual_velocity_mps)[p["escaped"]] for p in parts])
    log(f"distill relabel: {kept} of {found} continuations re-flown to an escape ({tried} states tried)")
    return {**joined, "samples": study["samples"], "seed": study["seed"], "capture_radius_m": study["capture_radius_m"],
            "escapable": found, "kept": kept, "steps": int(len(joined["obs"])),
            "expert_velocity_mps": float(v.mean()) if v.size else 0.0, "expert_distance_m": 0.0,
            "largest_speed_difference_mps": 0.0, "env": env, "env_params": env_params, "batch": batch,
            "times": per_time}


def fit(learner, params: dict, norm, data: dict, config: DistillConfig, log: Callable[[str], None]):
    """The actor fitted to the expert's pairs (module docstring): (the actor, the loss per epoch)."""
    obs = jnp.asarray(data["obs"])
    target = jnp.asarray(data["actions"], jnp.float32)
    weight = jnp.asarray(data["weights"], jnp.float32)
    n = int(obs.shape[0])
    size = min(config.batch_size, n)
    per_epoch = n // size
    total = per_epoch * config.epochs
    sched = optax.cosine_decay_schedule(config.learning_rate, total, alpha=0.1)
    tx = optax.adam(sched)

    def loss_fn(actor, idx):
        mean, _, _ = learner.policy({**params, "actor": actor}, norm, obs[idx])
        err = jnp.sum((mean - target[idx]) ** 2, axis=-1)
        return jnp.sum(weight[idx] * err) / jnp.sum(weight[idx])

    @jax.jit
    def epoch(actor, opt_state, key):
        order = jax.random.permutation(key, n)[:per_epoch * size].reshape(per_epoch, size)

        def one(carry, idx):
            actor, opt_state = carry
            loss, grad = jax.value_and_grad(loss_fn)(actor, idx)
            updates, opt_state = tx.update(grad, opt_state, actor)
            return (optax.apply_updates(actor, updates), opt_state), loss

        (actor, opt_state), losses = jax.lax.scan(one, (actor, opt_state), order)
        return actor, opt_state, jnp.mean(losses)

    key = jax.random.PRNGKey(config.seed)
    if config.fresh:
        actor = init_network(learner.actor, jax.random.fold_in(key, 0), jnp.zeros((obs.shape[1],), jnp.float32))
    else:
        actor = params["actor"]
    opt_state = tx.init(actor)
    record, t0 = [], time.time()
    for e in range(1, config.epochs + 1):
        actor, opt_state, loss = epoch(actor, opt_state, jax.random.fold_in(key, e))
        record.append({"epoch": e, "loss": float(loss), "wall_s": round(time.time() - t0, 2)})
        if e == 1 or e % 10 == 0 or e == config.epochs:
            wall = time.time() - t0
            log(f"distill epoch {e}/{config.epochs}: loss {float(loss):.5f}, {e * per_epoch * size / wall:.0f} "
                f"steps/s, ETA {wall / e * (config.epochs - e):.0f} s")
    return actor, record


def _request(agent_path: Path, refs: list[Path], config: DistillConfig) -> dict:
    return {"method": METHOD, "start": str(agent_path), "reference": [str(r) for r in refs], **config.to_dict()}


PAIR_KEYS = ("obs", "actions", "weights")


def _relabelled(path: Path, start: Agent, actor, ref: Path, config: DistillConfig, log) -> dict:
    """`relabel`'s pairs, kept in `path` (NumPy .npz, no pickle) and read back by a rerun: a round's
    optimisation is the costly part, and the fits before it are deterministic."""
    if path.exists():
        with np.load(path, allow_pickle=False) as f:
            log(f"distill: relabelled pairs of {ref} read back from {path}")
            return {k: f[k] for k in f.files}
    d = relabel(start, actor, ref, config.dagger_times_s, esc.CONFIG, log, config.dagger_margin_m)
    kept = {**{k: d[k] for k in PAIR_KEYS}, "kept": np.asarray(d["kept"]), "found": np.asarray(d["escapable"])}
    tmp = path.with_suffix(".tmp.npz")
    np.savez(tmp, **kept)
    tmp.replace(path)
    return kept


def _joined(parts: list[dict], weights: tuple[float, ...], given: bool) -> dict:
    """Several studies' data as one fit's, each study's pairs times its weight (`given`: the weights
    were asked for, and the summary names them); the studies may be of different domains (each keeps
    its environment and engagements, `flights`, to be flown in)."""
    cat = lambda k: np.concatenate([p[k] for p in parts])  # noqa: E731
    kept = sum(p["kept"] for p in parts)
    return {"obs": cat("obs"), "actions": cat("actions"),
            "weights": np.concatenate([p["weights"] * w for p, w in zip(parts, weights)]), "kept": kept,
            "escapable": sum(p["escapable"] for p in parts), "steps": sum(p["steps"] for p in parts),
            "expert_velocity_mps": sum(p["expert_velocity_mps"] * p["kept"] for p in parts) / max(kept, 1),
            "expert_distance_m": sum(p["expert_distance_m"] * p["kept"] for p in parts) / max(kept, 1),
            "largest_speed_difference_mps": max(p["largest_speed_difference_mps"] for p in parts),
            "flights": [(p["env"], p["env_params"], p["batch"]) for p in parts],
            "studies": [{k: p[k] for k in ("samples", "seed", "capture_radius_m", "escapable", "kept")}
                        | ({"weight": w} if given else {}) for p, w in zip(parts, weights)]}


def _fly_all(start: Agent, actor, flights) -> dict:
    """The policy (start with `actor`) through every study's engagements: robustness.fly's columns,
    the studies' rows one after another."""
    parts = [rb.fly(with_actor(start, actor), env, env_params, batch) for env, env_params, batch in flights]
    return {k: np.concatenate([np.asarray(p[k]) for p in parts]) for k in parts[0]}


def distill(out: Path, agent_path: str | Path, refs: list[str | Path], config: DistillConfig = DistillConfig(),
            log: Callable[[str], None] | None = None) -> dict:
    """The start agent's actor distilled from the reference studies' escapes into out (module
    docstring). Returns the summary and the written paths."""
    log = log or (lambda s: None)
    out, refs = Path(out), [Path(r) for r in refs]
    if not refs:
        raise DistillError("no --reference study: give an `evade escapability --out` folder")
    request = _request(Path(agent_path), refs, config)
    summary_path = out / "distill.json"
    if summary_path.exists():
        saved = json.loads(summary_path.read_text())
        if saved.get("request") != request:
            raise DistillError(f"{out} holds another distillation ({saved.get('request')}); give a new --out "
                               f"or the same request")
        log(f"distill: {out} holds this distillation, done earlier")
        return {**saved, "paths": []}
    request_path = out / "request.json"
    if out.exists() and any(out.iterdir()):
        if not request_path.exists() or json.loads(request_path.read_text()) != request:
            raise DistillError(f"{out} is not empty and holds no distillation of this request: give a new --out")
        log(f"distill: {out} holds this distillation, unfinished: its relabelled pairs are reused")
    try:
        start = load_agent(agent_path)
    except ckpt.CheckpointError as err:
        raise DistillError(str(err)) from err
    if start.algo != "ppo":
        raise DistillError(f"{agent_path}: a {start.algo} agent; distillation fits PPO actors")
    if config.weights and len(config.weights) != len(refs):
        raise DistillError(f"--weights gives {len(config.weights)} weight(s) for {len(refs)} --reference "
                           f"stud{'y' if len(refs) == 1 else 'ies'}: one per study")
    weights = config.weights or (1.0,) * len(refs)
    t0 = time.time()
    data = _joined([expert_data(start, r, log) for r in refs], weights, bool(config.weights))
    if data["kept"] == 0:
        raise DistillError(f"--reference {', '.join(map(str, refs))}: the environment re-flies none of the escapes")
    out.mkdir(parents=True, exist_ok=True)  # the request is sound: from here on the folder holds it
    write_json(request_path, request)
    actor, record = fit(start.learner, start.params, start.obs_norm, data, config, log)
    for r in record:
        r["round"] = 0
    flights, rounds = data["flights"], []
    engagements = sum(len(batch.keys) for _, _, batch in flights)
    pairs = {k: [data[k]] for k in PAIR_KEYS}
    for k in range(1, config.dagger_rounds + 1):
        before = _fly_all(start, actor, flights)
        new = [_relabelled(out / f"relabel_round{k}_study{i}.npz", start, actor, ref, config, log)
               for i, ref in enumerate(refs)]
        for w, d in zip(weights, new):
            pairs["obs"].append(d["obs"])
            pairs["actions"].append(d["actions"])
            pairs["weights"].append(d["weights"] * w)
        rounds.append({"round": k, "escapes_before": int(np.sum(before["escaped"])),
                       "pairs": int(sum(len(x) for x in pairs["obs"])), "relabelled": sum(int(d["kept"]) for d in new)})
        actor, more = fit(start.learner, {**start.params, "actor": actor}, start.obs_norm,
                          {key: np.concatenate(pairs[key]) for key in PAIR_KEYS},
                          dataclasses.replace(config, fresh=False), log)
        record += [{**r, "epoch": r["epoch"] + k * config.epochs, "round": k} for r in more]
        save_refined(out, start, actor, {"method": METHOD, "request": request, "rounds": rounds, "done": False})
        log(f"distill DAgger round {k}/{config.dagger_rounds}: {rounds[-1]['relabelled']} continuations relabelled, "
            f"{rounds[-1]['pairs']} pairs in all; the policy escaped {rounds[-1]['escapes_before']} of "
            f"{engagements} training engagements before it")
    o = _fly_all(start, actor, flights)
    escaped = np.asarray(o["escaped"], bool)
    v = np.asarray(o["residual_velocity_mps"])
    summary = {"method": METHOD, "request": request, "studies": data["studies"], "escapable": data["escapable"],
               "expert_escapes_kept": data["kept"], "steps": data["steps"],
               "largest_speed_difference_mps": data["largest_speed_difference_mps"],
               "expert_velocity_mean_mps": data["expert_velocity_mps"],
               "expert_distance_mean_m": data["expert_distance_m"], "final_loss": record[-1]["loss"],
               "training_escapes": int(escaped.sum()),
               "training_velocity_mean_mps": float(v[escaped].mean()) if escaped.any() else math.nan,
               "dagger_rounds": rounds, "wall_s": round(time.time() - t0, 1)}
    log(f"distill: the policy escapes {summary['training_escapes']} of the {data['kept']} expert escapes it was "
        f"fitted on, at {summary['training_velocity_mean_mps']:.2f} m/s mean (the expert "
        f"{data['expert_velocity_mps']:.2f})")
    paths = [save_refined(out, start, actor, {**summary, "record": record})]
    paths += list(write_table(out / "distill", LOSS_COLUMNS, [tuple(r[c] for c in LOSS_COLUMNS) for r in record],
                              f"Distillation of {', '.join(map(str, refs))} into {agent_path}'s actor: the "
                              f"weighted mean squared action error per epoch"))
    paths.append(write_json(summary_path, summary))
    return {**summary, "paths": paths}
