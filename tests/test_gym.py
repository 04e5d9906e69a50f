"""The Gymnasium face of the environment (evade.environment.gym): the registered single env, the
vector env, and a real client (Stable-Baselines3 PPO) training on it."""

import math
import os
import warnings

import evade  # noqa: F401  (x64 and the gym registration before any other jax use)

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from evade.engagement import schedule as sch
from evade.engagement import simulate as sim
from evade.engagement.config import ScenarioConfig
from evade.engagement.scenario import build_scenario
from evade.environment import randomize
from evade.environment.env import final_reward
from evade.environment.gym import ENV_ID, EscapeGymEnv, EscapeVectorEnv

OUTCOME_KEYS = [  # the keys of `evade simulate --json` (tests/test_cli.py)
    "evasion_distance_m", "cpa_distance_m", "residual_velocity_mps", "cpa_residual_velocity_mps",
    "time_s", "steps", "escaped", "crashed", "truncated", "pursuer_speed_mps",
]
PULL_UP = {"t_s": [0.0], "alpha_deg": [16.0], "heel_deg": [-0.3755]}
SHORT_S = 0.3
"""Horizon of the short scenario: 30 steps of 0.01 s, so episodes truncate after 3 refreshes."""


@pytest.fixture(scope="module")
def scenario():
    return build_scenario()


@pytest.fixture(scope="module")
def short_scenario():
    return build_scenario(ScenarioConfig().replace(simulation={"max_time_s": SHORT_S}))


@pytest.fixture(scope="module")
def env():
    e = gymnasium.make(ENV_ID)
    yield e
    e.close()


def run_episode(e, action, seed=0):
    obs, _ = e.reset(seed=seed)
    n, total, done = 0, 0.0, False
    while not done:
        obs, r, term, trunc, info = e.step(action)
        n, total, done = n + 1, total + r, term or trunc
    return n, total, info, term, trunc


# --- 1. make and the env checker ---------------------------------------------------------------------

def test_make_and_check_env(env):
    assert isinstance(env.unwrapped, EscapeGymEnv)
    assert env.observation_space.shape == (8,) and env.observation_space.dtype == np.float32
    assert env.action_space.shape == (2,)
    np.testing.assert_array_equal(env.action_space.low, [-1.0, -1.0])
    np.testing.assert_array_equal(env.action_space.high, [1.0, 1.0])
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)
    assert not caught, [f"{w.category.__name__}: {w.message}" for w in caught]  # no space or API warnings
    obs, info = env.reset(seed=0)
    assert env.observation_space.contains(obs) and info == {}
    # Table 4: 2000 m, and the commands 7.3443 deg / 16 and -0.3755 deg / 90.
    assert np.linalg.norm(obs[:3].astype(np.float64)) * 2000.0 == pytest.approx(2000.0, rel=1e-6)
    np.testing.assert_allclose(obs[6:], [7.3443 / 16.0, -0.3755 / 90.0], rtol=1e-6)


# --- 2. action validation --------------------------------------------------------------------------

def test_out_of_range_actions_are_clipped(env):
    results = []
    for a in ([5.0, -3.0], [1.0, -1.0]):
        env.reset(seed=0)
        steps = [env.step(np.asarray(a)) for _ in range(3)]
        results.append(steps)
    for (o1, r1, *_, i1), (o2, r2, *_, i2) in zip(*results):
        np.testing.assert_array_equal(o1, o2)
        assert r1 == r2 and i1 == i2
    # The commands moved by the rate limit: 3 steps of 0.01 deg.
    o = results[1][-1][0]
    assert float(o[6]) * 16.0 == pytest.approx(7.3443 + 0.03, abs=1e-5)
    assert float(o[7]) * 90.0 == pytest.approx(-0.3755 - 0.03, abs=1e-5)


@pytest.mark.parametrize("bad, word", [
    ([math.nan, 0.0], "NaN"), ([0.0, math.inf], "infinite"), ([-math.inf, 0.0], "infinite"),
])
def test_non_finite_actions_raise(env, bad, word):
    env.reset(seed=0)
    with pytest.raises(ValueError, match=word):
        env.step(np.asarray(bad))


