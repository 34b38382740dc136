"""Constrained direct multiple shooting solved by SQP: the initializer (SNOPT's role).

Notation (N knots, the robot's sizes nx, nu, m = nu + nx)::

    z = (u_0, x_1, u_1, x_2, ..., u_{N-1}, x_N)            (N m,) decision variables
    minimise   sum_k T (x_k - x_d,k)' Q (x_k - x_d,k) + T u_k' R u_k
               + (x_N - x_d,N)' P (x_N - x_d,N)               eq. (1) + terminal value
    subject to d_k = x_{k+1} - f(x_k, u_k, p_k, r_k) = 0      eq. (2), k = 0..N-1
               -u_max <= u_k <= u_max,  x_lower <= x_k <= x_upper  (k = 1..N)
               c(x_k, u_k) <= 0                               foot rows, Problem.path
               c(x_{k+1}, u_k) <= 0    with Problem.held_rows: at the held step's end

Each SQP iteration linearises the defects and the foot rows (one
``Robot.trajectory_derivatives`` call) at the current z and solves one sparse QP in
the new point z+ itself (not the step), so that the box bounds never change. The QP
is solved by the banded interior point of :mod:`rt_balance.trajopt.interior_qp`.
Where that fails to converge (a QP that is infeasible, or nearly so), its last
multipliers are checked as a proof of infeasibility (Farkas' lemma), and the SQP
reports that verdict at once; without a proof, proxsuite's sparse backend solves
the QP or judges it (primal infeasible), which takes it seconds to minutes on
such a QP where the proof takes at most the interior point's own iterations. The cost is
quadratic, so its Hessian (block diagonal, constant) is exact for the cost; but the
Lagrangian's curvature from the dynamics (their second derivatives weighted by the
multipliers, which are large here) is left out: the method is constrained
Gauss-Newton and converges linearly. (The exact Lagrangian Hessian is strongly
indefinite knot by knot, so a convex QP cannot carry it.) The step ``z+ - z`` is
globalised by the l1 merit function

    phi(z) = J(z) + mu (||d(z)||_1 + ||max(0, c(z))||_1 + ||box violation(z)||_1)

with a non-monotone backtracking (Armijo) line search against the worst of the
last few merits (full steps that raise the violation to second order are not
refused, the Maratos effect), ``mu`` 1.5 times the QP's largest multiplier. The
sparsity pattern of every matrix is fixed, so the index arrays are built once and
each iteration writes only the values.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass, replace

import numpy as np
import proxsuite
import scipy.sparse as sp

from rt_balance.trajopt.interior_qp import InteriorPointQp
from rt_balance.trajopt.problem import PathConstraints, Problem, Status, TrajectoryResult

__all__ = ["MIN_INCREMENT", "solve_sqp"]

log = logging.getLogger(__name__)

_ARMIJO = 1e-4
"""Sufficient-decrease fraction of the merit's directional derivative."""
_MAX_BACKTRACKS = 30
"""Halvings of the step before the line search gives up."""
_IPM_MAX_ITER = 400
"""Newton iterations of the interior point (about 1.5 ms each at 300 knots). Most QPs
take 5-20; those near the edge of what the robot survives (a large initial velocity,
a push near the limit) take 100-130, and a few during the continuation of a hard
cold start over 200, where proxsuite, their fallback, spends 3-110 s on each: the
two-link human's 60 N head push took 180 s with 200 iterations, 15 s with 400 (the
same optimum), and its bisection limit 219 s against 34 s (the same 78.75 N)."""
_QP_MAX_ITER = 600
"""Outer (augmented-Lagrangian) iteration limit of each proxsuite QP solve."""
_QP_EPS = 1e-9
"""Absolute tolerance of the QP's residuals and duality gap."""
_QP_EPS_INFEASIBLE = 1e-6
"""Primal-infeasibility threshold: proxsuite's default (1e-4) flags feasible QPs here."""
_MU_MIN = 1.0
"""Least l1 penalty weight of the merit."""
_MEMORY = 4
"""Non-monotone line search: a step must improve on the worst of this many last merits."""
MIN_INCREMENT = 1.0 / 8.0
"""Default smallest step of the push fraction in the continuation before it gives up.
Finer finds more near the limit at a cost (``rt-balance reproduce``'s four bisection
limits: 1/16 gives 70.3 against 69.7 N forward at the head and 78.1 against 77.2 N at
0.353 m, in 449 s against 174 s), so the limit search and the library build keep this
and :class:`rt_balance.controllers.OptimalController` asks for 1/16."""
_STALL_WINDOW = 15
_STALL_ALPHA = 1.0 / 32.0
_STALL_RATIO = 0.9
"""An SQP whose last ``_STALL_WINDOW`` steps were all of length ``_STALL_ALPHA`` or less
and left the worst violation above ``_STALL_RATIO`` of what it was is given up as
infeasible: from a point the problem cannot be solved from (the three-link human
after an ankle impulse of -0.5 rad/s) it crawled at steps of 1e-3 for all of
max_iter, its QPs nearly infeasible and each taking proxsuite 10 s."""
_STAGE_MAX_ITER = 30
"""SQP iterations of an intermediate stage of the continuation (it only makes a guess;
those that converge take about 10, one at the edge of what the robot survives would
spend all of max_iter)."""


