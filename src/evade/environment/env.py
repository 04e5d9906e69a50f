"""The functional environment (paper Fig. 5; scenario page, "The learning interface").

gymnax-style: an `EscapeEnv` holds only static settings (the virtual engagement's); its
`reset(key, params) -> (obs, state)` and
`step(key, state, action, params) -> (obs, state, reward, terminated, truncated, info)` are pure,
jittable and vmappable, and the parameters are data, so a batch of environments may differ in them.

- Observation (8, float32): relative position and velocity of the EFV from the PFV in launch axes and
  the commands (alpha, heel), each divided by its scale (2000 m, 200 m/s, 16 deg, 90 deg). Beyond the
  paper, `EscapeEnv(observation=...)` appends what the pursuer does (OBSERVATIONS).
- Action (2,) in [-1, 1]: the change of (alpha, heel) as a fraction of the rate limit. Zero keeps the
  commands.
- Reward (paper eqs. 9-13): R_f at the end, plus per step R_pe + R_pv, each with its weight.

`EscapeEnv(domain=...)` trains over a distribution of engagements (`randomize.Domain`,
docs/robustness.md): each reset draws the geometry, the pursuer (N', b, lag) and the observation
noise, and its state (`RandomizedEnvState`) carries the episode's draw. Without a domain the
environment, its state and its numbers are the paper's single engagement, unchanged.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp

from evade.engagement import outcome as objective
from evade.engagement import simulate as sim
from evade.engagement.dynamics import (
    EngagementParams,
    EngagementState,
    limit_efv_command,
    line_of_sight,
    relative_launch,
    step as engagement_step,
)
from evade.environment import randomize
from evade.environment.virtual import VirtualConfig, prospective_outcome
from evade.physics import vec

OBS_SIZE = 8
ACTION_SIZE = 2

OBSERVATIONS = {"paper": 0, "manoeuvre": 2, "oracle": 3}
"""What the agent observes, by name, and how many features each appends to the paper's 8 (our options,
docs/robustness.md, "What the policy observes"):
- paper (default): the 8 above;
- manoeuvre: and the PFV's angles of attack and sideslip flown over the last step (PN's commands
  through its lag), each over the PFV's command limit, with the observation noise's std times their
  magnitude: the pursuer's manoeuvre, which a tracking filter estimates from the pursuer's history;
- oracle: and the episode's pursuer itself, N' / 6, b and the lag / 0.3 s, exact: what a law that
  knew its pursuer could do, an upper bound for the hidden-pursuer laws, not a sensor."""
ORACLE_SCALES = (6.0, 1.0, 0.3)

FINAL_PAPER, FINAL_MARGIN, FINAL_LAGRANGE = 0, 1, 2
FINAL_MODES = {"paper": FINAL_PAPER, "margin": FINAL_MARGIN, "lagrange": FINAL_LAGRANGE}
"""The terminal reward the learner is paid:
- paper (default): R_f of eqs. 10-11 (evade.engagement.outcome.final_reward);
- margin: eq. 10 with the speed's share rising over a ramp below R_c + margin, no cliff at R_c
  (evade.engagement.outcome.margin_reward; our option, docs/training.md);
