"""`evade reproduce`: the paper end to end, stage by stage, under one output folder, and the report.

Stages, in order: the scenario calibration (Table 4 analogue), the reference engagements (no manoeuvre
and the full pull-up, Fig. 4 analogue), the PPO sweep (Table 5, Fig. 9), the comparison learners SAC
and DDPG (Fig. 9), the ES refinement (Tables 6 and 7, Figs. 10 and 11), beyond the paper the optimal
open-loop escape with the classical manoeuvres and every agent's gap to it, and robustness on held-out engagements (a randomised agent
against the paper-style ones, heatmaps, and, with robustness.reference_samples, the side by side against the per-engagement optimum
with a robust law: a training sample's optima distilled and flown under the shield), then the report (REPORT.md, report.html).

Each stage records that it finished in `stages/<stage>.json` (written last, atomically); a rerun
skips finished stages and `--force STAGE` reruns one. The learning stages resume from their own
checkpoints, so a run killed mid-stage (even kill -9) loses at most one checkpoint interval. Every
table and checkpoint is written to a temporary file and renamed. A stage that is not built is
reported as not run, never faked; numbers a stage did not measure are not shown.
"""

from __future__ import annotations

import json
import math
import re
import shutil
import time
import tomllib
import typing
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Callable

from evade.engagement.config import shown_number
from evade.engagement.scenario import Scenario
from evade.experiments import engagements, report, tables

STAGES = ("calibration", "reference", "ppo_sweep", "sac_ddpg", "es_refinement", "optimum", "robustness", "report")

class ReproduceError(ValueError):
    """A bad preset, budget or stage name, or an output folder that holds another request."""


@dataclass(frozen=True)
class _Section:
    """One table of budgets ([ppo], ...): typed fields, read also as the JSON dict (b["ppo"]["steps"])."""

    def __getitem__(self, name: str):
        return self.to_dict()[name]

    def to_dict(self) -> dict:
        return {f.name: list(v) if isinstance(v := getattr(self, f.name), tuple) else v for f in fields(self)}


@dataclass(frozen=True)
class PPOBudget(_Section):
    """The PPO sweep (`evade sweep ppo`) of the stage ppo_sweep."""

    configs: tuple[int, ...]
    """Table 5 indices (1-24) to train."""
    steps: int
    """Environment steps per run."""
    seeds: int
    """Seeds per configuration."""
    num_envs: int
    rollout_steps: int
    checkpoint_every: int

    def config(self, arch: tuple[int, ...]):
        from evade.learners.ppo import PPOConfig

        return PPOConfig(arch=arch, total_steps=self.steps, num_envs=self.num_envs, rollout_steps=self.rollout_steps)


@dataclass(frozen=True)
class ComparisonBudget(_Section):
    """SAC and DDPG beside PPO (`evade compare`)."""

    algos: tuple[str, ...]
    steps: int


@dataclass(frozen=True)
class ESBudget(_Section):
    """The ES refinement: Table 6 setups to run, or (setups empty) one refinement at this budget."""

    setups: tuple[int, ...]
    generations: int
    candidates: int
    sigma: float


@dataclass(frozen=True)
class OptimumBudget(_Section):
    """`evade optimize`'s settings (evade.engagement.optimize.OptimizeConfig; the others its defaults)."""

    starts: int
    block_steps: tuple[int, ...]
    iterations: tuple[int, ...]
    learning_rate: tuple[float, ...]
    polish_rounds: int

    def config(self):
        """The optimum stage's OptimizeConfig (ReproduceError if these budgets do not make one)."""
        from evade.engagement.optimize import OptimizeConfig

        try:
            return OptimizeConfig(**{f.name: getattr(self, f.name) for f in fields(self)})
        except (TypeError, ValueError) as err:
            raise ReproduceError(f"optimum budgets {self.to_dict()}: {err}") from err


