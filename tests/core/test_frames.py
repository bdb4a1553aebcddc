"""RIC -> EME2000 against an independent conversion: the chief's state from the textbook element
formulas, the RIC basis built from that r and v, and the frame's rotation as (r x v) / |r|^2 in inertial axes."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from core.frames import CircularChiefOrbit, ric_to_eme2000
from core.model.dynamics import EARTH_MU_KM3_S2, EARTH_RADIUS_KM

POSITION_TOLERANCE_KM = 1e-6
VELOCITY_TOLERANCE_KM_S = 1e-9
ORBITS = [
    CircularChiefOrbit(altitude_km=400.0, inclination_deg=51.6, raan_deg=30.0, arg_latitude_deg=10.0),
    CircularChiefOrbit(altitude_km=35786.0, inclination_deg=0.0, raan_deg=0.0, arg_latitude_deg=0.0),
    CircularChiefOrbit(altitude_km=700.0, inclination_deg=98.2, raan_deg=-120.0, arg_latitude_deg=275.0),
]


def chief_by_elements(orbit: CircularChiefOrbit, t_s: float) -> tuple[np.ndarray, np.ndarray]:
    """r and v of a circular orbit written out from (a, i, Omega, u): the textbook component formulas."""
    a = EARTH_RADIUS_KM + orbit.altitude_km
    n = np.sqrt(EARTH_MU_KM3_S2 / a**3)
    i, raan = np.radians(orbit.inclination_deg), np.radians(orbit.raan_deg)
    u = np.radians(orbit.arg_latitude_deg) + n * t_s
    r = a * np.array([np.cos(raan) * np.cos(u) - np.sin(raan) * np.sin(u) * np.cos(i),
                      np.sin(raan) * np.cos(u) + np.cos(raan) * np.sin(u) * np.cos(i),
                      np.sin(u) * np.sin(i)])
    v = a * n * np.array([-np.cos(raan) * np.sin(u) - np.sin(raan) * np.cos(u) * np.cos(i),
                          -np.sin(raan) * np.sin(u) + np.cos(raan) * np.cos(u) * np.cos(i),
                          np.cos(u) * np.sin(i)])
    return r, v


def independent_ric_to_inertial(orbit, t_s, rho_m, rho_dot_m_s):
    r, v = chief_by_elements(orbit, t_s)
    radial = r / np.linalg.norm(r)
    cross = np.cross(r, v) / np.linalg.norm(np.cross(r, v))
    along = np.cross(cross, radial)
    basis = np.column_stack([radial, along, cross])
    omega = np.cross(r, v) / np.dot(r, r)  # the frame's angular velocity, inertial axes
    rho = basis @ (np.asarray(rho_m) / 1000.0)
    return r + rho, v + basis @ (np.asarray(rho_dot_m_s) / 1000.0) + np.cross(omega, rho)


@pytest.mark.parametrize("orbit", ORBITS)
def test_deputy_states_match_the_independent_conversion(orbit):
    rng = np.random.default_rng(7)
    times = np.linspace(0.0, 5000.0, 23)
    positions = rng.uniform(-500.0, 500.0, (23, 3))
    velocities = rng.uniform(-2.0, 2.0, (23, 3))
    got_r, got_v = ric_to_eme2000(orbit, times, positions, velocities)
    for k, t in enumerate(times):
        want_r, want_v = independent_ric_to_inertial(orbit, t, positions[k], velocities[k])
        assert np.max(np.abs(got_r[k] - want_r)) < POSITION_TOLERANCE_KM
        assert np.max(np.abs(got_v[k] - want_v)) < VELOCITY_TOLERANCE_KM_S


def test_a_planar_plan_lies_in_the_orbit_plane():
    orbit = ORBITS[0]
    times = np.array([0.0, 100.0])
    planar_r, planar_v = ric_to_eme2000(orbit, times, [[10.0, -20.0], [30.0, 5.0]], [[0.1, 0.2], [0.0, -0.3]])
    spatial_r, spatial_v = ric_to_eme2000(orbit, times, [[10.0, -20.0, 0.0], [30.0, 5.0, 0.0]],
                                          [[0.1, 0.2, 0.0], [0.0, -0.3, 0.0]])
    np.testing.assert_array_equal(planar_r, spatial_r)
    np.testing.assert_array_equal(planar_v, spatial_v)
    with pytest.raises(ValueError, match="2 or 3 components"):
        ric_to_eme2000(orbit, times[:1], [[1.0]], [[1.0]])


@pytest.mark.parametrize("orbit", ORBITS)
def test_the_chief_is_a_circular_orbit_of_the_given_altitude(orbit):
    period_s = 2 * np.pi / orbit.mean_motion_rad_s
    times = np.linspace(0.0, period_s, 50)
    r, v = orbit.chief_state_km(times)
    a = EARTH_RADIUS_KM + orbit.altitude_km
    np.testing.assert_allclose(np.linalg.norm(r, axis=1), a, rtol=1e-13)
    np.testing.assert_allclose(np.linalg.norm(v, axis=1), np.sqrt(EARTH_MU_KM3_S2 / a), rtol=1e-13)
    np.testing.assert_allclose(np.einsum("ij,ij->i", r, v) / (a * np.linalg.norm(v[0])), 0.0, atol=1e-13)
    # Gravity alone carries the chief along these states: integrate the two-body equations from t = 0.
    def two_body(_t, state):
        position = state[:3]
        return np.concatenate([state[3:], -EARTH_MU_KM3_S2 * position / np.linalg.norm(position) ** 3])
    integrated = solve_ivp(two_body, (0.0, period_s), np.concatenate([r[0], v[0]]), t_eval=times,
                           rtol=1e-13, atol=1e-10, method="DOP853")
    assert np.max(np.abs(integrated.y[:3].T - r)) < POSITION_TOLERANCE_KM
    # After one period it is back where it started, and the state at t=0 is the elements' own.
    np.testing.assert_allclose(r[-1], r[0], atol=POSITION_TOLERANCE_KM)
    start_r, start_v = chief_by_elements(orbit, 0.0)
    np.testing.assert_allclose(r[0], start_r, atol=POSITION_TOLERANCE_KM)
    np.testing.assert_allclose(v[0], start_v, atol=VELOCITY_TOLERANCE_KM_S)
