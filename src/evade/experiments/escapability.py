"""The per-engagement reference of a robustness sample (issue 15, part 1; docs/robustness.md): for each
engagement that `evade robustness --samples N --seed S` flies (the same draws, bit for bit), the best
open-loop escape the optimiser finds, that is whether it can be escaped at all and the largest
residual velocity with the evasion distance above the capture radius.

Every engagement gets `config.starts` starts: the full pull-up from t_0 (alpha at the full rate to its
limit, heel held: the manoeuvre an engineer would try first), then each `--warm-start` schedule's
per-step rates (e.g. the nominal engagement's best known optimum), then random starts
(`optimize.random_starts`, seed `config.seed`, a key per engagement). The starts of a block of
engagements are flown and differentiated as one batch, each row in its own engagement
(`optimize.loss_and_grad_rows`), by the nominal optimiser's coarse-to-fine projected Adam with the
augmented Lagrangian (`optimize.descend`; no polish). The answer of an engagement is the best
feasible iterate of its starts, written as a per-step schedule and re-flown by the plain simulator in
that engagement, whose numbers are the ones reported (`EscapabilityError` if the two flights
disagree). So an engagement called escapable comes with a flown escape; one called not escapable is
one that no start escaped, a lower bound like every local method's: `largest_evasion_distance_m` is
the largest evasion distance of any flight the search made (ended, not crashed).

Blocks of `config.block_engagements` (64) engagements are written as they finish (blocks/*.json) and
reused when the same command is run again with the same --out; a different request is refused.

Outputs: `escapability.csv` (per engagement: what was drawn, `escapable`, the largest evasion distance,
the optimum's outcome and its schedule file under schedules/), `escapability_summary.{csv,md}` and
`escapability.json` (the request and the summary).
"""

from __future__ import annotations

import dataclasses
import csv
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

from evade.engagement import optimize as opt
from evade.engagement import schedule as sched
from evade.engagement import simulate as sim
from evade.engagement.scenario import Scenario
from evade.engagement.schedule import Schedule, from_commands
from evade.environment.randomize import Domain
from evade.experiments import robustness as rb
from evade.experiments.robustness import engagements
from evade.experiments.optimum import reproduces, warm_start_rates
from evade.experiments.tables import write_table
from evade.files import write_json

@dataclass(frozen=True)
class EscapabilityConfig(opt.OptimizeConfig):
    """The study's settings: OptimizeConfig's, with defaults chosen to fit 256 engagements in 15
    minutes on a 2-core machine (4 starts x 20 gradients per engagement; 20 + 10 iterations took
    about 19 minutes, measured; the cost measured is in docs/robustness.md). `seed` seeds the random
    starts."""

    starts: int = 4
    """Starts per engagement: the full pull-up, the warm starts, then random ones."""
    horizon_steps: int = 2400
    """Steps flown per engagement (24 s): the sample's longest ranges escape later than the nominal
    engagement's 18 s; an iterate still open at the horizon counts as infeasible."""
    block_steps: tuple[int, ...] = (100, 25)
    """The coarse-to-fine control grid: rates are held over blocks of this many steps, level by level."""
    iterations: tuple[int, ...] = (12, 6)
    """Adam iterations per level."""
    learning_rate: tuple[float, ...] = (0.08, 0.04)
    """Adam's step per level, cosine-decayed to a tenth within each level."""
    polish_rounds: int = 0
    """The study has no polish (it must be 0)."""
    block_engagements: int = 64
    """Engagements optimised together (x starts = the rows of one compiled gradient), one file each."""

    def __post_init__(self):
        super().__post_init__()
        if self.polish_rounds != 0:
            raise ValueError(f"polish_rounds = {self.polish_rounds}: the escapability study has no polish (0)")
        b = self.block_engagements
        if not isinstance(b, int) or isinstance(b, bool) or b < 1:
            raise ValueError(f"block_engagements = {b!r} must be an integer >= 1")