- lagrange: R_f plus a multiplier times K_v v_E for every flight that does not crash
  (evade.engagement.outcome.lagrangian_reward; our option: PPO moves the multiplier with its
  deterministic policy's margin, docs/training.md)."""

PV_POTENTIAL, PV_PROSPECTIVE, PV_NONE = 0, 1, 2
PV_MODES = {"potential": PV_POTENTIAL, "prospective": PV_PROSPECTIVE, "none": PV_NONE}
"""How R_pv is formed from the virtual engagement's outcome:
- potential (default): R_pv(t) = gamma Phi(t) - Phi(t-1), Phi = the terminal reward (R_f, or the
  margin reward in that mode) of the prospective outcome, and Phi = 0 once the episode has ended:
  potential-based shaping (Ng et al. 1999), whose discounted sum telescopes to -Phi(t0), so per-step
  errors cannot pile up and the optimal policy is unchanged.
  gamma must be the learner's discount (`RewardParams.discount`; PPO.training_params sets it): with gamma = 1
  under a discounting learner, a policy that makes Phi optimistic early and lets it fall late is paid
  for it (measured: PPO learned to crash-dive, the virtual engagement's fixed-command flight passing
  the PFV before the ground while the real dive ends in it);
- prospective: R_pv(t) = Phi(t) / n_ref, the prospective final reward itself every step, scaled by the
  reference episode length (the paper's literal reading; its sum grows with the episode's length);
- none: no R_pv (R_f and R_pe only)."""


class RewardParams(NamedTuple):
    """Weights and constants of the reward (paper eqs. 9-13)."""

    final_weight: jnp.ndarray  # weight of R_f
    pe_weight: jnp.ndarray  # weight of R_pe
    pv_weight: jnp.ndarray  # weight of R_pv
    pv_mode: jnp.ndarray  # int, one of PV_MODES
    speed_gain: jnp.ndarray  # K_v when escaped (10); R_c of eq. 10-11 is the scenario's capture radius
    prospective_steps: jnp.ndarray  # n_ref of the "prospective" mode
    discount: jnp.ndarray  # gamma of the "potential" mode: the learner's discount
    final_mode: jnp.ndarray  # int, one of FINAL_MODES: the terminal reward paid
    margin_m: jnp.ndarray  # the "margin" mode's margin above R_c, m
    ramp_m: jnp.ndarray  # the "margin" mode's ramp of the speed's share, m
    multiplier: jnp.ndarray  # the "lagrange" mode's multiplier on K_v v_E (dimensionless)
    escape_bonus: jnp.ndarray  # added to the terminal reward of an escape (0: the paper's)


def reward_params(
    final_weight: float = 1.0, pe_weight: float = 1.0, pv_weight: float = 1.0, pv_mode: str = "potential",
    speed_gain: float = objective.SPEED_GAIN, prospective_steps: float = 1200.0,
    discount: float = 1.0, final_mode: str = "paper", margin_m: float = 1.0, ramp_m: float = 10.0,
    multiplier: float = 0.0, escape_bonus: float = 0.0,
) -> RewardParams:
    if pv_mode not in PV_MODES:
        raise ValueError(f"pv_mode = {pv_mode!r}; allowed: {', '.join(PV_MODES)}")
    if final_mode not in FINAL_MODES:
        raise ValueError(f"final_mode = {final_mode!r}; allowed: {', '.join(FINAL_MODES)}")
    if not margin_m >= 0.0:
        raise ValueError(f"margin_m = {margin_m!r} must be >= 0")
    if not ramp_m > 0.0:
        raise ValueError(f"ramp_m = {ramp_m!r} must be positive")
    if not 0.0 < discount <= 1.0:
        raise ValueError(f"discount = {discount!r} must be in (0, 1]")
    if not multiplier >= -1.0:
        raise ValueError(f"multiplier = {multiplier!r} must be >= -1")
    if not 0.0 <= escape_bonus < float("inf"):
        raise ValueError(f"escape_bonus = {escape_bonus!r} must be a finite number >= 0")
    f = lambda v: jnp.asarray(v, jnp.float64)  # noqa: E731
    return RewardParams(f(final_weight), f(pe_weight), f(pv_weight), jnp.asarray(PV_MODES[pv_mode], jnp.int32),
                        f(speed_gain), f(prospective_steps), f(discount),
                        jnp.asarray(FINAL_MODES[final_mode], jnp.int32), f(margin_m), f(ramp_m), f(multiplier),
                        f(escape_bonus))



class ObsScale(NamedTuple):
    position_m: jnp.ndarray
    velocity_mps: jnp.ndarray
    alpha_rad: jnp.ndarray
    heel_rad: jnp.ndarray


class EnvParams(NamedTuple):
    engagement: EngagementParams
    initial: EngagementState  # the calibrated initial state (Table 4)
    reward: RewardParams
    randomization: randomize.RandomizationParams
    obs_scale: ObsScale
    initial_prospective: sim.Outcome  # the virtual engagement from the calibrated initial state
    initial_potential: jnp.ndarray  # its Phi
    episode: randomize.EpisodeRandomization  # the pursuer and noise draw (an EscapeEnv with a domain)


class EnvState(NamedTuple):
    engagement: EngagementState
    prospective: sim.Outcome  # the latest virtual engagement's outcome
    potential: jnp.ndarray  # Phi: R_f of that outcome; 0 once the episode has ended
    done: jnp.ndarray  # the episode has ended (terminated or truncated)


class RandomizedEnvState(NamedTuple):
    """The state of an `EscapeEnv` with a domain: EnvState's fields and the episode's draw. (A class
    of its own, so that the default environment's state, which checkpoints hold, is unchanged.)"""

    engagement: EngagementState
    prospective: sim.Outcome
    potential: jnp.ndarray
    done: jnp.ndarray
    episode: randomize.EpisodeDraw  # this episode's pursuer and observation noise


def _observation(params: EnvParams, delta, w, efv_cmd) -> jnp.ndarray:
    s = params.obs_scale
    return jnp.concatenate([
        delta / s.position_m, w / s.velocity_mps,
        jnp.stack([efv_cmd[0] / s.alpha_rad, efv_cmd[1] / s.heel_rad]),
    ]).astype(jnp.float32)


def observation(params: EnvParams, state: EngagementState) -> jnp.ndarray:
    delta, w = relative_launch(params.engagement, state.r_e, state.v_e, state.r_p, state.v_p)
    return _observation(params, delta, w, state.efv_cmd)


def noisy_observation(key, params: EnvParams, state: EngagementState, std) -> jnp.ndarray:
    """The observation with isotropic Gaussian noise on the relative position and velocity, of std
    `std` times each vector's magnitude (a seeker-like error that shrinks with the range); the
    commands are the EFV's own and exact. std = 0 gives `observation` bitwise."""
    delta, w = relative_launch(params.engagement, state.r_e, state.v_e, state.r_p, state.v_p)
    k_pos, k_vel = jax.random.split(key)
    noisy_delta = delta + std * vec.norm(delta) * jax.random.normal(k_pos, (3,), jnp.float64)
    noisy_w = w + std * vec.norm(w) * jax.random.normal(k_vel, (3,), jnp.float64)
    exact = std <= 0.0
    return _observation(params, jnp.where(exact, delta, noisy_delta), jnp.where(exact, w, noisy_w), state.efv_cmd)


def final_reward(rp: RewardParams, o: sim.Outcome, capture_radius_m) -> jnp.ndarray:
    """R_f of eqs. 10-11 with this reward's K_v (evade.engagement.outcome.final_reward)."""
    return objective.final_reward(o, capture_radius_m, rp.speed_gain)


def terminal_reward(rp: RewardParams, o: sim.Outcome, capture_radius_m) -> jnp.ndarray:
    """The terminal reward paid to the learner: R_f, the margin reward or the Lagrangian one
    (FINAL_MODES), plus the escape bonus for an escape (escape-first training over a distribution:
    the bonus makes a share of escapes worth more than speed; 0, the default, adds nothing)."""
    margin = objective.margin_reward(o, capture_radius_m, rp.margin_m, rp.ramp_m, rp.speed_gain)
    lagrange = objective.lagrangian_reward(o, capture_radius_m, rp.multiplier, rp.speed_gain)
    paid = jnp.select([rp.final_mode == FINAL_MARGIN, rp.final_mode == FINAL_LAGRANGE], [margin, lagrange],
                      final_reward(rp, o, capture_radius_m))
    return paid + jnp.where(o.escaped, rp.escape_bonus, 0.0)


def los_angle_rate_radps(params: EnvParams, state: EngagementState):
    """R_pe of eq. 13: d/dt sqrt(eps^2 + eta^2) = (eps eps_dot + eta eta_dot) / sqrt(eps^2 + eta^2),
    from the analytic LOS rates. A difference of theta across a step would not do: when the EFV passes
    the PFV, eta = atan2(-Dz, Dx) turns by ~pi within one step, and (theta_t - theta_{t-1})/dt paid
    ~+290 for that one step (measured on the no-manoeuvre episode), rewarding captures for passing."""
    los = line_of_sight(params.engagement, state)
    theta = jnp.sqrt(los.eps_rad**2 + los.eta_rad**2)
    return (los.eps_rad * los.eps_dot_radps + los.eta_rad * los.eta_dot_radps) / jnp.maximum(theta, 1e-12)


INFO_KEYS = sim.Outcome._fields
"""The outcome keys of `info`, the same as `evade simulate --json`."""


class EscapeEnv:
    """The escape-and-pursuit environment. Hashable and static: pass it to jit as a static argument
    or close over it."""

    def __init__(self, virtual: VirtualConfig | None = None, domain: randomize.Domain | None = None,
                 observation: str = "paper"):
        if observation not in OBSERVATIONS:
            raise ValueError(f"observation {observation!r}; allowed: {', '.join(OBSERVATIONS)}")
        self.virtual = virtual if virtual is not None else VirtualConfig()
        self.domain = domain
        self.observation = observation

    def _key(self):
        return self.virtual, self.domain, self.observation

    def __hash__(self):
        return hash(self._key())

    def __eq__(self, other):
        return isinstance(other, EscapeEnv) and other._key() == self._key()

    def __repr__(self):
        parts = [repr(self.virtual)] + ([repr(self.domain)] if self.domain is not None else [])
        parts += [f"observation={self.observation!r}"] if self.observation != "paper" else []
        return f"EscapeEnv({', '.join(parts)})"

    num_actions = ACTION_SIZE

    @property
    def obs_size(self) -> int:
        return OBS_SIZE + OBSERVATIONS[self.observation]

    def observing(self, observation: str) -> "EscapeEnv":
        """This environment with another observation (itself when it is the same)."""
        if observation == self.observation:
            return self
        return EscapeEnv(self.virtual, self.domain, observation)

    def default_params(self, scenario, reward: RewardParams | None = None,
                       randomization: randomize.RandomizationParams | None = None,
                       episode: randomize.EpisodeRandomization | None = None) -> EnvParams:
        """Environment parameters for a calibrated scenario; defaults follow the scenario page, and
        with a domain the randomisations are the domain's."""
        cfg = scenario.config
        rp = reward if reward is not None else reward_params()
        if self.domain is not None:
            randomization = self.domain.randomization(scenario) if randomization is None else randomization
            episode = self.domain.episode(scenario) if episode is None else episode
        elif episode is None:
            episode = randomize.episode_off(cfg.pfv.nav_ratio)
        elif bool(episode.enabled):
            raise ValueError("an episode randomisation (pursuer, noise) needs EscapeEnv(domain=...): its state "
                             "carries the episode's draw")
        o0 = jax.jit(prospective_outcome, static_argnums=1)(scenario.params, self.virtual, scenario.initial_state)
        return EnvParams(
            engagement=scenario.params,
            initial=scenario.initial_state,
            reward=rp,
            randomization=randomization if randomization is not None else randomize.off(),
            obs_scale=ObsScale(
                jnp.asarray(2000.0), jnp.asarray(200.0),
                jnp.radians(jnp.asarray(cfg.efv.alpha_limit_deg)), jnp.radians(jnp.asarray(cfg.efv.heel_limit_deg)),
            ),
            initial_prospective=o0,
            initial_potential=terminal_reward(rp, o0, scenario.params.capture_radius_m),
            episode=episode,
        )

    def refresh_due(self, t):
        """Whether a batch's agent step number t re-flies the virtual engagement."""
        return t % self.virtual.refresh_every == 0

    def reset(self, key, params: EnvParams):
        """The initial state (randomised when params.randomization is on) and its observation.

        The prospective outcome of the initial state is the calibrated state's, flown once in
        `default_params`, so that a reset costs no virtual engagement (an auto-resetting batch would
        otherwise pay one every step). For a randomised start it is a constant of the episode until the
        first refresh; a constant potential at the start shifts the return by a constant and leaves
        the optimal policy unchanged."""
        eng = randomize.initial_state(key, params.engagement, params.initial, params.randomization)
        if self.domain is None:
            state = EnvState(eng, params.initial_prospective, params.initial_potential, jnp.zeros((), bool))
            return self._observe(key, params, state, eng), state
        draw = randomize.draw_episode(jax.random.fold_in(key, 1), params.engagement, params.episode)
        return self.start(jax.random.fold_in(key, 2), params, eng, draw)

    def reset_batch(self, keys, params: EnvParams):
        """`reset` of each of `keys` (one environment each), compiled on its own and kept per
        environment: the learners' `init` (run outside jit) shares it with every learner of this
        environment and batch size."""
        return _compiled_reset_batch(self)(keys, params)

    def start(self, key, params: EnvParams, engagement: EngagementState, draw: randomize.EpisodeDraw):
        """(obs, state) of an episode from a given initial state and draw (an env with a domain; `key`
        draws the first observation's noise). `reset` is this from its own draws."""
        if self.domain is None:
            raise ValueError("EscapeEnv.start needs an environment with a domain")
        state = RandomizedEnvState(engagement, params.initial_prospective, params.initial_potential,
                                   jnp.zeros((), bool), draw)
        return self._observe(key, params, state, engagement), state

    def engagement_params(self, params: EnvParams, state) -> EngagementParams:
        """The engagement's parameters of this episode: the scenario's, with the episode's pursuer
        when the environment has a domain."""
        if self.domain is None:
            return params.engagement
        return randomize.apply_episode(params.engagement, state.episode, params.episode, self.domain.lagged)

    def _observe(self, key, params: EnvParams, state, engagement: EngagementState):
        noisy = self.domain is not None and self.domain.noisy  # static: without noise none is compiled
        obs = (noisy_observation(key, params, engagement, state.episode.obs_noise_std) if noisy
               else observation(params, engagement))
        if self.observation == "manoeuvre":
            angles = engagement.pfv_cmd
            if noisy:  # its own stream: the paper's features keep their draws bitwise
                std = state.episode.obs_noise_std
                noise = std * vec.norm(angles) * jax.random.normal(jax.random.fold_in(key, 7), (2,), jnp.float64)
                angles = jnp.where(std <= 0.0, angles, angles + noise)
            extra = angles / params.engagement.pfv_command_limit_rad
        elif self.observation == "oracle":
            draw = state.episode if self.domain is not None else randomize.nominal_episode(params.engagement,
                                                                                          params.episode)
            extra = jnp.stack([draw.nav_ratio, jnp.asarray(draw.gravity_compensation, jnp.float64),
                               draw.pfv_lag_s]) / jnp.asarray(ORACLE_SCALES)
        else:
            return obs
        return jnp.concatenate([obs, extra.astype(jnp.float32)])

    def step(self, key, state: EnvState, action, params: EnvParams, refresh=True):
        """One step of Fig. 3 with the agent's action as stage 1. Not auto-resetting (see
        `step_autoreset`).

        `refresh` re-flies the virtual engagement from the new state (a scalar shared by a batch keeps
        it a real branch under vmap: see `refresh_due`; the Python constant False leaves it out of the
        compiled step). `info` carries every key of
        `evade simulate --json` (the outcome so far; final when the episode ends), the prospective
        outcome as prospective_*, and the reward terms."""
        # The dynamics are deterministic; the key draws the observation noise (an env with a domain).
        ep = self.engagement_params(params, state)
        prev = state.engagement
        delta = jnp.clip(jnp.asarray(action, jnp.float64), -1.0, 1.0) * ep.efv_rate_limit_rad
        cmd = limit_efv_command(ep, prev.efv_cmd, delta)
        nxt, accel = engagement_step(ep, prev, cmd)
        end = sim.termination(ep, prev, nxt)
        last = jax.tree_util.tree_map(lambda a, b: jnp.where(end.ended, a, b), prev, nxt)
        # The outcome if the episode ends here: values at t_{n-1} (or the final state when truncated).
        o = sim.outcome(ep, last, accel, nxt.step, end.crashed, end.truncated)
        rp = params.reward

        def fly():
            p = prospective_outcome(ep, self.virtual, nxt)
            return p, terminal_reward(rp, p, ep.capture_radius_m)

        if refresh is False:  # statically off: the virtual engagement is not even compiled
            prospective, phi = state.prospective, state.potential
        else:
            prospective, phi = jax.lax.cond(refresh, fly, lambda: (state.prospective, state.potential))
        r_f = jnp.where(end.ended, terminal_reward(rp, o, ep.capture_radius_m), 0.0)
        r_pe = los_angle_rate_radps(params, nxt)
        phi_next = jnp.where(end.ended, 0.0, phi)
        r_pv = jnp.select(
            [rp.pv_mode == PV_POTENTIAL, rp.pv_mode == PV_PROSPECTIVE],
            [rp.discount * phi_next - state.potential, phi / rp.prospective_steps],
            0.0,
        )
        reward = rp.final_weight * r_f + rp.pe_weight * r_pe + rp.pv_weight * r_pv
        done = end.ended | end.truncated
        new_state = state._replace(engagement=nxt, prospective=prospective, potential=phi_next, done=done)
        info = dict(o._asdict())
        info.update({f"prospective_{k}": v for k, v in prospective._asdict().items()})
        info.update(reward_final=r_f, reward_pe=r_pe, reward_pv=r_pv)
        return self._observe(key, params, state, nxt), new_state, reward, end.ended, end.truncated, info

    def step_autoreset(self, key, state: EnvState, action, params: EnvParams, refresh=True):
        """`step`, then a reset where the episode ended: the returned obs and state are the new
        episode's, and info["final_observation"] is the last one of the old (the learners' form)."""
        key_step, key_reset = jax.random.split(key)
        obs, nxt, reward, terminated, truncated, info = self.step(key_step, state, action, params, refresh)
        obs_reset, state_reset = self.reset(key_reset, params)
        done = terminated | truncated
        info = dict(info, final_observation=obs)
        nxt = jax.tree_util.tree_map(lambda a, b: jnp.where(done, a, b), state_reset, nxt)
        obs = jnp.where(done, obs_reset, obs)
        return obs, nxt, reward, terminated, truncated, info


@functools.lru_cache(maxsize=16)
def _compiled_reset_batch(env: EscapeEnv):
    return jax.jit(jax.vmap(env.reset, in_axes=(0, None)))
