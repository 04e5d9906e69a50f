"""`evade sweep ppo`: the paper's 24 PPO configurations (Tables 1, 2 and 5), batched.

The members of a sweep are (configuration, seed) pairs. Those that share an architecture form a
*group* and train in one compiled call, vmapped over (l_B, k, seed). Each group runs in its own
worker process: the memory of one architecture is given back before the next, and a process that had
compiled and run several architectures' vmapped trainings in a row was seen to hang waiting on a
result (jax 0.10.2, CPU), which one process per group never did. A group is a unit of work of
evade.experiments.distributed: with `--backend local` (the default) the groups run one after another
as `python -m evade.experiments.sweep GROUP_DIR` under a watchdog that restarts a stalled worker from
its checkpoint; with `--backend ray` they run at once as Ray tasks (`run_group_task`, one fresh worker
process each), which Ray retries from the group checkpoint when a worker or node dies. The Ray tasks
read and write `--out` themselves, so it must be on a filesystem that every node mounts at the same
path (docs/distributed.md).

Layout of `--out DIR`:
- `sweep.json`: the request (grid, budget, seeds, PPO config); a rerun with the same request resumes,
  a different one is refused.
- `groups/<arch>/`: `spec.json`, the group's batched `checkpoint.msgpack` (every N updates; resume),
  `done.json` when finished (wall time, peak memory); on Ray `attempts.jsonl`, a line per attempt
  (host, pid, Ray node, the update it resumed from).
- `runs/c<index>-s<seed>/`: each member as a run of `evade train ppo` (`run.json`,
  `checkpoint.msgpack`, `episodes.csv`, and with `eval_every` `evaluations.csv` and `best.msgpack`,
  its best evaluated state), so `evade evaluate` and `evade refine` take it.
- `members.csv` (each member's best evaluation and its final policy's outcome), `table5.csv`/
  `table5.md` (the paper's numbers beside ours, mean +- std over seeds), `best/` (the best escaping
  agent, at its best evaluated state) with `best.json`, `training_curves.png` (the paper's Fig. 9, PPO).
"""

from __future__ import annotations

import hashlib
import json
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, replace
from functools import partial
from pathlib import Path
from typing import Callable

import numpy as np

from evade.experiments.distributed import Backend, Unit, backend_or_local, run_resumable, where
from evade.experiments.paper import paper_tables
from evade.experiments.tables import write_table
from evade.files import write_json


@dataclass(frozen=True)
class Configuration:
    """One row of the paper's Table 5."""

    index: int
    arch: tuple[int, ...]
    lr0: float
    k: float


def paper_grid() -> list[Configuration]:
    """Table 5's 24 configurations, in its order (Table 1's architectures x Table 2's schedules)."""
    return [Configuration(int(r["index"]), tuple(int(n) for n in r["architecture"][1:-1]), float(r["lr0"]), float(r["k"]))
            for r in paper_tables()["table5_ppo"]]


def member_name(index: int, seed: int) -> str:
    return f"c{index:02d}-s{seed}"


def arch_name(arch: tuple[int, ...]) -> str:
    return "x".join(str(n) for n in arch)


# --------------------------------------------------------------------------------------------------
# The worker: one group (one architecture) in one process.