CONFIG = EscapabilityConfig()
COLUMNS = rb.DRAWN_COLUMNS + ("escapable", "largest_evasion_distance_m", "optimal_residual_velocity_mps",
                              "optimal_evasion_distance_m", "optimal_time_s", "optimal_steps", "schedule")


class EscapabilityError(ValueError):
    """The study cannot run as asked (a bad sample size, a different study in --out, a bad warm start),
    or the plain simulator does not reproduce an answer."""


def _rows(tree, starts: int):
    """Each engagement's leaves repeated once per start (engagement-major)."""
    return jax.tree_util.tree_map(lambda x: jnp.repeat(x, starts, axis=0), tree)


def full_pull_rates(horizon_steps: int) -> np.ndarray:
    """Alpha at the full rate from t_0 (the range clip holds it at its limit), heel held."""
    rates = np.zeros((horizon_steps, 2))
    rates[:, 0] = 1.0
    return rates


def schedule_rates(scenario: Scenario, schedule: Schedule, horizon_steps: int) -> np.ndarray:
    """A schedule's per-step rates in the scenario's engagement (its flight's commands, as
    `optimum.warm_start_rates`); they are applied unchanged to every engagement of the sample."""
    return warm_start_rates(scenario, sim.fly(scenario, schedule), horizon_steps)


@partial(jax.jit, static_argnames=("n",))
def _command_histories(params, per_row, initial, rates, n: int):
    """Each row's commands (n, 2) under its rates, in its own engagement."""
    return jax.vmap(lambda row, s0, r: opt.command_history(params._replace(**row), s0, r[:n]))(per_row, initial, rates)


def optimise_block(scenario: Scenario, domain: Domain, samples: int, seed: int, lo: int, hi: int,
                   config: EscapabilityConfig = CONFIG, warm: np.ndarray | None = None,
                   log: Callable[[str], None] | None = None) -> dict:
    """Engagements lo..hi-1: their drawn columns, the largest evasion distance found, and for each
    escapable one the optimum as the plain simulator flies it (with its Schedule). A block shorter
    than config.block_engagements is padded with copies of its last engagement, so that every block
    runs the same compiled programs."""
    drawn, base, per_row, initial = engagements(scenario, domain, samples, seed, lo, hi)
    real, e = hi - lo, config.block_engagements
    pad = lambda x: jnp.concatenate([x, jnp.repeat(x[-1:], e - real, axis=0)])  # noqa: E731
    per_row, initial = jax.tree_util.tree_map(pad, (per_row, initial))
    fixed = None if warm is None else np.broadcast_to(warm, (e, *np.shape(warm)))
    out = optimise_states(scenario, base, per_row, initial, np.arange(lo, lo + e), config, fixed, log, real)
    return {**{k: np.asarray(x) for k, x in drawn.items()}, **out}


