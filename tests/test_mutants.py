"""Tests written for the mutants that survived the mutation run (docs/testing.md, scripts/mutation.sh).

Each test checks a number fixed by physics, the scenario page or a hand computation, never a number
read off the code's own output, and each runs in well under five seconds.
"""

import math

import evade  # noqa: F401  (x64 before any other jax use)

import jax.numpy as jnp
import numpy as np
import pytest

from evade.physics import atmosphere as atm

R0_GEOPOTENTIAL = 6_356_766.0
R_AIR = 287.05287
T11_K = 216.65  # ICAO 1993: 288.15 K - 6.5 K/km x 11 km
P11_PA = 22_632.0  # ICAO 1993's tabulated base pressure of the isothermal layer


def _geometric_at_geopotential(big_h_m):
    """A geometric altitude whose geopotential altitude evaluates to exactly big_h_m (in float64)."""
    h = R0_GEOPOTENTIAL * big_h_m / (R0_GEOPOTENTIAL - big_h_m)
    for _ in range(64):
        got = float(atm.geopotential_altitude_m(jnp.float64(h)))
        if got == big_h_m:
            return h
        h = np.nextafter(h, np.inf if got < big_h_m else -np.inf)
    raise AssertionError("no float64 altitude maps onto the tropopause exactly")


# --- Atmosphere: the tropopause itself belongs to the isothermal layer --------------------------


def test_the_tropopause_has_the_tabulated_base_pressure():
    """At exactly H = 11 km ICAO 1993 gives the isothermal layer's tabulated 22 632 Pa (the tropospheric
    law would give 22 632.04 Pa, 1.8e-6 higher), and rho = p / (R T)."""
    h = _geometric_at_geopotential(11_000.0)
    a = atm.atmosphere(jnp.float64(h))
    assert float(a.pressure_pa) == P11_PA
    assert math.isclose(float(a.temperature_k), T11_K, rel_tol=1e-12)
    rho11 = P11_PA / (R_AIR * T11_K)
    assert math.isclose(float(a.density_kgpm3), rho11, rel_tol=1e-12)
    assert math.isclose(float(atm.density_kgpm3(jnp.float64(h))), rho11, rel_tol=1e-12)


# --- The PFV's first-order lag (evade.engagement.dynamics.lag_pfv_command) ----------------------


def test_the_lag_is_the_exact_first_order_step():
    """d(delta)/dt = (u - delta) / tau with u held over dt: delta(dt) = u + (delta0 - u) exp(-dt / tau)."""
    from types import SimpleNamespace

    from evade.engagement import dynamics as dyn

    dt, tau = 0.01, 0.1
    flown, commanded = np.array([0.1, -0.2]), np.array([0.3, 0.1])
    p = SimpleNamespace(dt_s=jnp.float64(dt), pfv_lag_s=jnp.float64(tau))
    got = np.asarray(dyn.lag_pfv_command(p, jnp.asarray(flown), jnp.asarray(commanded)))
    expected = commanded + (flown - commanded) * math.exp(-dt / tau)
    np.testing.assert_allclose(got, expected, rtol=1e-13, atol=0.0)


def test_no_lag_flies_the_command_itself():
    from types import SimpleNamespace

    from evade.engagement import dynamics as dyn

    flown, commanded = np.array([0.1, -0.2]), np.array([0.3, 0.1])
    p = SimpleNamespace(dt_s=jnp.float64(0.01), pfv_lag_s=jnp.float64(0.0))
    got = np.asarray(dyn.lag_pfv_command(p, jnp.asarray(flown), jnp.asarray(commanded)))
    np.testing.assert_array_equal(got, commanded)


# --- Heun's method (evade.physics.integrate.heun_step) ----------------------------------------------


def test_heun_step_is_the_explicit_trapezoid():
    """dy/dt = A y over a pytree: one Heun step is y + dt/2 (k1 + k2), k1 = A y, k2 = A (y + dt k1), i.e.
    (I + dt A + dt^2 A^2 / 2) y; k1 is returned as the start's derivative."""
    from evade.physics import integrate

    a = np.array([[0.0, 1.0], [-4.0, -0.3]])
    y0 = {"p": np.array([1.0, 0.5]), "q": np.array([-2.0, 3.0])}
    f = lambda y: {k: jnp.asarray(a) @ v for k, v in y.items()}  # noqa: E731
    dt = 0.1
    y1, k1 = integrate.heun_step(f, {k: jnp.asarray(v) for k, v in y0.items()}, dt)
    step = np.eye(2) + dt * a + 0.5 * dt * dt * (a @ a)
    for k, v in y0.items():
        np.testing.assert_allclose(np.asarray(y1[k]), step @ v, rtol=1e-14, atol=1e-15)
        np.testing.assert_allclose(np.asarray(k1[k]), a @ v, rtol=1e-15, atol=0.0)


