"""Hill–Clohessy–Wiltshire relative dynamics, discretized exactly with a zero-order hold.

Frame (RTN): x radial (away from Earth), y along-track, z cross-track. SI units throughout.
State per robot: planar ``[x, y, vx, vy]``, or 3D ``[x, y, z, vx, vy, vz]``; control is the thrust
force in newtons, one component per axis.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
from scipy.linalg import expm

EARTH_MU_KM3_S2 = 398600.4418
EARTH_RADIUS_KM = 6378.137


def mean_motion_rad_s(altitude_km: float) -> float:
    """n = sqrt(mu / a^3) of a circular reference orbit at ``altitude_km`` above the equatorial radius."""
    semi_major_axis_km = EARTH_RADIUS_KM + altitude_km
    return float(np.sqrt(EARTH_MU_KM3_S2 / semi_major_axis_km**3))


def continuous_hcw(mean_motion: float, mass_kg: float, dims: int) -> tuple[np.ndarray, np.ndarray]:
    """Continuous-time (A_c, B_c) with the thrust force in N as input (so B_c carries 1/m)."""
    n = mean_motion
    if dims == 2:
        stiffness = np.array([[3 * n**2, 0.0], [0.0, 0.0]])
        coriolis = np.array([[0.0, 2 * n], [-2 * n, 0.0]])
    elif dims == 3:
        stiffness = np.diag([3 * n**2, 0.0, -(n**2)])
        coriolis = np.array([[0.0, 2 * n, 0.0], [-2 * n, 0.0, 0.0], [0.0, 0.0, 0.0]])
    else:
        raise ValueError(f"dims must be 2 or 3, got {dims}")
    zeros, eye = np.zeros((dims, dims)), np.eye(dims)
    a_c = np.block([[zeros, eye], [stiffness, coriolis]])
    b_c = np.vstack([zeros, eye / mass_kg])
    return a_c, b_c


def discrete_hcw(mean_motion: float, dt_s: float, mass_kg: float, dims: int) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold (A, B): the top blocks of expm([[A_c, B_c], [0, 0]] * dt)."""
    a, b = _unit_mass_discretization(mean_motion, dt_s, dims)
    # B is linear in 1/mass: one cached unit-mass discretization serves every robot.
    return a.copy(), b / mass_kg


@lru_cache(maxsize=256)
def _unit_mass_discretization(mean_motion: float, dt_s: float, dims: int) -> tuple[np.ndarray, np.ndarray]:
    # Cached because scipy's expm costs milliseconds, more than the QP solve it feeds.
    a_c, b_c = continuous_hcw(mean_motion, 1.0, dims)
    n_state, n_input = b_c.shape
    augmented = np.zeros((n_state + n_input, n_state + n_input))
    augmented[:n_state, :n_state] = a_c
    augmented[:n_state, n_state:] = b_c
    transition = expm(augmented * dt_s)
    return transition[:n_state, :n_state], transition[:n_state, n_state:]