def optimise_states(scenario: Scenario, base, per_row: dict, initial, start_ids: np.ndarray,
                    config: EscapabilityConfig = CONFIG, warm: np.ndarray | None = None,
                    log: Callable[[str], None] | None = None, real: int | None = None) -> dict:
    """The best open-loop escape from each of a batch of engagement states (any step of a flight,
    not only t_0), each in its own engagement (`per_row`): the starts are the full pull-up from the
    state, then warm[i] (engagement i's own warm starts, (e, w, n, 2) per-step rates) and random ones
    keyed by start_ids[i]. The first `real` engagements are answered (the rest pad a block). Returns
    {"escapable", "largest_evasion_distance_m", "optimal_*", "schedules"}: each schedule is the
    command history from the state on, its outcome the plain simulator's from that state."""
    e = len(start_ids)
    real = e if real is None else real
    s, n = config.starts, config.horizon_steps
    keys = jax.vmap(lambda i: jax.random.fold_in(jax.random.PRNGKey(config.seed), i))(jnp.asarray(start_ids))
    full = np.array(jax.vmap(lambda k: opt.random_starts(k, s, n))(keys))  # (e, s, n, 2)
    full[:, 0] = full_pull_rates(n)
    if warm is not None:
        w = min(np.shape(warm)[1], s - 1)
        full[:, 1:1 + w] = np.asarray(warm)[:, :w]
    full = jnp.asarray(full.reshape(e * s, n, 2))
    p_rows, s0_rows = _rows(per_row, s), _rows(initial, s)
    problem = opt.problem_of(base, config)
    best = opt.Best(e * s, n)
    d_max = np.full(e * s, -np.inf)

    def offer_distance(f):
        f = jax.device_get(f)
        valid = np.asarray(f.ended) & ~np.asarray(f.crashed)
        np.maximum(d_max, np.where(valid, np.asarray(f.evasion_distance_m), -np.inf), out=d_max)

    first = opt.fly_rates_rows(base, p_rows, s0_rows, full, segment_steps=config.segment_steps)
    best.update(problem, full, first)  # the starts as they are: a warm start is never lost
    offer_distance(first)

    def grad_fn(rates, lam):
        g, f = opt.loss_and_grad_rows(base, p_rows, s0_rows, problem, rates, lam, segment_steps=config.segment_steps)
        offer_distance(f)
        return g, f

    opt.descend(grad_fn, problem, full, best, config, log)
    v = best.v.reshape(e, s)[:real]
    top = np.argmax(v, axis=1)
    escapable = np.isfinite(v.max(axis=1))
    out = {"escapable": escapable, "largest_evasion_distance_m": d_max.reshape(e, s)[:real].max(axis=1)}
    # every engagement of the block (the padding too) through the same shapes: one compile per study
    rows = np.pad(np.arange(real) * s + top, (0, e - real), mode="edge")
    steps = np.array([best.flight[r]["steps"] if ok else 0 for r, ok in zip(rows, escapable)])
    first_step = np.asarray(initial.step)[:real]
    cmds = np.asarray(_command_histories(base, *jax.tree_util.tree_map(lambda x: x[rows], (p_rows, s0_rows)),
                                         jnp.asarray(best.rates[rows]), n=n))
    cfg = scenario.config
    dt = cfg.simulation.dt_s
    schedules = [_from_step(from_commands(cmds[i, :steps[i] - first_step[i]], dt, cfg.efv.alpha_limit_deg,
                                          cfg.efv.heel_limit_deg), int(first_step[i]), dt)
                 if escapable[i] else None for i in range(real)]
    flown = _replay(scenario, base, per_row, initial, schedules + [None] * (e - real), n)[:real]
    for i in np.flatnonzero(escapable):
        o, f = flown[i], best.flight[rows[i]]
        if not reproduces(o, f):
            raise EscapabilityError(f"engagement {start_ids[i]}: the plain simulator does not reproduce the "
                                    f"optimiser's answer: {o} vs {f}")
    nan = np.full(real, np.nan)
    for key, col in (("residual_velocity_mps", "optimal_residual_velocity_mps"),
                     ("evasion_distance_m", "optimal_evasion_distance_m"), ("time_s", "optimal_time_s")):
        out[col] = np.where(escapable, [o[key] if o else math.nan for o in flown], nan)
    out["optimal_steps"] = np.where(escapable, [o["steps"] if o else 0 for o in flown], 0)
    out["schedules"] = schedules
    return out


def _from_step(schedule: Schedule, first: int, dt_s: float) -> Schedule:
    """A schedule of one target per step from step `first` on (the simulator switches by the state's
    step count); the schedule itself from step 0."""
    if first == 0:
        return schedule
    return dataclasses.replace(schedule, t_s=tuple(round((first + i) * dt_s, 9) for i in range(len(schedule.t_s))))


def _replay(scenario: Scenario, base, per_row: dict, initial, schedules: list[Schedule | None],
            slots: int) -> list[dict | None]:
    """The plain simulator's outcome of each schedule in its own engagement (None where none)."""
    params = sim.broadcast(base, len(schedules))._replace(**per_row)
    dt = scenario.config.simulation.dt_s
    hold = sched.pad_numpy(sched.CommandSchedule(*(np.asarray(x) for x in sched.hold())), slots)
    stacked = [s.to_numpy(dt, slots) if s is not None else hold for s in schedules]
    cs = sched.CommandSchedule(*(np.stack(col) for col in zip(*stacked)))
    o = jax.device_get(sim.run_batch(params, initial, cs))
    return [sim.outcome_dict(sim.Outcome(*(np.asarray(x)[i] for x in o))) if s is not None else None
            for i, s in enumerate(schedules)]


