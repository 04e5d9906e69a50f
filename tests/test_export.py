"""Deployment (issue 8, part 4): the exported actor alone, as ONNX (run by onnxruntime) and as .npz
(run by NumPy), gives the actions of the JAX policy to 1e-5 on the observations of a real flight."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import evade  # noqa: F401
from evade.cli import main
from evade.engagement.scenario import build_scenario
from evade.environment.env import EscapeEnv, observation
from evade.experiments import export
from evade.learners.flight import fly_agent
from evade.learners.registry import load_agent
from evade.experiments.training import train_ppo
from evade.learners.ddpg import DDPG, DDPGConfig
from evade.learners.networks import init_network
from evade.learners.ppo import PPO, PPOConfig
from evade.learners.sac import SAC, SACConfig

onnx = pytest.importorskip("onnx")
pytest.importorskip("onnxruntime")

TINY = PPOConfig(arch=(16, 16), total_steps=4 * 8 * 16, num_envs=8, rollout_steps=16, minibatches=2, epochs=2)
TOL = 1e-5


@pytest.fixture(scope="module")
def scenario():
    return build_scenario()


@pytest.fixture(scope="module")
def agent(tmp_path_factory, scenario):
    out = tmp_path_factory.mktemp("ppo")
    train_ppo(out, scenario, TINY, 1e-3, 2.0, seed=0, checkpoint_every=2, progress=False)
    return load_agent(out)


@pytest.fixture(scope="module")
def observations(agent):
    """The deterministic policy's own flight, and the same observations jittered, so the actions are
    a mix of interior and clipped values."""
    traj = fly_agent(agent)
    env_params = agent.learner.env.default_params(agent.scenario)
    obs = np.asarray(jax.vmap(lambda s: observation(env_params, s))(traj.states))
    jitter = obs + np.random.default_rng(0).normal(scale=0.3, size=obs.shape).astype(np.float32)
    return np.concatenate([obs, jitter]).astype(np.float32)


def _jax_actions(learner, params, norm, obs):
    return np.asarray(jax.jit(learner.act)(params, norm, jnp.asarray(obs)))


def test_onnx_actions_equal_jax(tmp_path, agent, observations):
    path = export.export_agent(agent, tmp_path / "actor.onnx", "onnx")
    model = onnx.load(str(path))
    onnx.checker.check_model(model)
    assert {n.op_type for n in model.graph.node} <= {"Sub", "Div", "MatMul", "Add", "Relu", "Clip"}
    got = export.onnx_session(path).run(["action"], {"obs": observations})[0]
    want = _jax_actions(agent.learner, agent.params, agent.obs_norm, observations)
    assert got.shape == want.shape == (len(observations), 2)
    np.testing.assert_allclose(got, want, rtol=0, atol=TOL)
    # The normalisation is inside the file: the run's statistics are not the identity.
    assert not np.allclose(np.asarray(agent.obs_norm.var), 1.0)


def test_npz_actions_equal_jax(tmp_path, agent, observations):
    path = export.export_agent(agent, tmp_path / "actor.npz", "npz")
    actor = export.read_npz(path)
    assert actor.hidden == TINY.arch and actor.output == "clip" and actor.meta["algo"] == "ppo"
    want = _jax_actions(agent.learner, agent.params, agent.obs_norm, observations)
    np.testing.assert_allclose(export.npz_act(actor, observations), want, rtol=0, atol=TOL)
    with np.load(path, allow_pickle=False) as z:  # plain arrays: loadable without pickle
        assert z["W0"].shape == (8, 16)


@pytest.mark.parametrize("learner_cls,config", [(SAC, SACConfig(arch=(8, 8))), (DDPG, DDPGConfig(arch=(8, 8))),
                                                (PPO, PPOConfig(arch=(8, 8), distribution="beta",
                                                                normalize_obs=False))],
                         ids=["sac", "ddpg", "ppo-beta"])
def test_tanh_actors_export(tmp_path, learner_cls, config, observations):
    learner = learner_cls(config, EscapeEnv())
    if learner_cls is PPO:  # a Beta policy's deterministic action, its mean, is tanh of the MLP
        x = jnp.zeros(8, jnp.float32)
        params = {"actor": init_network(learner.actor, jax.random.PRNGKey(1), x),
                  "critic": init_network(learner.critic, jax.random.PRNGKey(2), x)}
    else:
        params = learner.init_params(jax.random.PRNGKey(1))
    # Scale the last layer up so tanh leaves its linear range: the squash itself is tested.
    mlp = params["actor"]["params"]["MLP_0"]
    mlp["Dense_2"]["kernel"] = mlp["Dense_2"]["kernel"] * 300.0
    actor = export.actor_arrays(learner, params)
    assert actor.output == "tanh" and actor.weights[-1].shape == (8, 2)
    path = export.write(actor, tmp_path / "actor.onnx", "onnx")
    got = export.onnx_session(path).run(["action"], {"obs": observations})[0]
    want = _jax_actions(learner, params, None, observations)
    np.testing.assert_allclose(got, want, rtol=0, atol=TOL)
    assert np.abs(want).max() > 0.5


def test_cli_export(tmp_path, agent, capsys):
    out = tmp_path / "a.onnx"
    assert main(["export", "--agent", str(agent.path), "--format", "onnx", "--out", str(out)]) == 0
    assert capsys.readouterr().out.strip() == str(out)
    assert onnx.load(str(out)).graph.input[0].name == "obs"
    assert main(["export", "--agent", str(agent.path), "--format", "npz", "--out", str(tmp_path / "a.npz")]) == 0
    assert main(["export", "--agent", str(tmp_path / "missing"), "--format", "onnx"]) == 2
    with pytest.raises(SystemExit) as exc:
        main(["export", "--agent", str(agent.path), "--format", "tflite"])
    assert exc.value.code == 2
