"""PPO: eq. 14, GAE, checkpoints (safe format, clear errors, never overwriting), bitwise resume, and
the train / evaluate commands."""

import dataclasses
import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import evade  # noqa: F401
from evade.cli import main
from evade.engagement.scenario import build_scenario
from evade.environment.env import EscapeEnv
from evade.experiments.training import RunError, train_ppo
from evade.learners import checkpoint as ckpt
from evade.learners.networks import parse_arch
from evade.learners.ppo import PPO, PPOConfig, LearningRateSchedule, Transition, learning_rate

TINY = PPOConfig(arch=(16, 16), total_steps=4 * 8 * 16, num_envs=8, rollout_steps=16, minibatches=2, epochs=2)


@pytest.fixture(scope="module")
def scenario():
    return build_scenario()


def test_learning_rate_is_eq_14():
    s = LearningRateSchedule(jnp.float32(1e-3), jnp.float32(2.0))
    assert float(learning_rate(s, 0, 3_500_000)) == pytest.approx(1e-3)
    assert float(learning_rate(s, 1_750_000, 3_500_000)) == pytest.approx(1e-3 * 0.5**2)
    s3 = LearningRateSchedule(jnp.float32(1e-4), jnp.float32(3.0))
    assert float(learning_rate(s3, 2_625_000, 3_500_000)) == pytest.approx(1e-4 * 0.25**3)
    assert float(learning_rate(s3, 3_500_000, 3_500_000)) == 0.0


def test_gae_matches_hand_computation():
    cfg = PPOConfig(arch=(4,), total_steps=64, num_envs=1, rollout_steps=3, minibatches=1, gamma=0.9, gae_lambda=0.8)
    ppo = PPO(cfg, EscapeEnv())
    z = jnp.zeros((3, 1))
    traj = Transition(obs=jnp.zeros((3, 1, 8)), action=jnp.zeros((3, 1, 2)), log_prob=z,
                      value=jnp.array([[1.0], [2.0], [3.0]]), reward=jnp.array([[1.0], [0.0], [2.0]]),
                      done=jnp.array([[False], [True], [False]]), evasion_distance_m=z, residual_velocity_mps=z,
                      escaped=z.astype(bool))
    adv, targets = ppo.advantages(traj, jnp.array([4.0]))
    # step 2: delta = 2 + 0.9*4 - 3 = 2.6; step 1 ends an episode: delta = 0 - 2 = -2;
    # step 0: delta = 1 + 0.9*2 - 1 = 1.8, gae = 1.8 + 0.72*(-2) = 0.36
    np.testing.assert_allclose(np.asarray(adv)[:, 0], [0.36, -2.0, 2.6], rtol=1e-6)
    np.testing.assert_allclose(np.asarray(targets)[:, 0], [1.36, 0.0, 5.6], rtol=1e-6)


def _mlp_np(layers, x):
    """A ReLU MLP's forward pass in float64 NumPy: layers [(kernel, bias), ...], no ReLU on the last."""
    for w, b in layers[:-1]:
        x = np.maximum(x @ w + b, 0.0)
    w, b = layers[-1]
    return x @ w + b