def _request(scenario: Scenario, domain: Domain, samples: int, seed: int, config: EscapabilityConfig,
             warm: list[Schedule]) -> dict:
    return {"samples": samples, "seed": seed, "scenario": scenario.config.to_dict(),
            "domain": domain.to_dict(), "config": dataclasses.asdict(config), "warm_starts": [w.to_dict() for w in warm]}


def _block_json(block: dict, lo: int) -> dict:
    cols = {k: np.asarray(v).tolist() for k, v in block.items() if k != "schedules"}
    files = [f"schedules/e{lo + i:05d}.json" if s is not None else "" for i, s in enumerate(block["schedules"])]
    return {**cols, "schedule": files}


def summarize(columns: dict) -> dict:
    """The study's headline numbers (the keys `evade escapability --json` prints)."""
    esc = np.asarray(columns["escapable"], bool)
    v = np.asarray(columns["optimal_residual_velocity_mps"], float)[esc]
    n = int(esc.size)
    return {"engagements": n, "escapable": int(esc.sum()), "escapable_rate": float(esc.mean()) if n else math.nan,
            "optimal_residual_velocity_mean_mps": float(v.mean()) if v.size else math.nan,
            "optimal_residual_velocity_median_mps": float(np.median(v)) if v.size else math.nan,
            "largest_evasion_distance_median_m": float(np.median(columns["largest_evasion_distance_m"]))
            if n else math.nan}


def escapability(scenario: Scenario, out_dir: Path, samples: int = rb.DEFAULT_SAMPLES, seed: int = rb.DEFAULT_SEED,
                 domain: Domain | None = None, config: EscapabilityConfig = CONFIG,
                 warm_starts: list[Schedule] | None = None, log: Callable[[str], None] | None = None) -> dict:
    """The study (module docstring) into out_dir, reusing the blocks a run of the same request left
    there. Returns {"summary", "rows" (column arrays), "paths", "wall_s"}."""
    if not isinstance(samples, int) or isinstance(samples, bool) or samples < 1:
        raise EscapabilityError(f"--samples {samples!r}: need at least one engagement")
    domain = domain or Domain()
    warm_starts = list(warm_starts or [])
    if 1 + len(warm_starts) > config.starts:
        raise EscapabilityError(f"{len(warm_starts)} warm start(s) and the full pull-up need {1 + len(warm_starts)} "
                                f"starts per engagement, more than starts = {config.starts}")
    say = log or (lambda _: None)
    out_dir = Path(out_dir)
    request = json.loads(json.dumps(_request(scenario, domain, samples, seed, config, warm_starts)))
    req_path = out_dir / "request.json"
    if req_path.exists():
        if json.loads(req_path.read_text()) != request:
            raise EscapabilityError(f"{out_dir} holds a different escapability study (another sample, seed, "
                                    f"scenario, domain, optimiser or warm start); use another --out")
    else:
        out_dir.mkdir(parents=True, exist_ok=True)
        write_json(req_path, request)
    warm = np.stack([schedule_rates(scenario, w, config.horizon_steps) for w in warm_starts]) if warm_starts else None
    t0 = time.perf_counter()
    size = config.block_engagements
    blocks = [(lo, min(lo + size, samples)) for lo in range(0, samples, size)]
    parts, computed, computed_s = [], 0, 0.0
    for k, (lo, hi) in enumerate(blocks):
        path = out_dir / "blocks" / f"b{lo:05d}.json"
        reused = path.exists()
        if not reused:
            tb = time.perf_counter()
            block = optimise_block(scenario, domain, samples, seed, lo, hi, config, warm, log)
            for i, s in enumerate(block["schedules"]):
                if s is not None:
                    write_json(out_dir / "schedules" / f"e{lo + i:05d}.json", s.to_dict(), indent=None)
            path.parent.mkdir(exist_ok=True)
            write_json(path, _block_json(block, lo), indent=None)
            computed, computed_s = computed + 1, computed_s + time.perf_counter() - tb
        parts.append(json.loads(path.read_text()))
        so_far = summarize(_columns(parts))
        eta = computed_s / computed * (len(blocks) - k - 1) if computed else math.nan
        say(f"  block {k + 1}/{len(blocks)} (engagements {lo}-{hi - 1}){', done earlier' if reused else ''}: "
            f"{so_far['escapable']}/{so_far['engagements']} escapable so far, mean optimal residual velocity "
            f"{so_far['optimal_residual_velocity_mean_mps']:.2f} m/s; ETA {eta:.0f} s")
    columns = _columns(parts)
    summary = summarize(columns)
    paths = [rb.write_rows(out_dir / "escapability.csv", columns, COLUMNS)]
    title = f"Escapability of {samples} engagements (seed {seed}): the best open-loop escape of each"
    paths += list(write_table(out_dir / "escapability_summary", ("quantity", "value"), list(summary.items()), title))
    wall = time.perf_counter() - t0
    paths.append(write_json(out_dir / "escapability.json", {"summary": summary, "wall_s": round(wall, 1),
                                                            "blocks_computed": computed, "blocks": len(blocks)}))
    return {"summary": summary, "rows": columns, "paths": paths, "wall_s": wall}