@dataclass(frozen=True)
class RobustnessBudget(_Section):
    """The randomised PPO agent's training budget (64x64, lr0 1e-3, k 2, the robustness Domain), the
    held-out sample's size and the range x aspect grid of the heatmaps."""

    steps: int
    num_envs: int
    samples: int
    grid: tuple[int, ...]
    """Ranges x aspects of the heatmaps."""
    reference_samples: int = 0
    """Engagements (seed 1) of the side by side against the per-engagement optimum (`evade
    escapability`; docs/robustness.md); 0: none."""

    def __post_init__(self):
        if len(self.grid) != 2 or min(self.grid) < 2:
            raise ReproduceError(f"robustness.grid = {list(self.grid)}: expected [ranges, aspects], each >= 2")

    def config(self):
        from evade.learners.ppo import PPOConfig

        return PPOConfig(arch=(64, 64), total_steps=self.steps, num_envs=self.num_envs)


@dataclass(frozen=True)
class Budgets:
    """Every stage's budgets: one typed table per section of the TOML file."""

    ppo: PPOBudget
    comparison: ComparisonBudget
    es: ESBudget
    optimum: OptimumBudget
    robustness: RobustnessBudget

    def __getitem__(self, section: str) -> _Section:
        return getattr(self, section)

    def to_dict(self) -> dict:
        """The JSON of reproduce.json and summary.json (tuples as lists)."""
        return {f.name: getattr(self, f.name).to_dict() for f in fields(self)}


PRESETS: dict[str, Budgets] = {
    "smoke": Budgets(
        ppo=PPOBudget(configs=(1,), steps=16384, seeds=1, num_envs=16, rollout_steps=64, checkpoint_every=2),
        comparison=ComparisonBudget(algos=("sac", "ddpg"), steps=4096),
        es=ESBudget(setups=(), generations=3, candidates=8, sigma=0.01),
        optimum=OptimumBudget(starts=2, block_steps=(100,), iterations=(4,), learning_rate=(0.08,), polish_rounds=0),
        # 10 updates of 16 x 64 steps: one chunk of the training loop (16 updates compiled a second one)
        robustness=RobustnessBudget(steps=10240, num_envs=16, samples=32, grid=(3, 3)),
    ),
    "quick": Budgets(
        ppo=PPOBudget(configs=(1, 7, 13, 19), steps=2_000_000, seeds=2, num_envs=64, rollout_steps=64,
                      checkpoint_every=10),
        comparison=ComparisonBudget(algos=("sac", "ddpg"), steps=200_000),
        es=ESBudget(setups=(), generations=50, candidates=50, sigma=0.01),
        optimum=OptimumBudget(starts=4, block_steps=(100, 25), iterations=(100, 60), learning_rate=(0.08, 0.04),
                              polish_rounds=5),
        robustness=RobustnessBudget(steps=1_000_000, num_envs=64, samples=256, grid=(11, 13), reference_samples=64),
    ),
    "paper": Budgets(
        ppo=PPOBudget(configs=tuple(range(1, 25)), steps=3_500_000, seeds=1, num_envs=64, rollout_steps=64,
                      checkpoint_every=10),
        comparison=ComparisonBudget(algos=("sac", "ddpg"), steps=3_500_000),
        es=ESBudget(setups=tuple(range(1, 13)), generations=200, candidates=200, sigma=0.01),
        optimum=OptimumBudget(starts=32, block_steps=(100, 25, 5, 1), iterations=(120, 80, 60, 60),
                              learning_rate=(0.08, 0.04, 0.02, 0.01), polish_rounds=20),
        robustness=RobustnessBudget(steps=3_500_000, num_envs=64, samples=1024, grid=(11, 13),
                                    reference_samples=1024),
    ),
}
"""Budgets of each preset. smoke: 3-6 minutes on a 2-core machine, the other core idle or busy (the
tests run it); quick (the default): at most 20 minutes on a 2-core machine, PPO escaping; paper:
Tables 1-3, 5 and 6 in full. es.setups lists Table 6 setups to run (all 12 for paper); when empty,
one refinement with generations, candidates and sigma. optimum: the paper preset's are OptimizeConfig's defaults, the others a coarser grid and fewer
starts, so their optimum is a lower bound on the true one."""


ZERO_ALLOWED = frozenset({"robustness.reference_samples"})
"""Budgets for which 0 means "skip it"; every other number must be positive."""


def _type_name(tp) -> str:
    """The budget's type in words, with its article."""
    return "a list" if typing.get_origin(tp) is tuple else {int: "a whole number", float: "a number"}.get(tp, f"a {tp.__name__}")


def _finite(value) -> bool:
    """A finite number that a float can hold (a 400-digit integer is not a budget)."""
    return abs(value) < 1e300 if isinstance(value, int) else math.isfinite(value)