def test_ppo_loss_matches_hand_computation():
    """PPO.loss against the clipped surrogate of the PPO paper (Schulman et al. 2017, eq. 7) as CleanRL
    writes it, computed here in float64 NumPy from hand-set weights (the networks' forward passes
    included). eps = 0.2 is the paper's; the advantages are normalised over the minibatch (mean 0, std
    1, the population std as PureJaxRL's jnp.std); the value loss is 0.5 mean((V - target)^2), unclipped
    (ppo.py clips no value); the entropy is the Gaussian's, sum(log_std + 0.5 log(2 pi e)). The ratios
    are chosen on both sides of [0.8, 1.2] with both signs of advantage, inside the bound of eps = 0.3
    too, so that another bound, max for min, or no normalisation changes the result."""
    eps, vf, ent, bound, mean_w = 0.2, 0.5, 0.01, 0.3, 0.05
    cfg = PPOConfig(arch=(4,), total_steps=64, num_envs=1, rollout_steps=8, minibatches=1, ent_coef=ent,
                    bound_coef=bound, mean_coef=mean_w)
    assert (cfg.clip_eps, cfg.vf_coef) == (eps, vf)  # the defaults: the PPO paper's clip, CleanRL's vf_coef
    ppo = PPO(cfg, EscapeEnv())
    rng = np.random.default_rng(0)
    f32 = lambda a: np.asarray(a, np.float32)  # noqa: E731  (the networks' dtype)
    # The actor's output layer scaled so that the means are O(1), a few outside [-1, 1].
    actor = [(f32(rng.normal(size=(8, 4))), f32(rng.normal(size=4))),
             (f32(0.15 * rng.normal(size=(4, 2))), f32(0.15 * rng.normal(size=2)))]
    critic = [(f32(rng.normal(size=(8, 4))), f32(rng.normal(size=4))),
              (f32(rng.normal(size=(4, 1))), f32(rng.normal(size=1)))]
    log_std = np.array([-0.3, 0.2])

    def flax_mlp(layers):
        return {f"Dense_{i}": {"kernel": jnp.asarray(w), "bias": jnp.asarray(b)} for i, (w, b) in enumerate(layers)}

    params = {"actor": {"params": {"MLP_0": flax_mlp(actor), "log_std": jnp.asarray(log_std)}},
              "critic": {"params": {"MLP_0": flax_mlp(critic)}}}
    norm_mean, norm_var = f32(rng.normal(size=8)), f32(rng.uniform(0.5, 2.0, 8))
    from evade.learners.ppo import ObsNorm

    norm = ObsNorm(jnp.asarray(norm_mean), jnp.asarray(norm_var), jnp.asarray(100.0, jnp.float32))
    obs = f32(rng.normal(size=(8, 8)) * 2.0)
    action = f32(rng.uniform(-1.5, 1.5, (8, 2)))  # some outside [-1, 1]: PPO's log-prob is of the unclipped sample

    # By hand: the normalised observation, the Gaussian policy, its log-probability and the critic.
    x = (obs.astype(np.float64) - norm_mean) / np.sqrt(norm_var.astype(np.float64) + 1e-8)
    mean = _mlp_np(actor, x)
    value = _mlp_np(critic, x)[:, 0]
    std = np.exp(log_std)
    logp = np.sum(-0.5 * ((action - mean) / std) ** 2 - log_std - 0.5 * np.log(2.0 * np.pi), axis=-1)
    target_ratio = np.array([1.25, 0.75, 0.6, 1.6, 1.05, 0.95, 1.5, 0.5])
    old_logp = f32(logp - np.log(target_ratio))  # the rollout's log-probs, chosen to give these ratios
    shape = np.array([1.0, -0.5, 0.8, -1.2, 0.3, -0.7, 1.5, -1.2])  # zero mean: the signs survive normalising
    adv = f32(5.0 + 2.0 * shape)
    targets = f32(value + rng.normal(size=8))

    ratio = np.exp(logp - old_logp.astype(np.float64))
    a = (adv - adv.mean()) / (adv.std() + 1e-8)
    np.testing.assert_array_equal(np.sign(a), np.sign(shape))
    # CleanRL: pg_loss = max(-A r, -A clip(r, 1 - eps, 1 + eps)).mean()
    policy_loss = np.mean(np.maximum(-a * ratio, -a * np.clip(ratio, 1.0 - eps, 1.0 + eps)))
    value_loss = 0.5 * np.mean((value - targets) ** 2)
    entropy = np.sum(log_std + 0.5 * np.log(2.0 * np.pi * np.e))
    bound_loss = np.mean(np.sum(np.maximum(np.abs(mean) - 1.0, 0.0) ** 2, axis=-1))
    mean_loss = np.mean(np.sum(mean**2, axis=-1))
    assert bound_loss > 0.01  # some means lie outside [-1, 1]: the bounds term is tested, not zero
    total = policy_loss + vf * value_loss - ent * entropy + bound * bound_loss + mean_w * mean_loss

    z = jnp.zeros(8)
    batch = Transition(obs=jnp.asarray(obs), action=jnp.asarray(action), log_prob=jnp.asarray(old_logp), value=z,
                       reward=z, done=z.astype(bool), evasion_distance_m=z, residual_velocity_mps=z,
                       escaped=z.astype(bool))
    got_total, (got_pl, got_vl, got_ent, got_kl, got_cf) = jax.jit(ppo.loss)(params, norm, batch, jnp.asarray(adv),
                                                                            jnp.asarray(targets))
    # The networks run in float32 (log-probs up to ~11 here): measured differences from float64 are
    # 4e-8 (policy loss, a mean of O(1) terms that cancel to 0.019, so compared absolutely), 6e-7
    # relative (value loss), 2e-7 (total, 0.64) and 4e-8 (KL); a clip bound of 0.3 moves the policy
    # loss by ~0.01.
    np.testing.assert_allclose(float(got_pl), policy_loss, rtol=0, atol=1e-6)
    np.testing.assert_allclose(float(got_vl), value_loss, rtol=5e-6)
    np.testing.assert_allclose(float(got_ent), entropy, rtol=1e-12)
    np.testing.assert_allclose(float(got_total), total, rtol=0, atol=1e-6)
    # CleanRL's diagnostics: clipfrac, the share of |r - 1| > eps (6 of 8 here), and mean((r - 1) - log r).
    assert float(got_cf) == 0.75
    np.testing.assert_allclose(float(got_kl), np.mean((ratio - 1.0) - np.log(ratio)), rtol=0, atol=1e-6)
    # The clip matters here: without it (or with eps = 0.3) the policy loss moves by more than the tolerance.
    unclipped = np.mean(-a * ratio)
    assert abs(unclipped - policy_loss) > 0.1 and abs(float(got_pl) - unclipped) > 0.1


