"""Randomisation of the engagement: each quantity a seeded draw around the calibrated (Table 4)
scenario. Off by default: the paper trains on its one fixed state.

Two parts, both data:
- the initial geometry and speeds (`RandomizationParams`, drawn by `initial_state`): angles rotate
  about the launch frame's vertical y_L (within 0.02 deg of the local vertical at either vehicle over
  the 2 km engagement);
- the episode's pursuer and sensing (`EpisodeRandomization`, drawn by `draw_episode`): the
  navigation ratio N', the gravity switch b, the lag of the PFV's response, and the noise on the
  relative states the agent observes (docs/robustness.md).

The pursuer's K2 and the vehicles' constants stay those of the calibrated scenario; K1 follows N'
(`nav_ratio_gain`). `Domain` is the whole distribution in the edge's units, hashable, for an
environment that trains over it and for `evade robustness`.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp

from evade.engagement.dynamics import EngagementParams, EngagementState
from evade.physics import vec

FIELDS = ("range_delta_m", "aspect_deg", "heading_deg", "efv_altitude_delta_m", "pfv_altitude_delta_m",
          "efv_speed_delta_mps", "pfv_speed_delta_mps")
"""Each a (low, high) range of a uniform distribution, added to the calibrated value:
range_delta_m (initial distance), aspect_deg (the EFV's position rotated about the PFV), heading_deg
(the EFV's velocity rotated about the vertical), the altitudes, and the speeds."""


class RandomizationParams(NamedTuple):
    enabled: jnp.ndarray  # bool
    low: jnp.ndarray  # (7,) in FIELDS order; degrees converted to radians
    high: jnp.ndarray


def off() -> RandomizationParams:
    return RandomizationParams(jnp.asarray(False), jnp.zeros(len(FIELDS)), jnp.zeros(len(FIELDS)))


def ranges(**bounds: tuple[float, float]) -> RandomizationParams:
    """Turn randomisation on with the given (low, high) per field; unnamed fields stay fixed.
    ranges(range_delta_m=(-500, 500), aspect_deg=(-30, 30))."""
    low, high = [0.0] * len(FIELDS), [0.0] * len(FIELDS)
    for name, bound in bounds.items():
        if name not in FIELDS:
            raise ValueError(f"unknown randomisation field {name!r}; allowed: {', '.join(FIELDS)}")
        lo, hi = (float(b) for b in bound)
        if not lo <= hi:
            raise ValueError(f"randomisation {name} = ({lo}, {hi}): low must not exceed high")
        i = FIELDS.index(name)
        scale = jnp.pi / 180.0 if name.endswith("_deg") else 1.0
        low[i], high[i] = lo * scale, hi * scale
    return RandomizationParams(jnp.asarray(True), jnp.asarray(low), jnp.asarray(high))


def _rotate(v, axis, angle):
    """Rodrigues rotation of v about the unit axis."""
    c, s = jnp.cos(angle), jnp.sin(angle)
    return v * c + vec.cross(axis, v) * s + axis * vec.dot(axis, v) * (1.0 - c)


def geometry_draw(key, rp: RandomizationParams):
    """The uniform draw `initial_state` makes from `key`: (7,) in FIELDS order, radians."""
    u = jax.random.uniform(key, (len(FIELDS),), jnp.float64)
    return rp.low + (rp.high - rp.low) * u


def apply_geometry(ep: EngagementParams, base: EngagementState, x) -> EngagementState:
    """`base` changed by x (7,) in FIELDS order (radians). Written so that x = 0 returns `base`
    bitwise: every change is added to the calibrated vectors, and each scale is a ratio that is 1."""
    d_range, aspect, heading, dh_e, dh_p, dv_e, dv_p = (x[i] for i in range(len(FIELDS)))
    up = ep.launch_axes[:, 1]
    rel0 = base.r_e - base.r_p
    rel = _rotate(rel0, up, aspect)
    d0 = vec.norm(rel)
    rel = rel * ((d0 + d_range) / d0)
    r_p = base.r_p + dh_p * up
    r_e = base.r_e + ((rel - rel0) + dh_e * up)
    v_e = _rotate(base.v_e, up, aspect + heading)
    s_e = vec.norm(v_e)
    v_e = v_e * ((s_e + dv_e) / s_e)
    s_p = vec.norm(base.v_p)
    v_p = base.v_p * ((s_p + dv_p) / s_p)
    return base._replace(r_e=r_e, v_e=v_e, r_p=r_p, v_p=v_p)


def initial_state(key, ep: EngagementParams, base: EngagementState, rp: RandomizationParams) -> EngagementState:
    """A draw from the distribution (the calibrated state itself when rp is off)."""
    drawn = apply_geometry(ep, base, geometry_draw(key, rp))
    return jax.tree_util.tree_map(lambda a, b: jnp.where(rp.enabled, a, b), drawn, base)


# --- the episode's pursuer and sensing ---------------------------------------------------------------

EPISODE_FIELDS = ("nav_ratio", "gravity_compensation", "pfv_lag_s", "obs_noise_std")
"""nav_ratio: the PFV's navigation ratio N', uniform in (low, high); gravity_compensation: PN's
switch b, low or high with probability 1/2 each (b is 0 or 1); pfv_lag_s: the time constant of the
PFV's first-order lag (s), uniform; obs_noise_std: the std of the noise on the observed relative
position and velocity as a fraction of their magnitudes, uniform."""


class EpisodeRandomization(NamedTuple):
    enabled: jnp.ndarray  # bool
    low: jnp.ndarray  # (4,) in EPISODE_FIELDS order
    high: jnp.ndarray
    calibrated_nav_ratio: jnp.ndarray  # the N' the scenario's K1 was calibrated with


class EpisodeDraw(NamedTuple):
    """One episode's pursuer and sensing (EPISODE_FIELDS)."""

    nav_ratio: jnp.ndarray
    gravity_compensation: jnp.ndarray
    pfv_lag_s: jnp.ndarray
    obs_noise_std: jnp.ndarray


def episode_off(calibrated_nav_ratio: float) -> EpisodeRandomization:
    z = jnp.zeros(len(EPISODE_FIELDS))
    return EpisodeRandomization(jnp.asarray(False), z, z, jnp.asarray(float(calibrated_nav_ratio)))


def nav_ratio_gain(ep: EngagementParams, nav_ratio, calibrated_nav_ratio) -> jnp.ndarray:
    """K1 for the navigation ratio N': K1 = N' Vc0 / g0 with Vc0 the calibrated closing speed at t0
    (scenario page), i.e. the calibrated K1 scaled by N' / N'_cal (exactly K1 at N'_cal). The
    gain is the pursuer's design constant: for a drawn geometry with closing speed Vc the effective
    ratio on that engagement is N' Vc0 / Vc."""
    return ep.k1_s * (nav_ratio / calibrated_nav_ratio)


def nominal_episode(ep: EngagementParams, er: EpisodeRandomization) -> EpisodeDraw:
    """The calibrated scenario's pursuer, no noise."""
    lag = 0.0 if ep.pfv_lag_s is None else ep.pfv_lag_s
    return EpisodeDraw(jnp.asarray(er.calibrated_nav_ratio, jnp.float64), jnp.asarray(ep.gravity_compensation),
                       jnp.asarray(lag, jnp.float64), jnp.zeros((), jnp.float64))


def draw_episode(key, ep: EngagementParams, er: EpisodeRandomization) -> EpisodeDraw:
    """A draw of the episode's pursuer and sensing (the calibrated ones, no noise, when er is off)."""
    u = jax.random.uniform(key, (len(EPISODE_FIELDS),), jnp.float64)
    x = er.low + (er.high - er.low) * u
    drawn = EpisodeDraw(x[0], jnp.where(u[1] < 0.5, er.low[1], er.high[1]), x[2], x[3])
    return jax.tree_util.tree_map(lambda a, b: jnp.where(er.enabled, a, b), drawn, nominal_episode(ep, er))


def apply_episode(ep: EngagementParams, draw: EpisodeDraw, er: EpisodeRandomization,
                  lagged: bool = True) -> EngagementParams:
    """The engagement's parameters with the episode's pursuer (bitwise `ep`'s values for
    `nominal_episode`). `lagged` (static) False leaves the lag out of the compiled engagement, for a
    distribution whose lag is always 0 (`Domain.lagged`)."""
    ep = ep._replace(k1_s=nav_ratio_gain(ep, draw.nav_ratio, er.calibrated_nav_ratio),
                     gravity_compensation=draw.gravity_compensation)
    return ep._replace(pfv_lag_s=draw.pfv_lag_s) if lagged else ep


# --- the whole distribution, at the edge ------------------------------------------------------------

def _pair(name: str, value, lo_bound: float = -math.inf, hi_bound: float = math.inf) -> tuple[float, float]:
    try:
        lo, hi = (float(v) for v in value)
    except (TypeError, ValueError):
        raise ValueError(f"randomisation {name} = {value!r}: expected a (low, high) pair of numbers") from None
    if not (math.isfinite(lo) and math.isfinite(hi)):
        raise ValueError(f"randomisation {name} = ({lo}, {hi}): must be finite")
    if not lo <= hi:
        raise ValueError(f"randomisation {name} = ({lo}, {hi}): low must not exceed high")
    if lo < lo_bound or hi > hi_bound:
        raise ValueError(f"randomisation {name} = ({lo}, {hi}) is outside [{lo_bound}, {hi_bound}]")
    return lo, hi


@dataclass(frozen=True)
class Domain:
    """The distribution of engagements that `evade train ppo --randomize` trains over and
    `evade robustness` samples (docs/robustness.md). Each field a (low, high) pair, uniform, except
    gravity_compensation (b is low or high, probability 1/2 each); degrees at this edge.
    The defaults are the robustness study's; `Domain.nominal(scenario)` is the calibrated engagement
    alone (every pair of zero width)."""

    range_m: tuple[float, float] = (1500.0, 2500.0)
    """Initial range (before the EFV's altitude change, which adds at most its own size)."""
    aspect_deg: tuple[float, float] = (-30.0, 30.0)
    """The EFV's position rotated about the PFV's vertical (the LOS yaw angle eta at t0)."""
    heading_deg: tuple[float, float] = (-10.0, 10.0)
    """The EFV's velocity rotated about the vertical, beyond the aspect's rotation."""
    efv_altitude_delta_m: tuple[float, float] = (-100.0, 100.0)
    efv_speed_delta_mps: tuple[float, float] = (-10.0, 10.0)
    nav_ratio: tuple[float, float] = (3.0, 6.0)
    """The PFV's navigation ratio N' (K1 = N' Vc0 / g0 with the calibrated Vc0)."""
    gravity_compensation: tuple[float, float] = (0.0, 1.0)
    """PN's gravity switch b: the eq. 2 literal form (0) or the compensated one (1)."""
    pfv_lag_s: tuple[float, float] = (0.0, 0.3)
    """Time constant of the PFV's first-order lag (s)."""
    obs_noise_std: tuple[float, float] = (0.0, 0.05)
    """Std of the noise on the observed relative position and velocity, a fraction of each one's
    magnitude (isotropic, drawn anew every step)."""

    _BOUNDS = {"range_m": (1.0, math.inf), "aspect_deg": (-180.0, 180.0), "heading_deg": (-180.0, 180.0),
               "nav_ratio": (0.0, math.inf), "gravity_compensation": (0.0, 1.0), "pfv_lag_s": (0.0, 10.0),
               "obs_noise_std": (0.0, 1.0)}

    def __post_init__(self):
        for f in dataclasses.fields(self):
            bounds = self._BOUNDS.get(f.name, (-math.inf, math.inf))
            object.__setattr__(self, f.name, _pair(f.name, getattr(self, f.name), *bounds))
        if self.nav_ratio[0] <= 0.0:
            raise ValueError(f"randomisation nav_ratio = {self.nav_ratio}: N' must be positive")

    @classmethod
    def nominal(cls, scenario) -> "Domain":
        cfg = scenario.config
        d, n, b = cfg.initial.distance_m, cfg.pfv.nav_ratio, cfg.pfv.gravity_compensation
        z = (0.0, 0.0)
        return cls(range_m=(d, d), aspect_deg=z, heading_deg=z, efv_altitude_delta_m=z, efv_speed_delta_mps=z,
                   nav_ratio=(n, n), gravity_compensation=(b, b), pfv_lag_s=z, obs_noise_std=z)

    @property
    def lagged(self) -> bool:
        """Whether the PFV's lag can be non-zero (otherwise it is not compiled at all)."""
        return self.pfv_lag_s != (0.0, 0.0)

    @property
    def noisy(self) -> bool:
        """Whether the observation noise can be non-zero (otherwise it is not compiled at all)."""
        return self.obs_noise_std != (0.0, 0.0)

    def to_dict(self) -> dict:
        return {f.name: list(getattr(self, f.name)) for f in dataclasses.fields(self)}

    @classmethod
    def from_dict(cls, d: dict) -> "Domain":
        names = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - names
        if unknown:
            raise ValueError(f"unknown randomisation field(s) {sorted(unknown)}; allowed: {', '.join(sorted(names))}")
        return cls(**{k: tuple(v) for k, v in d.items()})

    def randomization(self, scenario) -> RandomizationParams:
        """The geometry part, as deltas from the calibrated state (the range from the scenario's)."""
        d0 = scenario.config.initial.distance_m
        return ranges(range_delta_m=(self.range_m[0] - d0, self.range_m[1] - d0), aspect_deg=self.aspect_deg,
                      heading_deg=self.heading_deg, efv_altitude_delta_m=self.efv_altitude_delta_m,
                      efv_speed_delta_mps=self.efv_speed_delta_mps)

    def episode(self, scenario) -> EpisodeRandomization:
        low = [getattr(self, name)[0] for name in EPISODE_FIELDS]
        high = [getattr(self, name)[1] for name in EPISODE_FIELDS]
        return EpisodeRandomization(jnp.asarray(True), jnp.asarray(low, jnp.float64), jnp.asarray(high, jnp.float64),
                                    jnp.asarray(float(scenario.config.pfv.nav_ratio), jnp.float64))
