"""The paper's noise study: learn (omega, rho) from noisy equilibria of the paper scenario.

    python -m core.experiments.noise_study [--seeds 20] [--sigmas 0 1 5 10 20] [--methods auto adam]

For each sigma and seed: the truth's equilibrium plus N(0, sigma^2) on every state component
(positions in m and velocities in m/s, k = 0..K, as in the paper), learned from the paper's guess
(0.008, 10). Per sigma and method it prints the median [IQR] of omega, rho and of the
reconstruction error D = (1/(N(K+1))) sum_i sum_k ||p_true - p_learned||^2 (docs/model.md), the
coverage of the 95% intervals, and the median time per learn.
"""

from __future__ import annotations

import argparse

import numpy as np

import core
from core.experiments.setups import observation_of, paper_scenario, with_hyperplanes

GUESS = (0.008, 10.0)


def reconstruction_error_m2(truth_result, learned_result) -> float:
    if learned_result is None or learned_result.status != "solved":
        return float("nan")
    true = np.array([r.positions_m for r in truth_result.robots])
    got = np.array([r.positions_m for r in learned_result.robots])
    return float(np.sum((true - got) ** 2) / (true.shape[0] * true.shape[1]))


def _quartiles(values) -> str:
    values = np.asarray(values, dtype=float)
    q1, median, q3 = np.nanpercentile(values, [25, 50, 75])
    return f"{median:.5g} [{q3 - q1:.2g}]"


def run(sigmas, seeds: int, methods) -> list[dict]:
    truth = paper_scenario()
    omega_true, rho_true = truth["hyperplanes"][0]["rotation_rate_rad_s"], truth["hyperplanes"][0]["koz_radius_m"]
    guess = with_hyperplanes(truth, *GUESS)
    truth_result = core.solve(truth)
    rows = []
    for sigma in sigmas:
        for method in methods:
            omegas, rhos, errors, covered, times = [], [], [], [], []
            for seed in range(seeds):
                observation = observation_of(truth, noise_m=sigma, seed=seed)
                request = {"scenario": guess, "observation": observation, "learn": {"method": method}}
                result = core.learn(request)
                plane = result.hyperplanes[0]
                omegas.append(plane.rotation_rate_rad_s)
                rhos.append(plane.koz_radius_m)
                errors.append(reconstruction_error_m2(truth_result, result.trajectory))
                if plane.rotation_rate_ci95 and plane.koz_radius_ci95:
                    covered.append((plane.rotation_rate_ci95[0] <= omega_true <= plane.rotation_rate_ci95[1],
                                    plane.koz_radius_ci95[0] <= rho_true <= plane.koz_radius_ci95[1]))
                times.append(result.diagnostics.learn_ms)
            coverage = np.mean(covered, axis=0) if covered else (float("nan"), float("nan"))
            rows.append({
                "sigma": sigma, "method": method, "omega": _quartiles(omegas), "rho": _quartiles(rhos),
                "abs_domega": float(np.median(np.abs(np.array(omegas) - omega_true))),
                "D": _quartiles(errors), "coverage": f"{coverage[0]:.2f} / {coverage[1]:.2f}",
                "ms": float(np.median(times)),
            })
            print_row(rows[-1], flush=True)
    return rows


HEADER = "| sigma | method | omega median [IQR] | rho median [IQR] (m) | median abs dOmega | D median [IQR] (m^2) | CI95 coverage omega / rho | ms per learn |"


def print_row(row: dict, flush: bool = False) -> None:
    print(f"| {row['sigma']:g} | {row['method']} | {row['omega']} | {row['rho']} | {row['abs_domega']:.2e} | {row['D']} | "
          f"{row['coverage']} | {row['ms']:.0f} |", flush=flush)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=20)
    parser.add_argument("--sigmas", type=float, nargs="+", default=[0.0, 1.0, 5.0, 10.0, 20.0])
    parser.add_argument("--methods", nargs="+", default=["auto", "adam"], choices=["auto", "adam"])
    args = parser.parse_args()
    print(HEADER)
    print("|" + "|".join("---" for _ in HEADER.split("|")[1:-1]) + "|")
    run(args.sigmas, args.seeds, args.methods)


if __name__ == "__main__":
    main()
