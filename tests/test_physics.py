"""The physics layer (evade.physics and the force/guidance functions of evade.engagement.dynamics)
against independent formulas, finite differences and the `ambiance` standard atmosphere
(scenario page: shared/docs/scenario.md)."""

import math

import evade  # noqa: F401  (x64 before any other jax use)

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from ambiance import Atmosphere

from evade.engagement import dynamics as dyn
from evade.engagement.scenario import build_scenario
from evade.physics import atmosphere as atm
from evade.physics import frames, gravity, integrate, vehicles

RE = 6_378_137.0
MU = 3.986004418e14
J2 = 1.08263e-3
G0 = 9.80665
R0_GEOPOTENTIAL = 6_356_766.0
H11_GEOMETRIC = R0_GEOPOTENTIAL * 11_000.0 / (R0_GEOPOTENTIAL - 11_000.0)  # 11 km geopotential


@pytest.fixture(scope="module")
def scenario():
    return build_scenario()


def f64(x):
    return np.asarray(x, dtype=np.float64)


def geocentric(lat_deg, lon_deg, alt_m):
    b, l = math.radians(lat_deg), math.radians(lon_deg)
    return (RE + alt_m) * np.array([math.cos(b) * math.cos(l), math.cos(b) * math.sin(l), math.sin(b)])


# --- Atmosphere ------------------------------------------------------------------------------

HEIGHTS_M = [
    0.0, 260.0, 702.23, 1000.0, 2500.0, 5000.0, 8000.0, 10_000.0, 11_000.0,
    H11_GEOMETRIC - 1.0, H11_GEOMETRIC - 1e-3, H11_GEOMETRIC + 1e-3, H11_GEOMETRIC + 1.0,
    11_500.0, 13_000.0, 15_000.0, 17_000.0, 19_000.0,
]


@pytest.mark.parametrize("h_m", HEIGHTS_M)
def test_atmosphere_matches_ambiance(h_m):
    ours = atm.atmosphere(jnp.asarray(h_m))
    ref = Atmosphere(h_m)
    assert float(ours.temperature_k) == pytest.approx(float(ref.temperature[0]), rel=1e-6)
    assert float(ours.pressure_pa) == pytest.approx(float(ref.pressure[0]), rel=1e-6)
    assert float(ours.density_kgpm3) == pytest.approx(float(ref.density[0]), rel=1e-6)
    assert float(ours.speed_of_sound_mps) == pytest.approx(float(ref.speed_of_sound[0]), rel=1e-6)
    # The hot-path density is the same function, written with one log and one exp.
    rho = float(atm.density_kgpm3(jnp.asarray(h_m)))
    assert rho == pytest.approx(float(ref.density[0]), rel=1e-6)
    assert rho == pytest.approx(float(ours.density_kgpm3), rel=1e-12)


def test_atmosphere_sea_level_and_layers():
    sea = atm.atmosphere(jnp.asarray(0.0))
    assert float(sea.temperature_k) == 288.15
    assert float(sea.pressure_pa) == 101_325.0
    assert float(sea.density_kgpm3) == pytest.approx(1.225, abs=5e-5)  # the standard's 1.2250 kg/m^3
    assert float(sea.speed_of_sound_mps) == pytest.approx(340.294, abs=5e-4)
    # Isothermal above the tropopause at 216.65 K; lapse 6.5 K per geopotential km below it.
    for h in (H11_GEOMETRIC + 1.0, 15_000.0, 19_000.0):
        assert float(atm.atmosphere(jnp.asarray(h)).temperature_k) == pytest.approx(216.65, abs=1e-9)
    h = 5000.0
    big_h = R0_GEOPOTENTIAL * h / (R0_GEOPOTENTIAL + h)
    assert float(atm.atmosphere(jnp.asarray(h)).temperature_k) == pytest.approx(288.15 - 0.0065 * big_h, abs=1e-9)


def test_atmosphere_vectorised():
    h = jnp.asarray(HEIGHTS_M)
    ref = Atmosphere(np.asarray(HEIGHTS_M))
    np.testing.assert_allclose(np.asarray(atm.density_kgpm3(h)), ref.density, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(jax.jit(atm.density_kgpm3)(h)), ref.density, rtol=1e-6)


# --- Gravity ---------------------------------------------------------------------------------

POSITIONS = [
    (0.0, 0.0, 0.0),
    (0.0, 90.0, 1000.0),
    (30.0, 45.0, 5000.0),
    (45.0, -120.0, 0.0),
    (60.0, 10.0, 20_000.0),
    (-40.0, 170.0, 3000.0),
    (-75.0, -30.0, 700.0),
    (89.0, 0.0, 0.0),
    (20.0, 0.0, 1.0e6),
]


