"""Open-loop command schedules: piecewise-constant targets of the EFV's commands.

A JSON file {"t_s": [...], "alpha_deg": [...], "heel_deg": [...]}. At step i (t = i dt, the start of
the step) the latest target whose switch time is <= t is active; the commands move toward it by at
most the rate limit. Before the first switch the commands hold their initial values.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple, Sequence

import jax.numpy as jnp
import numpy as np

from evade.engagement.config import shown_number

_NEVER = np.iinfo(np.int32).max
"""Switch step of a padding entry: never active."""

_SWITCH_TOLERANCE = 1e-6
"""A switch time within this many steps above a step boundary counts as that step (t_s = 0.3 with
dt = 0.01 is step 30, although 0.3/0.01 = 30.000000000000004 in floating point)."""


class ScheduleError(ValueError):
    """A schedule is malformed; the message names the entry."""


MAX_T_S = 86_400.0
"""The latest switch time a schedule may hold: a day (flights last seconds; the switch step must fit
int32 at any step size)."""


class CommandSchedule(NamedTuple):
    """A schedule as JAX data: switch step, alpha and heel target (rad) of each entry, sorted by
    switch step. Schedules of different lengths stack after `pad`."""

    switch_step: jnp.ndarray  # (K,) int32
    alpha_rad: jnp.ndarray  # (K,)
    heel_rad: jnp.ndarray  # (K,)


@dataclass(frozen=True)
class Schedule:
    """A validated schedule in the file's units (seconds and degrees)."""

    t_s: tuple[float, ...]
    alpha_deg: tuple[float, ...]
    heel_deg: tuple[float, ...]

    @classmethod
    def from_dict(
        cls, data, alpha_limit_deg: float = 16.0, heel_limit_deg: float = 90.0
    ) -> "Schedule":
        if not isinstance(data, dict):
            raise ScheduleError(f"a schedule must be a JSON object, got {type(data).__name__}")
        keys = ("t_s", "alpha_deg", "heel_deg")
        missing = [k for k in keys if k not in data]
        if missing:
            raise ScheduleError(f"schedule is missing {', '.join(missing)}; it needs {', '.join(keys)}")
        unknown = sorted(set(data) - set(keys))
        if unknown:
            raise ScheduleError(f"unknown schedule key(s) {', '.join(unknown)}; allowed: {', '.join(keys)}")
        columns = {}
        for k in keys:
            col = data[k]
            if not isinstance(col, list) or not col:
                raise ScheduleError(f"schedule {k} must be a non-empty list of numbers, got {col!r}")
            for j, v in enumerate(col):
                if (isinstance(v, bool) or not isinstance(v, (int, float))
                        or not (abs(v) < 1e300 if isinstance(v, int) else math.isfinite(v))):
                    raise ScheduleError(f"schedule {k}[{j}] = {shown_number(v)} is not a finite number")
            columns[k] = tuple(float(v) for v in col)
        lengths = {k: len(v) for k, v in columns.items()}
        if len(set(lengths.values())) != 1:
            raise ScheduleError(f"schedule lists differ in length: {lengths}")
        t = columns["t_s"]
        for j in range(len(t)):
            if t[j] < 0:
                raise ScheduleError(f"schedule t_s[{j}] = {t[j]} is negative")
            if t[j] > MAX_T_S:
                raise ScheduleError(f"schedule t_s[{j}] = {t[j]:g} s is past any flight (at most {MAX_T_S:g} s)")
            if j and t[j] <= t[j - 1]:
                raise ScheduleError(f"schedule t_s must increase: t_s[{j}] = {t[j]} <= t_s[{j-1}] = {t[j-1]}")
        for k, lim in (("alpha_deg", alpha_limit_deg), ("heel_deg", heel_limit_deg)):
            for j, v in enumerate(columns[k]):
                if abs(v) > lim:
                    raise ScheduleError(f"schedule {k}[{j}] = {v} is outside the command range [-{lim}, {lim}] deg")
        return cls(**columns)

    @classmethod
    def from_json(cls, path: str | Path, alpha_limit_deg: float = 16.0, heel_limit_deg: float = 90.0):
        path = Path(path)
        try:
            text = path.read_text()
        except OSError as err:
            raise ScheduleError(f"cannot read schedule file {path}: {err.strerror or err}") from err
        except UnicodeDecodeError:
            raise ScheduleError(f"schedule file {path} is not text (JSON is UTF-8); is it the right file?") from None
        try:
            data = json.loads(text)
        except (ValueError, RecursionError) as err:  # JSONDecodeError, an integer past 4300 digits, deep nesting
            why = "nested too deeply" if isinstance(err, RecursionError) else err
            raise ScheduleError(f"schedule file {path} is not valid JSON: {why}") from None
        try:
            return cls.from_dict(data, alpha_limit_deg, heel_limit_deg)
        except ScheduleError as err:
            raise ScheduleError(f"{path}: {err}") from err

    def to_dict(self) -> dict[str, list[float]]:
        return {"t_s": list(self.t_s), "alpha_deg": list(self.alpha_deg), "heel_deg": list(self.heel_deg)}

    def to_jax(self, dt_s: float) -> CommandSchedule:
        return CommandSchedule(*(jnp.asarray(x) for x in self.to_numpy(dt_s)))

    def to_numpy(self, dt_s: float, length: int | None = None) -> CommandSchedule:
        """`to_jax`'s arrays as NumPy arrays (the same values), padded with never-active entries to
        `length` if given (`pad`): many schedules are built without a device call each."""
        steps = [math.ceil(t / dt_s - _SWITCH_TOLERANCE) for t in self.t_s]
        cs = CommandSchedule(np.asarray(steps, dtype=np.int32), np.radians(np.asarray(self.alpha_deg, np.float64)),
                             np.radians(np.asarray(self.heel_deg, np.float64)))
        return cs if length is None else pad_numpy(cs, length)


