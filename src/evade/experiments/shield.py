"""A run-time assurance shield around a learned policy (issue 15, part 3; docs/robustness.md,
"A shield: the learned policy until the pull-up must take over").

The Simplex pattern of flight control: a fast but unverified controller (the agent's deterministic
policy) flies while a verified backup can still recover, and the backup takes over when it could soon
no longer. Here the backup is a pull-up held from the current state, the EFV's commands
moving at a fixed rate in one of the directions of `BACKUPS` (the first, from t_0, is the open-loop
full pull-up of the robustness pages: alpha to 16 deg at its rate limit, the heel held). Every
`check_every` steps the shield tries the policy's step, flies each backup from where it leads to its
end against each pursuer model and keeps, per backup, the smallest evasion distance over the models
(a crash counts as none) and the smallest residual velocity; the backup kept ready is the fastest of
those that keep the capture radius plus `margin_m`. When none does, the policy's step is not taken
and the backup kept ready at the previous check takes over from the current state, until a check
where the policy's step is safe again (`release`, the default), or to the end (`release` False): a
backup is a rule of the state, so flown on from any point of its own flight it is the same flight,
and the invariant holds either way.
With `check_every` 1 and the true pursuer this is a guarantee: every flight whose best backup keeps
the margin at t_0 ends escaped with it (tests/test_shield.py). Checks further apart leave the
policy's steps between them unverified, and a model that is not the true pursuer errs in its
prediction: the margin is for both.

The pursuer models (`models`):
- nominal (default): the calibrated pursuer alone (N' 5, b 1, no lag): one prediction per backup;
- envelope: the corners of the domain's pursuer, N' and the lag at their bounds, b both ways (8
  models): the escape is predicted against every pursuer of the class, not the one flying;
- true: the episode's own N', b and lag, an upper bound (an oracle, not a sensor).

Like the pursuer's, the shield's state is the true engagement state: a perfect tracker (the
observation noise is the policy's only). Not built: the shield on a filter's estimate.
"""

from __future__ import annotations

import itertools
import math
import time
from dataclasses import asdict, dataclass, field
from functools import partial
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from evade.engagement import simulate as sim
from evade.engagement.dynamics import EngagementParams, EngagementState, limit_efv_command, select
from evade.engagement.dynamics import step as engagement_step
from evade.environment import randomize
from evade.environment.randomize import Domain
from evade.experiments import robustness as rb
from evade.learners import flight
from evade.learners.registry import Agent

BACKUPS = ((1.0, 0.0), (0.75, 0.0), (1.0, -1.0), (1.0, 1.0))
"""The backups' actions, each held to the end: alpha up at its full rate or at 3/4 of it with the
heel held, and at its full rate with the heel down or up. (The 3/4 pull escapes some engagements of
a pursuer without gravity compensation where every full pull is captured: a pull that is slower
early keeps more speed for the end; measured on seed 1's sample, docs/robustness.md.)"""
MODELS = ("nominal", "envelope", "true")


class ShieldError(ValueError):
    """Shield settings that cannot work."""


@dataclass(frozen=True)
class ShieldConfig:
    margin_m: float = 5.0
    """The backup takes over when its predicted evasion distance falls below R_c + this (m)."""
    check_every: int = 10
    """Agent steps between two predictions (1: every step)."""
    models: str = field(default="nominal", metadata={"choices": MODELS})
    """The pursuer models the backups are flown against (MODELS; module docstring)."""
    release: bool = True
    """Hand control back to the policy at a check where its step is safe again (False, `--no-release`:
    the backup, once it takes over, flies to the end). Chosen on the training seed 11: the same escapes
    at 0.900 of the optimum against 0.867 (docs/robustness.md)."""

    def __post_init__(self):
        m = self.margin_m
        if isinstance(m, bool) or not isinstance(m, (int, float)) or not (math.isfinite(m) and m >= 0):
            raise ShieldError(f"shield margin_m = {m!r} must be a distance >= 0 (m)")
        c = self.check_every
        if isinstance(c, bool) or not isinstance(c, int) or c < 1:
            raise ShieldError(f"shield check_every = {c!r} must be a positive whole number of steps")
        if self.models not in MODELS:
            raise ShieldError(f"shield models = {self.models!r}; allowed: {', '.join(MODELS)}")

    def to_dict(self) -> dict:
        return asdict(self)