@pytest.mark.parametrize("bad", [np.zeros(3), np.zeros((1, 2)), 0.5])
def test_wrong_shape_raises(env, bad):
    env.reset(seed=0)
    with pytest.raises(ValueError, match="shape"):
        env.step(bad)


def test_step_before_reset_raises(scenario):
    e = EscapeGymEnv(scenario)
    with pytest.raises(RuntimeError, match="reset"):
        e.step(np.zeros(2))


# --- 3. a full episode equals the simulator -----------------------------------------------------

def test_pull_up_episode_equals_the_simulator(env, scenario):
    expected = sim.outcome_dict(sim.run(scenario.params, scenario.initial_state,
                                        sch.Schedule.from_dict(PULL_UP).to_jax(0.01)))
    n, total, info, term, trunc = run_episode(env, np.asarray([1.0, 0.0], np.float32))
    assert set(OUTCOME_KEYS) <= set(info) and list(expected) == OUTCOME_KEYS
    for k in OUTCOME_KEYS:
        v = info[k]
        assert type(v) is type(expected[k]), k  # plain Python bool / int / float, as in the JSON
        if isinstance(v, float):
            assert v == pytest.approx(expected[k], rel=1e-9, abs=1e-9), k
        else:
            assert v == expected[k], k
    assert n == info["steps"] and term and not trunc
    assert info["escaped"] and info["evasion_distance_m"] > 30.0
    # R_f = 10 v + 30 for an escape (eq. 10).
    assert info["reward_final"] == pytest.approx(10.0 * info["residual_velocity_mps"] + 30.0, rel=1e-12)
    # The episode has ended: another step is refused until reset.
    with pytest.raises(RuntimeError, match="reset"):
        env.unwrapped.step(np.zeros(2))
    env.reset(seed=0)
    env.step(np.zeros(2))


# --- 4. the vector env -------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def short_single(short_scenario):
    return EscapeGymEnv(short_scenario)


@pytest.fixture(scope="module")
def short_vector(short_scenario):
    return EscapeVectorEnv(3, short_scenario, seed=0)


def test_vector_env_equals_single_envs(short_single, short_vector):
    n_env, horizon = 3, int(round(SHORT_S / 0.01))
    rng = np.random.default_rng(0)
    actions = rng.uniform(-1.5, 1.5, (horizon, n_env, 2))
    obs_v, _ = short_vector.reset(seed=0)
    assert obs_v.shape == (n_env, 8) and short_vector.observation_space.contains(obs_v)
    rec = []
    for t in range(horizon):
        rec.append(short_vector.step(actions[t]))
    for i in range(n_env):
        obs, _ = short_single.reset(seed=0)
        np.testing.assert_array_equal(obs, obs_v[i])
        for t in range(horizon):
            o, r, term, trunc, info = short_single.step(actions[t, i])
            ov, rv, tv, trv, iv = rec[t]
            assert r == pytest.approx(rv[i], rel=1e-9, abs=1e-12), (i, t)
            assert term == tv[i] and trunc == trv[i]
            for k in OUTCOME_KEYS + ["reward_pe", "reward_pv", "prospective_evasion_distance_m"]:
                assert info[k] == pytest.approx(iv[k][i], rel=1e-9, abs=1e-12), (i, t, k)
            if not (term or trunc):
                np.testing.assert_allclose(o, ov[i], rtol=1e-6, atol=1e-7)
            else:
                np.testing.assert_allclose(o, iv["final_obs"][i], rtol=1e-6, atol=1e-7)
        # The short horizon ends the episode by truncation at 0.3 s.
        assert trunc and not term and info["truncated"] and info["steps"] == horizon
        assert info["reward_final"] == 0.0  # R_f is paid at an end, not at a truncation


def test_vector_env_autoresets_in_the_same_step(short_vector):
    horizon = int(round(SHORT_S / 0.01))
    obs0, _ = short_vector.reset(seed=1)
    for t in range(horizon):
        obs, reward, term, trunc, infos = short_vector.step(np.ones((3, 2)))
        if t < horizon - 1:
            assert "final_obs" not in infos and not (term | trunc).any()
    assert trunc.all() and not term.any()
    np.testing.assert_array_equal(obs, obs0)  # the new episodes' first observations
    assert infos["final_obs"].shape == (3, 8) and infos["_final_obs"].all()
    # The final observation is the last state's: alpha moved by 30 steps of 0.01 deg.
    np.testing.assert_allclose(infos["final_obs"][:, 6] * 16.0, 7.3443 + 0.3, atol=1e-5)
    # The next step is the new episode's first.
    obs, *_ , infos = short_vector.step(np.zeros((3, 2)))
    assert (infos["steps"] == 1).all()


