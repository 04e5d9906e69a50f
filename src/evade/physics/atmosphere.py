"""ICAO 1993 / US 1976 standard atmosphere, closed form (scenario page, "Gravity and atmosphere").

Valid in the troposphere and the isothermal lower stratosphere (geopotential altitude below 20 km),
which covers every engagement here; below sea level the tropospheric law is extended.
"""

from typing import NamedTuple

import jax.numpy as jnp

from evade.physics import constants as c

_T11_K = c.SEA_LEVEL_TEMPERATURE_K + c.TROPOSPHERE_LAPSE_KPM * c.TROPOPAUSE_M
_EXP_TROPO = -c.G0_MPS2 / (c.TROPOSPHERE_LAPSE_KPM * c.AIR_GAS_CONSTANT_JPKGK)
_P11_PA = 22_632.0
"""Base pressure of the isothermal layer as ICAO 1993 tabulates it (the tropospheric law carried to
11 km gives 22 632.04 Pa, 1.8e-6 higher: the standard's table, not the formula, is the standard)."""


class AtmosphereState(NamedTuple):
    temperature_k: jnp.ndarray
    pressure_pa: jnp.ndarray
    density_kgpm3: jnp.ndarray
    speed_of_sound_mps: jnp.ndarray


def geopotential_altitude_m(h_m):
    """H = r0 h / (r0 + h), with h the geometric altitude."""
    return c.GEOPOTENTIAL_RADIUS_M * h_m / (c.GEOPOTENTIAL_RADIUS_M + h_m)


def atmosphere(h_m) -> AtmosphereState:
    """Temperature, pressure, density and speed of sound at geometric altitude h_m."""
    big_h = geopotential_altitude_m(h_m)
    tropo = big_h < c.TROPOPAUSE_M
    t_k = jnp.where(tropo, c.SEA_LEVEL_TEMPERATURE_K + c.TROPOSPHERE_LAPSE_KPM * big_h, _T11_K)
    p_tropo = c.SEA_LEVEL_PRESSURE_PA * (t_k / c.SEA_LEVEL_TEMPERATURE_K) ** _EXP_TROPO
    p_strat = _P11_PA * jnp.exp(
        -c.G0_MPS2 * (big_h - c.TROPOPAUSE_M) / (c.AIR_GAS_CONSTANT_JPKGK * _T11_K)
    )
    p_pa = jnp.where(tropo, p_tropo, p_strat)
    rho = p_pa / (c.AIR_GAS_CONSTANT_JPKGK * t_k)
    a_mps = jnp.sqrt(c.AIR_GAMMA * c.AIR_GAS_CONSTANT_JPKGK * t_k)
    return AtmosphereState(t_k, p_pa, rho, a_mps)


_RHO0_KGPM3 = c.SEA_LEVEL_PRESSURE_PA / (c.AIR_GAS_CONSTANT_JPKGK * c.SEA_LEVEL_TEMPERATURE_K)
_RHO11_KGPM3 = _P11_PA / (c.AIR_GAS_CONSTANT_JPKGK * _T11_K)
_STRAT_SCALE_PER_M = c.G0_MPS2 / (c.AIR_GAS_CONSTANT_JPKGK * _T11_K)


def density_kgpm3(h_m):
    """Air density alone, the only atmospheric quantity the forces need, in the hot path: one log
    and one exp for both layers (rho = rho0 (T/T0)^(e-1) below the tropopause, rho11 exp(-k (H-11 km))
    above)."""
    big_h = geopotential_altitude_m(h_m)
    tropo = big_h < c.TROPOPAUSE_M
    t_ratio = 1.0 + c.TROPOSPHERE_LAPSE_KPM / c.SEA_LEVEL_TEMPERATURE_K * jnp.minimum(big_h, c.TROPOPAUSE_M)
    exponent = jnp.where(
        tropo,
        (_EXP_TROPO - 1.0) * jnp.log(t_ratio),
        -_STRAT_SCALE_PER_M * (big_h - c.TROPOPAUSE_M),
    )
    return jnp.where(tropo, _RHO0_KGPM3, _RHO11_KGPM3) * jnp.exp(exponent)
