"""The Riccati kernel's two sweeps against the same recursion in 60-digit decimal arithmetic, run with
numba's JIT disabled (the kernel's internal functions are then plain Python and can be called one by
one): ``python -m tests.core.square_root_reference`` prints, per case, each sweep's largest per-step
relative error in L (H_uu's Cholesky factor) and in G = L^-1 B'P_{k+1} A, as JSON.
tests/core/test_square_root_sweep.py runs it in a subprocess with NUMBA_DISABLE_JIT=1."""

from __future__ import annotations

import json
from decimal import Decimal, getcontext

import numpy as np

from core.experiments.setups import paper_scenario, reference_scenario
from core.forward.solvers import blas, riccati_ipm
from core.forward.solvers import riccati_kernel as kernel
from core.model.scenario import as_scenario, game_parameters, game_shape

getcontext().prec = 60
NXR, D = 4, 2  # planar robots


def _stage_data(scenario: dict):
    checked = as_scenario(scenario)
    problem, couples, _ = riccati_ipm.stage_problem(game_shape(checked), game_parameters(checked))
    a, b, drift, x0, q, r, normals, offsets, u_max, _, _ = problem
    return kernel.StageData(a, b, drift, q, couples, normals, offsets, r, u_max, blas.routines()), x0


def _decimal(matrix) -> np.ndarray:
    return np.vectorize(lambda value: Decimal(float(value)), otypes=[object])(np.asarray(matrix))


def _reference(data, ws) -> tuple[list, list]:
    """Per step k (from K-1 down): L and G of the textbook recursion P_k = Q_k + A'PA - G'G, in decimals."""
    n_robots = data.b.shape[0]
    n_x, n_u = n_robots * NXR, n_robots * D
    a = _decimal(np.kron(np.eye(n_robots), data.a))
    b = np.full((n_x, n_u), Decimal(0), dtype=object)
    for r in range(n_robots):
        b[r * NXR:(r + 1) * NXR, r * D:(r + 1) * D] = _decimal(data.b[r])

    def stage(k):
        p = np.full((n_x, n_x), Decimal(0), dtype=object)
        for i in range(n_x):
            p[i, i] += Decimal(float(data.q_diag[k, i]))
        for c in range(data.couples.shape[0]):
            row = np.full(n_x, Decimal(0), dtype=object)
            for j in range(2):
                row[data.couples[c, 0] * NXR + j] += Decimal(float(data.normals[k, c, j]))
                row[data.couples[c, 1] * NXR + j] -= Decimal(float(data.normals[k, c, j]))
            p = p + Decimal(float(ws.sigma_h[k, c])) * np.outer(row, row)
        return p

    steps = data.q_diag.shape[0] - 1
    p, factors, gains = stage(steps), [], []
    for k in range(steps - 1, -1, -1):
        huu = b.T.dot(p).dot(b)
        for i in range(n_u):
            huu[i, i] += Decimal(float(data.r_diag[i] + ws.sigma_lo[k, i] + ws.sigma_hi[k, i]))
        lower = np.full((n_u, n_u), Decimal(0), dtype=object)
        for i in range(n_u):
            for j in range(i + 1):
                acc = huu[i, j] - sum((lower[i, m] * lower[j, m] for m in range(j)), Decimal(0))
                lower[i, j] = acc.sqrt() if i == j else acc / lower[j, j]
        hux = b.T.dot(p).dot(a)
        g = np.full((n_u, n_x), Decimal(0), dtype=object)
        for i in range(n_u):
            g[i] = (hux[i] - sum((lower[i, m] * g[m] for m in range(i)), np.full(n_x, Decimal(0), dtype=object))) / lower[i, i]
        factors.append(np.array(lower.tolist(), dtype=float))
        gains.append(np.array(g.tolist(), dtype=float))
        if k:
            p = stage(k) + a.T.dot(p).dot(a) - g.T.dot(g)
    return factors[::-1], gains[::-1]


def _errors(data, factors, gains, reference_factors, reference_gains, gains_are_g):
    """Largest per-step relative error of the kernel's L (stored with 1/L_ii on its diagonal) and G."""
    n_robots = data.b.shape[0]
    transition = np.kron(np.eye(n_robots), data.a)
    worst_factor = worst_gain = 0.0
    for k, (exact_l, exact_g) in enumerate(zip(reference_factors, reference_gains, strict=True)):
        stored = np.tril(factors[k], -1)
        stored[np.diag_indices_from(stored)] = 1.0 / np.diag(factors[k])
        gain = gains[k] @ transition if gains_are_g else gains[k]
        worst_factor = max(worst_factor, float(np.abs(stored - exact_l).max() / np.abs(exact_l).max()))
        worst_gain = max(worst_gain, float(np.abs(gain - exact_g).max() / max(np.abs(exact_g).max(), 1e-300)))
    return worst_factor, worst_gain


def run() -> dict:
    rng = np.random.default_rng(7)
    results = {}
    for name, scenario, steps in (("paper", paper_scenario(), 8), ("reference-4", reference_scenario(4), 6)):
        scenario["steps"] = steps
        for weights, exponents in (("moderate", (-1.0, 1.0, -1.0, 1.0)), ("extreme", (-3.0, 11.0, -2.0, 8.0))):
            data, x0 = _stage_data(scenario)
            ws = kernel._allocate(steps, data.q_diag.shape[1], data.r_diag.shape[0], data.couples.shape[0], data.b.shape[0])
            kernel._start(data, ws, x0, NXR, D)
            kernel._barrier_weights(ws)
            # Barrier weights spread over decades, as late iterations leave them (rows binding, rows slack).
            ws.sigma_h[1:] *= 10.0 ** rng.uniform(exponents[0], exponents[1], ws.sigma_h[1:].shape)
            ws.sigma_lo[:] *= 10.0 ** rng.uniform(exponents[2], exponents[3], ws.sigma_lo.shape)
            reference = _reference(data, ws)
            lost = bool(kernel._factorize(data, ws, NXR, D, 0))
            classical = _errors(data, ws.factors.copy(), ws.gains.copy(), *reference, gains_are_g=True)
            kernel._factorize_root(data, ws, NXR, D, 0)
            root = _errors(data, ws.factors.copy(), ws.gains.copy(), *reference, gains_are_g=False)
            results[f"{name}-{weights}"] = {"lost": lost, "classical": classical, "root": root}
    return results


if __name__ == "__main__":
    print(json.dumps(run()))
