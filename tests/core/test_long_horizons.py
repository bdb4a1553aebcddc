"""Long horizons on the fast path: the paper scenario at 5 s steps up to K = 2000 (1.8 orbits), with its
rotating plane and with a fixed one (omega = 0, up to K = 1000), answered by the Riccati interior
point, accepted by the independent KKT check and at the objective of an independent IPOPT solve.

IPOPT (benchmarks/naive_opti.py, tol 1e-12) takes 2-30 s at these horizons, so the everyday suite
compares with it live at K = 300 (rotating plane) and with its recorded objectives elsewhere;
``test_the_recorded_objectives_are_ipopts`` recomputes those (KEEPOUT_SLOW_TESTS=1, ~80 s).
PIQP is no second opinion here: it stops at its iteration limit from K = 300 on.
"""


import pytest

import core
from benchmarks.naive_opti import solve_with_opti
from core.forward.acceptance import ACCEPTANCE_TOLERANCE
from core.model.scenario import as_scenario
from tests.builders import paper_scenario

ROTATING, FIXED = paper_scenario()["hyperplanes"][0]["rotation_rate_rad_s"], 0.0
# solve_with_opti(scenario, ipopt_options={"tol": 1e-12}) on the scenarios below, all 'success'.
IPOPT_OBJECTIVES = {
    (300, FIXED): 14692.640671748028,
    (1000, ROTATING): 12856.947797288592,
    (1000, FIXED): 14692.640650393598,
    (2000, ROTATING): 8306.251782797592,
    (2000, FIXED): 14692.640649045603,
}


def _paper(steps: int, rotation_rate: float) -> dict:
    scenario = paper_scenario()
    scenario.update(steps=steps, dt_s=5.0, name=f"paper-{steps}")
    scenario["hyperplanes"][0]["rotation_rate_rad_s"] = rotation_rate
    return scenario


def _ipopt_objective(scenario: dict) -> float:
    objective, _, success = solve_with_opti(as_scenario(scenario), ipopt_options={"tol": 1e-12})
    assert success
    return objective


# With a fixed plane at K = 2000 the check's own rounding is ~3e-7 and any double-precision answer
# reads ~1e-6 (goal pull ~1e9 times the thrust gradients), so that case is left out.
@pytest.mark.parametrize("steps, rotation_rate", [(300, ROTATING), (1000, ROTATING), (2000, ROTATING), (300, FIXED), (1000, FIXED)],
                         ids=["300-rotating", "1000-rotating", "2000-rotating", "300-fixed", "1000-fixed"])
def test_the_fast_path_answers_long_horizons(steps, rotation_rate):
    scenario = _paper(steps, rotation_rate)
    result = core.solve(scenario)
    assert result.status == "solved", result.message
    assert result.diagnostics.solver == "riccati-ipm", result.diagnostics.notes
    assert result.diagnostics.kkt_residual <= ACCEPTANCE_TOLERANCE
    reference = IPOPT_OBJECTIVES.get((steps, rotation_rate)) or _ipopt_objective(scenario)
    assert result.diagnostics.objective == pytest.approx(reference, rel=1e-6)


# IPOPT at K = 1000 and 2000 takes ~80 s: a long check, run by .ci/run after the everyday suite.
@pytest.mark.reliability
@pytest.mark.parametrize("key", list(IPOPT_OBJECTIVES), ids=lambda key: f"{key[0]}-{'fixed' if key[1] == 0 else 'rotating'}")
def test_the_recorded_objectives_are_ipopts(key):
    assert _ipopt_objective(_paper(*key)) == pytest.approx(IPOPT_OBJECTIVES[key], rel=1e-9)
