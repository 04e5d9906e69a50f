"""Robustness (docs/robustness.md): the PFV's lag against the float64 reference, the navigation ratio
and the episode draws, observation noise, and `evade robustness` (samples, grid, comparison, errors)."""

import csv
import math

import evade  # noqa: F401  (x64 before any other jax use)

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from evade.cli import main
from evade.engagement import dynamics as dyn
from evade.engagement import simulate as sim
from evade.engagement.scenario import Scenario, build_scenario
from evade.engagement.schedule import Schedule
from evade.environment import randomize
from evade.environment.env import EscapeEnv, noisy_observation, observation
from evade.environment.randomize import Domain
from evade.experiments import robustness as rb
from evade.learners import flight
from evade.learners.flight import evaluate_params
from evade.learners.registry import DOMAIN_FILENAME, Agent, load_agent, write_run_domain
from evade.learners import checkpoint as ckpt
from evade.learners.common import LearningRateSchedule as LRSchedule
from evade.learners.ppo import PPO, PPOConfig

try:  # tests/ on sys.path (pytest's default rootdir-relative import, no tests/__init__.py)
    from reference import engagement_np as ref
except ImportError:  # tests/ is a package
    from tests.reference import engagement_np as ref

HEEL = {"t_s": [1.0, 5.0, 9.0], "alpha_deg": [14.0, 16.0, 8.0], "heel_deg": [45.0, -30.0, 0.0]}
N_SAMPLES = 9  # engagements per test sample (= the 3x3 grid's, one compiled flight for both)


@pytest.fixture(scope="module")
def scenario():
    return build_scenario()


def _lagged(s, tau):
    return Scenario(s.config, s.calibration, s.params._replace(pfv_lag_s=jnp.asarray(tau)), s.initial_state)


# --- the PFV's lag ----------------------------------------------------------------------------------

def test_lag_is_the_exact_first_order_response(scenario):
    """A step of PN's command from 0 to u: after n steps the flown angle is u (1 - exp(-n dt / tau)),
    so one time constant (tau / dt steps) reaches 1 - 1/e; tau = 0 flies u."""
    tau = 0.2
    p = scenario.params._replace(pfv_lag_s=jnp.asarray(tau))
    assert float(p.dt_s) == 0.01  # 20 steps = 0.2 s = one time constant
    u = jnp.array([0.1, -0.05])
    flown = jnp.zeros(2)
    for _ in range(20):
        flown = dyn.lag_pfv_command(p, flown, u)
    np.testing.assert_allclose(np.asarray(flown), np.asarray(u) * (1.0 - math.exp(-1.0)), rtol=1e-13)
    np.testing.assert_array_equal(dyn.lag_pfv_command(p._replace(pfv_lag_s=jnp.asarray(0.0)), flown, u), u)


def test_lag_zero_is_the_unlagged_engagement(scenario):
    """The default (no lag field) compiles no lag: the engagement is the scenario page's, bitwise
    (the existing tests). A lag of 0 s set as data gives the same outcome exactly (the heel-changing
    schedule, which escapes at 48.08 m); its trajectory agrees to rounding (a different compiled
    graph may round a velocity 1 ulp differently)."""
    sched = Schedule.from_dict(HEEL)
    base = sim.fly(scenario, sched)
    zero = sim.fly(_lagged(scenario, 0.0), sched)
    assert zero.outcome == base.outcome
    np.testing.assert_allclose(np.asarray(zero.states.r_p), np.asarray(base.states.r_p), rtol=0, atol=1e-9)
    np.testing.assert_allclose(np.asarray(zero.states.pfv_cmd), np.asarray(base.states.pfv_cmd), rtol=0, atol=1e-12)