def _fd_gradient(fun, r, h):
    grad = np.empty(3)
    for i in range(3):
        e = np.zeros(3)
        e[i] = h
        grad[i] = (float(fun(jnp.asarray(r + e))) - float(fun(jnp.asarray(r - e)))) / (2.0 * h)
    return grad


@pytest.mark.parametrize("lat,lon,alt", POSITIONS)
def test_j2_gravity_is_the_gradient_of_the_potential(lat, lon, alt):
    r = geocentric(lat, lon, alt)
    g = f64(gravity.gravity_mps2(jnp.asarray(r), MU, J2, RE))
    fd = _fd_gradient(lambda x: gravity.j2_potential(x, MU, J2, RE), r, h=10.0)
    assert np.linalg.norm(g - fd) / np.linalg.norm(g) < 1e-8
    # J2 matters here: the point-mass field differs by ~1e-3, far above the tolerance.
    pm = -MU * r / np.linalg.norm(r) ** 3
    assert np.linalg.norm(g - pm) / np.linalg.norm(pm) > 1e-4


def test_j2_potential_is_the_textbook_one():
    """U = mu/r [1 - J2 (Re/r)^2 P2(sin phi)] with P2(s) = (3 s^2 - 1)/2."""
    for lat, lon, alt in POSITIONS:
        r = geocentric(lat, lon, alt)
        rn = np.linalg.norm(r)
        s = math.sin(math.radians(lat))
        expected = MU / rn * (1.0 - J2 * (RE / rn) ** 2 * (3.0 * s * s - 1.0) / 2.0)
        assert float(gravity.j2_potential(jnp.asarray(r), MU, J2, RE)) == pytest.approx(expected, rel=1e-14)


@pytest.mark.parametrize("alt", [0.0, 260.0, 10_000.0])
def test_j2_gravity_at_equator_and_pole(alt):
    """Known closed forms: |g| = mu/r^2 (1 + 1.5 J2 (Re/r)^2) on the equator and
    mu/r^2 (1 - 3 J2 (Re/r)^2) at the pole, both radial."""
    r = RE + alt
    eq = f64(gravity.gravity_mps2(jnp.asarray([r, 0.0, 0.0]), MU, J2, RE))
    np.testing.assert_allclose(eq, [-MU / r**2 * (1.0 + 1.5 * J2 * (RE / r) ** 2), 0.0, 0.0], rtol=1e-15, atol=0.0)
    pole = f64(gravity.gravity_mps2(jnp.asarray([0.0, 0.0, r]), MU, J2, RE))
    np.testing.assert_allclose(pole, [0.0, 0.0, -MU / r**2 * (1.0 - 3.0 * J2 * (RE / r) ** 2)], rtol=1e-15, atol=0.0)


@pytest.mark.parametrize("lat,lon,alt", POSITIONS)
def test_point_mass_gravity_when_j2_is_zero(lat, lon, alt):
    r = geocentric(lat, lon, alt)
    g = f64(gravity.gravity_mps2(jnp.asarray(r), MU, 0.0, RE))
    np.testing.assert_allclose(g, -MU * r / np.linalg.norm(r) ** 3, rtol=1e-14, atol=1e-14)
    fd = _fd_gradient(lambda x: gravity.j2_potential(x, MU, 0.0, RE), r, h=10.0)
    assert np.linalg.norm(g - fd) / np.linalg.norm(g) < 1e-8


# --- Frames ----------------------------------------------------------------------------------

LAUNCH_SITES = [(0.0, 0.0, 0.0), (0.0, 0.0, 90.0), (30.0, 45.0, 0.0), (30.0, 45.0, 90.0), (-52.0, -70.0, 123.4), (80.0, 179.0, 270.0)]


def _north_east_up(lat_deg, lon_deg):
    """Independent construction: up from the angles, north the polar axis projected on the
    horizontal plane, east = unit(z_hat x up)."""
    up = geocentric(lat_deg, lon_deg, 0.0) / RE
    z_hat = np.array([0.0, 0.0, 1.0])
    north = z_hat - np.dot(z_hat, up) * up
    north /= np.linalg.norm(north)
    east = np.cross(z_hat, up)
    east /= np.linalg.norm(east)
    return north, east, up