# --- Small functions no selected test reached ----------------------------------------------------


def test_local_up_is_the_radial_unit_vector():
    from evade.physics import frames

    np.testing.assert_allclose(np.asarray(frames.local_up(jnp.array([3.0e6, 0.0, 4.0e6]))), [0.6, 0.0, 0.8],
                               rtol=1e-15, atol=1e-16)


def test_escape_velocity_is_the_residual_velocity_of_an_escape_only():
    """The ES's quantity: an escape's residual velocity, -inf for a capture or a crash."""
    from types import SimpleNamespace

    from evade.engagement import outcome as objective

    o = SimpleNamespace(escaped=jnp.array([True, False, True]), residual_velocity_mps=jnp.array([610.0, 700.0, 0.5]))
    got = np.asarray(objective.escape_velocity(o))
    assert got[0] == 610.0 and got[2] == 0.5 and got[1] == -np.inf


def test_an_outcome_without_a_crash_field_ranks_as_not_crashed():
    """rank reads `evade simulate --json` dicts; one without "crashed" (no floor) did not crash, so a
    capture without the field beats a crash and ties with the same capture marked crashed=False."""
    from evade.engagement import outcome as objective

    capture = {"escaped": False, "evasion_distance_m": 10.0, "residual_velocity_mps": 500.0}
    crash = dict(capture, crashed=True, evasion_distance_m=300.0)
    assert objective.rank(capture) == objective.rank(dict(capture, crashed=False)) == (False, True, 10.0)
    assert objective.rank(capture) > objective.rank(crash)


# --- The environment's observation and R_pe (evade.environment.env) -------------------------------


def _rotation():
    """A proper rotation (columns x_L, y_L, z_L): 30 deg about z, then 50 deg about the new x."""
    a, b = math.radians(30.0), math.radians(50.0)
    rz = np.array([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0.0, 0.0, 1.0]])
    rx = np.array([[1.0, 0.0, 0.0], [0.0, math.cos(b), -math.sin(b)], [0.0, math.sin(b), math.cos(b)]])
    return rz @ rx


def _env_params(axes):
    from types import SimpleNamespace

    scale = SimpleNamespace(position_m=jnp.float64(2000.0), velocity_mps=jnp.float64(200.0),
                            alpha_rad=jnp.float64(math.radians(16.0)), heel_rad=jnp.float64(math.radians(90.0)))
    return SimpleNamespace(engagement=SimpleNamespace(launch_axes=jnp.asarray(axes)), obs_scale=scale)


def _state(r_e, v_e, r_p, v_p, efv_cmd=(0.1, -0.2)):
    from types import SimpleNamespace

    return SimpleNamespace(r_e=jnp.asarray(r_e), v_e=jnp.asarray(v_e), r_p=jnp.asarray(r_p), v_p=jnp.asarray(v_p),
                           efv_cmd=jnp.asarray(efv_cmd))


def test_the_observation_is_the_scaled_relative_state_in_launch_axes():
    """obs = [C^T (r_E - r_P) / 2000 m, C^T (v_E - v_P) / 200 m/s, alpha / 16 deg, heel / 90 deg], float32."""
    from evade.environment import env

    c = _rotation()
    r_e, r_p = np.array([6.4e6, 1200.0, -300.0]), np.array([6.4e6 - 900.0, 400.0, 250.0])
    v_e, v_p = np.array([-1500.0, 30.0, 80.0]), np.array([900.0, -60.0, 45.0])
    cmd = (math.radians(7.3443), math.radians(-0.3755))
    obs = np.asarray(env.observation(_env_params(c), _state(r_e, v_e, r_p, v_p, cmd)))
    expected = np.concatenate([c.T @ (r_e - r_p) / 2000.0, c.T @ (v_e - v_p) / 200.0, [7.3443 / 16.0, -0.3755 / 90.0]])
    assert obs.dtype == np.float32 and obs.shape == (8,)
    np.testing.assert_allclose(obs, expected, rtol=1e-6, atol=1e-7)


