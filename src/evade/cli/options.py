"""The flags of `evade` that belong to no config: what a command reads (a scenario, an agent), where it
writes, how it reports. A field whose metadata has `output` ("dir" or "file") is a path the command
writes: the CLI checks it before any work starts. Each is a field with its docstring (evade.cli.flags builds the flag), and the
flags several commands share are declared once, in the small classes at the top; a command that
needs another default redeclares the field in its own class."""

from __future__ import annotations

from dataclasses import dataclass, field

from evade.engagement.config import MAX_SEED
from evade.experiments import robustness as rb
from evade.learners.registry import LEARNERS
from evade.learners.config import LearnerConfig


@dataclass(kw_only=True)
class Scenario:
    scenario: str | None = field(default=None, metadata={"metavar": "FILE.toml"})
    """Scenario config (default: the scenario page's)."""


@dataclass(kw_only=True)
class Json:
    json: bool = False
    """Print one JSON object on stdout."""


@dataclass(kw_only=True)
class Plot:
    plot: str | None = field(default=None, metadata={"metavar": "DIR", "output": "dir"})
    """Write trajectory, distance and command figures (PNG) there."""


@dataclass(kw_only=True)
class Seed:
    seed: int = field(default=0, metadata={"range": (0, MAX_SEED)})
    """Random seed."""


@dataclass(kw_only=True)
class Out:
    out: str = field(metadata={"metavar": "DIR", "output": "dir"})
    """Output folder (rerun the same command to resume)."""


@dataclass(kw_only=True)
class RunDir(Out):
    out: str = field(metadata={"metavar": "DIR", "output": "dir"})
    """Run directory."""
    resume: bool = False
    """Continue the run in --out from its checkpoint."""


@dataclass(kw_only=True)
class AgentPath:
    agent: str = field(metadata={"metavar": "PATH"})
    """A run's --out directory or its checkpoint file."""


@dataclass(kw_only=True)
class Checkpoints:
    checkpoint_every: int = field(default=10, metadata={"metavar": "N"})
    """Updates between checkpoints."""


@dataclass(kw_only=True)
class Acmi:
    acmi: str | None = field(default=None, metadata={"metavar": "FILE.acmi", "output": "file"})
    """Write the flight for Tacview (ACMI 2.2 text: both vehicles, geodetic positions and attitudes)."""


@dataclass(kw_only=True)
class Backend:
    backend: str = field(default="local", metadata={"choices": "evade.experiments.distributed.BACKENDS"})
    """Where the units of work run: local (here, one after another) or ray (Ray tasks on a cluster;
    docs/distributed.md)."""
    ray_address: str | None = field(default=None, metadata={"metavar": "ADDR"})
    """The Ray cluster to join, e.g. 10.0.0.1:6379 (default: $RAY_ADDRESS, else a new Ray instance on
    this machine); with --backend ray."""


@dataclass(kw_only=True)
class Quiet:
    quiet: bool = False
    """Print no progress and no notes: only the result and errors."""


@dataclass(kw_only=True)
class Simulate(Scenario, Json, Plot, Acmi):
    schedule: str | None = field(default=None, metadata={"metavar": "FILE.json"})
    """An open-loop command schedule, {"t_s": [...], "alpha_deg": [...], "heel_deg": [...]} (default: no
    manoeuvre)."""


@dataclass(kw_only=True)
class TrainPPO(Seed, Checkpoints, Scenario, RunDir):
    randomize: bool = False
    """Train over the robustness distribution of engagements (range, aspect, heading, the EFV's
    altitude and speed, the PFV's N', b and lag, observation noise; docs/robustness.md)."""


@dataclass(kw_only=True)
class TrainOffPolicy(Seed, Checkpoints, Scenario, RunDir):
    eval_every: int = field(default=10, metadata={"metavar": "N"})
    """Updates between deterministic evaluations (evaluations.csv, best.msgpack; 0: none)."""


@dataclass(kw_only=True)
class SweepPPO(Checkpoints, Scenario, Out):
    grid: str = "paper"
    """The configurations: 'paper' (Table 5's 24)."""
    only: str | None = field(default=None, metadata={"metavar": "I,J,..."})
    """Only these Table 5 indices (1-24)."""
    seeds: int = 1
    """Seeds per configuration (the paper: 1)."""
    eval_every: int = field(default=1, metadata={"metavar": "N"})
    """Updates between deterministic evaluations; a member's result is its best (0: the final policy)."""
    stall_timeout: float = field(default=900.0, metadata={"metavar": "S"})
    """Restart a worker (from its checkpoint) after S seconds without progress."""