@pytest.mark.parametrize("lat,lon,az", LAUNCH_SITES)
def test_launch_frame(lat, lon, az):
    lf = frames.launch_frame(math.radians(lat), math.radians(lon), math.radians(az), RE)
    c = f64(lf.axes)
    np.testing.assert_allclose(c.T @ c, np.eye(3), atol=1e-15)
    assert np.linalg.det(c) == pytest.approx(1.0, abs=1e-14)  # right-handed
    x_l, y_l, z_l = c[:, 0], c[:, 1], c[:, 2]
    np.testing.assert_allclose(np.cross(x_l, y_l), z_l, atol=1e-15)
    north, east, up = _north_east_up(lat, lon)
    np.testing.assert_allclose(y_l, up, atol=1e-15)  # y_L is the local up
    a = math.radians(az)
    np.testing.assert_allclose(x_l, math.cos(a) * north + math.sin(a) * east, atol=1e-15)
    np.testing.assert_allclose(f64(lf.origin_m), RE * up, rtol=1e-15, atol=1e-8)
    # to_launch_axes is C^T.
    v = np.array([3.0, -4.0, 12.0])
    np.testing.assert_allclose(f64(frames.to_launch_axes(lf.axes, jnp.asarray(c @ v))), v, atol=1e-13)


def test_launch_frame_cardinal_directions():
    lf0 = frames.launch_frame(0.0, 0.0, 0.0, RE)
    np.testing.assert_allclose(f64(lf0.axes), [[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]], atol=1e-16)
    # At A0 = 0 x_L points north (to +Z at the equator) and z_L east; at A0 = 90 x_L is east, z_L south.
    lf90 = frames.launch_frame(0.0, 0.0, math.pi / 2, RE)
    np.testing.assert_allclose(f64(lf90.axes[:, 0]), [0.0, 1.0, 0.0], atol=1e-16)
    np.testing.assert_allclose(f64(lf90.axes[:, 2]), [0.0, 0.0, -1.0], atol=1e-16)
    # Away from the equator, north still climbs toward the pole and stays horizontal.
    lf = frames.launch_frame(math.radians(45.0), 0.0, 0.0, RE)
    np.testing.assert_allclose(f64(lf.axes[:, 0]), [-math.sqrt(0.5), 0.0, math.sqrt(0.5)], atol=1e-15)


@pytest.mark.parametrize("lat,lon", [(0.0, 0.0), (35.0, -100.0), (-60.0, 20.0)])
@pytest.mark.parametrize("theta_deg,heading_deg", [(0.0, 0.0), (30.0, 0.0), (-22.15, 180.0), (10.0, 73.0), (-80.0, 250.0)])
def test_velocity_frame_and_flight_path_angle(lat, lon, theta_deg, heading_deg):
    north, east, up = _north_east_up(lat, lon)
    r = geocentric(lat, lon, 700.0)
    th, hd = math.radians(theta_deg), math.radians(heading_deg)
    horizontal = math.cos(hd) * north + math.sin(hd) * east
    v = 98.064 * (math.cos(th) * horizontal + math.sin(th) * up)
    vf = frames.velocity_frame(jnp.asarray(r), jnp.asarray(v))
    m = np.column_stack([f64(vf.x), f64(vf.y), f64(vf.z)])
    np.testing.assert_allclose(m.T @ m, np.eye(3), atol=1e-15)
    assert np.linalg.det(m) == pytest.approx(1.0, abs=1e-14)
    np.testing.assert_allclose(f64(vf.x), v / np.linalg.norm(v), atol=1e-15)
    # z_v is horizontal and to the right of the flight direction; y_v is "up" in the vertical plane.
    right = np.cross(horizontal, up)
    np.testing.assert_allclose(f64(vf.z), right, atol=1e-14)
    np.testing.assert_allclose(f64(vf.y), -math.sin(th) * horizontal + math.cos(th) * up, atol=1e-14)
    assert float(frames.flight_path_angle_rad(jnp.asarray(r), jnp.asarray(v))) == pytest.approx(th, abs=1e-13)
    assert float(frames.cos_flight_path_angle(jnp.asarray(r), jnp.asarray(v))) == pytest.approx(math.cos(th), abs=1e-13)


def test_velocity_frame_flying_north_at_the_equator():
    vf = frames.velocity_frame(jnp.asarray([RE, 0.0, 0.0]), jnp.asarray([0.0, 0.0, 50.0]))
    np.testing.assert_allclose(f64(vf.z), [0.0, 1.0, 0.0], atol=1e-16)  # east
    np.testing.assert_allclose(f64(vf.y), [1.0, 0.0, 0.0], atol=1e-16)  # up


