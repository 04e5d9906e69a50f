"""The run-time assurance shield (evade.experiments.shield, docs/robustness.md): its backups against
the float64 reference, a shield that never needs to act is the policy itself, and with the true
pursuer and a check every step the escape with the margin is a guarantee."""

import evade  # noqa: F401  (x64 before any other jax use)

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from evade.cli import main
from evade.engagement.scenario import build_scenario
from evade.engagement.simulate import outcome_dict
from evade.environment.env import EscapeEnv
from evade.environment.randomize import Domain
from evade.experiments import robustness as rb
from evade.experiments import shield as sh
from evade.learners import checkpoint as ckpt
from evade.learners.common import LearningRateSchedule as LRSchedule
from evade.learners.flight import evaluate_params
from evade.learners.ppo import PPO, PPOConfig
from evade.learners.registry import Agent

try:  # tests/ on sys.path (pytest's default rootdir-relative import, no tests/__init__.py)
    from reference import engagement_np as ref
except ImportError:  # tests/ is a package
    from tests.reference import engagement_np as ref

N = 6  # engagements per sample
NEAR = Domain(range_m=(1300.0, 1400.0))  # shorter flights: the every-step shield costs a prediction a step


@pytest.fixture(scope="module")
def scenario():
    return build_scenario()


@pytest.fixture(scope="module")
def agent(scenario, tmp_path_factory):
    """An untrained 16x16 PPO agent (its initial policy), saved as a run: it is captured, so the shield
    has work to do."""
    learner = PPO(PPOConfig(arch=(16, 16), num_envs=2, rollout_steps=8, total_steps=16), EscapeEnv())
    ts = learner.init(jax.random.PRNGKey(0), EscapeEnv().default_params(scenario),
                      LRSchedule(jnp.float32(1e-3), jnp.float32(2.0)))
    path = tmp_path_factory.mktemp("agent") / ckpt.FILENAME
    meta = {"run": {"algo": "ppo", "config": learner.config.to_dict(), "lr0": 1e-3, "k": 2.0, "seed": 0,
                    "scenario": scenario.config.to_dict()}}
    ckpt.save(path, ts, meta)
    return Agent(learner, ts.params, ts.obs_norm, scenario, meta, path)


@pytest.mark.parametrize("action, heel_target_deg", [((1.0, -1.0), -90.0), ((1.0, 1.0), 90.0)])
def test_a_backup_is_the_references_full_pull(scenario, action, heel_target_deg):
    """A backup held from t_0 is the reference simulator's full pull toward alpha 16 deg and the heel's
    limit (the rate limit moves both, the ranges stop them): the same flight to the reference's
    tolerances. (1, -1) is the robustness pages' full pull-up, 64.90 m at 46.20 m/s."""
    ours = outcome_dict(jax.jit(sh.backup_outcome)(scenario.params, scenario.initial_state, jnp.asarray(action)))
    theirs = ref.simulate({"t_s": [0.0], "alpha_deg": [16.0], "heel_deg": [heel_target_deg]})
    for key in ("evasion_distance_m", "cpa_distance_m"):
        assert abs(ours[key] - theirs[key]) < 1e-3, key
    for key in ("residual_velocity_mps", "cpa_residual_velocity_mps"):
        assert abs(ours[key] - theirs[key]) < 1e-4, key
    for key in ("steps", "escaped", "crashed"):
        assert ours[key] == theirs[key], key
    if action == (1.0, -1.0):
        assert ours["evasion_distance_m"] == pytest.approx(64.90, abs=0.01)
        assert ours["residual_velocity_mps"] == pytest.approx(46.20, abs=0.01)


def test_a_shield_that_checks_once_is_the_policy_or_the_backup_from_t0(agent, scenario):
    """With no margin and one check (the checks' period longer than any flight) the shield acts only at
    t_0, where no backup escapes the nominal pursuer (N' 5 and b 1 are hard ones): those flights are
    that backup's from t_0 against the engagement's own pursuer, every other flight is the policy's
    own, `evade robustness`'s to float64 rounding (another compiled program: not bitwise)."""
    config = sh.ShieldConfig(margin_m=0.0, check_every=100_000, models="nominal")
    shielded = sh.fly_block(agent, config, Domain(), N, 3, 0, N)
    plain = rb.fly_block(agent, Domain(), 0, N, samples=N, seed=3)
    free = shielded["shield_step"] < 0
    assert 0 < free.sum() < N and set(np.unique(shielded["shield_step"])) == {-1, 0}
    for key in rb.COLUMNS:
        np.testing.assert_allclose(np.asarray(shielded[key], float)[free], np.asarray(plain[key], float)[free],
                                   rtol=1e-12, atol=0, err_msg=key)
    assert not np.asarray(plain["escaped"]).any()  # the untrained policy is captured or crashes
    env, params = rb.environment(Domain(), scenario)
    states = rb.sample(env, params, N, 3).states
    for i in np.flatnonzero(~free):
        state = jax.tree_util.tree_map(lambda x: x[i], states)
        backup = jnp.asarray(sh.BACKUPS[shielded["shield_backup"][i]])
        want = outcome_dict(sh.backup_outcome(env.engagement_params(params, state), state.engagement, backup))
        for key in ("evasion_distance_m", "residual_velocity_mps", "steps", "escaped"):
            assert np.asarray(shielded[key])[i] == pytest.approx(want[key], rel=1e-12), key