def run_group(group_dir: Path, progress: bool = True, heartbeat: Path | None = None) -> dict:
    """Train the members of `group_dir/spec.json` together (`training.train_loop`, batched), resuming
    from the group checkpoint; then write each member as a run of `evade train ppo`. The heartbeat
    file (default group_dir/heartbeat) is touched after the first compile and every checkpoint."""
    import jax.numpy as jnp

    from evade.engagement.config import ScenarioConfig
    from evade.engagement.scenario import build_scenario
    from evade.environment.env import EscapeEnv
    from evade.experiments import training
    from evade.learners import checkpoint as ckpt
    from evade.learners.common import LearningRateSchedule
    from evade.learners.ppo import PPO, PPOConfig

    group_dir = Path(group_dir)
    spec = json.loads((group_dir / "spec.json").read_text())
    cfg = dict(spec["config"])
    cfg["arch"] = tuple(cfg["arch"])
    config = PPOConfig(**cfg)
    scenario = build_scenario(ScenarioConfig.from_dict(spec["scenario"]))
    env = EscapeEnv()
    learner = PPO(config, env)
    members = []
    for m in spec["members"]:
        schedule = LearningRateSchedule(jnp.float32(m["lr0"]), jnp.float32(m["k"]))
        members.append(training.Member(Path(spec["runs_dir"]) / member_name(m["index"], m["seed"]), schedule,
                                       m["seed"], training.run_meta(config, schedule, m["seed"], scenario, env)))
    result = training.train_loop(learner, scenario, members, group_dir / ckpt.FILENAME, {"spec": spec},
                                 batched=True, checkpoint_every=int(spec["checkpoint_every"]),
                                 eval_every=int(spec.get("eval_every", 0)) or None, progress=progress,
                                 heartbeat=group_dir / HEARTBEAT if heartbeat is None else heartbeat)
    ts, wall_s = result["state"], result["wall_s"]
    # Every member as a run of `evade train ppo`; its wall time is its share of the group's.
    for i, m in enumerate(members):
        mine = training.member_state(ts, i)
        ckpt.save(m.out / ckpt.FILENAME, mine, {"run": m.meta, "update": int(mine.update),
                                                "env_steps": int(mine.update) * config.batch_size,
                                                "wall_s": round(wall_s / len(members), 3),
                                                "wall_s_note": f"the group's wall time / {len(members)} members"})
    done = {"wall_s": round(wall_s, 1), "members": len(members),
            "env_steps": result["updates"] * config.batch_size * len(members),
            "peak_rss_mib": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)}
    write_json(group_dir / "done.json", done)
    return done


# --------------------------------------------------------------------------------------------------
# The sweep: groups in worker processes, then evaluation, Table 5, the best agent and the curves.


class SweepError(ValueError):
    """A sweep cannot run as asked (a different request in --out, or a worker failed)."""


HEARTBEAT = "heartbeat"
ATTEMPTS = "attempts.jsonl"
STALL_EXIT = 75
"""The exit status of a Ray worker that ended itself after a stall (Ray then retries its group)."""


def _run_worker(gdir: Path, progress: bool, stall_timeout_s: float, log, max_restarts: int = 3) -> None:
    """Run one group's worker process; restart it from its checkpoint if it stalls.

    A stall: no heartbeat (written after the first compiled call and after every chunk) for
    stall_timeout_s. Seen on this machine (jax 0.10.2, CPU): a worker's main thread waiting forever
    on a result buffer while every XLA thread sat idle (a hang in the runtime, not a slow step); a
    restart resumes from the last checkpoint and loses at most one checkpoint interval."""
    cmd = [sys.executable, "-m", "evade.experiments.sweep", str(gdir)] + ([] if progress else ["--quiet"])
    for attempt in range(max_restarts + 1):
        (gdir / HEARTBEAT).unlink(missing_ok=True)
        started = time.time()
        proc = subprocess.Popen(cmd)
        while proc.poll() is None:
            try:
                proc.wait(timeout=2.0)  # returns as soon as the worker exits: the loop ends, then `else`
                continue
            except subprocess.TimeoutExpired:
                pass
            except KeyboardInterrupt:  # the worker got Ctrl-C too: let it save its checkpoint first
                try:
                    proc.wait(timeout=120)
                except subprocess.TimeoutExpired:
                    proc.kill()
                raise
            beat = gdir / HEARTBEAT
            last = beat.stat().st_mtime if beat.exists() else started
            if time.time() - last > stall_timeout_s:
                proc.kill()
                proc.wait()
                log(f"\nworker {gdir.name} made no progress for {stall_timeout_s:.0f} s: killed, restarting "
                    f"from its checkpoint ({attempt + 1}/{max_restarts})")
                break
        else:
            if proc.returncode != 0:
                raise SweepError(f"the worker for {gdir.name} failed (exit {proc.returncode}); "
                                 f"rerun the same command to resume")
            return
    raise SweepError(f"the worker for {gdir.name} stalled {max_restarts + 1} times; rerun the same command to resume")