def test_lagged_engagement_matches_the_reference(scenario):
    """tau = 0.2 s, the heel-changing schedule, against the float64 NumPy reference state by state:
    positions to 1e-6 m, the PFV's flown angles to 1e-7 deg, the outcome as for the unlagged one."""
    tau = 0.2
    traj = sim.fly(_lagged(scenario, tau), Schedule.from_dict(HEEL))
    r = ref.simulate_trajectory(HEEL, pfv_lag_s=tau)
    ours, theirs = traj.outcome, r["outcome"]
    assert ours["steps"] == theirs["steps"] and ours["escaped"] == theirs["escaped"]
    assert abs(ours["evasion_distance_m"] - theirs["evasion_distance_m"]) < 1e-6
    assert abs(ours["residual_velocity_mps"] - theirs["residual_velocity_mps"]) < 1e-7
    n = ours["steps"]
    for mine, key in (("r_e", "r_E"), ("r_p", "r_P")):
        assert np.max(np.abs(np.asarray(getattr(traj.states, mine)) - r[key][:n])) < 1e-6, mine
    np.testing.assert_allclose(np.degrees(np.asarray(traj.states.pfv_cmd[1:])), r["commands_pfv_deg"][: n - 1],
                               rtol=0, atol=1e-7)
    # The lag is felt: the unlagged engagement differs by more than the tolerance.
    unlagged = sim.fly(scenario, Schedule.from_dict(HEEL)).outcome
    assert abs(unlagged["evasion_distance_m"] - ours["evasion_distance_m"]) > 0.1


# --- the navigation ratio and the episode draws ---------------------------------------------------

def test_nav_ratio_maps_to_k1(scenario):
    """K1 = N' Vc0 / g0 with the calibrated closing speed: exactly the calibrated K1 at N' = 5."""
    p, cal = scenario.params, scenario.calibration
    assert float(randomize.nav_ratio_gain(p, jnp.asarray(5.0), 5.0)) == float(p.k1_s)
    for n in (3.0, 6.0):
        k1 = float(randomize.nav_ratio_gain(p, jnp.asarray(n), 5.0))
        assert k1 == pytest.approx(n * cal.closing_speed_mps / 9.80665, rel=1e-12)
    er = Domain().episode(scenario)
    q = randomize.apply_episode(p, randomize.nominal_episode(p, er), er)
    assert float(q.k1_s) == float(p.k1_s) and float(q.gravity_compensation) == float(p.gravity_compensation)
    assert float(q.pfv_lag_s) == 0.0


def test_episode_draws_are_seeded_and_inside_the_domain(scenario):
    env = EscapeEnv(domain=Domain())
    params = env.default_params(scenario)
    s1 = rb.sample(env, params, 64, seed=11).states
    s2 = rb.sample(env, params, 64, seed=11).states
    for a, b in zip(jax.tree_util.tree_leaves(s1), jax.tree_util.tree_leaves(s2)):
        np.testing.assert_array_equal(a, b)
    d = s1.episode
    assert ((d.nav_ratio >= 3.0) & (d.nav_ratio <= 6.0)).all() and np.ptp(np.asarray(d.nav_ratio)) > 1.0
    assert set(np.unique(np.asarray(d.gravity_compensation))) == {0.0, 1.0}
    assert ((d.pfv_lag_s >= 0.0) & (d.pfv_lag_s <= 0.3)).all()
    assert ((d.obs_noise_std >= 0.0) & (d.obs_noise_std <= 0.05)).all()
    e = s1.engagement
    rng = np.linalg.norm(np.asarray(e.r_e - e.r_p), axis=1)
    assert rng.min() > 1500.0 - 100.0 and rng.max() < 2500.0 + 100.0 and np.ptp(rng) > 500.0
    # The nominal domain is the calibrated engagement, bitwise.
    nominal = EscapeEnv(domain=Domain.nominal(scenario))
    _, s = jax.jit(nominal.reset)(jax.random.PRNGKey(11), nominal.default_params(scenario))
    for a, b in zip(s.engagement, scenario.initial_state):
        np.testing.assert_array_equal(a, b)


