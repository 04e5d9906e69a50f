"""The learners by name, and a trained agent loaded from its run: the registry every command that
takes `--agent` uses.

A run directory (`evade train`, a sweep member, `evade refine`) holds `run.json` and checkpoints
(`checkpoint.msgpack`, `best.msgpack`; evade.learners.checkpoint) whose metadata names the learner
(`run.algo`), its config, the eq. 14 schedule, the seed and the scenario. A run trained over a
distribution of engagements (`evade train ppo --randomize`) also holds its `randomize.Domain` in
`randomization.json` beside the checkpoint: its training state has the randomised environment's
structure. Loaded, its agent flies the scenario's engagement (`EscapeEnv()`), like any other.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import jax
import jax.numpy as jnp

from evade.engagement.config import ScenarioConfig
from evade.engagement.scenario import CalibrationError, Scenario, build_scenario
from evade.environment.env import EscapeEnv
from evade.environment.randomize import Domain
from evade.files import atomic_write
from evade.learners import checkpoint as ckpt
from evade.learners.common import LearningRateSchedule
from evade.learners.ddpg import DDPG, DDPGConfig
from evade.learners.ppo import PPO, PPOConfig
from evade.learners.sac import SAC, SACConfig

DOMAIN_FILENAME = "randomization.json"
"""Beside a run's checkpoint: the Domain it was trained over (absent: the paper's single engagement)."""


def run_domain(run_dir: str | Path) -> Domain | None:
    """The Domain a run directory was trained over, None for the paper's single engagement."""
    path = Path(run_dir) / DOMAIN_FILENAME
    if not path.exists():
        return None
    try:
        return Domain.from_dict(json.loads(path.read_text())["domain"])
    except (OSError, KeyError, TypeError, ValueError) as err:
        raise ckpt.CheckpointError(f"{path}: not a readable randomisation domain: {err}") from err


def write_run_domain(run_dir: str | Path, domain: Domain) -> Path:
    return atomic_write(Path(run_dir) / DOMAIN_FILENAME, json.dumps({"domain": domain.to_dict()}, indent=1) + "\n")


LEARNERS = {"ppo": (PPO, PPOConfig), "sac": (SAC, SACConfig), "ddpg": (DDPG, DDPGConfig)}
"""Every learner by the `algo` name its runs record: (learner class, config class)."""


def algo_name(learner) -> str:
    for name, (cls, _) in LEARNERS.items():
        if type(learner) is cls:
            return name
    raise TypeError(f"not a known learner: {type(learner).__name__}")


def config_from_dict(algo: str, d: dict):
    """A learner's config from its `to_dict()` (lists back to tuples), with a CheckpointError that
    names the problem when it does not fit this version's config."""
    _, config_cls = LEARNERS[algo]
    d = {k: tuple(v) if isinstance(v, list) else v for k, v in d.items()}
    try:
        return config_cls(**d)
    except (TypeError, ValueError) as err:
        raise ckpt.CheckpointError(f"the run's {algo} config does not fit this version of evade: {err}") from err


@dataclass
class Agent:
    learner: PPO | SAC | DDPG
    params: dict
    obs_norm: object  # PPO's running observation statistics; None for SAC and DDPG (fixed scales)
    scenario: Scenario
    meta: dict
    path: Path
    domain: Domain | None = None  # what it was trained over (None: the paper's single engagement)

    @property
    def algo(self) -> str:
        return algo_name(self.learner)


def load_agent(path: str | Path, scenario: Scenario | None = None) -> Agent:
    """A trained agent from a run directory or a checkpoint file (`checkpoint.msgpack`, `best.msgpack`).
    It flies the scenario it was trained on, or `scenario` when one is given (`--scenario`: e.g.
    another capture radius, another pursuer)."""
    path = ckpt.resolve(path)
    meta, _ = ckpt.read_meta(path)
    run = meta.get("run")
    algo = run.get("algo") if isinstance(run, dict) else None
    if not isinstance(algo, str) or algo not in LEARNERS:
        raise ckpt.CheckpointError(f"{path}: unknown algorithm {algo!r} (known: {', '.join(LEARNERS)})")
    try:  # a checksum-valid file can still hold metadata of another shape (edited, or another tool's)
        config = config_from_dict(algo, run["config"])
        trained = build_scenario(ScenarioConfig.from_dict(run["scenario"]))
        lr0, k, seed = float(run["lr0"]), float(run["k"]), run["seed"]
        if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed < 2**32:
            raise ValueError(f"seed {seed!r} is not a seed (an integer in [0, 2^32))")
    except ckpt.CheckpointError as err:
        raise ckpt.CheckpointError(f"{path}: {err}") from None
    except KeyError as err:
        raise ckpt.CheckpointError(f"{path}: its metadata lacks the run's {err.args[0]!r}") from None
    except (TypeError, ValueError, AttributeError, OverflowError, CalibrationError) as err:
        raise ckpt.CheckpointError(f"{path}: its metadata does not describe a trained agent: {err}") from None
    domain = run_domain(path.parent)
    env = EscapeEnv(domain=domain)  # the training environment: its state is in the checkpoint
    learner_cls = LEARNERS[algo][0]
    learner = learner_cls(config, env)
    schedule = LearningRateSchedule(jnp.float32(lr0), jnp.float32(k))
    # The state's shapes and dtypes only: nothing is compiled or run to read a checkpoint.
    template = jax.eval_shape(learner.init, jax.random.PRNGKey(seed), env.default_params(trained), schedule)
    ts, meta = ckpt.restore(path, template)
    if domain is not None:  # the agent flies the scenario's engagement unless asked otherwise
        learner = learner_cls(config, EscapeEnv())
    return Agent(learner, ts.params, getattr(ts, "obs_norm", None), scenario or trained, meta, path, domain)