# --- Line of sight ---------------------------------------------------------------------------


@pytest.mark.parametrize(
    "delta,eps_deg,eta_deg",
    [
        ((1.0, 0.0, 0.0), 0.0, 0.0),
        ((1.0, 1.0, 0.0), 45.0, 0.0),
        ((1.0, -1.0, 0.0), -45.0, 0.0),
        ((3.0, 4.0, 0.0), math.degrees(math.atan2(4.0, 3.0)), 0.0),
        ((1.0, 0.0, -1.0), 0.0, 45.0),
        ((1.0, 0.0, 1.0), 0.0, -45.0),
        ((0.0, 0.0, 1.0), 0.0, -90.0),
        ((-1.0, 0.0, -1.0), 0.0, 135.0),
        ((-1.0, 1.0, 1.0), math.degrees(math.atan2(1.0, math.sqrt(2.0))), -135.0),
        ((1.0, math.sqrt(2.0), 1.0), 45.0, -45.0),
    ],
)
def test_los_angles_known_values(delta, eps_deg, eta_deg):
    los = frames.line_of_sight(jnp.asarray(delta), jnp.zeros(3))
    assert math.degrees(float(los.eps_rad)) == pytest.approx(eps_deg, abs=1e-12)
    assert math.degrees(float(los.eta_rad)) == pytest.approx(eta_deg, abs=1e-12)


@pytest.mark.parametrize(
    "d0,w",
    [
        ((1950.0, 442.0, 0.0), (-165.0, -45.0, 1.2)),
        ((1200.0, -300.0, 400.0), (-90.0, 20.0, -35.0)),
        ((-500.0, 150.0, -800.0), (60.0, -10.0, 70.0)),
        ((30.0, 5.0, -12.0), (-150.0, 8.0, 40.0)),
    ],
)
def test_los_rates_are_the_derivatives_of_the_angles(d0, w):
    """Along a straight relative motion Delta(t) = D0 + w t, eps_dot and eta_dot are the time
    derivatives of eps and eta (central differences, h = 1e-4 s)."""
    d0, w = np.asarray(d0), np.asarray(w)
    los = frames.line_of_sight(jnp.asarray(d0), jnp.asarray(w))
    h = 1e-4
    plus = frames.line_of_sight(jnp.asarray(d0 + w * h), jnp.asarray(w))
    minus = frames.line_of_sight(jnp.asarray(d0 - w * h), jnp.asarray(w))
    eps_fd = (float(plus.eps_rad) - float(minus.eps_rad)) / (2 * h)
    eta_fd = (float(plus.eta_rad) - float(minus.eta_rad)) / (2 * h)
    assert float(los.eps_dot_radps) == pytest.approx(eps_fd, rel=1e-6, abs=1e-9)
    assert float(los.eta_dot_radps) == pytest.approx(eta_fd, rel=1e-6, abs=1e-9)
    assert abs(eps_fd) > 1e-4 and abs(eta_fd) > 1e-4  # neither rate is trivially zero here


def test_los_rates_vanish_on_a_collision_course():
    d0 = np.array([1800.0, 500.0, -300.0])
    los = frames.line_of_sight(jnp.asarray(d0), jnp.asarray(-0.09 * d0))
    assert abs(float(los.eps_dot_radps)) < 1e-15 and abs(float(los.eta_dot_radps)) < 1e-15


# --- Vehicle forces --------------------------------------------------------------------------

GLIDER = vehicles.GliderParams(907.2, 4.6567, -0.15, 3.68, 0.051, 0.45)
PURSUER = vehicles.PursuerParams(100.0, 0.38417, 4.5, 0.04, 0.10, 183.948)


@pytest.fixture(scope="module")
def frame():
    """A velocity frame of no special orientation."""
    r = geocentric(12.0, -40.0, 700.0)
    north, east, up = _north_east_up(12.0, -40.0)
    v = 98.0 * (0.6 * north - 0.55 * east - 0.58 * up)
    return frames.velocity_frame(jnp.asarray(r), jnp.asarray(v))


def _components(force, frame):
    return np.array([float(jnp.dot(force, frame.x)), float(jnp.dot(force, frame.y)), float(jnp.dot(force, frame.z))])


@pytest.mark.parametrize("alpha_deg", [7.3443, 16.0, -16.0, 0.0])
def test_glider_force_at_zero_heel(frame, alpha_deg):
    q = 5000.0
    cl = -0.15 + 3.68 * math.radians(alpha_deg)
    cd = 0.051 + 0.45 * cl * cl
    f = vehicles.glider_force_n(q, frame, vehicles.glider_command(math.radians(alpha_deg), 0.0), GLIDER)
    np.testing.assert_allclose(_components(f, frame), [-q * 4.6567 * cd, q * 4.6567 * cl, 0.0], rtol=1e-13, atol=1e-9)