def _stall_guard(beat: Path, stall_timeout_s: float, name: str, stop: threading.Event) -> None:
    """End this process if `beat` is not touched for stall_timeout_s (the local watchdog's rule)."""
    started = time.time()
    while not stop.wait(min(2.0, stall_timeout_s / 4)):
        last = beat.stat().st_mtime if beat.exists() else started
        if time.time() - last > stall_timeout_s:
            print(f"\nworker {name} made no progress for {stall_timeout_s:.0f} s: ending its process, so that Ray "
                  f"retries the group from its checkpoint", file=sys.stderr, flush=True)
            os._exit(STALL_EXIT)


def run_group_task(group_dir: str, stall_timeout_s: float) -> dict:
    """A group as a Ray task (--backend ray): `run_group` in this worker process, which Ray starts for
    the group alone (as the local backend starts its subprocess) and retries when it or its node
    dies; `run_group` resumes from the group checkpoint, so a retry loses at most one checkpoint
    interval. Each attempt appends where it ran and the update it resumed from to attempts.jsonl.

    Ray retries a dead worker, not a hung one, so the local watchdog's rule stays here as a guard: no
    heartbeat for stall_timeout_s ends the worker process (exit STALL_EXIT), which Ray then retries
    like any other death. The heartbeat is a node-local file: a shared filesystem's clock is not the
    node's."""
    from evade.learners import checkpoint as ckpt

    gdir = Path(group_dir)
    if not (gdir / "spec.json").exists():
        raise SweepError(f"{gdir / 'spec.json'} is not on {where()['host']}: --out must be on a filesystem that "
                         f"every node mounts at the same path (docs/distributed.md)")
    start = 0
    if ckpt.exists(gdir / ckpt.FILENAME):
        try:
            start = int(ckpt.read_meta(gdir / ckpt.FILENAME)[0].get("update", 0))
        except (ckpt.CheckpointError, OSError):  # damaged or mid-rename: run_group takes the previous one
            start = -1
    with open(gdir / ATTEMPTS, "a") as f:
        f.write(json.dumps({**where(), "start_update": start, "started": round(time.time(), 3)}) + "\n")
    # One name per group, so that a killed attempt's file is the next attempt's on this node, not litter.
    beat = Path(tempfile.gettempdir()) / f"evade-heartbeat-{hashlib.sha1(str(gdir).encode()).hexdigest()[:16]}"
    beat.unlink(missing_ok=True)
    stop = threading.Event()
    threading.Thread(target=_stall_guard, args=(beat, stall_timeout_s, gdir.name, stop), daemon=True).start()
    try:
        return run_group(gdir, progress=False, heartbeat=beat)
    finally:
        stop.set()
        beat.unlink(missing_ok=True)