def test_r_pe_is_the_time_derivative_of_the_los_angle():
    """R_pe (eq. 13) = d/dt sqrt(eps^2 + eta^2), eps = atan2(Dy, sqrt(Dx^2 + Dz^2)), eta = atan2(-Dz, Dx),
    against a central difference along the straight relative motion Delta + w t (launch axes)."""
    from evade.environment import env

    c = _rotation()
    delta_l, w_l = np.array([1000.0, 300.0, -200.0]), np.array([-800.0, 50.0, 120.0])

    def theta(t):
        d = delta_l + w_l * t
        eps = math.atan2(d[1], math.hypot(d[0], d[2]))
        eta = math.atan2(-d[2], d[0])
        return math.hypot(eps, eta)

    h = 1e-4
    expected = (theta(h) - theta(-h)) / (2.0 * h)
    r_p, v_p = np.array([6.4e6, 0.0, 0.0]), np.array([700.0, 20.0, -10.0])
    state = _state(r_p + c @ delta_l, v_p + c @ w_l, r_p, v_p)
    got = float(env.los_angle_rate_radps(_env_params(c), state))
    assert abs(expected) > 0.1
    assert got == pytest.approx(expected, rel=1e-6)
    # On the launch axes' x axis both angles vanish and so does the rate (no division by zero).
    on_axis = _state(r_p + np.array([1000.0, 0.0, 0.0]), v_p + np.array([-800.0, 0.0, 0.0]), r_p, v_p)
    assert float(env.los_angle_rate_radps(_env_params(np.eye(3)), on_axis)) == 0.0


# --- The ES acceptance rule (evade.learners.es.accept) -------------------------------------------


def test_acceptance_defaults_to_the_sequential_rule_and_names_the_rules():
    from evade.learners import es

    ok = jnp.array([True, True, False, True])
    v = jnp.array([11.0, 10.5, 40.0, 12.0])
    # sequential (the paper's Table 7 numbering): 11 beats the parent's 10, 10.5 does not beat 11, 12 does.
    np.testing.assert_array_equal(es.accept(10.0, ok, v), [True, False, False, True])
    with pytest.raises(ValueError, match="allowed: sequential, generation"):
        es.accept(10.0, ok, v, "best")


def test_a_tie_with_the_parent_is_not_accepted_by_either_rule():
    """A candidate must beat the best so far: equal residual velocity is no improvement."""
    from evade.learners import es

    ok = jnp.array([True, True])
    v = jnp.array([9.0, 10.0])
    assert not es.accept(10.0, ok, v, "generation").any()
    assert not es.accept(10.0, ok, v, "sequential").any()


# --- GAE (evade.learners.ppo.PPO.advantages) -----------------------------------------------------


def test_gae_keeps_the_rollouts_float32():
    """The rollout's buffers are float32 (the learners' dtype): GAE over them is float32, with the same
    hand-computed values as tests/test_learners.py (gamma 0.9, lambda 0.8, an episode ending at step 1)."""
    from evade.environment.env import EscapeEnv
    from evade.learners.ppo import PPO, PPOConfig, Transition

    cfg = PPOConfig(arch=(4,), total_steps=64, num_envs=1, rollout_steps=3, minibatches=1, gamma=0.9, gae_lambda=0.8)
    ppo = PPO(cfg, EscapeEnv())
    z = jnp.zeros((3, 1), jnp.float32)
    traj = Transition(obs=jnp.zeros((3, 1, 8), jnp.float32), action=jnp.zeros((3, 1, 2), jnp.float32), log_prob=z,
                      value=jnp.array([[1.0], [2.0], [3.0]], jnp.float32),
                      reward=jnp.array([[1.0], [0.0], [2.0]], jnp.float32),
                      done=jnp.array([[False], [True], [False]]), evasion_distance_m=z, residual_velocity_mps=z,
                      escaped=z.astype(bool))
    adv, targets = ppo.advantages(traj, jnp.array([4.0], jnp.float32))
    assert adv.dtype == jnp.float32 and targets.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(adv)[:, 0], [0.36, -2.0, 2.6], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(targets)[:, 0], [1.36, 0.0, 5.6], rtol=1e-6)


# --- The Gaussian policy's log-probability and entropy, PPO's clip fraction ----------------------