def _check(key: str, value, tp, old, source: str):
    """`value` as the field's type (an int where a float is asked; a list for a tuple), or the error."""
    if typing.get_origin(tp) is tuple:
        item = typing.get_args(tp)[0]
        ok = isinstance(value, list) and all(isinstance(v, item) and not isinstance(v, bool)
                                             or item is float and isinstance(v, int) and not isinstance(v, bool)
                                             for v in value)
        if not ok:
            what = {int: "whole numbers", float: "numbers"}.get(item, f"{item.__name__} values")
            raise ReproduceError(f"{source}: {key} = {value!r} must be a list of {what} like {list(old)!r}")
        if item in (int, float) and not all(_finite(v) for v in value):
            raise ReproduceError(f"{source}: {key} must hold finite numbers (no nan, inf or integers past float range)")
        return tuple(item(v) for v in value)
    if tp is int and isinstance(value, float) and value.is_integer():
        value = int(value)  # 1e6 and 3.5e6 are whole numbers
    if isinstance(value, bool) or not (isinstance(value, tp) or tp is float and isinstance(value, int)):
        raise ReproduceError(f"{source}: {key} = {value!r} must be {_type_name(tp)} like {old!r}")
    if tp in (int, float) and not _finite(value):
        raise ReproduceError(f"{source}: {key} = {shown_number(value)} must be a finite number")
    if tp in (int, float) and not (value > 0 or value == 0 and key in ZERO_ALLOWED):
        raise ReproduceError(f"{source}: {key} = {value!r} must be {'0 or more' if key in ZERO_ALLOWED else 'positive'}")
    return tp(value)


def load_budgets(preset: str, toml_path: str | None = None, overrides: list[str] | None = None) -> Budgets:
    """The preset's budgets, then a TOML file's tables ([ppo], [comparison], [es], [optimum],
    [robustness]), then KEY=VALUE overrides (e.g. ppo.steps=200000, ppo.configs=[1,7]); every key
    and type is checked."""
    if preset not in PRESETS:
        raise ReproduceError(f"--preset {preset!r}; choose one of {', '.join(PRESETS)}")
    b = PRESETS[preset]
    items: list[tuple[str, object, str]] = []
    if toml_path:
        try:
            data = tomllib.loads(Path(toml_path).read_text())
        except OSError as err:
            raise ReproduceError(f"--budgets {toml_path}: cannot read it: {err.strerror or err}") from None
        except UnicodeDecodeError:
            raise ReproduceError(f"--budgets {toml_path}: not text (TOML is UTF-8); is it the right file?") from None
        except (ValueError, RecursionError) as err:  # TOMLDecodeError, an integer past 4300 digits, deep nesting
            why = "nested too deeply" if isinstance(err, RecursionError) else err
            raise ReproduceError(f"--budgets {toml_path}: not valid TOML: {why}") from None
        for section, values in data.items():
            if not isinstance(values, dict):
                raise ReproduceError(f"--budgets {toml_path}: {section!r} must be a table such as [ppo]")
            items += [(f"{section}.{k}", v, toml_path) for k, v in values.items()]
    for text in overrides or []:
        key, sep, raw = text.partition("=")
        if not sep or not key.strip():
            shown = text if len(text) <= 60 else text[:57] + "..."
            raise ReproduceError(f"--budget {shown!r}: expected KEY=VALUE, e.g. ppo.steps=200000")
        try:
            value = json.loads(raw)
        except RecursionError:
            raise ReproduceError(f"--budget {key.strip()}: the value is nested too deeply") from None
        except ValueError:  # not JSON (or an integer past 4300 digits): the text itself, which _check refuses
            value = raw
        items.append((key.strip(), value, "--budget"))
    sections = {f.name: f.type for f in fields(Budgets)}
    for key, value, source in items:
        section, _, name = key.partition(".")
        table = getattr(b, section) if section in sections else None
        hints = typing.get_type_hints(type(table)) if table is not None else {}
        if name not in hints:
            known = ", ".join(f"{s}.{f.name}" for s in sections for f in fields(getattr(b, s)))
            raise ReproduceError(f"{source}: unknown budget {key!r}; known: {known}")
        old = getattr(table, name)
        b = replace(b, **{section: replace(table, **{name: _check(key, value, hints[name], old, source)})})
    _check_stages(b)
    return b


