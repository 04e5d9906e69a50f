"""The functional learning environment (evade.environment.env / virtual / randomize) against the
scenario page ("The learning interface"), the paper's eqs. 9-13 and the engagement simulator.

Compiles dominate the cost: every episode runs through one jitted scan `roll` of L steps (finished
episodes are held by a select), so all full-episode tests share one compile; parameters are data, so
different reward weights and scenarios reuse it."""

import math

import evade  # noqa: F401  (x64 and the gym registration before any other jax use)

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from evade.engagement import schedule as sch
from evade.engagement import simulate as sim
from evade.engagement.config import ScenarioConfig
from evade.engagement.scenario import build_scenario
from evade.environment import randomize, virtual
from evade.environment.env import (
    INFO_KEYS,
    EscapeEnv,
    final_reward,
    reward_params,
    terminal_reward,
)
from evade.environment.virtual import FULL_RESOLUTION, VirtualConfig
from evade.physics import frames

DT = 0.01
RATE = math.radians(0.01)  # Table 4: 0.01 deg per step
ALPHA0_DEG, HEEL0_DEG = 7.3443, -0.3755  # Table 4, the EFV's commands at t0
L = 1600
"""Length of the compiled episode scan: longer than every engagement flown here (pull-up: 1547 steps)."""
K = 4
"""Schedules are padded to K entries so that `simulate.run` and `rollout` compile once."""

OUTCOME_KEYS = [
    "evasion_distance_m", "cpa_distance_m", "residual_velocity_mps", "cpa_residual_velocity_mps",
    "time_s", "steps", "escaped", "crashed", "truncated", "pursuer_speed_mps",
]
PULL_UP = {"t_s": [0.0], "alpha_deg": [16.0], "heel_deg": [HEEL0_DEG]}
MIXED = {"t_s": [1.0, 5.0, 9.0], "alpha_deg": [14.0, 16.0, 8.0], "heel_deg": [45.0, -30.0, 0.0]}
PUSH_OVER = {"t_s": [0.0], "alpha_deg": [-16.0], "heel_deg": [HEEL0_DEG]}

KEY = jax.random.PRNGKey(0)


def cmd_schedule(d):
    return sch.pad(sch.hold() if d is None else sch.Schedule.from_dict(d).to_jax(DT), K)


def np_tree(tree):
    return jax.tree_util.tree_map(np.asarray, tree)


def take(tree, i):
    return jax.tree_util.tree_map(lambda a: a[i], tree)


def outcome_of(info, prefix=""):
    return sim.Outcome(**{k: info[prefix + k] for k in sim.Outcome._fields})


# --- fixtures: one scenario, one env, one compiled episode ------------------------------------------

@pytest.fixture(scope="module")
def scenario():
    return build_scenario()


@pytest.fixture(scope="module")
def env():
    return EscapeEnv()


@pytest.fixture(scope="module")
def params(env, scenario):
    return env.default_params(scenario)


@pytest.fixture(scope="module")
def reset_fn(env):
    return jax.jit(env.reset)


@pytest.fixture(scope="module")
def step_fn(env):
    return jax.jit(env.step)


def make_roll(env):
    """Fly an episode from `state`: step t (1-based) takes actions[t-1] with refresh[t-1]. A finished
    episode is held (its state and the record no longer change); the record is per step."""

    def roll(params, state, actions, refresh):
        def body(s, x):
            a, r = x
            obs, nxt, reward, term, trunc, info = env.step(KEY, s, a, params, r)
            live = ~s.done
            nxt = jax.tree_util.tree_map(lambda n, o: jnp.where(live, n, o), nxt, s)
            rec = dict(info, obs=obs, reward=reward, terminated=term, truncated_flag=trunc, live=live,
                       state=nxt)
            return nxt, rec

        return jax.lax.scan(body, state, (actions, refresh))

    return roll


@pytest.fixture(scope="module")
def roll(env):
    return jax.jit(make_roll(env))


def default_refresh(env):
    """The Gymnasium face's refresh pattern: agent step t = 1, 2, ... refreshes when refresh_due(t)."""
    return jnp.asarray([bool(env.refresh_due(t)) for t in range(1, L + 1)])


@pytest.fixture(scope="module")
def refresh_default(env):
    return default_refresh(env)


def const_actions(a):
    return jnp.broadcast_to(jnp.asarray(a, jnp.float64), (L, 2))


class Episode:
    """A finished episode's record as numpy, cut at its last step."""

    def __init__(self, final_state, rec):
        rec = np_tree(rec)
        self.n = int(rec["live"].sum())
        assert self.n < L, "the scan is too short for this episode"
        assert bool(final_state.done)
        self.rec = {k: (v[: self.n] if k != "state" else take(v, slice(0, self.n))) for k, v in rec.items()}
        self.final = {k: self.rec[k][-1] for k in INFO_KEYS}
        self.final_state = final_state


def fly(roll, params, reset_fn, actions, refresh):
    _, s0 = reset_fn(KEY, params)
    state, rec = roll(params, s0, actions, refresh)
    return Episode(state, rec)