def sweep_ppo(out: Path, scenario, config, grid: list[Configuration], seeds: int = 1, checkpoint_every: int = 10,
              log: Callable[[str], None] = print, progress: bool = True, stall_timeout_s: float = 900.0,
              eval_every: int = 1, backend: Backend | None = None) -> dict:
    """Run (or resume) the sweep into `out` and write its tables and figures. `config` is a PPOConfig
    whose `arch` is replaced per group. A worker with no heartbeat for `stall_timeout_s` (it covers
    the first compilation) is restarted from its checkpoint. Every `eval_every` updates (0: never)
    each member's deterministic policy is flown (all members in one batched call); a member's result
    is its best evaluation (the paper's objective, evade.engagement.outcome.rank) and its `best.msgpack`
    that state. The groups run on `backend` (None: here, one after another); the evaluation and the
    tables here."""
    out = Path(out)
    if seeds < 1:
        raise SweepError(f"--seeds {seeds} must be >= 1")
    if not grid:
        raise SweepError("the grid is empty")
    if not isinstance(eval_every, int) or eval_every < 0:
        raise SweepError(f"--eval-every {eval_every!r} must be a whole number of updates >= 0")
    request = {
        "grid": [{"index": c.index, "arch": list(c.arch), "lr0": c.lr0, "k": c.k} for c in grid],
        "seeds": seeds,
        "config": {k: v for k, v in config.to_dict().items() if k != "arch"},
        "scenario": scenario.config.to_dict(),
        "checkpoint_every": checkpoint_every,
        "eval_every": eval_every,
    }
    req_path = out / "sweep.json"
    if req_path.exists():
        if json.loads(req_path.read_text()) != request:
            raise SweepError(f"{out} holds a different sweep (grid, budget, seeds or config); choose another --out")
        log(f"resuming the sweep in {out}")
    else:
        if out.exists() and any(out.iterdir()):
            raise SweepError(f"{out} is not empty and holds no sweep; choose another --out")
        write_json(req_path, request)

    # Cheapest architectures first (weights per layer pair), so that results come early.
    archs = sorted(dict.fromkeys(c.arch for c in grid), key=lambda a: sum(x * y for x, y in zip(a, a[1:])))
    backend = backend_or_local(backend)
    units, labels = [], {}  # unit name -> (group number, folder, members)

    def started(unit: Unit) -> None:
        gi, gdir, n = labels[unit.name]
        log(f"[group {gi}/{len(archs)}] {gdir.name}: {n} members x {config.total_steps:,} steps")

    def finished(unit: Unit, _=None) -> None:
        gi, gdir, _ = labels[unit.name]
        done = json.loads((gdir / "done.json").read_text())
        log(f"[group {gi}/{len(archs)}] done in {done['wall_s']:.0f} s, peak {done['peak_rss_mib']:.0f} MiB")

    for gi, arch in enumerate(archs, 1):
        gdir = out / "groups" / arch_name(arch)
        members = [{"index": c.index, "lr0": c.lr0, "k": c.k, "seed": s}
                   for c in grid if c.arch == arch for s in range(seeds)]
        spec = {"config": replace(config, arch=arch).to_dict(), "scenario": request["scenario"], "members": members,
                "runs_dir": str((out / "runs").resolve()), "checkpoint_every": checkpoint_every,
                "eval_every": eval_every}
        unit = Unit(f"group {arch_name(arch)}", run_group_task,
                    {"group_dir": str(gdir.resolve()), "stall_timeout_s": stall_timeout_s}, gpu=True,
                    fresh_process=True, local=partial(_run_worker, gdir, progress, stall_timeout_s, log))
        labels[unit.name] = (gi, gdir, len(members))
        if (gdir / "done.json").exists():
            log(f"[group {gi}/{len(archs)}] {arch_name(arch)}: finished earlier")
            finished(unit)
        else:
            if not (gdir / "spec.json").exists():
                write_json(gdir / "spec.json", spec)
            units.append(unit)
    run_resumable(backend, units, SweepError, log=log, on_start=started, on_done=finished)
    groups = {}
    for arch in archs:
        done = out / "groups" / arch_name(arch) / "done.json"
        if not done.exists():  # a Ray task wrote it on a filesystem this machine does not see
            raise SweepError(f"group {arch_name(arch)} finished, but {done} is not here: --out must be on a "
                             f"filesystem that every node mounts at the same path (docs/distributed.md)")
        groups[arch_name(arch)] = json.loads(done.read_text())
    return summarize(out, grid, seeds, config.total_steps, groups, log)


def evaluate_members(out: Path, grid: list[Configuration], seeds: int) -> list[dict]:
    """Each member's final policy (the paper's rule: the parameters after the last update), flown
    again here, beside its best evaluated state during training (`best.msgpack`, a selection; the
    final state when it was not evaluated while training). The unprefixed columns are the best
    evaluation's, the `final_` ones the final policy's (the column names older sweeps wrote)."""
    from evade.learners.flight import fly_agent
    from evade.learners.registry import load_agent
    from evade.experiments.training import BEST_FILENAME
    from evade.learners import checkpoint as ckpt

    rows = []
    for c in grid:
        for s in range(seeds):
            d = out / "runs" / member_name(c.index, s)
            final = fly_agent(load_agent(d)).outcome
            best_path = d / BEST_FILENAME
            o = fly_agent(load_agent(best_path)).outcome if best_path.exists() else final
            update = ckpt.read_meta(best_path)[0].get("update") if best_path.exists() else None
            rows.append({"index": c.index, "seed": s, "architecture": arch_name(c.arch), "lr0": c.lr0, "k": c.k,
                         "evasion_distance_m": o["evasion_distance_m"], "cpa_distance_m": o["cpa_distance_m"],
                         "residual_velocity_mps": o["residual_velocity_mps"],
                         "escaped": bool(o["escaped"]), "crashed": bool(o["crashed"]), "best_update": update,
                         "final_evasion_distance_m": final["evasion_distance_m"],
                         "final_cpa_distance_m": final["cpa_distance_m"],
                         "final_residual_velocity_mps": final["residual_velocity_mps"],
                         "final_escaped": bool(final["escaped"]), "final_crashed": bool(final["crashed"]),
                         "run": str(d)})
    return rows


