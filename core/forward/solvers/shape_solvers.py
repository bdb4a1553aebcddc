"""The solver paths of one game shape, set up once and reused: the Riccati interior point, PIQP
(scaled and raw), IPOPT, and the soft mode's slack QP. The infeasibility certificate is
core/forward/certificate.py.

Multiplier signs follow CasADi: the Lagrangian is ``f + lam_x'z + lam_a'(Az)``; a positive entry
means the upper bound is active, a negative one the lower bound. A hyperplane row (lower bound 0)
therefore has multiplier ``mu = -lam_a >= 0``.
"""

from __future__ import annotations

import time
from functools import cached_property

import casadi as ca
import numpy as np

from core.forward.scaling import Scales, problem_scales
from core.forward.shape_cache import SHAPE_CACHE, SOLVER_BYTES_PER_ENTRY, qp_size
from core.forward.solution import QPSolution, QPStatus
from core.forward.solvers.piqp_workspace import EPS as PIQP_TOLERANCE
from core.forward.solvers.piqp_workspace import MAX_ITER as PIQP_MAX_ITERATIONS
from core.forward.solvers.piqp_workspace import PiqpWorkspace
from core.forward.solvers.riccati_ipm import solve_riccati
from core.forward.template import QPTemplate, new_template
from core.model.game import GameParameters, GameShape

# PIQP: measured fastest of the CasADi conic plugins on these problems (benchmarks/). The game's
# fast path calls it directly through a persistent workspace (piqp_workspace.py, where its
# tolerances are explained); the soft mode's CasADi interface uses the same ones.
PIQP_OPTIONS = {"eps_abs": PIQP_TOLERANCE, "eps_rel": PIQP_TOLERANCE, "max_iter": PIQP_MAX_ITERATIONS}
IPOPT_OPTIONS = {
    "tol": 1e-12,
    "acceptable_tol": 1e-10,
    "max_iter": 3000,
    "print_level": 0,
    "sb": "yes",
    "hessian_constant": "yes",
    "jac_c_constant": "yes",
    "jac_d_constant": "yes",
    "mu_strategy": "adaptive",
    # The bounds as posed (by default IPOPT relaxes each by 1e-8 of itself), and complementarity to its
    # scaled tol alone: the unscaled default of 1e-4 stopped it where the hyperplane multipliers are
    # ~1e-9 (the paper at dt 600 s: 1.4 m from the optimum), far short of the KKT check's complementarity.
    "bound_relax_factor": 0.0,
    "compl_inf_tol": 1e-18,
    # A bound on the fallback's time: hitting it is a 'failed' whose notes name IPOPT's own verdict.
    "max_wall_time": 120.0,
}
# Penalties per metre of violation tried in turn by the soft mode (see Solvers.solve_soft).
SOFT_PENALTIES = (1e3, 1e5, 1e7)


def _iterations(stats: dict) -> int | None:
    for key in ("iter_count", "iterations", "n_iter", "simplex_iteration_count", "ipm_iteration_count"):
        if key in stats:
            try:
                count = int(stats[key])
            except (TypeError, ValueError):
                return None
            return count if count >= 0 else None  # some plugins report -1 for "not counted"
    return None


def _casadi_status(stats: dict) -> QPStatus:
    """A CasADi plugin's stop in QPStatus terms; its own text stays in the solution's ``detail``."""
    if stats.get("success", False):
        return QPStatus.SOLVED
    text = str(stats.get("return_status", "")).lower()
    if "iteration" in text:
        return QPStatus.MAX_ITERATIONS
    if "infeasible" in text:
        return QPStatus.PRIMAL_INFEASIBLE
    return QPStatus.OTHER