@pytest.fixture(scope="module")
def hold_episode(roll, params, reset_fn, refresh_default):
    return fly(roll, params, reset_fn, const_actions([0.0, 0.0]), refresh_default)


@pytest.fixture(scope="module")
def pull_episode(roll, params, reset_fn, refresh_default):
    return fly(roll, params, reset_fn, const_actions([1.0, 0.0]), refresh_default)


@pytest.fixture(scope="module")
def sim_hold(scenario):
    return np_tree(sim.run(scenario.params, scenario.initial_state, cmd_schedule(None)))


@pytest.fixture(scope="module")
def sim_pull(scenario):
    return np_tree(sim.run(scenario.params, scenario.initial_state, cmd_schedule(PULL_UP)))


# --- 1. jit, vmap, the observation ---------------------------------------------------------------

def test_reset_observation_shape_dtype_and_scaling(reset_fn, params, scenario):
    obs, state = reset_fn(KEY, params)
    obs = np.asarray(obs)
    assert obs.shape == (8,) and obs.dtype == np.float32
    delta = obs[0:3].astype(np.float64) * 2000.0
    w = obs[3:6].astype(np.float64) * 200.0
    # Table 4: the initial distance is 2000 m.
    assert np.linalg.norm(delta) == pytest.approx(2000.0, rel=1e-6)
    # Scenario page: eps0 = 12.7658 deg (LOS elevation in launch axes) and the EFV in the x_L-y_L plane.
    assert math.degrees(math.atan2(delta[1], math.hypot(delta[0], delta[2]))) == pytest.approx(12.7658, abs=1e-4)
    assert abs(delta[2]) < 1e-3
    # Scenario page: the closing speed Vc0 = -Delta.w/|Delta| = 167.211 m/s.
    assert -delta @ w / np.linalg.norm(delta) == pytest.approx(167.211, abs=1e-3)
    # Commands / 16 deg and / 90 deg: Table 4's 7.3443 deg and -0.3755 deg.
    assert obs[6] == pytest.approx(ALPHA0_DEG / 16.0, rel=1e-6)
    assert obs[7] == pytest.approx(HEEL0_DEG / 90.0, rel=1e-6)
    # The state at reset is the calibrated one at step 0.
    assert int(state.engagement.step) == 0 and not bool(state.done)


def test_observation_is_the_launch_axes_relative_state(hold_episode, scenario):
    """Later in an episode the observation is still C^T(r_E - r_P)/2000, C^T(v_E - v_P)/200, a/16deg, g/90deg."""
    axes = np.asarray(scenario.params.launch_axes)
    for i in (0, 500, hold_episode.n - 1):
        s = take(hold_episode.rec["state"].engagement, i)
        expected = np.concatenate([
            axes.T @ (s.r_e - s.r_p) / 2000.0, axes.T @ (s.v_e - s.v_p) / 200.0,
            [s.efv_cmd[0] / math.radians(16.0), s.efv_cmd[1] / math.radians(90.0)],
        ])
        np.testing.assert_allclose(hold_episode.rec["obs"][i], expected, rtol=1e-6, atol=1e-7)


def test_reset_and_step_jit_and_vmap(env, reset_fn, step_fn, params):
    n = 3
    keys = jax.random.split(KEY, n)
    obs_b, state_b = jax.jit(jax.vmap(env.reset, in_axes=(0, None)))(keys, params)
    assert obs_b.shape == (n, 8) and obs_b.dtype == jnp.float32
    actions = jnp.asarray([[1.0, 0.0], [-0.5, 1.0], [0.25, -1.0]])
    vstep = jax.jit(jax.vmap(env.step, in_axes=(0, 0, 0, None, None)))
    out_b = vstep(keys, state_b, actions, params, True)
    assert out_b[0].shape == (n, 8) and out_b[2].shape == (n,)
    for i in range(n):
        obs, state = reset_fn(keys[i], params)
        np.testing.assert_array_equal(obs_b[i], obs)
        out = step_fn(keys[i], state, actions[i], params, True)
        np.testing.assert_array_equal(out_b[0][i], out[0])
        for k in ("evasion_distance_m", "reward_pe", "reward_pv", "prospective_evasion_distance_m"):
            np.testing.assert_allclose(out_b[5][k][i], out[5][k], rtol=1e-12, atol=1e-12, err_msg=k)
        np.testing.assert_allclose(out_b[2][i], out[2], rtol=1e-12, atol=1e-12)
        # The commands moved by the action times the rate limit (0.01 deg/step).
        np.testing.assert_allclose(out[1].engagement.efv_cmd - state.engagement.efv_cmd, actions[i] * RATE,
                                   rtol=1e-9, atol=1e-17)


# --- 2. the zero-action and the pull-up episodes equal the simulator ---------------------------

def test_zero_action_episode_equals_the_simulator(hold_episode, sim_hold):
    assert sorted(INFO_KEYS) == sorted(OUTCOME_KEYS)
    for k in OUTCOME_KEYS:
        assert hold_episode.final[k] == sim_hold._asdict()[k], k
    # The episode ends at the simulator's step count, terminated, not truncated.
    assert hold_episode.n == int(sim_hold.steps)
    assert bool(hold_episode.rec["terminated"][-1]) and not bool(hold_episode.rec["truncated_flag"][-1])
    assert not hold_episode.rec["terminated"][:-1].any()
    # No manoeuvre: captured (scenario page).
    assert hold_episode.final["evasion_distance_m"] < 1.0 and not hold_episode.final["escaped"]