def test_config_errors_name_the_field():
    with pytest.raises(ValueError, match="ppo.minibatches = 3 must divide"):
        PPOConfig(num_envs=8, rollout_steps=16, minibatches=3)
    with pytest.raises(ValueError, match="ppo.gamma"):
        PPOConfig(gamma=1.5)
    with pytest.raises(ValueError, match="comma-separated"):
        parse_arch("256x3")


BETA = dataclasses.replace(TINY, distribution="beta", init_concentration=1.0)


@pytest.fixture(scope="module")
def beta_rollout(scenario):
    """One rollout of the untrained TINY Beta policy (kappa 1) from reset key 0: (ppo, ts, env_params,
    traj), shared by the tests of the Beta."""
    ppo = PPO(BETA, EscapeEnv())
    env_params = ppo.env.default_params(scenario)
    ts = ppo.init(jax.random.PRNGKey(0), env_params, BETA.schedule)
    _, traj = jax.jit(ppo.rollout)(ts, env_params)
    return ppo, ts, env_params, traj


def test_beta_policy_against_scipy(beta_rollout):
    """distribution "beta": the actor's mean action tanh(MLP) and concentrations ((1 + m) kappa / 2,
    (1 - m) kappa / 2) from hand-set weights; the action's log-density and entropy on [-1, 1] against
    scipy.stats.beta (the log 2 of a = 2 x - 1 included); samples inside the range with the mean the
    actor gives; and a rollout whose stored log-probabilities are the policy's of the stored actions."""
    import scipy.stats as st

    from evade.learners.networks import (BETA_MIN, BetaActor, beta_concentrations, beta_entropy, beta_log_prob,
                                         beta_sample)

    rng = np.random.default_rng(1)
    w0, b0 = rng.normal(size=(8, 4)).astype(np.float32), rng.normal(size=4).astype(np.float32)
    w1, b1 = (0.5 * rng.normal(size=(4, 2))).astype(np.float32), (0.5 * rng.normal(size=2)).astype(np.float32)
    log_conc = np.array([0.3, -0.4], np.float32)
    actor = BetaActor((4,))
    params = {"params": {"MLP_0": {"Dense_0": {"kernel": w0, "bias": b0}, "Dense_1": {"kernel": w1, "bias": b1}},
                         "log_concentration": log_conc}}
    obs = rng.normal(size=(5, 8)).astype(np.float32)
    mean, log_c = actor.apply(params, jnp.asarray(obs))
    conc = beta_concentrations(mean, log_c)
    m = np.tanh(_mlp_np([(w0, b0), (w1, b1)], obs.astype(np.float64)))
    kappa = np.exp(log_conc.astype(np.float64))
    np.testing.assert_allclose(np.asarray(mean), m, rtol=0, atol=1e-6)
    # each concentration at least BETA_MIN (one of a mean at the limit would be 0): here 1 of 20
    want_conc = np.maximum(np.stack([(1 + m) * kappa / 2, (1 - m) * kappa / 2], axis=-2), BETA_MIN)
    assert np.count_nonzero(want_conc == BETA_MIN) == 1
    np.testing.assert_allclose(np.asarray(conc), want_conc, rtol=1e-5)

    c = np.array([[2.0, 0.7], [3.0, 1.3]])  # alpha row, beta row: a bell and a J-shape
    a = np.array([0.3, -0.9])
    want = sum(st.beta(c[0, i], c[1, i]).logpdf((a[i] + 1) / 2) - np.log(2.0) for i in range(2))
    assert float(beta_log_prob(jnp.asarray(c), jnp.asarray(a))) == pytest.approx(want, rel=1e-12)
    want_h = sum(st.beta(c[0, i], c[1, i]).entropy() + np.log(2.0) for i in range(2))
    assert float(beta_entropy(jnp.asarray(c))) == pytest.approx(want_h, rel=1e-12)
    x = np.asarray(beta_sample(jax.random.PRNGKey(0), jnp.broadcast_to(jnp.asarray(c, jnp.float32), (40000, 2, 2))))
    assert x.min() > -1.0 and x.max() < 1.0
    mean_a = (c[0] - c[1]) / (c[0] + c[1])
    se = np.std(x, axis=0) / np.sqrt(len(x))
    assert np.all(np.abs(x.mean(axis=0) - mean_a) < 4 * se)

    ppo, ts, _, traj = beta_rollout
    acts = np.asarray(traj.action)
    assert acts.min() > -1.0 and acts.max() < 1.0 and acts.std() > 0.5  # kappa 1 at m ~ 0: arcsine-wide
    m, spread, _ = ppo.policy(ts.params, ts.obs_norm, traj.obs, ts.update)
    np.testing.assert_allclose(np.asarray(ppo.log_prob(m, spread, traj.action)), np.asarray(traj.log_prob),
                               rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(ppo.act(ts.params, ts.obs_norm, traj.obs[0])), np.asarray(m[0]),
                               rtol=0, atol=1e-7)  # the deterministic action is the mean (a batch rounds apart)
    # The ES searches the mean network only: the concentration leaves the deterministic action alone.
    from evade.learners import es

    assert set(es.search_space(ts.params["actor"])) == {"MLP_0"}
    moved = es.perturb(ts.params["actor"], jax.random.PRNGKey(3), 0, 0.1)
    assert np.array_equal(moved["params"]["log_concentration"], ts.params["actor"]["params"]["log_concentration"])
    assert not np.array_equal(moved["params"]["MLP_0"]["Dense_0"]["kernel"],
                              ts.params["actor"]["params"]["MLP_0"]["Dense_0"]["kernel"])
    with pytest.raises(ValueError, match="final_log_std = -3.0 is the Gaussian policy's; ppo.distribution is 'beta'"):
        PPOConfig(distribution="beta", final_log_std=-3.0)
    with pytest.raises(ValueError, match="init_concentration = 0.0 must be a positive number"):
        PPOConfig(distribution="beta", init_concentration=0.0)
    with pytest.raises(ValueError, match="final_concentration = 100.0 is the Beta policy's"):
        PPOConfig(final_concentration=100.0)
    with pytest.raises(ValueError, match="ppo.distribution = 'cauchy'"):
        PPOConfig(distribution="cauchy")
    assert "distribution" not in PPOConfig().to_dict()  # the default: run configs recorded before the option
    assert PPOConfig(distribution="beta").to_dict()["distribution"] == "beta"