def from_commands(commands_rad, dt_s: float, alpha_limit_deg: float, heel_limit_deg: float) -> Schedule:
    """A per-step command history (n, 2), the commands in force from t_i to t_{i+1}, as a schedule of
    one target per step. Each target is within one step's rate of the command before it, so the plain
    simulator reaches it within that step: the schedule reproduces the history exactly (to the degree
    conversion's rounding). Targets are clamped into the ranges in degrees, where rounding could put
    16 deg a hair outside."""
    deg = np.degrees(np.asarray(commands_rad, np.float64))
    alpha = np.clip(deg[:, 0], -alpha_limit_deg, alpha_limit_deg)
    heel = np.clip(deg[:, 1], -heel_limit_deg, heel_limit_deg)
    t = [round(i * dt_s, 9) for i in range(len(deg))]
    return Schedule(tuple(t), tuple(float(a) for a in alpha), tuple(float(h) for h in heel))


def trajectory_commands(trajectory) -> np.ndarray:
    """The per-step command history (n, 2) of a recorded engagement (`simulate.Trajectory`):
    states[i + 1].efv_cmd was in force over step i."""
    return np.asarray(trajectory.states.efv_cmd)[1:]


def trajectory_schedule(scenario, trajectory) -> Schedule:
    """The command history of a recorded engagement (an agent's flight) as a schedule the plain
    simulator replays."""
    efv = scenario.config.efv
    return from_commands(trajectory_commands(trajectory), scenario.config.simulation.dt_s, efv.alpha_limit_deg,
                         efv.heel_limit_deg)


def hold() -> CommandSchedule:
    """The empty schedule: the commands keep their initial values (no manoeuvre)."""
    return CommandSchedule(
        jnp.asarray([_NEVER], dtype=jnp.int32), jnp.zeros(1, jnp.float64), jnp.zeros(1, jnp.float64)
    )


def pad(schedule: CommandSchedule, length: int) -> CommandSchedule:
    """Pad with never-active entries to `length`, so schedules of different lengths can be stacked."""
    extra = length - schedule.switch_step.shape[-1]
    if extra < 0:
        raise ValueError(f"schedule has {schedule.switch_step.shape[-1]} entries, more than {length}")
    return CommandSchedule(
        jnp.concatenate([schedule.switch_step, jnp.full(extra, _NEVER, jnp.int32)]),
        jnp.concatenate([schedule.alpha_rad, jnp.zeros(extra)]),
        jnp.concatenate([schedule.heel_rad, jnp.zeros(extra)]),
    )


def pad_numpy(schedule: CommandSchedule, length: int) -> CommandSchedule:
    """`pad` of NumPy arrays, without a device call."""
    extra = length - schedule.switch_step.shape[-1]
    if extra < 0:
        raise ValueError(f"schedule has {schedule.switch_step.shape[-1]} entries, more than {length}")
    return CommandSchedule(np.concatenate([schedule.switch_step, np.full(extra, _NEVER, np.int32)]),
                           np.concatenate([schedule.alpha_rad, np.zeros(extra)]),
                           np.concatenate([schedule.heel_rad, np.zeros(extra)]))


def stack(schedules: Sequence[CommandSchedule]) -> CommandSchedule:
    """Stack schedules into one batched CommandSchedule (leading axis), padding to the longest."""
    n = max(s.switch_step.shape[-1] for s in schedules)
    padded = [pad(s, n) for s in schedules]
    return CommandSchedule(*(jnp.stack(cols) for cols in zip(*padded)))


def target(schedule: CommandSchedule, step, current_cmd):
    """The active (alpha, heel) target at `step`; the current commands before the first switch."""
    active = schedule.switch_step <= step
    index = jnp.sum(active) - 1
    safe = jnp.maximum(index, 0)
    tgt = jnp.stack([schedule.alpha_rad[safe], schedule.heel_rad[safe]])
    return jnp.where(index >= 0, tgt, current_cmd)
