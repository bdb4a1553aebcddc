"""The service is a door, not a solver: no numerical libraries in it, and core never imports it."""

from __future__ import annotations

import pytest

from tests.test_architecture import imported_top_levels

NUMERICAL = {"numpy", "scipy", "casadi"}


def test_service_does_no_maths():
    assert imported_top_levels("service") & NUMERICAL == set(), "geometry belongs in core.geometry"


@pytest.mark.parametrize("package", ["core", "schemas"])
def test_nothing_below_imports_the_service(package):
    assert "service" not in imported_top_levels(package)
