"""The chief's Hill frame (RIC) to the inertial EME2000 frame, for a circular chief orbit.

RIC: x radial (from the Earth's centre through the chief), y along-track (the chief's velocity on a
circular orbit), z cross-track (the orbit normal, r x v). The chief moves on the circular orbit of
``altitude_km`` with the mean motion n = sqrt(mu / a^3) of the HCW dynamics (same mu, same Earth
radius), its plane set by the inclination i and the right ascension of the ascending node Omega, and
its place on it by the argument of latitude u(t) = u0 + n t.

The RIC basis in inertial axes is the columns of Q(t) = R3(Omega) R1(i) R3(u(t)) (active rotations),
and a deputy at relative position rho and velocity rho_dot (RIC, metres) is at

    r = r_chief + Q rho,        v = v_chief + Q (rho_dot + w x rho),    w = (0, 0, n)

the w x rho term being the frame's own rotation. docs/frames.md states the same for users.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from core.model.dynamics import EARTH_RADIUS_KM, mean_motion_rad_s

_KM_PER_M = 1e-3


@dataclass(frozen=True)
class CircularChiefOrbit:
    """A circular orbit, by its altitude and orientation in EME2000 at the epoch (t = 0)."""

    altitude_km: float
    inclination_deg: float
    raan_deg: float
    arg_latitude_deg: float

    @property
    def radius_km(self) -> float:
        return EARTH_RADIUS_KM + self.altitude_km

    @property
    def mean_motion_rad_s(self) -> float:
        return mean_motion_rad_s(self.altitude_km)

    def ric_basis(self, times_s: ArrayLike) -> np.ndarray:
        """Q(t) for each time: shape (N, 3, 3), columns the radial, along-track and cross-track unit vectors."""
        u = np.radians(self.arg_latitude_deg) + self.mean_motion_rad_s * np.asarray(times_s, dtype=float)
        inclination, raan = np.radians(self.inclination_deg), np.radians(self.raan_deg)
        orientation = _rotation_z(raan) @ _rotation_x(inclination)
        in_plane = np.zeros((u.size, 3, 3))
        in_plane[:, 0, 0], in_plane[:, 0, 1] = np.cos(u), -np.sin(u)
        in_plane[:, 1, 0], in_plane[:, 1, 1] = np.sin(u), np.cos(u)
        in_plane[:, 2, 2] = 1.0
        return orientation @ in_plane

    def chief_state_km(self, times_s: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
        """The chief's EME2000 position (km) and velocity (km/s) at each time, shapes (N, 3)."""
        basis = self.ric_basis(times_s)
        speed_km_s = self.radius_km * self.mean_motion_rad_s  # circular: v = n a
        return self.radius_km * basis[:, :, 0], speed_km_s * basis[:, :, 1]


def ric_to_eme2000(orbit: CircularChiefOrbit, times_s: ArrayLike, positions_m: ArrayLike,
                   velocities_m_s: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    """A deputy's RIC states (metres, m/s; planar rows get z = 0) as EME2000 positions (km) and velocities (km/s)."""
    rho_km = as_spatial(positions_m) * _KM_PER_M
    rho_dot_km_s = as_spatial(velocities_m_s) * _KM_PER_M
    n = orbit.mean_motion_rad_s
    # w x rho with w = (0, 0, n): the velocity an observer fixed in the rotating frame would not see.
    frame_rotation = np.column_stack([-n * rho_km[:, 1], n * rho_km[:, 0], np.zeros(len(rho_km))])
    basis = orbit.ric_basis(times_s)
    chief_r, chief_v = orbit.chief_state_km(times_s)
    position = chief_r + np.einsum("nij,nj->ni", basis, rho_km)
    velocity = chief_v + np.einsum("nij,nj->ni", basis, rho_dot_km_s + frame_rotation)
    return position, velocity


# Rows of plain floats, for the exports: the service formats numbers but does no arithmetic on arrays.
StateRows = list[list[float]]


def ric_states_km(positions_m: ArrayLike, velocities_m_s: ArrayLike) -> tuple[StateRows, StateRows]:
    """RIC states (m, m/s; planar rows get z = 0) in km and km/s, the OEM's units."""
    return (as_spatial(positions_m) * _KM_PER_M).tolist(), (as_spatial(velocities_m_s) * _KM_PER_M).tolist()


def eme2000_states_km(orbit: CircularChiefOrbit, times_s: ArrayLike, positions_m: ArrayLike,
                      velocities_m_s: ArrayLike) -> tuple[StateRows, StateRows]:
    """``ric_to_eme2000`` as rows of floats."""
    position, velocity = ric_to_eme2000(orbit, times_s, positions_m, velocities_m_s)
    return position.tolist(), velocity.tolist()


def chief_states_km(orbit: CircularChiefOrbit, times_s: ArrayLike) -> tuple[StateRows, StateRows]:
    """``CircularChiefOrbit.chief_state_km`` as rows of floats."""
    position, velocity = orbit.chief_state_km(times_s)
    return position.tolist(), velocity.tolist()


def spatial_rows(rows: ArrayLike) -> StateRows:
    """``as_spatial`` as rows of floats."""
    return as_spatial(rows).tolist()


def as_spatial(rows: ArrayLike) -> np.ndarray:
    """Rows of 2 or 3 components as rows of 3: a planar plan lies in the chief's orbital plane (z = 0)."""
    array = np.atleast_2d(np.asarray(rows, dtype=float))
    if array.shape[1] == 3:
        return array
    if array.shape[1] != 2:
        raise ValueError(f"expected rows of 2 or 3 components, got {array.shape[1]}")
    return np.column_stack([array, np.zeros(len(array))])


def _rotation_x(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def _rotation_z(angle: float) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
