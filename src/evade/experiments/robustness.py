"""Robustness of a trained policy (docs/robustness.md): its deterministic policy flown over a seeded
Monte Carlo sample of engagements drawn from a `randomize.Domain` (initial range, aspect and heading,
the EFV's altitude and speed, the PFV's navigation ratio N', gravity switch b and response lag, and
noise on what the agent observes), and over a range x aspect grid with the other factors nominal.

A sample is the randomised environment's own resets (`EscapeEnv(domain=...).reset`) from keys
`split(fold_in(PRNGKey(seed), SAMPLE_STREAM), n)`, a stream no training run draws from, so a seed is
held out from every training seed. All engagements of a sample fly in one vmapped, jitted call, each
in its own `lax.while_loop` to its end (finished ones wait, frozen, for the batch).

A sample or grid flies in blocks of BLOCK_ENGAGEMENTS, each a unit of work of
evade.experiments.distributed: one after another here (`--backend local`) or as Ray tasks on a cluster
(`--backend ray`), whose rows come back through Ray's object store and are written here, so the
cluster needs no shared filesystem for this study. Both backends fly the same blocks, so the same seed
gives the same rows bit for bit.

Outputs (atomic writes): `robustness.csv` (one row per engagement: what was drawn and the outcome),
`robustness_summary.{csv,md}`; for the grid `robustness_grid.csv`, `robustness_grid_summary.{csv,md}`
and `heatmap.png`; for several agents on one sample `robustness_compare.{csv,md}`.
"""

from __future__ import annotations

import csv
import io
import math
import re
from functools import partial
from pathlib import Path
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from evade.engagement import schedule as sched
from evade.engagement import simulate as sim
from evade.engagement.scenario import Scenario
from evade.engagement.schedule import Schedule
from evade.environment import randomize
from evade.environment.env import EnvParams, EscapeEnv
from evade.environment.randomize import Domain
from evade.learners import flight
from evade.learners.flight import evaluate_params
from evade.learners.registry import Agent, load_agent
from evade.experiments.distributed import Backend, BackendError, Unit, UnitError, backend_or_local
from evade.experiments.tables import atomic_write, write_table

SAMPLE_STREAM = 0x5EED
"""Folded into the seed's key before the sample's keys are split off (held out from training)."""
DEFAULT_SAMPLES = 256
DEFAULT_SEED = 1
BLOCK_ENGAGEMENTS = 4096
"""Engagements flown together in one compiled call: one unit of work on either backend. The size of a
batch changes its results in the last bits (XLA vectorises a batch by its size; about 1e-8 m in a
distance), so a larger sample or grid flies in blocks of this size on both backends alike. Every
preset's sample (<= 1024) and the default grid (143) are one block, as they were before blocks."""
GRID_SHAPE = (11, 13)
"""Ranges x aspects of the heatmap's grid: every 100 m of 1.5-2.5 km, every 5 deg of -30..30 deg."""

DRAWN_COLUMNS = ("index", "range_m", "aspect_deg", "heading_deg", "efv_altitude_m", "efv_speed_mps",
                 "closing_speed_mps", "nav_ratio", "gravity_compensation", "pfv_lag_s", "obs_noise_std")
"""The engagement's inputs in robustness.csv: the initial range, the EFV's altitude and speed and the
closing speed are measured on the drawn initial state; aspect and heading are the drawn rotations."""
COLUMNS = DRAWN_COLUMNS + sim.Outcome._fields


class RobustnessError(ValueError):
    """A robustness study cannot run as asked (a bad sample size or grid, agents that differ in scenario)."""


class Engagements(NamedTuple):
    """A batch of engagements to fly: per engagement its key (observation noise), first observation,
    randomised-environment state (initial engagement state and episode draw), and the geometry draw
    (randomize.FIELDS order, radians)."""

    keys: jnp.ndarray
    obs: jnp.ndarray
    states: object  # RandomizedEnvState, batched
    geometry: jnp.ndarray  # (n, 7)