@pytest.mark.parametrize("heel_deg", [30.0, -30.0, 90.0, -0.3755, 60.0])
def test_glider_heel_rotates_the_lift_toward_plus_z(frame, heel_deg):
    q, alpha = 5000.0, math.radians(10.0)
    cl = -0.15 + 3.68 * alpha
    cd = 0.051 + 0.45 * cl * cl
    g = math.radians(heel_deg)
    f = vehicles.glider_force_n(q, frame, vehicles.glider_command(alpha, g), GLIDER)
    qs = q * 4.6567
    np.testing.assert_allclose(
        _components(f, frame), [-qs * cd, qs * cl * math.cos(g), qs * cl * math.sin(g)], rtol=1e-13, atol=1e-9
    )
    # Positive lift, positive heel: the side force is along +z_v.
    assert np.sign(_components(f, frame)[2]) == np.sign(heel_deg)


def test_glider_lift_coefficient():
    assert float(vehicles.glider_lift_coefficient(math.radians(7.3443), GLIDER)) == pytest.approx(
        -0.15 + 3.68 * math.radians(7.3443), rel=1e-15
    )


@pytest.mark.parametrize("alpha_deg,beta_deg", [(10.0898, 0.2869), (-15.0, 12.0), (20.0, -20.0), (0.0, 0.0), (3.0, -7.5)])
def test_pursuer_force_is_the_page_formula(frame, alpha_deg, beta_deg):
    """T_P [cos a cos b, sin a, -cos a sin b] + q S_P [-C_D, C_Na a, -C_Na b] in velocity axes,
    C_D = C_D0 + k_P C_Na^2 (a^2 + b^2)."""
    q = 3200.0
    a, b = math.radians(alpha_deg), math.radians(beta_deg)
    t, s, cna = 183.948, 0.38417, 4.5
    cd = 0.04 + 0.10 * cna**2 * (a * a + b * b)
    expected = [
        t * math.cos(a) * math.cos(b) - q * s * cd,
        t * math.sin(a) + q * s * cna * a,
        -t * math.cos(a) * math.sin(b) - q * s * cna * b,
    ]
    f = vehicles.pursuer_force_n(q, frame, vehicles.pursuer_command(a, b), PURSUER)
    np.testing.assert_allclose(_components(f, frame), expected, rtol=1e-13, atol=1e-10)


def test_dynamic_pressure():
    assert float(vehicles.dynamic_pressure_pa(1.2, jnp.asarray([3.0, 4.0, 12.0]))) == pytest.approx(0.5 * 1.2 * 169.0, rel=1e-15)


def test_efv_acceleration_is_force_over_mass_plus_gravity(scenario):
    """The composition in dynamics: density from the altitude, forces in the velocity frame."""
    p, s = scenario.params, scenario.initial_state
    r, v = f64(s.r_e), f64(s.v_e)
    for alpha_deg, heel_deg in [(7.3443, -0.3755), (16.0, 45.0), (-10.0, -80.0)]:
        a = f64(dyn.efv_acceleration(p, s.r_e, s.v_e, jnp.radians(jnp.asarray([alpha_deg, heel_deg]))))
        rho = float(Atmosphere(np.linalg.norm(r) - RE).density[0])
        q = 0.5 * rho * np.dot(v, v)
        cl = -0.15 + 3.68 * math.radians(alpha_deg)
        cd = 0.051 + 0.45 * cl * cl
        vf = frames.velocity_frame(jnp.asarray(r), jnp.asarray(v))
        g = math.radians(heel_deg)
        aero = q * float(p.efv.area_m2) / 907.2 * (
            -cd * f64(vf.x) + cl * (math.cos(g) * f64(vf.y) + math.sin(g) * f64(vf.z))
        )
        expected = aero + f64(gravity.gravity_mps2(jnp.asarray(r), MU, J2, RE))
        np.testing.assert_allclose(a, expected, rtol=1e-6, atol=1e-7)  # 1e-6: ambiance's density
        # Positive lift and positive heel turn the velocity toward +z_v (gravity has no z_v
        # component); a negative lift coefficient turns it the other way.
        assert np.sign(np.dot(a, f64(vf.z))) == np.sign(heel_deg) * np.sign(cl)


