"""A persistent PIQP workspace per game shape: set up once, then only the numbers change per solve.

CasADi's ``conic`` interface sets PIQP up from scratch and converts every matrix on every call;
here the scaled QP's nonzeros are produced by one CasADi function that writes straight into a
numpy buffer (no DM conversions), copied into CSC matrices whose structure never changes, and
handed to ``piqp.SparseSolver.update``. Setup (ordering, symbolic factorization, allocation)
happens once per shape and thread.

PIQP's problem is ``min 1/2 x'Px + c'x`` s.t. ``Ax = b`` (the dynamics rows), ``h_l <= Gx``
(the hyperplane rows) and ``x_l <= x <= x_u`` (the thrust boxes). Its multipliers map to CasADi's
convention (Lagrangian ``f + lam_a'(row values) + lam_x'z``) as ``lam_a = [y, z_u - z_l]`` and
``lam_x = z_bu - z_bl``; core/forward/scaling.py's formulas then take them to original units.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass

import casadi as ca
import numpy as np
import piqp
import scipy.sparse as sp

from core.forward.scaling import Scales
from core.forward.solution import QPSolution, QPStatus
from core.forward.template import QPTemplate

# Tight tolerances: on the scaled QP they cost no extra time and keep the independent KKT residual
# near 1e-8 on the paper and velocity-sweep cases; at 1e-10 the paper's already rises to ~3e-7, too
# close to the 1e-6 acceptance threshold. Small cases take 10-35 iterations, 6 robots x 300 steps
# over 100, so the cap stays at PIQP's default.
EPS = 1e-12
MAX_ITER = 250
# PIQP's KKT factorization, by cost form (medians of 30 solves, same run, iterations in brackets):
# - running costs: the block-tridiagonal (multistage) factorization exploits the stage-wise
#   variable order. Reference set-up N=2..6 (K=15): 0.46/0.94/1.06/1.75/2.7 ms against
#   sparse_ldlt's 0.52/1.20/1.97/3.47/5.5 ms; 6 robots x 300 steps 0.49 s (100) against 1.3 s (123).
# - terminal costs: every intermediate state has a zero Hessian block and multistage needs more
#   iterations: paper 2.1 ms (23) against 1.6 ms (16), 3D 5.9 ms (37) against 3.2 ms (16), and
#   the paper at K=120 hit the iteration limit (sparse_ldlt: 4.7 ms, 16).
KKT_SOLVERS = {"running": piqp.KKTSolver.sparse_multistage, "terminal": piqp.KKTSolver.sparse_ldlt}
_STATUS = {
    piqp.PIQP_SOLVED: QPStatus.SOLVED,
    piqp.PIQP_MAX_ITER_REACHED: QPStatus.MAX_ITERATIONS,
    piqp.PIQP_NUMERICS: QPStatus.NUMERICAL_FAILURE,
    piqp.PIQP_PRIMAL_INFEASIBLE: QPStatus.PRIMAL_INFEASIBLE,
    piqp.PIQP_DUAL_INFEASIBLE: QPStatus.DUAL_INFEASIBLE,
}


@dataclass
class _Block:
    """A sparse matrix whose nonzeros are the slice ``nz`` of the data buffer."""

    nz: slice
    matrix: sp.csc_matrix


class _ThreadState:
    """One thread's buffers, matrices and PIQP solver (PIQP workspaces are not shareable across threads)."""

    def __init__(self, workspace: PiqpWorkspace) -> None:
        self.arg = np.zeros(workspace.n_in)
        self.res = np.zeros(workspace.n_out)
        self.buffer, self.trigger = workspace.function.buffer()
        self.buffer.set_arg(0, memoryview(self.arg))
        self.buffer.set_res(0, memoryview(self.res))
        self.blocks = {
            name: _Block(nz, sp.csc_matrix((np.zeros(nz.stop - nz.start), rows.copy(), colind.copy()), shape=shape))
            for name, (nz, rows, colind, shape) in workspace.structure.items()
        }
        self.solver: piqp.SparseSolver | None = None