def _final(row: dict) -> dict:
    """A member's final-policy outcome under the unprefixed names (for the selection rules)."""
    return {"escaped": row["final_escaped"], "crashed": row["final_crashed"],
            "evasion_distance_m": row["final_evasion_distance_m"],
            "residual_velocity_mps": row["final_residual_velocity_mps"]}


def _copy_agent(src: Path, dst: Path, checkpoint: str):
    """A member's run folder copied to `dst` (atomically replaced) with `checkpoint` as its agent, and
    no other state (the final policy's copy drops the member's best.msgpack)."""
    from evade.experiments.training import BEST_FILENAME

    tmp = dst.parent / f".{dst.name}.tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    shutil.copytree(src, tmp)
    if checkpoint != "checkpoint.msgpack":
        (tmp / checkpoint).replace(tmp / "checkpoint.msgpack")
    (tmp / BEST_FILENAME).unlink(missing_ok=True)
    shutil.rmtree(dst, ignore_errors=True)
    tmp.replace(dst)


def _mean_std(values) -> str:
    v = np.asarray(values, float)
    return f"{v.mean():.4f}" if len(v) == 1 else f"{v.mean():.4f} ± {v.std(ddof=1):.4f}"


def summarize(out: Path, grid, seeds: int, steps: int, groups: dict, log=print) -> dict:
    """members.csv, Table 5 (the final policy, the paper's rule, first; the best evaluation during
    training beside it, a named selection), `best/` (the best configuration's final policy: the
    agent the ES stage refines), `best_evaluation/` (the best evaluated state of any member) and
    best.json."""
    from evade.engagement.outcome import best as best_of

    rows = evaluate_members(out, grid, seeds)
    header = list(rows[0].keys())
    write_table(out / "members", header, [[r[h] for h in header] for r in rows], "PPO sweep: every member")
    paper = {r["index"]: r for r in paper_tables()["table5_ppo"]}
    paper_radius_m = paper_tables()["headline"]["capture_radius_m"]  # the paper's verdict, by its own R_c
    t5 = []
    for c in grid:
        mine = [r for r in rows if r["index"] == c.index]
        p = paper.get(c.index, {})
        t5.append([c.index, "-".join(str(n) for n in (8,) + c.arch + (2,)), "relu", int(c.k), c.lr0, steps,
                   _mean_std([r["final_evasion_distance_m"] for r in mine]),
                   _mean_std([r["final_cpa_distance_m"] for r in mine]),
                   _mean_std([r["final_residual_velocity_mps"] for r in mine]),
                   f"{sum(r['final_escaped'] for r in mine)}/{len(mine)}",
                   _mean_std([r["evasion_distance_m"] for r in mine]), _mean_std([r["residual_velocity_mps"] for r in mine]),
                   f"{sum(r['escaped'] for r in mine)}/{len(mine)}",
                   p.get("evasion_distance_m", ""), p.get("residual_velocity_mps", ""),
                   "" if not p else ("yes" if p["evasion_distance_m"] > paper_radius_m else "no")])
    header5 = ["index", "architecture", "activation", "k", "lr0", "steps", "evasion_distance_m", "cpa_distance_m",
               "residual_velocity_mps", "escaped", "best_eval_evasion_distance_m", "best_eval_residual_velocity_mps",
               "best_eval_escaped", "paper_evasion_distance_m", "paper_residual_velocity_mps", "paper_escaped"]
    write_table(out / "table5", header5, t5,
                f"Table 5 analogue: PPO, {steps:,} steps, {seeds} seed(s) (mean ± std), paper beside ours. "
                "The first columns are the final policy (the paper's rule); best_eval_* is each member's best "
                "deterministic evaluation during training (a selection). Escape is judged on the sampled "
                "evasion distance (scenario page); cpa_distance_m is the sub-step closest approach")
    best = best_of([r for r in rows if r["final_escaped"]], key=_final)
    best_eval = best_of([r for r in rows if r["escaped"]])
    if best is not None:
        _copy_agent(Path(best["run"]), out / "best", "checkpoint.msgpack")
    if best_eval is not None:
        evaluated = (Path(best_eval["run"]) / "best.msgpack").exists()
        _copy_agent(Path(best_eval["run"]), out / "best_evaluation", "best.msgpack" if evaluated else "checkpoint.msgpack")
    configs_escaping = sum(any(r["final_escaped"] for r in rows if r["index"] == c.index) for c in grid)
    summary = {"steps": steps, "seeds": seeds, "configurations": len(grid),
               "configurations_escaping": configs_escaping,
               "members_escaping": sum(r["final_escaped"] for r in rows), "members": len(rows),
               "best": None if best is None else {**{k: v for k, v in best.items() if k != "best_update"}, **_final(best),
                                                  "cpa_distance_m": best["final_cpa_distance_m"]},
               "best_evaluation": best_eval,
               "configurations_escaping_best_eval": sum(any(r["escaped"] for r in rows if r["index"] == c.index)
                                                        for c in grid),
               "groups": groups,
               "wall_s": round(sum(g["wall_s"] for g in groups.values()), 1),
               "peak_rss_mib": max(g["peak_rss_mib"] for g in groups.values())}
    write_json(out / "best.json", summary)
    from evade.experiments.figures import plot_sweep_curves

    radius_m = json.loads((out / "sweep.json").read_text())["scenario"]["simulation"]["capture_radius_m"]
    plot_sweep_curves(out / "training_curves.png", training_curves(out, grid), radius_m)
    if best:
        log(f"best final policy: configuration {best['index']} seed {best['seed']}: evasion "
            f"{best['final_evasion_distance_m']:.3f} m, residual {best['final_residual_velocity_mps']:.3f} m/s -> {out / 'best'}")
    else:
        log("no final policy escaped: there is no best agent for the evolution-strategy stage")
    if best_eval:
        log(f"best evaluation during training (a selection): configuration {best_eval['index']} seed "
            f"{best_eval['seed']} update {best_eval['best_update']}: evasion {best_eval['evasion_distance_m']:.3f} m, "
            f"residual {best_eval['residual_velocity_mps']:.3f} m/s -> {out / 'best_evaluation'}")
    log(f"{configs_escaping}/{len(grid)} configurations' final policies escape (any seed); tables in {out / 'table5.md'}")
    return summary