def test_noise_zero_is_no_noise_and_its_std_is_the_fraction(scenario):
    env = EscapeEnv(domain=Domain())
    params = env.default_params(scenario)
    state = scenario.initial_state
    key = jax.random.PRNGKey(5)
    np.testing.assert_array_equal(noisy_observation(key, params, state, jnp.asarray(0.0)), observation(params, state))
    keys = jax.random.split(key, 4000)
    obs = jax.vmap(noisy_observation, in_axes=(0, None, None, None))(keys, params, state, jnp.asarray(0.05))
    clean = np.asarray(observation(params, state), np.float64)
    pos = (np.asarray(obs[:, :3], np.float64) - clean[:3]) / np.linalg.norm(clean[:3])
    assert np.std(pos) == pytest.approx(0.05, rel=0.05) and abs(np.mean(pos)) < 0.005
    np.testing.assert_array_equal(np.asarray(obs[:, 6:]), np.broadcast_to(clean[6:].astype(np.float32), (4000, 2)))


def test_domain_errors_name_the_field():
    for kwargs, name in (({"nav_ratio": (6.0, 3.0)}, "nav_ratio"), ({"pfv_lag_s": (-0.1, 0.2)}, "pfv_lag_s"),
                         ({"obs_noise_std": (0.0, 2.0)}, "obs_noise_std"), ({"range_m": (1.0,)}, "range_m")):
        with pytest.raises(ValueError, match=name):
            Domain(**kwargs)
    with pytest.raises(ValueError, match="unknown"):
        Domain.from_dict({"ranges": [1, 2]})
    assert Domain.from_dict(Domain().to_dict()) == Domain()


def test_observation_options_append_the_pursuer(scenario):
    """`EscapeEnv(observation=...)`: the paper's 8 features bitwise unchanged, then the PFV's angles over
    its command limit (with the observation noise's std times their magnitude) or the episode's N', b
    and lag over their scales (env.OBSERVATIONS)."""
    keys = jax.random.split(jax.random.PRNGKey(11), 2000)
    limit = float(scenario.params.pfv_command_limit_rad)
    for domain in (Domain(obs_noise_std=(0.0, 0.0)), Domain(obs_noise_std=(0.05, 0.05))):
        paper_env = EscapeEnv(domain=domain)
        params = paper_env.default_params(scenario)
        paper, _ = jax.vmap(paper_env.reset, in_axes=(0, None))(keys, params)
        seen = {}
        for name, extra in (("manoeuvre", 2), ("oracle", 3)):
            env = EscapeEnv(domain=domain, observation=name)
            assert env.obs_size == 8 + extra and env != paper_env and hash(env) != hash(paper_env)
            obs, states = jax.vmap(env.reset, in_axes=(0, None))(keys, params)
            np.testing.assert_array_equal(obs[:, :8], paper)  # the noise of the paper's features: the same draws
            seen[name] = (np.asarray(obs[:, 8:], np.float64), states)
        angles = np.asarray(scenario.initial_state.pfv_cmd) / limit  # every reset starts from it
        assert np.linalg.norm(angles) > 0.05
        got, _ = seen["manoeuvre"]
        if domain.noisy:  # isotropic, std 0.05 of the angles' magnitude
            err = (got - angles) / np.linalg.norm(angles)
            assert np.std(err) == pytest.approx(0.05, rel=0.06) and abs(np.mean(err)) < 0.004
        else:
            np.testing.assert_allclose(got, np.broadcast_to(angles, got.shape), rtol=1e-6)
        got, states = seen["oracle"]
        draw = states.episode
        want = np.stack([np.asarray(draw.nav_ratio) / 6.0, np.asarray(draw.gravity_compensation),
                         np.asarray(draw.pfv_lag_s) / 0.3], axis=1)
        np.testing.assert_allclose(got, want, rtol=1e-6)
        assert got[:, 0].min() >= 3.0 / 6.0 - 1e-6 and got[:, 0].max() <= 1.0 + 1e-6  # N' in (3, 6)
        assert set(np.unique(got[:, 1])) == {0.0, 1.0} and got[:, 2].max() <= 1.0 + 1e-6
    # Without a domain the oracle sees the calibrated pursuer: N' 5, b 1, no lag.
    obs, _ = EscapeEnv(observation="oracle").reset(jax.random.PRNGKey(0), EscapeEnv().default_params(scenario))
    np.testing.assert_allclose(np.asarray(obs[8:]), [5.0 / 6.0, 1.0, 0.0], rtol=1e-6)
    with pytest.raises(ValueError, match="observation 'radar'; allowed: paper, manoeuvre, oracle"):
        EscapeEnv(observation="radar")


