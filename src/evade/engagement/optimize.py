"""The optimal open-loop escape: the command history that maximises the residual velocity subject to
an evasion distance above the capture radius, no crash, the command ranges and the per-step rate
limits (scenario page, "The end of an engagement"; paper problem 8 without the policy).

The decision variables are the per-step command rates u_i in [-1, 1]^2 (a fraction of the rate limit,
as the environment's action), so the rate limit holds by construction and the ranges by the clip of
`limit_efv_command`. The engagement is flown for a fixed horizon by a `lax.scan` that freezes the state
at t_{n-1} once the end test fires, exactly as `simulate.run` does; its discrete evasion distance
d(t_{n-1}) and residual velocity |v_E(t_{n-1})| are piecewise smooth in u (the end step n is an integer
that moves as u does, and d is the minimum of a sampled distance, continuous across a change of n), so
reverse-mode gradients through the RK4 steps are exact almost everywhere.

The method: projected Adam on the rates (the box [-1, 1] is kept by a clip after every step, so
full-rate arcs sit exactly at the limit; a tanh squash can never reach it and its gradient vanishes
there), an augmented Lagrangian for the two inequality constraints
    g_d = (R_c + margin) - d(t_{n-1}) <= 0,    g_h = -min_i h_E(t_i) <= 0,
a coarse-to-fine control grid (rates held over blocks of `block_steps[k]` steps, down to single
steps), and many random starts flown as one batch. The best feasible iterate of every start is kept,
so the answer is a flown, feasible command history, never an extrapolation.

Everything here is pure engagement math over pytrees; I/O, schedules and tables are in
`evade.experiments.optimum`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import partial
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from evade.engagement import outcome as objective
from evade.engagement.config import MAX_SEED
from evade.engagement import simulate as sim
from evade.engagement.dynamics import (
    EngagementParams,
    EngagementState,
    distance_m,
    limit_efv_command,
    select,
    step,
)
from evade.physics import vec


class OptimizeError(RuntimeError):
    """No start found a feasible escape."""


@dataclass(frozen=True)
class OptimizeConfig:
    """Settings of `optimize`. The defaults are those of `evade optimize` (docs/optimum.md gives the
    reasons and the measured cost)."""

    starts: int = 32
    """Random starts, flown and differentiated as one batch."""
    horizon_steps: int = 1800
    """Steps flown per engagement (18 s). Every good escape here ends before 16 s (the full pull-up
    from t = 0, the slowest, at 15.5 s); an iterate still open at the horizon counts as infeasible."""
    segment_steps: int = 60
    """Steps per rematerialised segment of the scan (`jax.checkpoint`): the backward pass keeps only
    segment boundaries and re-flies each segment. Without it the stacked residuals of 1800 steps made
    the gradient 5x slower (measured, docs/optimum.md)."""
    block_steps: tuple[int, ...] = (100, 25, 5, 1)
    """The coarse-to-fine control grid: rates are held over blocks of this many steps, level by level."""
    iterations: tuple[int, ...] = (120, 80, 60, 60)
    """Adam iterations per level."""
    learning_rate: tuple[float, ...] = (0.08, 0.04, 0.02, 0.01)
    """Adam's step per level (rates are O(1)); cosine-decayed to a tenth within each level."""
    margin_m: float = 0.002
    """The distance constraint aims at R_c + margin_m, so that the discrete escape test d > R_c holds."""
    penalty: float = 4.0
    """rho of the augmented Lagrangian, (m/s) per m^2 of violation."""
    initial_multiplier: float = 1.0
    """lambda_d at the start ((m/s) per m): near the distance constraint's true price."""
    dual_every: int = 10
    """Iterations between multiplier updates lambda <- max(0, lambda + rho g)."""
    polish_rounds: int = 20
    """Rounds of `polish` on the better half of the starts after the last level."""
    seed: int = field(default=0, metadata={"range": (0, MAX_SEED)})
    """Seed of the random starts."""

    def __post_init__(self):
        for name in ("starts", "horizon_steps", "segment_steps", "dual_every", "polish_rounds", "seed"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool):
                raise ValueError(f"{name} = {v!r} must be an integer")
        for name in ("margin_m", "penalty", "initial_multiplier", "learning_rate"):
            v = getattr(self, name)
            if not all(isinstance(x, (int, float)) and np.isfinite(x) for x in (v if isinstance(v, tuple) else (v,))):
                raise ValueError(f"{name} = {v!r} must be finite numbers")
        if self.starts < 1:
            raise ValueError(f"starts = {self.starts} must be >= 1")
        if not 0 <= self.seed <= MAX_SEED:
            raise ValueError(f"seed = {self.seed} must be in [0, {MAX_SEED}]")
        if self.horizon_steps < 1 or self.segment_steps < 1 or self.horizon_steps % self.segment_steps:
            raise ValueError(f"horizon_steps = {self.horizon_steps} must be a positive multiple of "
                             f"segment_steps = {self.segment_steps}")
        if not (len(self.block_steps) == len(self.iterations) == len(self.learning_rate)) or not self.block_steps:
            raise ValueError(f"iterations = {self.iterations}: block_steps, iterations and learning_rate need one "
                             f"entry per level (block_steps = {self.block_steps}, learning_rate = {self.learning_rate})")
        for b in self.block_steps:
            if b < 1 or self.horizon_steps % b:
                raise ValueError(f"block_steps = {self.block_steps}: {b} does not divide horizon_steps = "
                                 f"{self.horizon_steps}")
        if any(i < 0 for i in self.iterations):
            raise ValueError(f"iterations = {self.iterations} must be >= 0")
        if self.polish_rounds < 0:
            raise ValueError(f"polish_rounds = {self.polish_rounds} must be >= 0")
        if self.dual_every < 1:
            raise ValueError(f"dual_every = {self.dual_every} must be >= 1")
        if not self.penalty > 0:
            raise ValueError(f"penalty = {self.penalty} must be > 0")
        if not self.margin_m >= 0:
            raise ValueError(f"margin_m = {self.margin_m} must be >= 0")