def test_gaussian_log_prob_and_entropy_sum_over_the_action_axis_only():
    """log N(a; m, s) = sum_k [-(a_k - m_k)^2 / (2 s_k^2) - log s_k - log(2 pi) / 2] and
    H = sum_k [log s_k + log(2 pi e) / 2], summed over the last (action) axis of a (T, N, 2) batch."""
    from evade.learners.networks import gaussian_entropy, gaussian_log_prob

    rng = np.random.default_rng(1)
    mean, action = rng.normal(size=(3, 4, 2)), rng.normal(size=(3, 4, 2))
    log_std = rng.normal(scale=0.3, size=(3, 4, 2))
    s = np.exp(log_std)
    expected = np.sum(-((action - mean) ** 2) / (2.0 * s * s) - log_std - 0.5 * math.log(2.0 * math.pi), axis=-1)
    got = np.asarray(gaussian_log_prob(jnp.asarray(mean), jnp.asarray(log_std), jnp.asarray(action)))
    assert got.shape == (3, 4)
    np.testing.assert_allclose(got, expected, rtol=1e-12)
    h = np.asarray(gaussian_entropy(jnp.asarray(log_std)))
    assert h.shape == (3, 4)
    np.testing.assert_allclose(h, np.sum(log_std + 0.5 * math.log(2.0 * math.pi * math.e), axis=-1), rtol=1e-12)


def test_clip_fraction_counts_only_ratios_strictly_outside_the_clip_range():
    """CleanRL's clipfrac: |r - 1| > eps; r = 1 +- eps (exact in binary here) lies on the range, not outside."""
    from evade.learners.ppo import clip_fraction

    got = clip_fraction(jnp.array([1.25, 0.75, 1.5, 1.0], jnp.float32), 0.25)
    assert got.dtype == jnp.float32  # the learners' dtype (a float32 diagnostic)
    assert float(got) == 0.25


# --- PPO's loss (evade.learners.ppo.PPO.loss) -----------------------------------------------------


def _constant_policy(mean_bias, value_bias, log_std):
    """Actor and critic of arch (4,) with zero weights: every observation gets the mean `mean_bias`,
    the value `value_bias`; the actor's own log-std parameter is `log_std`."""
    dense = lambda n_in, n_out, bias: {"kernel": jnp.zeros((n_in, n_out), jnp.float32),  # noqa: E731
                                       "bias": jnp.asarray(bias, jnp.float32)}
    actor = {"MLP_0": {"Dense_0": dense(8, 4, np.zeros(4)), "Dense_1": dense(4, 2, mean_bias)},
             "log_std": jnp.asarray(log_std, jnp.float32)}
    critic = {"MLP_0": {"Dense_0": dense(8, 4, np.zeros(4)), "Dense_1": dense(4, 1, [value_bias])}}
    return {"actor": {"params": actor}, "critic": {"params": critic}}


def _ppo_batch(shape, mean, log_std, ratio, adv, targets):
    from evade.learners.ppo import Transition

    s = np.exp(log_std)
    logp = np.sum(-0.5 * np.log(2.0 * np.pi) - np.log(s)) * np.ones(shape)  # actions at the mean: z = 0
    z = jnp.zeros(shape, jnp.float32)
    batch = Transition(obs=jnp.zeros(shape + (8,), jnp.float32),
                       action=jnp.broadcast_to(jnp.asarray(mean, jnp.float32), shape + (2,)),
                       log_prob=jnp.asarray(logp - np.log(ratio), jnp.float32), value=z, reward=z,
                       done=z.astype(bool), evasion_distance_m=z, residual_velocity_mps=z, escaped=z.astype(bool))
    return batch, jnp.asarray(adv, jnp.float32), jnp.asarray(targets, jnp.float32)


def test_ppo_loss_is_a_per_sample_mean_with_the_annealed_log_std():
    """On a (T, N) = (2, 4) batch: the bounds term mean(sum_k relu(|m_k| - 1)^2) and the mean term
    mean(sum_k m_k^2) are means over the samples of sums over the action's two components; with
    `update` given and final_log_std set, the entropy is the annealed log-std's (here fully annealed:
    H = 2 (log_std + log(2 pi e) / 2), log_std = -1), not the actor's parameter (0)."""
    from evade.environment.env import EscapeEnv
    from evade.learners.ppo import PPO, ObsNorm, PPOConfig

    cfg = PPOConfig(arch=(4,), total_steps=64, num_envs=1, rollout_steps=8, minibatches=1, ent_coef=0.01,
                    bound_coef=0.3, mean_coef=0.05, final_log_std=-1.0)
    ppo = PPO(cfg, EscapeEnv())
    mean = np.array([1.5, -2.0])
    params = _constant_policy(mean, 0.5, [0.0, 0.0])
    norm = ObsNorm(jnp.zeros(8, jnp.float32), jnp.ones(8, jnp.float32), jnp.asarray(100.0, jnp.float32))
    targets = 0.5 + np.array([[1.0, -1.0, 2.0, 0.0], [0.5, -0.5, 3.0, -2.0]])
    adv = np.array([[1.0, 2.0, 3.0, 4.0], [5.0, 6.0, 7.0, 8.0]])
    batch, a, tg = _ppo_batch((2, 4), mean, np.array([-1.0, -1.0]), 1.0, adv, targets)
    total, (pl, vl, ent, kl, cf) = ppo.loss(params, norm, batch, a, tg, jnp.asarray(1000, jnp.int32))
    entropy = 2.0 * (-1.0 + 0.5 * math.log(2.0 * math.pi * math.e))
    value_loss = 0.5 * np.mean((0.5 - targets) ** 2)
    bound = 0.5**2 + 1.0**2  # relu(|1.5| - 1)^2 + relu(|-2| - 1)^2 per sample
    mean_sq = 1.5**2 + 2.0**2
    assert float(ent) == pytest.approx(entropy, rel=1e-6)
    assert float(vl) == pytest.approx(value_loss, rel=1e-6)
    assert float(pl) == pytest.approx(0.0, abs=1e-6)  # ratio 1: -mean of normalised advantages
    expected = 0.5 * value_loss - 0.01 * entropy + 0.3 * bound + 0.05 * mean_sq
    assert float(total) == pytest.approx(expected, rel=1e-6)