def test_the_config_decides_what_the_actor_observes(scenario, tmp_path):
    """A learner's `observation` is its environment's, its actor's input, its recorded config (absent
    for the paper's, so older runs read as they were), what a loaded agent flies and what exports."""
    from evade.experiments import export

    config = PPOConfig(arch=(16, 16), num_envs=2, rollout_steps=8, total_steps=16, observation="oracle")
    learner = PPO(config, EscapeEnv(domain=Domain()))
    assert learner.env == EscapeEnv(domain=Domain(), observation="oracle") and learner.env.obs_size == 11
    assert "observation" not in PPOConfig().to_dict() and config.to_dict()["observation"] == "oracle"
    assert PPOConfig.from_dict(config.to_dict()) == config
    with pytest.raises(ValueError, match="ppo.observation = 'sonar'"):
        PPOConfig(observation="sonar")
    schedule = LRSchedule(jnp.float32(1e-3), jnp.float32(2.0))
    ts = learner.init(jax.random.PRNGKey(0), learner.env.default_params(scenario), schedule)
    assert ts.obs_norm.mean.shape == (11,)
    meta = {"run": {"algo": "ppo", "config": config.to_dict(), "lr0": 1e-3, "k": 2.0, "seed": 0,
                    "scenario": scenario.config.to_dict()}}
    ckpt.save(tmp_path / ckpt.FILENAME, ts, meta)
    write_run_domain(tmp_path, Domain())
    loaded = load_agent(tmp_path)
    assert loaded.learner.env == EscapeEnv(observation="oracle")
    env, params = rb.environment(Domain(), scenario, loaded.learner.env.observation)
    assert rb.sample(env, params, 3, 0).obs.shape == (3, 11)
    arrays = export.actor_arrays(loaded.learner, loaded.params, loaded.obs_norm)
    assert arrays.weights[0].shape[0] == 11 and arrays.obs_mean.shape == (11,)


# --- flying a policy over samples --------------------------------------------------------------

@pytest.fixture(scope="module")
def agent(scenario, tmp_path_factory):
    """An untrained 16x16 PPO agent (its initial policy), saved as a run: the flight, not the policy,
    is under test."""
    learner = PPO(PPOConfig(arch=(16, 16), num_envs=2, rollout_steps=8, total_steps=16), EscapeEnv())
    schedule = LRSchedule(jnp.float32(1e-3), jnp.float32(2.0))
    ts = learner.init(jax.random.PRNGKey(0), EscapeEnv().default_params(scenario), schedule)
    path = tmp_path_factory.mktemp("agent") / ckpt.FILENAME
    meta = {"run": {"algo": "ppo", "config": learner.config.to_dict(), "lr0": 1e-3, "k": 2.0, "seed": 0,
                    "scenario": scenario.config.to_dict()}}
    ckpt.save(path, ts, meta)
    return Agent(learner, ts.params, ts.obs_norm, scenario, meta, path)


def test_zero_width_sample_is_the_nominal_engagement(agent, scenario):
    """Every engagement of a sample from the nominal domain is the nominal one: bitwise the default
    environment flown by the same batched flight, and the `evade evaluate` flight (compiled otherwise,
    a float32 policy) to 1e-6 m."""
    r = rb.robustness(agent, None, N_SAMPLES, seed=3, domain=Domain.nominal(scenario))
    o = r["outcomes"]
    env = EscapeEnv()
    params = env.default_params(scenario)
    keys = rb.sample_keys(3, N_SAMPLES)
    obs, states = env.reset_batch(keys, params)
    plain = flight.fly_engagements(agent.learner, env, params, agent.params, agent.obs_norm, keys, obs, states)
    for k, v in plain._asdict().items():
        np.testing.assert_array_equal(o[k], np.asarray(v), err_msg=k)
    nominal = evaluate_params(agent.learner, scenario, agent.params, agent.obs_norm)
    for k in ("steps", "escaped", "crashed", "truncated"):
        assert (o[k] == nominal[k]).all(), k
    assert np.max(np.abs(o["evasion_distance_m"] - nominal["evasion_distance_m"])) < 1e-6
    assert np.max(np.abs(o["residual_velocity_mps"] - nominal["residual_velocity_mps"])) < 1e-7
    rows = r["rows"]
    assert np.allclose(rows["range_m"], 2000.0, rtol=0, atol=1e-6) and (rows["nav_ratio"] == 5.0).all()
    assert (rows["pfv_lag_s"] == 0.0).all() and (rows["obs_noise_std"] == 0.0).all()