def environment(domain: Domain, scenario, observation: str = "paper") -> tuple[EscapeEnv, EnvParams]:
    """The randomised environment over `domain` and its parameters; `observation` what the agent that
    flies it observes (its config's)."""
    env = EscapeEnv(domain=domain, observation=observation)
    return env, env.default_params(scenario)


def sample_keys(seed: int, n: int) -> jnp.ndarray:
    return jax.random.split(jax.random.fold_in(jax.random.PRNGKey(seed), SAMPLE_STREAM), n)


@partial(jax.jit, static_argnums=0)
def _grid_starts(env: EscapeEnv, keys, geometry, params: EnvParams):
    ep = params.engagement

    def one(key, x):
        eng = randomize.apply_geometry(ep, params.initial, x)
        return env.start(key, params, eng, randomize.nominal_episode(ep, params.episode))

    return jax.vmap(one)(keys, geometry)


def blocks(n: int, size: int | None = None) -> list[tuple[int, int]]:
    """The (first, end) engagement indices of the blocks (of BLOCK_ENGAGEMENTS) a batch of n flies in."""
    size = size or BLOCK_ENGAGEMENTS
    return [(lo, min(lo + size, n)) for lo in range(0, n, size)]


def sample(env: EscapeEnv, params: EnvParams, n: int, seed: int, lo: int = 0, hi: int | None = None) -> Engagements:
    """n engagements drawn from the environment's domain: its resets from the sample's keys; with
    lo, hi only engagements lo..hi-1 of them (a block)."""
    if n < 1:
        raise RobustnessError(f"--samples {n}: need at least one engagement")
    keys = sample_keys(seed, n)[lo:hi]
    obs, states = env.reset_batch(keys, params)
    geometry = jax.vmap(randomize.geometry_draw, in_axes=(0, None))(keys, params.randomization)
    return Engagements(keys, obs, states, geometry)


