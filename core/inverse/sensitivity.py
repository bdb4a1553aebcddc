"""Implicit differentiation of the game's equilibrium with respect to its packed parameters p.

At a solved equilibrium the QP's KKT conditions, restricted to the active set, are a square
system of equations F(w*, p) = 0 in w = (z, lambda_active):

    grad_z f(z; p) + C(p)' lambda_active = 0        (stationarity, CasADi's sign convention)
    C(p) z - b_active(p)                 = 0        (dynamics, binding hyperplanes, binding thrust bounds)

Differentiating it gives dw/dp = -(dF/dw)^{-1} dF/dp, with dF/dw = [[H, C'], [C, 0]] the KKT matrix
(the constraints are linear in z, so the Lagrangian's Hessian is the cost's H). One sparse LU
factorization of that matrix serves every parameter column. The map z*(p) is only piecewise smooth:
where a row binds with a (near-)zero multiplier, or nearly binds, the derivative is one-sided and
the row is reported as degenerate.

Multiplier signs follow CasADi (see core/forward/solution.py): the Lagrangian is f + lam_g'g + lam_x'z, so a
hyperplane row (lower bound) has lam <= 0 and a thrust bound's multiplier has the sign of its side.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass
from functools import cached_property
from typing import Literal

import casadi as ca
import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla

from core.errors import ForwardSolveError, SolverFaultError
from core.forward.acceptance import ACCEPTANCE_TOLERANCE
from core.forward.pipeline import Equilibrium, solve_game, states_from_z, unpack
from core.forward.shape_cache import SENSITIVITY_BYTES_PER_ENTRY, SHAPE_CACHE, qp_size
from core.forward.solution import QPSolution, QPStatus
from core.forward.template import QPTemplate, build_template
from core.inverse import band_lu
from core.model.game import GameParameters, GameShape, ParameterLayout
from core.model.indices import indices_for

# Complementarity is judged on normalized quantities: a gap over the problem's length (or thrust)
# scale, a multiplier over the largest multiplier / cost-gradient entry. A row binds when its
# normalized multiplier exceeds its normalized gap. It is degenerate (weakly active) when both are
# below this level: the derivative there is one-sided.
DEGENERACY_LEVEL = 1e-6
# Relative slack allowed to the active-set solution's feasibility and multiplier signs.
ACTIVE_SET_TOLERANCE = 1e-9
# Rounds of add-violated / drop-wrong-sign corrections of the interior-point active set.
MAX_ACTIVE_SET_ROUNDS = 8
# ... of a guessed active set (sensitivity_from_active_set): a neighbour's set that needs more
# rounds is far off, and the interior point is cheaper than further rounds.
MAX_GUESSED_ROUNDS = 3
# ... and a guess whose first correction adds or drops this many rows and bounds is given up at once:
# on sigma-5 learns of the paper scenario 30 of 34 such guesses failed after all their rounds (and
# the 4 others settled in 3-4 solves), while 99% of those that settled changed fewer than 15.
MAX_FIRST_CORRECTION = 15
# Shift of the multiplier block, relative to the KKT matrix's largest entry, used only when the
# binding rows are linearly dependent (LICQ fails) and the plain factorization is singular.
DUAL_REGULARIZATION = 1e-10
# ParametricMCPs.jl's rule, kept to measure against: a row is active iff its multiplier > 1e-3.
FIXED_THRESHOLD = 1e-3
# Column ordering of the sparse LU: minimum degree on A'A gave the least fill (11k vs 14k for COLAMD)
# and the fastest factorization (0.7 ms vs 1.4 ms) on the paper scenario's 917-row KKT matrix.
ORDERING = "MMD_ATA"
# Half bandwidth up to which the stage-interleaved KKT matrix is factorized as a band (LAPACK).
MAX_BAND = 96
# Relative residual a banded solve must reach on a probe right-hand side to be trusted.
BAND_CHECK = 1e-8


@dataclass(frozen=True)
class ActiveSet:
    """Which inequality rows bind at a solution."""

    hyperplane_rows: np.ndarray  # indices among the hyperplane rows (couple-major, k=1..K) that bind
    box_entries: np.ndarray  # indices into z whose thrust bound binds
    box_sides: np.ndarray  # +1 upper (+u_max), -1 lower (-u_max), per box entry
    degenerate_hyperplane_rows: np.ndarray  # one-sided derivative: tiny multiplier and tiny gap
    degenerate_box_entries: np.ndarray

    @property
    def n_degenerate(self) -> int:
        return len(self.degenerate_hyperplane_rows) + len(self.degenerate_box_entries)


@dataclass
class Sensitivity:
    """Derivatives of one equilibrium with respect to the selected columns of p."""

    columns: np.ndarray  # indices into p
    dz_dp: np.ndarray  # (n_variables, n_columns)
    dstates_dp: np.ndarray  # (N, K+1, 2*dims, n_columns), unshifted states, x_0 included
    active_set: ActiveSet
    z: np.ndarray  # the active-set solution the derivative was taken at
    states: np.ndarray  # (N, K+1, 2*dims) of that solution, unshifted
    confirmed: bool  # the active-set solution is feasible with correctly signed multipliers
    regularized: bool  # LICQ failed and the dual-regularized system was solved
    # What a nearby parameter's active set is predicted from (sensitivity_from_active_set): p here,
    # and the binding rows' and bounds' multipliers (CasADi's signs) with their derivatives.
    p: np.ndarray | None = None
    row_multipliers: np.ndarray | None = None  # (binding hyperplane rows,)
    d_row_multipliers_dp: np.ndarray | None = None  # (binding hyperplane rows, n_columns)
    box_multipliers: np.ndarray | None = None  # (box entries,)
    d_box_multipliers_dp: np.ndarray | None = None


class SensitivityTemplate:
    """Symbolic parameter derivatives of one game shape's KKT conditions, built once (sensitivity_for)."""

    def __init__(self, template: QPTemplate) -> None:
        self.template = template
        # Per instance, so dropping the instance from the shape cache frees its functions too.
        self._jacobians: dict[tuple[int, ...], _Buffered] = {}
        self._direct: dict[tuple[int, ...], np.ndarray] = {}
        self._qp_data = _Buffered(template.qp_data)
        self._pattern = _QPPattern.of(self._qp_data, template)

    def qp_numbers(self, p: np.ndarray) -> _QPNumbers:
        """The QP of one parameter vector, its sparsity read once per shape (the values only per call)."""
        h, g, a, lba, _, lbx, ubx, _ = self._qp_data(p)
        return _QPNumbers.from_pattern(self._pattern, h, g, a, lba, lbx, ubx)

    def parameter_jacobians(self, columns: tuple[int, ...]) -> Callable[..., list[np.ndarray]]:
        """(z, p, lam_g) -> dense (d grad_z L / dp_cols, dc/dp_cols, d ubx/dp_cols).

        H and dc/dz come from ``qp_data``; only these mixed derivatives need the multipliers. lam_x
        enters grad_z L linearly with a constant coefficient, so it drops out of d/dp.
        """
        if columns not in self._jacobians:
            self._jacobians[columns] = _Buffered(self._build_jacobians(columns))
        return self._jacobians[columns].dense

    def direct_state_derivative(self, columns: tuple[int, ...]) -> np.ndarray:
        """d(states)/dp[columns] apart from dz/dp (read only): the same for every equilibrium of the shape."""
        if columns not in self._direct:
            self._direct[columns] = _direct_state_derivative(self.template.shape, self.template.layout, columns)
        return self._direct[columns]

    def _build_jacobians(self, columns: tuple[int, ...]) -> ca.Function:
        t = self.template
        lam_g = ca.SX.sym("lam_g", t.constraints.shape[0])
        selected = t.p[list(columns)]
        grad_lagrangian = ca.gradient(t.cost + ca.dot(lam_g, t.constraints), t.z)
        return ca.Function(
            "kkt_parameter_jacobians",
            [t.z, t.p, lam_g],
            [ca.jacobian(grad_lagrangian, selected), ca.jacobian(t.constraints, selected), ca.jacobian(t.upper_bounds, selected)],
        )


