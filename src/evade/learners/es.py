"""Evolution-strategy refinement of a trained actor: the paper's second step (Sec. III-C, Fig. 8,
Tables 3, 6 and 7), and evosax strategies under the same guarantee.

The elitist search of the paper. The start (attempt 0) is the best PPO agent's actor. Generation g
draws S candidates, each the best-so-far actor with every weight and bias of its mean network
perturbed by independent N(0, std^2) noise (the log-std is left alone: it does not move the
deterministic policy). Each candidate flies one deterministic engagement. A candidate *succeeds*
when it escapes (evade.engagement.outcome: evasion distance above the scenario's capture radius, no
crash); a successful candidate is *accepted* when its residual velocity beats the
best so far. The best-so-far therefore never gets worse, and the reported actor is never worse than
the start (paper, remark 1 of Sec. IV-C).

Acceptance inside a generation. All S candidates of a generation perturb the same parent (the
best-so-far at the start of the generation), which is what lets them fly in one batched call.
- `sequential` (default): candidates are compared in order, each against the best so far *including
  the candidates accepted before it in the same generation*; every improvement is a recorded
  success. This is the reading of the paper's Table 7, which lists several successes within one
  generation of 200 (attempts 1, 4, 10, 11 and 53).
- `generation`: only the generation's best successful candidate is compared with the parent; at most
  one success per generation is recorded.
Both rules choose the same next parent (the first candidate of maximal residual velocity among the
successful ones, if it beats the parent), so the searches are identical; the records differ: the
`generation` record is the `sequential` one restricted to the last success of each generation.

Attempts are numbered as in Table 7: 0 is the start, candidate s (0-based) of generation g
(0-based) of a search with S candidates per generation is attempt 1 + g S + s.

Batched evaluation. A generation's candidates are flown by one compiled program per device
(`fly_perturbed_block`, `fly_block`): the population is split over the host's devices (one per
core), each device draws its candidates' noise in one vectorised call and flies them in chunks of
`chunk` through whole engagements (`lax.map` over chunks of a `while_loop` that ends when the chunk
has ended; each candidate's forward pass is its own matrix-vector products). Every candidate has its
own weights, so a step of a batch of B candidates reads B x 0.54 MB (256x3 actor) of distinct
weights: one vmapped batch of 100 per core is bound by memory bandwidth, while a chunk of two, whose
weights stay in the core's L2 cache for its whole engagement, ran ~4x faster on the development
machine (docs/es.md, benchmarks/bench_es.py). The devices are driven by asynchronous dispatch of the
same single-device program, not by shard_map or pmap, whose multi-device compilation moved outcomes
by ~1e-8 relative: as it is, outcomes do not depend on `devices` or on `chunk` (up to UNROLL_MAX),
and equal `evade evaluate`'s to float64 rounding (tests/test_es.py). They change speed only.

Everything here is a pure function of pytrees; I/O, records and progress live in
`evade.experiments.refine`.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from functools import partial
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from evade.engagement import outcome as objective
from evade.engagement.simulate import Outcome
from evade.learners import flight as policy_flight

ACCEPTANCE_RULES = ("sequential", "generation")
"""How candidates of one generation are accepted (see the module docstring)."""

EVOSAX_STRATEGIES = {"open_es": "Open_ES", "snes": "SNES", "pgpe": "PGPE", "sep_cma_es": "Sep_CMA_ES"}
"""`--strategy` names of the evosax strategies offered beside the paper's elitist search."""

STRATEGIES = ("elitist",) + tuple(EVOSAX_STRATEGIES)

UNROLL_MAX = 8
"""Chunks up to this size run each candidate's forward pass as its own matrix-vector products;
larger ones as one vmapped (batched) product."""



def std_from_sigma(sigma: float, sigma_is_variance: bool = False) -> float:
    """The standard deviation of the perturbation. Table 3 calls sigma "the variance of normal
    distribution"; evade reads it as the standard deviation by default (the usual meaning of the
    symbol), and as a variance (std = sqrt(sigma)) when asked."""
    if not sigma > 0:
        raise ValueError(f"sigma = {sigma!r} must be positive")
    return float(np.sqrt(sigma)) if sigma_is_variance else float(sigma)


# --------------------------------------------------------------------------------------------------
# Outcomes, success and acceptance.