@pytest.mark.parametrize("release", [False, True])
def test_with_the_true_pursuer_and_every_step_checked_the_margin_is_kept(agent, release):
    """models "true", check_every 1: the invariant holds at every step, so every flight whose best
    backup keeps R_c + margin at t_0 ends escaped with at least that distance (the backup, once it
    flies, is the prediction itself; released, the policy flies again only from a verified state);
    the untrained policy alone is captured in all of them. Latched, the backup flies every step from
    its takeover on."""
    margin = 4.0
    config = sh.ShieldConfig(margin_m=margin, check_every=1, models="true", release=release)
    cols = sh.fly_block(agent, config, NEAR, N, 5, 0, N)
    plain = rb.fly_block(agent, NEAR, 0, N, samples=N, seed=5)
    took_over = cols["shield_step"] > 0
    assert took_over.sum() >= N - 1 and not np.asarray(plain["escaped"]).any()
    assert np.asarray(cols["escaped"])[took_over].all()
    assert (np.asarray(cols["evasion_distance_m"])[took_over] >= 30.0 + margin - 1e-6).all()
    assert (cols["shield_backup"][took_over] >= 0).all()
    flown = cols["shield_backup_steps"][took_over]
    after = np.asarray(cols["steps"])[took_over] - cols["shield_step"][took_over]
    if release:
        assert (flown >= 1).all() and (flown <= after).all() and (flown < after).any()  # the policy flew again
    else:
        np.testing.assert_array_equal(flown, after)


def test_cli_shield_writes_its_study_and_refuses_bad_settings(agent, scenario, tmp_path, capsys):
    out = tmp_path / "shield"
    # the flight of the test above (its compiled program), and the nominal engagement
    assert main(["shield", "--agent", str(agent.path), "--samples", str(N), "--seed", "3", "--models", "nominal",
                 "--margin-m", "0", "--check-every", "100000", "--out", str(out), "--json", "--quiet"]) == 0
    import json

    report = json.loads(capsys.readouterr().out)
    assert report["shield"] == {"margin_m": 0.0, "check_every": 100_000, "models": "nominal", "release": True}
    assert report["summary"]["engagements"] == N
    # The nominal engagement: the pull-up escapes it (64.90 m), so this shield leaves it to the policy,
    # whose flight is `evade evaluate`'s to float64 rounding.
    assert report["nominal"]["shield_step"] == -1
    want = evaluate_params(agent.learner, scenario, agent.params, agent.obs_norm)
    for key in ("evasion_distance_m", "residual_velocity_mps", "steps", "escaped"):
        assert report["nominal"][key] == pytest.approx(want[key], rel=1e-12), key
    header = (out / "robustness.csv").read_text().splitlines()[0].split(",")
    assert header[-3:] == ["shield_step", "shield_backup", "shield_backup_steps"] and (out / "shield.json").is_file()
    for argv, needle in ((["--margin-m", "-1"], "--margin-m = -1.0 must be"),
                         (["--check-every", "0"], "--check-every = 0 must be"),
                         (["--reference", str(tmp_path)], str(tmp_path))):
        assert main(["shield", "--agent", str(agent.path), "--out", str(tmp_path / "x"), *argv]) == 2
        assert needle in capsys.readouterr().err


def test_the_shipped_law_flies_the_nominal_engagement_at_its_stated_speed(scenario):
    """docs/results/agents/robust_best under the shield at its defaults through the nominal engagement:
    34.91 m at 66.64 m/s, the backup from 12.0 s (docs/robustness.md), above the issue's 65 m/s and
    under the 67.32 m/s of the optimum that keeps 35 m (docs/results/optimum/optimum_schedule_rc35.json)."""
    from pathlib import Path

    from evade.learners.registry import load_agent

    agent = load_agent(Path(__file__).resolve().parents[1] / "docs" / "results" / "agents" / "robust_best")
    rows = sh.shield_robustness(agent, sh.ShieldConfig(), None, 1, 0, Domain.nominal(scenario))["rows"]
    assert bool(rows["escaped"][0]) and int(rows["shield_step"][0]) == 1200
    assert float(rows["evasion_distance_m"][0]) == pytest.approx(34.91, abs=0.005)
    assert float(rows["residual_velocity_mps"][0]) == pytest.approx(66.64, abs=0.005)