def sensitivity_for(shape: GameShape) -> SensitivityTemplate:
    return SHAPE_CACHE.get(("sensitivity", shape), lambda: SensitivityTemplate(build_template(shape)),
                           SENSITIVITY_BYTES_PER_ENTRY * qp_size(shape))


class _Buffered:
    """A CasADi function evaluated into preallocated arrays of its outputs' nonzeros.

    Reading a DM's nonzeros through Python lists cost more than the evaluation itself (2 ms of the
    2.4 ms per QP on the paper scenario); the buffer writes them straight into numpy. One buffer per
    thread, since a buffer's arrays are shared by every call on it.
    """

    def __init__(self, function: ca.Function) -> None:
        self.function = function
        self.sparsities = [function.sparsity_out(i) for i in range(function.n_out())]
        self._entries = [(np.asarray(s.row(), dtype=int), np.asarray(s.get_col(), dtype=int)) for s in self.sparsities]
        self._local = threading.local()

    def __call__(self, *args: np.ndarray) -> list[np.ndarray]:
        state = getattr(self._local, "state", None)
        if state is None:
            buffer, trigger = self.function.buffer()
            inputs = [np.zeros(self.function.sparsity_in(i).nnz()) for i in range(self.function.n_in())]
            outputs = [np.zeros(s.nnz()) for s in self.sparsities]
            for i, array in enumerate(inputs):
                buffer.set_arg(i, memoryview(array))  # type: ignore[call-arg, arg-type]  # the stub lacks the one-argument form
            for i, array in enumerate(outputs):
                buffer.set_res(i, memoryview(array))  # type: ignore[call-arg, arg-type]
            state = self._local.state = (buffer, trigger, inputs, outputs)
        _, trigger, inputs, outputs = state
        for slot, value in zip(inputs, args, strict=True):
            slot[:] = np.asarray(value, dtype=float).ravel(order="F")
        trigger()
        return [array.copy() for array in outputs]

    def dense(self, *args: np.ndarray) -> list[np.ndarray]:
        """The outputs as dense matrices (what ca.densify gives)."""
        out = []
        for values, sparsity, (rows, cols) in zip(self(*args), self.sparsities, self._entries, strict=True):
            dense = np.zeros(sparsity.shape)
            dense[rows, cols] = values
            out.append(dense)
        return out