def test_pull_up_action_episode_equals_the_scheduled_simulator(pull_episode, sim_pull):
    for k in OUTCOME_KEYS:
        assert pull_episode.final[k] == sim_pull._asdict()[k], k
    assert pull_episode.n == int(sim_pull.steps)
    cmds = pull_episode.rec["state"].engagement.efv_cmd
    # alpha rises by 0.01 deg per step to its 16 deg limit; heel stays at its initial -0.3755 deg.
    np.testing.assert_allclose(np.degrees(cmds[:100, 0]), ALPHA0_DEG + 0.01 * np.arange(1, 101), rtol=0, atol=1e-9)
    assert np.degrees(cmds[:, 0]).max() == pytest.approx(16.0, abs=1e-12)
    np.testing.assert_allclose(np.degrees(cmds[:, 1]), HEEL0_DEG, rtol=0, atol=1e-12)
    assert pull_episode.final["escaped"] and pull_episode.final["evasion_distance_m"] > 30.0


# --- 3. clipping ---------------------------------------------------------------------------------

def test_actions_are_clipped_in_the_core(step_fn, reset_fn, params):
    _, s0 = reset_fn(KEY, params)
    big, unit = s0, s0
    for _ in range(3):
        ob, big, rb, *_ = step_fn(KEY, big, jnp.asarray([5.0, -7.0]), params, True)
        ou, unit, ru, *_ = step_fn(KEY, unit, jnp.asarray([1.0, -1.0]), params, True)
        np.testing.assert_array_equal(ob, ou)
        assert float(rb) == float(ru)
    for a, b in zip(jax.tree_util.tree_leaves(big), jax.tree_util.tree_leaves(unit)):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_allclose(np.degrees(unit.engagement.efv_cmd), [ALPHA0_DEG + 0.03, HEEL0_DEG - 0.03],
                               rtol=0, atol=1e-9)


@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_commands_stay_in_their_ranges(step_fn, reset_fn, params, sign):
    """From 0.005 deg inside the limits a full action stops at +-16 deg and +-90 deg exactly."""
    _, s0 = reset_fn(KEY, params)
    near = jnp.asarray([sign * math.radians(16.0 - 0.005), sign * math.radians(90.0 - 0.005)])
    s = s0._replace(engagement=s0.engagement._replace(efv_cmd=near))
    for _ in range(2):
        obs, s, *_ = step_fn(KEY, s, jnp.asarray([sign, sign]), params, False)
        cmd = np.degrees(np.asarray(s.engagement.efv_cmd))
        np.testing.assert_allclose(cmd, [sign * 16.0, sign * 90.0], rtol=0, atol=1e-12)
        np.testing.assert_allclose(obs[6:], [sign, sign], rtol=1e-6)


# --- 4. reward terms ---------------------------------------------------------------------------

def _outcome(d, v, crashed=False):
    f = lambda x: jnp.asarray(x, jnp.float64)  # noqa: E731
    return sim.Outcome(f(d), f(d), f(v), f(v), f(10.0), jnp.asarray(1000), jnp.asarray(d > 30 and not crashed),
                       jnp.asarray(crashed), jnp.asarray(False), f(70.0))


@pytest.mark.parametrize("d, v, crashed, expected", [
    (45.0, 90.0, False, 10.0 * 90.0 + 30.0),  # escaped: K_v = 10, K_d = 1
    (30.0, 90.0, False, 30.0),  # d = 30 exactly: not > 30, K_v = 0, K_d = 1
    (30.000001, 90.0, False, 900.0 + 30.0),
    (15.0, 100.0, False, 15.0),  # K_d = 1/2: 15
    (0.5952, 102.5, False, 0.5952),  # captured: K_d 30 = d
    (0.0, 100.0, False, 0.0),
    (45.0, 90.0, True, 0.0),  # a crash counts as a capture: R_f = 0
    (10.0, 90.0, True, 0.0),
])
def test_final_reward_eq_10_11(d, v, crashed, expected):
    r = float(final_reward(reward_params(), _outcome(d, v, crashed), 30.0))
    assert r == pytest.approx(expected, rel=1e-12, abs=1e-12)


@pytest.mark.parametrize("d, v, crashed, expected", [
    (45.0, 90.0, False, 10.0 * 90.0 + 30.0),  # beyond R_c + margin = 31: eq. 10's value
    (31.0, 90.0, False, 10.0 * 90.0 + 30.0),  # on the margin: the speed in full
    (30.0, 90.0, False, 0.9 * 900.0 + 30.0),  # 1 m short (of a 10 m ramp): 90 % of the speed; eq. 10 pays 30 here
    (26.0, 90.0, False, 0.5 * 900.0 + 26.0),  # mid-ramp
    (21.0, 90.0, False, 21.0),  # the ramp's foot: eq. 10's capture value, K_d R_c = d
    (0.5952, 102.5, False, 0.5952),  # the captured plateau as eq. 10
    (45.0, 90.0, True, 0.0),  # a crash
])
def test_margin_reward_is_eq_10_with_a_ramp(d, v, crashed, expected):
    rp = reward_params(final_mode="margin", margin_m=1.0, ramp_m=10.0)
    o = _outcome(d, v, crashed)
    assert float(terminal_reward(rp, o, 30.0)) == pytest.approx(expected, rel=1e-12, abs=1e-12)
    # The paper's mode is eq. 10, whatever the margin settings.
    paper = rp._replace(final_mode=jnp.asarray(0, jnp.int32))
    assert float(terminal_reward(paper, o, 30.0)) == float(final_reward(rp, o, 30.0))