class Flight(NamedTuple):
    """What the optimiser needs of one engagement flown under per-step rates."""

    evasion_distance_m: jnp.ndarray  # d(t_{n-1})
    residual_velocity_mps: jnp.ndarray  # |v_E(t_{n-1})|
    min_altitude_m: jnp.ndarray  # lowest EFV altitude over t_1 .. t_n (the crash step included)
    ended: jnp.ndarray  # the distance test or the floor fired within the horizon
    crashed: jnp.ndarray
    steps: jnp.ndarray  # n, the step whose test fired (the `steps` of simulate's outcome)


class _Carry(NamedTuple):
    state: EngagementState  # frozen at t_{n-1} once ended
    done: jnp.ndarray
    crashed: jnp.ndarray
    min_alt: jnp.ndarray
    steps: jnp.ndarray


def _advance(params: EngagementParams, carry: _Carry, u) -> _Carry:
    """One step of Fig. 3 with the command change u * rate limit; a finished engagement is frozen."""
    state = carry.state
    cmd = limit_efv_command(params, state.efv_cmd, u * params.efv_rate_limit_rad)
    nxt, _ = step(params, state, cmd)
    end = sim.termination(params, state, nxt)
    live = ~carry.done
    alt = vec.norm(nxt.r_e) - params.earth_radius_m
    return _Carry(
        state=select(live & ~end.ended, nxt, state),
        done=carry.done | end.ended,
        crashed=carry.crashed | (live & end.crashed),
        min_alt=jnp.where(live, jnp.minimum(carry.min_alt, alt), carry.min_alt),
        steps=jnp.where(live & end.ended, nxt.step, carry.steps),
    )