def _check_stages(b: Budgets) -> None:
    """What each stage builds from its budgets, built now: a budget that a stage would refuse minutes
    into the pipeline (after the stages before it have written their files) is refused before any."""
    from evade.experiments.refine import paper_setups
    from evade.experiments.sweep import paper_grid
    from evade.learners.registry import LEARNERS

    def one(field_: str, values: tuple, allowed: set, what: str) -> None:
        if not values:
            raise ReproduceError(f"{field_} = []: name at least one {what}")
        unknown = sorted(set(values) - allowed, key=str)
        if unknown or len(set(values)) != len(values):
            raise ReproduceError(f"{field_} = {list(values)}: {what}s are {', '.join(map(str, sorted(allowed, key=str)))}, "
                                 f"each once")

    one("ppo.configs", b.ppo.configs, {c.index for c in paper_grid()}, "Table 5 configuration")
    one("comparison.algos", b.comparison.algos, set(LEARNERS) - {"ppo"}, "comparison learner")
    if b.es.setups:
        one("es.setups", b.es.setups, {s["index"] for s in paper_setups()}, "Table 6 setup")
    archs = {c.arch for c in paper_grid() if c.index in b.ppo.configs}
    builds = [("ppo", lambda arch=arch: b.ppo.config(arch)) for arch in archs]
    builds += [("comparison", lambda algo=algo: LEARNERS[algo][1](total_steps=b.comparison.steps))
               for algo in b.comparison.algos]
    builds += [("robustness", b.robustness.config)]
    for section, build in builds:
        try:
            build()
        except (TypeError, ValueError) as err:  # a config's check, e.g. fewer steps than one update
            text = re.sub(r"\b(ppo|sac|ddpg)\.total_steps\b", f"{section}.steps", str(err))
            raise ReproduceError(f"budgets: {text}") from None
    b.optimum.config()


def budgets(preset: str, toml_path: str | None = None, overrides: list[str] | None = None) -> dict:
    """`load_budgets` as the JSON dict that reproduce.json records."""
    return load_budgets(preset, toml_path, overrides).to_dict()


def optimize_config(b: Budgets):
    """The optimum stage's OptimizeConfig from the budgets (ReproduceError if they do not make one)."""
    return b.optimum.config()


# --------------------------------------------------------------------------------------------------
# Stages. Each returns {"headline": {...}, "sections": [(title, [relative paths of .md tables and
# .png figures])]}; the report is assembled from these records.


def _stage_calibration(scenario: Scenario, out: Path, b: Budgets, log) -> dict:
    engagements.write_calibration(scenario, out)
    return {"headline": {}, "sections": [
        ("Initial state (Table 4) and calibration", ["initial_state.md", "calibration.md"])]}


def _stage_reference(scenario: Scenario, out: Path, b: Budgets, log) -> dict:
    outcomes = engagements.run_reference_engagements(scenario, out)
    for name, o in outcomes.items():
        log(f"      {name}: evasion {o['evasion_distance_m']:.3f} m, residual {o['residual_velocity_mps']:.3f} m/s, "
            f"escaped {o['escaped']}")
    figs = [f"figures/{n}_{k}.png" for n in outcomes for k in ("distance", "trajectory", "commands")]
    return {"headline": {"outcomes": outcomes},
            "sections": [("Reference engagements (Fig. 4 analogue)", ["engagements.md"] + figs)]}


def _stage_ppo_sweep(scenario: Scenario, out: Path, b: Budgets, log, backend=None) -> dict:
    from evade.experiments.sweep import paper_grid, sweep_ppo

    p = b.ppo
    wanted = set(p.configs)
    grid = [c for c in paper_grid() if c.index in wanted]
    if len(grid) != len(wanted):
        raise ReproduceError(f"ppo.configs = {list(p.configs)}: Table 5 indices are 1-24")
    summary = sweep_ppo(out / "ppo_sweep", scenario, p.config(grid[0].arch), grid, seeds=p.seeds,
                        checkpoint_every=p.checkpoint_every, log=log, backend=backend)
    keys = ("index", "seed", "evasion_distance_m", "residual_velocity_mps")
    best, best_eval = summary["best"], summary["best_evaluation"]
    head = {"configurations_escaping": summary["configurations_escaping"], "configurations": summary["configurations"],
            "best": None if best is None else {k: best[k] for k in keys},
            "best_evaluation": None if best_eval is None else {k: best_eval[k] for k in keys + ("best_update",)},
            "wall_s": summary["wall_s"], "peak_rss_mib": summary["peak_rss_mib"]}
    return {"headline": head, "sections": [("PPO sweep (Table 5)", ["ppo_sweep/table5.md"]),
                                           ("PPO training curves (Fig. 9, PPO)", ["ppo_sweep/training_curves.png"])]}