def test_ppo_normalises_advantages_by_std_plus_epsilon():
    """CleanRL: A' = (A - mean A) / (std A + 1e-8). Advantages [0, 2e-8] (std 1e-8) normalise to
    -+0.5; with ratios 1.5 the clipped surrogate is min(1.5 A', 1.2 A'), so the policy loss is
    -(1.2 x 0.5 - 1.5 x 0.5) / 2 = 0.075."""
    from evade.environment.env import EscapeEnv
    from evade.learners.ppo import PPO, ObsNorm, PPOConfig

    ppo = PPO(PPOConfig(arch=(4,), total_steps=64, num_envs=1, rollout_steps=8, minibatches=1), EscapeEnv())
    params = _constant_policy(np.array([0.2, -0.1]), 0.0, [0.0, 0.0])
    norm = ObsNorm(jnp.zeros(8, jnp.float32), jnp.ones(8, jnp.float32), jnp.asarray(100.0, jnp.float32))
    batch, a, tg = _ppo_batch((2,), np.array([0.2, -0.1]), np.zeros(2), 1.5, [0.0, 2e-8], [0.0, 0.0])
    _, (pl, *_rest) = ppo.loss(params, norm, batch, a, tg)
    assert float(pl) == pytest.approx(0.075, abs=1e-5)


# --- The terminal reward with non-default gains (evade.environment.env.terminal_reward) -----------


def test_terminal_reward_uses_the_rewards_ramp_and_speed_gain():
    """R_c = 30 m, d = 31 m, v = 600 m/s, K_v = 7: eq. 10 pays K_v v + R_c = 4230; the margin mode
    (margin 2 m, ramp 4 m: the speed's share rises from d = 28 m to 32 m, 0.75 at 31 m) pays
    K_v v 0.75 + R_c = 3180."""
    from types import SimpleNamespace

    from evade.environment import env

    o = SimpleNamespace(evasion_distance_m=jnp.float64(31.0), residual_velocity_mps=jnp.float64(600.0),
                        crashed=jnp.asarray(False), escaped=jnp.asarray(True))
    paper = env.reward_params(speed_gain=7.0, margin_m=2.0, ramp_m=4.0)
    margin = env.reward_params(final_mode="margin", speed_gain=7.0, margin_m=2.0, ramp_m=4.0)
    assert float(env.terminal_reward(paper, o, 30.0)) == pytest.approx(4230.0, rel=1e-12)
    assert float(env.terminal_reward(margin, o, 30.0)) == pytest.approx(3180.0, rel=1e-12)


