"""The Riccati kernel's square-root sweep (_factorize_root) and its classical sweep, step by step, against the
same recursion in 60-digit decimals (tests/core/square_root_reference.py, run with numba's JIT disabled so
that the kernel's internal functions can be called one by one): barrier weights spread over two decades,
and over fourteen, as late iterations leave them."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def errors() -> dict:
    environment = {**os.environ, "NUMBA_DISABLE_JIT": "1"}
    completed = subprocess.run([sys.executable, "-m", "tests.core.square_root_reference"], cwd=ROOT, env=environment,
                               capture_output=True, text=True, timeout=300, check=True)
    return json.loads(completed.stdout)


@pytest.mark.parametrize("case", ["paper-moderate", "paper-extreme", "reference-4-moderate", "reference-4-extreme"])
def test_the_square_root_sweep_gives_the_exact_factors(errors, case):
    factor, gain = errors[case]["root"]
    assert factor < 1e-14 and gain < 1e-14


@pytest.mark.parametrize("case", ["paper-moderate", "reference-4-moderate"])
def test_both_sweeps_agree_where_the_weights_are_moderate(errors, case):
    factor, gain = errors[case]["classical"]
    assert factor < 1e-14 and gain < 1e-14


@pytest.mark.parametrize("case", ["paper-extreme", "reference-4-extreme"])
def test_the_square_root_sweep_keeps_its_accuracy_where_the_classical_one_loses_digits(errors, case):
    """P - g'g is a difference of terms ~1e11 apart here: the classical sweep's gains lose 3-4 digits."""
    assert errors[case]["root"][1] * 10 < errors[case]["classical"][1]