def test_vector_env_final_info_as_documented(short_vector):
    """EscapeVectorEnv's docstring (and Gymnasium's SAME_STEP convention): the final info of an
    ended episode is in infos["final_info"]."""
    horizon = int(round(SHORT_S / 0.01))
    short_vector.reset(seed=2)
    for _ in range(horizon):
        *_, infos = short_vector.step(np.zeros((3, 2)))
    assert "final_info" in infos, (
        f"EscapeVectorEnv.step puts no 'final_info' in infos at an auto-reset (keys: {sorted(infos)})")
    assert (np.asarray(infos["final_info"]["steps"]) == horizon).all()


def test_vector_env_reset_seed_is_reproducible(short_scenario):
    venv = EscapeVectorEnv(4, short_scenario, randomization=randomize.ranges(range_delta_m=(-300.0, 300.0)))
    a, _ = venv.reset(seed=5)
    b, _ = venv.reset(seed=5)
    c, _ = venv.reset(seed=6)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    assert len({round(float(np.linalg.norm(o[:3])), 6) for o in a}) == 4  # the envs of a batch differ
    d = np.linalg.norm(a[:, :3].astype(np.float64), axis=1) * 2000.0
    assert ((d > 1700.0 - 1e-3) & (d < 2300.0 + 1e-3)).all()
    with pytest.raises(ValueError, match="num_envs"):
        EscapeVectorEnv(0, short_scenario)


# --- 5. rendering ------------------------------------------------------------------------------------

def test_rgb_array_render(scenario, env):
    """The frames' form and the modes; Gymnasium's own render checks run in test_make_and_check_env
    (check_env makes an rgb_array env from the spec and renders it, warning-free)."""
    assert EscapeGymEnv.metadata["render_modes"] == ["rgb_array"] and EscapeGymEnv.metadata["render_fps"] > 0
    e = gymnasium.make(ENV_ID, scenario=scenario, render_mode="rgb_array")
    assert e.metadata["render_fps"] == pytest.approx(100.0)  # one frame a 0.01 s step: real time
    e.reset(seed=0)
    frames = []
    for _ in range(2):
        for _ in range(5):
            e.step(np.ones(2))
        frames.append(e.render())
    for f in frames:
        assert isinstance(f, np.ndarray) and f.dtype == np.uint8 and f.shape == (480, 640, 3)
    assert not np.array_equal(*frames)  # 0.05 s and 0.10 s
    e.close()
    assert env.unwrapped.render_mode is None and env.unwrapped.render() is None
    with pytest.raises(ValueError, match="rgb_array"):
        EscapeGymEnv(scenario, render_mode="human")


# --- 6. a real client: Stable-Baselines3 PPO ----------------------------------------------------