def fly_rates(params: EngagementParams, initial: EngagementState, rates, segment_steps: int = 60) -> Flight:
    """Fly one engagement under per-step rates (N, 2) in [-1, 1] (clipped) for N steps, differentiably.

    The scan runs over segments of `segment_steps` steps, each under `jax.checkpoint`."""
    rates = jnp.clip(rates, -1.0, 1.0)
    n = rates.shape[0]
    if n % segment_steps:
        raise ValueError(f"{n} steps is not a multiple of segment_steps = {segment_steps}")

    @jax.checkpoint
    def segment(carry, us):
        return jax.lax.scan(lambda c, u: (_advance(params, c, u), None), carry, us)[0], None

    start = _Carry(initial, jnp.zeros((), bool), jnp.zeros((), bool),
                   vec.norm(initial.r_e) - params.earth_radius_m, jnp.zeros((), jnp.int32))
    c, _ = jax.lax.scan(segment, start, rates.reshape(n // segment_steps, segment_steps, 2))
    return Flight(distance_m(c.state), vec.norm(c.state.v_e), c.min_alt, c.done, c.crashed, c.steps)


def command_history(params: EngagementParams, initial: EngagementState, rates):
    """The commands (alpha, heel) in rad in force over each step i (from t_i to t_{i+1}) under per-step
    rates (N, 2), exactly as `fly_rates` applies them (no termination)."""

    def body(state, u):
        cmd = limit_efv_command(params, state.efv_cmd, jnp.clip(u, -1.0, 1.0) * params.efv_rate_limit_rad)
        return step(params, state, cmd)[0], cmd

    return jax.lax.scan(body, initial, rates)[1]


class Problem(NamedTuple):
    """Constants of the constrained problem."""

    target_distance_m: jnp.ndarray  # R_c + margin
    capture_radius_m: jnp.ndarray
    penalty: jnp.ndarray  # rho
    floor_enabled: jnp.ndarray


def problem_of(params: EngagementParams, config: "OptimizeConfig") -> Problem:
    """The constrained problem of a scenario: its capture radius R_c (evade.engagement.outcome) is the
    escape test, R_c + margin the distance constraint's target."""
    return Problem(jnp.asarray(params.capture_radius_m + config.margin_m), jnp.asarray(params.capture_radius_m),
                   jnp.asarray(config.penalty), jnp.asarray(params.floor_enabled))


def constraints(problem: Problem, f: Flight):
    """(g_d, g_h), each <= 0 when satisfied. The floor constraint is void when the floor is off."""
    g_d = problem.target_distance_m - f.evasion_distance_m
    g_h = jnp.where(problem.floor_enabled, -f.min_altitude_m, -1.0)
    return jnp.stack([g_d, g_h])


def feasible(problem: Problem, f: Flight):
    """An escape by the simulator's own test: ended, not crashed, evasion distance above R_c."""
    return f.ended & objective.escaped(f.evasion_distance_m, f.crashed, problem.capture_radius_m)


def augmented_lagrangian(problem: Problem, f: Flight, multipliers):
    """-v + (1/2 rho) sum (max(0, lambda + rho g)^2 - lambda^2) (Nocedal & Wright, eq. 17.65)."""
    g = constraints(problem, f)
    rho = problem.penalty
    return -f.residual_velocity_mps + jnp.sum(jnp.maximum(0.0, multipliers + rho * g) ** 2 - multipliers**2) / (2 * rho)


@partial(jax.jit, static_argnames=("segment_steps",))
def loss_and_grad(params, initial, problem: Problem, rates, multipliers, segment_steps: int):
    """For a batch of rates (B, N, 2) and multipliers (B, 2): the Lagrangian's gradient wrt the rates
    and each start's Flight (the forward pass of the same call)."""

    def one(r, lam):
        f = fly_rates(params, initial, r, segment_steps)
        return augmented_lagrangian(problem, f, lam), f

    grad = jax.vmap(jax.grad(one, has_aux=True))
    return grad(rates, multipliers)


@partial(jax.jit, static_argnames=("segment_steps",))
def fly_rates_batch(params, initial, rates, segment_steps: int) -> Flight:
    """`fly_rates` over a batch of per-step command-rate histories (B, N, 2): one Flight per start."""
    return jax.vmap(lambda r: fly_rates(params, initial, r, segment_steps))(rates)


@partial(jax.jit, static_argnames=("segment_steps",))
def loss_and_grad_rows(params, per_row: dict, initial, problem: Problem, rates, multipliers, segment_steps: int):
    """`loss_and_grad` with an engagement of its own per row: row i flies
    `params._replace(**{k: v[i] for k, v in per_row.items()})` from initial[i] (e.g. engagements
    drawn from a domain, each repeated once per start). The fields that differ are per_row's; the
    others stay shared scalars, which XLA keeps out of the batch (about 4x faster than batching
    every field, measured)."""

    def one(row, s0, r, lam):
        f = fly_rates(params._replace(**row), s0, r, segment_steps)
        return augmented_lagrangian(problem, f, lam), f

    return jax.vmap(jax.grad(one, argnums=2, has_aux=True))(per_row, initial, rates, multipliers)


@partial(jax.jit, static_argnames=("segment_steps",))
def fly_rates_rows(params, per_row: dict, initial, rates, segment_steps: int) -> Flight:
    """`fly_rates` with an engagement of its own per row (as `loss_and_grad_rows`)."""
    return jax.vmap(lambda row, s0, r: fly_rates(params._replace(**row), s0, r, segment_steps))(per_row, initial, rates)


def random_starts(key, starts: int, horizon_steps: int):
    """Random per-step rates (B, N, 2): alpha in three phases of random constant rate (half of them
    at the limit: a bang-bang guess, the shape optimal control theory expects of a rate-limited
    command) split at two random steps, heel at one random constant rate."""
    k1, k2, k3, k4 = jax.random.split(key, 4)
    cuts = jnp.sort(jax.random.uniform(k1, (starts, 2), minval=0.0, maxval=horizon_steps * 0.8), axis=1)
    levels = jax.random.uniform(k2, (starts, 3), minval=-1.0, maxval=1.0)
    bang = jax.random.bernoulli(k3, 0.5, (starts, 3))
    levels = jnp.where(bang, jnp.sign(levels), levels)
    i = jnp.arange(horizon_steps)[None, :]
    alpha = jnp.where(i < cuts[:, :1], levels[:, :1], jnp.where(i < cuts[:, 1:], levels[:, 1:2], levels[:, 2:]))
    heel = jnp.broadcast_to(jax.random.uniform(k4, (starts, 1), minval=-1.0, maxval=1.0), alpha.shape)
    return jnp.stack([alpha, heel], axis=-1)


def _to_blocks(rates, block: int):
    b, n, _ = rates.shape
    return rates.reshape(b, n // block, block, 2).mean(axis=2)


def _from_blocks(z, block: int):
    return jnp.repeat(z, block, axis=1)


@partial(jax.jit, static_argnames=("block",), donate_argnums=(0, 1, 2))
def _adam_step(z, m, v, grad_full, count, lr, block: int):
    """One projected Adam step on the block rates z (B, K, 2) from the full per-step gradient (the
    gradient wrt a block is the sum over its steps); the bias-corrected moments as optax.adam."""
    g = grad_full.reshape(z.shape[0], z.shape[1], block, 2).sum(axis=2)
    b1, b2, eps = 0.9, 0.999, 1e-8
    m = b1 * m + (1 - b1) * g
    v = b2 * v + (1 - b2) * g * g
    mh = m / (1 - b1**count)
    vh = v / (1 - b2**count)
    return jnp.clip(z - lr * mh / (jnp.sqrt(vh) + eps), -1.0, 1.0), m, v


class Result(NamedTuple):
    """The optimiser's answer. `rates` (N, 2) is the best feasible start's per-step rate history;
    the per-start arrays have one entry per start (NaN where a start never found a feasible point)."""

    rates: np.ndarray
    flight: dict  # the best start's Flight as Python values
    best_start: int
    start_velocity_mps: np.ndarray  # each start's best feasible residual velocity
    start_distance_m: np.ndarray
    start_rates: np.ndarray  # (B, N, 2): each start's best feasible rates (zeros where none)
    history: list  # per iteration: (stage, iteration, best feasible v over starts, feasible starts)
    wall_s: float


class Best:
    """Each start's best feasible point so far (numpy)."""

    def __init__(self, b: int, n: int):
        self.v = np.full(b, -np.inf)
        self.flight = [None] * b
        self.rates = np.zeros((b, n, 2))

    def update(self, problem: Problem, rates, flight: Flight, index=None) -> np.ndarray:
        """Offer a batch of points; `index` maps batch rows to starts (default: row i is start i)."""
        f = jax.device_get(flight)
        ok = np.asarray(feasible(problem, f))
        vel = np.asarray(f.residual_velocity_mps)
        index = np.arange(len(vel)) if index is None else np.asarray(index)
        rates = np.asarray(rates)
        for row in np.flatnonzero(ok):
            s = index[row]
            if vel[row] > self.v[s]:
                self.v[s] = vel[row]
                self.rates[s] = rates[row]
                self.flight[s] = {k: np.asarray(x)[row].item() for k, x in f._asdict().items()}
        return ok

    @property
    def top(self) -> float:
        return float(self.v.max()) if np.isfinite(self.v).any() else float("nan")


def rates_from_commands(params: EngagementParams, initial: EngagementState, commands_rad, horizon_steps: int):
    """Per-step rates (horizon_steps, 2) in [-1, 1] that reproduce a command history (n, 2) in rad
    (the commands in force over steps 0..n-1, e.g. an agent's flight): each step's change over the
    rate limit, zero after the history ends."""
    cmds = np.asarray(commands_rad, float)
    if cmds.ndim != 2 or cmds.shape[1] != 2 or len(cmds) > horizon_steps:
        raise OptimizeError(f"a warm start must be (n <= {horizon_steps}, 2) commands, got {cmds.shape}")
    prev = np.concatenate([np.asarray(initial.efv_cmd)[None], cmds[:-1]])
    rates = np.zeros((horizon_steps, 2))
    rates[: len(cmds)] = np.clip((cmds - prev) / float(params.efv_rate_limit_rad), -1.0, 1.0)
    return rates


def optimize(params: EngagementParams, initial: EngagementState, config: OptimizeConfig = OptimizeConfig(),
             log: Callable[[str], None] | None = None,
             warm_starts=None) -> Result:
    """Multi-start projected Adam with an augmented Lagrangian over a coarse-to-fine control grid,
    then `polish` (module docstring). Deterministic for a given config (seed included) on a given
    machine.

    `warm_starts` (W, N, 2) per-step rates (`rates_from_commands`, e.g. learned agents' flights)
    replace the first W random starts; each is also offered as it is, so the answer is never worse
    than any feasible warm start, and the polish refines it where it stays the start's best."""
    import time

    t0 = time.perf_counter()
    problem = problem_of(params, config)
    n, b = config.horizon_steps, config.starts
    full = random_starts(jax.random.PRNGKey(config.seed), b, n)
    best = Best(b, n)
    if warm_starts is not None and len(warm_starts):
        warm = jnp.asarray(np.asarray(warm_starts, float))
        if warm.ndim != 3 or warm.shape[1:] != (n, 2) or warm.shape[0] > b:
            raise OptimizeError(f"warm starts must be (W <= starts = {b}, {n}, 2) rates, got {tuple(warm.shape)}")
        full = full.at[: warm.shape[0]].set(warm)
        ok = best.update(problem, warm, fly_rates_batch(params, initial, warm, segment_steps=config.segment_steps))
        if log:
            log(f"  {warm.shape[0]} warm start(s), {int(ok.sum())} feasible: best {best.top:.4f} m/s")
    history = descend(partial(loss_and_grad, params, initial, problem, segment_steps=config.segment_steps),
                      problem, full, best, config, log)
    if not np.isfinite(best.v).any():
        raise OptimizeError("no start found a feasible escape; raise --starts or --iterations")
    polish(params, initial, problem, config, best, history, log)
    i = int(np.argmax(best.v))
    return Result(best.rates[i], best.flight[i], i, np.where(np.isfinite(best.v), best.v, np.nan),
                  np.array([np.nan if f is None else f["evasion_distance_m"] for f in best.flight]), best.rates,
                  history, time.perf_counter() - t0)


def descend(grad_fn: Callable, problem: Problem, full, best: Best, config: OptimizeConfig,
            log: Callable[[str], None] | None = None) -> list:
    """The coarse-to-fine projected Adam with the augmented Lagrangian's dual updates, from the starts
    `full` (B, N, 2): `grad_fn(rates, multipliers)` gives the Lagrangian's gradient and each row's
    Flight (`loss_and_grad` of one engagement, or `loss_and_grad_rows`). Every iterate is offered to
    `best`; returns the history (per iteration: stage, iteration, best feasible v, feasible rows)."""
    b = full.shape[0]
    lam = jnp.tile(jnp.asarray([config.initial_multiplier, 0.0]), (b, 1))
    history = []
    for level, (block, iters, lr0) in enumerate(zip(config.block_steps, config.iterations, config.learning_rate)):
        z = _to_blocks(full, block)
        m, v = jnp.zeros_like(z), jnp.zeros_like(z)
        for it in range(iters + 1):
            full = _from_blocks(z, block)
            grad, f = grad_fn(full, lam)
            ok = best.update(problem, full, f)
            history.append((f"adam{level}", it, best.top, int(ok.sum())))
            if log and (it % 20 == 0 or it == iters):
                log(f"  level {level} (blocks of {block} steps) iteration {it}/{iters}: best feasible "
                    f"{best.top:.4f} m/s, {int(ok.sum())}/{b} starts feasible now")
            if it == iters:
                break  # the last pass only evaluates the final iterate
            if it and it % config.dual_every == 0:
                lam = jnp.maximum(0.0, lam + problem.penalty * jax.vmap(partial(constraints, problem))(f))
            lr = lr0 * (0.1 + 0.9 * 0.5 * (1 + np.cos(np.pi * it / max(iters, 1))))
            z, m, v = _adam_step(z, m, v, grad, jnp.asarray(it + 1.0), jnp.asarray(lr), block=block)
        full = _from_blocks(z, block)
    return history


POLISH_STEPS = np.concatenate([[0.0], np.geomspace(1e-4, 0.5, 15)])
"""Step lengths (max-norm of the rate change) tried at once along each polish direction."""


@partial(jax.jit, static_argnames=("segment_steps",))
def _directions(rates, gv, gd, d, target_m, segment_steps: int):
    """The polish's trial points for starts (K, N, 2): along the tangent of the distance constraint,
    the direction of steepest ascent of v with d held to first order, plus the Gauss-Newton correction
    of d onto its target, on the coordinates that are free (not at a bound the step would cross)."""
    del segment_steps

    def one(r, gv, gd, d):
        def project(free):
            gdf = jnp.where(free, gd, 0.0)
            gvf = jnp.where(free, gv, 0.0)
            t = gvf - jnp.sum(gvf * gdf) / jnp.maximum(jnp.sum(gdf * gdf), 1e-30) * gdf
            return t, gdf

        free = jnp.ones_like(r, bool)
        t, _ = project(free)
        free = ~(((r >= 1.0) & (t > 0)) | ((r <= -1.0) & (t < 0)))
        t, gdf = project(free)
        t = t / jnp.maximum(jnp.max(jnp.abs(t)), 1e-30)
        normal = gdf * (target_m - d) / jnp.maximum(jnp.sum(gdf * gdf), 1e-30)
        steps = jnp.asarray(POLISH_STEPS)[:, None, None]
        return jnp.clip(r[None] + steps * t[None] + normal[None], -1.0, 1.0)

    return jax.vmap(one)(rates, gv, gd, d)


def polish(params, initial, problem: Problem, config: OptimizeConfig, best: Best, history: list,
           log: Callable[[str], None] | None = None) -> None:
    """Refine the best starts' per-step rates in place: gradient projection on the distance
    constraint's tangent with a line search flown as one batch (every step length of POLISH_STEPS
    at once; forward flights are ~10x cheaper than a gradient). The exact gradients of v and d come
    from `loss_and_grad` itself, at multipliers that switch the constraint term off (lambda + rho g =
    0: -grad v) and on with unit weight (lambda + rho g = 1: -grad v - grad d), so no second
    differentiated program is compiled."""
    k = config.starts
    top = np.argsort(-best.v)[: max(1, (k + 1) // 2)]
    top = top[np.isfinite(best.v[top])]
    rows = np.concatenate([top, top])[:k]
    rows = np.pad(rows, (0, k - len(rows)), mode="edge")
    for rnd in range(config.polish_rounds):
        r = jnp.asarray(best.rates[rows])
        d = np.array([best.flight[s]["evasion_distance_m"] for s in rows])
        g_d = problem.target_distance_m - d
        on = np.arange(k) >= len(top)  # the second copy of each start gets the unit-weight term
        lam = np.stack([np.where(on, 1.0, -1.0) - np.asarray(problem.penalty) * g_d, np.full(k, -1e9)], axis=1)
        grad, _ = loss_and_grad(params, initial, problem, r, jnp.asarray(lam), segment_steps=config.segment_steps)
        grad = np.asarray(grad)
        n_top = len(top)
        gv = -grad[:n_top]
        gd = grad[:n_top] - grad[n_top:2 * n_top]
        trials = _directions(r[:n_top], jnp.asarray(gv), jnp.asarray(gd), jnp.asarray(d[:n_top]),
                             problem.target_distance_m, segment_steps=config.segment_steps)
        flat = trials.reshape(-1, *trials.shape[2:])
        f = fly_rates_batch(params, initial, flat, segment_steps=config.segment_steps)
        before = best.v[top].copy()
        best.update(problem, flat, f, index=np.repeat(top, len(POLISH_STEPS)))
        history.append(("polish", rnd, best.top, int(np.sum(best.v[top] > before))))
        if log:
            log(f"  polish round {rnd + 1}/{config.polish_rounds}: best feasible {best.top:.4f} m/s, "
                f"{int(np.sum(best.v[top] > before))}/{n_top} starts improved")
