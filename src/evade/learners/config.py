"""What every learner's config shares: the actor, the budget, the reward, the discount and the paper's
eq. 14 learning-rate schedule, declared and checked once.

`PPOConfig` (ppo.py) and `OffPolicyConfig` (offpolicy.py; SAC's and DDPG's) add their own fields.
As CleanRL's `Args`, a field's docstring is its documentation and its `evade train` flag's help
(evade.cli builds the flags from these fields); an error names the field as `<name>.<field> = value`,
which the CLI reports as the flag that set it.

The schedule (`lr0`, `k`) is data to the compiled program (`evade.learners.common.LearningRateSchedule`: a batch
of schedules vmaps), so it is left out of equality and hashing, and out of `to_dict()` (a run records
it beside the config, as `lr0` and `k`): learners that differ only in their schedule share one
compilation, and a run's recorded config is the one older versions wrote.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, fields
from typing import ClassVar

import jax.numpy as jnp

from evade.environment.env import FINAL_MODES, OBSERVATIONS, PV_MODES
from evade.learners.common import LearningRateSchedule

MAX_LAYER = 4096
"""Largest hidden layer a config accepts (a guard against typos such as 2566)."""
SCHEDULE_FIELDS = ("lr0", "k")


@dataclass(frozen=True)
class LearnerConfig:
    """Settings every learner has. Those the paper gives are its Tables 1 and 2; the others are ours."""

    name: ClassVar[str] = "learner"
    """The prefix of this config's errors (`ppo.gamma = ...`)."""
    positive_ints: ClassVar[tuple[str, ...]] = ("total_steps", "num_envs", "rollout_steps")
    """Fields that must be positive integers (subclasses add theirs)."""
    layer_fields: ClassVar[tuple[str, ...]] = ("arch",)
    """Fields that are tuples of hidden-layer sizes."""
    moves_multiplier: ClassVar[bool] = False
    """Whether this learner moves the Lagrangian mode's multiplier (final_mode "lagrange")."""

    arch: tuple[int, ...] = (256, 256, 256)
    """Actor hidden layers (Table 1, ReLU), e.g. 64,64."""
    total_steps: int = field(default=3_500_000, metadata={"flag": "steps"})
    """S_T: environment steps of the whole run (the paper's 3.5M), rounded down to whole updates
    (num_envs x rollout_steps each); 3.5M and 1e6 are read too."""
    num_envs: int = 64
    """Parallel environments."""
    rollout_steps: int = 64
    """Steps per environment per update."""
    gamma: float = 0.999
    """Discount. Episodes are ~1200 steps and the reward that matters (R_f) comes at the end: with
    0.99 it would be discounted by 1e-5 at the start; 0.999 keeps 0.3."""
    reward_scale: float = 0.01
    """Rewards are multiplied by this before learning: R_f is ~500-700, the per-step terms ~0.1-1."""
    final_weight: float = 1.0
    """Weight of R_f (eq. 10) in the training reward (the same reward for every learner)."""
    pe_weight: float = 0.01
    """Weight of R_pe (eq. 13, rad/s). 0.01 = dt makes its sum the change of the LOS angle in rad;
    at weight 1 its sum (~100x the angle's swing at the pass) outweighs R_f on the captured
    plateau and PPO learned to dive (measured, docs/training.md)."""
    pv_weight: float = 0.0
    """Weight of R_pv (eq. 12, the virtual engagement); > 0 flies the virtual engagement. 0 by
    default: measured with the potential form, PPO learned the crash dive (the held-command virtual
    flight escapes before the ground while the real dive ends in it) or stayed captured; 0 also skips
    the virtual engagement, the dominant cost of a step. Set it (and pv_mode) to train with the
    paper's full reward."""
    pv_mode: str = field(default="potential", metadata={"choices": PV_MODES})
    """How R_pv is formed when pv_weight > 0 (evade.environment.env.PV_MODES)."""
    final_mode: str = field(default="paper", metadata={"choices": FINAL_MODES})
    """The terminal reward: paper (R_f, eq. 10), margin (eq. 10 with the speed's share rising over
    ramp_m metres below R_c + margin_m instead of jumping at R_c; evade.engagement.outcome.margin_reward)
    or lagrange (R_f plus a speed bonus whose multiplier follows the deterministic policy's margin
    over R_c + margin_m; evade.engagement.outcome.lagrangian_reward; PPO only)."""
    margin_m: float = 1.0
    """The margin and lagrange modes' margin above the capture radius, m."""
    ramp_m: float = 10.0
    """The margin mode's ramp, m: the speed's share of the reward rises from 0 at R_c + margin_m -
    ramp_m to 1 at R_c + margin_m (a metre short costs ~K_v v / ramp_m)."""
    escape_bonus: float = 0.0
    """Added to the terminal reward of every escape (not a crash), beyond the paper (0: eq. 10 alone).
    Over a distribution of engagements eq. 10 trades 1 % of escapes for about 0.6 m/s of mean speed;
    a bonus B makes it (10 v + B) / 10 per unit escape rate: escape-first training."""
    observation: str = field(default="paper", metadata={"choices": OBSERVATIONS})
    """What the actor observes (evade.environment.env.OBSERVATIONS): paper (its 8 features), manoeuvre
    (and the pursuer's angles of attack and sideslip) or oracle (and the pursuer's N', b and lag, an
    upper bound); the learner's environment observes it."""
    lr0: float = field(default=1e-3, compare=False)
    """l_B of eq. 14, l_C = l_B ((S_T - S_E) / S_T)^k (Table 2: 1e-3 or 1e-4)."""
    k: float = field(default=2.0, compare=False)
    """Exponent k of eq. 14 (Table 2: 2 or 3; 0: a constant rate)."""

    def __post_init__(self):
        n = self.name
        for f in fields(self):  # no NaN or infinity anywhere: it would train silently to nothing
            v = getattr(self, f.name)
            if isinstance(v, float) and not math.isfinite(v):
                raise ValueError(f"{n}.{f.name} = {v!r} must be a finite number")
        for name in self.positive_ints:
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"{n}.{name} = {v!r} must be a positive integer")
        for name in self.layer_fields:
            sizes = getattr(self, name)
            if (not isinstance(sizes, tuple) or not sizes
                    or any(not isinstance(s, int) or isinstance(s, bool) for s in sizes)):
                raise ValueError(f"{n}.{name} = {sizes!r} must be a non-empty tuple of positive layer sizes")
            if any(not 1 <= s <= MAX_LAYER for s in sizes):
                raise ValueError(f"{n}.{name} = {sizes!r}: each layer size must be between 1 and {MAX_LAYER}")
        if self.total_steps < self.batch_size:
            raise ValueError(f"{n}.total_steps = {self.total_steps} is less than one update ({self.batch_size})")
        if self.pv_mode not in PV_MODES:
            raise ValueError(f"{n}.pv_mode = {self.pv_mode!r}; allowed: {', '.join(PV_MODES)}")
        if self.observation not in OBSERVATIONS:
            raise ValueError(f"{n}.observation = {self.observation!r}; allowed: {', '.join(OBSERVATIONS)}")
        if self.final_mode not in FINAL_MODES:
            raise ValueError(f"{n}.final_mode = {self.final_mode!r}; allowed: {', '.join(FINAL_MODES)}")
        if self.final_mode == "lagrange" and not self.moves_multiplier:
            raise ValueError(f"{n}.final_mode = 'lagrange' is PPO's (its multiplier follows PPO's deterministic "
                             f"policy); {n} allows: {', '.join(m for m in FINAL_MODES if m != 'lagrange')}")
        if not self.margin_m >= 0.0:
            raise ValueError(f"{n}.margin_m = {self.margin_m!r} must be >= 0")
        if not self.ramp_m > 0.0:
            raise ValueError(f"{n}.ramp_m = {self.ramp_m!r} must be positive")
        if not self.escape_bonus >= 0.0:
            raise ValueError(f"{n}.escape_bonus = {self.escape_bonus!r} must be >= 0")
        for name in ("final_weight", "pe_weight", "pv_weight", "reward_scale", "margin_m", "ramp_m", "escape_bonus",
                     "lr0", "k"):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or isinstance(v, bool):
                raise ValueError(f"{n}.{name} = {v!r} must be a number")
        if not 0.0 < self.gamma <= 1.0:
            raise ValueError(f"{n}.gamma = {self.gamma!r} must be in (0.0, 1.0]")
        if not self.lr0 > 0:
            raise ValueError(f"{n}.lr0 = {self.lr0!r} must be positive")
        if not self.k >= 0:
            raise ValueError(f"{n}.k = {self.k!r} must be >= 0")

    @property
    def batch_size(self) -> int:
        """Environment steps per update."""
        return self.num_envs * self.rollout_steps

    @property
    def num_updates(self) -> int:
        return self.total_steps // self.batch_size

    @property
    def schedule(self) -> LearningRateSchedule:
        """Eq. 14's (l_B, k) as the learners take them."""
        return LearningRateSchedule(jnp.float32(self.lr0), jnp.float32(self.k))

    def to_dict(self, schedule: bool = False) -> dict:
        """The fields as JSON data (tuples as lists); without the schedule unless asked (module docstring)."""
        d = {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}
        if not schedule:
            for name in SCHEDULE_FIELDS:
                d.pop(name)
        if d["observation"] == "paper":  # the default: the config runs recorded before the option
            del d["observation"]
        return d

    @classmethod
    def from_dict(cls, d: dict):
        """The inverse of `to_dict` (lists back to tuples); a dict without lr0/k (any run's recorded
        config, older versions' included) takes this class's defaults for them."""
        return cls(**{k: tuple(v) if isinstance(v, list) else v for k, v in d.items()})
