"""Running engagements: the compiled loop, termination, and the outcome metrics (scenario page,
"The end of an engagement, evasion distance and residual velocity").

`run` flies one engagement in a `lax.while_loop` and returns its `Outcome`; `jax.vmap(run)` flies a
batch that differs in initial states, parameters and schedules. `rollout` records a trajectory.
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from evade.engagement import outcome as objective
from evade.engagement import schedule as sched
from evade.engagement.dynamics import (
    EngagementParams,
    EngagementState,
    distance_m,
    efv_acceleration,
    limit_efv_command,
    select,
    step,
)
from evade.physics import vec
from evade.physics.frames import altitude_m


class Outcome(NamedTuple):
    """The end of an engagement. Discrete values are taken at t_{n-1}, the last state before the
    distance grew (what the paper's tables and the reward use); the cpa_ values refine them to the
    closest approach inside the step."""

    evasion_distance_m: jnp.ndarray
    cpa_distance_m: jnp.ndarray
    residual_velocity_mps: jnp.ndarray
    cpa_residual_velocity_mps: jnp.ndarray
    time_s: jnp.ndarray
    steps: jnp.ndarray
    escaped: jnp.ndarray
    crashed: jnp.ndarray
    truncated: jnp.ndarray
    pursuer_speed_mps: jnp.ndarray


class Termination(NamedTuple):
    """How a step ended the engagement, if it did."""

    closest: jnp.ndarray  # d(t_n) >= d(t_{n-1}): the distance has passed its minimum
    crashed: jnp.ndarray  # the EFV's altitude at t_n is below the floor
    truncated: jnp.ndarray  # t_n reached the time limit with neither of the above

    @property
    def ended(self):
        return self.closest | self.crashed


def termination(params: EngagementParams, prev: EngagementState, nxt: EngagementState) -> Termination:
    """The end tests after the step prev -> nxt. A crash wins over the distance test."""
    crashed = params.floor_enabled & (altitude_m(nxt.r_e, params.earth_radius_m) < 0.0)
    d_prev = distance_m(prev)
    closest = (distance_m(nxt) >= d_prev) & (d_prev > 0.0) & ~crashed
    truncated = ~(closest | crashed) & (nxt.step >= params.max_steps)
    return Termination(closest, crashed, truncated)


def outcome(params: EngagementParams, last: EngagementState, efv_accel, steps, crashed, truncated) -> Outcome:
    """Metrics from the last state before the end, t_{n-1} (or the final state when truncated).

    The closest approach inside the step is tau = clip(-Delta.w / |w|^2, -dt, dt),
    d_cpa = |Delta + w tau|, with the residual velocity |v_E + tau a_E| there."""
    delta = last.r_e - last.r_p
    w = last.v_e - last.v_p
    tau = jnp.clip(-vec.dot(delta, w) / vec.dot(w, w), -params.dt_s, params.dt_s)
    evasion = vec.norm(delta)
    return Outcome(
        evasion_distance_m=evasion,
        cpa_distance_m=vec.norm(delta + w * tau),
        residual_velocity_mps=vec.norm(last.v_e),
        cpa_residual_velocity_mps=vec.norm(last.v_e + tau * efv_accel),
        time_s=last.step * params.dt_s,
        steps=steps,
        escaped=objective.escaped(evasion, crashed, params.capture_radius_m),
        crashed=crashed,
        truncated=truncated,
        pursuer_speed_mps=vec.norm(last.v_p),
    )


def scheduled_command(params: EngagementParams, schedule: sched.CommandSchedule, state: EngagementState):
    """Stage 1 of Fig. 3 for an open-loop schedule: move toward the active target."""
    tgt = sched.target(schedule, state.step, state.efv_cmd)
    return limit_efv_command(params, state.efv_cmd, tgt - state.efv_cmd)


class _Carry(NamedTuple):
    state: EngagementState
    done: jnp.ndarray
    crashed: jnp.ndarray
    truncated: jnp.ndarray
    efv_accel: jnp.ndarray
    steps: jnp.ndarray


def _advance(params, schedule, carry: _Carry) -> _Carry:
    """One step; a finished engagement stays as it is (under vmap the loop runs until the whole batch
    has finished)."""
    cmd = scheduled_command(params, schedule, carry.state)
    nxt, accel = step(params, carry.state, cmd)
    end = termination(params, carry.state, nxt)
    live = ~carry.done
    new = _Carry(
        state=select(end.ended, carry.state, nxt),
        done=end.ended | end.truncated,
        crashed=end.crashed,
        truncated=end.truncated,
        efv_accel=accel,
        steps=nxt.step,
    )
    return select(live, new, carry)


@jax.jit
def run(params: EngagementParams, initial: EngagementState, schedule: sched.CommandSchedule) -> Outcome:
    """Fly one engagement to its end under an open-loop schedule."""
    zero = jnp.zeros((), bool)
    carry = _Carry(initial, zero, zero, zero, jnp.zeros(3), initial.step)
    c = jax.lax.while_loop(lambda c: ~c.done, partial(_advance, params, schedule), carry)
    # A truncated engagement reports its final state; its a_E is taken there, under its last commands.
    accel = jnp.where(c.truncated, efv_acceleration(params, c.state.r_e, c.state.v_e, c.state.efv_cmd), c.efv_accel)
    return outcome(params, c.state, accel, c.steps, c.crashed, c.truncated)


MIN_SHARD_PER_DEVICE = 256


def shard_batch(tree, batch: int):
    """Spread a batch over the host's devices, so a batched call uses every core: leaves with the
    leading batch axis are split along it, others (shared parameters) are replicated. A no-op on one
    device. evade asks XLA for one CPU device per core at import (see evade/__init__.py)."""
    devices = jax.devices()
    n = len(devices)
    # Each while-loop iteration synchronises the devices; below a few hundred engagements per device
    # that costs more than the second core gives (benchmarks/bench_sim.py: 64 engagements ran 2x
    # slower sharded).
    if n == 1 or batch % n or batch < MIN_SHARD_PER_DEVICE * n:
        return tree
    mesh = Mesh(np.array(devices), ("batch",))
    split, replicate = NamedSharding(mesh, PartitionSpec("batch")), NamedSharding(mesh, PartitionSpec())
    return jax.tree_util.tree_map(
        lambda x: jax.device_put(x, split if jnp.ndim(x) and jnp.shape(x)[0] == batch else replicate), tree
    )


def broadcast(tree, n: int):
    """Repeat every leaf of a pytree n times along a new leading axis."""
    return jax.tree_util.tree_map(lambda x: jnp.broadcast_to(x, (n,) + jnp.shape(x)), tree)


@jax.jit
def run_batch(params: EngagementParams, initial: EngagementState, schedule: sched.CommandSchedule) -> Outcome:
    """Fly a batch of engagements. `initial` and `schedule` carry a leading batch axis on every leaf
    (see `broadcast`); `params` either does too, so the batch differs in parameters, or is one
    unbatched EngagementParams shared by all (its constants stay scalars). On one device the shared
    form ran 2.5x faster in an ad-hoc comparison; spread over two devices the two forms are within
    10% of each other (benchmarks/bench_sim.py records both)."""
    params_axis = None if jnp.ndim(params.dt_s) == 0 else 0
    return jax.vmap(run, in_axes=(params_axis, 0, 0))(params, initial, schedule)


def fly_schedule_batch(params: EngagementParams, initial: EngagementState,
                       schedule: sched.CommandSchedule) -> Outcome:
    """A batch of engagements, each flown under its own open-loop command schedule: `run_batch` with
    the batch spread over all host devices."""
    batch = jnp.shape(initial.step)[0]
    return run_batch(*shard_batch((params, initial, schedule), batch))


@partial(jax.jit, static_argnames=("n_steps",))
def rollout(
    params: EngagementParams, initial: EngagementState, schedule: sched.CommandSchedule, n_steps: int
) -> EngagementState:
    """The states at t_1 .. t_{n_steps} under a schedule, with no termination (for figures and
    conservation checks). Leaves carry a leading time axis."""

    def body(state, _):
        nxt, _ = step(params, state, scheduled_command(params, schedule, state))
        return nxt, nxt

    _, states = jax.lax.scan(body, initial, None, length=n_steps)
    return states


def outcome_dict(o: Outcome) -> dict:
    """An unbatched Outcome as plain Python values, the keys of `evade simulate --json`."""
    kinds = {"steps": int, "escaped": bool, "crashed": bool, "truncated": bool}
    return {k: kinds.get(k, float)(np.asarray(v).item()) for k, v in o._asdict().items()}


class Trajectory(NamedTuple):
    """One engagement recorded from t_0 to its end t_{n-1} (numpy, geocentric, radians)."""

    t_s: np.ndarray
    states: EngagementState  # leaves with a leading time axis; states[0] is the initial state
    outcome: dict


def fly(scenario, schedule: "sched.Schedule | None" = None) -> Trajectory:
    """Fly one engagement of a calibrated scenario under an open-loop schedule (None: no manoeuvre)
    and record it, for the CLI and the figures."""
    params, initial = scenario.params, scenario.initial_state
    cmd_schedule = sched.hold() if schedule is None else schedule.to_jax(scenario.config.simulation.dt_s)
    result = outcome_dict(run(params, initial, cmd_schedule))
    last = int(round(result["time_s"] / scenario.config.simulation.dt_s))
    # Always the full horizon, so that one compiled rollout serves every engagement of a scenario.
    states = rollout(params, initial, cmd_schedule, scenario.config.max_steps)
    states = jax.tree_util.tree_map(
        lambda first, rest: np.concatenate([np.asarray(first)[None], np.asarray(rest)])[: last + 1],
        initial, states,
    )
    return Trajectory(np.arange(last + 1) * scenario.config.simulation.dt_s, states, result)