def test_noise_hold_keeps_the_draw_over_its_window(scenario, beta_rollout):
    """noise_hold 4: within a window of 4 agent steps every environment's standardised Gaussian
    noise (action - mean) / std is one number, and the next window draws a new one; the logged
    log-probability is the per-step density of the action flown; the default (noise_hold 1, the
    paper's) draws every step. The Beta's held key gives consecutive samples that move with the
    mean only (a correlation near 1), where per-step draws are independent (near 0)."""
    env_params = EscapeEnv().default_params(scenario)

    def roll(cfg):
        ppo = PPO(cfg, EscapeEnv())
        ts = ppo.init(jax.random.PRNGKey(0), env_params, cfg.schedule)
        _, traj = jax.jit(ppo.rollout)(ts, env_params)
        mean, spread, _ = ppo.policy(ts.params, ts.obs_norm, traj.obs, ts.update)
        np.testing.assert_allclose(np.asarray(ppo.log_prob(mean, spread, traj.action)), np.asarray(traj.log_prob),
                                   rtol=1e-5, atol=1e-5)
        return traj, None if ppo.beta else np.asarray((traj.action - mean) / jnp.exp(spread))

    assert TINY.rollout_steps == 16  # four windows of 4 below
    _, eps = roll(dataclasses.replace(TINY, noise_hold=4))  # (16 steps, envs, 2)
    windows = eps.reshape(4, 4, *eps.shape[1:])
    np.testing.assert_allclose(windows, np.broadcast_to(windows[:, :1], windows.shape), rtol=0, atol=1e-4)
    assert np.all(np.abs(np.diff(windows[:, 0], axis=0)) > 1e-3)  # a fresh draw per window
    _, e1 = roll(TINY)
    assert np.all(np.abs(np.diff(e1, axis=0)) > 1e-6)  # the default draws every step

    def lag_one_correlation(traj):
        a = np.asarray(traj.action)[:, :, 0]
        return np.corrcoef(a[:-1].ravel(), a[1:].ravel())[0, 1]

    held, _ = roll(dataclasses.replace(BETA, noise_hold=16))
    assert lag_one_correlation(held) > 0.99 and abs(lag_one_correlation(beta_rollout[3])) < 0.3
    for bad in (0, 3, 2.0, True):
        with pytest.raises(ValueError, match=f"ppo.noise_hold = {bad!r} must be a positive integer that divides"):
            PPOConfig(noise_hold=bad)
    assert "noise_hold" not in PPOConfig().to_dict() and PPOConfig(noise_hold=4).to_dict()["noise_hold"] == 4


