"""The Gymnasium face of the environment, so the ecosystem (Stable-Baselines3, CleanRL) can use it.

`gymnasium.make("evade/Escape-v0")` (registered by `import evade`) gives `EscapeGymEnv`, one
environment stepped from Python through the compiled core; `EscapeVectorEnv` steps a whole batch in
one compiled call. Actions outside [-1, 1] are clipped, as Gymnasium users expect; NaN or infinite
actions raise ValueError. `render_mode="rgb_array"` draws the engagement so far (`EscapeGymEnv.render`).
"""

from __future__ import annotations

import functools

import gymnasium
import jax
import jax.numpy as jnp
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv

from evade.engagement.config import ScenarioConfig
from evade.engagement.scenario import Scenario, build_scenario
from evade.environment.env import ACTION_SIZE, OBS_SIZE, EscapeEnv, RewardParams
from evade.environment.randomize import RandomizationParams
from evade.environment.virtual import VirtualConfig
from evade.physics import frames

ENV_ID = "evade/Escape-v0"

_BOOL_KEYS = {"escaped", "crashed", "truncated", "prospective_escaped", "prospective_crashed",
              "prospective_truncated"}
_INT_KEYS = {"steps", "prospective_steps"}


OBS_BOUND = np.array([100.0] * 3 + [50.0] * 3 + [1.0] * 2, np.float32)
"""Bounds of the scaled observation: relative position / 2000 m (100 is 200 km, beyond any 60 s
engagement here), relative velocity / 200 m/s (50 is 10 km/s), and the commands / their limits."""


def _observation_space() -> spaces.Box:
    return spaces.Box(-OBS_BOUND, OBS_BOUND, (OBS_SIZE,), np.float32)


def _action_space() -> spaces.Box:
    return spaces.Box(-1.0, 1.0, (ACTION_SIZE,), np.float32)