def _sweep_agent(out: Path, b: Budgets) -> tuple[Path, bool]:
    """The PPO agent the stages after the sweep start from, and whether it escapes: the sweep's best
    (`ppo_sweep/best`, an escaping final policy) or, when no member escaped (e.g. the smoke preset),
    its first member (the lowest configuration, seed 0), which stands in for it."""
    from evade.learners import checkpoint as ckpt

    best = out / "ppo_sweep" / "best"
    if (best / ckpt.FILENAME).exists():
        return best, True
    return out / "ppo_sweep" / "runs" / f"c{min(b.ppo.configs):02d}-s0", False


def _stage_sac_ddpg(scenario: Scenario, out: Path, b: Budgets, log) -> dict:
    """SAC and DDPG at the comparison budget beside PPO, with the paper's Fig. 9. PPO is the sweep's
    best agent; when no member escaped (e.g. the smoke preset), its first member stands in, as in the
    ES and robustness stages (a PPO trained here at the comparison budget would be a fourth network
    to compile and train for a row that the sweep already has)."""
    from evade.experiments.compare import compare

    ppo, escaped = _sweep_agent(out, b)
    note = None if escaped else f"no PPO agent escaped; {ppo.name} stands in for PPO"
    if note:
        log(f"      {note}")
    algos = ["ppo"] + [a for a in b.comparison.algos if a != "ppo"]
    result = compare(out / "comparison", scenario, algos, steps=b.comparison.steps, seed=0, runs={"ppo": ppo},
                     log=log)
    head = {r["algo"]: {k: r[k] for k in ("evasion_distance_m", "residual_velocity_mps", "escaped", "wall_s")}
            for r in result["rows"]}
    if note:
        head["note"] = note
    return {"headline": head, "sections": [("PPO, SAC and DDPG (Fig. 9)", ["comparison/comparison.md",
                                                                         "comparison/fig9.png"])]}


def _stage_es(scenario: Scenario, out: Path, b: Budgets, log, backend=None) -> dict:
    """The ES refinement of the sweep's best agent: Table 6's setups (paper preset), each a unit of
    work on `backend`, or one refinement (here)."""
    from evade.experiments.refine import RefineRequest, refine, refine_sweep_paper
    from evade.learners import checkpoint as ckpt

    # No member escaped (e.g. the smoke preset): refine the first member; the search keeps the best
    # escaping candidate it finds, if any.
    best, escaped = _sweep_agent(out, b)
    note = None if escaped else f"no PPO agent escaped; refining {best.name}, which does not escape"
    if note:
        log(f"      {note}")
    e = b.es
    if e.setups:
        summary = refine_sweep_paper(out / "es", str((best / ckpt.FILENAME).resolve()), only=list(e.setups), log=log,
                                     backend=backend)
        return {"headline": {k: summary[k] for k in ("evaluations", "wall_s") if k in summary},
                "sections": [("ES refinement (Table 6)", ["es/table6.md"]),
                             ("ES record of the best setup (Table 7, Fig. 10) and commands (Fig. 11)",
                              ["es/table7.md", "es/fig10.png", "es/fig11.png"])]}
    request = RefineRequest(agent=str((best / ckpt.FILENAME).resolve()), generations=e.generations,
                            candidates=e.candidates, sigma=e.sigma)
    summary = refine(out / "es", request, log=log)
    head = {k: summary[k] for k in ("start", "best", "evaluations", "wall_s") if k in summary}
    if note:
        head["note"] = note
    return {"headline": head, "sections": [("ES refinement: successful attempts (Table 7, Fig. 10) and commands "
                                            "(Fig. 11)", ["es/record.md", "es/evolution.png", "es/commands.png"])]}