def _markdown_table(text: str) -> tuple[str, list[str], list[list[str]]]:
    """A one-table Markdown file: its title line, the header's cells and each row's cells."""
    lines = [ln for ln in text.splitlines() if ln.strip()]
    cells = [[c.strip() for c in ln.strip().strip("|").split("|")] for ln in lines[1:]]
    assert lines[0].startswith("### ") and set(lines[2]) <= {"|", "-"}, lines[:3]
    return lines[0], cells[0], cells[2:]


def _check_summary_files(out, title_words: str):
    """robustness_summary.{csv,md} against robustness.csv, the engagements they summarise: counts,
    the Wilson 95% interval, the residual velocity over escapes and the evasion distance over all,
    recomputed here from the rows (the CSV to full precision, the Markdown to its 6 digits)."""
    with open(out / "robustness.csv") as f:
        eng = list(csv.DictReader(f))
    esc, crash, trunc = (np.array([r[k] == "True" for r in eng]) for k in ("escaped", "crashed", "truncated"))
    v = np.array([float(r["residual_velocity_mps"]) for r in eng])[esc]
    d = np.array([float(r["evasion_distance_m"]) for r in eng])
    n, k = len(eng), int(esc.sum())
    z = 1.959963984540054  # the normal distribution's 97.5% quantile
    centre, half = (k / n + z * z / (2 * n)), z * math.sqrt(k / n * (1 - k / n) / n + z * z / (4 * n * n))
    pct = lambda a, q: float(np.percentile(a, q)) if a.size else math.nan  # noqa: E731
    hand = {"engagements": n, "escapes": k, "escape_rate": k / n,
            "escape_rate_ci95_low": max(0.0, (centre - half) / (1 + z * z / n)),
            "escape_rate_ci95_high": min(1.0, (centre + half) / (1 + z * z / n)),
            "captures": int((~esc & ~crash).sum()), "crashes": int(crash.sum()), "truncated": int(trunc.sum()),
            "residual_velocity_mean_mps": float(v.mean()) if v.size else math.nan,
            "residual_velocity_median_mps": pct(v, 50), "residual_velocity_p10_mps": pct(v, 10),
            "residual_velocity_p90_mps": pct(v, 90), "evasion_distance_min_m": float(d.min()),
            "evasion_distance_p10_m": pct(d, 10), "evasion_distance_median_m": pct(d, 50),
            "evasion_distance_p90_m": pct(d, 90)}
    assert hand["escapes"] + hand["captures"] + hand["crashes"] == n
    with open(out / "robustness_summary.csv") as f:
        table = list(csv.reader(f))
    title, header, md_rows = _markdown_table((out / "robustness_summary.md").read_text())
    assert table[0] == header == ["quantity", "value"] and title_words in title
    assert [r[0] for r in table[1:]] == [r[0] for r in md_rows] == list(hand)
    for (key, full), (_, shown) in zip(table[1:], md_rows):
        if isinstance(hand[key], int):
            assert int(full) == int(shown) == hand[key], key
        elif math.isnan(hand[key]):
            assert math.isnan(float(full)) and math.isnan(float(shown)), key
        else:
            assert float(full) == pytest.approx(hand[key], rel=1e-12, abs=1e-12), key
            assert float(shown) == pytest.approx(hand[key], rel=5e-6), key