def fitness_r_f(o: Outcome, capture_radius_m) -> jnp.ndarray:
    """The final reward R_f of eqs. 10-11 (evade.engagement.outcome.final_reward, K_v = 10) as a
    fitness to maximise: every escape ranks above every failure, escapes by residual velocity,
    failures by evasion distance."""
    return objective.final_reward(o, capture_radius_m)


def accept(best_velocity_mps, ok, velocity_mps, rule: str = "sequential") -> jnp.ndarray:
    """Which candidates of one generation are accepted (bool, same shape as `ok`).

    best_velocity_mps: the best-so-far's residual velocity (-inf if the best so far does not
    escape); ok: each candidate succeeded; velocity_mps: each candidate's residual velocity.
    sequential: candidate i is accepted when it succeeds and beats the best of the parent and of
    the successful candidates before it; generation: only the first candidate of maximal velocity
    among the successful ones, when it beats the parent."""
    v = jnp.where(ok, velocity_mps, -jnp.inf)
    if rule == "sequential":
        before = jnp.concatenate([jnp.full((1,), -jnp.inf, v.dtype), jax.lax.cummax(v)[:-1]])
        return ok & (v > jnp.maximum(before, best_velocity_mps))
    if rule == "generation":
        i = jnp.argmax(v)
        return (jnp.arange(v.shape[0]) == i) & (v[i] > best_velocity_mps)
    raise ValueError(f"acceptance rule {rule!r}; allowed: {', '.join(ACCEPTANCE_RULES)}")


# --------------------------------------------------------------------------------------------------
# Candidates: the perturbed actor.


SPREAD_PARAMS = ("log_std", "log_concentration")
"""The actor's exploration parameters (the Gaussian's log-std, the Beta's log-concentration): they
leave the deterministic policy unchanged, so the strategies leave them alone."""


def _perturbed_leaf(path) -> bool:
    """Every leaf of the actor but its spread (SPREAD_PARAMS)."""
    return not any(getattr(p, "key", None) in SPREAD_PARAMS for p in path)


def perturb(parent, key, index, std):
    """Candidate `index` of a generation whose key is `key`: the parent with N(0, std^2) noise on every
    weight and bias of the mean network. Keyed by the candidate's index, so a candidate does not
    depend on the batch, the chunking or the population size."""
    leaves = jax.tree_util.tree_leaves_with_path(parent)
    keys = jax.random.split(jax.random.fold_in(key, index), len(leaves))
    out = []
    for k, (path, x) in zip(keys, leaves):
        if _perturbed_leaf(path):
            noise = jax.random.normal(k, jnp.shape(x), jnp.float32).astype(x.dtype)
            x = x + jnp.asarray(std, x.dtype) * noise
        out.append(x)
    return jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(parent), out)


def search_space(actor):
    """The part of the actor a strategy searches (its flat vector is what evosax sees): every leaf
    but the spread (SPREAD_PARAMS)."""
    return {k: v for k, v in actor["params"].items() if k not in SPREAD_PARAMS}


def with_search_space(actor, part):
    """The actor with its searched part replaced (cast to the actor's dtypes)."""
    params = dict(actor["params"])
    for k, v in part.items():
        params[k] = jax.tree_util.tree_map(lambda new, old: new.astype(old.dtype), v, params[k])
    return {**actor, "params": params}


# --------------------------------------------------------------------------------------------------
# Batched flight of candidates.