@dataclass
class _Linearisation:
    """Defects, foot rows and their Jacobians at one point z.

    Attributes:
        xs: (N+1, nx) states (x_0 fixed). us: (N, nu) torques.
        f: (N, nx) f(x_k, u_k). A: (N, nx, nx) df/dx. B: (N, nx, nu) df/du.
        c: (N, 3) foot rows. cx: (N, 3, nx). cu: (N, 3, nu).
        held: the rows at the end of each held step (:meth:`Problem.held_foot`:
            over x_{k+1} and u_k), or None without :attr:`Problem.held_rows`.
        cost: J(z). violation: l1 norm of the defects, the foot and the box excess.
        worst: the largest single violation (inf-norm over all of them).
    """

    xs: np.ndarray
    us: np.ndarray
    f: np.ndarray
    A: np.ndarray
    B: np.ndarray
    c: np.ndarray
    cx: np.ndarray
    cu: np.ndarray
    held: PathConstraints | None
    cost: float
    violation: float
    worst: float

    def merit(self, mu: float) -> float:
        """The l1 merit ``J + mu * violation``."""
        return self.cost + mu * self.violation


class _Transcription:
    """The QP of one SQP iteration: fixed sparsity pattern, values rewritten in place."""

    def __init__(self, problem: Problem) -> None:
        robot = problem.robot
        self.problem = problem
        N, nx, nu = problem.N, robot.nx, robot.nu
        self.N, self.nx, self.nu = N, nx, nu
        m = nu + nx
        self.m = m
        self.n = N * m
        self.n_rows = problem.path(0, problem.x0, problem.u_d[0]).c.size
        k = np.arange(N)
        u_col = k[:, None] * m + np.arange(nu)  # (N, nu)
        x_col = k[:, None] * m + nu + np.arange(nx)  # (N, nx): x_{k+1}
        self.u_idx, self.x_idx = u_col, x_col

        # Cost J = 1/2 z' H z + g' z + const: block diagonal and constant (eq. 1).
        cost = problem.cost
        Hu, Hx, HN = 2.0 * cost.T * cost.R, 2.0 * cost.T * cost.Q, 2.0 * problem.P
        blocks = [(u_col[j], Hu) for j in range(N)]
        blocks += [(x_col[j], HN if j == N - 1 else Hx) for j in range(N)]
        self.H = sp.csc_matrix(
            (
                np.concatenate([b.ravel() for _, b in blocks]),
                (
                    np.concatenate([np.repeat(i, i.size) for i, _ in blocks]),
                    np.concatenate([np.tile(i, i.size) for i, _ in blocks]),
                ),
            ),
            shape=(self.n, self.n),
        )
        self.g = np.zeros((N, m))
        self.g[:-1, nu:] = -problem.x_d[1:-1] @ Hx.T
        self.g[-1, nu:] = -HN @ problem.x_d[-1]
        self.g = self.g.ravel()

        # Dynamics rows k: x_{k+1} - A_k x_k - B_k u_k = f_k - A_k x_k - B_k u_k.
        r = k[:, None] * nx + np.arange(nx)  # (N, nx)
        eye_r, eye_c = r.ravel(), x_col.ravel()
        b_r = np.broadcast_to(r[:, :, None], (N, nx, nu)).ravel()
        b_c = np.broadcast_to(u_col[:, None, :], (N, nx, nu)).ravel()
        a_r = np.broadcast_to(r[1:, :, None], (N - 1, nx, nx)).ravel()
        a_c = np.broadcast_to(x_col[:-1, None, :], (N - 1, nx, nx)).ravel()
        e_rows = np.concatenate((eye_r, b_r, a_r))
        e_cols = np.concatenate((eye_c, b_c, a_c))
        self.A_eq, self._a_perm = _pattern(e_rows, e_cols, (N * nx, self.n))
        self._a_vals = np.empty(self._a_perm.size)
        self._a_vals[: N * nx] = 1.0

        # Inequality rows: every variable's box, then the foot rows of each knot
        # over (u_k, x_k), then (held_rows) those at the end of its step over
        # (u_k, x_{k+1}).
        nr = self.n_rows
        self.n_foot = (2 if problem.held_rows else 1) * N * nr
        fr = self.n + k[:, None] * nr + np.arange(nr)  # (N, nr)
        f_rows = [np.broadcast_to(fr[:, :, None], (N, nr, nu))]
        f_cols = [np.broadcast_to(u_col[:, None, :], (N, nr, nu))]
        f_rows.append(np.broadcast_to(fr[1:, :, None], (N - 1, nr, nx)))
        f_cols.append(np.broadcast_to(x_col[:-1, None, :], (N - 1, nr, nx)))
        if problem.held_rows:
            hr = fr + N * nr
            f_rows.append(np.broadcast_to(hr[:, :, None], (N, nr, nu)))
            f_cols.append(np.broadcast_to(u_col[:, None, :], (N, nr, nu)))
            f_rows.append(np.broadcast_to(hr[:, :, None], (N, nr, nx)))
            f_cols.append(np.broadcast_to(x_col[:, None, :], (N, nr, nx)))
        f_r = np.concatenate([a.ravel() for a in f_rows])
        f_c = np.concatenate([a.ravel() for a in f_cols])
        diag = np.arange(self.n)
        self.C, self._c_perm = _pattern(
            np.concatenate((diag, f_r)),
            np.concatenate((diag, f_c)),
            (self.n + self.n_foot, self.n),
        )
        self._c_vals = np.empty(self._c_perm.size)
        self._c_vals[: self.n] = 1.0
        lower = np.empty((N, m))
        upper = np.empty((N, m))
        lower[:, :nu], upper[:, :nu] = -problem.u_max, problem.u_max
        lower[:, nu:], upper[:, nu:] = problem.x_lower, problem.x_upper
        self.z_lower, self.z_upper = lower.ravel(), upper.ravel()
        self.l = np.concatenate((self.z_lower, np.full(self.n_foot, -np.inf)))
        self.u = np.concatenate((self.z_upper, np.zeros(self.n_foot)))

        # The interior point works in the KKT order (u_k, y_k, x_{k+1}) knot by knot.
        block = m + nx
        var_order = np.empty((N, m), dtype=np.intp)
        var_order[:, :nu] = k[:, None] * block + np.arange(nu)
        var_order[:, nu:] = k[:, None] * block + m + np.arange(nx)
        eq_order = k[:, None] * block + nu + np.arange(nx)
        H_coo = self.H.tocoo()
        self._h_vals = H_coo.data
        self.ipm = InteriorPointQp(
            self.n,
            H_coo.row,
            H_coo.col,
            e_rows,
            e_cols,
            f_r - self.n,
            f_c,
            var_order.ravel(),
            eq_order.ravel(),
        )
        self.qp = proxsuite.proxqp.sparse.QP(self.n, N * nx, self.n + self.n_foot)
        s = self.qp.settings
        s.eps_abs = _QP_EPS
        s.eps_rel = 0.0
        s.check_duality_gap = True  # without it an inactive row may keep a multiplier.
        s.eps_duality_gap_abs = _QP_EPS
        s.eps_duality_gap_rel = 0.0
        s.max_iter = _QP_MAX_ITER
        s.eps_primal_inf = _QP_EPS_INFEASIBLE
        s.verbose = False
        self._initialised = False
        self.qp_iterations = 0

    # ---------------------------------------------------------------- variables

    def pack(self, xs: np.ndarray, us: np.ndarray) -> np.ndarray:
        """Pack xs (N+1, nx) and us (N, nu) into z (N m,)."""
        z = np.empty((self.N, self.m))
        z[:, : self.nu] = us
        z[:, self.nu :] = xs[1:]
        return z.ravel()

    def unpack(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Unpack z into xs (N+1, nx), x_0 prepended, and us (N, nu)."""
        zz = z.reshape(self.N, self.m)
        xs = np.vstack((self.problem.x0, zz[:, self.nu :]))
        return xs, zz[:, : self.nu].copy()

    # ------------------------------------------------------------ linearisation

    def linearise(self, z: np.ndarray) -> _Linearisation | None:
        """Defects, foot rows, cost and their Jacobians at z; None if not finite."""
        if not np.all(np.isfinite(z)):
            return None
        problem = self.problem
        xs, us = self.unpack(z)
        d = problem.robot.trajectory_derivatives(xs[:-1], us, problem.push)
        f, A, B = d.x_next, d.fx, d.fu
        c = problem.foot_values(us, d.force)
        cx, cu = problem.foot_jacobians(d.force_x, d.force_u)
        held = problem.held_foot(xs, us) if problem.held_rows else None
        rows = c if held is None else np.concatenate((c, held.c))
        if not (np.all(np.isfinite(f)) and np.all(np.isfinite(rows))):
            return None
        defects = np.abs(xs[1:] - f)
        foot = np.maximum(rows, 0.0)
        box = np.maximum(np.maximum(z - self.z_upper, self.z_lower - z), 0.0)
        cost = problem.total_cost(xs, us)
        violation = float(defects.sum() + foot.sum() + box.sum())
        worst = float(max(defects.max(), foot.max(), box.max()))
        if not (math.isfinite(cost) and math.isfinite(violation)):
            return None
        return _Linearisation(xs, us, f, A, B, c, cx, cu, held, cost, violation, worst)

    def gradient(self, z: np.ndarray) -> np.ndarray:
        """Gradient (N m,) of the cost J at z."""
        return self.H @ z + self.g

    # ---------------------------------------------------------------------- QP

    def solve_qp(self, z: np.ndarray, lin: _Linearisation) -> tuple[str, np.ndarray, float]:
        """Solve the QP linearised at z.

        Args:
            z: (N m,) the point. lin: its linearisation.

        Returns:
            status: ``SOLVED``; ``PRIMAL_INFEASIBLE`` when the interior point's
            multipliers prove the QP infeasible; otherwise, when the interior
            point fails, proxsuite's status name less its ``PROXQP_`` prefix
            (``PRIMAL_INFEASIBLE``, ...);
            z_new: (N m,) the QP's solution; multiplier: its largest multiplier.
        """
        N, nx = self.N, self.nx
        self._a_vals[N * nx : N * nx + lin.B.size] = -lin.B.ravel()
        self._a_vals[N * nx + lin.B.size :] = -lin.A[1:].ravel()
        self.A_eq.data[:] = self._a_vals[self._a_perm]
        parts, values = [lin.cu, lin.cx[1:]], [lin.c]
        if lin.held is not None:
            parts += [lin.held.cu, lin.held.cx]
            values.append(lin.held.c)
        self._c_vals[self.n :] = np.concatenate([a.ravel() for a in parts])
        self.C.data[:] = self._c_vals[self._c_perm]
        b = self.A_eq @ z - (lin.xs[1:] - lin.f).ravel()
        self.u[self.n :] = (self.C @ z)[self.n :] - np.concatenate([a.ravel() for a in values])
        ipm = self.ipm.solve(
            self._h_vals,
            self.g,
            self._a_vals,
            b,
            self.z_lower,
            self.z_upper,
            self._c_vals[self.n :],
            self.u[self.n :],
            z,
            max_iter=_IPM_MAX_ITER,
        )
        self.qp_iterations = ipm.iterations
        multiplier = float(max(np.abs(ipm.y).max(), np.abs(ipm.lam).max()))
        if ipm.converged:
            return "SOLVED", ipm.x, multiplier
        if ipm.infeasible:
            log.debug("interior point: its multipliers prove the QP infeasible")
            return "PRIMAL_INFEASIBLE", ipm.x, multiplier
        log.debug("interior point did not converge in %d iterations: proxsuite", ipm.iterations)
        if not self._initialised:
            self.qp.init(self.H, self.g, self.A_eq, b, self.C, self.l, self.u)
            self.qp.settings.initial_guess = (
                proxsuite.proxqp.InitialGuess.WARM_START_WITH_PREVIOUS_RESULT
            )
            self._initialised = True
        else:
            self.qp.update(A=self.A_eq, b=b, C=self.C, u=self.u)
        self.qp.solve()
        res = self.qp.results
        self.qp_iterations = res.info.iter
        status = res.info.status.name.removeprefix("PROXQP_")
        multiplier = float(max(np.abs(res.y).max(), np.abs(res.z).max()))
        return status, res.x.copy(), multiplier


def _pattern(
    rows: np.ndarray, cols: np.ndarray, shape: tuple[int, int]
) -> tuple[sp.csc_matrix, np.ndarray]:
    """A CSC matrix of the given entries, and the permutation from entry order to ``.data``."""
    order = sp.csc_matrix((np.arange(1, rows.size + 1, dtype=float), (rows, cols)), shape=shape)
    order.sort_indices()
    perm = order.data.astype(np.int64) - 1
    matrix = order.copy()
    matrix.data[:] = 0.0
    return matrix, perm


def _guess(
    problem: Problem, xs: np.ndarray | None, us: np.ndarray | None
) -> tuple[np.ndarray, np.ndarray]:
    """The initial guess, checked: standing still at x0 holding u_d[0] by default."""
    N, nx, nu = problem.N, problem.robot.nx, problem.robot.nu
    if us is None:
        us = np.tile(np.clip(problem.u_d[0], -problem.u_max, problem.u_max), (N, 1))
    if xs is None:
        xs = np.tile(problem.x0, (N + 1, 1))
    xs = np.array(xs, dtype=float)
    us = np.array(us, dtype=float)
    if xs.shape != (N + 1, nx) or us.shape != (N, nu):
        raise ValueError(
            f"the guess must be xs ({N + 1}, {nx}) and us ({N}, {nu}), "
            f"got {xs.shape} and {us.shape}."
        )
    if not (np.all(np.isfinite(xs)) and np.all(np.isfinite(us))):
        raise ValueError("the initial guess xs, us is not finite.")
    return xs, us


def solve_sqp(
    problem: Problem,
    xs: np.ndarray | None = None,
    us: np.ndarray | None = None,
    *,
    max_iter: int = 100,
    tol: float = 1e-8,
    rtol: float = 1e-6,
    continuation: bool = True,
    min_increment: float = MIN_INCREMENT,
) -> TrajectoryResult:
    """Solve the balance problem by SQP on its multiple-shooting transcription.

    The constrained initializer of the paper (the role SNOPT plays): from a naive
    guess it finds a locally optimal trajectory meeting every limit, which the DDP
    then refines. It gives no feedback: ``K`` is all zeros, the DDP that refines
    the trajectory supplies the neighbouring-optimal gains of eq. (5).

    Args:
        problem: The problem (eq. 1, eq. 2 and the limits).
        xs: (N+1, nx) state guess; ``xs[0]`` is ignored (x_0 is fixed). Default:
            standing still at x_0.
        us: (N, nu) torque guess [N m]. Default: ``problem.u_d[0]`` held.
        max_iter: SQP iteration limit.
        tol: Tolerance on the largest constraint violation, and on the step's
            inf-norm [state and torque units].
        rtol: Stationarity tolerance: converged once feasible and either the step
            is below ``tol`` or the QP predicts a cost decrease below ``rtol``
            times the cost. Gauss-Newton ignores the dynamics' curvature weighted
            by their (large) multipliers, so it converges linearly; the DDP that
            refines the trajectory finishes the job.
        continuation: Approach a failed solve by the continuation below (False:
            the first verdict stands; for a guess near the answer, where the
            continuation's cold stages cost more than they can find).
        min_increment: The continuation's smallest step of the push fraction
            (:data:`MIN_INCREMENT`): finer gives up later.

    Returns:
        The trajectory with ``solver="sqp"`` and ``K`` all zeros. Its status is
        FEASIBLE when stationary (above) with every violation below ``tol``;
        INFEASIBLE when a QP subproblem is primal infeasible, the merit cannot
        bring the violation below ``tol`` or its steps crawl without reducing it
        (:func:`_stalled`) (a statement about the linearisation at
        the iterate: near the edge of what the robot survives it can be
        conservative), or when the iteration limit comes before the limits are
        met, also after the continuation (as conservative); MAX_ITERATIONS
        at the iteration limit with the limits met but not yet stationary; NUMERICAL_FAILURE
        when the QP solver fails otherwise. When a QP fails, or the iteration
        limit comes before the limits are met, the problem is approached by a
        continuation from half its push force and half x_0 (:func:`_continuation`),
        unless ``continuation`` is False.
        The arrays are always finite.

    Raises:
        ValueError: A guess of the wrong shape or not finite, or bad settings.
    """
    if max_iter < 1 or not (tol > 0.0 and rtol >= 0.0 and 0.0 < min_increment <= 0.5):
        raise ValueError(
            f"max_iter must be >= 1, tol > 0, rtol >= 0 and min_increment in (0, 1/2], got "
            f"{max_iter}, {tol}, {rtol}, {min_increment}."
        )
    t0 = time.perf_counter()
    xs, us = _guess(problem, xs, us)
    res = _sqp(problem, xs, us, max_iter, tol, rtol)
    stuck = res.status is Status.MAX_ITERATIONS and max(res.violation.values()) > tol
    if continuation and (stuck or res.status in (Status.INFEASIBLE, Status.NUMERICAL_FAILURE)):
        res = _continuation(problem, res, max_iter, tol, rtol, min_increment)
    worst = max(res.violation.values())
    if res.status is Status.MAX_ITERATIONS and worst > tol:
        res = replace(
            res,
            status=Status.INFEASIBLE,
            message=f"infeasible as far as the SQP can tell: {res.message[:-1]}, "
            f"and the limits are still off by {worst:.1e}.",
        )
    return replace(res, solve_time=time.perf_counter() - t0)


def _continuation(
    problem: Problem,
    failed: TrajectoryResult,
    max_iter: int,
    tol: float,
    rtol: float,
    min_increment: float,
) -> TrajectoryResult:
    """Approach a problem whose SQP failed by a homotopy in its push and initial state.

    The QPs are linearised at the iterate; far from the solution one can be
    infeasible although the problem is not. The problem scaled to a fraction s
    of its push force and of its initial state is solved for s = 1/2 from the
    naive guess (if that fails, the problem is given up), then s moves on
    towards 1, each stage from the last stage's solution: the increment doubles
    after a stage that ends feasible within ``_STAGE_MAX_ITER`` iterations and
    halves after one that does not. Once
    it falls below ``min_increment`` the problem is given up at the last s
    reached: near the edge of what the robot survives that verdict is the
    SQP's, a statement about its iterates (the DDP warm-started from a
    neighbour can still find a trajectory).
    """
    iterations = failed.iterations
    reached, increment = 0.0, 0.5
    guess: tuple[np.ndarray, np.ndarray] | None = None
    while increment >= min_increment:
        fraction = min(1.0, reached + increment)
        stage = problem if fraction == 1.0 else _scaled(problem, fraction)
        stage_iter = max_iter if fraction == 1.0 else min(max_iter, _STAGE_MAX_ITER)
        res = _sqp(stage, *(guess or _guess(stage, None, None)), stage_iter, tol, rtol)
        iterations += res.iterations
        met = max(res.violation.values()) <= tol
        if res.status is Status.FEASIBLE or (res.status is Status.MAX_ITERATIONS and met):
            if fraction == 1.0:
                return replace(
                    res,
                    iterations=iterations,
                    message=f"{res.message[:-1]}, after a continuation from half the push.",
                )
            reached, guess = fraction, (res.xs, res.us)
            increment = min(2.0 * increment, 1.0 - reached)
        else:
            log.debug(
                "SQP continuation: %.0f%% of the push failed (%s)", 100 * fraction, res.status
            )
            if guess is None:
                break
            increment *= 0.5
    return replace(
        failed,
        iterations=iterations,
        message=(
            f"{failed.message[:-1]}; a continuation from half the push reached "
            f"{100 * reached:.0f}% of it."
        ),
    )


def _stalled(crawl: list[tuple[float, float]], worst: float, tol: float) -> bool:
    """Whether the last ``_STALL_WINDOW`` steps crawled without reducing the violation.

    Args:
        crawl: (step length, worst violation before the step) of the last steps.
        worst: The worst violation now. tol: The violation tolerance.
    """
    return (
        len(crawl) == _STALL_WINDOW
        and worst > tol
        and all(alpha <= _STALL_ALPHA for alpha, _ in crawl)
        and worst > _STALL_RATIO * crawl[0][1]
    )


def _scaled(problem: Problem, fraction: float) -> Problem:
    """The problem with ``fraction`` of its push force and of its initial state."""
    push = problem.push.copy()
    push[:, 0] *= fraction
    return Problem.build(
        problem.robot,
        fraction * problem.x0,
        push,
        cost=problem.cost,
        cop_margin=problem.cop_margin,
        angle_margin=problem.angle_margin,
        held_rows=problem.held_rows,
    )


def _sqp(
    problem: Problem, xs: np.ndarray, us: np.ndarray, max_iter: int, tol: float, rtol: float
) -> TrajectoryResult:
    """The SQP iterations from a checked guess (see :func:`solve_sqp`)."""
    t0 = time.perf_counter()
    tr = _Transcription(problem)
    z = tr.pack(xs, us)
    lin = tr.linearise(z)
    if lin is None:
        raise ValueError("the initial guess gives non-finite dynamics.")
    history = [lin]
    crawl: list[tuple[float, float]] = []  # (alpha, worst violation) of the last steps
    status, message = Status.MAX_ITERATIONS, f"no convergence in {max_iter} SQP iterations."
    it = 0
    for it in range(1, max_iter + 1):
        qp_status, z_qp, multiplier = tr.solve_qp(z, lin)
        if qp_status == "PRIMAL_INFEASIBLE":
            status = Status.INFEASIBLE
            message = (
                f"the QP of SQP iteration {it} is primal infeasible: no trajectory near "
                f"this one meets the limits (violation {lin.worst:.2e})."
            )
            break
        solved = qp_status == "SOLVED"
        if not (solved or qp_status == "MAX_ITER_REACHED") or not np.all(np.isfinite(z_qp)):
            status = Status.NUMERICAL_FAILURE
            message = f"the QP of SQP iteration {it} ended with {qp_status}."
            break
        # An unfinished QP still gives a step for the line search to judge, never a stop.
        dz = z_qp - z
        step = float(np.abs(dz).max())
        decrease = -float(tr.gradient(z) @ dz)
        stationary = solved and (step < tol or abs(decrease) <= rtol * (1.0 + abs(lin.cost)))
        if stationary and lin.worst < tol:
            status = Status.FEASIBLE
            message = f"converged in {it} SQP iterations (last step {step:.1e})."
            break
        mu = max(_MU_MIN, 1.5 * multiplier)
        slope = -decrease - mu * lin.violation
        phi = max(past.merit(mu) for past in history)
        alpha, trial = 1.0, None
        for _ in range(_MAX_BACKTRACKS):
            trial = tr.linearise(z + alpha * dz)
            if trial is not None and trial.merit(mu) <= phi + _ARMIJO * alpha * min(slope, 0.0):
                break
            alpha *= 0.5
            trial = None
        log.debug(
            "SQP %d: cost %.6g violation %.2e step %.2e alpha %.3g mu %.3g qp %d",
            it,
            lin.cost,
            lin.worst,
            step,
            alpha,
            mu,
            tr.qp_iterations,
        )
        if trial is None:
            if lin.worst < tol:
                status = Status.FEASIBLE
                message = (
                    f"feasible and stationary to the merit's precision after {it} SQP "
                    f"iterations (last step {step:.1e})."
                )
            else:
                status = Status.INFEASIBLE
                message = (
                    f"the merit cannot bring the violation ({lin.worst:.2e}) below "
                    f"{tol:.0e}: the line search failed at SQP iteration {it}."
                )
            break
        crawl = [*crawl[1 - _STALL_WINDOW :], (alpha, lin.worst)]
        z, lin = z + alpha * dz, trial
        history = [*history[1 - _MEMORY :], lin]
        if _stalled(crawl, lin.worst, tol):
            status = Status.INFEASIBLE
            message = (
                f"the violation stalls at {lin.worst:.2e}: {_STALL_WINDOW} SQP iterations of "
                f"steps of at most {_STALL_ALPHA:g} reduced it by less than "
                f"{100 * (1 - _STALL_RATIO):.0f}% (iteration {it})."
            )
            break
    xs_out, us_out = tr.unpack(z)
    return TrajectoryResult(
        xs=xs_out,
        us=us_out,
        K=np.zeros((problem.N, tr.nu, tr.nx)),
        cost=problem.total_cost(xs_out, us_out),
        status=status,
        iterations=it,
        solve_time=time.perf_counter() - t0,
        message=message,
        push=problem.push,
        x_d=problem.x_d,
        violation=problem.violation(xs_out, us_out),
        solver="sqp",
    )