@pytest.mark.parametrize("mode", ["paper", "margin", "lagrange"])
@pytest.mark.parametrize("d, v, crashed, bonus", [
    (45.0, 90.0, False, 1000.0),  # an escape: the bonus on top
    (30.0, 90.0, False, 0.0),  # d = 30 exactly is a capture: no bonus
    (15.0, 100.0, False, 0.0),
    (45.0, 90.0, True, 0.0),  # a crash is no escape
])
def test_the_escape_bonus_is_paid_to_escapes_only(scenario, mode, d, v, crashed, bonus):
    """escape_bonus = B adds B to the terminal reward of an escape in every mode, nothing to a capture
    or a crash; B = 0 is the mode's reward bit for bit. Through a learner's config it reaches the
    reward the learner trains on (common.training_params)."""
    from evade.learners.common import training_params
    from evade.learners.ppo import PPOConfig

    o = _outcome(d, v, crashed)
    plain = reward_params(final_mode=mode, multiplier=0.3)
    with_bonus = reward_params(final_mode=mode, multiplier=0.3, escape_bonus=1000.0)
    assert float(terminal_reward(with_bonus, o, 30.0)) == float(terminal_reward(plain, o, 30.0)) + bonus
    assert float(terminal_reward(plain, o, 30.0)) == float(terminal_reward(plain._replace(
        escape_bonus=jnp.asarray(0.0, jnp.float64)), o, 30.0))
    params = EscapeEnv().default_params(scenario)
    assert float(training_params(params, PPOConfig(escape_bonus=250.0)).reward.escape_bonus) == 250.0
    with pytest.raises(ValueError, match="escape_bonus"):
        reward_params(escape_bonus=-1.0)
    with pytest.raises(ValueError, match="escape_bonus"):
        PPOConfig(escape_bonus=float("inf"))


def test_margin_reward_has_no_cliff_and_peaks_on_the_margin():
    """Eq. 10 jumps by 10 v at R_c; the margin reward moves at most 10 v / ramp per metre, so across
    R_c it changes by ~1e-5 where eq. 10 changes by 900. Along a frontier that trades 1 m/s per metre
    of distance, its maximum is on R_c + margin (an exact penalty)."""
    rp = reward_params(final_mode="margin", margin_m=1.0, ramp_m=10.0)
    below, above = _outcome(30.0 - 1e-6, 90.0), _outcome(30.0 + 1e-6, 90.0)
    assert float(final_reward(rp, above, 30.0)) - float(final_reward(rp, below, 30.0)) == pytest.approx(900.0, rel=1e-6)
    assert abs(float(terminal_reward(rp, above, 30.0)) - float(terminal_reward(rp, below, 30.0))) < 1e-3
    d = np.linspace(20.0, 40.0, 2001)
    r = [float(terminal_reward(rp, _outcome(x, 100.0 - (x - 20.0), False), 30.0)) for x in d]
    assert d[int(np.argmax(r))] == pytest.approx(31.0, abs=1e-9)
    with pytest.raises(ValueError, match="final_mode"):
        reward_params(final_mode="cliff")
    with pytest.raises(ValueError, match="ramp_m"):
        reward_params(final_mode="margin", ramp_m=0.0)


def _theta(axes, s):
    los = frames.line_of_sight(jnp.asarray(axes.T @ (s.r_e - s.r_p)), jnp.asarray(axes.T @ (s.v_e - s.v_p)))
    return math.hypot(float(los.eps_rad), float(los.eta_rad)), los