@dataclass(kw_only=True)
class Evaluate(AgentPath, Scenario, Json, Plot, Acmi):
    scenario: str | None = field(default=None, metadata={"metavar": "FILE.toml"})
    """Fly (and judge) the agent in this scenario instead of the one it was trained on."""
    schedule_out: str | None = field(default=None, metadata={"metavar": "FILE.json", "output": "file"})
    """Write the flown commands as an open-loop schedule (one target per step) that
    `evade simulate --schedule` replays to the same outcome."""


@dataclass(kw_only=True)
class Refine(Out, Json):
    chunk: int | None = field(default=None, metadata={"metavar": "N"})
    """Candidates flown together per device (speed only; default: as many as fit the L2 cache, 2 for a
    256x3 actor)."""
    devices: int | None = field(default=None, metadata={"metavar": "N"})
    """Host devices (cores) to spread candidates over (default: all)."""


@dataclass(kw_only=True)
class RefineRobust(AgentPath, Out, Json):
    """`evade refine-robust`'s own flags (the search's are RobustESConfig's)."""


@dataclass(kw_only=True)
class RefineSweep(Backend):
    grid: str = "paper"
    """paper (Table 6's 12 setups) or strategies (the evosax strategies beside the elitist search at one
    budget)."""
    only: str | None = field(default=None, metadata={"metavar": "I,J,..."})
    """--grid paper: only these Table 6 setups (1-12)."""
    strategies: str | None = field(default=None, metadata={"metavar": "A,B,..."})
    """--grid strategies: which (default: all of evade.learners.es.STRATEGIES)."""
    generations: int = field(default=50, metadata={"metavar": "G"})
    """--grid strategies: generations."""
    candidates: int = field(default=50, metadata={"metavar": "S"})
    """--grid strategies: candidates per generation."""


@dataclass(kw_only=True)
class Compare(Seed, Checkpoints, Scenario, Out):
    algos: str = ",".join(LEARNERS)
    """Comma-separated learners."""
    steps: int = LearnerConfig.total_steps
    """Environment steps per learner."""
    run: list[str] = field(default_factory=list, metadata={"metavar": "ALGO=PATH"})
    """Take a finished run instead of training (repeatable), e.g. ppo=runs/sweep/best."""
    eval_every: int = field(default=10, metadata={"metavar": "N"})
    """Updates between evaluations."""
    window: int = 20
    """Moving-average window of the curves, in episodes."""


@dataclass(kw_only=True)
class Reproduce(Scenario, Out):
    out: str = field(default="results", metadata={"metavar": "DIR", "output": "dir"})
    """Output folder."""
    preset: str = "quick"
    """smoke (3-6 min), quick (<= 20 min) or paper (evade.experiments.reproduce.PRESETS)."""
    budgets: str | None = field(default=None, metadata={"metavar": "FILE.toml"})
    """Budget overrides: [ppo], [comparison], [es], [optimum], [robustness] tables."""
    budget: list[str] = field(default_factory=list, metadata={"metavar": "KEY=VALUE"})
    """One budget override, e.g. ppo.steps=200000 or ppo.configs=[1,7] (repeatable)."""
    force: list[str] = field(default_factory=list, metadata={"metavar": "STAGE"})
    """Rerun this stage even if it finished (repeatable)."""


@dataclass(kw_only=True)
class Optimize(Scenario, Json):
    warm_start: list[str] = field(default_factory=list, metadata={"metavar": "PATH"})
    """Seed a start with this flight's commands: an agent (run directory or checkpoint) or a schedule
    (.json); repeatable. The optimum is then at least as good as each."""
    schedule_out: str | None = field(default=None, metadata={"metavar": "FILE.json", "output": "file"})
    """Write the optimum's per-step command schedule."""
    out: str | None = field(default=None, metadata={"metavar": "DIR", "output": "dir"})
    """Also write the tables (optimum, classical manoeuvres), schedules and figures there."""