def _learned_agents(out: Path) -> dict[str, Path]:
    """The agents the learning stages saved: the sweep's best PPO agent, SAC's and DDPG's best
    evaluated checkpoints, and the ES-refined agent."""
    agents = {"PPO (sweep best)": out / "ppo_sweep" / "best" / "checkpoint.msgpack"}
    for algo in ("sac", "ddpg"):
        run = out / "comparison" / "runs" / algo
        agents[algo.upper()] = run / "best.msgpack" if (run / "best.msgpack").exists() else run / "checkpoint.msgpack"
    es_dir = out / "es" / "best" if (out / "es" / "best").exists() else out / "es"
    agents["ES-enhanced PPO"] = es_dir / "checkpoint.msgpack"
    return {name: path for name, path in agents.items() if path.exists()}


def _stage_optimum(scenario: Scenario, out: Path, b: Budgets, log) -> dict:
    """Beyond the paper: the optimal open-loop escape, the classical manoeuvres and every learned
    agent's gap to the optimum (evade optimize)."""
    from evade.learners.flight import fly_agent
    from evade.learners.registry import load_agent
    from evade.experiments.optimum import bound_violations, run_optimum_stage, write_gap_table

    flights = {name: fly_agent(load_agent(path)) for name, path in _learned_agents(out).items()}
    config = b.optimum.config()
    # The learned agents' flights seed starts: the optimum is then at least as good as each of them.
    warm = [t for t in flights.values() if t.outcome["escaped"]][: config.starts]
    stage = run_optimum_stage(scenario, out / "optimum", config, log, strict=False, warm_starts=warm)
    agents = {name: t.outcome for name, t in flights.items()}
    head = {"optimum": {k: stage["optimum"][k] for k in ("evasion_distance_m", "residual_velocity_mps", "escaped")},
            "agents": {n: {k: a[k] for k in ("evasion_distance_m", "residual_velocity_mps", "escaped")}
                       for n, a in agents.items()}}
    paths = [f"optimum/{p}" for p in stage["paths"]]
    beaten = stage["beaten"] + bound_violations(stage["optimum"], agents)
    if beaten:
        # The reduced budgets (smoke, quick) can stop short of the optimum; say so rather than fail.
        head["note"] = (f"{', '.join(beaten)} beat this optimum: the optimiser's budget (optimum.*) was too small "
                        f"for an upper bound; the gap table is not drawn")
        log(f"      note: {head['note']}")
    elif agents:
        paths.insert(2, "optimum/" + Path(write_gap_table(out / "optimum", stage["optimum"], agents)).name)
    return {"headline": head, "sections": [("Beyond the paper: the optimal escape, classical manoeuvres and the gap "
                                            "to the optimum", paths)]}