def test_r_pe_is_the_rate_of_the_los_angle(hold_episode, pull_episode, params, scenario):
    """R_pe(t) = d theta/dt = (eps eps' + eta eta')/theta at t, theta = sqrt(eps^2 + eta^2) of the LOS
    (rad/s), from the analytic LOS rates (eq. 13)."""
    axes = np.asarray(scenario.params.launch_axes)
    rate = lambda l, t: (float(l.eps_rad * l.eps_dot_radps + l.eta_rad * l.eta_dot_radps)) / t  # noqa: E731
    for ep in (hold_episode, pull_episode):
        states = ep.rec["state"].engagement
        for i in (1, 2, 300, 900, ep.n - 30, ep.n - 2, ep.n - 1):
            th_prev, los_prev = _theta(axes, take(states, i - 1))
            th, los = _theta(axes, take(states, i))
            r_pe = ep.rec["reward_pe"][i]
            assert r_pe == pytest.approx(rate(los, th), rel=1e-9, abs=1e-12)
            if i >= ep.n - 2:
                continue  # the pass: the LOS reverses within a step (theta jumps; no smooth rate)
            # Away from the pass it is the rate of theta: the step's difference quotient agrees with
            # the analytic rates averaged over the step's ends (trapezoid: O(dt^2)).
            assert (th - th_prev) / DT == pytest.approx(0.5 * (rate(los_prev, th_prev) + r_pe), rel=1e-3, abs=1e-6)
    # At the pass the difference quotient jumps (the reason R_pe uses the analytic rate): the last
    # step's (theta_n - theta_{n-1})/dt of the no-manoeuvre episode is ~+290 rad/s, R_pe stays small.
    states = hold_episode.rec["state"].engagement
    theta = np.array([_theta(axes, take(states, j))[0] for j in range(hold_episode.n)])
    jump = np.diff(theta) / DT
    i = int(np.argmax(np.abs(jump)))
    assert abs(jump[i]) > 100.0
    assert abs(hold_episode.rec["reward_pe"][i + 1]) < 0.1 * abs(jump[i])


def _phi(rec, i):
    o = sim.Outcome(**{k: rec["prospective_" + k][i] for k in sim.Outcome._fields})
    return float(final_reward(reward_params(), o, 30.0))


def test_r_pv_potential_is_the_change_of_phi(pull_episode, params, env):
    rec = pull_episode.rec
    phi_prev = float(params.initial_potential)
    assert phi_prev == pytest.approx(float(final_reward(params.reward, params.initial_prospective, params.engagement.capture_radius_m)), rel=1e-15)
    checked = 0
    for i in range(pull_episode.n - 1):
        phi = _phi(rec, i)
        if env.refresh_due(i + 1):
            assert rec["reward_pv"][i] == pytest.approx(phi - phi_prev, rel=1e-12, abs=1e-12)
            checked += 1
        else:  # held: the same prospective outcome and potential, R_pv = 0
            assert phi == phi_prev and rec["reward_pv"][i] == 0.0
        phi_prev = phi
    # The last step: Phi is 0 after the end, so R_pv = -Phi(t_{n-1}).
    assert rec["reward_pv"][-1] == pytest.approx(-phi_prev, rel=1e-12)
    assert checked > 100


def test_r_pv_potential_telescopes_over_an_episode(hold_episode, pull_episode, params):
    phi0 = float(params.initial_potential)
    for ep in (hold_episode, pull_episode):
        assert ep.rec["reward_pv"].sum() == pytest.approx(-phi0, rel=1e-9, abs=1e-9)
    # The episode's return: R_f + sum of R_pe - Phi(t0).
    for ep in (hold_episode, pull_episode):
        r_f = float(final_reward(params.reward, outcome_of(ep.final), params.engagement.capture_radius_m))
        assert ep.rec["reward_final"][-1] == pytest.approx(r_f, rel=1e-12)
        assert not ep.rec["reward_final"][:-1].any()
        assert ep.rec["reward"].sum() == pytest.approx(r_f + ep.rec["reward_pe"].sum() - phi0, rel=1e-9)
    # Pull-up escapes: R_f = 10 v + 30 (eq. 10).
    f = pull_episode.final
    assert pull_episode.rec["reward_final"][-1] == pytest.approx(10.0 * f["residual_velocity_mps"] + 30.0, rel=1e-12)


def test_reward_weights_and_modes(roll, env, scenario, reset_fn, pull_episode, refresh_default):
    base = pull_episode.rec
    acts = const_actions([1.0, 0.0])
    for mode in ("potential", "prospective", "none"):
        wf, wpe, wpv = 2.0, 0.5, 3.0
        p = env.default_params(scenario, reward=reward_params(wf, wpe, wpv, pv_mode=mode))
        ep = fly(roll, p, reset_fn, acts, refresh_default)
        rec = ep.rec
        assert ep.n == pull_episode.n
        # The terms do not depend on the weights; R_f and R_pe not on the mode.
        np.testing.assert_array_equal(rec["reward_final"], base["reward_final"])
        np.testing.assert_array_equal(rec["reward_pe"], base["reward_pe"])
        if mode == "potential":
            np.testing.assert_array_equal(rec["reward_pv"], base["reward_pv"])
        elif mode == "prospective":  # R_pv = Phi(t) / 1200, the prospective final reward every step
            phi = np.array([_phi(rec, i) for i in range(ep.n)])
            np.testing.assert_allclose(rec["reward_pv"], phi / 1200.0, rtol=1e-12, atol=0)
            assert (phi > 0).any()
        else:
            assert not rec["reward_pv"].any()
        np.testing.assert_allclose(
            rec["reward"], wf * rec["reward_final"] + wpe * rec["reward_pe"] + wpv * rec["reward_pv"],
            rtol=1e-12, atol=1e-12)
    with pytest.raises(ValueError, match="pv_mode"):
        reward_params(pv_mode="literal")


# --- 5. the virtual engagement --------------------------------------------------------------------

