"""The retreat measurement (evade.experiments.retreat): at noise scale 0 every episode is the
deterministic flight and its R_f is eq. 10's of that outcome, at every scale each episode's R_f is
eq. 10's of its own; the table has its columns and a row per
scale; bad arguments are clear errors."""

import csv

import evade  # noqa: F401  (x64 before any other jax use)

import numpy as np
import pytest

from evade.engagement import outcome as objective
from evade.engagement.scenario import build_scenario
from evade.engagement.simulate import Outcome
from evade.experiments import retreat as rt
from evade.experiments.training import train_ppo
from evade.learners.flight import fly_agent
from evade.learners.ppo import PPOConfig
from evade.learners.registry import load_agent

EPISODES = 4


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """A tiny PPO agent (4 updates of 8 x 16 steps) and the measurement on it."""
    out = tmp_path_factory.mktemp("retreat") / "ppo"
    config = PPOConfig(arch=(16, 16), total_steps=4 * 8 * 16, num_envs=8, rollout_steps=16, minibatches=2, epochs=2)
    train_ppo(out, build_scenario(), config, 1e-3, 2.0, seed=0, progress=False)
    agent = load_agent(out)
    result = rt.retreat(out.parent / "table", {"tiny": agent}, episodes=EPISODES, seed=0)
    return agent, result


def test_scale_zero_is_the_deterministic_flight(run):
    agent, result = run
    det = fly_agent(agent).outcome
    row = next(r for r in result["rows"] if r["noise_scale"] == 0.0)
    np.testing.assert_allclose(row["per_episode"]["evasion_distance_m"], det["evasion_distance_m"], rtol=0, atol=1e-6)
    assert row["escape_probability"] == (1.0 if det["escaped"] else 0.0)
    r_f = float(objective.final_reward(Outcome(**det), agent.scenario.config.simulation.capture_radius_m))
    assert row["reward_final_mean"] == pytest.approx(r_f, rel=1e-6, abs=1e-9)
    assert row["det_evasion_distance_m"] == det["evasion_distance_m"]


def test_expected_clip_is_the_clipped_gaussians_mean(run):
    """expected_clip against the integral of clip(x) over N(mean, std^2) (scipy quad), inside, at and
    beyond the limits; at std 0 the clipped mean. At s = 0 the expected-action flight is the
    deterministic one."""
    from scipy import integrate, stats

    for mean, std in ((0.0, 1.0), (0.7, 0.3), (1.0, 0.2), (-1.4, 0.8), (3.0, 1.0), (0.2, 0.05)):
        want = integrate.quad(lambda x: np.clip(x, -1, 1) * stats.norm.pdf(x, mean, std), mean - 12 * std,
                              mean + 12 * std, points=[-1.0, 1.0], epsabs=1e-13)[0]
        assert float(rt.expected_clip(np.float64(mean), np.float64(std))) == pytest.approx(want, abs=1e-10)
    # at the limit: 1 - std phi(0), the clipped upper half's shortfall
    assert float(rt.expected_clip(np.float64(1.0), np.float64(0.2))) == pytest.approx(1 - 0.2 / np.sqrt(2 * np.pi),
                                                                                 abs=1e-9)
    assert float(rt.expected_clip(np.float64(1.7), np.float64(0.0))) == 1.0
    agent, result = run
    row = next(r for r in result["rows"] if r["noise_scale"] == 0.0)
    assert row["expected_action_distance_m"] == pytest.approx(row["det_evasion_distance_m"], abs=1e-6)
    assert row["expected_action_velocity_mps"] == pytest.approx(row["det_residual_velocity_mps"], abs=1e-6)


def test_reward_final_is_eq10_of_each_episode(run):
    """At every scale each episode's R_f is eq. 10-11's of its own outcome (the tiny agent crashes
    deterministically, R_f = 0; under noise it is captured, R_f = d)."""
    agent, result = run
    r_c = agent.scenario.config.simulation.capture_radius_m
    for row in result["rows"]:
        e = row["per_episode"]
        expected = objective.final_reward(Outcome(**{k: None for k in Outcome._fields})._replace(
            evasion_distance_m=e["evasion_distance_m"], residual_velocity_mps=e["residual_velocity_mps"],
            escaped=e["escaped"], crashed=e["crashed"]), r_c)
        np.testing.assert_allclose(e["reward_final"], np.asarray(expected), rtol=1e-12, atol=1e-12)
        assert row["reward_final_mean"] == pytest.approx(float(np.mean(expected)), rel=1e-12, abs=1e-12)


def test_rows_are_probabilities_and_one_per_scale(run):
    _, result = run
    rows = result["rows"]
    assert [r["noise_scale"] for r in rows] == list(rt.NOISE_SCALES)
    for r in rows:
        assert 0.0 <= r["escape_probability"] <= 1.0
        assert r["episodes"] == EPISODES and r["std_alpha_rate"] > 0 and r["std_heel_rate"] > 0
        assert np.isfinite(r["discounted_return_mean"]) and np.isfinite(r["critic_value_initial"])
    # the noise keys differ per episode: under the full noise the episodes are not all one flight
    assert np.ptp(rows[-1]["per_episode"]["evasion_distance_m"]) > 0


def test_csv_has_the_columns_and_a_row_per_scale(run):
    _, result = run
    csv_path, md_path = result["paths"]
    with open(csv_path) as f:
        table = list(csv.DictReader(f))
    assert tuple(table[0].keys()) == rt.COLUMNS
    assert [float(r["noise_scale"]) for r in table] == list(rt.NOISE_SCALES)
    assert {r["label"] for r in table} == {"tiny"}
    assert md_path.read_text().count("\n| tiny |") == len(rt.NOISE_SCALES)


def test_bad_arguments_are_clear_errors(run, tmp_path, capsys):
    agent, _ = run
    assert rt.main(["--out", str(tmp_path), "tiny=" + str(tmp_path / "nowhere")]) == 2
    assert "no agent at" in capsys.readouterr().err
    assert rt.main(["--out", str(tmp_path), str(agent.path)]) == 2
    assert "LABEL=PATH" in capsys.readouterr().err
    with pytest.raises(rt.RetreatError, match="episodes"):
        rt.measure("tiny", agent, episodes=0)
