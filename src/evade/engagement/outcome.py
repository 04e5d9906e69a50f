"""The objective, once: the escape verdict, the paper's ranking of outcomes and the final reward R_f.

Everything that judges an engagement uses these: the simulator's `Outcome.escaped`, the training
reward (evade.environment.env), the ES fitness and acceptance (evade.learners.es), the optimiser's
constraint (evade.engagement.optimize), every table and every "best" selection. The one number they
rest on, the capture radius R_c, is the scenario's `simulation.capture_radius_m` (scenario page,
"The end of an engagement": 30 m); nothing here or elsewhere restates it.

The verdict (scenario page): an engagement is escaped when its evasion distance (the distance at
t_{n-1}, sampled at the 0.01 s steps) exceeds R_c and the EFV did not crash. A truncated engagement
(still open at the time limit) is judged on its last step, as the scenario page reports it: the same
rule for the simulator, the reward, the ES and the optimiser.

The ranking (paper problem 8, "maximise the residual velocity subject to the evasion distance
constraint"): an escape beats any capture, a capture beats a crash; among escapes the higher residual
velocity wins, among the others the larger evasion distance.
"""

from __future__ import annotations

from typing import Iterable, Mapping

import jax.numpy as jnp

SPEED_GAIN = 10.0
"""K_v of eq. 10 for an escape (0 otherwise)."""


def escaped(evasion_distance_m, crashed, capture_radius_m):
    """The verdict: evasion distance above R_c and no crash (arrays or scalars)."""
    return (evasion_distance_m > capture_radius_m) & ~crashed


def final_reward(o, capture_radius_m, speed_gain=SPEED_GAIN):
    """R_f = K_v v_E(t_{n-1}) + K_d R_c (eq. 10) with K_v = `speed_gain` for an escape, else 0, and
    K_d = clip(d / R_c, 0, 1) (eq. 11); 0 for a crash (scenario page, "The floor"). The paper writes
    R_c = 30.0. `o` is an `Outcome` (or anything with its fields)."""
    k_v = jnp.where(o.escaped, speed_gain, 0.0)
    # d * (1 / R_c), not d / R_c: XLA turns a division by a constant into this product, so the reward
    # has the same bits whether R_c is a compiled constant or data.
    k_d = jnp.clip(o.evasion_distance_m * (1.0 / capture_radius_m), 0.0, 1.0)
    return jnp.where(o.crashed, 0.0, k_v * o.residual_velocity_mps + k_d * capture_radius_m)


def margin_reward(o, capture_radius_m, margin_m, ramp_m, speed_gain=SPEED_GAIN):
    """R_f with its cliff made a ramp (our option, not the paper's; docs/training.md, "The final
    policy", measures it):

        K_v v_E(t_{n-1}) clip((d - (R_c + margin - ramp)) / ramp, 0, 1) + K_d R_c,

    K_d = clip(d / R_c, 0, 1) as in eq. 11, and 0 for a crash. Eq. 10 pays the speed in full from
    d > R_c on and not at all below: a jump of K_v v (~600) at R_c. Here the speed's share rises
    linearly over the `ramp` metres below R_c + margin, so the reward is continuous in d and a metre
    short of R_c + margin costs about K_v v / ramp (~70 for a 10 m ramp). Where the speed-distance
    frontier is less steep than 1 / ramp (m/s per m, times the speed's share) the maximum lies on
    d = R_c + margin (an exact penalty), and the optimum of a policy trained with noise slides onto
    that of the deterministic policy as the noise falls, where against the cliff it keeps a margin
    of many metres (measured, docs/training.md). Below the ramp the reward is eq. 10's: the captured
    plateau keeps its signal (K_d R_c = d), which a penalty per metre there drowns in the noise of
    the pass."""
    start = capture_radius_m + margin_m - ramp_m
    share = jnp.clip((o.evasion_distance_m - start) * (1.0 / ramp_m), 0.0, 1.0)
    k_d = jnp.clip(o.evasion_distance_m * (1.0 / capture_radius_m), 0.0, 1.0)
    return jnp.where(o.crashed, 0.0, speed_gain * o.residual_velocity_mps * share + k_d * capture_radius_m)


def lagrangian_reward(o, capture_radius_m, multiplier, speed_gain=SPEED_GAIN):
    """R_f of eq. 10 plus a bonus on the speed, mu K_v v_E(t_{n-1}), for every flight that does not
    crash; a crash is paid min(mu, 0) K_v v_E, as a capture at distance 0 with no bonus (our option,
    not the paper's; docs/training.md, "A multiplier on the speed"). mu is a multiplier the learner
    moves with the deterministic policy's margin (evade.learners.ppo): it rises while the judged policy
    keeps more distance than R_c + margin and falls while it is captured, below 0 if allowed, where
    the speed is charged instead of paid, so pulling harder pays. At mu = 0 this is R_f itself.

    Why: a policy trained with exploration noise keeps a margin against its own noise, since near the
    cliff of eq. 10 a noisy flight loses K_v v with the probability of a capture; its mean, the
    policy that is judged, then flies the full pull-up at 65 m and 46 m/s (docs/training.md, "The
    final policy"). The bonus pays the speed the margin costs, by as much as the judged policy's
    margin asks for. For mu in [-1, v_pull / (v_capture - v_pull)], about [-1, 46 / (120 - 46) =
    0.62] here, every escape pays more than any capture, and a crash never more than a capture as
    fast."""
    paid = final_reward(o, capture_radius_m, speed_gain) + multiplier * speed_gain * o.residual_velocity_mps
    return jnp.where(o.crashed, jnp.minimum(multiplier, 0.0) * speed_gain * o.residual_velocity_mps, paid)


def escape_velocity(o):
    """The residual velocity of an escape, -inf otherwise: the quantity the ES maximises and compares
    (an escape beats any non-escape, escapes by residual velocity)."""
    return jnp.where(o.escaped, o.residual_velocity_mps, -jnp.inf)


def rank(o: Mapping) -> tuple:
    """The ranking as a sort key over an outcome dict (`evade simulate --json` keys): larger is better."""
    is_escape = bool(o["escaped"])
    return (is_escape, not bool(o.get("crashed", False)),
            float(o["residual_velocity_mps"]) if is_escape else float(o["evasion_distance_m"]))


def best(outcomes: Iterable[Mapping], key=None):
    """The best of `outcomes` by `rank` (the first of equals), None if there are none; `key` maps an
    item to its outcome dict when the items are not outcomes themselves."""
    key = key or (lambda item: item)
    return max(outcomes, key=lambda item: rank(key(item)), default=None)