def envelope_models(domain: Domain) -> np.ndarray:
    """(8, 3) rows of (N', b, lag): the corners of the domain's pursuer."""
    return np.array(list(itertools.product(domain.nav_ratio, domain.gravity_compensation, domain.pfv_lag_s)),
                    np.float64)


def backup_outcome(ep: EngagementParams, state: EngagementState, action) -> sim.Outcome:
    """The engagement's outcome from `state` with the EFV's commands moving at `action` (a fraction of
    the rate limit, held) to the end: the environment's step and termination, step for step."""
    delta = jnp.asarray(action, jnp.float64) * ep.efv_rate_limit_rad

    def body(c):
        s, _, _, _, _, _ = c
        nxt, accel = engagement_step(ep, s, limit_efv_command(ep, s.efv_cmd, delta))
        end = sim.termination(ep, s, nxt)
        return (select(end.ended, s, nxt), end.ended | end.truncated, end.crashed & end.ended, end.truncated,
                accel, jnp.where(end.ended, s.step + 1, nxt.step))

    zero = jnp.zeros((), bool)
    already = state.step >= ep.max_steps
    init = (state, already, zero, already, jnp.zeros(3), state.step)
    s, _, crashed, truncated, accel, steps = jax.lax.while_loop(lambda c: ~c[1], body, init)
    return sim.outcome(ep, s, accel, steps, crashed, truncated)


def _model_params(env, env_params, state, model) -> EngagementParams:
    """The engagement's parameters with a modelled pursuer (N', b, lag), or the episode's own (model
    None)."""
    if model is None:
        return env.engagement_params(env_params, state)
    draw = randomize.EpisodeDraw(model[0], model[1], model[2], jnp.zeros((), jnp.float64))
    return randomize.apply_episode(env_params.engagement, draw, env_params.episode, env.domain.lagged)


def _predict(env, env_params, models, state):
    """Per backup, over the models, the smallest predicted evasion distance (a crash counts as -inf) and
    the smallest residual velocity: (B,) distances, (B,) velocities."""
    backups = jnp.asarray(BACKUPS)

    def one_model(model):
        ep = _model_params(env, env_params, state, model)
        o = jax.vmap(lambda a: backup_outcome(ep, state.engagement, a))(backups)
        return jnp.where(o.crashed, -jnp.inf, o.evasion_distance_m), o.residual_velocity_mps

    if models is None:
        return one_model(None)
    d, v = jax.vmap(one_model)(models)
    return d.min(axis=0), v.min(axis=0)