@pytest.fixture(scope="module")
def virtual_states(scenario):
    """Twelve states along each of hold, pull-up, a mixed heel schedule and a push-over (which
    crashes), stacked."""
    out = []
    for d in (None, PULL_UP, MIXED, PUSH_OVER):
        n = int(sim.run(scenario.params, scenario.initial_state, cmd_schedule(d)).steps)
        states = sim.rollout(scenario.params, scenario.initial_state, cmd_schedule(d), L)
        idx = np.linspace(0, n - 3, 12).astype(int)  # rollout[i] is the state at step i + 1
        out.append(take(states, jnp.asarray(idx)))
    return jax.tree_util.tree_map(lambda *a: jnp.concatenate(a), *out)


_PV = jax.jit(jax.vmap(virtual.prospective_outcome, in_axes=(None, None, 0)), static_argnums=1)


@pytest.fixture(scope="module")
def full_resolution(scenario, virtual_states):
    return np_tree(_PV(scenario.params, FULL_RESOLUTION, virtual_states))


@pytest.fixture(scope="module")
def default_virtual(scenario, virtual_states):
    return np_tree(_PV(scenario.params, VirtualConfig(), virtual_states))


def test_full_resolution_is_the_simulator_with_commands_held(scenario, virtual_states, full_resolution):
    runs = np_tree(jax.jit(jax.vmap(sim.run, in_axes=(None, 0, None)))(
        scenario.params, virtual_states, cmd_schedule(None)))
    for k in OUTCOME_KEYS:
        np.testing.assert_array_equal(getattr(full_resolution, k), getattr(runs, k), err_msg=k)
    assert full_resolution.crashed.any() and full_resolution.escaped.any()


def test_default_virtual_engagement_ends_as_the_full_run(default_virtual, full_resolution):
    """Heun at dt (the default) against RK4 at dt: the same end step and verdict from every state (its
    distance and speed errors: test_virtual_error_as_documented_in_virtual_py)."""
    np.testing.assert_array_equal(default_virtual.steps, full_resolution.steps)
    np.testing.assert_array_equal(default_virtual.crashed, full_resolution.crashed)
    np.testing.assert_array_equal(default_virtual.escaped, full_resolution.escaped)


def test_virtual_error_as_documented_in_virtual_py(default_virtual, full_resolution):
    """evade/environment/virtual.py's docstring: "with Heun at the simulation's dt the prospective
    outcome is within 3e-4 m and 2e-5 m/s of the full RK4 run" (measured 2.3e-4 m, 1.1e-5 m/s)."""
    err_d = np.abs(default_virtual.evasion_distance_m - full_resolution.evasion_distance_m)
    err_v = np.abs(default_virtual.residual_velocity_mps - full_resolution.residual_velocity_mps)
    assert err_d.max() < 3e-4 and err_v.max() < 2e-5, (
        f"virtual.py documents Heun's error as < 3e-4 m and < 2e-5 m/s; measured {err_d.max():.3g} m "
        f"and {err_v.max():.3g} m/s over hold, pull-up, mixed and push-over states")


def test_step_multiplier_2_is_worse_than_the_default(scenario, virtual_states, default_virtual, full_resolution):
    coarse = np_tree(_PV(scenario.params, VirtualConfig(step_multiplier=2), virtual_states))
    err = lambda o: np.abs(o.evasion_distance_m - full_resolution.evasion_distance_m).max()  # noqa: E731
    assert err(coarse) > 10.0 * err(default_virtual)


def test_prospective_at_t0_is_the_hold_outcome(env, scenario, params, sim_hold, hold_episode):
    """A policy that holds the commands gets exactly what the virtual engagement predicted at t0."""
    full = np_tree(EscapeEnv(FULL_RESOLUTION).default_params(scenario).initial_prospective)
    for k in OUTCOME_KEYS:
        assert getattr(full, k) == hold_episode.final[k] == getattr(sim_hold, k), k
    # Heun's (the default's) prediction from t0 is within its truncation error of the RK4 run: measured
    # 3.9e-5 m and 1.9e-6 m/s here (from every refreshed state of the episode too: 3.9e-5 m at most),
    # inside virtual.py's documented 3e-4 m and 2e-5 m/s over harder manoeuvres.
    heun = np_tree(params.initial_prospective)
    assert abs(heun.evasion_distance_m - sim_hold.evasion_distance_m) < 1e-4
    assert abs(heun.residual_velocity_mps - sim_hold.residual_velocity_mps) < 5e-6
    assert heun.steps == sim_hold.steps
    # Along the zero-action episode every refreshed prospective outcome predicts the same end.
    rec = hold_episode.rec
    refreshed = [i for i in range(hold_episode.n - 1) if env.refresh_due(i + 1)]
    assert (rec["prospective_steps"][refreshed] == sim_hold.steps).all()
    assert np.abs(rec["prospective_evasion_distance_m"][refreshed] - sim_hold.evasion_distance_m).max() < 1e-4


# --- 6. refresh -----------------------------------------------------------------------------------

