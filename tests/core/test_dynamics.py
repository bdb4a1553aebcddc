"""HCW discretization against the closed-form state-transition matrix (Clohessy–Wiltshire)."""

import numpy as np
import pytest

from core.model.dynamics import discrete_hcw, mean_motion_rad_s

TOLERANCE = 1e-9


def closed_form(n: float, tau: float, mass: float):
    """Closed-form ZOH matrices for the state [x, y, z, vx, vy, vz] with force input."""
    s, c, nt = np.sin(n * tau), np.cos(n * tau), n * tau
    a = np.zeros((6, 6))
    a[0, [0, 3, 4]] = [4 - 3 * c, s / n, 2 * (1 - c) / n]
    a[1, [0, 1, 3, 4]] = [6 * (s - nt), 1, -2 * (1 - c) / n, (4 * s - 3 * nt) / n]
    a[2, [2, 5]] = [c, s / n]
    a[3, [0, 3, 4]] = [3 * n * s, c, 2 * s]
    a[4, [0, 3, 4]] = [-6 * n * (1 - c), -2 * s, 4 * c - 3]
    a[5, [2, 5]] = [-n * s, c]
    b = np.zeros((6, 3))
    b[0, :2] = [(1 - c) / n**2, 2 * (nt - s) / n**2]
    b[1, :2] = [-2 * (nt - s) / n**2, 4 * (1 - c) / n**2 - 1.5 * tau**2]
    b[2, 2] = (1 - c) / n**2
    b[3, :2] = [s / n, 2 * (1 - c) / n]
    b[4, :2] = [-2 * (1 - c) / n, 4 * s / n - 3 * tau]
    b[5, 2] = s / n
    return a, b / mass


def test_mean_motion_at_400_km():
    assert mean_motion_rad_s(400.0) == pytest.approx(1.1314e-3, rel=1e-4)


@pytest.mark.parametrize("dt_s,mass_kg", [(5.0, 100.0), (10.0, 100.0), (60.0, 250.0)])
def test_3d_matches_closed_form(dt_s, mass_kg):
    n = mean_motion_rad_s(400.0)
    a, b = discrete_hcw(n, dt_s, mass_kg, 3)
    a_ref, b_ref = closed_form(n, dt_s, mass_kg)
    np.testing.assert_allclose(a, a_ref, rtol=TOLERANCE, atol=TOLERANCE)
    np.testing.assert_allclose(b, b_ref, rtol=1e-7, atol=1e-12)
    # docs/model.md's two spot checks.
    assert a[0, 0] == pytest.approx(4 - 3 * np.cos(n * dt_s), rel=1e-12)
    assert b[0, 0] == pytest.approx((1 - np.cos(n * dt_s)) / (mass_kg * n**2), rel=1e-9)


def test_planar_is_the_in_plane_block_of_3d():
    n = mean_motion_rad_s(400.0)
    a3, b3 = discrete_hcw(n, 5.0, 100.0, 3)
    a2, b2 = discrete_hcw(n, 5.0, 100.0, 2)
    plane = [0, 1, 3, 4]
    np.testing.assert_allclose(a2, a3[np.ix_(plane, plane)], atol=1e-14)
    np.testing.assert_allclose(b2, b3[np.ix_(plane, [0, 1])], atol=1e-14)
    # z decoupled from the plane.
    assert np.all(a3[np.ix_([2, 5], plane)] == 0) and np.all(a3[np.ix_(plane, [2, 5])] == 0)


def test_rejects_other_dims():
    with pytest.raises(ValueError, match="dims must be 2 or 3"):
        discrete_hcw(1e-3, 5.0, 100.0, 4)