@partial(jax.jit, static_argnums=(0, 1, 2))
def shielded_flight(learner, env, check_every: int, env_params, params, norm, models, margin_m, release, keys, obs,
                    state):
    """A batch of engagements flown by the shielded policy: (outcome, the step the backup first took
    over or -1, the backup that last did, the steps the backups flew). The observation noise is drawn
    as `flight.fly_engagements` draws it.

    The invariant of a check (module docstring): the backup `which` from the current state escapes
    with the margin. At a check step the policy's step is tried first and the backups are predicted
    from where it leads; if none keeps the margin there, the policy's step is not taken: the backup
    verified at the previous check takes over from the current state, until the next check, where the
    policy's step is tried again (`release` False: for good). Between checks the policy's steps are taken
    unverified (check_every 1: every step verified)."""
    keys = jax.vmap(jax.random.fold_in, in_axes=(0, None))(keys, 3)
    backups = jnp.asarray(BACKUPS)
    threshold = env_params.engagement.capture_radius_m + margin_m
    step = jax.vmap(env.step, in_axes=(0, 0, 0, None, None))
    predict = jax.vmap(lambda s: _predict(env, env_params, models, s))
    policy = flight.shared_policy(learner, params, norm)

    def best_of(state):
        """The backup to keep ready: the fastest of those that keep the margin, else the farthest;
        and the largest distance (whether any keeps the margin)."""
        d, v = predict(state)
        safe = d >= threshold
        fastest = jnp.argmax(jnp.where(safe, v, -jnp.inf), axis=1)
        which = jnp.where(safe.any(axis=1), fastest, jnp.argmax(d, axis=1))
        return which.astype(jnp.int32), jnp.max(d, axis=1)

    def body(carry):
        obs, state, last, switched, which, used, backing, flown, t = carry
        at_check = t % check_every == 0
        latched = backing & ~release  # latched: the backup flies to the end, no more checks
        # Between checks a backup that flew at the last check goes on; at a check, unless latched, the
        # policy's step is tried.
        act = jnp.where((backing & ~(at_check & release))[:, None], backups[which], policy(obs))
        step_keys = jax.vmap(jax.random.fold_in, in_axes=(0, None))(keys, t)
        tried = step(step_keys, state, act, env_params, False)

        def check(tried):
            best, d = best_of(tried[1])
            fire = (~state.done) & (~latched) & (d < threshold)
            fallback = step(step_keys, state, backups[which], env_params, False)
            taken = jax.tree_util.tree_map(lambda a, b: flight.hold(fire, a, b), fallback, tried)
            now = jnp.where(release, fire | latched, backing | fire)
            return (taken, jnp.where(fire & (switched < 0), t, switched).astype(jnp.int32),
                    jnp.where(fire | latched, which, best), jnp.where(fire, which, used), now)

        taken, switched, which, used, backing = jax.lax.cond(
            at_check, check, lambda tr: (tr, switched, which, used, backing), tried)
        obs2, state2, _, _, _, info = taken
        done = state.done
        flown = flown + (backing & ~done).astype(jnp.int32)
        state2 = jax.tree_util.tree_map(lambda a, b: flight.hold(done, a, b), state, state2)
        outcome = sim.Outcome(*(flight.hold(done, a, info[k]) for k, a in zip(sim.Outcome._fields, last)))
        return flight.hold(done, obs, obs2), state2, outcome, switched, which, used, backing, flown, t + 1

    last = flight.no_outcome(env, env_params, state, True)
    which, d0 = best_of(state)  # t_0: if no backup keeps the margin even now, the best one flies from the start
    switched = jnp.where(d0 < threshold, 0, -1).astype(jnp.int32)
    carry = (obs, state, last, switched, which, which, switched >= 0, jnp.zeros_like(switched),
             jnp.zeros((), jnp.int32))
    max_steps = env_params.engagement.max_steps
    out = jax.lax.while_loop(lambda c: jnp.any(~c[1].done) & (c[8] < max_steps), body, carry)
    return out[2], out[3], out[5], out[7]


def _models_array(env_params, domain: Domain, models: str):
    """The (M, 3) rows of (N', b, lag) the backups are predicted against; None: the episode's own."""
    if models == "true":
        return None
    if models == "nominal":
        d = randomize.nominal_episode(env_params.engagement, env_params.episode)
        return jnp.stack([d.nav_ratio, jnp.asarray(d.gravity_compensation, jnp.float64), d.pfv_lag_s])[None]
    return jnp.asarray(envelope_models(domain))


CHUNK = 256
"""Engagements flown together (a progress line after each)."""


def fly_block(agent: Agent, shield: ShieldConfig, domain: Domain, samples: int, seed: int, lo: int, hi: int,
              log=None) -> dict:
    """Engagements lo..hi-1 of the robustness sample (`samples`, `seed`; one of its blocks, drawn as
    `evade robustness` draws it) flown by the shielded agent, CHUNK at a time: robustness.csv's
    columns and `shield_step` (the step a backup first took over, -1: never), `shield_backup` (the
    index in BACKUPS of the one that took over last) and `shield_backup_steps` (the steps the backups
    flew)."""
    env, params = rb.environment(domain, agent.scenario, agent.learner.env.observation)
    batch = rb.sample(env, params, samples, seed, lo, hi)
    models = _models_array(params, domain, shield.models)
    parts, start = [], time.perf_counter()
    for a in range(0, hi - lo, CHUNK):
        b = min(a + CHUNK, hi - lo)
        part = jax.tree_util.tree_map(lambda x: x[a:b], (batch.keys, batch.obs, batch.states))
        parts.append(jax.device_get(shielded_flight(agent.learner, env, shield.check_every, params, agent.params,
                                                    agent.obs_norm, models, jnp.asarray(shield.margin_m),
                                                    jnp.asarray(shield.release), *part)))
        if log:
            wall = time.perf_counter() - start
            escapes = sum(int(np.sum(p[0].escaped)) for p in parts)
            log(f"shield: engagements {lo}-{lo + b - 1} of {samples} flown, {escapes} of them escaped, "
                f"{b / wall:.1f} engagements/s, ETA {(hi - lo - b) * wall / b:.0f} s (this block)")
    o = sim.Outcome(*(np.concatenate([np.asarray(getattr(p[0], k)) for p in parts]) for k in sim.Outcome._fields))
    switched = np.concatenate([np.asarray(p[1]) for p in parts])
    which = np.concatenate([np.asarray(p[2]) for p in parts])
    flown = np.concatenate([np.asarray(p[3]) for p in parts])
    cols = {**rb.drawn(params, batch, lo), **o._asdict()}
    cols["shield_step"] = switched
    cols["shield_backup"] = np.where(switched >= 0, which, -1)
    cols["shield_backup_steps"] = flown
    return cols