_INTEGER_COLUMNS = ("index", "optimal_steps")


def _typed(column: str, values: list) -> np.ndarray:
    """A column's values (from a block's JSON or escapability.csv's text) as its array: null or an
    empty cell (a NaN or infinity, written so) reads back as NaN."""
    if column == "schedule":
        return np.asarray(values, dtype=object)
    if column == "escapable":
        return np.asarray([v is True or v == "True" for v in values], dtype=bool)
    if column in _INTEGER_COLUMNS:
        return np.asarray([int(v) for v in values], dtype=np.int64)
    return np.asarray([math.nan if v is None or v == "" else float(v) for v in values], dtype=float)


def _columns(parts: list[dict]) -> dict:
    """The blocks' JSON rows joined into column arrays."""
    return {c: _typed(c, [v for p in parts for v in p[c]]) for c in COLUMNS}


# --------------------------------------------------------------------------------------------------
# A policy against the reference (`evade robustness --reference DIR`).

REFERENCE_KEYS = ("engagements", "escapable", "policy_escapes", "escapable_escaped", "escapable_escape_rate",
                  "residual_velocity_vs_optimum", "escapes_the_reference_missed", "faster_than_the_reference")
"""residual_velocity_vs_optimum: the mean of v_policy / v_optimal over the escapable engagements the
policy escapes; escapes_the_reference_missed: engagements the policy escapes and the study did not
(it is a lower bound); faster_than_the_reference: escapes faster than the study's optimum."""


def read_reference(ref_dir: Path) -> dict:
    """An escapability study's escapability.csv as column arrays (EscapabilityError if absent)."""
    path = Path(ref_dir) / "escapability.csv"
    if not path.is_file():
        raise EscapabilityError(f"--reference {ref_dir}: no escapability.csv there (run evade escapability "
                                f"--out {ref_dir} first)")
    with open(path) as f:
        rows = list(csv.DictReader(f))
    return {c: _typed(c, [r[c] for r in rows]) for c in COLUMNS}


FACTORS = ("range_m", "aspect_deg", "efv_speed_mps", "nav_ratio", "gravity_compensation", "pfv_lag_s",
           "obs_noise_std")
"""The drawn factors `against_reference` breaks its numbers down by: thirds of the sample (equal
counts) for each, b by its two values."""


def _gap(esc: np.ndarray, pol: np.ndarray, v_pol: np.ndarray, v_opt: np.ndarray) -> tuple[int, int, float, float]:
    """(escapable, escapable escaped, their share, the mean of v_policy / v_optimal over them)."""
    both = esc & pol
    k = int(esc.sum())
    ratio = v_pol[both] / v_opt[both]
    return k, int(both.sum()), float(both.sum() / k) if k else math.nan, float(ratio.mean()) if ratio.size else math.nan