# Order of a stage's entries in the banded KKT matrix (_solve_on_active_set).
_DYNAMICS_ROW, _THRUST, _HYPERPLANE_ROW, _STATE, _BOUND_ROW = range(5)
_KINDS = 5


@dataclass(frozen=True)
class _QPPattern:
    """The sparsity of one shape's H and A, and the orders the solves read them in, computed once."""

    n: int
    n_rows: int
    h_indices: np.ndarray  # CSC
    h_indptr: np.ndarray
    h_coo: tuple[np.ndarray, np.ndarray]  # (rows, cols) in CSC order, as h.tocoo() gives
    a_csr_order: np.ndarray  # A's CSC nonzeros in CSR order
    a_indices: np.ndarray  # CSR
    a_indptr: np.ndarray
    a_coo: tuple[np.ndarray, np.ndarray]  # (rows, cols) in CSR order, as a.tocoo() gives
    row_stages: np.ndarray
    variable_kinds: np.ndarray  # _THRUST or _STATE per entry of z
    n_dynamics_rows: int
    stage_dim: int

    @cached_property
    def variable_keys(self) -> np.ndarray:
        """Each entry of z's place in the banded order (_solve_on_active_set): stage * _KINDS + kind."""
        return np.arange(self.n) // self.stage_dim * _KINDS + self.variable_kinds

    @staticmethod
    def of(qp_data: _Buffered, template: QPTemplate) -> _QPPattern:
        h_sparsity, a_sparsity = qp_data.sparsities[0], qp_data.sparsities[2]
        h_csc = sp.csc_matrix((np.ones(h_sparsity.nnz()), np.asarray(h_sparsity.row()), np.asarray(h_sparsity.colind())),
                              shape=h_sparsity.shape)
        h_coo = h_csc.tocoo()
        order = sp.csc_matrix((np.arange(a_sparsity.nnz(), dtype=float), np.asarray(a_sparsity.row()),
                               np.asarray(a_sparsity.colind())), shape=a_sparsity.shape).tocsr()
        a_coo = order.tocoo()
        last = np.zeros(order.shape[0], dtype=int)
        filled = np.diff(order.indptr) > 0
        if filled.any():
            last[filled] = np.maximum.reduceat(order.indices, order.indptr[:-1][filled])
        stage_dim = template.shape.stage_dim
        kinds = np.full(h_sparsity.shape[0], _THRUST)
        kinds[indices_for(template.shape).states.ravel()] = _STATE
        return _QPPattern(h_sparsity.shape[0], a_sparsity.shape[0], h_csc.indices, h_csc.indptr, (h_coo.row, h_coo.col),
                          order.data.astype(int), order.indices, order.indptr, (a_coo.row, a_coo.col), last // stage_dim,
                          kinds, template.n_dynamics_rows, stage_dim)