def test_terminal_reward_pays_the_multiplier_only_in_the_lagrange_mode():
    """R_c = 30 m, K_v = 7, mu = 0.25, v = 600 m/s. An escape at 31 m: eq. 10 pays 7 x 600 + 30 =
    4230, the lagrange mode 4230 + 0.25 x 7 x 600 = 5280. A capture at 20 m: eq. 10 pays 20 / 30 x 30
    = 20, the lagrange mode 20 + 1050 = 1070. The other modes ignore mu (the margin mode's 3180 as
    above). A crash is paid min(mu, 0) K_v v: nothing at mu = 0.25, -0.5 x 7 x 600 = -2100 at
    mu = -0.5."""
    from types import SimpleNamespace

    from evade.environment import env

    def outcome(d, escaped, crashed=False):
        return SimpleNamespace(evasion_distance_m=jnp.float64(d), residual_velocity_mps=jnp.float64(600.0),
                               crashed=jnp.asarray(crashed), escaped=jnp.asarray(escaped))

    gains = dict(speed_gain=7.0, margin_m=2.0, ramp_m=4.0, multiplier=0.25)
    paid = {mode: env.reward_params(final_mode=mode, **gains) for mode in ("paper", "margin", "lagrange")}
    for mode, escape, capture in (("paper", 4230.0, 20.0), ("margin", 3180.0, 20.0), ("lagrange", 5280.0, 1070.0)):
        assert float(env.terminal_reward(paid[mode], outcome(31.0, True), 30.0)) == pytest.approx(escape, rel=1e-12)
        assert float(env.terminal_reward(paid[mode], outcome(20.0, False), 30.0)) == pytest.approx(capture, rel=1e-12)
    crash = outcome(0.0, False, crashed=True)
    assert float(env.terminal_reward(paid["lagrange"], crash, 30.0)) == 0.0
    charged = env.reward_params(final_mode="lagrange", **{**gains, "multiplier": -0.5})
    assert float(env.terminal_reward(charged, crash, 30.0)) == pytest.approx(-2100.0, rel=1e-12)


# --- The closest approach stays inside the step (evade.engagement.simulate.outcome) -----------------


def test_the_closest_approach_is_refined_within_one_step_only():
    """tau = clip(-Delta.w / |w|^2, -dt, dt): with Delta = 100 m along x and |w| = 1000 m/s the straight
    line's closest approach is 0.1 s away, ten steps of 0.01 s, so the refinement stops at one step:
    d_cpa = 100 - 1000 x 0.01 = 90 m, and the residual velocity is |v_E + tau a_E| at that tau."""
    from types import SimpleNamespace

    from evade.engagement import simulate as sim

    params = SimpleNamespace(dt_s=jnp.float64(0.01), capture_radius_m=jnp.float64(30.0))
    r_p, v_e, a_e = np.array([6.4e6, 0.0, 0.0]), np.array([0.0, 600.0, 0.0]), np.array([0.0, 0.0, 50.0])
    for sign in (1.0, -1.0):  # closing (tau = +0.1 s) and opening (tau = -0.1 s)
        last = SimpleNamespace(r_e=jnp.asarray(r_p + [100.0, 0.0, 0.0]), r_p=jnp.asarray(r_p),
                               v_e=jnp.asarray(v_e), v_p=jnp.asarray(v_e + [sign * 1000.0, 0.0, 0.0]),
                               step=jnp.asarray(500))
        o = sim.outcome(params, last, jnp.asarray(a_e), jnp.asarray(501), jnp.asarray(False), jnp.asarray(False))
        tau = 0.01 * sign
        assert float(o.evasion_distance_m) == pytest.approx(100.0, rel=1e-12)
        assert float(o.cpa_distance_m) == pytest.approx(90.0, rel=1e-9)
        assert float(o.cpa_residual_velocity_mps) == pytest.approx(math.hypot(600.0, 50.0 * tau), rel=1e-12)
        assert float(o.time_s) == pytest.approx(5.0, rel=1e-12) and bool(o.escaped)


# --- The end of an engagement (evade.engagement.simulate.termination; the scenario page) ----------


def _termination(d_prev, d_next, step, altitude_next=1000.0, max_steps=6000):
    """termination() of a step whose EFV is `altitude_next` above a 6.4e6 m Earth, the pair d_prev
    then d_next apart (along x), the new state at `step`."""
    from types import SimpleNamespace

    from evade.engagement import simulate as sim

    radius = 6.4e6
    params = SimpleNamespace(floor_enabled=jnp.asarray(True), earth_radius_m=jnp.float64(radius),
                             max_steps=jnp.asarray(max_steps))
    r_e = np.array([0.0, 0.0, radius + altitude_next])

    def state(d, n):
        return SimpleNamespace(r_e=jnp.asarray(r_e), r_p=jnp.asarray(r_e - [d, 0.0, 0.0]), step=jnp.asarray(n))

    t = sim.termination(params, state(d_prev, step - 1), state(d_next, step))
    return bool(t.closest), bool(t.crashed), bool(t.truncated)


def test_the_engagement_ends_at_the_first_step_the_distance_does_not_decrease():
    """The scenario page: the end is the first step n with d(t_n) >= d(t_{n-1}) and d(t_{n-1}) > 0, so
    an equal distance ends it; h(t_n) < 0 is a crash, which wins over the distance test."""
    assert _termination(50.0, 50.0, 300) == (True, False, False)  # equal: >=, not >
    assert _termination(50.0, 50.5, 300) == (True, False, False)
    assert _termination(50.0, 49.5, 300) == (False, False, False)
    assert _termination(0.0, 0.0, 300) == (False, False, False)  # d(t_{n-1}) = 0 is no closest approach
    assert _termination(50.0, 50.5, 300, altitude_next=-1.0) == (False, True, False)
    assert _termination(50.0, 49.5, 300, altitude_next=0.0) == (False, False, False)  # h = 0 is not below