@dataclass(frozen=True)
class CandidateFlight:
    """Static settings of the batched candidate flight (hashable: a static argument of jit).

    learner: the agent's learner (anything with `act(params, norm, obs)` and `env`; the paper's is
    PPO); n_steps: the engagement's step limit (the scenario's max_steps); chunk: candidates flown
    together on one device (their weights should fit in one core's L2 cache; see the module
    docstring); devices: host devices the population is spread over."""

    learner: Any
    n_steps: int
    chunk: int = 2
    devices: int = 1

    def __post_init__(self):
        if self.chunk < 1 or self.devices < 1:
            raise ValueError(f"chunk = {self.chunk} and devices = {self.devices} must be >= 1")
        if self.devices > len(jax.devices()):
            raise ValueError(f"devices = {self.devices}, but only {len(jax.devices())} are available")

    def padded(self, n: int) -> int:
        """The population size rounded up to whole chunks on every device."""
        block = self.chunk * self.devices
        return -(-n // block) * block


class FlightData(NamedTuple):
    """The data every candidate flies with."""

    env_params: Any
    norm: Any  # PPO's observation statistics (None for SAC and DDPG)
    params: dict  # the agent's parameters; each candidate replaces params["actor"]


def flight_data(agent) -> FlightData:
    """The flight data of a loaded agent (evade.learners.registry.Agent or alike)."""
    return FlightData(agent.learner.env.default_params(agent.scenario), agent.obs_norm, agent.params)


def mean_action(learner, data: FlightData, actor, obs):
    """The deterministic action of the agent with `actor` as its actor: `learner.act`, as
    `evade evaluate` flies it (for PPO the clipped mean; the critic's output is unused and compiled
    away)."""
    return learner.act({**data.params, "actor": actor}, data.norm, obs)


def _fly_chunk(flight: CandidateFlight, data: FlightData, actors) -> Outcome:
    """Fly `chunk` candidates (a leading axis on every leaf of `actors`) through one engagement each
    (evade.learners.flight.fly, the flight `evade evaluate` makes)."""
    env, learner, c = flight.learner.env, flight.learner, flight.chunk
    obs, state, keys = policy_flight.starts(env, data.env_params, c)
    if c <= UNROLL_MAX:
        # Each candidate's forward pass on its own: c matrix-vector products on weights that stay in
        # cache (XLA's batched product ran slower on CPU, docs/es.md).
        members = [jax.tree_util.tree_map(lambda x, j=j: x[j], actors) for j in range(c)]

        def policy(obs):
            return jnp.stack([mean_action(learner, data, members[j], obs[j]) for j in range(c)])
    else:
        def policy(obs):
            return jax.vmap(lambda a, o: mean_action(learner, data, a, o))(actors, obs)

    return policy_flight.fly(env, data.env_params, policy, obs, state, keys, flight.n_steps)


def _chunked(flight: CandidateFlight, fn, xs):
    """lax.map of fn over chunks of `chunk` along the leading axis of xs; outputs flattened back."""
    n = jax.tree_util.tree_leaves(xs)[0].shape[0]
    blocks = jax.tree_util.tree_map(lambda x: x.reshape((n // flight.chunk, flight.chunk) + x.shape[1:]), xs)
    out = jax.lax.map(fn, blocks)
    return jax.tree_util.tree_map(lambda x: x.reshape((n,) + x.shape[2:]), out)


@partial(jax.jit, static_argnums=0)
def fly_block(flight: CandidateFlight, data: FlightData, actors) -> Outcome:
    """The outcomes of a block of actors (a leading axis, a whole number of chunks) on one device."""
    return _chunked(flight, lambda a: _fly_chunk(flight, data, a), actors)


@partial(jax.jit, static_argnums=0)
def fly_perturbed_block(flight: CandidateFlight, data: FlightData, parent, key, std, indices):
    """Candidates `indices` of a generation (`perturb(parent, key, i, std)`), drawn and flown on one
    device; returns their outcomes and the candidates (so that the one accepted is exactly the one
    flown). The block's noise is drawn in one vectorised call before the flights: drawn chunk by
    chunk inside them it cost 4x the CPU time (bench: 1.4 s against 0.37 s per 100 candidates of
    256x3)."""
    actors = jax.vmap(lambda i: perturb(parent, key, i, std))(indices)
    return _chunked(flight, lambda a: _fly_chunk(flight, data, a), actors), actors


def _spread(fn, blocks: list, shared: tuple):
    """fn(block, *shared) for each block on its own device, dispatched asynchronously so that the
    devices (cores) fly at once, gathered on the first device. Every device runs the same
    single-device program, so results do not depend on the number of devices (a shard_map version
    compiled differently and moved outcomes by ~1e-8 relative)."""
    devices = jax.devices()[: len(blocks)]
    outs = [fn(jax.device_put(b, d), *jax.device_put(shared, d)) for b, d in zip(blocks, devices)]
    if len(outs) == 1:
        return outs[0]
    return jax.tree_util.tree_map(lambda *xs: jnp.concatenate([jax.device_put(x, devices[0]) for x in xs]), *outs)


def _split(flight: CandidateFlight, xs, n_padded: int) -> list:
    per = n_padded // flight.devices
    return [jax.tree_util.tree_map(lambda x, d=d: x[d * per:(d + 1) * per], xs) for d in range(flight.devices)]


def fly_candidates(flight: CandidateFlight, data: FlightData, actors) -> Outcome:
    """The outcomes of a population of actors (a leading axis of size S on every leaf), each flown
    deterministically through one engagement, spread over `flight.devices`. Padded to whole chunks
    with copies of the first candidate; the padding's outcomes are dropped."""
    n = jax.tree_util.tree_leaves(actors)[0].shape[0]
    pad = flight.padded(n) - n
    if pad:
        actors = jax.tree_util.tree_map(lambda x: jnp.concatenate([x, jnp.broadcast_to(x[:1], (pad,) + x.shape[1:])]),
                                        actors)
    out = _spread(lambda block, data: fly_block(flight, data, block), _split(flight, actors, flight.padded(n)), (data,))
    return jax.tree_util.tree_map(lambda x: x[:n], out)


def fly_perturbed(flight: CandidateFlight, data: FlightData, parent, key, std, n: int):
    """Candidates 0..n-1 of a generation, flown (see `fly_perturbed_block`), spread over the
    devices. Returns (outcomes, candidates), each with a leading axis n."""
    indices = jnp.arange(flight.padded(n), dtype=jnp.int32)
    std = jnp.asarray(std, jnp.float32)
    out = _spread(lambda idx, *shared: fly_perturbed_block(flight, *shared, idx),
                  _split(flight, indices, flight.padded(n)), (data, parent, key, std))
    return jax.tree_util.tree_map(lambda x: x[:n], out)


# --------------------------------------------------------------------------------------------------
# The search.


class SearchState(NamedTuple):
    """The best-so-far of a search (the archive every strategy keeps) and its progress."""

    best: Any  # the best actor so far (starts as the start's)
    best_outcome: Outcome  # its outcome
    best_attempt: jnp.ndarray  # its global attempt index (0: the start)
    successes: jnp.ndarray  # accepted candidates so far
    generation: jnp.ndarray  # generations done


class GenerationRecord(NamedTuple):
    """What one generation did, per candidate (leading axis S)."""

    outcome: Outcome
    success: jnp.ndarray  # the escape test
    accepted: jnp.ndarray  # the acceptance rule's verdict


def init_search(actor, outcome: Outcome) -> SearchState:
    """The search state at attempt 0: the start and its outcome."""
    zero = jnp.zeros((), jnp.int32)
    outcome = jax.tree_util.tree_map(jnp.asarray, outcome)
    return SearchState(actor, outcome, zero, zero, zero)


@partial(jax.jit, static_argnames="rule")
def archive(state: SearchState, out: Outcome, candidates, rule: str = "sequential"):
    """The best-so-far updated with one generation's candidates (leading axis S) under `rule`, and
    the generation's record."""
    n = out.evasion_distance_m.shape[0]
    ok = out.escaped
    accepted = accept(objective.escape_velocity(state.best_outcome), ok, out.residual_velocity_mps, rule)
    found = jnp.any(accepted)
    last = n - 1 - jnp.argmax(accepted[::-1])

    def pick(tree):
        return jax.tree_util.tree_map(lambda x: x[last], tree)

    best = jax.tree_util.tree_map(lambda new, old: jnp.where(found, new, old), pick(candidates), state.best)
    best_outcome = jax.tree_util.tree_map(lambda new, old: jnp.where(found, new, old), pick(out), state.best_outcome)
    attempt = jnp.where(found, 1 + state.generation * n + last.astype(jnp.int32), state.best_attempt)
    new = SearchState(best, best_outcome, attempt, state.successes + accepted.sum(dtype=jnp.int32),
                      state.generation + 1)
    return new, GenerationRecord(out, ok, accepted)


def generation_stats(state: SearchState, capture_radius_m, std, record: GenerationRecord | None = None) -> dict:
    """A search's scalars after a generation (evade refine logs them per generation, the `es/` tags of
    evade.experiments.metrics): the best-so-far's fitness (R_f of eqs. 10-11, `fitness_r_f`), outcome
    and attempt, the accepted candidates so far (`successes`) and the search's perturbation std
    (`sigma`); with the generation's `record`, also its candidates' best and mean fitness, the share
    that succeeded (escaped) and how many were accepted."""
    best = state.best_outcome
    stats = {"best_fitness": fitness_r_f(best, capture_radius_m),
             "best_residual_velocity_mps": best.residual_velocity_mps,
             "best_evasion_distance_m": best.evasion_distance_m,
             "best_attempt": state.best_attempt, "successes": state.successes, "sigma": jnp.asarray(std)}
    if record is not None:
        fitness = fitness_r_f(record.outcome, capture_radius_m)
        stats |= {"max_fitness": jnp.max(fitness), "mean_fitness": jnp.mean(fitness),
                  "success_rate": jnp.mean(jnp.asarray(record.success, jnp.float32)),
                  "accepted": jnp.sum(jnp.asarray(record.accepted, jnp.int32))}
    return stats


def elitist_generation(flight: CandidateFlight, data: FlightData, state: SearchState, key, std, n: int,
                       rule: str = "sequential"):
    """One generation of the paper's elitist search: n perturbations of the best-so-far, flown in one
    batched call, accepted under `rule`. The generation's noise is keyed by fold_in(key, generation),
    so a resumed search draws what the uninterrupted one would."""
    gen_key = jax.random.fold_in(key, state.generation)
    out, candidates = fly_perturbed(flight, data, state.best, gen_key, std, n)
    return archive(state, out, candidates, rule)


# --------------------------------------------------------------------------------------------------
# evosax strategies under the same guarantee.


def _float64(tree):
    """Floating leaves as float64: evosax's state starts with the solution's float32 mean and turns
    float64 at its first update (x64 is on); a fixed dtype keeps a saved state restorable."""
    def cast(x):
        return jnp.asarray(x, jnp.float64) if jnp.issubdtype(jnp.result_type(x), jnp.floating) else x

    return jax.tree_util.tree_map(cast, tree)


class EvosaxSearch:
    """An evosax strategy over the actor's search space (every leaf but the log-std), centred on the
    start, with initial standard deviation `std` and evosax's other defaults.

    A generation asks n candidates, flies them, tells the strategy their fitness (-R_f of eq. 10:
    evosax minimises) and keeps the best escaping candidate ever evaluated in the search state's
    archive (the `sequential` rule): the reported actor is never worse than the start, whatever the
    strategy's own mean does."""

    def __init__(self, name: str, flight: CandidateFlight, n: int, actor, std: float):
        import optax
        from evosax import algorithms

        if name not in EVOSAX_STRATEGIES:
            raise ValueError(f"strategy {name!r}; allowed: {', '.join(STRATEGIES)}")
        if name in ("open_es", "pgpe") and n % 2:
            raise ValueError(f"{name} samples antithetic pairs: the number of candidates ({n}) must be even")
        cls = getattr(algorithms, EVOSAX_STRATEGIES[name])
        solution = search_space(actor)
        if name == "open_es":
            self.strategy = cls(population_size=n, solution=solution, std_schedule=optax.constant_schedule(std))
            self.params = self.strategy.default_params
        else:
            self.strategy = cls(population_size=n, solution=solution)
            self.params = self.strategy.default_params.replace(std_init=std)
        self.name, self.flight, self.n = name, flight, n
        self._ask = jax.jit(self._ask_fn)
        self._tell = jax.jit(self._tell_fn)

    def init(self, key, actor):
        """The strategy's state, its mean at the actor."""
        return _float64(self.strategy.init(key, search_space(actor), self.params))

    def _ask_fn(self, key, es_state, best):
        population, es_state = self.strategy.ask(key, es_state, self.params)
        # Flown as float32 (the actor's dtype), and told back as flown.
        return jax.vmap(lambda part: with_search_space(best, part))(population), es_state

    def _tell_fn(self, key, state: SearchState, es_state, candidates, out: Outcome, capture_radius_m):
        fitness = fitness_r_f(out, capture_radius_m)
        es_state, _ = self.strategy.tell(key, search_space(candidates), -fitness, es_state, self.params)
        state, record = archive(state, out, candidates, "sequential")
        return state, _float64(es_state), record

    def std(self, es_state):
        """The strategy's perturbation std now: the mean of its per-coordinate stds (SNES, PGPE), its
        step size (Sep-CMA-ES), or the constant std (Open-ES)."""
        return jnp.mean(es_state.std)

    def generation(self, data: FlightData, state: SearchState, es_state, key):
        k_ask, k_tell = jax.random.split(jax.random.fold_in(key, state.generation))
        candidates, es_state = self._ask(k_ask, es_state, state.best)
        out = fly_candidates(self.flight, data, candidates)
        return self._tell(k_tell, state, es_state, candidates, out, data.env_params.engagement.capture_radius_m)


def policy_flops(arch: tuple[int, ...], obs_size: int = 8, action_size: int = 2) -> int:
    """Floating-point operations of one forward pass of the mean network (2 per multiply-add; the
    biases, ReLUs and the clip are left out): 2 x 133,632 for Table 1's [8, 256, 256, 256, 2]."""
    sizes = (obs_size, *arch, action_size)
    return 2 * sum(a * b for a, b in itertools.pairwise(sizes))
