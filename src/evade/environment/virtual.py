"""The virtual engagement of the paper's Fig. 6: from the current state, hold the EFV's commands and
fly the engagement (PFV still on PN) to its end; its outcome is the *prospective* one.

It dominates the cost of training. Three settings (a `VirtualConfig`) trade cost for accuracy:
- `integrator`: "heun" (second order, 2 force evaluations a step; default) or "rk4" (the
  simulation's own, 4). The PN commands are sampled every simulation step either way, which is what
  the outcome is sensitive to: with Heun at the simulation's dt the prospective outcome is within
  3e-4 m and 2e-5 m/s of the full RK4 run (measured 2.3e-4 m and 1.1e-5 m/s over 48 states of four
  engagements, tests/test_environment.py).
- `step_multiplier` and `tgo_fraction`: each virtual step may span k simulation steps,
  k = clip(floor(tgo_fraction * t_go / dt), 1, step_multiplier), t_go = d / closing speed, so steps
  are long far from the pursuer and the simulation's own near it. An end found by a long step is
  redone at dt, so the closest approach is always found on the simulation's grid (the refinement).
  Long steps sample PN more coarsely: k = 2 already moves the outcome by ~0.06 m and ~0.04 m/s (one
  step of the end time), so the default is k = 1.
- `refresh_every` (used by the environment): the virtual engagement is re-flown every this many agent
  steps of a batch (in between, the prospective outcome and the potential are held).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp

from evade.engagement import simulate as sim
from evade.engagement.dynamics import EngagementParams, EngagementState, efv_acceleration, select, step
from evade.physics import integrate, vec


@dataclass(frozen=True)
class VirtualConfig:
    """Cost and accuracy of the virtual engagement (static: it shapes the compiled program)."""

    integrator: str = "heun"
    """"heun" (order 2, half the cost) or "rk4" (the simulation's integrator)."""
    step_multiplier: int = 1
    """Longest virtual step, in simulation steps; 1 keeps the simulation's dt throughout."""
    tgo_fraction: float = 0.05
    """A long virtual step spans at most this fraction of the time to go."""
    refresh_every: int = 10
    """Agent steps between two virtual engagements of a batch (1: every step)."""

    def __post_init__(self):
        if self.integrator not in integrate.INTEGRATORS:
            raise ValueError(f"virtual.integrator = {self.integrator!r}; allowed: {', '.join(integrate.INTEGRATORS)}")
        if not isinstance(self.step_multiplier, int) or self.step_multiplier < 1:
            raise ValueError(f"virtual.step_multiplier = {self.step_multiplier!r} must be an integer >= 1")
        if not 0.0 < self.tgo_fraction <= 1.0:
            raise ValueError(f"virtual.tgo_fraction = {self.tgo_fraction!r} must be in (0, 1]")
        if not isinstance(self.refresh_every, int) or self.refresh_every < 1:
            raise ValueError(f"virtual.refresh_every = {self.refresh_every!r} must be an integer >= 1")


FULL_RESOLUTION = VirtualConfig(integrator="rk4", step_multiplier=1, refresh_every=1)
"""The virtual engagement as the simulation itself, step for step."""


def step_multiplier(params: EngagementParams, cfg: VirtualConfig, state: EngagementState):
    if cfg.step_multiplier == 1:
        return jnp.ones((), jnp.int32)
    delta = state.r_e - state.r_p
    w = state.v_e - state.v_p
    d = vec.norm(delta)
    closing = jnp.maximum(-vec.dot(delta, w) / d, 1e-3)
    k = jnp.floor(cfg.tgo_fraction * d / closing / params.dt_s).astype(jnp.int32)
    k = jnp.clip(k, 1, cfg.step_multiplier)
    return jnp.minimum(k, params.max_steps - state.step)


class _Carry(NamedTuple):
    state: EngagementState
    fine: jnp.ndarray  # a long step overshot the end: redo it at the simulation's dt
    done: jnp.ndarray
    crashed: jnp.ndarray
    truncated: jnp.ndarray
    efv_accel: jnp.ndarray
    steps: jnp.ndarray


def prospective_outcome(params: EngagementParams, cfg: VirtualConfig, state: EngagementState) -> sim.Outcome:
    """The outcome of the engagement from `state` with the EFV's commands held at state.efv_cmd."""
    integrator = integrate.INTEGRATORS[cfg.integrator]

    def body(c: _Carry) -> _Carry:
        k = jnp.where(c.fine, 1, step_multiplier(params, cfg, c.state))
        nxt, accel = step(params._replace(dt_s=k * params.dt_s), c.state, c.state.efv_cmd, integrator)
        nxt = nxt._replace(step=c.state.step + k)
        end = sim.termination(params, c.state, nxt)
        # An end found by a long step is not trusted: go back and find it on the simulation's grid.
        overshoot = end.ended & (k > 1)
        accept_end = end.ended & ~overshoot
        return _Carry(
            state=select(end.ended, c.state, nxt),
            fine=c.fine | overshoot,
            done=accept_end | end.truncated,
            crashed=end.crashed & accept_end,
            truncated=end.truncated,
            efv_accel=accel,
            steps=jnp.where(end.ended, c.state.step + 1, nxt.step),
        )

    zero = jnp.zeros((), bool)
    already = state.step >= params.max_steps
    init = _Carry(state, zero, already, zero, already, jnp.zeros(3), state.step)
    c = jax.lax.while_loop(lambda c: ~c.done, body, init)
    accel = jnp.where(c.truncated, efv_acceleration(params, c.state.r_e, c.state.v_e, c.state.efv_cmd), c.efv_accel)
    return sim.outcome(params, c.state, accel, c.steps, c.crashed, c.truncated)