class Solvers:
    """The numeric solvers of one shape, created once and reused for every scenario of that shape."""

    def __init__(self, shape: GameShape) -> None:
        self.shape = shape

    @cached_property
    def template(self) -> QPTemplate:
        """The CasADi template, built on first use: the Riccati path needs none, and building it
        costs ~0.3 s for the paper, which a one-off solve (the CLI, a service's first job of a
        shape) would otherwise pay."""
        return new_template(self.shape)

    @cached_property
    def _piqp_workspace(self) -> PiqpWorkspace:
        """PIQP through a persistent workspace on the scaled QP (piqp_workspace.py)."""
        return PiqpWorkspace(self.template)

    @cached_property
    def _variable_bounds(self) -> ca.Function:
        """p -> (lbx, ubx): the thrust boxes alone, for the IPOPT fallback."""
        t = self.template
        return ca.Function("variable_bounds", [t.p], [t.lower_bounds, t.upper_bounds])

    @cached_property
    def _ipopt(self) -> ca.Function:
        t = self.template
        nlp = {"x": t.z, "p": t.p, "f": t.cost, "g": t.constraints}
        return ca.nlpsol("ipopt_game", "ipopt", nlp, {"ipopt": IPOPT_OPTIONS, "print_time": False, "error_on_fail": False})

    @cached_property
    def _slack_problem(self) -> tuple[ca.Function, ca.Function, ca.Function]:
        """Slacks s >= 0 on the hyperplane rows (rows become H + s >= 0).

        Returns the soft QP's data (min J + penalty * sum s) and PIQP and IPOPT solvers for it.
        """
        t = self.template
        n_hyp = t.shape.n_hyperplane_rows
        n_dyn = t.n_dynamics_rows
        slacks = ca.SX.sym("s", n_hyp)
        penalty = ca.SX.sym("penalty")
        z_ext = ca.vertcat(t.z, slacks)
        constraints = ca.vertcat(t.constraints[:n_dyn], t.constraints[n_dyn:] + slacks)
        zero = ca.DM.zeros(z_ext.shape)
        a_ext = ca.jacobian(constraints, z_ext)
        c0 = ca.substitute(constraints, z_ext, zero)
        lbx = ca.vertcat(t.lower_bounds, ca.DM.zeros(n_hyp))
        ubx = ca.vertcat(t.upper_bounds, ca.inf * ca.DM.ones(n_hyp))
        common = [a_ext, ca.DM(t.lower) - c0, ca.DM(t.upper) - c0, lbx, ubx]
        cost_ext = t.cost + penalty * ca.sum1(slacks)
        h_ext = ca.hessian(cost_ext, z_ext)[0]
        g_ext = ca.substitute(ca.gradient(cost_ext, z_ext), z_ext, zero)
        f0 = ca.substitute(cost_ext, z_ext, zero)
        soft = ca.Function("soft_data", [t.p, penalty], [h_ext, g_ext, *common, f0])
        soft_piqp = ca.conic(
            "piqp_soft", "piqp", {"h": h_ext.sparsity(), "a": a_ext.sparsity()},
            {"piqp": PIQP_OPTIONS, "error_on_fail": False, "print_time": False},
        )
        soft_ipopt = ca.nlpsol(
            "ipopt_soft", "ipopt", {"x": z_ext, "p": ca.vertcat(t.p, penalty), "f": cost_ext, "g": constraints},
            {"ipopt": IPOPT_OPTIONS, "print_time": False, "error_on_fail": False},
        )
        return soft, soft_piqp, soft_ipopt

    def solve_piqp(self, p: np.ndarray, params: GameParameters, *, scaled: bool = True) -> QPSolution:
        """PIQP on the scaled (or raw) QP; the answer is returned in the original units and sign convention."""
        if scaled:
            scales = problem_scales(self.template.shape, params)
        else:
            n_rows = self.template.constraints.shape[0]
            scales = Scales(np.ones(self.template.shape.n_variables), np.ones(n_rows), 1.0)
        return self._piqp_workspace.solve(p, scales)

    def solve_riccati(self, params: GameParameters, *, for_sensitivities: bool = True) -> QPSolution:
        """The structured interior point on the same QP (riccati_ipm.py)."""
        return solve_riccati(self.shape, params, for_sensitivities=for_sensitivities)

    def solve_ipopt(self, p: np.ndarray, z_start: np.ndarray | None = None) -> QPSolution:
        t = self.template
        lbx, ubx = self._variable_bounds(p)
        start = time.perf_counter()
        result = self._ipopt(
            x0=np.zeros(t.shape.n_variables) if z_start is None else z_start,
            p=p, lbx=lbx, ubx=ubx, lbg=t.lower, ubg=t.upper,
        )
        elapsed = (time.perf_counter() - start) * 1e3
        stats = self._ipopt.stats()
        return QPSolution(
            z=np.asarray(result["x"]).ravel(),
            lam_a=np.asarray(result["lam_g"]).ravel(),
            lam_x=np.asarray(result["lam_x"]).ravel(),
            objective=float(result["f"]),
            status=_casadi_status(stats),
            solver="ipopt",
            detail=str(stats.get("return_status", "")),
            iterations=_iterations(stats),
            solve_ms=elapsed,
        )

    def solve_soft(self, p: np.ndarray, least_violation_m: float) -> QPSolution | None:
        """The least-violating plan: min J + penalty*sum(s), the penalty raised until sum(s) reaches phase 1's minimum.

        An L1 penalty is exact once it exceeds the largest hyperplane multiplier, so a finite
        penalty gives the least total violation and, among those plans, the least cost.
        """
        soft, soft_piqp, soft_ipopt = self._slack_problem
        n_z = self.template.shape.n_variables
        n_rows = self.template.constraints.shape[0]
        allowance = 1e-6 * max(1.0, least_violation_m)
        for penalty in SOFT_PENALTIES:
            h, g, a, lba, uba, lbx, ubx, f0 = soft(p, penalty)
            start = time.perf_counter()
            result = soft_piqp(h=h, g=g, a=a, lba=lba, uba=uba, lbx=lbx, ubx=ubx)
            stats, solver = soft_piqp.stats(), "piqp-soft"
            if not stats.get("success", False):
                result = soft_ipopt(x0=np.zeros(lbx.shape[0]), p=np.append(p, penalty), lbx=lbx, ubx=ubx,
                                    lbg=self.template.lower, ubg=self.template.upper)
                result = {"x": result["x"], "lam_a": result["lam_g"], "lam_x": result["lam_x"], "cost": result["f"] - f0}
                stats, solver = soft_ipopt.stats(), "ipopt-soft"
            elapsed = (time.perf_counter() - start) * 1e3
            if not stats.get("success", False):
                continue
            x = np.asarray(result["x"]).ravel()
            if x[n_z:].sum() <= least_violation_m + allowance:
                slack_cost = penalty * x[n_z:].sum()
                return QPSolution(
                    z=x[:n_z],
                    lam_a=np.asarray(result["lam_a"]).ravel()[:n_rows],
                    lam_x=np.asarray(result["lam_x"]).ravel()[:n_z],
                    objective=float(result["cost"]) + float(f0) - slack_cost,
                    status=QPStatus.SOLVED, solver=solver, detail=str(stats.get("return_status", "")),
                    iterations=_iterations(stats), solve_ms=elapsed,
                )
        return None


def solvers_for(shape: GameShape) -> Solvers:
    """One Solvers per game shape, kept within the memory budget of core/forward/shape_cache.py (its
    CasADi template and solver set-ups are built only when a path needs them)."""
    return SHAPE_CACHE.get(("solvers", shape), lambda: Solvers(shape), SOLVER_BYTES_PER_ENTRY * qp_size(shape))