def test_same_seed_same_csv_and_summary(agent, tmp_path):
    a = rb.robustness(agent, tmp_path / "a", N_SAMPLES, seed=4)
    b = rb.robustness(agent, tmp_path / "b", N_SAMPLES, seed=4)
    c = rb.robustness(agent, tmp_path / "c", N_SAMPLES, seed=5)
    text = (tmp_path / "a" / "robustness.csv").read_text()
    assert text == (tmp_path / "b" / "robustness.csv").read_text()
    assert text != (tmp_path / "c" / "robustness.csv").read_text()
    lines = text.splitlines()
    assert lines[0].split(",") == list(rb.COLUMNS) and len(lines) == N_SAMPLES + 1
    _check_summary_files(tmp_path / "a", f"{N_SAMPLES} engagements, seed 4")
    s = a["summary"]
    assert s == b["summary"] and s["engagements"] == N_SAMPLES
    assert s["escapes"] + s["captures"] + s["crashes"] == N_SAMPLES
    # The drawn inputs are inside the domain and vary; the rows are the ones the summary counts.
    rows = a["rows"]
    assert ((rows["nav_ratio"] >= 3.0) & (rows["nav_ratio"] <= 6.0)).all() and np.ptp(rows["range_m"]) > 100.0
    assert int(np.sum(rows["escaped"])) == s["escapes"]
    assert c["summary"] != s


def test_summary_statistics_are_over_escapes():
    o = {"escaped": np.array([True, True, False, True]), "crashed": np.array([False, False, True, False]),
         "truncated": np.zeros(4, bool), "residual_velocity_mps": np.array([40.0, 50.0, 99.0, 60.0]),
         "evasion_distance_m": np.array([31.0, 40.0, 35.0, 50.0])}
    s = rb.summarize(o)
    assert s["escape_rate"] == 0.75 and s["crashes"] == 1 and s["captures"] == 0
    assert s["residual_velocity_mean_mps"] == 50.0 and s["residual_velocity_median_mps"] == 50.0
    assert s["evasion_distance_min_m"] == 31.0
    lo, hi = rb.wilson_interval(3, 4)
    assert lo == pytest.approx(0.30064, abs=1e-4) and hi == pytest.approx(0.95441, abs=1e-4)