def _stage_robustness(scenario: Scenario, out: Path, b: Budgets, log, backend=None) -> dict:
    """Beyond the paper: a PPO agent trained over the robustness Domain (`evade train ppo
    --randomize`) against the paper-style agents on one held-out sample, and heatmaps of evasion
    distance over range x aspect (evade.experiments.robustness, docs/robustness.md)."""
    from evade.environment.env import EscapeEnv
    from evade.environment.randomize import Domain
    from evade.learners.registry import write_run_domain
    from evade.experiments.robustness import compare_robustness, robustness_grid
    from evade.experiments.training import train_ppo
    from evade.learners import checkpoint as ckpt

    r = b.robustness
    rdir = out / "robustness"
    run = rdir / "randomized"
    domain = Domain()
    resume = (run / ckpt.FILENAME).exists()
    if not resume:  # nothing to keep: a kill before the first checkpoint left at most run.json
        shutil.rmtree(run, ignore_errors=True)
        run.mkdir(parents=True)
        write_run_domain(run, domain)
    config = r.config()
    log(f"      training a randomised PPO agent (64x64, {r.steps:,} steps) -> {run}")
    train_ppo(run, scenario, config, config.lr0, config.k, 0, resume=resume, env=EscapeEnv(domain=domain))
    agents = {name: path for name, path in _learned_agents(out).items() if name in ("PPO (sweep best)", "ES-enhanced PPO")}
    if not agents:  # no PPO agent escaped (e.g. the smoke preset): the first member stands in
        agents["PPO (first member)"] = _sweep_agent(out, b)[0]
    agents["PPO randomised"] = run
    result = compare_robustness(rdir, agents, samples=r.samples, domain=domain, log=log, backend=backend)
    shape = r.grid
    figs = []
    for label in (next(iter(agents)), "PPO randomised"):
        sub = rdir / ("grid_" + re.sub(r"[^A-Za-z0-9]+", "_", label).strip("_").lower())
        robustness_grid(agents[label], sub, shape, domain, backend=backend)
        figs.append(str((sub / "heatmap.png").relative_to(out)))
    head = {row["label"]: {k: row[k] for k in ("escape_rate", "residual_velocity_median_mps")}
            for row in result["rows"]}
    sections = [("Beyond the paper: robustness on held-out engagements (paper-style agents against a "
                 "randomised one)", ["robustness/robustness_compare.md"] + figs)]
    if r.reference_samples:
        from evade.experiments.escapability import reference_stage

        schedules, warm = _open_loop_entries(scenario, out)
        law = _robust_law(scenario, rdir / "law", run, r.reference_samples, warm, log)
        log(f"      side by side against the per-engagement optimum: {r.reference_samples} engagements")
        ref = reference_stage(scenario, rdir / "reference", {**agents, ROBUST_LAW: law}, schedules,
                              r.reference_samples, warm_starts=warm, log=log)
        head["reference"] = {label: {k: e["reference"][k] for k in ("escapable_escape_rate",
                                                                     "residual_velocity_vs_optimum")}
                             for label, e in ref["entries"].items()}
        maps = [str(p.relative_to(out)) for p in ref["paths"] if Path(p).suffix == ".png"]
        sections.append(("Beyond the paper: side by side against the per-engagement optimum "
                         "(evade escapability)", ["robustness/reference/side_by_side.md"] + maps))
    return {"headline": head, "sections": sections}


ROBUST_LAW = "robust law (distilled, shielded)"
LAW_TRAINING_SEED = 11
"""The robust law's training sample (never the side by side's held-out seed 1)."""


def _robust_law(scenario: Scenario, law_dir: Path, start: Path, samples: int, warm: list, log):
    """The robust agent of the side by side (docs/robustness.md, "A shield"): an escapability study of
    `samples` training engagements (seed LAW_TRAINING_SEED; `warm`: its warm starts), its optima
    distilled into the randomised agent's actor (`evade distill --epochs 100`), flown under `evade
    shield` at its defaults. Each step resumes or reuses its folder. Returns the law's flight for
    `set_beside`."""
    from evade.experiments.distill import DistillConfig, distill
    from evade.experiments.escapability import escapability
    from evade.experiments.shield import ShieldConfig, shield_robustness
    from evade.learners.registry import load_agent

    study, distilled = law_dir / "training_study", law_dir / "distilled"
    log(f"      the robust law: the optima of {samples} training engagements (seed {LAW_TRAINING_SEED}) -> {study}")
    escapability(scenario, study, samples, LAW_TRAINING_SEED, warm_starts=warm, log=log)
    log(f"      the robust law: distilled into {start}'s actor -> {distilled}")
    distill(distilled, start, [study], DistillConfig(epochs=100), log=log)
    agent, config = load_agent(distilled), ShieldConfig()
    return lambda out_dir, n, seed: shield_robustness(agent, config, out_dir, n, seed)


def _open_loop_entries(scenario: Scenario, out: Path) -> tuple[dict, list]:
    """The open-loop entries of the side by side: the full pull-up at t_0 (alpha to its limit at the
    full rate, heel held) and the optimum stage's best escaping classical manoeuvre (manoeuvres.csv,
    when that stage ran), which also warm-starts the study."""
    import csv

    from evade.engagement.schedule import Schedule

    e = scenario.config.efv
    schedules = {"full pull-up (open loop)": engagements.reference_schedules(scenario)["pull_up"][1]}
    table = out / "optimum" / "manoeuvres.csv"
    warm = []
    if table.exists():
        with open(table) as f:
            rows = [r for r in csv.DictReader(f) if r["escaped"] == "True" and r["manoeuvre"] != "optimum"]
        if rows:
            best = max(rows, key=lambda r: float(r["residual_velocity_mps"]))
            path = out / "optimum" / "schedules" / f"{best['manoeuvre']}.json"
            if path.exists():
                s = Schedule.from_json(path, e.alpha_limit_deg, e.heel_limit_deg)
                schedules[f"best classical manoeuvre ({best['manoeuvre']}, open loop)"] = s
                warm.append(s)
    return schedules, warm