def test_refresh_false_holds_the_prospective_outcome(step_fn, reset_fn, params):
    _, s0 = reset_fn(KEY, params)
    a = jnp.asarray([1.0, 0.5])
    _, held, _, _, _, info = step_fn(KEY, s0, a, params, False)
    assert float(info["reward_pv"]) == 0.0
    assert float(held.potential) == float(s0.potential)
    for k in sim.Outcome._fields:
        assert info["prospective_" + k] == getattr(s0.prospective, k), k
        assert getattr(held.prospective, k) == getattr(s0.prospective, k), k
    _, fresh, _, _, _, info = step_fn(KEY, s0, a, params, True)
    # Refreshed after the commands moved: a new prospective outcome, R_pv its change of Phi.
    assert float(info["prospective_evasion_distance_m"]) != float(s0.prospective.evasion_distance_m)
    assert float(info["reward_pv"]) == pytest.approx(float(fresh.potential - s0.potential), rel=1e-12)
    assert float(info["reward_pv"]) != 0.0


@pytest.mark.parametrize("every", [1, 3, 10])
def test_refresh_due(every):
    e = EscapeEnv(VirtualConfig(refresh_every=every))
    due = jax.jit(e.refresh_due)
    for t in range(0, 31):
        assert bool(e.refresh_due(t)) == (t % every == 0)
        assert bool(due(jnp.asarray(t))) == (t % every == 0)


# --- 7. parameters are data -------------------------------------------------------------------------

def test_vmap_over_params_equals_single_runs(roll, env, scenario, params, reset_fn, hold_episode, refresh_default):
    nav4 = build_scenario(ScenarioConfig().replace(pfv={"nav_ratio": 4.0}))
    p2 = env.default_params(nav4, reward=reward_params(2.0, 0.5, 3.0))
    single = fly(roll, p2, reset_fn, const_actions([0.0, 0.0]), refresh_default)
    both = jax.tree_util.tree_map(lambda *a: jnp.stack(a), params, p2)
    _, s0 = jax.vmap(reset_fn, in_axes=(None, 0))(KEY, both)
    acts = const_actions([0.0, 0.0])
    final, rec = jax.jit(jax.vmap(make_roll(env), in_axes=(0, 0, None, None)))(both, s0, acts, refresh_default)
    for i, ep in enumerate((hold_episode, single)):
        batched = Episode(take(final, i), take(rec, i))
        assert batched.n == ep.n
        for k in OUTCOME_KEYS:
            assert batched.final[k] == pytest.approx(ep.final[k], rel=1e-12, abs=1e-12), (i, k)
        np.testing.assert_allclose(batched.rec["reward"], ep.rec["reward"], rtol=1e-9, atol=1e-9)
    # The two differ: another navigation ratio flies another engagement.
    assert single.n != hold_episode.n or single.final["evasion_distance_m"] != hold_episode.final["evasion_distance_m"]


# --- 8. auto-reset ----------------------------------------------------------------------------------

def test_step_autoreset(env, reset_fn, params, hold_episode):
    auto = jax.jit(env.step_autoreset)
    obs_reset, _ = reset_fn(KEY, params)
    # The state one step before the end of the zero-action episode.
    last_live = take(hold_episode.rec["state"], hold_episode.n - 2)
    last_live = jax.tree_util.tree_map(jnp.asarray, last_live)
    obs, nxt, reward, term, trunc, info = auto(KEY, last_live, jnp.zeros(2), params, True)
    assert bool(term) and not bool(trunc)
    np.testing.assert_array_equal(obs, obs_reset)
    assert int(nxt.engagement.step) == 0 and not bool(nxt.done)
    np.testing.assert_array_equal(info["final_observation"], hold_episode.rec["obs"][-1])
    assert float(info["evasion_distance_m"]) == hold_episode.final["evasion_distance_m"]
    assert float(reward) == pytest.approx(float(hold_episode.rec["reward"][-1]), rel=1e-12)
    # A step that does not end the episode is an ordinary step.
    s_mid = jax.tree_util.tree_map(jnp.asarray, take(hold_episode.rec["state"], 100))
    obs, nxt, *_, info = auto(KEY, s_mid, jnp.zeros(2), params, True)
    np.testing.assert_array_equal(obs, hold_episode.rec["obs"][101])
    np.testing.assert_array_equal(info["final_observation"], obs)
    assert int(nxt.engagement.step) == 102


# --- 9. randomisation --------------------------------------------------------------------------------

def test_randomisation_off_by_default(reset_fn, params, scenario):
    assert not bool(params.randomization.enabled)
    for key in (KEY, jax.random.PRNGKey(7)):
        _, state = reset_fn(key, params)
        for a, b in zip(state.engagement, scenario.initial_state):
            np.testing.assert_array_equal(a, b)


BOUNDS = dict(range_delta_m=(-500.0, 300.0), aspect_deg=(-30.0, 30.0), heading_deg=(-10.0, 10.0),
              efv_speed_delta_mps=(-5.0, 8.0), pfv_speed_delta_mps=(-3.0, 2.0))


@pytest.fixture(scope="module")
def vreset(env):
    return jax.jit(jax.vmap(env.reset, in_axes=(0, None)))