# --- Proportional navigation -----------------------------------------------------------------


def _pn_deg(params, state):
    return np.degrees(f64(dyn.pn_commands(params, state)))


def test_pn_gravity_compensation_at_t0(scenario):
    """At t0 eps_dot = 0 (collision course in pitch) and the PFV flies level, so b = 1 gives
    alpha_P = K2 |g|/g0 = Table 4's 10.0898 deg and b = 0 (eq. 2 literally) gives 0."""
    p, s = scenario.params, scenario.initial_state
    with_b = _pn_deg(p, s)
    without_b = _pn_deg(p._replace(gravity_compensation=jnp.asarray(0.0)), s)
    assert with_b[0] == pytest.approx(10.0898, abs=1e-9)
    assert without_b[0] == pytest.approx(0.0, abs=1e-9)
    assert with_b[1] == without_b[1] == pytest.approx(0.2869, abs=1e-9)


@pytest.mark.parametrize("climb_deg", [20.0, -35.0, 60.0])
def test_pn_gravity_term_is_k2_g_cos_theta(scenario, climb_deg):
    """With b = 1 vs b = 0 the alpha command differs by exactly K2 |g|/g0 cos(theta_P). The PFV is
    made to climb at theta_P with the relative velocity (hence the LOS rates) of t0 kept, so
    b = 0 gives K2 K1 eps_dot = 0 and b = 1 gives alpha_P cos(theta_P) (K2 |g|/g0 = alpha_P at r_P)."""
    p, s = scenario.params, scenario.initial_state
    x_l, y_l = f64(p.launch_axes[:, 0]), f64(p.launch_axes[:, 1])
    th = math.radians(climb_deg)
    dv = jnp.asarray(72.2426 * (math.cos(th) * x_l + math.sin(th) * y_l)) - s.v_p
    state = s._replace(v_p=s.v_p + dv, v_e=s.v_e + dv)
    assert float(frames.flight_path_angle_rad(state.r_p, state.v_p)) == pytest.approx(th, abs=1e-12)
    with_b = _pn_deg(p, state)
    half_b = _pn_deg(p._replace(gravity_compensation=jnp.asarray(0.5)), state)
    without_b = _pn_deg(p._replace(gravity_compensation=jnp.asarray(0.0)), state)
    g_p = np.linalg.norm(f64(gravity.gravity_mps2(s.r_p, MU, J2, RE)))
    k2_deg = math.degrees(float(p.k2_rad_per_g))
    expected = k2_deg * g_p / G0 * math.cos(th)
    assert with_b[0] - without_b[0] == pytest.approx(expected, rel=1e-12)
    assert with_b[0] == pytest.approx(10.0898 * math.cos(th), abs=1e-9)
    assert without_b[0] == pytest.approx(0.0, abs=1e-9)
    assert half_b[0] - without_b[0] == pytest.approx(expected / 2, rel=1e-12)
    assert with_b[1] == without_b[1] == pytest.approx(0.2869, abs=1e-9)


def test_pn_gravity_term_off_t0(scenario):
    """The same difference at a state with nonzero LOS rates (the PFV turned 3 deg up, the EFV
    unchanged), checked against K2 |g|/g0 cos(theta_P) computed here."""
    p, s = scenario.params, scenario.initial_state
    x_l, y_l = f64(p.launch_axes[:, 0]), f64(p.launch_axes[:, 1])
    th = math.radians(3.0)
    state = s._replace(v_p=jnp.asarray(72.2426 * (math.cos(th) * x_l + math.sin(th) * y_l)))
    with_b = _pn_deg(p, state)
    without_b = _pn_deg(p._replace(gravity_compensation=jnp.asarray(0.0)), state)
    assert np.all(np.abs(with_b) < 20.0) and np.all(np.abs(without_b) < 20.0)  # not saturated
    assert abs(without_b[0]) > 1.0  # the LOS rate term is not zero here
    g_p = np.linalg.norm(f64(gravity.gravity_mps2(s.r_p, MU, J2, RE)))
    expected = math.degrees(float(p.k2_rad_per_g)) * g_p / G0 * math.cos(th)
    assert with_b[0] - without_b[0] == pytest.approx(expected, rel=1e-10)


