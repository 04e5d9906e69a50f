"""Proximal policy optimisation, PureJaxRL-style: `init` and `train_chunk` are pure and jit end to end;
vmapped, they train many seeds and learning-rate schedules in one compiled call.

The learning rate follows the paper's eq. 14, l_C = l_B ((S_T - S_E) / S_T)^k, with S_E counted in
environment steps; l_B and k are data (`LearningRateSchedule`), so configurations that share an architecture
batch together. The inner steps (rollout, advantages, loss, update) are top-level functions.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields
from typing import ClassVar, NamedTuple

import jax
import jax.numpy as jnp
import optax

from evade.environment.env import EnvParams, EnvState, EscapeEnv
from evade.learners import flight
from evade.learners.common import LearningRateSchedule, learning_rate, training_params
from evade.learners.config import LearnerConfig
from evade.learners.networks import (BetaActor, Critic, GaussianActor, beta_concentrations, beta_entropy,
                                     beta_log_prob, beta_sample, gaussian_entropy, gaussian_log_prob, init_network)

DISTRIBUTIONS = ("gaussian", "beta")
"""The policy's distribution (PPOConfig.distribution)."""

__all__ = ["PPO", "PPOConfig", "DISTRIBUTIONS", "LearningRateSchedule", "learning_rate", "ObsNorm", "TrainState",
           "Transition", "approx_kl", "clip_fraction", "explained_variance"]


