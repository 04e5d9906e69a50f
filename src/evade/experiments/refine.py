"""`evade refine` and `evade refine-sweep`: the paper's ES-enhanced PPO (Sec. III-C, Tables 3, 6, 7,
Figs. 8, 10, 11) on disk. The search itself is `evade.learners.es`.

A refine directory (`--out`) holds:
- `refine.json`: the request and, when finished, the summary (start, best, successes, timing);
- `search.msgpack`: the search state after the last finished generation (resume: rerun the command);
- `attempts.csv`: every attempt (0 is the start) with its outcome and verdicts;
- `record.csv` / `record.md`: the successful attempts, the paper's Table 7;
- `metrics.csv` and `tensorboard/`: per generation (step = generations done; 0 is the start) the
  search's scalars, `es/best_fitness`, `es/mean_fitness`, ... (evade.learners.es.generation_stats,
  evade.experiments.metrics);
- `evolution.png` (Fig. 10) and `commands.png` (Fig. 11: the PPO and refined agents' commands);
- `checkpoint.msgpack` and `run.json`: the refined agent, the start's checkpoint with its actor
  replaced and `meta["refined"]` added, so `evade evaluate` and everything that loads an agent take it.

A sweep directory holds `sweep.json`, one refine directory per setup under `setups/`, and the
tables (`table6`, `table7`, or `strategies`) with the paper's numbers beside ours, its figures, and
`best/`, the best refined agent.
"""

from __future__ import annotations

import csv
import json
import shutil
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from evade.engagement.config import MAX_SEED
from evade.experiments.distributed import LocalBackend, Unit, backend_or_local, run_resumable, where
from evade.experiments.metrics import MetricsLog
from evade.experiments.paper import paper_tables
from evade.experiments.progress import Progress
from evade.experiments.tables import atomic_write, write_table
from evade.files import write_json

SEARCH_FILE = "search.msgpack"
ATTEMPT_COLUMNS = ("attempt", "generation", "candidate", "evasion_distance_m", "residual_velocity_mps",
                   "escaped", "crashed", "truncated", "success", "accepted")


class RefineError(ValueError):
    """A refinement cannot run as asked (bad flags, an --out that holds something else)."""