@pytest.mark.parametrize("w_z", [60.0, -60.0])
def test_pn_saturates_beta_on_its_own(scenario, w_z):
    """A lateral relative velocity saturates beta at +-20 deg; alpha is not touched (each angle is
    clipped on its own, not the total angle). At t0 Delta_z = 0, so w_z leaves eps_dot unchanged."""
    p, s = scenario.params, scenario.initial_state
    z_l = f64(p.launch_axes[:, 2])
    state = s._replace(v_e=s.v_e + jnp.asarray(w_z * z_l))
    delta = f64(frames.to_launch_axes(p.launch_axes, state.r_e - state.r_p))
    w = f64(frames.to_launch_axes(p.launch_axes, state.v_e - state.v_p))
    unsat_beta = math.degrees(float(p.k2_rad_per_g) * float(p.k1_s) * (delta[2] * w[0] - delta[0] * w[2]) / (delta[0] ** 2 + delta[2] ** 2))
    assert abs(unsat_beta) > 20.0
    alpha, beta = _pn_deg(p, state)
    assert beta == pytest.approx(math.copysign(20.0, unsat_beta), abs=1e-12)
    assert alpha == pytest.approx(10.0898, abs=1e-9)


@pytest.mark.parametrize("w_y,sign", [(80.0, 1.0), (-120.0, -1.0)])
def test_pn_saturates_alpha_on_its_own(scenario, w_y, sign):
    p, s = scenario.params, scenario.initial_state
    y_l = f64(p.launch_axes[:, 1])
    state = s._replace(v_e=s.v_e + jnp.asarray(w_y * y_l))
    alpha, beta = _pn_deg(p, state)
    assert alpha == pytest.approx(sign * 20.0, abs=1e-12)
    assert beta == pytest.approx(0.2869, abs=1e-9)  # eta_dot does not depend on w_y


# --- RK4 -------------------------------------------------------------------------------------


def test_rk4_one_step_is_the_classical_formula():
    """For y' = lam y one classical RK4 step multiplies by 1 + z + z^2/2 + z^3/6 + z^4/24, z = lam dt."""
    lam, dt = -1.3, 0.37
    y1, k1 = integrate.rk4_step(lambda y: lam * y, jnp.asarray(2.0), dt)
    z = lam * dt
    assert float(y1) == pytest.approx(2.0 * (1 + z + z**2 / 2 + z**3 / 6 + z**4 / 24), rel=1e-15)
    assert float(k1) == pytest.approx(lam * 2.0, rel=1e-15)


def _test_ode(y):
    """A pytree ODE with known solution from y0 = ((1, 0), 1): harmonic oscillator x = cos t,
    v = -sin t, and u' = u^2, u = 1/(1 - t)."""
    (x, v), u = y
    return ((v, -x), u * u)


def test_rk4_is_fourth_order_on_a_known_solution():
    step = jax.jit(lambda y, dt: integrate.rk4_step(_test_ode, y, dt)[0])
    t_end = 0.5
    errors, dts = [], []
    for n in (4, 8, 16, 32, 64):
        dt = t_end / n
        y = ((jnp.asarray(1.0), jnp.asarray(0.0)), jnp.asarray(1.0))
        for _ in range(n):
            y = step(y, dt)
        (x, v), u = y
        err = max(abs(float(x) - math.cos(t_end)), abs(float(v) + math.sin(t_end)), abs(float(u) - 1.0 / (1.0 - t_end)))
        errors.append(err)
        dts.append(dt)
    slope = np.polyfit(np.log(dts), np.log(errors), 1)[0]
    assert 3.8 < slope < 4.2, f"measured order {slope:.3f}, errors {errors}"


def _unrolled(f, y, dt, method):
    """The textbook RK4 and Heun steps, each stage written out (what integrate.py computed before its
    stages ran in a scan)."""
    tm = jax.tree_util.tree_map
    k1 = f(y)
    if method == "heun":
        k2 = f(tm(lambda yi, a: yi + dt * a, y, k1))
        return tm(lambda yi, a, b: yi + dt / 2.0 * (a + b), y, k1, k2), k1
    k2 = f(tm(lambda yi, a: yi + 0.5 * dt * a, y, k1))
    k3 = f(tm(lambda yi, a: yi + 0.5 * dt * a, y, k2))
    k4 = f(tm(lambda yi, a: yi + dt * a, y, k3))
    return tm(lambda yi, a, b, c, d: yi + dt / 6.0 * (a + 2.0 * b + 2.0 * c + d), y, k1, k2, k3, k4), k1