def test_an_engagement_open_at_60_s_is_truncated_unless_it_ended_there():
    """Truncated at step 6000 (60 s at 0.01 s), not a step later; an end or a crash at that very step
    is that end, not a truncation."""
    assert _termination(50.0, 49.5, 6000) == (False, False, True)
    assert _termination(50.0, 49.5, 5999) == (False, False, False)
    assert _termination(50.0, 50.5, 6000) == (True, False, False)
    assert _termination(50.0, 49.5, 6000, altitude_next=-1.0) == (False, True, False)


# --- The EFV's rate and range limits (evade.engagement.dynamics.limit_efv_command) ------------------


def test_the_efv_command_is_rate_limited_then_range_limited_on_both_sides():
    """Fig. 3, stage 1: the change is clipped to +-rate, then the command to +-(alpha max, heel max):
    alpha -15.5 deg asked down by 2 deg at a 1 deg rate reaches -16 deg (its limit), not -16.5; heel
    89.5 deg asked up by 2 deg stops at 90; a change within the rate is flown as asked."""
    from types import SimpleNamespace

    from evade.engagement import dynamics as dyn

    rad = np.radians
    p = SimpleNamespace(efv_rate_limit_rad=jnp.float64(rad(1.0)), efv_alpha_limit_rad=jnp.float64(rad(16.0)),
                        efv_heel_limit_rad=jnp.float64(rad(90.0)))
    got = dyn.limit_efv_command(p, jnp.asarray(rad([-15.5, 89.5])), jnp.asarray(rad([-2.0, 2.0])))
    np.testing.assert_allclose(np.degrees(np.asarray(got)), [-16.0, 90.0], rtol=1e-14)
    got = dyn.limit_efv_command(p, jnp.asarray(rad([15.5, -89.5])), jnp.asarray(rad([2.0, -2.0])))
    np.testing.assert_allclose(np.degrees(np.asarray(got)), [16.0, -90.0], rtol=1e-14)
    got = dyn.limit_efv_command(p, jnp.asarray(rad([-3.0, 10.0])), jnp.asarray(rad([-2.0, 0.5])))
    np.testing.assert_allclose(np.degrees(np.asarray(got)), [-4.0, 10.5], rtol=1e-14)


# --- The refusal of a non-physical calibration (evade.engagement.scenario._check_physical) ---------


@pytest.fixture(scope="module")
def calibrated_unknowns():
    """The default config, its uncalibrated params and targets, and its solved unknowns
    x = (theta_launch, S_E, T_P, S_P, eps0, heading offset), rebuilt from the calibration's report."""
    from evade.engagement import scenario as sc
    from evade.engagement.config import ScenarioConfig

    cfg = ScenarioConfig()
    cal = sc.calibrate(cfg)[2]
    x = jnp.array([math.radians(cal.theta_launch_deg), cal.efv_area_m2, cal.pfv_thrust_n, cal.pfv_area_m2,
                   math.radians(cal.eps0_deg), math.radians(cal.heading_offset_deg)])
    return cfg, x, sc._uncalibrated_params(cfg), sc._targets(cfg)


_NO_PHYSICAL_SOLUTION = "the calibration has no physical solution for this config: "


def _refusal(cfg, x, base, targets):
    """_check_physical's CalibrationError message for x, or None when it accepts x."""
    from evade.engagement import scenario as sc

    try:
        sc._check_physical(cfg, x, base, targets)
    except sc.CalibrationError as e:
        return str(e)
    return None


def _s_e_problem(cfg, s_e):
    return (f"EFV reference area S_E = {s_e:.4g} m^2 (the lift coefficient at initial.efv_alpha_deg = "
            f"{cfg.initial.efv_alpha_deg} deg must be positive)")


def test_a_positive_efv_area_is_required_and_named(calibrated_unknowns):
    """The rule S_E > 0 (x[1]): S_E = 0 and S_E = -0.25 m^2 are refused, the message naming S_E with
    its own value (.4g) and nothing else; S_E = 0.5 m^2 (positive, below 1) and the calibrated S_E are
    accepted. Kills _check_physical mutants 3 (tests T_P, x[2], instead), 5 (S_E > 1), 8 (prints T_P's
    value as S_E's)."""
    cfg, x, base, targets = calibrated_unknowns
    assert _refusal(cfg, x, base, targets) is None
    for s_e in (0.0, -0.25):
        assert _refusal(cfg, x.at[1].set(s_e), base, targets) == _NO_PHYSICAL_SOLUTION + _s_e_problem(cfg, s_e)
    assert _refusal(cfg, x.at[1].set(0.5), base, targets) is None