def test_grid_heatmap_and_nominal_centre(agent, scenario, tmp_path):
    """A 3x3 grid over the domain's range and aspect: its centre is the nominal engagement."""
    g = rb.robustness_grid(agent, tmp_path, (3, 3))
    assert (tmp_path / "heatmap.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert len((tmp_path / "robustness_grid.csv").read_text().splitlines()) == 10
    np.testing.assert_allclose(g["ranges_m"], [1500.0, 2000.0, 2500.0])
    rows = g["rows"]
    np.testing.assert_allclose(rows["range_m"].reshape(3, 3)[:, 1], [1500.0, 2000.0, 2500.0], atol=1e-6)
    np.testing.assert_allclose(rows["aspect_deg"].reshape(3, 3)[1], [-30.0, 0.0, 30.0], atol=1e-12)
    nominal = evaluate_params(agent.learner, scenario, agent.params, agent.obs_norm)
    assert g["outcomes"]["steps"][4] == nominal["steps"]
    assert abs(g["outcomes"]["evasion_distance_m"][4] - nominal["evasion_distance_m"]) < 1e-6
    assert (rows["nav_ratio"] == 5.0).all() and (rows["obs_noise_std"] == 0.0).all() and (rows["pfv_lag_s"] == 0.0).all()


def test_compare_robustness_writes_one_row_per_agent(agent, tmp_path):
    result = rb.compare_robustness(tmp_path, {"paper": agent, "same again": agent}, N_SAMPLES, seed=4)
    rows = result["rows"]
    assert [r["label"] for r in rows] == ["paper", "same again"]
    assert rows[0]["escape_rate"] == rows[1]["escape_rate"] and rows[0]["trained_over"] == "nominal"
    md = (tmp_path / "robustness_compare.md").read_text()
    assert "paper" in md and "same again" in md
    assert (tmp_path / "same_again" / "robustness.csv").exists()
    header = (tmp_path / "robustness_compare.csv").read_text().splitlines()[0].split(",")
    assert header == list(rb.COMPARE_KEYS)


def test_randomized_run_loads_and_needs_its_domain(agent, scenario, tmp_path):
    """A checkpoint of the randomised environment loads with its randomization.json; without it,
    the structure does not fit and the error says so."""
    env = EscapeEnv(domain=Domain())
    learner = PPO(agent.learner.config, env)
    schedule = LRSchedule(jnp.float32(1e-3), jnp.float32(2.0))
    ts = learner.init(jax.random.PRNGKey(0), env.default_params(scenario), schedule)
    ckpt.save(tmp_path / ckpt.FILENAME, ts, agent.meta)
    with pytest.raises(ckpt.CheckpointError, match="different structure"):
        load_agent(tmp_path)
    write_run_domain(tmp_path, Domain())
    loaded = load_agent(tmp_path)
    assert loaded.domain == Domain() and loaded.learner.env == EscapeEnv()
    for a, b in zip(jax.tree_util.tree_leaves(loaded.params), jax.tree_util.tree_leaves(ts.params)):
        np.testing.assert_array_equal(a, b)
    # A refined randomised agent (evade refine, refine-robust) keeps its domain: it loads as one.
    from evade.experiments.refine import save_refined

    save_refined(tmp_path / "refined", loaded, loaded.params["actor"], {"method": "test"})
    refined = load_agent(tmp_path / "refined")
    assert refined.domain == Domain() and refined.meta["refined"]["method"] == "test"
    for a, b in zip(jax.tree_util.tree_leaves(refined.params), jax.tree_util.tree_leaves(ts.params)):
        np.testing.assert_array_equal(a, b)
    (tmp_path / DOMAIN_FILENAME).write_text("{not json")
    with pytest.raises(ckpt.CheckpointError, match="randomisation domain"):
        load_agent(tmp_path)


# --- the command line -------------------------------------------------------------------------------

def test_cli_robustness_json(agent, tmp_path, capsys):
    import json

    out = tmp_path / "rob"
    assert main(["robustness", "--agent", str(agent.path.parent), "--samples", str(N_SAMPLES), "--seed", "4",
                 "--out", str(out), "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["summary"]["engagements"] == N_SAMPLES and len(data["files"]) == 3
    assert (out / "robustness.csv").exists() and (out / "robustness_summary.csv").exists()


@pytest.mark.parametrize("argv, needle", [
    (["--samples", "0"], "--samples 0 must be >= 1"),
    (["--grid", "--grid-shape", "1x5"], "need at least 2 ranges"),
    (["--grid", "--grid-shape", "big"], "expected RANGESxASPECTS"),
])
def test_cli_robustness_errors(agent, tmp_path, capsys, argv, needle):
    assert main(["robustness", "--agent", str(agent.path.parent), "--out", str(tmp_path), *argv]) == 2
    err = capsys.readouterr().err
    assert needle in err and err.startswith("evade: error:")


def test_cli_robustness_agent_errors(agent, tmp_path, capsys):
    assert main(["robustness", "--agent", str(tmp_path / "nothing")]) == 2
    assert "no such run directory" in capsys.readouterr().err
    a = str(agent.path.parent)
    assert main(["robustness", "--agent", f"x={a}", "--agent", f"x={a}"]) == 2
    assert "given twice" in capsys.readouterr().err
    assert main(["robustness", "--agent", f"x={a}", "--agent", a]) == 2
    assert "LABEL=PATH" in capsys.readouterr().err
    assert main(["robustness", "--agent", f"x={a}", "--agent", f"y={a}", "--grid"]) == 2
    assert "--grid flies one agent" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:  # argparse: --samples and --grid exclude each other
        main(["robustness", "--agent", a, "--grid", "--samples", "4"])
    assert exc.value.code == 2


def test_cli_train_resume_must_match_randomize(agent, tmp_path, capsys):
    run = tmp_path / "run"
    run.mkdir()
    ckpt.save(run / ckpt.FILENAME, {"x": np.zeros(1)}, agent.meta)
    argv = ["train", "ppo", "--arch", "16,16", "--steps", "16", "--num-envs", "2", "--rollout-steps", "8",
            "--out", str(run), "--resume"]
    assert main(argv + ["--randomize"]) == 2
    assert "trained without --randomize" in capsys.readouterr().err
    write_run_domain(run, Domain())
    assert main(argv) == 2
    assert "trained with --randomize" in capsys.readouterr().err