def test_saturation_penalty_acts_on_the_pre_tanh_output(beta_rollout):
    """saturation_coef (the Beta's): the loss grows by coef * mean(sum(relu(|atanh m| - bound)^2)) over
    the batch's means, and its gradient on the output layer's bias is coef * mean(2 relu(|z| - bound)
    sign z), with no tanh' factor: at means of 0.99-0.9999, where tanh' is 1e-2 to 1e-4, the push
    back is as strong as at the bound; with final_saturation_coef the weight moves to it over the
    first anneal_fraction of the run. Refused with the Gaussian and below 0."""
    off, ts, _, traj = beta_rollout
    on = PPO(dataclasses.replace(BETA, saturation_coef=0.7, saturation_bound=1.5), EscapeEnv())
    actor = ts.params["actor"]["params"]["MLP_0"]
    last = sorted(actor)[-1]
    big = {**actor, last: {"kernel": actor[last]["kernel"] * 400.0, "bias": actor[last]["bias"] + 3.0}}
    params = {**ts.params, "actor": {"params": {**ts.params["actor"]["params"], "MLP_0": big}}}
    batch = jax.tree_util.tree_map(lambda a: a.reshape(-1, *a.shape[2:]), traj)
    adv = jnp.asarray(np.random.default_rng(0).normal(size=batch.reward.shape), jnp.float32)
    targets = jnp.zeros_like(adv)
    mean = np.asarray(on.policy(params, ts.obs_norm, batch.obs)[0], np.float64)
    z = np.arctanh(mean)
    assert np.abs(mean).max() > 0.999 and np.abs(z).max() < 6  # saturated, where atanh is still exact
    excess = np.maximum(np.abs(z) - 1.5, 0.0)
    loss = lambda ppo, p: ppo.loss(p, ts.obs_norm, batch, adv, targets)[0]  # noqa: E731
    assert float(loss(on, params) - loss(off, params)) == pytest.approx(0.7 * np.mean(np.sum(excess**2, -1)), rel=1e-3)
    grad = lambda ppo: jax.grad(lambda p: loss(ppo, p))(params)["actor"]["params"]["MLP_0"][last]["bias"]  # noqa: E731
    np.testing.assert_allclose(np.asarray(grad(on) - grad(off)), 0.7 * np.mean(2 * excess * np.sign(z), axis=0),
                               rtol=2e-3, atol=1e-6)
    # final_saturation_coef: the weight moves linearly to it over the first anneal_fraction of the run
    penalty = np.mean(np.sum(excess**2, -1))
    cfg = dataclasses.replace(BETA, saturation_coef=0.7, saturation_bound=1.5, final_saturation_coef=0.1,
                              anneal_fraction=0.5)
    annealed = PPO(cfg, EscapeEnv())
    quarter = cfg.num_updates // 4
    assert 4 * quarter * cfg.batch_size == cfg.total_steps  # a quarter of the run: half of the anneal
    for update, weight in ((0, 0.7), (quarter, 0.4), (cfg.num_updates, 0.1)):
        on_u = annealed.loss(params, ts.obs_norm, batch, adv, targets, jnp.int32(update))[0]
        off_u = off.loss(params, ts.obs_norm, batch, adv, targets, jnp.int32(update))[0]
        assert float(on_u - off_u) == pytest.approx(weight * penalty, rel=1e-3), update
    with pytest.raises(ValueError, match="final_saturation_coef = 0.1 is the Beta policy's"):
        PPOConfig(final_saturation_coef=0.1)
    with pytest.raises(ValueError, match="final_saturation_coef = -0.1 must be a number >= 0 or None"):
        PPOConfig(distribution="beta", final_saturation_coef=-0.1)
    with pytest.raises(ValueError, match="saturation_coef = 0.5 is the Beta policy's"):
        PPOConfig(saturation_coef=0.5)
    with pytest.raises(ValueError, match="saturation_bound = 0.0 must be a positive number"):
        PPOConfig(distribution="beta", saturation_bound=0.0)
    with pytest.raises(ValueError, match="saturation_coef = -1.0 must be a number >= 0"):
        PPOConfig(distribution="beta", saturation_coef=-1.0)


def test_ppo_trains_on_the_papers_r_pv():
    """With pv_weight 1 PPO is paid R_pv = gamma Phi(t+1) - Phi(t) (the potential form) on top of the
    other terms: one rollout with R_pv and one without, from the same state and key (the same actions:
    a reward does not change them), differ by reward_scale R_pv, whose discounted sum over a whole
    episode telescopes to -Phi(t0), minus the R_f of the initial state's virtual engagement."""
    scenario = build_scenario()
    env = EscapeEnv()
    base = dict(arch=(8,), num_envs=2, rollout_steps=1500, minibatches=1, total_steps=3000, pe_weight=1.0)
    on, off = PPO(PPOConfig(**base, pv_weight=1.0), env), PPO(PPOConfig(**base, pv_weight=0.0), env)
    params = env.default_params(scenario)
    ts = on.init(jax.random.PRNGKey(0), params, on.config.schedule)
    _, traj_on = jax.jit(on.rollout)(ts, params)
    _, traj_off = jax.jit(off.rollout)(ts, params)
    np.testing.assert_array_equal(np.asarray(traj_on.action), np.asarray(traj_off.action))
    done = np.asarray(traj_on.done[:, 0])
    n = int(np.argmax(done))
    assert done[n] and n > 1000  # one whole episode of environment 0
    r_pv = (np.asarray(traj_on.reward[: n + 1, 0], np.float64) - np.asarray(traj_off.reward[: n + 1, 0])) / 0.01
    assert np.count_nonzero(r_pv) > 50  # paid at every refresh of the virtual engagement
    discounted = float(np.sum(r_pv * on.config.gamma ** np.arange(n + 1)))
    assert discounted == pytest.approx(-float(params.initial_potential), rel=1e-4)