@dataclass
class _QPNumbers:
    """The QP of one parameter vector: min 1/2 z'Hz + g'z s.t. lba <= Az <= uba, lbx <= z <= ubx.

    H and A are kept as their nonzeros on the shape's pattern, and multiplied in triplets (what
    scipy's matvecs sum, in their order): building scipy matrices per QP cost ~9 ms per learn.
    """

    h_values: np.ndarray  # H's nonzeros in CSC order (the pattern's h_coo)
    g: np.ndarray
    a_values: np.ndarray  # A's nonzeros in CSR order (the pattern's a_coo)
    lba: np.ndarray
    lbx: np.ndarray
    ubx: np.ndarray
    n_dynamics_rows: int
    stage_dim: int
    pattern: _QPPattern

    @staticmethod
    def from_pattern(pattern: _QPPattern, h: np.ndarray, g: np.ndarray, a: np.ndarray, lba: np.ndarray,
                     lbx: np.ndarray, ubx: np.ndarray) -> _QPNumbers:
        """From the nonzeros of H and A (CasADi's CSC order) and the vectors."""
        return _QPNumbers(h, g, a[pattern.a_csr_order], lba, lbx, ubx, pattern.n_dynamics_rows, pattern.stage_dim, pattern)

    @property
    def h(self) -> sp.csc_matrix:
        p = self.pattern
        return sp.csc_matrix((self.h_values, p.h_indices, p.h_indptr), shape=(p.n, p.n))

    @property
    def a(self) -> sp.csr_matrix:
        p = self.pattern
        return sp.csr_matrix((self.a_values, p.a_indices, p.a_indptr), shape=(p.n_rows, p.n))

    def cost_gradient(self, z: np.ndarray) -> np.ndarray:
        """H z + g."""
        rows, cols = self.pattern.h_coo
        return np.bincount(rows, weights=self.h_values * z[cols], minlength=self.pattern.n) + self.g

    @cached_property
    def boxed(self) -> np.ndarray:
        """Indices into z of the entries with a (finite) thrust bound."""
        return np.flatnonzero(np.isfinite(self.ubx))

    @property
    def row_stages(self) -> np.ndarray:
        """The stage of each constraint row: that of the last variable it touches."""
        return self.pattern.row_stages

    @property
    def h_triplets(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return self.pattern.h_coo[0], self.pattern.h_coo[1], self.h_values

    @property
    def a_triplets(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return self.pattern.a_coo[0], self.pattern.a_coo[1], self.a_values

    def hyperplane_margins(self, z: np.ndarray) -> np.ndarray:
        p, d = self.pattern, self.n_dynamics_rows
        start = int(p.a_indptr[d])
        rows, cols = p.a_coo[0][start:] - d, p.a_coo[1][start:]
        return np.bincount(rows, weights=self.a_values[start:] * z[cols], minlength=p.n_rows - d) - self.lba[d:]


@dataclass
class _Scales:
    length: float  # m: largest |z| entry, at least 1
    thrust: float  # N: largest thrust bound
    multiplier: float  # largest |grad f|, |lambda| entry

    @staticmethod
    def of(qp: _QPNumbers, z: np.ndarray, lam_a: np.ndarray, lam_x: np.ndarray) -> _Scales:
        grad_f = qp.cost_gradient(z)
        multiplier = max(float(np.abs(grad_f).max(initial=0.0)), float(np.abs(lam_a).max(initial=0.0)),
                         float(np.abs(lam_x).max(initial=0.0)), 1e-300)
        return _Scales(max(float(np.abs(z).max(initial=0.0)), 1.0), float(np.abs(qp.ubx[qp.boxed]).max(initial=1.0)), multiplier)


def _box_gaps(qp: _QPNumbers, z: np.ndarray, boxed: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Gap to the nearer thrust bound of each boxed entry, and which side that is."""
    upper_gap, lower_gap = qp.ubx[boxed] - z[boxed], z[boxed] - qp.lbx[boxed]
    return np.minimum(upper_gap, lower_gap), np.where(upper_gap <= lower_gap, 1.0, -1.0)


def _initial_guess(qp: _QPNumbers, solution: QPSolution) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Scale-aware reading of the interior-point answer: binds iff normalized |lambda| > normalized gap."""
    scales = _Scales.of(qp, solution.z, solution.lam_a, solution.lam_x)
    d = qp.n_dynamics_rows
    margins = np.maximum(qp.hyperplane_margins(solution.z), 0.0) / scales.length
    rows = np.flatnonzero(np.abs(solution.lam_a[d:]) / scales.multiplier > margins)
    boxed = qp.boxed
    gap, side = _box_gaps(qp, solution.z, boxed)
    binding = np.abs(solution.lam_x[boxed]) / scales.multiplier > np.maximum(gap, 0.0) / scales.thrust
    return rows, boxed[binding], side[binding]


def _fixed_threshold_guess(qp: _QPNumbers, solution: QPSolution) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    d = qp.n_dynamics_rows
    rows = np.flatnonzero(np.abs(solution.lam_a[d:]) > FIXED_THRESHOLD)
    boxed = qp.boxed
    _, side = _box_gaps(qp, solution.z, boxed)
    binding = np.abs(solution.lam_x[boxed]) > FIXED_THRESHOLD
    return rows, boxed[binding], side[binding]


@dataclass
class _ActiveSolve:
    """The QP solved on a guessed active set: one factorization, reusable for the derivative."""

    rows: np.ndarray  # all constraint rows in the system: dynamics, then binding hyperplanes
    boxes: np.ndarray
    sides: np.ndarray
    solve: Callable[[np.ndarray], np.ndarray]
    regularized: bool
    z: np.ndarray
    lam_a: np.ndarray  # full length, zero off the active set
    lam_x: np.ndarray
    # What both _corrections and _degenerate read of this solution, measured once.
    scales: _Scales
    margins: np.ndarray  # of the hyperplane rows
    box_gap: np.ndarray  # per entry of qp.boxed, with the nearer bound's side
    box_side: np.ndarray


def _solve_on_active_set(qp: _QPNumbers, hyperplane_rows, boxes, sides) -> _ActiveSolve:
    """[[H, C'], [C, 0]] [z; lambda] = [-g; b]: the QP with its binding rows as equalities."""
    n, d = qp.pattern.n, qp.n_dynamics_rows
    rows = np.concatenate([np.arange(d), d + np.asarray(hyperplane_rows, dtype=int)])
    boxes = np.asarray(boxes, dtype=int)
    m = len(rows) + len(boxes)
    # Assemble in triplets, once: scipy's block constructors cost more than the factorization here.
    # Every dynamics row is in the system, first and in order (A's CSR entries before a_indptr[d]):
    # only the hyperplane rows' entries are selected.
    new_row = np.full(qp.pattern.n_rows, -1)
    new_row[rows] = np.arange(len(rows))
    a = qp.a_triplets
    start = int(qp.pattern.a_indptr[d])
    keep = np.flatnonzero(new_row[a[0][start:]] >= 0) + start
    c_rows = np.concatenate([a[0][:start], new_row[a[0][keep]], len(rows) + np.arange(len(boxes))])
    c_cols = np.concatenate([a[1][:start], a[1][keep], boxes])
    c_vals = np.concatenate([a[2][:start], a[2][keep], np.ones(len(boxes))])
    h = qp.h_triplets
    triplets = (np.concatenate([h[0], n + c_rows, c_cols]), np.concatenate([h[1], c_cols, n + c_rows]),
                np.concatenate([h[2], c_vals, c_vals]))
    # Within a stage: the dynamics rows that define its states (from the previous stage's states
    # and its thrusts), its thrusts, the hyperplane rows on its states, the states, then the thrusts'
    # bound rows. Each row then sits next to the variables it couples: half bandwidth 14 on the paper
    # scenario, the least of the 120 orders of these five kinds (against 19 for thrusts, bounds,
    # dynamics, states, hyperplanes, and 34 with every row after the stage's variables), and the
    # banded LU's cost goes with the square of the band.
    # Sorted by stage, then kind, stably (a radix sort of one small integer key: what np.lexsort on
    # the pair gives, in a third of its time).
    kinds = np.concatenate([np.full(d, _DYNAMICS_ROW), np.full(len(rows) - d, _HYPERPLANE_ROW), np.full(len(boxes), _BOUND_ROW)])
    stages = np.concatenate([qp.row_stages[rows], boxes // qp.stage_dim])
    order = np.argsort(np.concatenate([qp.pattern.variable_keys, stages * _KINDS + kinds]), kind="stable")
    bounds = np.where(np.asarray(sides) > 0, qp.ubx[boxes], qp.lbx[boxes])
    solve, regularized, w = _factorize(triplets, n, m, order, np.concatenate([-qp.g, qp.lba[rows], bounds]))
    lam_a = np.zeros(qp.pattern.n_rows)
    lam_a[rows] = w[n:n + len(rows)]
    lam_x = np.zeros(n)
    lam_x[boxes] = w[n + len(rows):]
    z = w[:n]
    box_gap, box_side = _box_gaps(qp, z, qp.boxed)
    return _ActiveSolve(rows, boxes, np.asarray(sides, dtype=float), solve, regularized, z, lam_a, lam_x,
                        _Scales.of(qp, z, lam_a, lam_x), qp.hyperplane_margins(z), box_gap, box_side)


def _factorize(triplets: tuple[np.ndarray, np.ndarray, np.ndarray], n: int, m: int, order: np.ndarray,
               rhs: np.ndarray) -> tuple[Callable[[np.ndarray], np.ndarray], bool, np.ndarray]:
    """One LU of the KKT matrix (given as row, column, value triplets), as a solve function, whether
    it had to be regularized, and the solution for ``rhs``.

    ``order`` interleaves each stage's variables with the rows that end in it, which puts the matrix
    in a band about a stage wide (14 on the paper scenario's ~950 rows): a banded LU (LAPACK's
    algorithm, compiled in core/inverse/band_lu.py) then factorizes it with no fill-reducing
    ordering, in a fraction of a general sparse LU's time.
    Wider bands (many robots or couples) and singular matrices go to SuperLU.
    """
    rows, cols, vals = triplets
    size = n + m
    position = np.empty(size, dtype=int)
    position[order] = np.arange(size)
    prow, pcol = position[rows], position[cols]
    band = int(np.abs(prow - pcol).max(initial=0))
    if band <= MAX_BAND:
        # A nearly singular matrix (dependent binding rows) factorizes with a tiny pivot instead of
        # failing: check a solve, as SuperLU's result is checked below. The probe rides along with
        # rhs in one call, which also assembles the band and factorizes it (core/inverse/band_lu.py).
        both = np.column_stack([np.ones(size), rhs])[order]
        factors, pivots, info, solved, miss = band_lu.factorize_and_solve(prow, pcol, vals, size, band, both)
        if info == 0 and miss <= BAND_CHECK:

            def banded(rhs: np.ndarray) -> np.ndarray:
                columns = rhs.reshape(size, -1)[order]
                return band_lu.solve(factors, pivots, band, columns)[position].reshape(rhs.shape)
            return banded, False, solved[position, 1]
    kkt = sp.csc_matrix((vals, (rows, cols)), shape=(size, size))
    try:
        lu = spla.splu(kkt, permc_spec=ORDERING)
        if np.all(np.isfinite(lu.solve(np.ones(size)))):
            return lu.solve, False, lu.solve(rhs)
    except RuntimeError:  # "Factor is exactly singular": the binding rows are dependent
        pass
    # A quasi-definite shift -delta*I on the multiplier block picks a least-norm multiplier and
    # leaves dz exact as delta -> 0 when the dependent rows are consistent.
    delta = DUAL_REGULARIZATION * max(float(np.abs(vals).max(initial=0.0)), 1.0)
    shift = sp.block_diag([sp.csc_matrix((n, n)), -delta * sp.identity(m)], format="csc")
    regularized = spla.splu((kkt + shift).tocsc(), permc_spec=ORDERING).solve
    return regularized, True, regularized(rhs)


def _corrections(qp: _QPNumbers, s: _ActiveSolve) -> tuple[np.ndarray, np.ndarray, np.ndarray, bool]:
    """One primal-dual active-set round: add violated rows, drop wrongly signed multipliers.

    Sets as masks over the hyperplane rows and over z (sorted by construction)."""
    scales = s.scales
    d = qp.n_dynamics_rows
    tol = ACTIVE_SET_TOLERANCE
    active = s.rows[d:] - d
    in_set = np.zeros(len(s.margins), dtype=bool)
    in_set[active] = True
    violated = (s.margins < -tol * scales.length) & ~in_set
    wrong_sign = active[s.lam_a[d + active] > tol * scales.multiplier]  # mu = -lam < 0
    box_wrong = s.lam_x[s.boxes] * s.sides < -tol * scales.multiplier
    boxed = qp.boxed
    held = np.zeros(len(s.z), dtype=bool)
    held[s.boxes] = True
    outside = (s.box_gap < -tol * scales.thrust) & ~held[boxed]
    settled = not (violated.any() or len(wrong_sign) or box_wrong.any() or outside.any())
    in_set[wrong_sign] = False
    side_of = np.zeros(len(s.z))
    side_of[s.boxes] = s.sides
    held[s.boxes[box_wrong]] = False
    held[boxed[outside]] = True
    side_of[boxed[outside]] = s.box_side[outside]
    boxes = np.flatnonzero(held)
    return np.flatnonzero(in_set | violated), boxes, side_of[boxes], settled


def _degenerate(qp: _QPNumbers, s: _ActiveSolve) -> tuple[np.ndarray, np.ndarray]:
    """Rows where both the normalized gap and the normalized multiplier are below DEGENERACY_LEVEL."""
    scales = s.scales
    d = qp.n_dynamics_rows
    gap = np.abs(s.margins) / scales.length
    rows = np.flatnonzero(np.maximum(gap, np.abs(s.lam_a[d:]) / scales.multiplier) < DEGENERACY_LEVEL)
    boxed = qp.boxed
    weak = np.maximum(np.abs(s.box_gap) / scales.thrust, np.abs(s.lam_x[boxed]) / scales.multiplier) < DEGENERACY_LEVEL
    return rows, boxed[weak]


def _settle_active_set(qp: _QPNumbers, solution: QPSolution, rule: Literal["scaled", "fixed"]) -> tuple[_ActiveSolve, bool]:
    """Start from the interior-point reading, then correct until the active-set solution is the QP's optimum."""
    guess = _initial_guess if rule == "scaled" else _fixed_threshold_guess
    rows, boxes, sides = guess(qp, solution)
    current = _solve_on_active_set(qp, rows, boxes, sides)
    if rule != "scaled":
        return current, False
    for _ in range(MAX_ACTIVE_SET_ROUNDS):
        rows, boxes, sides, settled = _corrections(qp, current)
        if settled:
            return current, True
        current = _solve_on_active_set(qp, rows, boxes, sides)
    return current, False


def equilibrium_sensitivity(equilibrium: Equilibrium, columns: np.ndarray | slice, *, rule: Literal["scaled", "fixed"] = "scaled") -> Sensitivity:
    """d(equilibrium)/dp[columns] by implicit differentiation of the active-set KKT system.

    Invariant: F(z*, lambda*; p) = [grad_z L; C z - b] = 0 on the binding rows (module docstring).
    Solved:    [[H, C'], [C, 0]] [dz/dp; dlambda/dp] = -[d(grad_z L)/dp; d(C z - b)/dp]   (one sparse LU)
    Returned:  dz/dp, and the unshifted states' derivative (x_0 = p[initial_state], x_k = d_k + goal).

    The active set is first read from the interior-point answer with scale-aware tolerances, then
    confirmed: the QP restricted to it, [[H, C'], [C, 0]] [z; lambda] = [-g; b], must be feasible
    with correctly signed multipliers, else violated rows are added and wrongly signed ones dropped.
    This matters: PIQP's point is accurate to ~1e-5 m here (xi = 1e-4 makes the KKT matrix
    ill-conditioned), a thrust entry 1.5e-4 N off its bound may in truth bind, and the term
    lambda * d2c/dz dp needs accurate multipliers. The confirmed factorization is reused for dz/dp.
    ``rule="fixed"`` reproduces ParametricMCPs' fixed 1e-3 multiplier threshold, for comparison only.
    """
    shape, sol = equilibrium.shape, equilibrium.solution
    if sol.success and equilibrium.kkt.is_optimal_but_unresolvable(ACCEPTANCE_TOLERANCE):
        raise ForwardSolveError(
            f"no gradient: the equilibrium ({sol.solver}) was confirmed by a second solver, but rounding keeps the "
            f"KKT check from judging its stationarity (residual {equilibrium.kkt.residual:.2e}; see the forward "
            "solve's conditioning), so neither can its sensitivities be trusted")
    if not sol.success or not equilibrium.kkt.is_optimal(ACCEPTANCE_TOLERANCE):
        raise ForwardSolveError(
            f"no gradient at an unsolved equilibrium ({sol.solver}: '{sol.verdict}', "
            f"KKT residual {equilibrium.kkt.residual:.2e} > {ACCEPTANCE_TOLERANCE:.0e})"
        )
    numbers = sensitivity_for(shape)
    template = numbers.template
    p = equilibrium.params.pack(template.layout)
    qp = numbers.qp_numbers(p)
    active, confirmed = _settle_active_set(qp, sol, rule)
    return _derivative(shape, equilibrium.params, template, p, qp, active, confirmed, columns)


def sensitivity_from_active_set(shape: GameShape, params: GameParameters, columns: np.ndarray | slice,
                                guess: ActiveSet | Sensitivity, *, derivative: bool = True) -> Sensitivity | None:
    """The equilibrium (and its derivative) from a guessed active set, with no interior-point solve.

    The guess is a nearby parameter's settled active set, or its whole Sensitivity, from which the
    set here is predicted to first order (_predicted_active_set): the QP restricted to it is solved, then
    corrected (rows added and dropped as in equilibrium_sensitivity) for at most
    MAX_GUESSED_ROUNDS rounds. A settled answer is the QP's optimum: stationary by construction,
    feasible and with correctly signed multipliers to ACTIVE_SET_TOLERANCE (the QP is convex, so
    these KKT conditions are sufficient), and it must also pass the forward solve's own independent
    KKT check (core/forward/acceptance.py). None when it does not settle or fails that check: then
    the caller solves from scratch. ``derivative=False`` leaves dz_dp and dstates_dp empty.
    """
    numbers = sensitivity_for(shape)
    template = numbers.template
    p = params.pack(template.layout)
    qp = numbers.qp_numbers(p)
    try:
        if isinstance(guess, Sensitivity) and guess.p is not None and guess.dz_dp.shape[1] == len(guess.columns) > 0:
            current = _solve_on_active_set(qp, *_predicted_active_set(qp, guess, p))
        else:
            plain = guess.active_set if isinstance(guess, Sensitivity) else guess
            current = _solve_on_active_set(qp, plain.hyperplane_rows, plain.box_entries, plain.box_sides)
        for round_ in range(MAX_GUESSED_ROUNDS + 1):
            rows, boxes, sides, settled = _corrections(qp, current)
            if settled:
                break
            if round_ == MAX_GUESSED_ROUNDS or (round_ == 0 and _changed(qp, current, rows, boxes) >= MAX_FIRST_CORRECTION):
                return None
            current = _solve_on_active_set(qp, rows, boxes, sides)
    except RuntimeError:  # SuperLU: even the regularized system is singular on this guess
        return None
    if not np.all(np.isfinite(current.z)):
        return None
    solution = QPSolution(current.z, current.lam_a, current.lam_x, objective=float("nan"), status=QPStatus.SOLVED,
                          solver="active-set", iterations=None, solve_ms=0.0)
    checked = unpack(shape, params, solution)
    if not checked.kkt.is_optimal(ACCEPTANCE_TOLERANCE):
        return None
    if not derivative:
        d = template.n_dynamics_rows
        degenerate_rows, degenerate_boxes = _degenerate(qp, current)
        return Sensitivity(np.zeros(0, dtype=int), np.zeros((shape.n_variables, 0)), np.zeros((0,)),
                           ActiveSet(current.rows[d:] - d, current.boxes, current.sides, degenerate_rows, degenerate_boxes),
                           current.z, checked.states, True, current.regularized)
    return _derivative(shape, params, template, p, qp, current, True, columns, checked.states)


def _changed(qp: _QPNumbers, current: _ActiveSolve, rows: np.ndarray, boxes: np.ndarray) -> int:
    """How many hyperplane rows and thrust bounds a correction adds or drops."""
    d = qp.n_dynamics_rows
    return len(np.setxor1d(current.rows[d:] - d, rows)) + len(np.setxor1d(current.boxes, boxes))


def _derivative(shape: GameShape, params: GameParameters, template: QPTemplate, p: np.ndarray, qp: _QPNumbers,
                active: _ActiveSolve, confirmed: bool, columns: np.ndarray | slice,
                states: np.ndarray | None = None) -> Sensitivity:
    """dz/dp on a settled active set, with the factorization that solved it (equilibrium_sensitivity);
    ``states`` are active.z's, when the caller has them already."""
    columns = np.arange(template.layout.size)[columns] if isinstance(columns, slice) else np.asarray(columns, dtype=int)
    degenerate_rows, degenerate_boxes = _degenerate(qp, active)
    selected = tuple(int(c) for c in columns)
    jacobians = sensitivity_for(shape).parameter_jacobians(selected)
    dgrad_dp, dc_dp, dub_dp = jacobians(active.z, p, active.lam_a)
    # A bound row z_i - s*u_max(p) = 0 differentiates to -s * d u_max/dp; the RHS is minus that.
    rhs = -np.concatenate([dgrad_dp, dc_dp[active.rows], -active.sides[:, None] * dub_dp[active.boxes]])
    n = shape.n_variables
    derivative = active.solve(rhs)
    dz_dp = derivative[:n]
    d = template.n_dynamics_rows
    bound_rows = n + len(active.rows)
    return Sensitivity(
        columns=columns,
        dz_dp=dz_dp,
        dstates_dp=_state_derivative(shape, selected, dz_dp),
        active_set=ActiveSet(active.rows[d:] - d, active.boxes, active.sides, degenerate_rows, degenerate_boxes),
        z=active.z,
        states=states_from_z(shape, params, active.z) if states is None else states,
        confirmed=confirmed,
        regularized=active.regularized,
        p=p,
        row_multipliers=active.lam_a[active.rows[d:]],
        d_row_multipliers_dp=derivative[n + d:bound_rows],
        box_multipliers=active.lam_x[active.boxes],
        d_box_multipliers_dp=derivative[bound_rows:],
    )


def _predicted_active_set(qp: _QPNumbers, previous: Sensitivity, p: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The active set at p predicted to first order from a nearby solution and its derivative.

    z and the multipliers move along their derivatives: a binding row or bound whose multiplier
    would change sign is dropped, a row or bound the moved z would violate is added. A guess only:
    _corrections confirms it.
    """
    assert previous.p is not None and previous.row_multipliers is not None and previous.d_row_multipliers_dp is not None
    assert previous.box_multipliers is not None and previous.d_box_multipliers_dp is not None
    step = p[previous.columns] - previous.p[previous.columns]
    z = previous.z + previous.dz_dp @ step
    active = previous.active_set
    binding = -(previous.row_multipliers + previous.d_row_multipliers_dp @ step) > 0.0  # mu = -lambda
    rows = np.union1d(active.hyperplane_rows[binding], np.flatnonzero(qp.hyperplane_margins(z) < 0.0))
    held = (previous.box_multipliers + previous.d_box_multipliers_dp @ step) * active.box_sides > 0.0
    boxed = qp.boxed
    gap, side = _box_gaps(qp, z, boxed)
    # A bound the moved z crosses joins on its side; a held bound keeps its own side.
    side_of = np.zeros(len(z))
    side_of[boxed[gap < 0.0]] = side[gap < 0.0]
    side_of[active.box_entries[held]] = active.box_sides[held]
    boxes = np.flatnonzero(side_of != 0.0)
    return rows.astype(int), boxes, side_of[boxes]


def _state_derivative(shape: GameShape, columns: tuple[int, ...], dz_dp: np.ndarray) -> np.ndarray:
    """Map dz/dp onto the unshifted states: x_0 = p[initial_state], x_k = d_k + [goal; 0]."""
    out = sensitivity_for(shape).direct_state_derivative(columns).copy()
    out[:, 1:] += dz_dp[indices_for(shape).states]
    return out


def _direct_state_derivative(shape: GameShape, layout: ParameterLayout, columns: tuple[int, ...]) -> np.ndarray:
    """The part of d(states)/dp[columns] that does not go through z: 1 where a column is x_0's or a goal's entry."""
    n, nx, d = shape.n_robots, shape.state_dim, shape.dims
    out = np.zeros((n, shape.steps + 1, nx, len(columns)))
    position = {c: j for j, c in enumerate(columns)}
    x0_start = layout.slices["initial_state"].start
    goal_start = layout.slices["goal"].start
    for i in range(n):
        for a in range(nx):
            j = position.get(x0_start + i * nx + a)
            if j is not None:
                out[i, 0, a, j] = 1.0
        for a in range(d):
            j = position.get(goal_start + i * d + a)
            if j is not None:
                out[i, 1:, a, j] += 1.0
    out.setflags(write=False)
    return out


def solve_with_sensitivity(
    shape: GameShape, params: GameParameters, columns: np.ndarray | slice
) -> tuple[Equilibrium, Sensitivity]:
    """Forward solve, then its derivative; raises ForwardSolveError instead of differentiating a failure."""
    equilibrium = solved_equilibrium(shape, params)
    return equilibrium, equilibrium_sensitivity(equilibrium, columns)


def solved_equilibrium(shape: GameShape, params: GameParameters) -> Equilibrium:
    """The forward solve's equilibrium, or ForwardSolveError with every solver path's verdict."""
    try:
        outcome = solve_game(shape, params)
    except SolverFaultError as fault:
        raise ForwardSolveError(f"forward solve failed: {fault}: {'; '.join(fault.notes)}") from fault
    if outcome.equilibrium is None:
        raise ForwardSolveError("forward solve failed: the game is certified infeasible by phase 1"
                                + (f" ({'; '.join(outcome.notes)})" if outcome.notes else ""))
    return outcome.equilibrium
