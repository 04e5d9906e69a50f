"""Physical constants, each with its unit and source (scenario page, "Gravity and atmosphere")."""

EARTH_RADIUS_M = 6_378_137.0
"""Equatorial radius, used as the spherical Earth's radius for altitude (WGS-84 a)."""

MU_M3PS2 = 3.986004418e14
"""Earth's gravitational parameter (WGS-84)."""

J2 = 1.08263e-3
"""Earth's second zonal harmonic."""

G0_MPS2 = 9.80665
"""Standard gravity, the unit of load factor (g)."""

# ICAO 1993 / US 1976 standard atmosphere.
GEOPOTENTIAL_RADIUS_M = 6_356_766.0
"""Earth radius r0 of the geopotential altitude H = r0 h / (r0 + h)."""

AIR_GAS_CONSTANT_JPKGK = 287.05287
AIR_GAMMA = 1.4
SEA_LEVEL_TEMPERATURE_K = 288.15
SEA_LEVEL_PRESSURE_PA = 101_325.0
TROPOSPHERE_LAPSE_KPM = -0.0065
TROPOPAUSE_M = 11_000.0
"""Geopotential altitude of the tropopause; above it the lower stratosphere is isothermal."""
STRATOPAUSE_LOWER_M = 20_000.0
"""Top of the isothermal layer: the closed form here is valid below this geopotential altitude."""