def test_margin_ramp_narrows_with_the_noise(scenario):
    cfg = PPOConfig(arch=(8,), total_steps=40 * 4096, final_mode="margin", ramp_m=10.0, final_ramp_m=2.0,
                    final_log_std=-3.0, anneal_fraction=0.5)
    ppo = PPO(cfg, EscapeEnv())
    params = EscapeEnv().default_params(scenario)
    ramps = [float(ppo.training_params(params, jnp.int32(u)).reward.ramp_m) for u in (0, 10, 20, 40)]
    assert ramps == pytest.approx([10.0, 6.0, 2.0, 2.0])
    assert float(ppo.annealed_log_std(jnp.int32(10))) == pytest.approx(-1.5)
    assert float(ppo.training_params(params).reward.ramp_m) == 10.0  # no update: the configured ramp
    with pytest.raises(ValueError, match="ppo.final_ramp_m"):
        PPOConfig(final_ramp_m=0.0)


def test_lagrangian_reward_and_multiplier(scenario):
    """final_mode "lagrange": the terminal reward is R_f (eq. 10) + mu K_v v_E, 0 for a crash; after every
    update mu moves by lagrange_lr times the margin d - (R_c + margin_m) of the deterministic policy
    after that update (the optimiser never touches it), within [0, lagrange_max]."""
    from types import SimpleNamespace

    from evade.engagement.outcome import lagrangian_reward
    from evade.learners.flight import evaluate_params

    o = SimpleNamespace(evasion_distance_m=jnp.array([25.0, 35.0, 80.0]), residual_velocity_mps=jnp.array([60.0, 60.0, 130.0]),
                        crashed=jnp.array([False, False, True]), escaped=jnp.array([False, True, False]))
    # a capture at 25 m: K_d R_c = 25, plus 0.3 * 10 * 60; an escape: 10 * 60 + 30 + 180; a crash: 0
    np.testing.assert_allclose(np.asarray(lagrangian_reward(o, 30.0, 0.3)), [205.0, 810.0, 0.0])
    # mu < 0 charges the speed: 25 - 300; 630 - 300; a crash as a capture at 0 m: -0.5 * 10 * 130
    np.testing.assert_allclose(np.asarray(lagrangian_reward(o, 30.0, -0.5)), [-275.0, 330.0, -650.0])

    cfg = PPOConfig(arch=(8,), total_steps=2 * 8 * 16, num_envs=8, rollout_steps=16, minibatches=2, epochs=2,
                    final_mode="lagrange", margin_m=1.0, lagrange_init=0.35, lagrange_lr=0.01, lagrange_max=0.6)
    ppo = PPO(cfg, EscapeEnv())
    params = EscapeEnv().default_params(scenario)
    ts = ppo.init(jax.random.PRNGKey(0), params, cfg.schedule)
    assert float(ts.params["multiplier"]) == float(ts.params["multiplier_integral"]) == pytest.approx(0.35)
    assert float(ppo.training_params(params, ts.update, ts.params["multiplier"]).reward.multiplier) == pytest.approx(0.35)
    ts1, metrics = jax.jit(ppo.train_chunk, static_argnums=3)(ts, params, cfg.schedule, 1)
    kernel = lambda t: np.asarray(t.params["actor"]["params"]["MLP_0"]["Dense_0"]["kernel"])  # noqa: E731
    assert not np.array_equal(kernel(ts1), kernel(ts))  # it learned
    judged = evaluate_params(ppo, scenario, ts1.params, ts1.obs_norm)
    assert not judged["escaped"] and not judged["crashed"]  # one update of a tiny net: the PN capture
    d = float(metrics["deterministic_distance_m"][0])
    assert d == pytest.approx(judged["evasion_distance_m"], abs=1e-5)
    assert float(metrics["deterministic_velocity_mps"][0]) == pytest.approx(judged["residual_velocity_mps"], abs=1e-4)
    assert float(ts1.params["multiplier"]) == pytest.approx(0.35 + 0.01 * (d - 31.0), rel=1e-6)
    def integral(t, mu):
        return t._replace(params={**t.params, "multiplier_integral": jnp.float32(mu)})

    floor = integral(ts1, 0.2)  # 0.2 - 0.3: floored at 0
    assert float(jax.jit(ppo.move_multiplier)(floor, params)[0].params["multiplier"]) == 0.0
    # the full pull-up (alpha at its rate limit, heel held: a constant mean of (1, 0)) escapes with a
    # margin of tens of metres: mu rises, up to the ceiling
    actor = jax.tree_util.tree_map(jnp.zeros_like, ts1.params["actor"])
    actor["params"]["MLP_0"]["Dense_1"]["bias"] = jnp.array([1.0, 0.0], jnp.float32)
    pull = integral(ts1._replace(params={**ts1.params, "actor": actor}), 0.1)
    judged = evaluate_params(ppo, scenario, pull.params, pull.obs_norm)
    assert judged["escaped"] and judged["evasion_distance_m"] > 40.0, judged
    moved, (d, _) = jax.jit(ppo.move_multiplier)(pull, params)
    assert float(d) == pytest.approx(judged["evasion_distance_m"], abs=1e-5)
    assert float(moved.params["multiplier"]) == pytest.approx(0.1 + 0.01 * (float(d) - 31.0), rel=1e-6)
    assert float(moved.params["multiplier_integral"]) == float(moved.params["multiplier"])  # no P term
    high = integral(pull, 0.59)
    assert float(jax.jit(ppo.move_multiplier)(high, params)[0].params["multiplier"]) == pytest.approx(0.6)
    # with a proportional term the multiplier is the integral plus kp times the margin, within range
    pid = PPO(dataclasses.replace(cfg, lagrange_kp=0.002), EscapeEnv())
    moved = jax.jit(pid.move_multiplier)(integral(pull, 0.1), params)[0].params
    assert float(moved["multiplier_integral"]) == pytest.approx(0.1 + 0.01 * (float(d) - 31.0), rel=1e-6)
    assert float(moved["multiplier"]) == pytest.approx(0.1 + 0.012 * (float(d) - 31.0), rel=1e-6)
    with pytest.raises(ValueError, match=r"ppo.lagrange_init = 1.0 must lie in \[ppo.lagrange_min, ppo.lagrange_max\]"):
        PPOConfig(final_mode="lagrange", lagrange_init=1.0)
    with pytest.raises(ValueError, match=r"ppo.lagrange_min = -1.5 must be in \[-1, 0\]"):
        PPOConfig(lagrange_min=-1.5)
    with pytest.raises(ValueError, match="ppo.lagrange_lr"):
        PPOConfig(lagrange_lr=-1.0)
    from evade.learners.sac import SACConfig

    with pytest.raises(ValueError, match="sac.final_mode = 'lagrange' is PPO's"):
        SACConfig(final_mode="lagrange")