def test_randomisation_draws_are_seeded_and_bounded(env, scenario, vreset, reset_fn):
    p = env.default_params(scenario, randomization=randomize.ranges(**BOUNDS))
    keys = jax.random.split(jax.random.PRNGKey(3), 64)
    obs, st = vreset(keys, p)
    obs2, st2 = vreset(keys, p)
    for a, b in zip(jax.tree_util.tree_leaves(st), jax.tree_util.tree_leaves(st2)):
        np.testing.assert_array_equal(a, b)
    e = np_tree(st.engagement)
    d = np.linalg.norm(e.r_e - e.r_p, axis=1)
    assert (d >= 2000.0 - 500.0 - 1e-9).all() and (d <= 2000.0 + 300.0 + 1e-9).all()
    assert d.std() > 100.0  # it does vary
    v0e, v0p = np.linalg.norm(scenario.initial_state.v_e), np.linalg.norm(scenario.initial_state.v_p)
    ve, vp = np.linalg.norm(e.v_e, axis=1), np.linalg.norm(e.v_p, axis=1)
    assert (ve >= v0e - 5 - 1e-9).all() and (ve <= v0e + 8 + 1e-9).all() and np.ptp(ve) > 5
    assert (vp >= v0p - 3 - 1e-9).all() and (vp <= v0p + 2 + 1e-9).all() and np.ptp(vp) > 2
    # Yaw angle of the LOS: the aspect (the calibrated EFV is in the x_L-y_L plane, eta = 0).
    axes = np.asarray(scenario.params.launch_axes)
    rel = (e.r_e - e.r_p) @ axes
    eta = np.degrees(np.arctan2(-rel[:, 2], rel[:, 0]))
    assert (np.abs(eta) <= 30.0 + 1e-9).all() and np.ptp(eta) > 20
    # The observation is the drawn state's; different keys give different draws.
    np.testing.assert_allclose(np.linalg.norm(np.asarray(obs[:, 0:3], np.float64), axis=1) * 2000.0, d, rtol=1e-6)
    assert len({tuple(np.round(r, 6)) for r in e.r_e}) == 64
    _, a = reset_fn(jax.random.PRNGKey(1), p)
    _, b = reset_fn(jax.random.PRNGKey(2), p)
    assert not np.array_equal(a.engagement.r_e, b.engagement.r_e)
    # The commands and the step are the calibrated state's.
    np.testing.assert_array_equal(e.efv_cmd, np.broadcast_to(scenario.initial_state.efv_cmd, e.efv_cmd.shape))
    assert (e.step == 0).all()


def test_aspect_rotates_about_the_vertical_keeping_the_range(env, scenario, reset_fn):
    axes = np.asarray(scenario.params.launch_axes)
    base = scenario.initial_state
    rel0 = axes.T @ np.asarray(base.r_e - base.r_p)
    p = env.default_params(scenario, randomization=randomize.ranges(aspect_deg=(20.0, 20.0)))
    _, s = reset_fn(KEY, p)
    rel = axes.T @ np.asarray(s.engagement.r_e - s.engagement.r_p)
    assert np.linalg.norm(rel) == pytest.approx(2000.0, rel=1e-12)
    assert rel[1] == pytest.approx(rel0[1], rel=1e-12)  # height difference kept
    assert math.hypot(rel[0], rel[2]) == pytest.approx(math.hypot(rel0[0], rel0[2]), rel=1e-12)
    assert math.degrees(math.atan2(-rel[2], rel[0])) == pytest.approx(20.0, abs=1e-6)
    np.testing.assert_array_equal(s.engagement.r_p, base.r_p)
    # The EFV's velocity rotates with the position (heading 0), keeping its speed and climb.
    v = axes.T @ np.asarray(s.engagement.v_e)
    v0 = axes.T @ np.asarray(base.v_e)
    assert np.linalg.norm(v) == pytest.approx(np.linalg.norm(v0), rel=1e-12)
    assert v[1] == pytest.approx(v0[1], rel=1e-12)
    # A fixed range change: exactly 2000 + 100 m.
    p = env.default_params(scenario, randomization=randomize.ranges(range_delta_m=(100.0, 100.0)))
    _, s = reset_fn(KEY, p)
    assert float(jnp.linalg.norm(s.engagement.r_e - s.engagement.r_p)) == pytest.approx(2100.0, rel=1e-12)


@pytest.mark.parametrize("bounds, name", [
    ({"range_m": (0.0, 1.0)}, "range_m"),
    ({"aspect_deg": (10.0, -10.0)}, "aspect_deg"),
    ({"efv_speed_delta_mps": (1.0, 0.0)}, "efv_speed_delta_mps"),
])
def test_randomisation_errors_name_the_field(bounds, name):
    with pytest.raises(ValueError, match=name):
        randomize.ranges(**bounds)


# --- 10. VirtualConfig validation ------------------------------------------------------------------

@pytest.mark.parametrize("kwargs, name", [
    ({"integrator": "euler"}, "integrator"),
    ({"step_multiplier": 0}, "step_multiplier"),
    ({"step_multiplier": 1.5}, "step_multiplier"),
    ({"refresh_every": 0}, "refresh_every"),
    ({"tgo_fraction": 0.0}, "tgo_fraction"),
])
def test_virtual_config_validation(kwargs, name):
    with pytest.raises(ValueError, match=name):
        VirtualConfig(**kwargs)