@pytest.mark.parametrize("method", ["rk4", "heun"])
def test_scanned_stages_are_the_unrolled_formula(scenario, method):
    """integrate.py runs the stages after the first in a lax.scan (their derivative traced once). Over 300
    steps of the engagement's dynamics every leaf, k1 included, is the unrolled formula's to
    rounding: XLA compiles the two forms' arithmetic apart, a few ulps a step (measured on this
    machine: at most 6e-16 of the leaf's largest component at the engagement's 0.01 s, 3e-14 at
    a 0.2 s step, twenty of the engagement's (a virtual engagement's long steps), where 60 s of
    flight amplify them). On a float32 pytree with a Python dt the leaves stay float32 and equal
    the unrolled formula's exactly."""
    p = scenario.params
    f = dyn.derivative(p, jnp.radians(jnp.asarray([16.0, 30.0])), jnp.radians(jnp.asarray([-5.0, 12.0])))
    s = scenario.initial_state
    y0 = dyn.Kinematics(s.r_e, s.v_e, s.r_p, s.v_p)
    ours = integrate.INTEGRATORS[method]

    def flight(step, dt):
        def body(y, _):
            y, k1 = step(f, y, dt)
            return y, (y, k1)

        return jax.lax.scan(body, y0, None, 300)[1]

    fly = jax.jit(flight, static_argnums=0)
    for scale, tol in ((1.0, 4e-15), (20.0, 2e-13)):
        dt = p.dt_s * scale
        a, b = fly(ours, dt), fly(lambda f, y, dt: _unrolled(f, y, dt, method), dt)
        for x, z in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
            x, z = np.asarray(x), np.asarray(z)
            assert np.all(np.abs(x - z) <= tol * np.abs(z).max(axis=-1, keepdims=True))
        assert float(jnp.linalg.norm(a[0].r_e[-1] - y0.r_e)) > 100.0  # the vehicles moved
    y32 = {"x": jnp.asarray([1.0, -0.5], jnp.float32), "v": jnp.asarray([0.25, 2.0], jnp.float32)}
    g = lambda y: {"x": y["v"], "v": -4.0 * y["x"] - 0.3 * y["v"] * y["v"]}  # noqa: E731
    a, b = ours(g, y32, 0.37), _unrolled(g, y32, 0.37, method)
    for x, z in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        assert x.dtype == jnp.float32 and np.array_equal(np.asarray(x), np.asarray(z))


@pytest.fixture(scope="module")
def engagement_integrator(scenario):
    """RK4 over the engagement's dynamics with commands held, (dt, n) as data: one compile."""
    p = scenario.params
    f = dyn.derivative(p, jnp.radians(jnp.asarray([16.0, 30.0])), jnp.radians(jnp.asarray([-5.0, 12.0])))

    @jax.jit
    def integ(y, dt, n):
        return jax.lax.fori_loop(0, n, lambda i, y: integrate.rk4_step(f, y, dt)[0], y)

    s = scenario.initial_state
    y0 = dyn.Kinematics(s.r_e, s.v_e, s.r_p, s.v_p)
    fine = integ(y0, 1.0 / 4000, 4000)
    return integ, y0, fine


def test_rk4_order_on_the_engagement_dynamics(engagement_integrator):
    """Over 1 s, commands held: the velocity error against a 4000-step solution falls as dt^4.
    (Velocities, not geocentric positions: at |r| = 6.4e6 m the positions' rounding floor, ~1e-8 m,
    is reached already at dt = 0.05 s.)"""
    integ, y0, fine = engagement_integrator
    ns = (5, 10, 20, 40)
    errors = []
    for n in ns:
        y = integ(y0, 1.0 / n, n)
        errors.append(max(float(jnp.linalg.norm(y.v_e - fine.v_e)), float(jnp.linalg.norm(y.v_p - fine.v_p))))
    slope = np.polyfit(np.log(1.0 / np.asarray(ns)), np.log(errors), 1)[0]
    assert 3.8 < slope < 4.2, f"measured order {slope:.3f}, errors {errors}"


def test_rk4_at_dt_is_converged_on_the_engagement(engagement_integrator):
    """At the engagement's dt = 0.01 s the integration error over 1 s is far below the millimetre
    the miss distance must keep."""
    integ, y0, fine = engagement_integrator
    y = integ(y0, 0.01, 100)
    for a, b in ((y.r_e, fine.r_e), (y.r_p, fine.r_p)):
        assert float(jnp.linalg.norm(a - b)) < 1e-6
    for a, b in ((y.v_e, fine.v_e), (y.v_p, fine.v_p)):
        assert float(jnp.linalg.norm(a - b)) < 1e-9
    # ... and the vehicles really moved: 1 s of flight at ~100 m/s with the commands above.
    assert float(jnp.linalg.norm(y.r_e - y0.r_e)) > 90.0