@dataclass(frozen=True)
class PPOConfig(LearnerConfig):
    """PPO's settings: the shared ones (evade.learners.config.LearnerConfig) and these. Those the paper
    gives are its Tables 1 and 2; the others are ours."""

    name: ClassVar[str] = "ppo"
    moves_multiplier: ClassVar[bool] = True
    positive_ints: ClassVar[tuple[str, ...]] = LearnerConfig.positive_ints + ("epochs", "minibatches")

    arch: tuple[int, ...] = (256, 256, 256)
    """Actor hidden layers (Table 1, ReLU); the critic uses the same."""
    num_envs: int = 64
    """Parallel environments. 64 keeps a 3.5M-step run's virtual engagements affordable on 2 cores
    while giving 64 episodes per ~1200-step horizon of decorrelated data."""
    rollout_steps: int = 64
    """Steps per environment per update: a batch of num_envs * rollout_steps = 4096 steps."""
    lr0: float = field(default=1e-3, compare=False)
    """l_B of eq. 14, l_C = l_B ((S_T - S_E) / S_T)^k (Table 2: 1e-3 or 1e-4)."""
    k: float = field(default=2.0, compare=False)
    """Exponent k of eq. 14 (Table 2: 2 or 3)."""
    epochs: int = 4
    """Passes over each batch (the common PPO default)."""
    minibatches: int = 4
    """Minibatches per epoch (1024 steps each)."""
    gae_lambda: float = 1.0
    """GAE lambda. 1 (Monte Carlo returns): the reward that matters comes at the end of a ~1200-step
    episode, and with 0.95 the advantages lean on a critic that cannot yet tell an escape from a
    capture (measured: 0.95 stayed captured, docs/training.md)."""
    clip_eps: float = 0.2
    """Clip range of the probability ratio (the PPO paper's 0.2)."""
    vf_coef: float = 0.5
    """Weight of the value loss."""
    ent_coef: float = 0.0
    """Entropy bonus; 0 because the log-std is learned and the rate limit already bounds actions."""
    max_grad_norm: float = 0.5
    """Global gradient-norm clip."""
    bound_coef: float = 0.0
    """Weight of a penalty on the policy mean outside the action range [-1, 1]:
    bound_coef * mean(relu(|mean| - 1)^2) (the "bounds loss" of rl_games). The environment clips
    actions, so a mean beyond the range sees every sample clipped to the same action: the advantages
    vanish and the policy cannot leave the bang-bang corner (measured: the full pull, docs/training.md)."""
    mean_coef: float = 0.0
    """Weight of a penalty on the policy mean's square, mean_coef * mean(sum(mean^2)). Where a
    command sits at its limit (alpha at 16 deg in the full pull-up) every positive rate does the same,
    so the advantages say nothing about the rate; with a small exploration noise no sample then
    reverses the pull, and the full pull is a trap. The penalty moves such means to 0, from where
    the noise reaches both ways (docs/training.md, "The final policy")."""
    distribution: str = field(default="gaussian", metadata={"choices": DISTRIBUTIONS})
    """The policy's distribution. gaussian: a Gaussian with a state-independent log-std, its samples
    clipped to the range by the environment, the deterministic action its clipped mean (the common
    PPO policy). beta: a Beta on the range (evade.learners.networks.BetaActor), the deterministic
    action its mean. Measured: the Gaussian's clipped samples average less than its mean where the
    mean nears a limit, so the noisy flights PPO trains on are not the deterministic flight that is
    judged, and the mean is pushed past the limit, into the full pull (docs/training.md, "The
    clip's bias"); a Beta's samples are never clipped. Measured: that alone does not stop the walk
    back to the full pull (a mean at the limit is a trap for the Beta too); with the paper's reward
    and the concentration annealed, 1 of 9 final policies escaped at 65.83 m/s (docs/training.md,
    "A policy without the clip")."""
    saturation_coef: float = 0.0
    """distribution "beta" (beyond the paper): weight of a penalty on the mean's pre-tanh output z =
    atanh(m) beyond +-saturation_bound, saturation_coef * mean(sum(relu(|z| - saturation_bound)^2)).
    A Beta's mean cannot leave the range, but a mean pushed to a limit saturates its tanh: the
    gradient through it vanishes and the concentrated samples all fly the same rate (the full pull's
    trap, docs/training.md). The penalty keeps |m| <= tanh(saturation_bound) in effect (0.964 at 2)."""
    saturation_bound: float = 2.0
    """distribution "beta": the pre-tanh bound of saturation_coef's penalty (> 0)."""
    final_saturation_coef: float | None = None
    """distribution "beta": None keeps the penalty's weight at saturation_coef throughout; a number
    is the weight it moves to, linearly over the first `anneal_fraction` of the run, then held. The
    penalty pushes every mean beyond the bound back toward a weaker command whatever the return
    says; it takes runs off the full pull early, and was annealed out to see whether it is what
    keeps captured runs captured late: it is not (docs/training.md, "The seeds the floor-at--1
    recipe loses")."""
    init_concentration: float = 2.0
    """distribution "beta": the concentration kappa at the start (2: uniform on the range at a mean
    of 0; below 2 the mass leans to the limits, as a clipped wide Gaussian's); learned after, unless
    final_concentration is set."""
    final_concentration: float | None = None
    """distribution "beta". None: kappa is a learned parameter. A number: kappa is not learned but
    moves geometrically (log kappa linearly) from init_concentration to this over the first
    `anneal_fraction` of the run, then held: the Beta's final_log_std (a std of about 1 / sqrt(kappa)
    at a mean of 0)."""
    noise_hold: int = 1
    """Agent steps over which the exploration noise is held (beyond the paper, which draws it every
    step; 1 is the paper's). The mean is queried every step as before; the random draw behind the
    sample (the Gaussian's standard normal, the Beta's generator key) is drawn afresh only every
    `noise_hold` steps, so every step's action is still distributed as the policy says (its
    log-probability is the per-step one) but consecutive steps' noise is the same, as with the
    generalised state-dependent exploration of Raffin et al. 2022 (SB3's `sde_sample_freq`). At
    0.01 s a step with a rate-limited command, noise drawn every step averages out over the
    hundreds of steps a manoeuvre takes, and a flight explores little but the mean's own path. Must
    divide rollout_steps, so that windows never span two rollouts (no state is carried)."""
    normalize_obs: bool = True
    """Running mean/std normalisation of observations (stored in checkpoints)."""
    init_log_std: float = 0.0
    """Initial log-std of the Gaussian policy (std 1: the full rate). Escaping needs hundreds of
    steps of sustained pull; with std 0.61 no variant we measured left the captured plateau within
    0.8M steps, with std 1 the first did (docs/training.md)."""
    final_log_std: float | None = None
    """None: the log-std is a learned parameter. A number: the log-std is not learned but annealed
    linearly from init_log_std to this value over the first `anneal_fraction` of the run, then held.
    Measured: the learned std stays at 0.3-1 of the full rate, and a mean policy that must survive
    that much noise keeps a wide margin (~65 m at ~46 m/s) instead of trading it for speed near the
    30 m cliff (docs/training.md)."""
    anneal_fraction: float = 1.0
    """Fraction of total_steps over which the log-std anneals to final_log_std (and the margin
    reward's ramp to final_ramp_m)."""
    final_ramp_m: float | None = None
    """None: the margin reward's ramp is ramp_m throughout. A number: the ramp narrows linearly from
    ramp_m to this over the first `anneal_fraction` of the run, with the exploration noise: a wide
    ramp is a gentle slope to learn on while the noise is large, a narrow one puts the optimum on
    R_c + margin_m (evade.engagement.outcome.margin_reward)."""
    final_pe_weight: float | None = None
    """None: R_pe keeps pe_weight throughout. A number: its weight moves linearly from pe_weight to
    this over the first `anneal_fraction` of the run. R_pe is what leads the policy off the captured
    plateau (without it no run we measured escaped), and an immediate per-step reward for turning
    the line of sight, which favours pulling harder than the speed asks for."""
    lagrange_init: float = 0.0
    """final_mode "lagrange": the multiplier mu of the speed bonus at the start
    (evade.engagement.outcome.lagrangian_reward); 0: the run starts on eq. 10's R_f."""
    lagrange_lr: float = 2e-4
    """final_mode "lagrange": after every update mu moves by this times the deterministic policy's
    margin, d - (R_c + margin_m) (a crash counts as d = 0), projected onto [lagrange_min,
    lagrange_max]: the dual step of a Lagrangian method (the integral term of Stooke et al. 2020). It
    rises while the judged policy keeps more distance than it needs, and falls while the judged
    policy is captured, so the noisy policy PPO trains is pushed until its mean, the policy that is
    judged, just escapes. At the full pull's 35 m margin, 0.007 an update."""
    lagrange_max: float = 0.5
    """final_mode "lagrange": mu's ceiling. Below v_pull / (v_capture - v_pull), about 46 / (120 - 46) =
    0.62 here, every escape pays more than any capture, so the bonus cannot make the captured plateau
    the better bet."""
    lagrange_kp: float = 0.0
    """final_mode "lagrange": a proportional term, mu = integral + lagrange_kp (d - (R_c + margin_m)),
    the P of a PID-Lagrangian (Stooke et al. 2020): the integral alone moves by the margin's size, so
    a judged policy a metre or two under the margin takes hundreds of updates to be pushed back, and
    one that overshot keeps the push it had."""
    lagrange_min: float = 0.0
    """final_mode "lagrange": mu's floor, in [-1, 0]. 0: a captured judged policy trains on R_f. Below
    0 its captures charge the speed, so that pulling harder, which trades speed for distance, pays
    (at -1 an escape's speed earns nothing)."""

    def __post_init__(self):
        super().__post_init__()
        if self.batch_size % self.minibatches:
            raise ValueError(f"ppo.minibatches = {self.minibatches} must divide the batch, num_envs * "
                             f"rollout_steps ({self.batch_size})")
        for name in ("final_log_std", "final_ramp_m", "final_pe_weight", "final_saturation_coef"):  # annealed targets
            v = getattr(self, name)
            if v is not None and (not isinstance(v, (int, float)) or isinstance(v, bool)):
                raise ValueError(f"ppo.{name} = {v!r} must be a number or None")
        if self.final_ramp_m is not None and not self.final_ramp_m > 0:
            raise ValueError(f"ppo.final_ramp_m = {self.final_ramp_m!r} must be a positive number or None")
        for name in ("lagrange_init", "lagrange_lr", "lagrange_max", "lagrange_min", "lagrange_kp"):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or isinstance(v, bool):
                raise ValueError(f"ppo.{name} = {v!r} must be a number")
        for name in ("lagrange_lr", "lagrange_max", "lagrange_kp"):
            if not getattr(self, name) >= 0.0:
                raise ValueError(f"ppo.{name} = {getattr(self, name)!r} must be >= 0")
        if not -1.0 <= self.lagrange_min <= 0.0:
            raise ValueError(f"ppo.lagrange_min = {self.lagrange_min!r} must be in [-1, 0]")
        if not self.lagrange_min <= self.lagrange_init <= self.lagrange_max:
            raise ValueError(f"ppo.lagrange_init = {self.lagrange_init!r} must lie in [ppo.lagrange_min, "
                             f"ppo.lagrange_max] = [{self.lagrange_min!r}, {self.lagrange_max!r}]")
        if self.distribution not in DISTRIBUTIONS:
            raise ValueError(f"ppo.distribution = {self.distribution!r}; allowed: {', '.join(DISTRIBUTIONS)}")
        for name, none in (("init_concentration", False), ("final_concentration", True)):
            v = getattr(self, name)
            if not (none and v is None) and (isinstance(v, bool) or not isinstance(v, (int, float)) or not v > 0.0):
                raise ValueError(f"ppo.{name} = {v!r} must be a positive number" + (" or None" if none else ""))
        other = {"beta": ("final_log_std", "init_log_std", "bound_coef"),  # the other policy's options,
                 "gaussian": ("init_concentration", "final_concentration", "saturation_coef",
                              "saturation_bound", "final_saturation_coef")}[self.distribution]  # at their defaults
        defaults = {f.name: f.default for f in fields(self)}
        for name in other:
            if getattr(self, name) != defaults[name]:
                owner = "Gaussian" if self.distribution == "beta" else "Beta"
                raise ValueError(f"ppo.{name} = {getattr(self, name)!r} is the {owner} policy's; ppo.distribution "
                                 f"is {self.distribution!r}")
        if isinstance(self.noise_hold, bool) or not isinstance(self.noise_hold, int) or self.noise_hold < 1 \
                or self.rollout_steps % self.noise_hold:
            raise ValueError(f"ppo.noise_hold = {self.noise_hold!r} must be a positive integer that divides "
                             f"ppo.rollout_steps ({self.rollout_steps})")
        for name, low in (("saturation_coef", None), ("saturation_bound", 0.0)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (v >= 0.0 if low is None else v > low):
                raise ValueError(f"ppo.{name} = {v!r} must be a " + ("number >= 0" if low is None else "positive number"))
        if self.final_saturation_coef is not None and not self.final_saturation_coef >= 0.0:
            raise ValueError(f"ppo.final_saturation_coef = {self.final_saturation_coef!r} must be a number >= 0 "
                             "or None")
        if not 0.0 < self.anneal_fraction <= 1.0:
            raise ValueError(f"ppo.anneal_fraction = {self.anneal_fraction!r} must be in (0, 1]")
        for name in ("gae_lambda", "clip_eps"):
            v = getattr(self, name)
            if not 0.0 < v <= 1.0:
                raise ValueError(f"ppo.{name} = {v!r} must be in (0.0, 1.0]")


    def to_dict(self, schedule: bool = False) -> dict:
        d = super().to_dict(schedule)
        for name, paper in (("distribution", "gaussian"), ("noise_hold", 1), ("final_saturation_coef", None)):
            if d[name] == paper:  # the default: the config runs recorded before the option
                del d[name]
        return d


class ObsNorm(NamedTuple):
    mean: jnp.ndarray
    var: jnp.ndarray
    count: jnp.ndarray


class TrainState(NamedTuple):
    params: dict  # {"actor": ..., "critic": ...}; in the lagrange mode also "multiplier" (the one the
    # reward uses) and "multiplier_integral" (its integral term), scalars
    opt_state: optax.OptState
    obs_norm: ObsNorm
    env_state: EnvState
    obs: jnp.ndarray
    key: jnp.ndarray
    update: jnp.ndarray  # updates done
    t: jnp.ndarray  # agent steps of the batch done (the virtual engagement's refresh clock)


class Transition(NamedTuple):
    obs: jnp.ndarray
    action: jnp.ndarray
    log_prob: jnp.ndarray
    value: jnp.ndarray
    reward: jnp.ndarray
    done: jnp.ndarray
    # episode outcome where done (for metrics)
    evasion_distance_m: jnp.ndarray
    residual_velocity_mps: jnp.ndarray
    escaped: jnp.ndarray
    # the environment's reward with the learner's weights, before reward_scale and the truncation
    # bootstrap (for the episode return, evade.experiments.metrics.EpisodeReturns)
    env_reward: jnp.ndarray | None = None


def approx_kl(logratio):
    """The estimate of KL(old || new) that CleanRL logs, mean((r - 1) - log r) with r the probability
    ratio new/old (Schulman, "Approximating KL divergence", 2020: unbiased and never negative)."""
    return jnp.mean(jnp.expm1(logratio) - logratio)


def clip_fraction(ratio, clip_eps):
    """The share of samples whose probability ratio lies outside [1 - clip_eps, 1 + clip_eps] (CleanRL's
    clipfrac)."""
    return jnp.mean((jnp.abs(ratio - 1.0) > clip_eps).astype(jnp.float32))


def explained_variance(values, returns):
    """1 - Var(returns - values) / Var(returns), CleanRL's explained_variance: 1 for a perfect critic,
    0 for one that predicts the mean, negative for worse; NaN when the returns do not vary."""
    var_returns = jnp.var(returns)
    return jnp.where(var_returns == 0, jnp.nan, 1.0 - jnp.var(returns - values) / var_returns)


def normalize(norm: ObsNorm, obs, enabled: bool):
    if not enabled:
        return obs
    return (obs - norm.mean) / jnp.sqrt(norm.var + 1e-8)


def update_norm(norm: ObsNorm, batch) -> ObsNorm:
    """Merge a batch's moments into the running ones (parallel Welford)."""
    b_mean = batch.mean(axis=0)
    b_var = batch.var(axis=0)
    b_count = batch.shape[0]
    delta = b_mean - norm.mean
    tot = norm.count + b_count
    mean = norm.mean + delta * b_count / tot
    m2 = norm.var * norm.count + b_var * b_count + delta**2 * norm.count * b_count / tot
    return ObsNorm(mean, m2 / tot, tot)


class PPO:
    """One PPO learner: static settings (config, environment); its methods are pure functions."""

    def __init__(self, config: PPOConfig, env: EscapeEnv):
        self.config = config
        self.env = env.observing(config.observation)  # the config decides what the actor observes
        self.beta = config.distribution == "beta"
        self.actor = (BetaActor(config.arch, init_concentration=config.init_concentration) if self.beta
                      else GaussianActor(config.arch, init_log_std=config.init_log_std))
        self.critic = Critic(config.arch)

    def __hash__(self):
        return hash((self.config, self.env))

    def __eq__(self, other):
        return isinstance(other, PPO) and (other.config, other.env) == (self.config, self.env)

    def optimizer(self, schedule: LearningRateSchedule):
        c = self.config
        grads_per_update = c.epochs * c.minibatches

        def lr(count):
            return learning_rate(schedule, (count // grads_per_update) * c.batch_size, c.total_steps)

        return optax.chain(optax.clip_by_global_norm(c.max_grad_norm), optax.adam(lr, eps=1e-5))

    def training_params(self, env_params: EnvParams, update=None, multiplier=None) -> EnvParams:
        """The environment's parameters with this config's reward weights, and the shaping discount
        set to gamma (potential-based shaping must use the learner's discount); shared with SAC and
        DDPG (evade.learners.common). After `update` updates, the margin reward's ramp is the
        annealed one (config.final_ramp_m); `multiplier`: the lagrange mode's current one."""
        c = self.config
        params = training_params(env_params, c, multiplier)
        if update is None:
            return params
        rp = params.reward
        if c.final_ramp_m is not None:
            rp = rp._replace(ramp_m=self.annealed(update, c.ramp_m, c.final_ramp_m).astype(rp.ramp_m.dtype))
        if c.final_pe_weight is not None:
            rp = rp._replace(pe_weight=self.annealed(update, c.pe_weight, c.final_pe_weight).astype(rp.pe_weight.dtype))
        return params._replace(reward=rp)

    def init(self, key, env_params: EnvParams, schedule: LearningRateSchedule) -> TrainState:
        c = self.config
        k_actor, k_critic, k_env, key = jax.random.split(key, 4)
        dummy = jnp.zeros((self.env.obs_size,), jnp.float32)
        params = {"actor": init_network(self.actor, k_actor, dummy),
                  "critic": init_network(self.critic, k_critic, dummy)}
        opt_state = self.optimizer(schedule).init(params)
        if self.lagrangian:
            mu = jnp.asarray(c.lagrange_init, jnp.float32)
            params = {**params, "multiplier": mu, "multiplier_integral": mu}
        obs, env_state = self.env.reset_batch(jax.random.split(k_env, c.num_envs), env_params)
        norm = ObsNorm(jnp.zeros(self.env.obs_size, jnp.float32), jnp.ones(self.env.obs_size, jnp.float32),
                       jnp.asarray(1e-4, jnp.float32))
        zero = jnp.zeros((), jnp.int32)
        return TrainState(params, opt_state, norm, env_state, obs, key, zero, zero)

    @property
    def lagrangian(self) -> bool:
        """Whether the terminal reward is the lagrange mode's, with a multiplier in the state."""
        return self.config.final_mode == "lagrange"

    @staticmethod
    def networks(params: dict) -> dict:
        """The actor's and critic's parameters, what the optimiser updates (without the multiplier)."""
        return {"actor": params["actor"], "critic": params["critic"]}

    def move_multiplier(self, ts: TrainState, env_params: EnvParams) -> tuple[TrainState, tuple]:
        """The lagrange mode's dual step after an update: fly the deterministic policy (the one that is
        judged) through the engagement of reset key 0 (the scenario's), and move the multiplier by
        lagrange_lr times its margin over R_c + margin_m (the integral term), plus lagrange_kp times
        that margin (the proportional term), each kept in [lagrange_min, lagrange_max]. Returns the new
        state and the flight's evasion distance (0 for a crash) and residual velocity."""
        c = self.config
        o = flight.fly_nominal(self, env_params, ts.params, ts.obs_norm, env_params.engagement.max_steps)
        d = jnp.where(o.crashed, 0.0, o.evasion_distance_m).astype(jnp.float32)
        target = (env_params.engagement.capture_radius_m + c.margin_m).astype(jnp.float32)
        margin = d - target
        integral = jnp.clip(ts.params["multiplier_integral"] + c.lagrange_lr * margin, c.lagrange_min, c.lagrange_max)
        mu = jnp.clip(integral + c.lagrange_kp * margin, c.lagrange_min, c.lagrange_max)
        params = {**ts.params, "multiplier": mu.astype(jnp.float32),
                  "multiplier_integral": integral.astype(jnp.float32)}
        return ts._replace(params=params), (
            d, o.residual_velocity_mps.astype(jnp.float32))

    def policy(self, params, norm: ObsNorm, obs, update=None):
        """Mean, spread and value. The spread is the Gaussian's log-std, or the Beta's concentrations
        (..., 2, action_size) (config.distribution). `update` (updates done) sets an annealed log-std
        (config.final_log_std); without it, or with a learned log-std, the actor's parameter is used."""
        x = normalize(norm, obs, self.config.normalize_obs)
        mean, log_std = self.actor.apply(params["actor"], x)  # a Beta's: its mean and log-concentration
        c = self.config
        if update is not None and c.final_log_std is not None:
            log_std = jnp.broadcast_to(self.annealed_log_std(update), log_std.shape)
        if self.beta:
            if update is not None and c.final_concentration is not None:
                log_std = jnp.broadcast_to(self.annealed(update, jnp.log(c.init_concentration),
                                                         jnp.log(c.final_concentration)), log_std.shape)
            return mean, beta_concentrations(mean, log_std), self.critic.apply(params["critic"], x)
        return mean, log_std, self.critic.apply(params["critic"], x)

    def sample(self, key, mean, spread):
        """An action drawn from the policy (policy's mean and spread) and its log-probability."""
        if self.beta:
            action = beta_sample(key, spread)
        else:
            action = mean + jnp.exp(spread) * jax.random.normal(key, mean.shape, jnp.float32)
        return action, self.log_prob(mean, spread, action)

    def log_prob(self, mean, spread, action):
        return beta_log_prob(spread, action) if self.beta else gaussian_log_prob(mean, spread, action)

    def entropy(self, spread):
        return beta_entropy(spread) if self.beta else gaussian_entropy(spread)

    def annealed_log_std(self, update):
        """The scheduled log-std after `update` updates (config.final_log_std)."""
        c = self.config
        return self.annealed(update, c.init_log_std, c.final_log_std)

    def annealed(self, update, start: float, end: float):
        """`start` moved linearly to `end` over the first anneal_fraction of the run, then held."""
        c = self.config
        frac = jnp.clip(update * c.batch_size / (c.anneal_fraction * c.total_steps), 0.0, 1.0)
        return jnp.float32(start) + frac * jnp.float32(end - start)

    def rollout(self, ts: TrainState, env_params: EnvParams):
        """rollout_steps steps of every environment under the current policy."""
        c = self.config
        env_params = self.training_params(env_params, ts.update, ts.params.get("multiplier"))
        batched_step = jax.vmap(self.env.step_autoreset, in_axes=(0, 0, 0, None, None))

        def one(carry, _):
            env_state, obs, key, t, held = carry
            key, k_act, k_env = jax.random.split(key, 3)
            # A fresh draw at the start of each noise_hold window (t counts from 0, windows divide
            # the rollout), the window's own within it.
            held = jnp.where(t % c.noise_hold == 0, k_act, held)
            mean, spread, value = self.policy(ts.params, ts.obs_norm, obs, ts.update)
            action, log_prob = self.sample(held, mean, spread)
            t = t + 1
            obs_next, env_state, reward, terminated, truncated, info = batched_step(
                jax.random.split(k_env, c.num_envs), env_state, action, env_params,
                self.env.refresh_due(t) if c.pv_weight else False)
            env_reward = reward.astype(jnp.float32)
            reward = env_reward * c.reward_scale
            # Time-limit truncation: bootstrap from the value of the observation the episode ended on.
            _, _, v_final = self.policy(ts.params, ts.obs_norm, info["final_observation"])
            reward = reward + c.gamma * v_final * truncated
            done = terminated | truncated
            tr = Transition(obs, action, log_prob, value, reward, done,
                            info["evasion_distance_m"].astype(jnp.float32),
                            info["residual_velocity_mps"].astype(jnp.float32), info["escaped"], env_reward)
            return (env_state, obs_next, key, t, held), tr

        (env_state, obs, key, t, _), traj = jax.lax.scan(
            one, (ts.env_state, ts.obs, ts.key, ts.t, ts.key), None, c.rollout_steps)
        return ts._replace(env_state=env_state, obs=obs, key=key, t=t), traj

    def advantages(self, traj: Transition, last_value):
        """Generalised advantage estimation (GAE) over the rollout, episodes cut at `done`."""
        c = self.config

        def back(carry, tr):
            gae, next_value = carry
            nonterminal = 1.0 - tr.done.astype(jnp.float32)
            delta = tr.reward + c.gamma * next_value * nonterminal - tr.value
            gae = delta + c.gamma * c.gae_lambda * nonterminal * gae
            return (gae, tr.value), gae

        _, adv = jax.lax.scan(back, (jnp.zeros_like(last_value), last_value), traj, reverse=True)
        return adv, adv + traj.value

    def loss(self, params, norm, batch: Transition, adv, targets, update=None):
        c = self.config
        mean, spread, value = self.policy(params, norm, batch.obs, update)
        log_prob = self.log_prob(mean, spread, batch.action)
        logratio = log_prob - batch.log_prob
        ratio = jnp.exp(logratio)
        adv = (adv - adv.mean()) / (adv.std() + 1e-8)
        surrogate = jnp.minimum(ratio * adv, jnp.clip(ratio, 1.0 - c.clip_eps, 1.0 + c.clip_eps) * adv)
        policy_loss = -surrogate.mean()
        value_loss = 0.5 * jnp.mean((value - targets) ** 2)
        entropy = jnp.mean(self.entropy(spread))  # a Beta's is per observation
        total = policy_loss + c.vf_coef * value_loss - c.ent_coef * entropy
        if c.bound_coef:
            total = total + c.bound_coef * jnp.mean(jnp.sum(jax.nn.relu(jnp.abs(mean) - 1.0) ** 2, axis=-1))
        if c.saturation_coef or c.final_saturation_coef:  # the Beta's mean is tanh(z); atanh is exact while
            z = jnp.arctanh(jnp.clip(mean, -1.0 + 1e-6, 1.0 - 1e-6))  # the penalty keeps |z| small
            coef = c.saturation_coef
            if c.final_saturation_coef is not None and update is not None:
                coef = self.annealed(update, c.saturation_coef, c.final_saturation_coef)
            total = total + coef * jnp.mean(jnp.sum(jax.nn.relu(jnp.abs(z) - c.saturation_bound) ** 2, axis=-1))
        if c.mean_coef:
            total = total + c.mean_coef * jnp.mean(jnp.sum(mean**2, axis=-1))
        return total, (policy_loss, value_loss, entropy, approx_kl(logratio), clip_fraction(ratio, c.clip_eps))

    def update(self, ts: TrainState, traj: Transition, schedule: LearningRateSchedule):
        """Epochs of minibatch gradient steps on one rollout."""
        c = self.config
        _, _, last_value = self.policy(ts.params, ts.obs_norm, ts.obs)
        adv, targets = self.advantages(traj, last_value)
        flat = jax.tree_util.tree_map(lambda x: x.reshape((c.batch_size,) + x.shape[2:]), (traj, adv, targets))
        opt = self.optimizer(schedule)
        grad_fn = jax.value_and_grad(self.loss, has_aux=True)

        def epoch(carry, _):
            params, opt_state, key = carry
            key, k_perm = jax.random.split(key)
            perm = jax.random.permutation(k_perm, c.batch_size).reshape(c.minibatches, -1)

            def minibatch(carry, idx):
                params, opt_state = carry
                b, a, tg = jax.tree_util.tree_map(lambda x: x[idx], flat)
                (loss, aux), grads = grad_fn(params, ts.obs_norm, b, a, tg, ts.update)
                updates, opt_state = opt.update(grads, opt_state, params)
                return (optax.apply_updates(params, updates), opt_state), (loss,) + aux

            (params, opt_state), losses = jax.lax.scan(minibatch, (params, opt_state), perm)
            return (params, opt_state, key), losses

        (params, opt_state, key), losses = jax.lax.scan(epoch, (self.networks(ts.params), ts.opt_state, ts.key),
                                                        None, c.epochs)
        params = {**ts.params, **params}  # the multiplier, if any, is not the optimiser's
        norm = update_norm(ts.obs_norm, flat[0].obs) if c.normalize_obs else ts.obs_norm
        ts = ts._replace(params=params, opt_state=opt_state, key=key, obs_norm=norm, update=ts.update + 1)
        # Means over the update's epochs x minibatches; the explained variance is the rollout's critic
        # against the update's targets over the whole batch, as CleanRL's.
        losses = jax.tree_util.tree_map(lambda x: x.mean(), losses)
        return ts, losses + (explained_variance(flat[0].value, flat[2]),)

    def train_chunk(self, ts: TrainState, env_params: EnvParams, schedule: LearningRateSchedule, n_updates: int):
        """n_updates rollouts and updates. Returns the new state and the metrics: per step of each
        update's rollout, shape (n_updates, rollout_steps, num_envs), the done flags, the episode
        outcomes where done (`evasion_distance_m`, `residual_velocity_mps`, `escaped`) and the
        environment's `reward` (evade.experiments.metrics.EpisodeReturns sums it into episode returns);
        per update, shape (n_updates,), the means over its gradient steps of `loss`, `policy_loss`,
        `value_loss`, `entropy`, `approx_kl` and `clip_fraction`, and the critic's
        `explained_variance` over its batch. The metrics are outputs only: training is bitwise the
        same without them. In the lagrange mode, per update also the `multiplier` after it, its
        `multiplier_integral`, and the deterministic flight that moved them, `deterministic_distance_m`
        and `deterministic_velocity_mps` (move_multiplier)."""

        def one(ts, _):
            ts, traj = self.rollout(ts, env_params)
            ts, losses = self.update(ts, traj, schedule)
            extra = {}
            if self.lagrangian:
                ts, (d, v) = self.move_multiplier(ts, self.training_params(env_params, ts.update))
                extra = {k: ts.params[k] for k in ("multiplier", "multiplier_integral")}
                extra.update(deterministic_distance_m=d, deterministic_velocity_mps=v)
            metrics = {"done": traj.done, "evasion_distance_m": traj.evasion_distance_m,
                       "residual_velocity_mps": traj.residual_velocity_mps, "escaped": traj.escaped,
                       "reward": traj.env_reward,
                       **dict(zip(("loss", "policy_loss", "value_loss", "entropy", "approx_kl", "clip_fraction",
                                   "explained_variance"), losses)), **extra}
            return ts, metrics

        return jax.lax.scan(one, ts, None, n_updates)

    def act(self, params, norm: ObsNorm, obs):
        """The deterministic action (the mean), clipped to the action range (a Beta's mean lies in it)."""
        mean, _, _ = self.policy(params, norm, obs)
        return jnp.clip(mean, -1.0, 1.0)