def test_sb3_ppo_trains_and_predicts(scenario, tmp_path, monkeypatch):
    torch = pytest.importorskip("torch", reason="the sb3 extra (torch) is not installed")
    sb3 = pytest.importorskip("stable_baselines3", reason="the sb3 extra (stable-baselines3) is not installed")
    from stable_baselines3.common.callbacks import BaseCallback

    os.environ["OMP_NUM_THREADS"] = "1"
    torch.set_num_threads(1)

    class Episodes(BaseCallback):
        """The final info and the summed reward terms of each finished training episode."""

        def __init__(self):
            super().__init__()
            self.done, self.sums = [], {"reward_final": 0.0, "reward_pe": 0.0, "reward_pv": 0.0}
            self.steps = []  # (observation seen, action sent, reward and done returned, terminal observation)

        def _on_step(self):
            info = self.locals["infos"][0]
            self.steps.append((self.model._last_obs[0].copy(), self.locals["clipped_actions"][0].copy(),
                               self.locals["rewards"][0], self.locals["dones"][0], info.get("terminal_observation")))
            for k in self.sums:
                self.sums[k] += info[k]
            if self.locals["dones"][0]:
                self.done.append((dict(info), dict(self.sums)))
                self.sums = dict.fromkeys(self.sums, 0.0)
            return True

    monkeypatch.setenv("SB3_LOGDIR", str(tmp_path / "sb3"))  # SB3's logger folder, else one left in /tmp per run
    env = gymnasium.make(ENV_ID)
    model = sb3.PPO("MlpPolicy", env, n_steps=256, batch_size=64, n_epochs=2, seed=0, device="cpu")
    before = [p.detach().clone() for p in model.policy.parameters()]
    cb = Episodes()
    model.learn(total_timesteps=2048, callback=cb)
    assert model.num_timesteps == 2048
    assert model._n_updates == 8 * 2  # 8 rollouts of 256 steps, 2 epochs each
    assert any(not torch.equal(a, b) for a, b in zip(before, model.policy.parameters()))

    # What SB3 learned from is our environment: the actions it sent, replayed through the functional
    # core (EscapeEnv.reset / step, with the virtual engagement refreshed every refresh_every steps of
    # an episode, and a reset where one ends), give the observations it saw and the rewards it stored
    # (float32, its buffer's dtype), step for step; its last rollout buffer holds the last 256 of them
    # (no episode was truncated, so no reward has a value bootstrap added).
    core, params = env.unwrapped.core, env.unwrapped.params
    reset, step = jax.jit(core.reset), jax.jit(core.step)
    key = jax.random.PRNGKey(0)  # unused: no randomisation, deterministic dynamics
    obs, state = reset(key, params)
    t = 0
    for seen, action, reward, done, terminal in cb.steps:
        np.testing.assert_array_equal(np.asarray(obs), seen)
        t += 1
        obs, state, r, term, trunc, _ = step(key, state, jnp.asarray(action, jnp.float64), params,
                                             jnp.asarray(core.refresh_due(t)))
        assert np.float32(r) == reward and bool(term) == done and not bool(trunc)
        if done:
            np.testing.assert_array_equal(np.asarray(obs), terminal)
            obs, state = reset(key, params)
            t = 0
    buf = model.rollout_buffer  # one env: (256, ...) in step order, whether or not SB3 flattened it
    np.testing.assert_array_equal(buf.observations.reshape(256, 8), np.stack([st[0] for st in cb.steps[-256:]]))
    np.testing.assert_array_equal(buf.rewards.reshape(256), np.array([st[2] for st in cb.steps[-256:]], np.float32))
    np.testing.assert_array_equal(np.clip(buf.actions.reshape(256, 2), -1.0, 1.0),
                                  np.stack([st[1] for st in cb.steps[-256:]]))

    # At least one training episode finished (an engagement lasts 10-16 s, at most 1600 steps).
    assert cb.done and model.ep_info_buffer
    phi0 = float(env.unwrapped.params.initial_potential)
    for (info, sums), ep in zip(cb.done, model.ep_info_buffer):
        assert set(OUTCOME_KEYS) <= set(info)
        assert ep["l"] == info["steps"]
        assert info["time_s"] == pytest.approx((info["steps"] - 1) * 0.01, abs=1e-9)
        # Weights 1, 1, 1: the return is the sum of the terms; R_pv telescopes to -Phi(t0) whatever the
        # policy did, and R_f is eq. 10 of the final outcome.
        assert ep["r"] == pytest.approx(sum(sums.values()), abs=1e-5)
        assert sums["reward_pv"] == pytest.approx(-phi0, abs=1e-9)
        o = sim.Outcome(**{k: np.asarray(info[k]) for k in OUTCOME_KEYS})
        assert sums["reward_final"] == pytest.approx(float(final_reward(env.unwrapped.params.reward, o, env.unwrapped.params.engagement.capture_radius_m)), rel=1e-12)

    # The trained policy acts within the action space on every observation it trained on (one batched
    # call), and its own actions drive the env's first steps (whole episodes: the replay above).
    actions, _ = model.predict(np.stack([st[0] for st in cb.steps]), deterministic=True)
    assert actions.shape == (2048, 2) and all(env.action_space.contains(a) for a in np.asarray(actions, np.float32))
    obs, _ = env.reset(seed=1)
    for _ in range(10):
        action, _ = model.predict(obs, deterministic=True)
        obs, r, term, trunc, info = env.step(action)
    assert info["steps"] == 10 and not (term or trunc)
    env.close()