def test_a_positive_pfv_area_is_required_and_named(calibrated_unknowns):
    """The rule S_P > 0 (x[3]): S_P = 0 and S_P = -0.125 m^2 are refused with a CalibrationError that
    names S_P and its value (.4g); S_P = 0.5 m^2 passes, and so does a negative eps0 (x[4], the next
    unknown) that leaves the EFV airborne, with a physical S_P. Kills _check_physical mutants 10
    (tests eps0, x[4], instead), 13 (appends None: a TypeError, not the message) and 14 (float(None):
    a TypeError)."""
    cfg, x, base, targets = calibrated_unknowns
    for s_p in (0.0, -0.125):
        assert _refusal(cfg, x.at[3].set(s_p), base, targets) == (
            _NO_PHYSICAL_SOLUTION + f"PFV reference area S_P = {s_p:.4g} m^2")
    assert _refusal(cfg, x.at[3].set(0.5), base, targets) is None
    # eps0 < 0 with the EFV still airborne: sin eps0 = -h_P / (2 d) puts it about h_P / 2 = 130 m up
    eps0 = -math.asin(targets.pfv_altitude_m / (2.0 * targets.distance_m))
    assert _refusal(cfg, x.at[4].set(eps0), base, targets) is None


def test_pfv_thrust_may_be_zero_but_not_negative(calibrated_unknowns):
    """The rule T_P >= 0 (x[2]): T_P = -100 N is refused, the message naming T_P and its value; T_P = 0
    and T_P = 0.5 N (no thrust, or less than 1 N) are accepted, as is a physical T_P with S_P = 0.5 m^2
    (below 1). Kills _check_physical mutants 17 (tests S_P, x[3], instead) and 19 (T_P >= 1)."""
    cfg, x, base, targets = calibrated_unknowns
    t_p = -100.0
    assert _refusal(cfg, x.at[2].set(t_p), base, targets) == _NO_PHYSICAL_SOLUTION + (
        f"PFV thrust T_P = {t_p:.4g} N (initial.pfv_accel_mps2 is more than thrust can give)")
    for ok in (0.0, 0.5):
        assert _refusal(cfg, x.at[2].set(ok), base, targets) is None


def test_the_efv_must_start_above_the_ground_not_on_it(calibrated_unknowns):
    """The rule h_E > 0: the EFV starts at r_P + d (cos eps0 x_L + sin eps0 y_L), with r_P = (Re + h_P)
    y_L; eps0 = -90 deg puts it d straight below the PFV, at h_E = h_P - d. With d = h_P (260 m) it is
    on the ground, h_E = 0, refused as "0 m"; with the config's d = 2000 m, h_E = 260 - 2000 = -1740 m.
    Kills _check_physical mutant 42 (h_E >= 0 accepts the EFV on the ground)."""
    cfg, x, base, targets = calibrated_unknowns
    down = x.at[4].set(-math.pi / 2)
    on_ground = targets._replace(distance_m=targets.pfv_altitude_m)
    assert _refusal(cfg, down, base, on_ground) == (
        _NO_PHYSICAL_SOLUTION + f"EFV initial altitude {0.0:.4g} m (below the ground)")
    h_e = targets.pfv_altitude_m - targets.distance_m
    assert _refusal(cfg, down, base, targets) == (
        _NO_PHYSICAL_SOLUTION + f"EFV initial altitude {h_e:.4g} m (below the ground)")


def test_every_problem_is_named_in_order(calibrated_unknowns):
    """All four problems at once: the message lists S_E, S_P, T_P, then the altitude, joined by "; "."""
    cfg, x, base, targets = calibrated_unknowns
    bad = x.at[1].set(-1.0).at[3].set(-2.0).at[2].set(-3.0).at[4].set(-math.pi / 2)
    h_e = targets.pfv_altitude_m - targets.distance_m
    assert _refusal(cfg, bad, base, targets) == _NO_PHYSICAL_SOLUTION + "; ".join([
        _s_e_problem(cfg, -1.0), f"PFV reference area S_P = {-2.0:.4g} m^2",
        f"PFV thrust T_P = {-3.0:.4g} N (initial.pfv_accel_mps2 is more than thrust can give)",
        f"EFV initial altitude {h_e:.4g} m (below the ground)"])