class PiqpWorkspace:
    """PIQP on the scaled QP of one template, via a persistent ``piqp.SparseSolver``."""

    def __init__(self, template: QPTemplate) -> None:
        t = template
        self.template = template
        n_z, n_rows, n_dyn = t.shape.n_variables, t.constraints.shape[0], t.n_dynamics_rows
        self.n_z, self.n_dyn, self.n_hyp = n_z, n_dyn, n_rows - n_dyn
        columns, rows, cost = ca.SX.sym("S", n_z), ca.SX.sym("R", n_rows), ca.SX.sym("c")
        gradient, row_values, f0 = t.at_zero
        hessian = ca.triu(cost * (ca.diag(columns) @ t.hessian @ ca.diag(columns)))
        jacobian = ca.diag(rows) @ t.constraint_jacobian @ ca.diag(columns)
        lower = rows * (ca.DM(t.lower) - row_values)
        matrices = {"P": hessian, "A": jacobian[:n_dyn, :], "G": jacobian[n_dyn:, :]}
        pieces, offset, self.structure = [], 0, {}
        for name, matrix in matrices.items():
            sparsity = matrix.sparsity()
            nonzeros = matrix.nonzeros()
            self.structure[name] = (
                slice(offset, offset + len(nonzeros)), np.array(sparsity.row(), dtype=np.int32),
                np.array(sparsity.colind(), dtype=np.int32), matrix.shape,
            )
            pieces.extend(nonzeros)
            offset += len(nonzeros)
        vectors = {
            "c": cost * columns * gradient, "b": lower[:n_dyn], "h_l": lower[n_dyn:],
            "x_l": t.lower_bounds / columns, "x_u": t.upper_bounds / columns, "f0": f0,
        }
        self.slices = {}
        for name, vector in vectors.items():
            size = vector.shape[0]
            self.slices[name] = slice(offset, offset + size)
            pieces.append(vector)
            offset += size
        inputs = ca.vertcat(t.p, columns, rows, cost)
        self.n_in, self.n_out = inputs.shape[0], offset
        self.function = ca.Function("piqp_data", [inputs], [ca.vertcat(*pieces)])
        self._input_slices = (t.layout.size, t.layout.size + n_z, t.layout.size + n_z + n_rows)
        self._local = threading.local()

    def _state(self) -> _ThreadState:
        state = getattr(self._local, "state", None)
        if state is None:
            state = self._local.state = _ThreadState(self)
        return state

    def solve(self, p: np.ndarray, scales: Scales) -> QPSolution:
        state = self._state()
        a, b, c = self._input_slices
        state.arg[:a], state.arg[a:b], state.arg[b:c], state.arg[c] = p, scales.columns, scales.rows, scales.cost
        start = time.perf_counter()
        state.trigger()
        res = state.res
        for block in state.blocks.values():
            block.matrix.data[:] = res[block.nz]
        s = self.slices
        data = {
            "P": state.blocks["P"].matrix, "c": res[s["c"]], "A": state.blocks["A"].matrix, "b": res[s["b"]],
            "x_l": res[s["x_l"]], "x_u": res[s["x_u"]],
        }
        if self.n_hyp:
            data.update(G=state.blocks["G"].matrix, h_l=res[s["h_l"]], h_u=np.full(self.n_hyp, np.inf))
        if state.solver is None:
            solver = piqp.SparseSolver()
            solver.settings.eps_abs = solver.settings.eps_rel = EPS
            solver.settings.max_iter = MAX_ITER
            solver.settings.kkt_solver = KKT_SOLVERS[self.template.shape.goal_cost]
            solver.settings.num_threads = 1  # the machine's cores serve concurrent requests instead
            solver.setup(**data)
            state.solver = solver
        else:
            state.solver.update(**data)
        status = state.solver.solve()
        elapsed = (time.perf_counter() - start) * 1e3
        result = state.solver.result
        lam_rows = np.concatenate([result.y, result.z_u - result.z_l]) if self.n_hyp else np.asarray(result.y)
        x = np.asarray(result.x)
        p_matrix = state.blocks["P"].matrix
        # 1/2 x'Px + c'x from the upper triangle: x'Px = 2 x'(triu P)x - x'diag(P)x.
        quadratic = 2 * x @ (p_matrix @ x) - x @ (p_matrix.diagonal() * x)
        objective = (0.5 * quadratic + res[s["c"]] @ x) / scales.cost + res[s["f0"]][0]
        return QPSolution(
            z=x * scales.columns,
            lam_a=lam_rows * scales.rows / scales.cost,
            lam_x=(np.asarray(result.z_bu) - np.asarray(result.z_bl)) / (scales.cost * scales.columns),
            objective=float(objective),
            status=_STATUS.get(status, QPStatus.OTHER),
            solver="piqp",
            detail="" if status in _STATUS else status.name.lower(),
            iterations=int(result.info.iter),
            solve_ms=elapsed,
        )