def test_ppo_learns_to_escape(tmp_path, scenario):
    """PPO learns: without a manoeuvre the EFV is hit (PN nulls every weak manoeuvre: evasion
    distance < 1 m), and the final policy after 360 updates (1,474,560 steps) of the defaults (64x64,
    lr0 1e-3, k 2, seed 0) escapes. Measured here: 50.91 m at 52.20 m/s (docs/training.md, "The final
    policy"). The loop's chunks are the checkpoint interval: 120 updates, three chunks of one
    compiled program (1.5M steps, 366 updates, compiled a second one for the last 6; checkpoints
    every 100 updates, one for the last 60)."""
    from evade.engagement.simulate import fly
    from evade.learners.flight import fly_agent
    from evade.learners.registry import load_agent

    assert fly(scenario).outcome["evasion_distance_m"] < 1.0
    config = PPOConfig(arch=(64, 64), total_steps=360 * 4096)
    result = train_ppo(tmp_path / "learned", scenario, config, 1e-3, 2.0, seed=0, checkpoint_every=120, progress=False)
    assert int(result["state"].update) == config.num_updates  # the final policy, no selection
    final = fly_agent(load_agent(tmp_path / "learned")).outcome
    assert final["escaped"] and final["evasion_distance_m"] > 30.0 and not final["crashed"], final


def _leaves(ts):
    return [np.asarray(x) for x in jax.tree_util.tree_leaves((ts.params, ts.opt_state, ts.obs_norm))]


def test_resume_is_bitwise_the_straight_run(tmp_path, scenario):
    straight = train_ppo(tmp_path / "a", scenario, TINY, 1e-3, 2.0, seed=3, checkpoint_every=2, progress=False)
    train_ppo(tmp_path / "b", scenario, TINY, 1e-3, 2.0, seed=3, checkpoint_every=2, progress=False,
              stop_after_updates=2)
    resumed = train_ppo(tmp_path / "b", scenario, TINY, 1e-3, 2.0, seed=3, checkpoint_every=2, progress=False,
                        resume=True)
    assert straight["updates"] == resumed["updates"] == 4
    for x, y in zip(_leaves(straight["state"]), _leaves(resumed["state"])):
        np.testing.assert_array_equal(x, y)
    assert (tmp_path / "a" / "episodes.csv").read_text() == (tmp_path / "b" / "episodes.csv").read_text()
    # A different seed trains something else: the equality above is not vacuous.
    other = train_ppo(tmp_path / "c", scenario, TINY, 1e-3, 2.0, seed=4, checkpoint_every=2, progress=False)
    assert any(not np.array_equal(x, y) for x, y in zip(_leaves(straight["state"]), _leaves(other["state"])))