STAGE_DIRS = {"ppo_sweep": "ppo_sweep", "sac_ddpg": "comparison", "es_refinement": "es", "optimum": "optimum",
              "robustness": "robustness"}
"""The folder each learning stage writes (removed by --force STAGE)."""

STAGE_FUNCS: dict[str, Callable | None] = {
    "calibration": _stage_calibration,
    "reference": _stage_reference,
    "ppo_sweep": _stage_ppo_sweep,
    "sac_ddpg": _stage_sac_ddpg,
    "es_refinement": _stage_es,
    "optimum": _stage_optimum,
    "robustness": _stage_robustness,
}
"""None: the stage is not built yet (reported as not run)."""

BACKEND_STAGES = ("ppo_sweep", "es_refinement", "robustness")
"""The stages whose units of work run on --backend (evade.experiments.distributed); the others run here."""


# --------------------------------------------------------------------------------------------------


def reproduce(out_dir: Path, scenario: Scenario, preset: str = "quick", budget_file: str | None = None,
              overrides: list[str] | None = None, force: list[str] | None = None,
              log: Callable[[str], None] = print, backend=None) -> dict:
    """Run (or resume) the stages into out_dir; the sweep's groups and the robustness blocks on
    `backend` (None: here). The backend is not part of the request: a run resumes on either."""
    out = Path(out_dir)
    b = load_budgets(preset, budget_file, overrides)
    for name in force or []:
        if name not in STAGES:
            raise ReproduceError(f"--force {name!r}: stages are {', '.join(STAGES)}")
    request = {"preset": preset, "budgets": b.to_dict(), "scenario": scenario.config.to_dict()}
    req_path = out / "reproduce.json"
    if req_path.exists():
        saved = json.loads(req_path.read_text())
        if saved != request:
            raise ReproduceError(f"{out} holds a run with other budgets or scenario (preset {saved.get('preset')!r}); "
                                 f"choose another --out")
    else:
        out.mkdir(parents=True, exist_ok=True)
        tables.atomic_write(req_path, json.dumps(request, indent=1) + "\n")
    stage_dir = out / "stages"
    for name in force or []:
        (stage_dir / f"{name}.json").unlink(missing_ok=True)
        if name in STAGE_DIRS:
            shutil.rmtree(out / STAGE_DIRS[name], ignore_errors=True)

    records = {}
    n = len(STAGES)
    for i, name in enumerate(STAGES[:-1], 1):
        marker = stage_dir / f"{name}.json"
        func = STAGE_FUNCS[name]
        if func is None:
            records[name] = {"status": "not run: not built yet"}
            log(f"[{i}/{n}] {name}: not run (not built yet)")
            continue
        if marker.exists():
            records[name] = json.loads(marker.read_text())
            log(f"[{i}/{n}] {name}: finished earlier ({records[name]['wall_s']:.1f} s)")
            continue
        log(f"[{i}/{n}] {name}: start")
        t0 = time.perf_counter()
        rec = func(scenario, out, b, log, backend=backend) if name in BACKEND_STAGES else func(scenario, out, b, log)
        rec.update(status="done", wall_s=round(time.perf_counter() - t0, 2))
        tables.atomic_write(marker, json.dumps(rec, indent=1, default=str) + "\n")
        records[name] = rec
        log(f"[{i}/{n}] {name}: done in {rec['wall_s']:.1f} s")

    log(f"[{n}/{n}] report: start")
    t0 = time.perf_counter()
    summary = {"preset": preset, "budgets": b.to_dict(), "versions": report.versions(), "machine": report.machine(),
               "scenario": scenario.config.to_dict(), "stages": records}
    report.write_report(out, summary)
    summary["stages"]["report"] = {"status": "done", "wall_s": round(time.perf_counter() - t0, 2)}
    tables.atomic_write(out / "summary.json", json.dumps(summary, indent=1, default=str) + "\n")
    log(f"[{n}/{n}] report: done; {out / 'REPORT.md'}, {out / 'report.html'}")
    return summary