def _factor_bins(values: np.ndarray, name: str) -> list[tuple[str, np.ndarray]]:
    if name == "gravity_compensation":
        return [(f"b = {b:g}", values == b) for b in np.unique(values)]
    if np.ptp(values) == 0:
        return [(f"{values[0]:.4g}", np.ones(len(values), bool))]
    edges = np.quantile(values, [0.0, 1 / 3, 2 / 3, 1.0])
    bins = [(values >= lo) & (values < hi) for lo, hi in zip(edges[:-1], edges[1:])]
    bins[-1] |= values == edges[-1]
    return [(f"{lo:.4g} to {hi:.4g}", m) for (lo, hi), m in zip(zip(edges[:-1], edges[1:]), bins)]


def reference_by_factor(columns: dict, ref: dict) -> list[tuple]:
    """(factor, bin, engagements, escapable, escapable escaped, escapable escape rate, mean
    v_policy / v_optimal) for each bin of each of FACTORS."""
    esc, pol = ref["escapable"], np.asarray(columns["escaped"], bool)
    v_pol, v_opt = np.asarray(columns["residual_velocity_mps"], float), ref["optimal_residual_velocity_mps"]
    rows = []
    for name in FACTORS:
        for label, m in _factor_bins(np.asarray(columns[name], float), name):
            rows.append((name, label, int(m.sum()), *_gap(esc[m], pol[m], v_pol[m], v_opt[m])))
    return rows


def against_reference(columns: dict, ref_dir: Path) -> dict:
    """A policy's robustness columns (robustness.csv's: drawn and outcome) against the study in
    ref_dir, which must hold the same engagements (the same sample and seed): REFERENCE_KEYS,
    `by_factor` (`reference_by_factor`) and `grid` (`reference_grid`)."""
    ref = read_reference(ref_dir)
    n = len(columns["index"])
    same = len(ref["index"]) == n and all(np.array_equal(np.asarray(columns[c], float), ref[c])
                                          for c in rb.DRAWN_COLUMNS)
    if not same:
        raise EscapabilityError(f"--reference {ref_dir}: its engagements are not this sample's (run evade "
                                f"escapability with the same --samples and --seed, and the same --scenario)")
    esc = ref["escapable"]
    pol = np.asarray(columns["escaped"], bool)
    v_pol, v_opt = np.asarray(columns["residual_velocity_mps"], float), ref["optimal_residual_velocity_mps"]
    k, escaped, rate, ratio = _gap(esc, pol, v_pol, v_opt)
    both = esc & pol
    return {"engagements": n, "escapable": k, "policy_escapes": int(pol.sum()), "escapable_escaped": escaped,
            "escapable_escape_rate": rate, "residual_velocity_vs_optimum": ratio,
            "escapes_the_reference_missed": int((pol & ~esc).sum()),
            "faster_than_the_reference": int((v_pol[both] > v_opt[both] * (1.0 + 1e-9)).sum()),
            "by_factor": reference_by_factor(columns, ref), "grid": reference_grid(columns, ref)}


FACTOR_HEADER = ("factor", "bin", "engagements", "escapable", "escapable escaped", "escapable escape rate",
                 "v_policy / v_optimal")

REFERENCE_GRID = (4, 4)
"""Initial ranges x aspects of the gap's heatmap: equal-width bins over the sample's extent of each
(256 engagements: about 16 a cell)."""
GRID_KEYS = ("engagements", "escapable", "escapable_escaped", "escapable_escape_rate", "residual_velocity_vs_optimum")
GRID_HEADER = ("range_lo_m", "range_hi_m", "aspect_lo_deg", "aspect_hi_deg") + GRID_KEYS