@dataclass(kw_only=True)
class Robustness(Json):
    agent: list[str] = field(default_factory=list, metadata={"metavar": "PATH"})
    """A run's --out directory or checkpoint file; repeat as LABEL=PATH to compare agents on one
    sample (robustness_compare.csv/md)."""
    schedule: str | None = field(default=None, metadata={"metavar": "FILE.json"})
    """An open-loop command schedule (`evade simulate --schedule`'s format) instead of an agent, flown
    by the plain simulator on the same engagements (--samples only)."""
    samples: int = field(default=rb.DEFAULT_SAMPLES, metadata={"metavar": "N", "exclusive": "what"})
    """Engagements in the Monte Carlo sample."""
    grid: bool = field(default=False, metadata={"exclusive": "what"})
    """Fly the range x aspect grid instead, other factors nominal (heatmap.png)."""
    grid_shape: str = field(default="x".join(map(str, rb.GRID_SHAPE)), metadata={"metavar": "RxA"})
    """Ranges x aspects of --grid."""
    seed: int = field(default=rb.DEFAULT_SEED, metadata={"range": (0, MAX_SEED)})
    """Seed of the sample (its stream is one no training run draws from)."""
    out: str = field(default="robustness", metadata={"metavar": "DIR", "output": "dir"})
    """Output folder."""
    scenario: str | None = field(default=None, metadata={"metavar": "FILE.toml"})
    """Fly (and judge) the agents in this scenario instead of the ones they were trained on."""
    reference: str | None = field(default=None, metadata={"metavar": "DIR"})
    """An `evade escapability` study of the same sample (--out of it): the agent's escape rate over
    its escapable engagements and its residual velocity over the optimum's (robustness_reference.md)."""


@dataclass(kw_only=True)
class Distill(AgentPath, Out, Json):
    """`evade distill`'s own flags (the fit's are DistillConfig's)."""

    reference: list[str] = field(default_factory=list, metadata={"metavar": "DIR"})
    """An `evade escapability` study (its --out) whose escapes are the expert's; repeatable (studies of
    one domain, e.g. two seeds)."""


@dataclass(kw_only=True)
class Shield(AgentPath, Json):
    """`evade shield`'s own flags (the shield's are ShieldConfig's)."""

    samples: int = field(default=rb.DEFAULT_SAMPLES, metadata={"metavar": "N"})
    """Engagements: the ones `evade robustness --samples N --seed S` flies."""
    seed: int = field(default=rb.DEFAULT_SEED, metadata={"range": (0, MAX_SEED)})
    """Seed of the sample (as `evade robustness --seed`)."""
    out: str = field(default="shield", metadata={"metavar": "DIR", "output": "dir"})
    """Output folder."""
    reference: str | None = field(default=None, metadata={"metavar": "DIR"})
    """An `evade escapability` study of the same sample (--out of it): the shielded agent against the
    per-engagement optimum (robustness_reference.md)."""


@dataclass(kw_only=True)
class Escapability(Scenario, Json):
    samples: int = field(default=rb.DEFAULT_SAMPLES, metadata={"metavar": "N"})
    """Engagements: the ones `evade robustness --samples N --seed S` flies."""
    seed: int = field(default=rb.DEFAULT_SEED, metadata={"range": (0, MAX_SEED)})
    """Seed of the sample (as `evade robustness --seed`)."""
    warm_start: list[str] = field(default_factory=list, metadata={"metavar": "FILE.json"})
    """Seed a start of every engagement with this schedule's per-step rates (e.g. the nominal optimum,
    docs/results/optimum/optimum_schedule.json); repeatable."""
    out: str = field(default="escapability", metadata={"metavar": "DIR", "output": "dir"})
    """Output folder; rerun the same command to resume, or to reuse its result."""
    nominal: bool = False
    """Study the scenario's nominal engagement alone (the zero-width domain; with --samples 1): e.g. a
    study for `evade distill` to weigh beside a sample's."""


@dataclass(kw_only=True)
class Export(AgentPath):
    format: str = field(default="onnx", metadata={"choices": "evade.experiments.export.FORMATS"})
    """The actor's file format."""
    out: str | None = field(default=None, metadata={"metavar": "FILE", "output": "file"})
    """Output file (default: actor.<format> beside the checkpoint)."""