@dataclass(frozen=True)
class RefineRequest:
    """What `evade refine` was asked. Paper defaults: its best setup (Table 6, no. 8)."""

    agent: str = field(metadata={"metavar": "PATH"})
    """The start: a PPO run's directory or checkpoint (kept as the checkpoint's resolved path)."""
    generations: int = 200
    """G_max of Table 3."""
    candidates: int = 200
    """S_max of Table 3: candidates ("seeds") per generation."""
    sigma: float = 0.1
    """sigma of Table 3: the perturbation's standard deviation (or variance, see below)."""
    sigma_is_variance: bool = False
    """Read sigma as the variance, as Table 3 words it (std = sqrt(sigma))."""
    acceptance: str = field(default="sequential", metadata={"choices": "evade.learners.es.ACCEPTANCE_RULES"})
    """How a generation's candidates are accepted (docs/es.md): sequential, each candidate against the
    best so far, in order; generation, the generation's best against the parent."""
    strategy: str = field(default="elitist", metadata={"choices": "evade.learners.es.STRATEGIES"})
    """The paper's elitist search, or an evosax strategy under the same never-worse archive."""
    seed: int = field(default=0, metadata={"range": (0, MAX_SEED)})
    """Seed of the search."""
    scenario: str | None = field(default=None, metadata={"metavar": "FILE.toml"})
    """Fly (and judge) the candidates in this scenario instead of the start agent's; the refined agent
    records it."""

    def __post_init__(self):
        from evade.learners.es import ACCEPTANCE_RULES, STRATEGIES

        for name in ("generations", "candidates"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise RefineError(f"--{name} {v!r} must be a positive integer")
        if not (isinstance(self.sigma, (int, float)) and np.isfinite(self.sigma) and self.sigma > 0):
            raise RefineError(f"--sigma {self.sigma!r} must be a positive number")
        if self.acceptance not in ACCEPTANCE_RULES:
            raise RefineError(f"--acceptance {self.acceptance!r}; allowed: {', '.join(ACCEPTANCE_RULES)}")
        if self.strategy not in STRATEGIES:
            raise RefineError(f"--strategy {self.strategy!r}; allowed: {', '.join(STRATEGIES)}")
        if self.strategy != "elitist" and self.acceptance != "sequential":
            raise RefineError(f"--acceptance {self.acceptance} applies to the elitist search only; the evosax "
                              f"strategies keep their archive with the sequential rule")
        if self.strategy in ("open_es", "pgpe") and self.candidates % 2:
            raise RefineError(f"--strategy {self.strategy} samples antithetic pairs: --candidates must be even")
        if not isinstance(self.seed, int) or not 0 <= self.seed <= MAX_SEED:
            raise RefineError(f"--seed {self.seed!r} must be an integer in [0, {MAX_SEED}]")

    @property
    def std(self) -> float:
        from evade.learners.es import std_from_sigma

        return std_from_sigma(self.sigma, self.sigma_is_variance)

    @property
    def evaluations(self) -> int:
        return self.generations * self.candidates

    def to_dict(self) -> dict:
        d = asdict(self)
        if d["scenario"] is None:  # the request of a refinement in the start's own scenario, as before
            del d["scenario"]
        return d

    def load_scenario(self):
        """The scenario the candidates fly (None: the start agent's own)."""
        if self.scenario is None:
            return None
        from evade.engagement.config import ConfigError, ScenarioConfig
        from evade.engagement.scenario import CalibrationError, build_scenario

        try:
            return build_scenario(ScenarioConfig.from_toml(self.scenario))
        except (ConfigError, CalibrationError) as err:
            raise RefineError(str(err)) from err


# --------------------------------------------------------------------------------------------------
# Attempts and the record.


def _attempt_rows(record, generation: int, n: int) -> list[tuple]:
    o = record.outcome
    d, v = np.asarray(o.evasion_distance_m), np.asarray(o.residual_velocity_mps)
    esc, cr, tr = np.asarray(o.escaped), np.asarray(o.crashed), np.asarray(o.truncated)
    ok, acc = np.asarray(record.success), np.asarray(record.accepted)
    return [(1 + generation * n + s, generation, s, float(d[s]), float(v[s]), bool(esc[s]), bool(cr[s]), bool(tr[s]),
             bool(ok[s]), bool(acc[s])) for s in range(n)]


def _start_row(outcome: dict) -> tuple:
    ok = bool(outcome["escaped"]) and not outcome["truncated"]
    return (0, -1, -1, outcome["evasion_distance_m"], outcome["residual_velocity_mps"], bool(outcome["escaped"]),
            bool(outcome["crashed"]), bool(outcome["truncated"]), ok, True)


def _fmt(v) -> str:
    return repr(v) if isinstance(v, float) else str(v)


def _write_attempts(path: Path, rows: list[tuple]) -> None:
    lines = [",".join(ATTEMPT_COLUMNS)] + [",".join(_fmt(v) for v in r) for r in rows]
    atomic_write(path, "\n".join(lines) + "\n")


def _append_attempts(path: Path, rows: list[tuple]) -> None:
    with open(path, "a") as f:
        f.write("".join(",".join(_fmt(v) for v in r) + "\n" for r in rows))
        f.flush()


def read_attempts(path: Path, before_generation: int | None = None) -> list[tuple]:
    """The rows of attempts.csv (those of generations < before_generation, if given)."""
    if not path.exists():
        return []
    conv = (int, int, int, float, float) + (lambda s: s == "True",) * 5
    rows = []
    with open(path, newline="") as f:
        for r in csv.reader(f):
            if not r or r[0] == "attempt":
                continue
            row = tuple(c(x) for c, x in zip(conv, r))
            if before_generation is None or row[1] < before_generation:
                rows.append(row)
    return rows


def record_rows(attempts: list[tuple]) -> list[dict]:
    """The successful attempts (the start first), as Table 7 lists them."""
    return [{"attempt": r[0], "generation": r[1], "candidate": r[2], "evasion_distance_m": r[3],
             "residual_velocity_mps": r[4]} for r in attempts if r[9]]


def write_record(out: Path, record: list[dict], title: str) -> None:
    header = ["attempt", "generation", "candidate", "evasion_distance_m", "residual_velocity_mps", "note"]
    rows = [[r["attempt"], r["generation"] if r["attempt"] else "", r["candidate"] if r["attempt"] else "",
             r["evasion_distance_m"], r["residual_velocity_mps"], "the start: the PPO agent" if r["attempt"] == 0 else ""]
            for r in record]
    write_table(out / "record", header, rows, title)


# --------------------------------------------------------------------------------------------------
# One refinement.


def _outcome(o, i=None) -> dict:
    from evade.engagement.simulate import Outcome, outcome_dict

    pick = (lambda x: x) if i is None else (lambda x: np.asarray(x)[i])
    return outcome_dict(Outcome(*[pick(getattr(o, k)) for k in Outcome._fields]))


CHUNK_CACHE_BYTES = 1_200_000
"""Weights of the candidates flown together on one core should fit in ~60% of its L2 cache (2 MB on
the development machine), so that they stay there for the whole engagement."""
MAX_CHUNK = 4


def auto_chunk(actor) -> int:
    """Candidates flown together per device: as many as fit CHUNK_CACHE_BYTES, at most MAX_CHUNK. For
    Table 1's 256x3 actor (0.54 MB) that is 2, measured the fastest of 1, 2, 4 and a batch of 100 on
    the 2-core development machine (docs/es.md); for smaller actors the rule is a heuristic."""
    import jax

    size = sum(x.size * x.dtype.itemsize for x in jax.tree_util.tree_leaves(actor))
    return int(max(1, min(MAX_CHUNK, CHUNK_CACHE_BYTES // max(size, 1))))


def default_flight(learner, n_steps: int, actor, chunk: int | None = None, devices: int | None = None):
    """The batched flight's settings: every host device, and `auto_chunk` candidates per chunk."""
    import jax

    from evade.learners.es import CandidateFlight

    try:
        return CandidateFlight(learner, n_steps, auto_chunk(actor) if chunk is None else chunk,
                      len(jax.devices()) if devices is None else devices)
    except ValueError as err:
        raise RefineError(f"--chunk/--devices: {err}") from err


def with_actor(agent, actor):
    """The agent with its actor replaced (a loaded Agent, for `fly_agent`)."""
    return replace(agent, params={**agent.params, "actor": actor})


def save_refined(out: Path, agent, best_actor, summary: dict) -> Path:
    """The refined agent in the start's checkpoint format: the start's checkpoint with the actor
    replaced and meta["refined"] added; refined in another scenario than its start's, it records that
    one (`evade evaluate` then flies it there)."""
    import flax.serialization
    import jax

    from evade.learners import checkpoint as ckpt

    meta, raw = ckpt.read_meta(agent.path)
    raw["params"]["actor"] = jax.tree_util.tree_map(np.asarray, flax.serialization.to_state_dict(jax.device_get(best_actor)))
    meta = dict(meta)
    meta["refined"] = dict(summary, previous=meta.get("refined"))
    scenario = agent.scenario.config.to_dict()
    moved = meta.get("run", {}).get("scenario") != scenario
    if moved:
        meta["run"] = {**meta["run"], "scenario": scenario}
    path = ckpt.save(out / ckpt.FILENAME, raw, meta)
    if agent.domain is not None:  # a randomised agent's state has the randomised environment's structure
        from evade.learners.registry import write_run_domain

        write_run_domain(out, agent.domain)
    run_json = agent.path.parent / "run.json"
    if run_json.exists() and not moved:
        atomic_write(out / "run.json", run_json.read_text())
    else:
        write_json(out / "run.json", meta.get("run", {}))
    return path


def refine(out: Path, request: RefineRequest, chunk: int | None = None, devices: int | None = None,
           log: Callable[[str], None] = print, progress: bool = True, figures: bool = True,
           stop_after_generations: int | None = None, progress_prefix: str = "") -> dict:
    """Run (or resume) one refinement into `out`; returns its summary (also in refine.json).
    `stop_after_generations` ends early, for tests of resume."""
    import jax
    import jax.numpy as jnp

    from evade.learners.flight import fly_agent
    from evade.learners.registry import load_agent
    from evade.learners import checkpoint as ckpt
    from evade.learners import es

    out = Path(out)
    agent = load_agent(request.agent, request.load_scenario())
    if out.resolve() == agent.path.parent.resolve():
        raise RefineError(f"--out {out} is the start's own run directory; choose another --out")
    data = es.flight_data(agent)
    n, G = request.candidates, request.generations
    flight = default_flight(agent.learner, agent.scenario.config.max_steps, agent.params["actor"], chunk, devices)
    req = request.to_dict()
    search_path, attempts_path = out / SEARCH_FILE, out / "attempts.csv"

    # Attempt 0: the start, flown by the same batched evaluation as every candidate.
    start_actor = agent.params["actor"]
    one = replace(flight, chunk=1, devices=1)
    start_o = es.fly_candidates(one, data, jax.tree_util.tree_map(lambda x: x[None], start_actor))
    start_o = jax.tree_util.tree_map(lambda x: x[0], start_o)
    start = _outcome(start_o)
    state = es.init_search(start_actor, start_o)
    key = jax.random.PRNGKey(request.seed)
    search = None
    es_state = {}
    if request.strategy != "elitist":
        search = es.EvosaxSearch(request.strategy, flight, n, start_actor, request.std)
        es_state = search.init(jax.random.fold_in(key, 2**31 - 1), start_actor)

    wall = 0.0
    if search_path.exists():
        saved_meta, _ = ckpt.read_meta(search_path)
        if saved_meta.get("request") != req:
            raise RefineError(f"{out} holds a refinement with different settings "
                              f"({_diff(saved_meta.get('request', {}), req)}); rerun with the same flags or "
                              f"choose another --out")
        tree, saved_meta = ckpt.restore(search_path, {"search": state, "strategy": es_state})
        state, es_state = tree["search"], tree["strategy"]
        wall = float(saved_meta.get("wall_s", 0.0))
        rows = read_attempts(attempts_path, int(state.generation))
        if int(state.generation) < G:
            log(f"resuming {out} at generation {int(state.generation)}/{G}")
    else:
        if out.exists() and any(out.iterdir()):
            raise RefineError(f"{out} is not empty and holds no refinement; choose another --out")
        out.mkdir(parents=True, exist_ok=True)
        write_json(out / "refine.json", {"request": req, "done": False})
        rows = [_start_row(start)]
        ckpt.save(search_path, {"search": state, "strategy": es_state}, {"request": req, "generation": 0, "wall_s": 0.0})
    _write_attempts(attempts_path, rows)

    std = jnp.float32(request.std)
    total = G if stop_after_generations is None else min(G, stop_after_generations)
    radius = data.env_params.engagement.capture_radius_m

    def log_generation(metrics: MetricsLog, state, es_state, record=None) -> None:
        sigma = request.std if search is None else search.std(es_state)
        stats = jax.device_get(es.generation_stats(state, radius, sigma, record))
        metrics.log(int(state.generation), {f"es/{k}": v for k, v in stats.items()})
        metrics.flush()

    metrics = None
    if int(state.generation) < total:
        # Rows past the saved generation are redone; at generation 0, the start's row too.
        metrics = MetricsLog(out, start_step=int(state.generation) or -1)
        if int(state.generation) == 0:
            log_generation(metrics, state, es_state)
    bar = Progress(G * n, int(state.generation) * n, progress, unit="evals", prefix=progress_prefix,
                   latest_label="best")
    while int(state.generation) < total:
        g = int(state.generation)
        t0 = time.perf_counter()
        if search is None:
            state, rec = es.elitist_generation(flight, data, state, key, std, n, request.acceptance)
        else:
            state, es_state, rec = search.generation(data, state, es_state, key)
        rec = jax.device_get(rec)
        dt = time.perf_counter() - t0
        wall += dt
        new_rows = _attempt_rows(rec, g, n)
        rows += new_rows
        _append_attempts(attempts_path, new_rows)
        # The generation's files before its checkpoint: a kill between them redoes the generation.
        log_generation(metrics, state, es_state, rec)
        ckpt.save(search_path, {"search": state, "strategy": es_state},
                  {"request": req, "generation": g + 1, "wall_s": wall})
        best = dict(_outcome(state.best_outcome), attempt=int(state.best_attempt))
        bar.advance(n, dt, best, gen=f"{g + 1:>4}/{G}", successes=int(state.successes),
                    best_attempt=best["attempt"])
    bar.close()
    if metrics is not None:
        metrics.close()
    if int(state.generation) < G:
        return {"out": str(out), "done": False, "generation": int(state.generation)}

    best = _outcome(state.best_outcome)
    evals = G * n
    summary = {
        "request": req, "std": request.std, "evaluations": evals,
        "start": start, "best": best, "best_attempt": int(state.best_attempt),
        "successes": int(state.successes),
        "better_than_initial": int(state.successes) > 0,
        "improvement_mps": best["residual_velocity_mps"] - start["residual_velocity_mps"] if int(state.successes) else 0.0,
        "wall_s": round(wall, 2), "evals_per_s": evals / wall if wall else None,
        "chunk": flight.chunk, "devices": flight.devices, "done": True,
    }
    save_refined(out, agent, state.best, {k: summary[k] for k in
                                           ("request", "std", "evaluations", "best_attempt", "successes", "start", "best")}
                  | {"from": str(agent.path)})
    refined = load_agent(out)
    start_traj, refined_traj = fly_agent(agent), fly_agent(refined)
    # The refined agent, loaded back and flown by `evade evaluate`'s path, must be the candidate flown.
    summary["evaluate_check_mps"] = refined_traj.outcome["residual_velocity_mps"] - best["residual_velocity_mps"]
    if abs(summary["evaluate_check_mps"]) > 1e-6:
        log(f"warning: the saved agent flies {refined_traj.outcome['residual_velocity_mps']:.6f} m/s in evaluate, "
            f"the search recorded {best['residual_velocity_mps']:.6f} m/s")
    record = record_rows(rows)
    label = (f"{request.strategy}, G={G}, S={n}, sigma={request.sigma:g}"
             f"{' (variance)' if request.sigma_is_variance else ''}, {request.acceptance}, seed {request.seed}")
    write_record(out, record, f"Successful attempts (paper Table 7 analogue): {label}")
    if figures:
        from evade.experiments.figures import plot_evolution, plot_refined_commands

        plot_evolution(record, out / "evolution.png", f"Successful attempts: {label}", attempts=evals)
        plot_refined_commands(start_traj, refined_traj, out / "commands.png")
    write_json(out / "refine.json", summary)
    log(f"{out}: start {start['evasion_distance_m']:.4f} m / {start['residual_velocity_mps']:.4f} m/s -> best "
        f"{best['evasion_distance_m']:.4f} m / {best['residual_velocity_mps']:.4f} m/s (attempt {summary['best_attempt']}, "
        f"{summary['successes']} success{'' if summary['successes'] == 1 else 'es'}, {evals:,} evaluations in {wall:.0f} s)")
    return summary


def _diff(a: dict, b: dict) -> str:
    keys = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))
    return ", ".join(f"{k}: {a.get(k)!r} there, {b.get(k)!r} now" for k in keys) or "unknown"


def load_summary(out: Path) -> dict | None:
    path = Path(out) / "refine.json"
    if not path.exists():
        return None
    s = json.loads(path.read_text())
    return s if s.get("done") else None


# --------------------------------------------------------------------------------------------------
# Sweeps: Table 6, and the strategies at equal budgets.


def paper_setups() -> list[dict]:
    """Table 6's 12 setups (G_max, S_max, sigma), in its order."""
    return [{"index": r["index"], "generations": r["generations"], "candidates": r["candidates"], "sigma": r["sigma"]}
            for r in paper_tables()["table6_es"]]


def _setup_name(s: dict) -> str:
    return f"{s['index']:02d}-G{s['generations']}-S{s['candidates']}-sigma{s['sigma']:g}"


def _sweep_start(out: Path, request: dict, log) -> None:
    path = out / "sweep.json"
    if path.exists():
        saved = json.loads(path.read_text())
        if saved != request:
            raise RefineError(f"{out} holds a different refine sweep ({_diff(saved, request)}); choose another --out")
        log(f"resuming the refine sweep in {out}")
    else:
        if out.exists() and any(out.iterdir()):
            raise RefineError(f"{out} is not empty and holds no refine sweep; choose another --out")
        out.mkdir(parents=True, exist_ok=True)
        write_json(path, request)


def refine_setup_task(setup_dir: str, request: dict, chunk: int | None, devices: int | None) -> dict:
    """One sweep setup as a Ray task (--backend ray): `refine` into its own folder, in a worker process
    Ray starts for it alone; `refine` resumes from the setup's search checkpoint, so a retry after a
    dead worker or node loses at most the generation it was flying. The task reads the start agent and
    writes the setup's folder itself: both must be on a filesystem that every node mounts at the same
    path (docs/distributed.md). Returns the setup's summary."""
    for path in (request["agent"], request.get("scenario")):
        if path is not None and not Path(path).exists():
            raise RefineError(f"{path} is not on {where()['host']}: the start agent, its scenario and --out must be "
                              f"on a filesystem that every node mounts at the same path (docs/distributed.md)")
    return refine(Path(setup_dir), RefineRequest(**request), chunk=chunk, devices=devices, progress=False)


def _run_setups(out: Path, base: RefineRequest, setups: list[dict], log, progress: bool, chunk, devices,
                backend=None) -> list[dict]:
    """Every setup's summary, in order: those finished earlier read back, the others run on `backend`
    (None: here, one after another), one unit of work each."""
    backend = backend_or_local(backend)
    total = sum(s["generations"] * s["candidates"] for s in setups)
    n = len(setups)
    summaries, units, labels = {}, [], {}
    done_evals = 0
    for i, s in enumerate(setups, 1):
        req = replace(base, generations=s["generations"], candidates=s["candidates"], sigma=s["sigma"],
                      strategy=s.get("strategy", base.strategy))
        d = out / "setups" / s["name"]
        summary = load_summary(d)
        if summary is not None:
            log(f"[{i}/{n}] {s['name']}: finished earlier")
            summaries[s["name"]] = summary
            done_evals += req.evaluations
            continue
        # On a cluster a setup flies its candidates on the CPUs it reserves: --devices of them (default 1),
        # not every core of a node that Ray may fill with other setups.
        unit = Unit(f"setup {s['name']}", refine_setup_task,
                    {"setup_dir": str(d.resolve()), "request": req.to_dict(), "chunk": chunk, "devices": devices or 1},
                    num_cpus=devices or 1, gpu=True, fresh_process=True,
                    local=lambda d=d, req=req, i=i: refine(d, req, chunk=chunk, devices=devices, log=log,
                                                           progress=progress, progress_prefix=f"[{i}/{n}] "))
        labels[unit.name] = (i, s, req)
        units.append(unit)

    def started(unit) -> None:
        i, s, req = labels[unit.name]
        log(f"[{i}/{n}] {s['name']}: {req.evaluations:,} evaluations ({done_evals:,}/{total:,} of the sweep done)")

    def finished(unit, summary) -> None:
        nonlocal done_evals
        i, s, req = labels[unit.name]
        summaries[s["name"]] = summary
        done_evals += req.evaluations
        if not isinstance(backend, LocalBackend):  # here, refine logged its own end
            log(f"[{i}/{n}] {s['name']}: done, {summary['successes']} successes in {summary['wall_s']:.0f} s "
                f"({done_evals:,}/{total:,} of the sweep done)")

    run_resumable(backend, units, RefineError, log=log, on_start=started, on_done=finished)
    return [dict(s, summary=summaries[s["name"]], dir=str(out / "setups" / s["name"])) for s in setups]


def _copy_best(out: Path, results: list[dict]) -> dict:
    best = max(results, key=lambda r: (r["summary"]["best"]["residual_velocity_mps"] if r["summary"]["successes"]
                                       else -np.inf, -r["index"]))
    tmp, dst = out / ".best.tmp", out / "best"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    for name in ("checkpoint.msgpack", "run.json", "refine.json", "record.csv", "record.md"):
        shutil.copy2(Path(best["dir"]) / name, tmp / name)
    shutil.rmtree(dst, ignore_errors=True)
    tmp.replace(dst)
    return best


def refine_sweep_paper(out: Path, agent: str, seed: int = 0, acceptance: str = "sequential",
                       sigma_is_variance: bool = False, only: list[int] | None = None, chunk=None, devices=None,
                       log: Callable[[str], None] = print, progress: bool = True, scenario: str | None = None,
                       backend=None) -> dict:
    """Table 6's setups from one start (all with the same seed: common random numbers, so setups
    that differ only in sigma try the same directions), each a unit of work on `backend` (None: here,
    one after another). Writes table6, table7 (the best setup's record beside the paper's),
    fig10.png, fig11.png and best/."""
    from evade.learners.flight import fly_agent
    from evade.learners.registry import load_agent

    out = Path(out)
    setups = paper_setups()
    if only:
        unknown = sorted(set(only) - {s["index"] for s in setups})
        if unknown:
            raise RefineError(f"--only: no setup {unknown} in Table 6 (1-12)")
        setups = [s for s in setups if s["index"] in set(only)]
    for s in setups:
        s["name"] = _setup_name(s)
    base = RefineRequest(agent=agent, seed=seed, acceptance=acceptance, sigma_is_variance=sigma_is_variance,
                         scenario=scenario)
    _sweep_start(out, {"grid": "paper", "agent": agent, "seed": seed, "acceptance": acceptance,
                       "sigma_is_variance": sigma_is_variance, "setups": setups}
                 | ({} if scenario is None else {"scenario": scenario}), log)
    results = _run_setups(out, base, setups, log, progress, chunk, devices, backend)

    paper = {r["index"]: r for r in paper_tables()["table6_es"]}
    start = results[0]["summary"]["start"]
    rows = []
    for r in results:
        s, p = r["summary"], paper[r["index"]]
        rows.append([r["index"], r["generations"], r["candidates"], r["sigma"], s["std"], s["evaluations"],
                     s["best"]["evasion_distance_m"], s["best"]["residual_velocity_mps"], s["better_than_initial"],
                     s["improvement_mps"], s["successes"], s["best_attempt"], s["wall_s"],
                     p["evasion_distance_m"], p["residual_velocity_mps"], p["better_than_initial"]])
    header = ["index", "generations", "candidates", "sigma", "std", "evaluations", "evasion_distance_m",
              "residual_velocity_mps", "better_than_initial", "improvement_mps", "successes", "best_attempt",
              "wall_s", "paper_evasion_distance_m", "paper_residual_velocity_mps", "paper_better_than_initial"]
    p0 = paper_tables()["table7_es_record_setup8"][0]
    sigma_word = "variance (std = sqrt(sigma))" if sigma_is_variance else "standard deviation"
    write_table(out / "table6", header, rows,
                f"Table 6 analogue: ES-enhanced PPO, start {start['evasion_distance_m']:.4f} m / "
                f"{start['residual_velocity_mps']:.4f} m/s (paper: {p0['evasion_distance_m']} m / "
                f"{p0['residual_velocity_mps']} m/s); sigma read as the {sigma_word}; {acceptance} acceptance; "
                f"seed {seed}")
    best = _copy_best(out, results)
    record = record_rows(read_attempts(Path(best["dir"]) / "attempts.csv"))
    p7 = paper_tables()["table7_es_record_setup8"]
    t7 = []
    for i in range(max(len(record), len(p7))):
        a = record[i] if i < len(record) else None
        b = p7[i] if i < len(p7) else None
        t7.append([a["attempt"] if a else "", a["evasion_distance_m"] if a else "", a["residual_velocity_mps"] if a else "",
                   b["attempt"] if b else "", b["evasion_distance_m"] if b else "", b["residual_velocity_mps"] if b else ""])
    write_table(out / "table7", ["attempt", "evasion_distance_m", "residual_velocity_mps", "paper_attempt",
                                 "paper_evasion_distance_m", "paper_residual_velocity_mps"], t7,
                f"Table 7 analogue: successful attempts of our best setup ({best['name']}) beside the paper's "
                f"(its setup 8)")
    from evade.experiments.figures import plot_evolution, plot_refined_commands

    p8 = next(r for r in paper_tables()["table6_es"] if r["index"] == 8)  # Table 7 is setup 8's record
    plot_evolution(record, out / "fig10.png", f"Successful attempts, setup {best['name']}",
                   attempts=best["generations"] * best["candidates"], paper=p7,
                   paper_attempts=p8["generations"] * p8["candidates"], paper_label="paper, Table 7 (setup 8)")
    plot_refined_commands(fly_agent(load_agent(agent, base.load_scenario())), fly_agent(load_agent(out / "best")),
                          out / "fig11.png")
    summary = {"grid": "paper", "start": start, "best_setup": best["index"], "best": best["summary"]["best"],
               "setups": [{k: r[k] for k in ("index", "generations", "candidates", "sigma", "dir")}
                          | {k: r["summary"][k] for k in ("best", "successes", "better_than_initial", "wall_s",
                                                          "evaluations")} for r in results],
               "evaluations": sum(r["summary"]["evaluations"] for r in results),
               "wall_s": round(sum(r["summary"]["wall_s"] for r in results), 1)}
    write_json(out / "summary.json", summary)
    log(f"best: setup {best['name']}: {best['summary']['best']['evasion_distance_m']:.4f} m / "
        f"{best['summary']['best']['residual_velocity_mps']:.4f} m/s; tables in {out / 'table6.md'}, {out / 'table7.md'}")
    return summary


def refine_sweep_strategies(out: Path, agent: str, generations: int, candidates: int, sigma: float, seed: int = 0,
                            sigma_is_variance: bool = False, strategies: list[str] | None = None, chunk=None,
                            devices=None, log: Callable[[str], None] = print, progress: bool = True,
                            scenario: str | None = None, backend=None) -> dict:
    """The paper's elitist search and the evosax strategies at one equal budget (G x S evaluations,
    the same sigma as each strategy's initial std, the same seed), each a unit of work on `backend`
    (None: here, one after another). Writes strategies.csv/.md and
    strategies.png (best-so-far residual velocity against evaluations)."""
    from evade.learners.es import STRATEGIES

    out = Path(out)
    strategies = list(strategies or STRATEGIES)
    unknown = [s for s in strategies if s not in STRATEGIES]
    if unknown:
        raise RefineError(f"--strategies: unknown {unknown}; allowed: {', '.join(STRATEGIES)}")
    base = RefineRequest(agent=agent, generations=generations, candidates=candidates, sigma=sigma, seed=seed,
                         sigma_is_variance=sigma_is_variance, scenario=scenario)
    for name in strategies:
        replace(base, strategy=name)  # validates (e.g. an odd S for the antithetic strategies)
    setups = [{"index": i, "name": f"{i:02d}-{name}", "strategy": name, "generations": generations,
               "candidates": candidates, "sigma": sigma} for i, name in enumerate(strategies, 1)]
    _sweep_start(out, {"grid": "strategies", "agent": agent, "seed": seed, "sigma_is_variance": sigma_is_variance,
                       "setups": setups} | ({} if scenario is None else {"scenario": scenario}), log)
    results = _run_setups(out, base, setups, log, progress, chunk, devices, backend)
    start = results[0]["summary"]["start"]
    header = ["strategy", "evaluations", "sigma", "std", "evasion_distance_m", "residual_velocity_mps",
              "improvement_mps", "better_than_initial", "successes", "best_attempt", "wall_s"]
    rows = [[r["strategy"], r["summary"]["evaluations"], sigma, r["summary"]["std"],
             r["summary"]["best"]["evasion_distance_m"], r["summary"]["best"]["residual_velocity_mps"],
             r["summary"]["improvement_mps"], r["summary"]["better_than_initial"], r["summary"]["successes"],
             r["summary"]["best_attempt"], r["summary"]["wall_s"]] for r in results]
    write_table(out / "strategies", header, rows,
                f"Strategies at equal budgets (G={generations} x S={candidates}), start "
                f"{start['evasion_distance_m']:.4f} m / {start['residual_velocity_mps']:.4f} m/s; the reported "
                f"solution is the best escaping candidate ever evaluated")
    from evade.experiments.figures import plot_strategies

    plot_strategies(out / "strategies.png", [(r["strategy"], record_rows(read_attempts(Path(r["dir"]) / "attempts.csv")),
                                              r["summary"]["evaluations"]) for r in results])
    best = _copy_best(out, results)
    summary = {"grid": "strategies", "start": start, "best_strategy": best["strategy"],
               "rows": [dict(zip(header, r)) for r in rows]}
    write_json(out / "summary.json", summary)
    log(f"strategies compared in {out / 'strategies.md'}")
    return summary