SHIELD_COLUMNS = rb.COLUMNS + ("shield_step", "shield_backup", "shield_backup_steps")


def shield_robustness(agent: Agent, config: ShieldConfig, out_dir: Path | None, samples: int, seed: int,
                      domain: Domain | None = None, log=None) -> dict:
    """`evade robustness` of the shielded agent: robustness.csv (its columns and the shield's) and
    robustness_summary.{csv,md} into out_dir (None: write nothing), the summary with the number of
    flights the backup took over and the median time it did."""
    domain = domain or Domain()
    if samples < 1:
        raise ShieldError(f"--samples {samples}: need at least one engagement")
    parts = [fly_block(agent, config, domain, samples, seed, lo, hi, log) for lo, hi in rb.blocks(samples)]
    columns = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    took_over = columns["shield_step"] >= 0
    result = rb.write_columns(columns, out_dir, "robustness", f"Robustness of {agent.path} with the shield "
                              f"({config.models}, margin {config.margin_m:g} m, every {config.check_every} "
                              f"steps): {samples} engagements, seed {seed}", SHIELD_COLUMNS)
    result["summary"]["shield_takeovers"] = int(took_over.sum())
    result["summary"]["shield_takeover_time_median_s"] = (
        float(np.median(columns["shield_step"][took_over])) * agent.scenario.config.simulation.dt_s
        if took_over.any() else None)
    return result


def shield(agent_path: str | Path, out_dir: Path, samples: int, seed: int, config: ShieldConfig,
           reference: Path | None = None, log=None) -> dict:
    """`evade shield`: the shielded agent over the robustness sample (`samples`, `seed`) and through the
    nominal engagement, and, with `reference` (an `evade escapability` study of that sample), against
    the per-engagement optimum. Writes robustness.csv and its summary, shield.json (the request and
    the results) and, with a reference, robustness_reference*; returns shield.json's content and the
    written paths."""
    from evade.experiments import escapability as esc
    from evade.files import write_json
    from evade.learners import checkpoint as ckpt
    from evade.learners.registry import load_agent

    try:
        agent = load_agent(agent_path)
    except ckpt.CheckpointError as err:
        raise ShieldError(str(err)) from err
    if reference is not None:
        try:
            esc.read_reference(Path(reference))  # a folder without a study fails before any flight
        except esc.EscapabilityError as err:
            raise ShieldError(str(err)) from err
    out_dir = Path(out_dir)
    if out_dir.exists() and not out_dir.is_dir():
        raise ShieldError(f"--out {out_dir} is a file, not a folder")
    out_dir.mkdir(parents=True, exist_ok=True)
    result = shield_robustness(agent, config, out_dir, samples, seed, log=log)
    nominal = shield_robustness(agent, config, None, 1, 0, Domain.nominal(agent.scenario))["rows"]
    report = {"agent": str(agent_path), "shield": config.to_dict(), "samples": samples, "seed": seed,
              "summary": result["summary"],
              "nominal": {k: v[0].item() for k, v in nominal.items()
                          if k in sim.Outcome._fields or k.startswith("shield_")}}
    paths = list(result["paths"])
    if reference is not None:
        try:
            against = esc.against_reference(result["rows"], Path(reference))
        except esc.EscapabilityError as err:
            raise ShieldError(str(err)) from err
        paths += esc.write_reference(out_dir, against, f"{agent_path} with the shield against the escapability "
                                                       f"study {reference}")
        report["reference"] = {k: v for k, v in against.items() if k not in ("by_factor", "grid")}
    paths.append(write_json(out_dir / "shield.json", report))
    return {**report, "paths": paths}
