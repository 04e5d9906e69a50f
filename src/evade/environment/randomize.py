"""Initial-condition randomisation: each quantity a seeded uniform distribution around the calibrated
(Table 4) state. Off by default: the paper trains on its one fixed state.

The pursuer's gains (K1, K2) and the vehicles' constants stay those of the calibrated scenario, as a
real pursuer's would; only the geometry and speeds change. Angles rotate about the launch frame's
vertical y_L (within 0.02 deg of the local vertical at either vehicle over the 2 km engagement).
"""

from __future__ import annotations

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


def initial_state(key, ep: EngagementParams, base: EngagementState, rp: RandomizationParams) -> EngagementState:
    """A draw from the distribution (the calibrated state itself when rp is off)."""
    u = jax.random.uniform(key, (len(FIELDS),), jnp.float64)
    x = rp.low + (rp.high - rp.low) * u
    d_range, aspect, heading, dh_e, dh_p, dv_e, dv_p = (x[i] for i in range(len(FIELDS)))
    up = ep.launch_axes[:, 1]
    r_p = base.r_p + dh_p * up
    rel = base.r_e - base.r_p
    rel = _rotate(rel, up, aspect)
    rel = rel * (vec.norm(rel) + d_range) / vec.norm(rel)
    r_e = r_p + rel + (dh_e - dh_p) * up
    v_e = _rotate(base.v_e, up, aspect + heading)
    v_e = v_e * (vec.norm(v_e) + dv_e) / vec.norm(v_e)
    v_p = base.v_p * (vec.norm(base.v_p) + dv_p) / vec.norm(base.v_p)
    drawn = base._replace(r_e=r_e, v_e=v_e, r_p=r_p, v_p=v_p)
    return jax.tree_util.tree_map(lambda a, b: jnp.where(rp.enabled, a, b), drawn, base)