def test_bad_checkpoints_give_clear_errors_and_keep_good_files(tmp_path, scenario):
    run = tmp_path / "run"
    train_ppo(run, scenario, TINY, 1e-3, 2.0, seed=0, checkpoint_every=4, progress=False)
    good = (run / ckpt.FILENAME).read_bytes()
    with pytest.raises(RunError, match="already holds a run"):
        train_ppo(run, scenario, TINY, 1e-3, 2.0, seed=0, progress=False)
    with pytest.raises(ckpt.CheckpointError, match="different settings"):
        train_ppo(run, scenario, TINY, 1e-4, 2.0, seed=0, progress=False, resume=True)
    wider = PPOConfig(arch=(32, 32), total_steps=TINY.total_steps, num_envs=8, rollout_steps=16, minibatches=2, epochs=2)
    with pytest.raises(ckpt.CheckpointError, match="different structure|shape"):
        train_ppo(run, scenario, wider, 1e-3, 2.0, seed=0, progress=False, resume=True)
    assert (run / ckpt.FILENAME).read_bytes() == good
    broken = tmp_path / "broken.msgpack"
    broken.write_bytes(good[: len(good) // 2])
    with pytest.raises(ckpt.CheckpointError, match="corrupt or truncated"):
        ckpt.read_meta(broken)
    not_ours = tmp_path / "other.msgpack"
    not_ours.write_bytes(b"\x81\xa1a\x01")  # a valid msgpack map, not a checkpoint
    with pytest.raises(ckpt.CheckpointError, match=r"is not an evade checkpoint \(evade-checkpoint-v2 file\)"):
        ckpt.read_meta(not_ours)


def test_evaluate_prints_what_simulate_flies(tmp_path, scenario, capsys):
    """`evaluate --json` prints the keys of `simulate --json`, and `--schedule-out` writes the flown
    commands: the plain simulator (`simulate --schedule`, no policy, no float32) flies them to the same
    outcome, key for key: same steps and verdict, distance and speed within 1e-9 (only the degree
    round trip of the file differs). The verdict is the scenario page's (above R_c = 30 m, no crash)
    and `--plot` draws the commands."""
    import matplotlib.image as mpimg

    run = tmp_path / "run"
    train_ppo(run, scenario, TINY, 1e-3, 2.0, seed=0, checkpoint_every=4, progress=False)
    schedule = tmp_path / "flown.json"
    assert main(["evaluate", "--agent", str(run / ckpt.FILENAME), "--json", "--plot", str(tmp_path / "fig"),
                 "--schedule-out", str(schedule)]) == 0
    flown = json.loads(capsys.readouterr().out)
    assert list(flown) == ["evasion_distance_m", "cpa_distance_m", "residual_velocity_mps", "cpa_residual_velocity_mps",
                           "time_s", "steps", "escaped", "crashed", "truncated", "pursuer_speed_mps"]
    assert flown["time_s"] == pytest.approx((flown["steps"] - 1) * 0.01)
    assert flown["escaped"] == (flown["evasion_distance_m"] > 30.0 and not flown["crashed"])
    assert flown["cpa_distance_m"] <= flown["evasion_distance_m"] + 1e-9
    data = json.loads(schedule.read_text())
    assert len(data["t_s"]) == flown["steps"] - 1  # one target per step flown, t_0 .. t_{n-2}
    assert max(abs(a) for a in data["alpha_deg"]) > 0.1  # the agent did manoeuvre
    assert main(["simulate", "--schedule", str(schedule), "--json"]) == 0
    replayed = json.loads(capsys.readouterr().out)
    assert list(replayed) == list(flown)
    for k, v in flown.items():
        if k == "cpa_residual_velocity_mps":
            # extrapolated with the command of the step from t_{n-1}, which the flight chose and the
            # schedule (targets to t_{n-2}) does not hold: 9e-5 m/s apart here
            assert replayed[k] == pytest.approx(v, abs=1e-3), k
        elif isinstance(v, float):
            assert replayed[k] == pytest.approx(v, abs=1e-9), k
        else:
            assert replayed[k] == v, k
    image = mpimg.imread(tmp_path / "fig" / "agent_commands.png")  # a decodable figure with something on it
    assert image.shape[0] > 200 and image.shape[1] > 300 and np.mean(image[..., :3] < 0.9) > 0.01
    assert main(["evaluate", "--agent", str(tmp_path / "nothing")]) == 2
    assert "no checkpoint" in capsys.readouterr().err


def test_train_cli_rejects_bad_flags(tmp_path, capsys):
    assert main(["train", "ppo", "--out", str(tmp_path / "r"), "--arch", "0,4"]) == 2
    assert "between 1 and 4096" in capsys.readouterr().err
    assert main(["train", "ppo", "--out", str(tmp_path / "r"), "--lr0", "-1"]) == 2
    assert "--lr0" in capsys.readouterr().err