def grid_axes(domain: Domain, shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """The grid's ranges (m) and aspects (deg), each evenly over the domain's interval."""
    n_range, n_aspect = shape
    if n_range < 2 or n_aspect < 2:
        raise RobustnessError(f"grid {n_range}x{n_aspect}: need at least 2 ranges and 2 aspects")
    for name in ("range_m", "aspect_deg"):
        lo, hi = getattr(domain, name)
        if not hi > lo:
            raise RobustnessError(f"grid: the domain's {name} ({lo}, {hi}) has no width")
    return np.linspace(*domain.range_m, n_range), np.linspace(*domain.aspect_deg, n_aspect)


def grid(env: EscapeEnv, params: EnvParams, scenario, shape: tuple[int, int] = GRID_SHAPE, lo: int = 0,
         hi: int | None = None) -> Engagements:
    """The range x aspect grid (range-major), every other factor nominal: heading, altitude and speed
    unchanged, the calibrated pursuer (N', b, no lag) and no observation noise; with lo, hi only its
    engagements lo..hi-1 (a block)."""
    ranges_m, aspects_deg = grid_axes(env.domain, shape)
    d0 = scenario.config.initial.distance_m
    rr, aa = np.meshgrid(ranges_m, aspects_deg, indexing="ij")
    n = rr.size
    geometry = np.zeros((n, len(randomize.FIELDS)))
    geometry[:, randomize.FIELDS.index("range_delta_m")] = rr.ravel() - d0
    geometry[:, randomize.FIELDS.index("aspect_deg")] = np.radians(aa.ravel())
    geometry = jnp.asarray(geometry[lo:hi])
    keys = sample_keys(0, n)[lo:hi]
    obs, states = _grid_starts(env, keys, geometry, params)
    return Engagements(keys, obs, states, geometry)


def fly(agent: Agent, env: EscapeEnv, env_params: EnvParams, batch: Engagements) -> dict:
    """Fly the agent's deterministic policy through the batch: the outcomes as numpy arrays (the keys
    of `evade simulate --json`). Spread over the host's devices when the batch is large enough."""
    n = int(batch.keys.shape[0])
    keys, obs, states = sim.shard_batch((batch.keys, batch.obs, batch.states), n)
    o = flight.fly_engagements(agent.learner, env, env_params, agent.params, agent.obs_norm, keys, obs, states)
    return {k: np.asarray(v) for k, v in o._asdict().items()}


def drawn(env_params: EnvParams, batch: Engagements, first: int = 0) -> dict:
    """What each engagement of the batch was drawn with (DRAWN_COLUMNS), as numpy arrays; the batch's
    first engagement has index `first`."""
    eng = jax.device_get(batch.states.engagement)
    draw = jax.device_get(batch.states.episode)
    rel = np.asarray(eng.r_e) - np.asarray(eng.r_p)
    w = np.asarray(eng.v_e) - np.asarray(eng.v_p)
    d = np.linalg.norm(rel, axis=1)
    x = np.asarray(batch.geometry)
    return {
        "index": first + np.arange(len(d)),
        "range_m": d,
        "aspect_deg": np.degrees(x[:, randomize.FIELDS.index("aspect_deg")]),
        "heading_deg": np.degrees(x[:, randomize.FIELDS.index("heading_deg")]),
        "efv_altitude_m": np.linalg.norm(np.asarray(eng.r_e), axis=1) - float(env_params.engagement.earth_radius_m),
        "efv_speed_mps": np.linalg.norm(np.asarray(eng.v_e), axis=1),
        "closing_speed_mps": -np.sum(rel * w, axis=1) / d,
        "nav_ratio": np.asarray(draw.nav_ratio),
        "gravity_compensation": np.asarray(draw.gravity_compensation),
        "pfv_lag_s": np.asarray(draw.pfv_lag_s),
        "obs_noise_std": np.asarray(draw.obs_noise_std),
    }


def engagements(scenario: Scenario, domain: Domain, samples: int, seed: int, lo: int, hi: int):
    """Engagements lo..hi-1 of the robustness sample, as `evade robustness` flies them: (drawn
    columns, the scenario's EngagementParams, the fields each engagement's pursuer changes in them
    (`randomize.apply_episode`: per engagement, a leading axis), initial EngagementStates)."""
    env, params = environment(domain, scenario)
    # drawn in the robustness study's own blocks: a batch's size changes its draws in the last bits
    parts = [sample(env, params, samples, seed, a, b) for a, b in blocks(samples) if a < hi and b > lo]
    first = max(a for a, _ in blocks(samples) if a <= lo)
    batch = jax.tree_util.tree_map(lambda *x: jnp.concatenate(x)[lo - first:hi - first], *parts)
    base = params.engagement
    eng = jax.vmap(lambda d: randomize.apply_episode(base, d, params.episode, domain.lagged))(batch.states.episode)
    per_row = {}
    for name in base._fields:
        mine, theirs = getattr(base, name), getattr(eng, name)
        if theirs is None or mine is None:
            if theirs is not None:
                per_row[name] = theirs
        elif not jax.tree_util.tree_all(jax.tree_util.tree_map(lambda a, b: bool(jnp.all(a == b)), mine, theirs)):
            per_row[name] = theirs
    return drawn(params, batch, lo), base, per_row, batch.states.engagement


def schedule_robustness(scenario, schedule: Schedule, out_dir: Path | None, samples: int = DEFAULT_SAMPLES,
                        seed: int = DEFAULT_SEED, domain: Domain | None = None, title: str = "") -> dict:
    """An open-loop schedule (e.g. the full pull-up) flown by the plain simulator on each of the
    engagements `robustness` flies an agent on (the same draws: `engagements`), so that a manoeuvre is
    measured as a policy is, `--reference` included. Writes and returns what `robustness` does."""
    domain = domain or Domain()
    if samples < 1:
        raise RobustnessError(f"--samples {samples}: need at least one engagement")
    cs = schedule.to_numpy(scenario.config.simulation.dt_s)
    parts = []
    for lo, hi in blocks(samples):
        columns, base, per_row, initial = engagements(scenario, domain, samples, seed, lo, hi)
        n = hi - lo
        stacked = sched.CommandSchedule(*(np.broadcast_to(x, (n, *x.shape)) for x in cs))
        o = jax.device_get(sim.run_batch(sim.broadcast(base, n)._replace(**per_row), initial, stacked))
        parts.append({**columns, **{k: np.asarray(v) for k, v in zip(sim.Outcome._fields, o)}})
    columns = {k: np.concatenate([p[k] for p in parts]) for k in COLUMNS}
    return write_columns(columns, out_dir, "robustness", title or f"Robustness of an open-loop schedule: "
                                                                  f"{samples} engagements, seed {seed}")


def _cell(v) -> str:
    if isinstance(v, str):
        return v
    if isinstance(v, (bool, np.bool_)):
        return str(bool(v))
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    return "" if math.isnan(v) else repr(float(v))


def write_rows(path: Path, columns: dict, names: tuple[str, ...] = COLUMNS) -> Path:
    """One CSV row per engagement (the columns `names`), full precision (repr; an empty cell for NaN),
    atomically."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(names)
    n = len(columns["index"])
    for i in range(n):
        w.writerow([_cell(columns[c][i]) for c in names])
    return atomic_write(path, buf.getvalue())


def wilson_interval(k: int, n: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """The Wilson score interval of a binomial proportion k/n (95% by default)."""
    if n == 0:
        return (math.nan, math.nan)
    p = k / n
    den = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / den
    half = z * math.sqrt(p * (1.0 - p) / n + z * z / (4 * n * n)) / den
    return (max(0.0, centre - half), min(1.0, centre + half))


SUMMARY_KEYS = ("engagements", "escapes", "escape_rate", "escape_rate_ci95_low", "escape_rate_ci95_high",
                "captures", "crashes", "truncated",
                "residual_velocity_mean_mps", "residual_velocity_median_mps", "residual_velocity_p10_mps",
                "residual_velocity_p90_mps",
                "evasion_distance_min_m", "evasion_distance_p10_m", "evasion_distance_median_m",
                "evasion_distance_p90_m")
"""Residual velocities are over the escapes only; evasion distances over every engagement."""


def summarize(outcomes: dict) -> dict:
    escaped = np.asarray(outcomes["escaped"], bool)
    crashed = np.asarray(outcomes["crashed"], bool)
    n, k = int(escaped.size), int(escaped.sum())
    v = np.asarray(outcomes["residual_velocity_mps"], float)[escaped]
    d = np.asarray(outcomes["evasion_distance_m"], float)
    lo, hi = wilson_interval(k, n)
    q = (lambda a, p: float(np.percentile(a, p)) if a.size else math.nan)  # noqa: E731
    return {
        "engagements": n, "escapes": k, "escape_rate": k / n if n else math.nan,
        "escape_rate_ci95_low": lo, "escape_rate_ci95_high": hi,
        "captures": int((~escaped & ~crashed).sum()), "crashes": int(crashed.sum()),
        "truncated": int(np.asarray(outcomes["truncated"], bool).sum()),
        "residual_velocity_mean_mps": float(v.mean()) if v.size else math.nan,
        "residual_velocity_median_mps": q(v, 50), "residual_velocity_p10_mps": q(v, 10),
        "residual_velocity_p90_mps": q(v, 90),
        "evasion_distance_min_m": float(d.min()) if d.size else math.nan,
        "evasion_distance_p10_m": q(d, 10), "evasion_distance_median_m": q(d, 50), "evasion_distance_p90_m": q(d, 90),
    }


def _write_summary(stem: Path, summary: dict, title: str) -> list[Path]:
    rows = [(k, summary[k]) for k in SUMMARY_KEYS]
    return list(write_table(stem, ("quantity", "value"), rows, title=title))


def _agent(agent: Agent | str | Path) -> Agent:
    return agent if isinstance(agent, Agent) else load_agent(agent)


def fly_block(agent: Agent, domain: Domain, lo: int, hi: int, samples: int = 0, seed: int = DEFAULT_SEED,
              shape: tuple[int, int] | None = None) -> dict:
    """A unit of work: engagements lo..hi-1 of the sample (`samples`, `seed`) or, with `shape`, of the
    grid, flown by the agent; their columns of robustness.csv (DRAWN_COLUMNS and the outcome), as
    numpy arrays."""
    env, params = environment(domain, agent.scenario, agent.learner.env.observation)
    batch = (grid(env, params, agent.scenario, shape, lo, hi) if shape is not None
             else sample(env, params, samples, seed, lo, hi))
    return {**drawn(params, batch, lo), **fly(agent, env, params, batch)}


def _units(agent: Agent, domain: Domain, n: int, label: str, **what) -> list[Unit]:
    """The blocks of n engagements (`what`: samples and seed, or shape) as units of work."""
    return [Unit(f"{label}: engagements {lo}-{hi - 1}", fly_block,
                 {"agent": agent, "domain": domain, "lo": lo, "hi": hi, **what}, gpu=True)
            for lo, hi in blocks(n)]


def _fly(backend: Backend | None, studies: list[list[Unit]], log) -> list[dict]:
    """Every study's blocks on the backend at once; each study's columns, its blocks joined in order."""
    try:
        results = backend_or_local(backend).run([u for units in studies for u in units], log=log)
    except (UnitError, BackendError) as err:
        raise RobustnessError(str(err)) from err
    out, i = [], 0
    for units in studies:
        mine, i = results[i:i + len(units)], i + len(units)
        out.append({k: np.concatenate([r[k] for r in mine]) for k in mine[0]})
    return out


def write_columns(columns: dict, out_dir: Path | None, stem: str, title: str,
                  names: tuple[str, ...] = COLUMNS) -> dict:
    """The flown columns: <stem>.csv (a row per engagement, the columns `names`) and
    <stem>_summary.{csv,md} into out_dir (None: write nothing)."""
    outcomes = {k: columns[k] for k in sim.Outcome._fields}
    summary = summarize(outcomes)
    paths = []
    if out_dir is not None:
        paths.append(write_rows(Path(out_dir) / f"{stem}.csv", columns, names))
        paths += _write_summary(Path(out_dir) / f"{stem}_summary", summary, title)
    return {"summary": summary, "rows": columns, "outcomes": outcomes, "paths": paths}


def robustness(agent: Agent | str | Path, out_dir: Path | None, samples: int = DEFAULT_SAMPLES,
               seed: int = DEFAULT_SEED, domain: Domain | None = None,
               log: Callable[[str], None] | None = None, backend: Backend | None = None) -> dict:
    """Fly the agent over `samples` engagements drawn from `domain` (the study's default Domain) with
    `seed`; write robustness.csv and robustness_summary.{csv,md} into out_dir (None: write nothing).
    Its blocks run on `backend` (None: here). Returns {"summary", "rows" (column arrays), "outcomes",
    "paths"}."""
    agent = _agent(agent)
    if samples < 1:
        raise RobustnessError(f"--samples {samples}: need at least one engagement")
    if log:
        log(f"flying {samples} engagements (seed {seed}) with {agent.path}")
    (columns,) = _fly(backend, [_units(agent, domain or Domain(), samples, str(agent.path), samples=samples,
                                       seed=seed)], log)
    return write_columns(columns, out_dir, "robustness",
                         f"Robustness of {agent.path}: {samples} engagements, seed {seed}")


def robustness_grid(agent: Agent | str | Path, out_dir: Path | None, shape: tuple[int, int] = GRID_SHAPE,
                    domain: Domain | None = None, log: Callable[[str], None] | None = None,
                    backend: Backend | None = None) -> dict:
    """Fly the agent over the range x aspect grid (other factors nominal); write robustness_grid.csv,
    robustness_grid_summary.{csv,md} and heatmap.png into out_dir (None: write nothing). Its blocks
    run on `backend` (None: here)."""
    agent = _agent(agent)
    domain = domain or Domain()
    ranges_m, aspects_deg = grid_axes(domain, shape)
    if log:
        log(f"flying the {shape[0]}x{shape[1]} range x aspect grid with {agent.path}")
    (columns,) = _fly(backend, [_units(agent, domain, shape[0] * shape[1], str(agent.path), shape=tuple(shape))], log)
    result = write_columns(columns, out_dir, "robustness_grid",
                           f"Robustness grid of {agent.path}: {shape[0]} ranges x {shape[1]} aspects")
    outcomes, paths = result["outcomes"], result["paths"]
    if out_dir is not None:
        out_dir = Path(out_dir)
        distance = outcomes["evasion_distance_m"].reshape(shape)
        crashed = outcomes["crashed"].reshape(shape)
        from evade.experiments.figures import plot_heatmap

        paths.append(plot_heatmap(out_dir / "heatmap.png", ranges_m, aspects_deg, distance, crashed,
                                  agent.scenario.config.simulation.capture_radius_m,
                                  f"evasion distance, {agent.path.parent.name} (other factors nominal)"))
    return {**result, "ranges_m": ranges_m, "aspects_deg": aspects_deg}


COMPARE_KEYS = ("label", "agent", "trained_over", "nominal_escaped", "nominal_evasion_distance_m",
                "nominal_residual_velocity_mps") + SUMMARY_KEYS


def safe_label(label: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", label) or "agent"


def compare_robustness(out_dir: Path, agents: dict[str, str | Path | Agent], samples: int = DEFAULT_SAMPLES,
                       seed: int = DEFAULT_SEED, domain: Domain | None = None,
                       log: Callable[[str], None] | None = None, backend: Backend | None = None) -> dict:
    """Every agent on the same held-out sample (`seed`; pick one that no agent trained with): writes
    robustness_compare.{csv,md} (escape rate and residual-velocity statistics per agent, and its
    outcome on the nominal engagement) and each agent's rows in out_dir/<label>/robustness.csv. All
    agents' blocks run on `backend` together (None: here, one after another)."""
    if not agents:
        raise RobustnessError("compare: no agents given")
    loaded = {label: _agent(a) for label, a in agents.items()}
    scenarios = {label: a.scenario.config for label, a in loaded.items()}
    first = next(iter(scenarios.values()))
    differ = [label for label, cfg in scenarios.items() if cfg != first]
    if differ:
        raise RobustnessError(f"compare: agents {', '.join(differ)} were trained on another scenario than "
                              f"{next(iter(scenarios))}; one sample cannot serve them all")
    if samples < 1:
        raise RobustnessError(f"--samples {samples}: need at least one engagement")
    out_dir = Path(out_dir)
    for agent in loaded.values():
        if log:
            log(f"flying {samples} engagements (seed {seed}) with {agent.path}")
    flown = _fly(backend, [_units(agent, domain or Domain(), samples, label, samples=samples, seed=seed)
                           for label, agent in loaded.items()], log)
    results, table = {}, []
    for (label, agent), columns in zip(loaded.items(), flown):
        r = write_columns(columns, out_dir / safe_label(label), "robustness",
                          f"Robustness of {agent.path}: {samples} engagements, seed {seed}")
        nominal = evaluate_params(agent.learner, agent.scenario, agent.params, agent.obs_norm)
        s = r["summary"]
        row = {"label": label, "agent": str(agent.path),
               "trained_over": "nominal" if agent.domain is None else "domain",
               "nominal_escaped": nominal["escaped"], "nominal_evasion_distance_m": nominal["evasion_distance_m"],
               "nominal_residual_velocity_mps": nominal["residual_velocity_mps"], **s}
        results[label] = {**r, "nominal": nominal, "row": row}
        table.append(row)
        if log:
            log(f"[{label}] escape rate {s['escape_rate']:.3f} ({s['escapes']}/{s['engagements']}), "
                f"residual median {s['residual_velocity_median_mps']:.2f} m/s")
    paths = list(write_table(out_dir / "robustness_compare", COMPARE_KEYS, [[r[k] for k in COMPARE_KEYS] for r in table],
                             title=f"Robustness: {len(table)} agents on the same {samples} engagements (seed {seed})"))
    return {"rows": table, "results": results, "paths": paths}