def training_curves(out: Path, grid) -> list[dict]:
    """Seed 0 of every configuration as a curve of `figures.plot_sweep_curves` (Fig. 9, PPO part):
    coloured by architecture, cheapest first."""
    archs = sorted(dict.fromkeys(c.arch for c in grid), key=lambda a: sum(x * y for x, y in zip(a, a[1:])))
    return [{"episodes": out / "runs" / member_name(c.index, 0) / "episodes.csv", "group": archs.index(c.arch),
             "lr0": c.lr0, "k": c.k, "label": f"{c.index}: {arch_name(c.arch)} lr0 {c.lr0:g} k {c.k:g}"}
            for c in grid]


def main(argv: list[str]) -> int:
    if not argv or argv[0].startswith("-"):
        print("usage: python -m evade.experiments.sweep GROUP_DIR [--quiet]", file=sys.stderr)
        return 2
    from evade.experiments.training import RunError, TrainingInterrupted

    try:
        run_group(Path(argv[0]), progress="--quiet" not in argv)
    except TrainingInterrupted:  # Ctrl-C reaches the worker too: its state is saved, the parent says how to resume
        return 130
    except RunError as err:  # a non-finite update: the parent reports the exit code, the message is here
        print(f"\nworker {argv[0]}: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    import evade  # noqa: F401  (x64 and device setup before jax is used)

    sys.exit(main(sys.argv[1:]))