def _check_action(action, shape) -> np.ndarray:
    a = np.asarray(action, dtype=np.float64)
    if a.shape != shape:
        raise ValueError(f"action has shape {a.shape}, expected {shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"action must be finite, got {a.tolist()} (NaN or infinite entries)")
    return np.clip(a, -1.0, 1.0)


def _python_info(info: dict) -> dict:
    out = {}
    info = jax.device_get({k: v for k, v in info.items() if k != "final_observation"})  # one transfer
    for k, v in info.items():
        v = np.asarray(v)
        out[k] = bool(v) if k in _BOOL_KEYS else int(v) if k in _INT_KEYS else float(v)
    return out


@functools.lru_cache(maxsize=None)
def _compiled(core: EscapeEnv, lookahead: bool, batched: bool):
    """(reset, step) compiled once per environment configuration and shared by every instance (an
    SB3 DummyVecEnv of 64 environments compiles once, not 64 times). Without lookahead (R_pv weighted
    0) the step's refresh flag is statically off and the virtual engagement is not compiled."""
    step = core.step_autoreset if batched else core.step
    if not lookahead:
        step = functools.partial(lambda f, key, state, action, params, refresh: f(key, state, action, params, False), step)
    if batched:
        return core.reset_batch, jax.jit(jax.vmap(step, in_axes=(0, 0, 0, None, None)))
    return jax.jit(core.reset), jax.jit(step)


class _Base:
    def _setup(self, scenario, virtual, reward, randomization):
        if scenario is None:
            scenario = build_scenario()
        elif isinstance(scenario, ScenarioConfig):
            scenario = build_scenario(scenario)
        elif not isinstance(scenario, Scenario):
            raise TypeError(f"scenario must be a Scenario or ScenarioConfig, got {type(scenario).__name__}")
        self.scenario = scenario
        self.core = EscapeEnv(virtual)
        self.params = self.core.default_params(scenario, reward, randomization)
        # With R_pv weighted 0 the virtual engagement is never flown (its outcome still is in info,
        # as the one of the initial state).
        self._lookahead = float(self.params.reward.pv_weight) != 0.0


RENDER_MODES = ["rgb_array"]
RENDER_SIZE_IN = (6.4, 4.8)
RENDER_DPI = 100
"""A rendered frame is 640 x 480 pixels."""


class EscapeGymEnv(_Base, gymnasium.Env):
    """One escape-and-pursuit engagement per episode, stepped from Python. With
    `render_mode="rgb_array"`, `render()` draws both tracks so far, downrange against height in the
    launch frame."""

    metadata = {"render_modes": RENDER_MODES, "render_fps": 1.0 / ScenarioConfig().simulation.dt_s}
    """render_fps: one frame a step is real time, 1/dt of the default scenario (an instance's, of its
    own)."""

    def __init__(self, scenario: Scenario | ScenarioConfig | None = None, virtual: VirtualConfig | None = None,
                 reward: RewardParams | None = None, randomization: RandomizationParams | None = None,
                 render_mode: str | None = None):
        if render_mode is not None and render_mode not in RENDER_MODES:
            raise ValueError(f"render_mode {render_mode!r} is not supported: use None or one of {RENDER_MODES}")
        self.render_mode = render_mode
        self._setup(scenario, virtual, reward, randomization)
        self.metadata = {**self.metadata, "render_fps": 1.0 / self.scenario.config.simulation.dt_s}
        self.observation_space = _observation_space()
        self.action_space = _action_space()
        self._reset, self._step = _compiled(self.core, self._lookahead, False)
        self._key = jax.random.PRNGKey(0)  # unused by the deterministic dynamics
        self._state = None
        self._done = False
        self._t = 0
        self._track = []  # (2, 3) geocentric positions of EFV and PFV at each step, when rendering
        self._figure = None

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        key = jax.random.PRNGKey(int(self.np_random.integers(0, 2**31 - 1)))
        obs, self._state = self._reset(key, self.params)
        self._t = 0
        self._done = False
        self._track = []
        self._record()
        return np.asarray(obs), {}

    def step(self, action):
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        if self._done:
            raise RuntimeError("the episode has ended: call reset()")
        a = _check_action(action, (ACTION_SIZE,))
        self._t += 1
        refresh = jnp.asarray(self.core.refresh_due(self._t))
        obs, self._state, reward, terminated, truncated, info = self._step(
            self._key, self._state, jnp.asarray(a), self.params, refresh
        )
        obs, reward, terminated, truncated = jax.device_get((obs, reward, terminated, truncated))
        self._done = bool(terminated) or bool(truncated)
        self._record()
        return np.asarray(obs), float(reward), bool(terminated), bool(truncated), _python_info(info)

    def _record(self):
        """Keep the positions for `render` (only when rendering: a transfer a step otherwise saved)."""
        if self.render_mode is not None:
            e = self._state.engagement
            self._track.append(np.stack(jax.device_get((e.r_e, e.r_p))))

    def render(self) -> np.ndarray | None:
        """The engagement so far as an (H, W, 3) uint8 frame: both tracks, downrange x_L against height
        y_L from the launch-frame origin, the current positions marked; None without a render mode."""
        if self.render_mode is None:
            return None
        if self._state is None:
            raise RuntimeError("call reset() before render()")
        # matplotlib only here, so that importing or stepping the env never loads it.
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure

        if self._figure is None:
            self._figure = Figure(figsize=RENDER_SIZE_IN, dpi=RENDER_DPI)
            FigureCanvasAgg(self._figure)
        fig = self._figure
        fig.clear()
        ax = fig.add_subplot()
        axes = np.asarray(self.params.engagement.launch_axes)
        origin = float(self.params.engagement.earth_radius_m) * axes[:, 1]
        track = np.stack(self._track)  # (T, 2, 3)
        launch = np.asarray(frames.to_launch_axes(axes, np.moveaxis(track - origin, -1, 0)))  # (3, T, 2)
        for k, (label, color) in enumerate((("EFV (escape)", "tab:blue"), ("PFV (pursuit, PN)", "tab:red"))):
            ax.plot(launch[0, :, k], launch[1, :, k], color=color, label=label)
            ax.plot(launch[0, -1, k], launch[1, -1, k], "o", color=color)
        distance = np.linalg.norm(track[-1, 0] - track[-1, 1])
        ax.set_title(f"t = {self._t * self.scenario.config.simulation.dt_s:.2f} s, distance {distance:.1f} m")
        ax.set_xlabel("downrange x_L (m)")
        ax.set_ylabel("height y_L (m)")
        ax.grid(alpha=0.3)
        ax.legend(loc="lower right")
        fig.canvas.draw()
        return np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()

    def close(self):
        self._figure = None
        super().close()


class EscapeVectorEnv(_Base, VectorEnv):
    """num_envs engagements stepped together in one compiled call, auto-resetting in the same step
    (the final observation and info of an ended episode are in infos["final_obs"] and
    infos["final_info"])."""

    metadata = {"render_modes": [], "autoreset_mode": AutoresetMode.SAME_STEP}

    def __init__(self, num_envs: int, scenario: Scenario | ScenarioConfig | None = None,
                 virtual: VirtualConfig | None = None, reward: RewardParams | None = None,
                 randomization: RandomizationParams | None = None, seed: int = 0):
        if not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(f"num_envs = {num_envs!r} must be a positive integer")
        self._setup(scenario, virtual, reward, randomization)
        self.num_envs = num_envs
        self.single_observation_space = _observation_space()
        self.single_action_space = _action_space()
        self.observation_space = gymnasium.vector.utils.batch_space(self.single_observation_space, num_envs)
        self.action_space = gymnasium.vector.utils.batch_space(self.single_action_space, num_envs)
        self._reset, self._step = _compiled(self.core, self._lookahead, True)
        self._key = jax.random.PRNGKey(seed)
        self._state = None
        self._t = 0

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self._key = jax.random.PRNGKey(seed)
        self._key, sub = jax.random.split(self._key)
        obs, self._state = self._reset(jax.random.split(sub, self.num_envs), self.params)
        self._t = 0
        return np.asarray(obs), {}

    def step(self, actions):
        if self._state is None:
            raise RuntimeError("call reset() before step()")
        a = _check_action(actions, (self.num_envs, ACTION_SIZE))
        self._t += 1
        self._key, sub = jax.random.split(self._key)
        refresh = jnp.asarray(self.core.refresh_due(self._t))
        obs, self._state, reward, terminated, truncated, info = self._step(
            jax.random.split(sub, self.num_envs), self._state, jnp.asarray(a), self.params, refresh
        )
        terminated, truncated = np.asarray(terminated), np.asarray(truncated)
        infos = {k: np.asarray(v) for k, v in info.items() if k != "final_observation"}
        done = terminated | truncated
        if done.any():
            # Same-step auto-reset: the ended episodes' last observation and outcome. The top-level
            # infos are this step's (for an ended environment, also its final outcome).
            infos["final_obs"] = np.asarray(info["final_observation"])
            infos["_final_obs"] = done
            infos["final_info"] = {k: v for k, v in infos.items() if not k.startswith(("final_", "_final"))}
            infos["_final_info"] = done
        return np.asarray(obs), np.asarray(reward), terminated, truncated, infos