def _edges(values: np.ndarray, bins: int) -> np.ndarray:
    """bins + 1 equal-width edges over the values' extent (one bin where they are all equal)."""
    lo, hi = float(values.min()), float(values.max())
    return np.array([lo, hi]) if hi == lo else np.linspace(lo, hi, bins + 1)


def _cell(values: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """Each value's bin: [edge_k, edge_k+1), the last bin closed."""
    return np.clip(np.searchsorted(edges, values, side="right") - 1, 0, len(edges) - 2)


def reference_grid(columns: dict, ref: dict, shape: tuple[int, int] = REFERENCE_GRID) -> dict:
    """The gap over initial range x aspect: per cell of `shape` equal-width bins (`_edges`), the
    engagements, the escapable ones, those of them the policy escapes, that share and the mean
    v_policy / v_optimal over them (GRID_KEYS, arrays of shape (ranges, aspects); NaN where a cell has
    no escapable engagement, or none escaped), with the bins' edges."""
    esc, pol = ref["escapable"], np.asarray(columns["escaped"], bool)
    v_pol, v_opt = np.asarray(columns["residual_velocity_mps"], float), ref["optimal_residual_velocity_mps"]
    r, a = np.asarray(columns["range_m"], float), np.asarray(columns["aspect_deg"], float)
    r_edges, a_edges = _edges(r, shape[0]), _edges(a, shape[1])
    i, j = _cell(r, r_edges), _cell(a, a_edges)
    cells = (len(r_edges) - 1, len(a_edges) - 1)
    grid = {k: np.full(cells, math.nan) for k in GRID_KEYS}
    for ii, jj in np.ndindex(*cells):
        m = (i == ii) & (j == jj)
        k, escaped, rate, ratio = _gap(esc[m], pol[m], v_pol[m], v_opt[m])
        for key, value in zip(GRID_KEYS, (int(m.sum()), k, escaped, rate, ratio)):
            grid[key][ii, jj] = value
    return {"range_edges_m": r_edges, "aspect_edges_deg": a_edges, **grid}


def _grid_rows(grid: dict) -> list[tuple]:
    r, a = grid["range_edges_m"], grid["aspect_edges_deg"]
    rows = []
    for i, j in np.ndindex(len(r) - 1, len(a) - 1):
        counts = [int(grid[k][i, j]) for k in ("engagements", "escapable", "escapable_escaped")]
        rows.append((r[i], r[i + 1], a[j], a[j + 1], *counts, grid["escapable_escape_rate"][i, j],
                     grid["residual_velocity_vs_optimum"][i, j]))
    return rows


def grid_json(grid: dict) -> dict:
    """`reference_grid` as lists (for --json; NaN become null there)."""
    return {k: np.asarray(v).tolist() for k, v in grid.items()}


def write_reference(out_dir: Path, summary: dict, title: str) -> list[Path]:
    """robustness_reference.{csv,md} (the REFERENCE_KEYS of `against_reference`),
    robustness_reference_factors.{csv,md} (its numbers by factor), robustness_reference_grid.{csv,md}
    (by range x aspect cell) and reference_heatmap.png (the grid's escapable escape rate and
    v_policy / v_optimal)."""
    from evade.experiments.figures import plot_reference_heatmap

    out_dir = Path(out_dir)
    rows = [(k, summary[k]) for k in REFERENCE_KEYS]
    paths = list(write_table(out_dir / "robustness_reference", ("quantity", "value"), rows, title))
    paths += write_table(out_dir / "robustness_reference_factors", FACTOR_HEADER, summary["by_factor"],
                         title + ", by factor (thirds of the sample)")
    grid = summary["grid"]
    paths += write_table(out_dir / "robustness_reference_grid", GRID_HEADER, _grid_rows(grid),
                         title + ", by initial range x aspect (equal-width bins)")
    paths.append(plot_reference_heatmap(out_dir / "reference_heatmap.png", grid["range_edges_m"],
                                        grid["aspect_edges_deg"], grid["escapable_escape_rate"],
                                        grid["residual_velocity_vs_optimum"], grid["escapable"], title))
    return paths


# --------------------------------------------------------------------------------------------------
# Side by side: several policies and manoeuvres against one study (issue 15, part 4).

SIDE_HEADER = ("entry", "escape rate", "escapable escaped", "escapable escape rate", "v_policy / v_optimal",
               "median residual velocity of escapes (m/s)", "faster than the reference",
               "escapes the reference missed")


def side_by_side(out_dir: Path, entries: dict[str, dict], title: str) -> Path:
    """side_by_side.{csv,md}: per entry (label -> {"summary": a robustness summary, "reference":
    `against_reference` of the same rows}) its escape rate and its numbers against the study.
    Returns the .md path."""
    rows = []
    for label, e in entries.items():
        s, a = e["summary"], e["reference"]
        rows.append((label, s["escape_rate"], f"{a['escapable_escaped']} of {a['escapable']}",
                     a["escapable_escape_rate"], a["residual_velocity_vs_optimum"],
                     s["residual_velocity_median_mps"], a["faster_than_the_reference"],
                     a["escapes_the_reference_missed"]))
    return write_table(Path(out_dir) / "side_by_side", SIDE_HEADER, rows, title)[1]


def set_beside(scenario: Scenario, out_dir: Path, label: str, what, samples: int, seed: int, ref_dir: Path) -> dict:
    """One entry of a side by side: an open-loop Schedule (`rb.schedule_robustness`), an agent (an
    Agent or a path, `rb.robustness`) or a law's own flight (a callable (out_dir, samples, seed) ->
    `rb.robustness`'s result, e.g. an agent under `evade shield`) flown on the study's engagements
    into out_dir, with its robustness_reference files and heatmap. Returns {"summary", "reference",
    "paths"}."""
    if isinstance(what, Schedule):
        r = rb.schedule_robustness(scenario, what, out_dir, samples, seed,
                                   title=f"{label}: {samples} engagements, seed {seed}")
    elif callable(what):
        r = what(out_dir, samples, seed)
    else:
        r = rb.robustness(what, out_dir, samples, seed)
    against = against_reference(r["rows"], ref_dir)
    return {"summary": r["summary"], "reference": against,
            "paths": write_reference(out_dir, against, f"{label} against the escapability study")}


def reference_stage(scenario: Scenario, out_dir: Path, agents: dict, schedules: dict[str, Schedule],
                    samples: int, seed: int = rb.DEFAULT_SEED, config: EscapabilityConfig = CONFIG,
                    warm_starts: list[Schedule] | None = None, log: Callable[[str], None] | None = None) -> dict:
    """The study of `samples` engagements (seed `seed`) into out_dir/escapability (`warm_starts`: e.g.
    the best classical manoeuvre, so that the optimum is at least its flight where that escapes),
    then every agent (label -> Agent, path or a law's flight, `set_beside`) and open-loop schedule
    (label -> Schedule, `rb.schedule_robustness`) on the same engagements, each into
    out_dir/<label>/ with its robustness_reference files and heatmap, and side_by_side.{csv,md}.
    Returns {"study": the study's summary, "entries": {label: {"summary", "reference"}}, "paths"}."""
    out_dir = Path(out_dir)
    say = log or (lambda _: None)
    study = escapability(scenario, out_dir / "escapability", samples, seed, config=config, warm_starts=warm_starts,
                         log=log)
    entries, paths = {}, list(study["paths"][1:3])  # the study's summary table
    for label, what in [*schedules.items(), *agents.items()]:
        entries[label] = set_beside(scenario, out_dir / rb.safe_label(label), label, what, samples, seed,
                                    out_dir / "escapability")
        paths += entries[label]["paths"]
        against = entries[label]["reference"]
        say(f"      {label}: escapable escape rate {against['escapable_escape_rate']:.3f}, v_policy / v_optimal "
            f"{against['residual_velocity_vs_optimum']:.3f}")
    paths.insert(0, side_by_side(out_dir, entries, f"Side by side on {samples} held-out engagements (seed {seed}): "
                                                   f"{study['summary']['escapable']} escapable"))
    return {"study": study["summary"], "entries": entries, "paths": paths}
